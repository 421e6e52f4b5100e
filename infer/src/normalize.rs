//! LeRobot's normalizer and unnormalizer processors: per feature MEAN_STD `(x - mean) / (std + eps)`
//! (inverse `x * std + mean`), MIN_MAX to [-1, 1] (a zero range replaced by eps), or IDENTITY. A
//! feature whose mode needs statistics that the checkpoint lacks is an error at load, never a
//! silent pass-through (LeRobot passes such features through unchanged).

use std::collections::BTreeMap;
use std::path::Path;

use crate::{InferError, ckpt_err};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Identity,
    MeanStd,
    MinMax,
}

impl Mode {
    pub fn parse(s: &str, path: &Path) -> Result<Self, InferError> {
        match s {
            "IDENTITY" => Ok(Mode::Identity),
            "MEAN_STD" => Ok(Mode::MeanStd),
            "MIN_MAX" => Ok(Mode::MinMax),
            other => Err(ckpt_err(
                path,
                format!(
                    "normalization mode `{other}` is not supported (MEAN_STD, MIN_MAX, IDENTITY)"
                ),
            )),
        }
    }
}

/// One feature's transform: `y = x * scale + shift` elementwise (channel-wise for images).
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl Affine {
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
            shift: vec![0.0; dim],
        }
    }

    pub fn apply(&self, x: &mut [f32]) {
        let n = self.scale.len();
        for (i, v) in x.iter_mut().enumerate() {
            *v = *v * self.scale[i % n] + self.shift[i % n];
        }
    }

    /// Channel-wise over CHW images (one, or a batch of them back to back).
    pub fn apply_chw(&self, x: &mut [f32], plane: usize) {
        let n = self.scale.len();
        for (c, chunk) in x.chunks_mut(plane).enumerate() {
            let (s, b) = (self.scale[c % n], self.shift[c % n]);
            chunk.iter_mut().for_each(|v| *v = *v * s + b);
        }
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

/// `max - min`, with a zero range replaced by eps as LeRobot does.
fn min_max_range(lo: &[f32], hi: &[f32], eps: f32) -> Vec<f32> {
    lo.iter()
        .zip(hi)
        .map(|(l, h)| if h - l == 0.0 { eps } else { h - l })
        .collect()
}

/// The forward (normalize) transform of `key`, from its stats.
pub fn normalizer(
    stats: &BTreeMap<String, Vec<f32>>,
    key: &str,
    mode: Mode,
    eps: f32,
    dim: usize,
    path: &Path,
) -> Result<Affine, InferError> {
    let get = |name: &str| stat(stats, key, name, mode, dim, path);
    Ok(match mode {
        Mode::Identity => Affine::identity(dim),
        Mode::MeanStd => {
            let (mean, std) = (get("mean")?, get("std")?);
            let scale: Vec<f32> = std.iter().map(|s| 1.0 / (s + eps)).collect();
            let shift = mean.iter().zip(&scale).map(|(m, s)| -m * s).collect();
            Affine { scale, shift }
        }
        Mode::MinMax => {
            let (lo, hi) = (get("min")?, get("max")?);
            let range = min_max_range(lo, hi, eps);
            let scale: Vec<f32> = range.iter().map(|r| 2.0 / r).collect();
            let shift = lo.iter().zip(&scale).map(|(l, s)| -l * s - 1.0).collect();
            Affine { scale, shift }
        }
    })
}

/// The inverse (unnormalize) transform of `key`: MEAN_STD `x * std + mean`, MIN_MAX
/// `(x + 1) / 2 * range + min`.
pub fn unnormalizer(
    stats: &BTreeMap<String, Vec<f32>>,
    key: &str,
    mode: Mode,
    eps: f32,
    dim: usize,
    path: &Path,
) -> Result<Affine, InferError> {
    let get = |name: &str| stat(stats, key, name, mode, dim, path);
    Ok(match mode {
        Mode::Identity => Affine::identity(dim),
        Mode::MeanStd => Affine {
            scale: get("std")?.clone(),
            shift: get("mean")?.clone(),
        },
        Mode::MinMax => {
            let (lo, hi) = (get("min")?, get("max")?);
            let range = min_max_range(lo, hi, eps);
            Affine {
                scale: range.iter().map(|r| r / 2.0).collect(),
                shift: lo.iter().zip(&range).map(|(l, r)| l + r / 2.0).collect(),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apply_chw_covers_a_batch_of_images() {
        let a = Affine {
            scale: vec![1.0, 2.0, 3.0],
            shift: vec![0.0; 3],
        };
        // Two 1x2 RGB images back to back, planes of 2.
        let mut x = vec![1.0; 12];
        a.apply_chw(&mut x, 2);
        assert_eq!(x, [1., 1., 2., 2., 3., 3., 1., 1., 2., 2., 3., 3.]);
    }
}
