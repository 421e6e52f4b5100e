//! LeRobot's normalizer and unnormalizer processors: per feature MEAN_STD `(x - mean) / (std + eps)`
//! (inverse `x * std + mean`), MIN_MAX to [-1, 1] (a zero range replaced by eps), or IDENTITY. A
//! feature whose mode needs statistics that the checkpoint lacks is an error at load, never a
//! silent pass-through (LeRobot passes such features through unchanged).

use std::collections::BTreeMap;
use std::path::Path;

use crate::{InferError, ckpt_err};

use act_model::normalize::StatsRef;
pub use act_model::normalize::{Affine, NormMode as Mode};

/// A processor config's mode name.
pub fn parse_mode(s: &str, path: &Path) -> Result<Mode, InferError> {
    match s {
        "IDENTITY" => Ok(Mode::Identity),
        "MEAN_STD" => Ok(Mode::MeanStd),
        "MIN_MAX" => Ok(Mode::MinMax),
        other => Err(ckpt_err(
            path,
            format!("normalization mode `{other}` is not supported (MEAN_STD, MIN_MAX, IDENTITY)"),
        )),
    }
}

/// Reads a processor's state file: flat `"<feature>.<stat>"` tensors.
pub fn read_stats(path: &Path) -> Result<BTreeMap<String, Vec<f32>>, InferError> {
    let named = act_model::weights::read_safetensors_f32(path)
        .map_err(|e| ckpt_err(path, e.to_string()))?;
    Ok(named.into_iter().map(|(k, (_, v))| (k, v)).collect())
}

/// `<key>.<stat>` with `dim` values, or an error naming the file, the statistic and the mode.
fn stat<'a>(
    stats: &'a BTreeMap<String, Vec<f32>>,
    key: &str,
    name: &str,
    mode: Mode,
    dim: usize,
    path: &Path,
) -> Result<&'a Vec<f32>, InferError> {
    let v = stats.get(&format!("{key}.{name}")).ok_or_else(|| {
        ckpt_err(
            path,
            format!("missing statistic `{key}.{name}` ({mode:?} normalization needs it)"),
        )
    })?;
    if v.len() != dim {
        return Err(ckpt_err(
            path,
            format!(
                "`{key}.{name}` has {} values, the feature needs {dim}",
                v.len()
            ),
        ));
    }
    Ok(v)
}

/// The statistics `mode` needs, each checked for presence and length.
pub fn stats_for<'a>(
    stats: &'a BTreeMap<String, Vec<f32>>,
    key: &str,
    mode: Mode,
    dim: usize,
    path: &Path,
) -> Result<StatsRef<'a>, InferError> {
    let get = |name: &str| stat(stats, key, name, mode, dim, path).map(Vec::as_slice);
    let (mut mean, mut std, mut min, mut max): (&[f32], &[f32], &[f32], &[f32]) =
        (&[], &[], &[], &[]);
    match mode {
        Mode::Identity => {}
        Mode::MeanStd => (mean, std) = (get("mean")?, get("std")?),
        Mode::MinMax => (min, max) = (get("min")?, get("max")?),
    }
    Ok(StatsRef {
        mean,
        std,
        min,
        max,
    })
}
