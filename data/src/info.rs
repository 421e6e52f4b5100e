//! `meta/info.json`: the dataset's schema, fps, sizes and path templates (LeRobot v3.0 and v2.1).

use std::collections::BTreeMap;

use indexmap::IndexMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{DataError, Result, read_json};

pub const V30: &str = "v3.0";
pub const V21: &str = "v2.1";
pub const DEFAULT_CHUNKS_SIZE: usize = 1000;
pub const DEFAULT_DATA_FILE_SIZE_MB: f64 = 100.0;
pub const DEFAULT_VIDEO_FILE_SIZE_MB: f64 = 200.0;
pub const DATA_PATH_V30: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH_V30: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// Per-frame bookkeeping columns every LeRobot dataset has beside its real features.
pub const DEFAULT_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// The dtype of a feature as info.json spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    Float32,
    Float64,
    Int64,
    Int32,
    Bool,
    Image,
    Video,
    String,
}

impl Dtype {
    pub fn is_visual(self) -> bool {
        matches!(self, Dtype::Image | Dtype::Video)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<Value>,
    /// v2.1 writers sometimes store fps on the feature itself.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "opt_whole_as_int"
    )]
    pub fps: Option<f64>,
}

impl Feature {
    /// A feature with no axis names and no extra info (the writer fills camera info in).
    pub fn new(dtype: Dtype, shape: &[usize]) -> Self {
        Self {
            dtype,
            shape: shape.to_vec(),
            names: Value::Null,
            info: None,
            fps: None,
        }
    }

    /// Number of scalars one frame of this feature holds.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// (height, width, channels) for a visual feature. LeRobot stores them as [H, W, C] and names
    /// the axes; a [C, H, W] shape is recognised by its names.
    pub fn hwc(&self) -> Option<(usize, usize, usize)> {
        if !self.dtype.is_visual() || self.shape.len() != 3 {
            return None;
        }
        let first = self
            .names
            .as_array()
            .and_then(|n| n.first())
            .and_then(|v| v.as_str());
        let s = &self.shape;
        if matches!(first, Some("channels" | "channel")) {
            Some((s[1], s[2], s[0]))
        } else {
            Some((s[0], s[1], s[2]))
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_videos: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_chunks: Option<usize>,
    pub chunks_size: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_files_size_in_mb: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_files_size_in_mb: Option<f64>,
    #[serde(serialize_with = "whole_as_int")]
    pub fps: f64,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    /// In file order: LeRobot feeds cameras to the model in this order.
    pub features: IndexMap<String, Feature>,
}

impl DatasetInfo {
    pub fn load(path: &Path) -> Result<Self> {
        let info: DatasetInfo = read_json(path)?;
        info.check(path)?;
        Ok(info)
    }

    fn check(&self, path: &Path) -> Result<()> {
        if self.codebase_version != V30 && self.codebase_version != V21 {
            return Err(DataError::field(
                path,
                "codebase_version",
                format!(
                    "`{}` is not supported (expected {V30} or {V21})",
                    self.codebase_version
                ),
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(DataError::field(
                path,
                "fps",
                format!("{} must be positive", self.fps),
            ));
        }
        for key in ["timestamp", "episode_index", "frame_index", "index"] {
            if !self.features.contains_key(key) {
                return Err(DataError::field(
                    path,
                    format!("features.{key}"),
                    "missing (every LeRobot dataset has it)",
                ));
            }
        }
        for (key, f) in &self.features {
            if f.dtype.is_visual() && f.hwc().is_none() {
                return Err(DataError::field(
                    path,
                    format!("features.{key}.shape"),
                    format!("{:?} is not a 3-D image shape [H, W, C]", f.shape),
                ));
            }
            if f.dtype == Dtype::Video && self.video_path.is_none() {
                return Err(DataError::field(
                    path,
                    "video_path",
                    format!("missing, but `{key}` is a video feature"),
                ));
            }
        }
        Ok(())
    }

    pub fn is_v21(&self) -> bool {
        self.codebase_version == V21
    }

    /// Visual features (cameras), in info.json order.
    pub fn camera_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype.is_visual())
            .map(|(k, _)| k.clone())
            .collect()
    }

    pub fn video_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == Dtype::Video)
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Numeric features (state, action, ...), without the per-frame bookkeeping columns.
    pub fn numeric_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(k, f)| {
                !f.dtype.is_visual()
                    && f.dtype != Dtype::String
                    && !DEFAULT_FEATURES.contains(&k.as_str())
            })
            .map(|(k, _)| k.clone())
            .collect()
    }

    pub fn data_file(&self, chunk_index: usize, file_index: usize) -> String {
        fill_template(
            &self.data_path,
            &[
                ("chunk_index", chunk_index),
                ("file_index", file_index),
                // v2.1 names
                ("episode_chunk", chunk_index),
                ("episode_index", file_index),
            ],
            None,
        )
    }

    pub fn video_file(&self, key: &str, chunk_index: usize, file_index: usize) -> Option<String> {
        let t = self.video_path.as_deref()?;
        Some(fill_template(
            t,
            &[
                ("chunk_index", chunk_index),
                ("file_index", file_index),
                ("episode_chunk", chunk_index),
                ("episode_index", file_index),
            ],
            Some(key),
        ))
    }
}

/// A JSON number that is an integer when `v` is whole, as Python writes `fps: 50`.
pub fn json_number(v: f64) -> Value {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        Value::from(v as i64)
    } else {
        Value::from(v)
    }
}

fn whole_as_int<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    json_number(*v).serialize(s)
}

fn opt_whole_as_int<S: serde::Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    v.map(json_number).serialize(s)
}

/// Fills Python format templates of the form `{name:03d}` / `{name}` as LeRobot's path templates use.
pub fn fill_template(template: &str, ints: &[(&str, usize)], video_key: Option<&str>) -> String {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if name == "video_key" {
            out.push_str(video_key.unwrap_or(""));
        } else if let Some((_, v)) = ints.iter().find(|(n, _)| *n == name) {
            let width: usize = spec
                .trim_start_matches('0')
                .trim_end_matches('d')
                .parse()
                .unwrap_or(0);
            out.push_str(&format!("{v:0width$}"));
        } else {
            out.push_str(&rest[open..=open + close]);
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_match_python_format() {
        let t = fill_template(
            DATA_PATH_V30,
            &[("chunk_index", 0), ("file_index", 12)],
            None,
        );
        assert_eq!(t, "data/chunk-000/file-012.parquet");
        let v = fill_template(
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            &[("episode_chunk", 1), ("episode_index", 1234)],
            Some("observation.images.top"),
        );
        assert_eq!(
            v,
            "videos/chunk-001/observation.images.top/episode_001234.mp4"
        );
    }
}
