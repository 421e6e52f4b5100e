//! The statistics of a whole dataset, as LeRobot computes them: every numeric column in full,
//! every camera over LeRobot's per-episode frame sample. The statistics format and the
//! per-column arithmetic are in [`crate::stats`], which knows nothing of datasets.

use std::collections::BTreeMap;

use crate::dataset::LeRobotDataset;
use crate::error::Result;
use crate::info::Dtype;
use crate::sample::FrameSource;
use crate::stats::{CameraStats, DatasetStats, FeatureStats, column_stats, sample_indices};

/// Camera statistics of `key` from LeRobot's frame sample.
pub fn camera_stats(
    ds: &LeRobotDataset,
    frames: &dyn FrameSource,
    key: &str,
) -> Result<FeatureStats> {
    let (h, w) = frames.frame_size(key)?;
    let mut acc = CameraStats::new(h, w);
    for ep in &ds.episodes {
        for i in sample_indices(ep.length) {
            acc.add_frame(&frames.frame(key, ep.dataset_from_index + i)?);
        }
    }
    Ok(acc.finish())
}

/// Statistics of every numeric feature and camera of the dataset.
pub fn compute(ds: &LeRobotDataset, frames: &dyn FrameSource) -> Result<DatasetStats> {
    let mut out = BTreeMap::new();
    for (key, f) in &ds.info.features {
        if f.dtype == Dtype::String {
            continue;
        }
        if f.dtype.is_visual() {
            out.insert(key.clone(), camera_stats(ds, frames, key)?);
            continue;
        }
        let shape = f.shape.clone();
        let s = match key.as_str() {
            "timestamp" => column_stats(&ds.timestamp, 1, shape),
            "frame_index" | "episode_index" | "task_index" | "index" => {
                let v: Vec<f32> = match key.as_str() {
                    "frame_index" => ds.frame_index.iter().map(|&x| x as f32).collect(),
                    "episode_index" => ds.episode_index.iter().map(|&x| x as f32).collect(),
                    "task_index" => ds.task_index.iter().map(|&x| x as f32).collect(),
                    _ => (0..ds.num_frames()).map(|x| x as f32).collect(),
                };
                column_stats(&v, 1, shape)
            }
            _ => {
                let col = &ds.numeric[key];
                column_stats(&col.values, col.dim, shape)
            }
        };
        out.insert(key.clone(), s);
    }
    Ok(DatasetStats(out))
}
