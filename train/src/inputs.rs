//! From a dataset batch to the model's input: which features the policy reads, their statistics,
//! and their normalization, by LeRobot's rules (act_model::normalize): each feature type's mode
//! from `policy.normalization_mapping`, a type it leaves out passed through (ENV under ACT's
//! default), ImageNet's mean and std for images by default, as LeRobot trains.

use std::collections::BTreeMap;

use act_data::LeRobotDataset;
use act_data::batch::Batch;
use act_data::sample::HostData;
use act_model::normalize::{Affine, NormMode, StatsRef, feature_type, mode_of};
use act_model::{ActFeatures, ActInput};
use burn::tensor::{Device, Tensor, TensorData};

use crate::TrainError;
use crate::config::DatasetConfig;

pub use act_model::normalize::{ACTION, ENV_STATE, STATE};
pub const ACTION_IS_PAD: &str = "action_is_pad";
/// LeRobot's normalizer epsilon.
pub const EPS: f32 = 1e-8;
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One feature's statistics as the policy's processors store them.
#[derive(Debug, Clone, PartialEq)]
pub struct Stat {
    /// `[D]` for vectors, `[3, 1, 1]` for cameras.
    pub shape: Vec<usize>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl Stat {
    pub fn view(&self) -> StatsRef<'_> {
        StatsRef {
            mean: &self.mean,
            std: &self.std,
            min: &self.min,
            max: &self.max,
        }
    }
}

/// What the policy reads and predicts, with the statistics it normalizes by.
#[derive(Debug, Clone)]
pub struct PolicyFeatures {
    pub act: ActFeatures,
    /// Camera keys with the (C, H, W) the policy sees.
    pub cameras: Vec<(String, [usize; 3])>,
    /// By feature key (state, env state, cameras, action).
    pub stats: BTreeMap<String, Stat>,
    /// `policy.normalization_mapping`: the mode of each feature type.
    pub norm_map: BTreeMap<String, NormMode>,
    /// The normalizer of each feature key, from `stats` under `norm_map`.
    pub norms: BTreeMap<String, Affine>,
}

impl PolicyFeatures {
    pub fn from_dataset(
        ds: &LeRobotDataset,
        cfg: &DatasetConfig,
        norm_map: &BTreeMap<String, NormMode>,
    ) -> Result<Self, TrainError> {
        let stats_path = ds.root.join("meta/stats.json");
        let ds_stats = ds.stats.as_ref().ok_or_else(|| {
            TrainError::Invalid(format!(
                "{}: missing; training normalizes with the dataset's statistics (`act-data stats {}` writes them)",
                stats_path.display(),
                ds.root.display()
            ))
        })?;
        let numeric_dim = |key: &str| ds.numeric.get(key).map(|c| c.dim);
        let action_dim = numeric_dim(ACTION).ok_or_else(|| {
            TrainError::Invalid(format!(
                "{}: the dataset has no `action` feature",
                ds.root.join("meta/info.json").display()
            ))
        })?;
        let state_dim = numeric_dim(STATE).filter(|_| cfg.use_state);
        let env_state_dim = numeric_dim(ENV_STATE).filter(|_| cfg.use_env_state);
        let all_cams = ds.camera_keys();
        let cams = cfg.cameras.clone().unwrap_or_else(|| all_cams.clone());
        let mut cameras = Vec::new();
        for key in &cams {
            let f = ds
                .info
                .features
                .get(key)
                .filter(|f| f.dtype.is_visual())
                .ok_or_else(|| {
                    TrainError::Invalid(format!(
                        "dataset.cameras: `{key}` is not a camera of {} (cameras: {all_cams:?})",
                        ds.root.display()
                    ))
                })?;
            let (h, w, _) = f.hwc().unwrap_or((0, 0, 0));
            let [h, w] = cfg.image_size.unwrap_or([h, w]);
            cameras.push((key.clone(), [3, h, w]));
        }
        if cameras.is_empty() && env_state_dim.is_none() {
            return Err(TrainError::Invalid(format!(
                "ACT needs at least one camera or `{ENV_STATE}`; {} gives neither with this config",
                ds.root.display()
            )));
        }
        let get = |key: &str| -> Result<Stat, TrainError> {
            let s = ds_stats.0.get(key).ok_or_else(|| {
                TrainError::Invalid(format!(
                    "{}: no statistics for `{key}`, which the policy normalizes",
                    stats_path.display()
                ))
            })?;
            let v = |x: &[f64], what: &str| -> Result<Vec<f32>, TrainError> {
                if let Some(p) = x.iter().position(|v| !v.is_finite()) {
                    return Err(TrainError::Invalid(format!(
                        "{}: `{key}.{what}`[{p}] is {}",
                        stats_path.display(),
                        x[p]
                    )));
                }
                Ok(x.iter().map(|&v| v as f32).collect())
            };
            Ok(Stat {
                shape: s.shape.clone(),
                mean: v(&s.mean, "mean")?,
                std: v(&s.std, "std")?,
                min: v(&s.min, "min")?,
                max: v(&s.max, "max")?,
            })
        };
        let mut stats = BTreeMap::new();
        for key in [
            Some(ACTION),
            state_dim.map(|_| STATE),
            env_state_dim.map(|_| ENV_STATE),
        ]
        .into_iter()
        .flatten()
        {
            let mut s = get(key)?;
            let floor = cfg.min_std as f32;
            s.std.iter_mut().for_each(|x| *x = x.max(floor));
            let dim = ds.numeric[key].dim;
            if s.mean.len() != dim || s.std.len() != dim {
                return Err(TrainError::Invalid(format!(
                    "{}: `{key}` statistics have {} values, the feature {dim}",
                    stats_path.display(),
                    s.mean.len()
                )));
            }
            stats.insert(key.to_string(), s);
        }
        for (key, _) in &cameras {
            let s = if cfg.use_imagenet_stats {
                // LeRobot replaces mean and std with ImageNet's and keeps the dataset's min/max.
                let base = get(key).ok();
                Stat {
                    shape: vec![3, 1, 1],
                    mean: IMAGENET_MEAN.to_vec(),
                    std: IMAGENET_STD.to_vec(),
                    min: base.as_ref().map_or(vec![0.0; 3], |b| b.min.clone()),
                    max: base.as_ref().map_or(vec![1.0; 3], |b| b.max.clone()),
                }
            } else {
                get(key)?
            };
            stats.insert(key.clone(), s);
        }
        let act = ActFeatures {
            state_dim,
            env_state_dim,
            cameras: cameras.iter().map(|(k, _)| k.clone()).collect(),
            action_dim,
        };
        let mut norms = BTreeMap::new();
        for (key, s) in &stats {
            let mode = mode_of(norm_map, key);
            if mode == NormMode::Identity {
                let t = feature_type(key);
                tracing::warn!(
                    "`{key}` ({t}) is not normalized: policy.normalization_mapping names no {t} \
                     (LeRobot's ACT default); add {t} = \"MEAN_STD\" to normalize it"
                );
            }
            norms.insert(
                key.clone(),
                Affine::normalize(mode, s.view(), EPS, s.mean.len()),
            );
        }
        Ok(Self {
            act,
            cameras,
            stats,
            norm_map: norm_map.clone(),
            norms,
        })
    }

    /// Normalizes the vector features of `batch` in place, then moves it into the model's input
    /// (with the action chunk and its padding) on `device`.
    pub fn to_input(&self, mut batch: Batch, device: &Device) -> Result<ActInput, TrainError> {
        for key in [STATE, ENV_STATE, ACTION] {
            let Some(norm) = self.norms.get(key) else {
                continue;
            };
            let t = batch
                .entries
                .get_mut(key)
                .ok_or_else(|| TrainError::Invalid(format!("the batch has no `{key}`")))?;
            let HostData::F32(v) = &mut t.data else {
                return Err(TrainError::Invalid(format!("`{key}` is not float")));
            };
            if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                return Err(TrainError::Invalid(format!(
                    "the batch's `{key}` holds {} (flat index {p})",
                    v[p]
                )));
            }
            norm.apply(v);
        }
        let mut images = Vec::with_capacity(self.cameras.len());
        for (key, _) in &self.cameras {
            let img = batch.take_float::<4>(key, device)?;
            let norm = &self.norms[key];
            if norm.is_identity() {
                images.push(img);
                continue;
            }
            let col = |v: &[f32]| {
                Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), device)
            };
            images.push((img - col(&norm.sub)) * col(&norm.mul) / col(&norm.div) + col(&norm.add));
        }
        let state = self
            .act
            .state_dim
            .map(|_| batch.take_float::<2>(STATE, device))
            .transpose()?;
        let env_state = self
            .act
            .env_state_dim
            .map(|_| batch.take_float::<2>(ENV_STATE, device))
            .transpose()?;
        Ok(ActInput {
            state,
            env_state,
            images,
            action: Some(batch.take_float::<3>(ACTION, device)?),
            action_is_pad: Some(batch.bool::<2>(ACTION_IS_PAD, device)?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use act_model::normalize::default_mapping;

    fn dataset_config(min_std: f64) -> DatasetConfig {
        DatasetConfig {
            min_std,
            ..DatasetConfig::new("unused")
        }
    }

    #[test]
    fn features_and_the_std_floor() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("reach");
        act_data::synthetic::write_reach_dataset(&root, 2, 20).unwrap();
        let ds = LeRobotDataset::open(&root).unwrap();
        let f =
            PolicyFeatures::from_dataset(&ds, &dataset_config(0.0), &default_mapping()).unwrap();
        assert_eq!(
            (f.act.state_dim, f.act.env_state_dim, f.act.action_dim),
            (Some(14), Some(7), 14)
        );
        // The object pose's z and quaternion are constant: std 0, left as LeRobot leaves it.
        assert!(f.stats[ENV_STATE].std.contains(&0.0));
        let g =
            PolicyFeatures::from_dataset(&ds, &dataset_config(0.01), &default_mapping()).unwrap();
        assert!(g.stats[ENV_STATE].std.iter().all(|&s| s >= 0.01));
        assert!(g.stats[ACTION].std.iter().all(|&s| s >= 0.01));
        let mut c = dataset_config(0.0);
        c.use_env_state = false;
        let e = PolicyFeatures::from_dataset(&ds, &c, &default_mapping())
            .unwrap_err()
            .to_string();
        assert!(e.contains("camera") && e.contains(ENV_STATE), "{e}");
    }
}
