//! The checkpoint directory, as DESIGN.md fixes it and LeRobot's `save_pretrained` lays it out:
//!
//! ```text
//! checkpoints/000100/
//!   config.json                    LeRobot's ACT config ("type": "act", input/output features, ...)
//!   model.safetensors              weights under LeRobot's names
//!   policy_preprocessor.json       LeRobot's processor pipelines, with their normalizer state
//!   policy_preprocessor_step_3_normalizer_processor.safetensors
//!   policy_postprocessor.json
//!   policy_postprocessor_step_0_unnormalizer_processor.safetensors
//!   stats.json                     the statistics, readable
//!   train_config.toml              the run's configuration, overrides applied
//!   training_state/optimizer.safetensors, training_state/state.json
//! checkpoints/last -> 000100
//! ```
//!
//! Each checkpoint is written into a temporary directory and renamed into place; `last` is a
//! symlink replaced by a rename, so a crash leaves either the old or the new one, never half.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_model::weights::{Named, write_safetensors_f32};
use act_model::{Act, ActConfig, Activation};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::TrainError;
use crate::config::TrainConfig;
use crate::inputs::{ACTION, ENV_STATE, PolicyFeatures, STATE};
use crate::optim::AdamW;
use act_model::normalize::feature_type;

pub const PREPROCESSOR_STATE: &str = "policy_preprocessor_step_3_normalizer_processor.safetensors";
pub const POSTPROCESSOR_STATE: &str =
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
/// The files LeRobot's `ACTPolicy.from_pretrained` and `make_pre_post_processors` read.
pub const LEROBOT_FILES: [&str; 6] = [
    "config.json",
    "model.safetensors",
    "policy_preprocessor.json",
    PREPROCESSOR_STATE,
    "policy_postprocessor.json",
    POSTPROCESSOR_STATE,
];

/// Where training stands, for an exact resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    /// Optimizer steps done.
    pub step: u64,
    pub seed: u64,
    /// The training episodes and the batches in one epoch over them: the data order of any step
    /// follows from these and the seed, and a resume checks they have not changed.
    pub train_episodes: Vec<usize>,
    pub batches_per_epoch: usize,
    /// How the random streams are kept: the backend RNG is reseeded from (seed, step) before every
    /// step, so dropout masks and the VAE's noise need no saved state.
    pub rng: String,
}

pub const RNG_SCHEME: &str = "backend reseeded each step with splitmix64(seed ^ step)";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::io(path, e)
}

fn write_json(path: &Path, v: &Value) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| TrainError::Invalid(e.to_string()))?;
    Ok(act_data::error::write_atomic(path, text.as_bytes())?)
}

/// LeRobot's ACT config.json for this policy.
pub fn lerobot_config(c: &ActConfig, f: &PolicyFeatures, t: &TrainConfig) -> Value {
    let mut inputs = serde_json::Map::new();
    if let Some(d) = f.act.state_dim {
        inputs.insert(STATE.into(), json!({"type": "STATE", "shape": [d]}));
    }
    if let Some(d) = f.act.env_state_dim {
        inputs.insert(ENV_STATE.into(), json!({"type": "ENV", "shape": [d]}));
    }
    for (k, chw) in &f.cameras {
        inputs.insert(k.clone(), json!({"type": "VISUAL", "shape": chw}));
    }
    let act = match c.feedforward_activation {
        Activation::Relu => "relu",
        Activation::Gelu => "gelu",
        Activation::Glu => "glu",
    };
    json!({
        "type": "act",
        "n_obs_steps": 1,
        "input_features": inputs,
        "output_features": {ACTION: {"type": "ACTION", "shape": [f.act.action_dim]}},
        "device": "cpu",
        "use_amp": false,
        "use_peft": false,
        "push_to_hub": false,
        "repo_id": null,
        "private": null,
        "tags": null,
        "license": null,
        "pretrained_path": null,
        "pretrained_revision": null,
        "chunk_size": c.chunk_size,
        "n_action_steps": c.n_action_steps,
        "normalization_mapping": c.normalization_mapping,
        "vision_backbone": "resnet18",
        // The trained backbone is in model.safetensors; LeRobot must not fetch ImageNet weights.
        "pretrained_backbone_weights": null,
        "replace_final_stride_with_dilation": c.replace_final_stride_with_dilation,
        "pre_norm": c.pre_norm,
        "dim_model": c.dim_model,
        "n_heads": c.n_heads,
        "dim_feedforward": c.dim_feedforward,
        "feedforward_activation": act,
        "n_encoder_layers": c.n_encoder_layers,
        "n_decoder_layers": c.n_decoder_layers,
        "use_vae": c.use_vae,
        "latent_dim": c.latent_dim,
        "n_vae_encoder_layers": c.n_vae_encoder_layers,
        "temporal_ensemble_coeff": c.temporal_ensemble_coeff,
        "dropout": c.dropout,
        "kl_weight": c.kl_weight,
        "optimizer_lr": t.training.lr,
        "optimizer_weight_decay": t.training.weight_decay,
        "optimizer_lr_backbone": t.training.lr_backbone,
    })
}

fn features_json(f: &PolicyFeatures, keys: &[&String]) -> Value {
    let mut m = serde_json::Map::new();
    for k in keys {
        let shape: Vec<usize> = match f.cameras.iter().find(|(c, _)| c == *k) {
            Some((_, chw)) => chw.to_vec(),
            None => f.stats[k.as_str()].shape.clone(),
        };
        m.insert(
            (*k).clone(),
            json!({"type": feature_type(k), "shape": shape}),
        );
    }
    Value::Object(m)
}

fn stats_tensors(f: &PolicyFeatures) -> Named {
    let mut named = Named::new();
    for (k, s) in &f.stats {
        for (what, v) in [
            ("mean", &s.mean),
            ("std", &s.std),
            ("min", &s.min),
            ("max", &s.max),
        ] {
            named.insert(format!("{k}.{what}"), (s.shape.clone(), v.clone()));
        }
    }
    named
}

/// LeRobot's processor files: the normalizer (inputs and action) and the unnormalizer (action).
pub fn write_processors(dir: &Path, f: &PolicyFeatures) -> Result<(), TrainError> {
    let norm_map = &f.norm_map;
    let mut input_keys: Vec<&String> = f.stats.keys().filter(|k| *k != ACTION).collect();
    // LeRobot lists state, env state, then cameras; the order is informational.
    input_keys.sort_by_key(|k| (feature_type(k) == "VISUAL", k.to_string()));
    let action = ACTION.to_string();
    let mut all = input_keys.clone();
    all.push(&action);
    let pre = json!({
        "name": "policy_preprocessor",
        "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}},
            {"registry_name": "normalizer_processor", "config": {
                "eps": 1e-8, "features": features_json(f, &all), "norm_map": norm_map},
             "state_file": PREPROCESSOR_STATE},
        ]
    });
    let post = json!({
        "name": "policy_postprocessor",
        "steps": [
            {"registry_name": "unnormalizer_processor", "config": {
                "eps": 1e-8, "features": features_json(f, &[&action]), "norm_map": norm_map},
             "state_file": POSTPROCESSOR_STATE},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}},
        ]
    });
    write_json(&dir.join("policy_preprocessor.json"), &pre)?;
    write_json(&dir.join("policy_postprocessor.json"), &post)?;
    let all_stats = stats_tensors(f);
    write_safetensors_f32(&dir.join(PREPROCESSOR_STATE), &all_stats, None)?;
    let action_stats: Named = all_stats
        .into_iter()
        .filter(|(k, _)| k.starts_with("action."))
        .collect();
    write_safetensors_f32(&dir.join(POSTPROCESSOR_STATE), &action_stats, None)?;
    let readable: BTreeMap<&String, Value> = f
        .stats
        .iter()
        .map(|(k, s)| {
            (
                k,
                json!({"mean": s.mean, "std": s.std, "min": s.min, "max": s.max, "shape": s.shape}),
            )
        })
        .collect();
    write_json(&dir.join("stats.json"), &json!(readable))
}

/// Everything a checkpoint holds.
pub struct CheckpointParts<'a> {
    pub model: &'a Act,
    pub config: &'a ActConfig,
    pub features: &'a PolicyFeatures,
    pub train: &'a TrainConfig,
    pub optim: &'a AdamW,
    pub state: &'a TrainingState,
}

/// Writes `root/<step:06>` atomically and points `root/last` at it. Returns the directory.
pub fn save(root: &Path, p: &CheckpointParts) -> Result<PathBuf, TrainError> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let name = format!("{:06}", p.state.step);
    let tmp = root.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    if let Err(e) = write_parts(&tmp, p) {
        // A full disk, most often: the half-written copy goes (it would hold the space the next
        // try needs); the checkpoints before it and `last` are untouched.
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let dst = root.join(&name);
    if dst.exists() {
        // A rerun of the same step replaces it: move the old one aside first.
        let old = root.join(format!(".{name}.old"));
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(&dst, &old).map_err(io(&dst))?;
        std::fs::rename(&tmp, &dst).map_err(io(&dst))?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&tmp, &dst).map_err(io(&dst))?;
    }
    point_last(root, &name)?;
    Ok(dst)
}

/// Every file of a checkpoint, into the directory `dir`.
fn write_parts(dir: &Path, p: &CheckpointParts) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir.join("training_state")).map_err(io(dir))?;
    write_json(
        &dir.join("config.json"),
        &lerobot_config(p.config, p.features, p.train),
    )?;
    p.model.save_lerobot(&dir.join("model.safetensors"))?;
    write_processors(dir, p.features)?;
    let toml = p.train.to_toml()?;
    let path = dir.join("train_config.toml");
    std::fs::write(&path, toml).map_err(io(&path))?;
    p.optim
        .save(&dir.join("training_state/optimizer.safetensors"))?;
    write_json(
        &dir.join("training_state/state.json"),
        &serde_json::to_value(p.state).map_err(|e| TrainError::State(e.to_string()))?,
    )
}

fn point_last(root: &Path, name: &str) -> Result<(), TrainError> {
    let link = root.join("last");
    let tmp = root.join(".last.tmp");
    let _ = std::fs::remove_file(&tmp);
    #[cfg(unix)]
    std::os::unix::fs::symlink(name, &tmp).map_err(io(&tmp))?;
    #[cfg(not(unix))]
    std::fs::write(&tmp, name).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &link).map_err(io(&link))
}

/// Removes all but the newest `keep` + 1 checkpoints (keep 0: remove none).
pub fn prune(root: &Path, keep: usize) -> Result<(), TrainError> {
    if keep == 0 {
        return Ok(());
    }
    let mut steps: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(io(root))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.len() == 6 && n.bytes().all(|b| b.is_ascii_digit()))
        })
        .collect();
    steps.sort();
    let n = steps.len().saturating_sub(keep + 1);
    for p in &steps[..n] {
        std::fs::remove_dir_all(p).map_err(io(p))?;
    }
    Ok(())
}

/// A checkpoint directory from what the user named: the checkpoint itself, a `checkpoints/`
/// folder, or a run directory (its `checkpoints/last`).
pub fn resolve(path: &Path) -> Result<PathBuf, TrainError> {
    for c in [
        path.to_path_buf(),
        path.join("last"),
        path.join("checkpoints/last"),
    ] {
        if c.join("training_state/state.json").is_file() {
            return std::fs::canonicalize(&c).map_err(io(&c));
        }
    }
    Err(TrainError::Invalid(format!(
        "{}: not a checkpoint (no training_state/state.json there, nor under last/ or checkpoints/last/)",
        path.display()
    )))
}

pub fn read_state(ckpt: &Path) -> Result<TrainingState, TrainError> {
    let p = ckpt.join("training_state/state.json");
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    serde_json::from_str(&text).map_err(|e| TrainError::State(format!("{}: {e}", p.display())))
}

/// Copies the files LeRobot loads into `out` (written in a temporary directory, then renamed).
pub fn export_lerobot(ckpt: &Path, out: &Path) -> Result<(), TrainError> {
    let parent = act_data::error::create_parent(out)?;
    if out.exists() {
        return Err(TrainError::Invalid(format!(
            "{}: exists; export writes a new directory",
            out.display()
        )));
    }
    let tmp = parent.join(format!(
        ".{}.tmp",
        out.file_name().and_then(|n| n.to_str()).unwrap_or("export")
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    for f in LEROBOT_FILES {
        let src = ckpt.join(f);
        std::fs::copy(&src, tmp.join(f)).map_err(io(&src))?;
    }
    std::fs::rename(&tmp, out).map_err(io(out))
}
