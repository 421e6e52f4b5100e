//! One training sample, the way LeRobot's `dataset[i]` builds it: every feature at frame `i`,
//! the action chunk with `action_is_pad`, camera frames as float CHW in [0, 1].

use std::borrow::Cow;
use std::collections::BTreeMap;

use crate::chunk::{ChunkConfig, query};
use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};
use crate::info::Dtype;

/// A host-side tensor: shape plus row-major data.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: HostData,
}

#[derive(Debug, Clone, PartialEq)]
pub enum HostData {
    F32(Vec<f32>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl HostTensor {
    pub fn f32(shape: Vec<usize>, v: Vec<f32>) -> Self {
        Self {
            shape,
            data: HostData::F32(v),
        }
    }
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            HostData::F32(v) => Some(v),
            _ => None,
        }
    }
}

/// Camera frames as packed RGB24 HxWx3, by camera key and global frame index.
pub trait FrameSource: Sync {
    /// (height, width) of the frames this source returns for `key`.
    fn frame_size(&self, key: &str) -> Result<(usize, usize)>;
    fn frame(&self, key: &str, index: usize) -> Result<Cow<'_, [u8]>>;
    /// Whether this source has frames of camera `key`; samples hold only the cameras it has.
    fn provides(&self, _key: &str) -> bool {
        true
    }
}

/// No camera at all: samples of a state-only policy from a dataset that has cameras.
pub struct NoFrames;

impl FrameSource for NoFrames {
    fn frame_size(&self, key: &str) -> Result<(usize, usize)> {
        Err(DataError::Invalid(format!(
            "no frames are read for `{key}`"
        )))
    }
    fn frame(&self, key: &str, _index: usize) -> Result<Cow<'_, [u8]>> {
        Err(DataError::Invalid(format!(
            "no frames are read for `{key}`"
        )))
    }
    fn provides(&self, _key: &str) -> bool {
        false
    }
}

/// (camera, first global index of the episode, its decoded frames).
type EpisodeMemo = (String, usize, Vec<u8>);

/// Decodes straight from the dataset's files, one whole episode of one camera at a time (one
/// ffmpeg run), keeping the last episode decoded. Right for inspection, statistics and plots;
/// training reads the frame cache instead.
pub struct DirectFrames<'a> {
    dataset: &'a LeRobotDataset,
    size: Option<(usize, usize)>,
    /// (camera, first global index, frames of that episode).
    memo: std::sync::Mutex<Option<EpisodeMemo>>,
}

impl<'a> DirectFrames<'a> {
    pub fn new(dataset: &'a LeRobotDataset, size: Option<(usize, usize)>) -> Self {
        Self {
            dataset,
            size,
            memo: std::sync::Mutex::new(None),
        }
    }
}

impl FrameSource for DirectFrames<'_> {
    fn frame_size(&self, key: &str) -> Result<(usize, usize)> {
        if let Some(s) = self.size {
            return Ok(s);
        }
        let f = self.dataset.info.features.get(key).and_then(|f| f.hwc());
        f.map(|(h, w, _)| (h, w))
            .ok_or_else(|| DataError::Invalid(format!("`{key}` is not a camera of this dataset")))
    }

    fn frame(&self, key: &str, index: usize) -> Result<Cow<'_, [u8]>> {
        let (h, w) = self.frame_size(key)?;
        let n = h * w * 3;
        let ep = self.dataset.episode_of(index)?;
        let mut memo = self.memo.lock().unwrap_or_else(|p| p.into_inner());
        let hit =
            matches!(&*memo, Some((k, start, _)) if k == key && *start == ep.dataset_from_index);
        if !hit {
            let frames = self
                .dataset
                .frames(key, ep.dataset_from_index, ep.length, self.size)?;
            *memo = Some((key.to_string(), ep.dataset_from_index, frames));
        }
        let (_, start, frames) = memo
            .as_ref()
            .ok_or_else(|| DataError::Invalid("frame memo empty".into()))?;
        let off = (index - start) * n;
        Ok(Cow::Owned(frames[off..off + n].to_vec()))
    }
}

/// Keys that get the action chunk (LeRobot's `action_delta_indices` apply to `action`).
pub const ACTION: &str = "action";

/// HWC u8 to CHW f32 in [0, 1], appended to `out`.
pub fn hwc_u8_to_chw_f32(src: &[u8], h: usize, w: usize, out: &mut Vec<f32>) {
    let base = out.len();
    out.resize(base + 3 * h * w, 0.0);
    let dst = &mut out[base..];
    let plane = h * w;
    for (p, px) in src.chunks_exact(3).enumerate() {
        dst[p] = px[0] as f32 / 255.0;
        dst[plane + p] = px[1] as f32 / 255.0;
        dst[2 * plane + p] = px[2] as f32 / 255.0;
    }
}

/// Builds the sample that frame `index` becomes, keyed by LeRobot's batch names.
pub fn build_sample(
    ds: &LeRobotDataset,
    frames: &dyn FrameSource,
    index: usize,
    cfg: &ChunkConfig,
) -> Result<BTreeMap<String, HostTensor>> {
    let ep = ds.episode_of(index)?;
    let mut out = BTreeMap::new();
    let obs = cfg.observation_deltas();
    let obs_query = obs.as_ref().map(|d| query(ep, index, d));
    let act_query = query(ep, index, &cfg.action_deltas());
    for (key, col) in &ds.numeric {
        let q = if key == ACTION {
            Some(&act_query)
        } else if key.starts_with("observation.") {
            obs_query.as_ref()
        } else {
            None
        };
        match q {
            Some(q) => {
                let mut v = Vec::with_capacity(q.indices.len() * col.dim);
                for &i in &q.indices {
                    v.extend_from_slice(col.row(i));
                }
                out.insert(
                    key.clone(),
                    HostTensor::f32(vec![q.indices.len(), col.dim], v),
                );
                out.insert(
                    format!("{key}_is_pad"),
                    HostTensor {
                        shape: vec![q.is_pad.len()],
                        data: HostData::Bool(q.is_pad.clone()),
                    },
                );
            }
            None => {
                let shape = ds.info.features[key].shape.clone();
                let shape = if shape == [1] { vec![] } else { shape };
                out.insert(key.clone(), HostTensor::f32(shape, col.row(index).to_vec()));
            }
        }
        // Keep the stored dtype, as LeRobot's tensors do (bool flags, integer labels).
        let dtype = ds.info.features[key].dtype;
        if let Some(t) = out.get_mut(key)
            && let HostData::F32(v) = &t.data
        {
            match dtype {
                Dtype::Bool => t.data = HostData::Bool(v.iter().map(|&x| x != 0.0).collect()),
                Dtype::Int64 | Dtype::Int32 => {
                    t.data = HostData::I64(v.iter().map(|&x| x as i64).collect())
                }
                _ => {}
            }
        }
    }
    for key in ds.camera_keys().into_iter().filter(|k| frames.provides(k)) {
        let (h, w) = frames.frame_size(&key)?;
        let idx = obs_query
            .as_ref()
            .map_or_else(|| vec![index], |q| q.indices.clone());
        let mut v = Vec::with_capacity(idx.len() * 3 * h * w);
        for &i in &idx {
            hwc_u8_to_chw_f32(&frames.frame(&key, i)?, h, w, &mut v);
        }
        let shape = match &obs_query {
            Some(q) => {
                out.insert(
                    format!("{key}_is_pad"),
                    HostTensor {
                        shape: vec![q.is_pad.len()],
                        data: HostData::Bool(q.is_pad.clone()),
                    },
                );
                vec![idx.len(), 3, h, w]
            }
            None => vec![3, h, w],
        };
        out.insert(key, HostTensor::f32(shape, v));
    }
    let int = |v: i64| HostTensor {
        shape: vec![],
        data: HostData::I64(vec![v]),
    };
    out.insert("index".into(), int(index as i64));
    out.insert("episode_index".into(), int(ds.episode_index[index]));
    out.insert("frame_index".into(), int(ds.frame_index[index]));
    out.insert("task_index".into(), int(ds.task_index[index]));
    out.insert(
        "timestamp".into(),
        HostTensor::f32(vec![], vec![ds.timestamp[index]]),
    );
    Ok(out)
}

/// The task string of frame `index`.
pub fn task_of(ds: &LeRobotDataset, index: usize) -> Option<&str> {
    let t = *ds.task_index.get(index)?;
    ds.tasks.get(usize::try_from(t).ok()?).map(String::as_str)
}

/// Writes a sample as safetensors (f32, i64, bool), the task in the metadata.
pub fn write_safetensors(
    path: &std::path::Path,
    sample: &BTreeMap<String, HostTensor>,
    task: Option<&str>,
) -> Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    let bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = sample
        .iter()
        .map(|(k, t)| {
            let (dt, bytes) = match &t.data {
                HostData::F32(v) => (Dtype::F32, bytemuck::cast_slice(v).to_vec()),
                HostData::I64(v) => (Dtype::I64, bytemuck::cast_slice(v).to_vec()),
                HostData::Bool(v) => (Dtype::BOOL, v.iter().map(|&b| b as u8).collect()),
            };
            (k.clone(), dt, t.shape.clone(), bytes)
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bufs
        .iter()
        .map(|(k, dt, s, b)| {
            TensorView::new(*dt, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| DataError::Invalid(format!("tensor `{k}`: {e}")))
        })
        .collect::<Result<_>>()?;
    let meta = task.map(|t| std::collections::HashMap::from([("task".to_string(), t.to_string())]));
    let bytes = safetensors::serialize(views, meta)
        .map_err(|e| DataError::Invalid(format!("safetensors: {e}")))?;
    crate::error::write_atomic(path, &bytes)
}
