//! `act-train doctor`: the ACT guide's table of how ACT fails in practice, turned into checks on
//! a policy and its data. Each check has the guide's symptom as its message and says what to
//! change.
//!
//! The checks run on N evenly spaced dataset frames (index round(i·(L−1)/(N−1))), each with its
//! action chunk padded and masked as in training, on the CPU with no dropout:
//! - `kl`: the CVAE posterior's KL to N(0, I) in nats, summed over the latent and averaged over
//!   the frames (LeRobot's `mean_kld`), inside the guide's band [0.5, 5];
//! - `action_spread`: how much the policy's first action varies across the frames against how
//!   much the dataset's does (per dimension std ratio, averaged): a policy that outputs
//!   near-constant actions fails;
//! - `input_use.<feature>`: how much the chunks change when that one input comes from another
//!   frame, relative to how much the chunks differ across frames: an input the policy ignores
//!   warns;
//! - `dataset_size`: the guide's "too few demonstrations";
//! - for a run directory, `val_loss` (the held-out L1 rising while the training loss falls) and
//!   `undertrained` (the training loss still falling steeply at the end).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_data::LeRobotDataset;
use act_data::chunk::ChunkConfig;
use act_data::sample::{DirectFrames, HostData, build_sample};
use act_infer::Policy;
use act_infer::checkpoint::{ENV_STATE, STATE};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use serde::Serialize;

use crate::TrainError;
use crate::metrics::{self, Record};

/// Frames examined unless told otherwise.
pub const DEFAULT_FRAMES: usize = 256;
/// The guide's healthy KL band, in nats.
pub const KL_BAND: [f64; 2] = [0.5, 5.0];
/// `action_spread` below this fails ("the policy outputs near-constant actions"), below
/// [`SPREAD_WARN`] warns.
pub const SPREAD_FAIL: f64 = 0.1;
pub const SPREAD_WARN: f64 = 0.3;
/// `input_use` below this warns: swapping the input for another frame's moves the chunks by
/// under 5% of what a whole other frame does. A blinded input (a zeroed projection) gives 0.
pub const INPUT_USE_WARN: f64 = 0.05;
/// The guide's "too few demonstrations".
pub const MIN_EPISODES: usize = 30;
/// `undertrained` warns when the training loss fell by more than this share over the run's
/// last tenth of steps.
pub const STILL_FALLING: f64 = 0.05;
/// Frames per forward pass.
const BATCH: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    Warn,
    Fail,
}

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub check: String,
    pub status: Status,
    pub value: Option<f64>,
    pub message: String,
}

impl Check {
    fn new(check: impl Into<String>, status: Status, value: Option<f64>, message: String) -> Self {
        Self {
            check: check.into(),
            status,
            value,
            message,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub checks: Vec<Check>,
    /// The dataset frames examined.
    pub frames: Vec<usize>,
}

impl Report {
    pub fn failed(&self) -> bool {
        self.checks.iter().any(|c| c.status == Status::Fail)
    }

    pub fn check(&self, name: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.check == name)
    }

    /// One line a check: status, name, value, message.
    pub fn text(&self) -> String {
        let mut s = format!("act-train doctor: {} frames\n", self.frames.len());
        for c in &self.checks {
            let status = match c.status {
                Status::Ok => "ok",
                Status::Warn => "WARN",
                Status::Fail => "FAIL",
            };
            let value = c.value.map_or("-".to_string(), |v| format!("{v:.3}"));
            s += &format!("{status:<5} {:<40} {value:>9}  {}\n", c.check, c.message);
        }
        s
    }
}

/// The frames examined: `n` evenly spaced of `len`, both ends included; all when `len <= n`.
pub fn frame_indices(len: usize, n: usize) -> Vec<usize> {
    match (len, n) {
        (0, _) | (_, 0) => Vec::new(),
        _ if len <= n => (0..len).collect(),
        (_, 1) => vec![0],
        _ => (0..n)
            .map(|i| ((i * (len - 1)) as f64 / (n - 1) as f64).round() as usize)
            .collect(),
    }
}

/// One frame as training sees it: the inputs in robot units (images in [0, 1], kept as bytes),
/// and its chunk.
struct Frame {
    vectors: BTreeMap<String, Vec<f32>>,
    images: BTreeMap<String, Vec<u8>>,
    action: Vec<f32>,
    is_pad: Vec<bool>,
}

/// The frames, loaded once.
struct Frames {
    frames: Vec<Frame>,
    /// Input keys with their per-frame shape.
    shapes: BTreeMap<String, Vec<usize>>,
    chunk: usize,
    action_dim: usize,
}

impl Frames {
    fn load(policy: &Policy, ds: &LeRobotDataset, idx: &[usize]) -> Result<Self, TrainError> {
        let c = &policy.config;
        let cfg = ChunkConfig {
            chunk_size: c.chunk_size,
            n_obs_steps: 1,
        };
        // Frames at the policy's camera size, resized as training's frame cache resizes them
        // (a recipe's `dataset.image_size`).
        let mut sizes = policy.cameras().iter().map(|(_, [_, h, w])| (*h, *w));
        let size = sizes.next().filter(|s| sizes.all(|o| o == *s));
        let src = DirectFrames::new(ds, size);
        let mut keys: Vec<(String, Vec<usize>)> = Vec::new();
        if let Some(d) = c.features.state_dim {
            keys.push((STATE.into(), vec![d]));
        }
        if let Some(d) = c.features.env_state_dim {
            keys.push((ENV_STATE.into(), vec![d]));
        }
        for (k, chw) in policy.cameras() {
            keys.push((k.clone(), chw.to_vec()));
        }
        let mut frames = Vec::new();
        for &i in idx {
            let s = build_sample(ds, &src, i, &cfg)?;
            let get = |key: &str| {
                s.get(key).ok_or_else(|| {
                    TrainError::Invalid(format!(
                        "{}: frame {i} has no `{key}`, which the policy reads",
                        ds.root.display()
                    ))
                })
            };
            let mut f = Frame {
                vectors: BTreeMap::new(),
                images: BTreeMap::new(),
                action: Vec::new(),
                is_pad: Vec::new(),
            };
            for (key, shape) in &keys {
                let t = get(key)?;
                if t.shape != *shape {
                    return Err(TrainError::Invalid(format!(
                        "{}: `{key}` is {:?} in the dataset, the policy reads {shape:?}",
                        ds.root.display(),
                        t.shape
                    )));
                }
                let HostData::F32(v) = &t.data else {
                    return Err(TrainError::Invalid(format!("`{key}` is not float")));
                };
                if key.starts_with("observation.images.") {
                    let bytes = v.iter().map(|x| (x * 255.0).round() as u8).collect();
                    f.images.insert(key.clone(), bytes);
                } else {
                    f.vectors.insert(key.clone(), v.clone());
                }
            }
            let (a, pad) = (get("action")?, get("action_is_pad")?);
            match (&a.data, &pad.data) {
                (HostData::F32(a), HostData::Bool(p)) => {
                    f.action = a.clone();
                    f.is_pad = p.clone();
                }
                _ => return Err(TrainError::Invalid("`action` is not float".into())),
            }
            frames.push(f);
        }
        Ok(Self {
            frames,
            shapes: keys.into_iter().collect(),
            chunk: c.chunk_size,
            action_dim: c.features.action_dim,
        })
    }

    /// The batch of `rows` under LeRobot's key names, with `swap`'s feature taken from the
    /// frames it names instead.
    fn batch(
        &self,
        rows: &[usize],
        swap: Option<(&str, &[usize])>,
    ) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
        let mut out = BTreeMap::new();
        for (key, shape) in &self.shapes {
            let mut v = Vec::new();
            for (j, &r) in rows.iter().enumerate() {
                let r = match swap {
                    Some((k, from)) if k == key => from[j],
                    _ => r,
                };
                let f = &self.frames[r];
                match f.vectors.get(key) {
                    Some(x) => v.extend_from_slice(x),
                    None => v.extend(f.images[key].iter().map(|&b| b as f32 / 255.0)),
                }
            }
            let mut s = vec![rows.len()];
            s.extend_from_slice(shape);
            out.insert(key.clone(), (s, v));
        }
        out
    }

    /// Every frame's predicted chunk (robot units), with `feature` taken from `from[i]` for
    /// frame `i` when given.
    fn predict(
        &self,
        policy: &Policy,
        swap: Option<(&str, &[usize])>,
    ) -> Result<Vec<Vec<f32>>, TrainError> {
        let n = self.frames.len();
        let mut out = Vec::with_capacity(n);
        for start in (0..n).step_by(BATCH) {
            let rows: Vec<usize> = (start..(start + BATCH).min(n)).collect();
            let swap = swap.map(|(k, from)| (k, &from[start..start + rows.len()]));
            let (_, v) = policy.predict_batch(&self.batch(&rows, swap))?;
            let per = self.chunk * self.action_dim;
            out.extend(v.chunks(per).map(<[f32]>::to_vec));
        }
        Ok(out)
    }

    /// LeRobot's `mean_kld` over the frames; None without a VAE encoder.
    fn mean_kl(&self, policy: &Policy, device: &Device) -> Result<Option<f64>, TrainError> {
        let Some(vae) = policy.model.vae.as_ref() else {
            return Ok(None);
        };
        let n = self.frames.len();
        let (c, a) = (self.chunk, self.action_dim);
        let mut total = 0f64;
        for start in (0..n).step_by(BATCH) {
            let rows: Vec<usize> = (start..(start + BATCH).min(n)).collect();
            let b = rows.len();
            let input = policy.input_from_batch(&self.batch(&rows, None))?;
            let mut action: Vec<f32> = rows
                .iter()
                .flat_map(|&r| self.frames[r].action.clone())
                .collect();
            policy.normalize_action(&mut action);
            let pad: Vec<bool> = rows
                .iter()
                .flat_map(|&r| self.frames[r].is_pad.clone())
                .collect();
            let action = Tensor::<3>::from_data(TensorData::new(action, [b, c, a]), device);
            let pad = Tensor::<2, Bool>::from_data(TensorData::new(pad, [b, c]), device);
            let latent = vae.forward(input.state.as_ref(), action, pad);
            let kl = act_model::loss::kl_divergence(&latent)
                .into_data()
                .try_into_vec::<f32>()
                .map_err(|e| TrainError::Invalid(format!("{e:?}")))?;
            // The batch's mean, weighted by its frames.
            total += kl.first().copied().unwrap_or(f32::NAN) as f64 * b as f64;
        }
        Ok(Some(total / n.max(1) as f64))
    }
}

fn std_per_dim(rows: &[&[f32]], dim: usize) -> Vec<f64> {
    let n = rows.len().max(1) as f64;
    (0..dim)
        .map(|j| {
            let mean = rows.iter().map(|r| r[j] as f64).sum::<f64>() / n;
            (rows
                .iter()
                .map(|r| (r[j] as f64 - mean).powi(2))
                .sum::<f64>()
                / n)
                .sqrt()
        })
        .collect()
}

/// Chunks in the policy's normalized action units, where their distances are compared.
fn normalized(policy: &Policy, chunks: &[Vec<f32>]) -> Vec<Vec<f32>> {
    chunks
        .iter()
        .map(|c| {
            let mut c = c.clone();
            policy.normalize_action(&mut c);
            c
        })
        .collect()
}

/// Mean absolute difference of two chunks.
fn chunk_distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs() as f64)
        .sum::<f64>()
        / a.len().max(1) as f64
}

/// The checks on a checkpoint (act-rs's or LeRobot's) and a dataset.
pub fn examine(ckpt: &Path, dataset: &Path, n_frames: usize) -> Result<Report, TrainError> {
    let device = Device::flex();
    let policy = Policy::load_with(ckpt, &device, false)?;
    let ds = LeRobotDataset::open(dataset)?;
    let idx = frame_indices(ds.num_frames(), n_frames);
    if idx.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{}: no frames to examine",
            dataset.display()
        )));
    }
    let frames = Frames::load(&policy, &ds, &idx)?;
    let mut checks = Vec::new();

    checks.push(match frames.mean_kl(&policy, &device)? {
        None => Check::new(
            "kl",
            Status::Ok,
            None,
            "the policy has no VAE encoder (use_vae = false)".into(),
        ),
        Some(kl) if kl < KL_BAND[0] => Check::new(
            "kl",
            Status::Warn,
            Some(kl),
            format!(
                "KL {kl:.3} nats, under the guide's band [0.5, 5]: the latent carries nothing (posterior collapse); lower kl_weight"
            ),
        ),
        Some(kl) if kl > KL_BAND[1] => Check::new(
            "kl",
            Status::Warn,
            Some(kl),
            format!(
                "KL {kl:.3} nats, above the guide's band [0.5, 5]: the decoder leans on z, which is zero at inference; raise kl_weight"
            ),
        ),
        Some(kl) => Check::new(
            "kl",
            Status::Ok,
            Some(kl),
            format!("KL {kl:.3} nats, inside the guide's band [0.5, 5]"),
        ),
    });

    let chunks = frames.predict(&policy, None)?;
    let a = frames.action_dim;
    let first: Vec<&[f32]> = chunks.iter().map(|c| &c[..a]).collect();
    let data: Vec<&[f32]> = frames.frames.iter().map(|f| &f.action[..a]).collect();
    let (sp, sd) = (std_per_dim(&first, a), std_per_dim(&data, a));
    let ratios: Vec<f64> = sp
        .iter()
        .zip(&sd)
        .filter(|(_, d)| **d > 1e-6)
        .map(|(p, d)| p / d)
        .collect();
    checks.push(if ratios.is_empty() || frames.frames.len() < 2 {
        Check::new(
            "action_spread",
            Status::Ok,
            None,
            "the dataset's actions do not vary over these frames".into(),
        )
    } else {
        let r = ratios.iter().sum::<f64>() / ratios.len() as f64;
        let (status, what) = if r < SPREAD_FAIL {
            (
                Status::Fail,
                "the policy outputs near-constant actions: check the normalization stats, the learning rate and that the loss fell",
            )
        } else if r < SPREAD_WARN {
            (
                Status::Warn,
                "the policy's actions vary far less than the data's: it may be averaging the demonstrations (undertrained, or the inputs do not tell the frames apart)",
            )
        } else {
            (Status::Ok, "the policy's actions vary as the data's do")
        };
        Check::new(
            "action_spread",
            status,
            Some(r),
            format!("first actions' std {r:.3} of the dataset's: {what}"),
        )
    });

    // A fixed derangement: each frame takes the input of the frame half the set away.
    let n = frames.frames.len();
    let from: Vec<usize> = (0..n).map(|i| (i + n / 2) % n).collect();
    let units = normalized(&policy, &chunks);
    let baseline: f64 = (0..n)
        .map(|i| chunk_distance(&units[i], &units[from[i]]))
        .sum::<f64>()
        / n as f64;
    for key in frames.shapes.keys() {
        let name = format!("input_use.{key}");
        if n < 2 || baseline <= 0.0 {
            checks.push(Check::new(
                name,
                Status::Ok,
                None,
                "the chunks do not differ across these frames; nothing to compare".into(),
            ));
            continue;
        }
        let swapped = normalized(&policy, &frames.predict(&policy, Some((key, &from)))?);
        let change = (0..n)
            .map(|i| chunk_distance(&units[i], &swapped[i]))
            .sum::<f64>()
            / n as f64;
        let r = change / baseline;
        checks.push(if r < INPUT_USE_WARN {
            Check::new(
                name,
                Status::Warn,
                Some(r),
                format!(
                    "`{key}` taken from another frame moves the chunks by {:.1}% of what a whole other frame does: the policy ignores it (a camera it does not look at trains to a poor deployment; check the input's normalization and that it varies)",
                    r * 100.0
                ),
            )
        } else {
            Check::new(
                name,
                Status::Ok,
                Some(r),
                format!(
                    "`{key}` from another frame moves the chunks by {:.1}% of a whole other frame",
                    r * 100.0
                ),
            )
        });
    }

    let episodes = ds.episodes.len();
    checks.push(if episodes < MIN_EPISODES {
        Check::new(
            "dataset_size",
            Status::Warn,
            Some(episodes as f64),
            format!(
                "{episodes} episodes, under the guide's {MIN_EPISODES}: too few demonstrations, results will be inconsistent between evaluation runs; record more"
            ),
        )
    } else {
        Check::new(
            "dataset_size",
            Status::Ok,
            Some(episodes as f64),
            format!("{episodes} episodes"),
        )
    });
    Ok(Report {
        checks,
        frames: idx,
    })
}

/// The checks on a run directory: its last checkpoint on its dataset, and its metrics.
pub fn examine_run(run: &Path, n_frames: usize) -> Result<Report, TrainError> {
    let ckpt = crate::checkpoint::resolve(run)?;
    let cfg_path = ckpt.join("train_config.toml");
    let cfg = crate::config::TrainConfig::load(&cfg_path, &[])?;
    let dataset: PathBuf = cfg.dataset.path.clone();
    let mut report = examine(&ckpt, &dataset, n_frames)?;
    let metrics_path = run.join("metrics.jsonl");
    let records = metrics::read(&metrics_path)?;
    report.checks.extend(training_checks(&records));
    Ok(report)
}

/// [`examine_run`] with its report written to `RUN/doctor.json` (what act-train does at the end
/// of a run).
pub fn write_run_report(run: &Path, n_frames: usize) -> Result<Report, TrainError> {
    let report = examine_run(run, n_frames)?;
    let json =
        serde_json::to_string_pretty(&report).map_err(|e| TrainError::Invalid(e.to_string()))?;
    act_data::error::write_atomic(&run.join("doctor.json"), json.as_bytes())?;
    Ok(report)
}

/// The message for a KL that stayed outside the guide's band during training.
pub fn kl_drift_message(kl: f64, since: u64, step: u64) -> String {
    let side = if kl < KL_BAND[0] {
        "under the band: the latent carries nothing (posterior collapse); lower kl_weight"
    } else {
        "above the band: the decoder leans on z, which is zero at inference; raise kl_weight"
    };
    format!(
        "the KL has stayed outside the guide's band [0.5, 5] nats from step {since} to {step} (now {kl:.3}), {side}"
    )
}

/// `val_loss` and `undertrained` from a run's metrics.
pub fn training_checks(records: &[Record]) -> Vec<Check> {
    let train: Vec<&Record> = records.iter().filter(|r| r.split == "train").collect();
    let val: Vec<&Record> = records.iter().filter(|r| r.split == "val").collect();
    let last_step = train.last().map_or(0, |r| r.step);
    let mean = |rs: &[&Record]| rs.iter().map(|r| r.loss).sum::<f64>() / rs.len().max(1) as f64;
    let mut out = Vec::new();

    let quarter = last_step - last_step / 4;
    let late_val: Vec<&&Record> = val.iter().filter(|r| r.step >= quarter).collect();
    let late_train: Vec<&Record> = train
        .iter()
        .filter(|r| r.step >= quarter)
        .copied()
        .collect();
    out.push(if val.is_empty() {
        Check::new(
            "val_loss",
            Status::Ok,
            None,
            "no held-out episodes: set dataset.val_fraction to see overfitting".into(),
        )
    } else if late_val.len() < 2 || late_train.len() < 2 {
        Check::new(
            "val_loss",
            Status::Ok,
            late_val.last().map(|r| r.l1),
            "too few evaluations in the last quarter to see a trend".into(),
        )
    } else {
        let (v0, v1) = (late_val[0].l1, late_val[late_val.len() - 1].l1);
        let half = late_train.len() / 2;
        let (t0, t1) = (mean(&late_train[..half]), mean(&late_train[half..]));
        if v1 > v0 && t1 < t0 {
            Check::new(
                "val_loss",
                Status::Warn,
                Some(v1),
                format!(
                    "the held-out L1 rose from {v0:.4} to {v1:.4} over the last quarter while the training loss fell: overfitting; stop earlier, add demonstrations or augment"
                ),
            )
        } else {
            Check::new(
                "val_loss",
                Status::Ok,
                Some(v1),
                format!("held-out L1 {v0:.4} to {v1:.4} over the last quarter"),
            )
        }
    });

    let tenth = (train.len() / 10).max(1);
    out.push(if train.len() < 2 * tenth || train.len() < 4 {
        Check::new(
            "undertrained",
            Status::Ok,
            None,
            "too few logged steps to see a trend".into(),
        )
    } else {
        let (prev, last) = (
            mean(&train[train.len() - 2 * tenth..train.len() - tenth]),
            mean(&train[train.len() - tenth..]),
        );
        let drop = (prev - last) / prev.abs().max(1e-12);
        if drop > STILL_FALLING {
            Check::new(
                "undertrained",
                Status::Warn,
                Some(drop),
                format!(
                    "the training loss still fell {:.1}% over the last tenth of the run: train longer",
                    drop * 100.0
                ),
            )
        } else {
            Check::new(
                "undertrained",
                Status::Ok,
                Some(drop),
                format!(
                    "the training loss moved {:.1}% over the last tenth",
                    drop * 100.0
                ),
            )
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rule: round(i·(L−1)/(N−1)), both ends included, all frames when L ≤ N.
    #[test]
    fn frames_are_evenly_spaced_with_both_ends() {
        assert_eq!(frame_indices(10, 4), [0, 3, 6, 9]);
        assert_eq!(frame_indices(5, 256), [0, 1, 2, 3, 4]);
        assert_eq!(frame_indices(1000, 3), [0, 500, 999]);
        assert_eq!(frame_indices(7, 1), [0]);
        assert!(frame_indices(0, 4).is_empty());
    }

    fn rec(step: u64, split: &str, loss: f64, l1: f64) -> Record {
        Record {
            step,
            split: split.into(),
            loss,
            l1,
            ..Default::default()
        }
    }

    /// A held-out L1 that rises over the last quarter while the training loss falls warns; a
    /// loss still falling 20% over the last tenth is undertrained; a flat end is neither.
    #[test]
    fn overfitting_and_undertraining_are_seen_in_the_metrics() {
        let mut rs: Vec<Record> = (1..=100)
            .map(|s| rec(s, "train", 1.0 / s as f64, 0.0))
            .collect();
        rs.extend((1..=10).map(|k| {
            rec(
                10 * k,
                "val",
                0.0,
                if k < 8 { 0.5 } else { 0.4 + 0.1 * k as f64 },
            )
        }));
        let c = training_checks(&rs);
        assert_eq!(c[0].status, Status::Warn, "{c:?}");
        assert_eq!(c[1].status, Status::Warn, "{c:?}");
        let flat: Vec<Record> = (1..=100).map(|s| rec(s, "train", 0.3, 0.0)).collect();
        let c = training_checks(&flat);
        assert_eq!(
            (c[0].status, c[1].status),
            (Status::Ok, Status::Ok),
            "{c:?}"
        );
        assert_eq!(c[0].value, None);
    }
}
