//! The run configuration: one TOML file with `[dataset]`, `[policy]`, `[training]`, `[device]` and
//! `[output]`, single keys overridden with `--set section.key=value`. Every section refuses keys it
//! does not know, and the error names the key and the file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_model::normalize::{NormMode, default_mapping};
use act_model::{ActConfig, ActFeatures};
use serde::{Deserialize, Serialize};

use crate::TrainError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub dataset: DatasetConfig,
    /// LeRobot's ACT fields (`chunk_size`, `dim_model`, ...), plus `pretrained_backbone_weights`.
    #[serde(default)]
    pub policy: toml::Table,
    #[serde(default)]
    pub training: TrainingConfig,
    #[serde(default)]
    pub device: DeviceConfig,
    pub output: OutputConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// A LeRobot dataset directory (v3.0 or v2.1), relative to the working directory.
    pub path: PathBuf,
    /// Camera keys the policy reads (`observation.images.<cam>`); all of the dataset's when
    /// absent, none (a state-only policy) when empty.
    pub cameras: Option<Vec<String>>,
    /// `[height, width]` the frames are resized to (in the frame cache); the stored size when absent.
    pub image_size: Option<[usize; 2]>,
    /// Read `observation.state` (when the dataset has it).
    #[serde(default = "yes")]
    pub use_state: bool,
    /// Read `observation.environment_state` (when the dataset has it).
    #[serde(default = "yes")]
    pub use_env_state: bool,
    /// Normalize camera images with ImageNet's mean and std (LeRobot's default) rather than the
    /// dataset's camera statistics.
    #[serde(default = "yes")]
    pub use_imagenet_stats: bool,
    /// Share of episodes held out for the validation loss, drawn with the seed.
    #[serde(default)]
    pub val_fraction: f64,
    /// A floor on the standard deviations of state, environment state and action (the original
    /// ACT clips them at 0.01; LeRobot does not: 0). The floored values are what the checkpoint
    /// stores, so inference normalizes the same way.
    #[serde(default)]
    pub min_std: f64,
    /// Where decoded frames are cached (default ~/.cache/act-rs/frames).
    pub cache_dir: Option<PathBuf>,
}

impl DatasetConfig {
    /// `path` with every other field at its default, as a run file that names only the path.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            cameras: None,
            image_size: None,
            use_state: true,
            use_env_state: true,
            use_imagenet_stats: true,
            val_fraction: 0.0,
            min_std: 0.0,
            cache_dir: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// LeRobot's ACT preset: no scheduler.
    Constant,
    /// Linear warmup, then cosine decay to `min_lr_ratio` times the base rates.
    Cosine,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub lr_backbone: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip (torch's `clip_grad_norm_`); 0 disables it.
    pub grad_clip_norm: f64,
    pub betas: [f64; 2],
    pub eps: f64,
    pub schedule: Schedule,
    pub warmup_steps: u64,
    pub min_lr_ratio: f64,
    pub seed: u64,
    pub num_workers: usize,
    pub log_freq: u64,
    /// Checkpoint every `save_freq` steps (and always at the end); 0: only at the end.
    pub save_freq: u64,
    /// Validation loss every `val_freq` steps; 0: never.
    pub val_freq: u64,
    /// Batches per validation pass (at most the held-out set).
    pub val_batches: usize,
}

/// LeRobot's ACT training preset (AdamW 1e-5, backbone 1e-5, weight decay 1e-4, clip 10, batch 8,
/// 100k steps, seed 1000).
impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            steps: 100_000,
            batch_size: 8,
            lr: 1e-5,
            lr_backbone: 1e-5,
            weight_decay: 1e-4,
            grad_clip_norm: 10.0,
            betas: [0.9, 0.999],
            eps: 1e-8,
            schedule: Schedule::Constant,
            warmup_steps: 0,
            min_lr_ratio: 0.0,
            seed: 1000,
            num_workers: 2,
            log_freq: 100,
            save_freq: 20_000,
            val_freq: 0,
            val_batches: 10,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DeviceKind {
    #[default]
    Cpu,
    Wgpu,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    #[serde(default)]
    pub kind: DeviceKind,
    /// CPU threads (0: one per core).
    #[serde(default)]
    pub threads: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// The run directory: checkpoints/, metrics.jsonl, loss.png.
    pub dir: PathBuf,
    /// Checkpoints kept besides the newest (0: keep all).
    #[serde(default)]
    pub keep_checkpoints: usize,
}

fn yes() -> bool {
    true
}

/// Keys of `[policy]` that are act-rs's, not ActConfig's.
const PRETRAINED: &str = "pretrained_backbone_weights";

impl TrainConfig {
    /// Reads `path` and applies `overrides` (`section.key=value`, the value in TOML syntax or a
    /// bare string).
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        Self::parse(&text, path, overrides)
    }

    pub fn parse(text: &str, path: &Path, overrides: &[String]) -> Result<Self, TrainError> {
        let err = |message: String| TrainError::Config {
            path: path.to_path_buf(),
            message,
        };
        let mut table: toml::Table = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        for o in overrides {
            set(&mut table, o).map_err(|m| err(format!("--set {o}: {m}")))?;
        }
        let mut cfg: TrainConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| err(e.to_string()))?;
        // Like LeRobot's, but n_action_steps follows a changed chunk_size unless given.
        if !cfg.policy.contains_key("n_action_steps")
            && let Some(c) = cfg.policy.get("chunk_size").cloned()
        {
            cfg.policy.insert("n_action_steps".into(), c);
        }
        cfg.check().map_err(err)?;
        Ok(cfg)
    }

    fn check(&self) -> Result<(), String> {
        let t = &self.training;
        if t.batch_size == 0 || t.steps == 0 {
            return Err("training.batch_size and training.steps must be at least 1".into());
        }
        for (k, v) in [
            ("lr", t.lr),
            ("lr_backbone", t.lr_backbone),
            ("weight_decay", t.weight_decay),
            ("grad_clip_norm", t.grad_clip_norm),
            ("eps", t.eps),
            ("min_lr_ratio", t.min_lr_ratio),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("training.{k} = {v}: expected a finite value >= 0"));
            }
        }
        if t.betas.iter().any(|b| !(0.0..1.0).contains(b)) {
            return Err(format!(
                "training.betas = {:?}: each must be in [0, 1)",
                t.betas
            ));
        }
        if !self.dataset.min_std.is_finite() || self.dataset.min_std < 0.0 {
            return Err(format!(
                "dataset.min_std = {}: expected a finite value >= 0",
                self.dataset.min_std
            ));
        }
        if !(0.0..1.0).contains(&self.dataset.val_fraction) {
            return Err(format!(
                "dataset.val_fraction = {}: expected a value in [0, 1)",
                self.dataset.val_fraction
            ));
        }
        if t.log_freq == 0 {
            return Err("training.log_freq must be at least 1".into());
        }
        // The policy section must make a valid ACT config (checked here on ALOHA's features).
        self.act_config(ActFeatures {
            state_dim: Some(14),
            env_state_dim: Some(7),
            cameras: vec![],
            action_dim: 14,
        })?;
        Ok(())
    }

    /// The ACT config for `features` from `[policy]` over LeRobot's defaults.
    pub fn act_config(&self, features: ActFeatures) -> Result<ActConfig, String> {
        let mut t = self.policy.clone();
        t.remove(PRETRAINED);
        if t.contains_key("features") {
            return Err("policy.features is derived from the dataset; remove it".into());
        }
        let f = toml::Value::try_from(&features).map_err(|e| e.to_string())?;
        t.insert("features".into(), f);
        let c: ActConfig = toml::Value::Table(t)
            .try_into()
            .map_err(|e: toml::de::Error| format!("[policy]: {e}"))?;
        c.validate().map_err(|e| format!("[policy] {e}"))?;
        Ok(c)
    }

    /// `policy.normalization_mapping`, or ACT's default (which leaves the environment state
    /// unnormalized) when absent. As in LeRobot, a given mapping replaces the default whole.
    pub fn normalization_mapping(&self) -> Result<BTreeMap<String, NormMode>, String> {
        match self.policy.get("normalization_mapping") {
            None => Ok(default_mapping()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| format!("[policy] normalization_mapping: {e}")),
        }
    }

    /// `policy.pretrained_backbone_weights`: torchvision's ResNet-18 file, `~` expanded.
    pub fn pretrained_backbone(&self) -> Result<Option<PathBuf>, String> {
        match self.policy.get(PRETRAINED) {
            None => Ok(None),
            Some(toml::Value::String(s)) => Ok(Some(expand_home(s))),
            Some(v) => Err(format!(
                "policy.{PRETRAINED} = {v}: expected a path to torchvision's resnet18 .pth"
            )),
        }
    }

    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string_pretty(self).map_err(|e| TrainError::Config {
            path: "train_config.toml".into(),
            message: e.to_string(),
        })
    }
}

fn expand_home(s: &str) -> PathBuf {
    match (s.strip_prefix("~/"), std::env::var_os("HOME")) {
        (Some(rest), Some(home)) => PathBuf::from(home).join(rest),
        _ => PathBuf::from(s),
    }
}

/// Applies one `a.b.c=value` override to the table.
fn set(table: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or("expected section.key=value")?;
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.len() < 2 || parts.iter().any(|p| p.is_empty()) {
        return Err(format!("`{key}` is not a section.key path"));
    }
    // The value in TOML syntax (numbers, booleans, arrays, quoted strings), else a bare string.
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let (last, path) = parts.split_last().ok_or("empty key")?;
    let mut t = table;
    for p in path {
        t = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| format!("`{p}` is not a section"))?;
    }
    t.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = "[dataset]\npath = \"d\"\n[output]\ndir = \"o\"\n";

    #[test]
    fn defaults_are_lerobots_preset() {
        let c = TrainConfig::parse(MIN, Path::new("c.toml"), &[]).unwrap();
        assert_eq!(c.training, TrainingConfig::default());
        assert_eq!(c.training.eps, 1e-8);
    }

    #[test]
    fn unknown_keys_name_key_and_file() {
        let e = TrainConfig::parse(
            &format!("{MIN}[training]\nstepz = 3\n"),
            Path::new("c.toml"),
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("c.toml") && e.contains("stepz"), "{e}");
        let e = TrainConfig::parse(MIN, Path::new("c.toml"), &["policy.dim_modle=8".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("dim_modle"), "{e}");
    }

    /// A recipe's policy values are checked as a checkpoint's are, before a network is built.
    #[test]
    fn out_of_range_policy_values_name_the_file_and_the_field() {
        for (set, want) in [
            (
                "policy.dropout=1.5",
                "`dropout` = 1.5: expected a probability in [0, 1)",
            ),
            ("policy.dim_feedforward=0", "`dim_feedforward` = 0"),
            ("policy.n_heads=5", "not divisible by n_heads 5"),
            ("policy.feedforward_activation=\"tanh\"", "tanh"),
        ] {
            let e = TrainConfig::parse(MIN, Path::new("c.toml"), &[set.into()])
                .unwrap_err()
                .to_string();
            assert!(e.contains("c.toml") && e.contains(want), "{set}: {e}");
        }
    }

    /// Seeded mutations of the shipped recipes: each parses or gives an error, never a panic.
    #[test]
    fn mutated_recipes_give_errors_not_panics() {
        use act_data::mutate::{Mutator, refused};
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut rng = Mutator::new(31);
        let mut errors = 0;
        let mut total = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let path = e.unwrap().path();
            if path.extension().and_then(|x| x.to_str()) != Some("toml") {
                continue;
            }
            let text = std::fs::read(&path).unwrap();
            for k in 0..300 {
                let m = String::from_utf8_lossy(&rng.mutate(&text)).into_owned();
                match refused(|| TrainConfig::parse(&m, &path, &[])) {
                    Ok(r) => errors += r as usize,
                    Err(p) => panic!("{}, mutation {k}: panicked: {p}", path.display()),
                }
                total += 1;
            }
        }
        assert!(
            total > 0 && errors > total / 4,
            "{errors} of {total} refused"
        );
    }

    #[test]
    fn overrides_set_one_key() {
        let c = TrainConfig::parse(
            MIN,
            Path::new("c.toml"),
            &[
                "training.steps=7".into(),
                "policy.chunk_size=20".into(),
                "dataset.cameras=[]".into(),
                "output.dir=elsewhere".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.training.steps, 7);
        assert_eq!(c.dataset.cameras, Some(vec![]));
        assert_eq!(c.output.dir, PathBuf::from("elsewhere"));
        let a = c
            .act_config(ActFeatures {
                state_dim: Some(14),
                env_state_dim: Some(7),
                cameras: vec![],
                action_dim: 14,
            })
            .unwrap();
        assert_eq!((a.chunk_size, a.n_action_steps), (20, 20));
        let e = TrainConfig::parse(MIN, Path::new("c.toml"), &["training.lr=-1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("training.lr"), "{e}");
    }
}
