//! LeRobot's feature normalization (processor/normalize_processor.py), shared by training and the
//! runtime so the two cannot drift apart: per feature type a mode from the policy's
//! `normalization_mapping`; a type the mapping does not name is passed through unchanged
//! (IDENTITY), as LeRobot does. ACT's default mapping names VISUAL, STATE and ACTION, not ENV: by
//! default LeRobot trains ACT on the raw environment state.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    Identity,
    /// `(x - mean) / (std + eps)`.
    MeanStd,
    /// To [-1, 1]: `2 (x - min) / (max - min) - 1`, a zero range replaced by eps.
    MinMax,
}

/// The batch keys of the vector features (LeRobot's names).
pub const STATE: &str = "observation.state";
pub const ENV_STATE: &str = "observation.environment_state";
pub const ACTION: &str = "action";

/// The LeRobot feature type (`FeatureType`) of a batch key.
pub fn feature_type(key: &str) -> &'static str {
    match key {
        STATE => "STATE",
        ENV_STATE => "ENV",
        ACTION => "ACTION",
        _ => "VISUAL",
    }
}

/// ACT's default `normalization_mapping` (configuration_act.py).
pub fn default_mapping() -> BTreeMap<String, NormMode> {
    ["VISUAL", "STATE", "ACTION"]
        .into_iter()
        .map(|t| (t.to_string(), NormMode::MeanStd))
        .collect()
}

/// The mode `mapping` gives `key`'s type; IDENTITY when it names none.
pub fn mode_of(mapping: &BTreeMap<String, NormMode>, key: &str) -> NormMode {
    mapping
        .get(feature_type(key))
        .copied()
        .unwrap_or(NormMode::Identity)
}

/// One feature's statistics, `[D]` (or `[3]` channel-wise for images).
#[derive(Debug, Clone, Copy)]
pub struct StatsRef<'a> {
    pub mean: &'a [f32],
    pub std: &'a [f32],
    pub min: &'a [f32],
    pub max: &'a [f32],
}

/// One feature's transform, `y = (x - sub) * mul / div + add` elementwise (channel-wise for
/// images): with these four, each of LeRobot's modes is computed in LeRobot's order of operations,
/// to the bit.
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    pub sub: Vec<f32>,
    pub mul: Vec<f32>,
    pub div: Vec<f32>,
    pub add: Vec<f32>,
}

/// `max - min`, with a zero range replaced by eps as LeRobot does.
fn min_max_range(lo: &[f32], hi: &[f32], eps: f32) -> Vec<f32> {
    lo.iter()
        .zip(hi)
        .map(|(l, h)| if h - l == 0.0 { eps } else { h - l })
        .collect()
}

impl Affine {
    pub fn identity(dim: usize) -> Self {
        Self {
            sub: vec![0.0; dim],
            mul: vec![1.0; dim],
            div: vec![1.0; dim],
            add: vec![0.0; dim],
        }
    }

    /// The normalizer of a feature of `dim` values under `mode`.
    pub fn normalize(mode: NormMode, s: StatsRef<'_>, eps: f32, dim: usize) -> Self {
        let mut a = Self::identity(dim);
        match mode {
            NormMode::Identity => {}
            // (x - mean) / (std + eps)
            NormMode::MeanStd => {
                a.sub = s.mean.to_vec();
                a.div = s.std.iter().map(|v| v + eps).collect();
            }
            // 2 * (x - min) / range - 1
            NormMode::MinMax => {
                a.sub = s.min.to_vec();
                a.mul = vec![2.0; dim];
                a.div = min_max_range(s.min, s.max, eps);
                a.add = vec![-1.0; dim];
            }
        }
        a
    }

    /// The inverse: MEAN_STD `x * std + mean`, MIN_MAX `(x + 1) / 2 * range + min` (computed as
    /// `(x + 1) * range / 2 + min`: halving is exact, so the same float).
    pub fn unnormalize(mode: NormMode, s: StatsRef<'_>, eps: f32, dim: usize) -> Self {
        let mut a = Self::identity(dim);
        match mode {
            NormMode::Identity => {}
            NormMode::MeanStd => {
                a.mul = s.std.to_vec();
                a.add = s.mean.to_vec();
            }
            NormMode::MinMax => {
                a.sub = vec![-1.0; dim];
                a.mul = min_max_range(s.min, s.max, eps);
                a.div = vec![2.0; dim];
                a.add = s.min.to_vec();
            }
        }
        a
    }

    /// The transform that undoes this one: `x = (y - add) * div / mul + sub` (the normalizer of
    /// an unnormalizer; LeRobot's normalizer divides by `std + eps` where this divides by `std`,
    /// a difference of eps).
    pub fn inverse(&self) -> Self {
        Self {
            sub: self.add.clone(),
            mul: self.div.clone(),
            div: self.mul.clone(),
            add: self.sub.clone(),
        }
    }

    pub fn is_identity(&self) -> bool {
        *self == Self::identity(self.sub.len())
    }

    #[inline]
    fn at(&self, i: usize, x: f32) -> f32 {
        (x - self.sub[i]) * self.mul[i] / self.div[i] + self.add[i]
    }

    pub fn apply(&self, x: &mut [f32]) {
        let n = self.sub.len();
        for (i, v) in x.iter_mut().enumerate() {
            *v = self.at(i % n, *v);
        }
    }

    /// Channel-wise over CHW images (one, or a batch of them back to back).
    pub fn apply_chw(&self, x: &mut [f32], plane: usize) {
        let n = self.sub.len();
        for (c, chunk) in x.chunks_mut(plane).enumerate() {
            chunk.iter_mut().for_each(|v| *v = self.at(c % n, *v));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apply_chw_covers_a_batch_of_images() {
        let mut a = Affine::identity(3);
        a.mul = vec![1.0, 2.0, 3.0];
        // Two 1x2 RGB images back to back, planes of 2.
        let mut x = vec![1.0; 12];
        a.apply_chw(&mut x, 2);
        assert_eq!(x, [1., 1., 2., 2., 3., 3., 1., 1., 2., 2., 3., 3.]);
    }

    #[test]
    fn the_default_mapping_passes_the_environment_state_through() {
        let m = default_mapping();
        assert_eq!(mode_of(&m, ENV_STATE), NormMode::Identity);
        assert_eq!(mode_of(&m, STATE), NormMode::MeanStd);
        assert_eq!(mode_of(&m, "observation.images.top"), NormMode::MeanStd);
    }

    #[test]
    fn modes_invert() {
        let s = StatsRef {
            mean: &[1.0, -2.0],
            std: &[0.5, 4.0],
            min: &[0.0, 3.0],
            max: &[2.0, 3.0],
        };
        for mode in [NormMode::Identity, NormMode::MeanStd, NormMode::MinMax] {
            let (f, b) = (
                Affine::normalize(mode, s, 1e-8, 2),
                Affine::unnormalize(mode, s, 1e-8, 2),
            );
            let mut x = vec![1.5, 3.0];
            f.apply(&mut x);
            b.apply(&mut x);
            assert!(
                (x[0] - 1.5).abs() < 1e-5 && (x[1] - 3.0).abs() < 1e-5,
                "{mode:?} {x:?}"
            );
        }
        let mut x = vec![2.0, 3.0];
        Affine::normalize(NormMode::MinMax, s, 1e-8, 2).apply(&mut x);
        // The top of the range maps to 1; a zero range divides by eps (LeRobot's choice): -1.
        assert_eq!(x, [1.0, -1.0]);
    }
}
