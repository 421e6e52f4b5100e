//! A TFDS dataset directory (`NAME/VERSION/`): `dataset_info.json` (name, version, file format,
//! splits with their shard lengths and file template), `features.json` and the TFRecord shards.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::features::RldsFeatures;
use crate::error::{DataError, Result, read_json};

/// The step features' key prefix in each episode's Example.
pub const STEPS: &str = "steps";

/// TFDS's default shard file template.
pub const DEFAULT_TEMPLATE: &str = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}";

#[derive(Debug)]
pub struct DatasetDir {
    pub root: PathBuf,
    pub name: String,
    pub version: String,
    pub info: Value,
    pub features: RldsFeatures,
}

impl DatasetDir {
    /// Opens `NAME/VERSION/`, or `NAME/` holding one or more versions (the highest is taken).
    pub fn open(dir: &Path) -> Result<Self> {
        let root = if dir.join("dataset_info.json").exists() {
            dir.to_path_buf()
        } else {
            latest_version(dir)?
        };
        let info_path = root.join("dataset_info.json");
        let info: Value = read_json(&info_path)?;
        let field = |k: &str| {
            info.get(k)
                .and_then(Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| DataError::field(&info_path, k, "missing (expected a string)"))
        };
        let name = field("name")?;
        let version = field("version")?;
        match info.get("fileFormat").and_then(Value::as_str) {
            None | Some("tfrecord") => {}
            Some(other) => {
                return Err(DataError::field(
                    &info_path,
                    "fileFormat",
                    format!("`{other}`: act-data reads TFRecord datasets only"),
                ));
            }
        }
        let features_path = root.join("features.json");
        let fv: Value = read_json(&features_path)?;
        let features =
            RldsFeatures::parse(&fv).map_err(|e| DataError::field(&features_path, "steps", e))?;
        Ok(Self {
            root,
            name,
            version,
            info,
            features,
        })
    }

    fn split(&self, split: &str) -> Result<&Value> {
        let info_path = self.root.join("dataset_info.json");
        let splits = self
            .info
            .get("splits")
            .and_then(Value::as_array)
            .ok_or_else(|| DataError::field(&info_path, "splits", "missing (expected a list)"))?;
        splits
            .iter()
            .find(|s| s.get("name").and_then(Value::as_str) == Some(split))
            .ok_or_else(|| {
                let names: Vec<&str> = splits
                    .iter()
                    .filter_map(|s| s.get("name").and_then(Value::as_str))
                    .collect();
                DataError::field(
                    &info_path,
                    "splits",
                    format!("no split `{split}` (splits: {names:?})"),
                )
            })
    }

    /// Episodes per shard of `split`.
    pub fn split_lengths(&self, split: &str) -> Result<Vec<usize>> {
        let info_path = self.root.join("dataset_info.json");
        let s = self.split(split)?;
        let lengths = s
            .get("shardLengths")
            .and_then(Value::as_array)
            .ok_or_else(|| {
                DataError::field(
                    &info_path,
                    format!("splits[{split}].shardLengths"),
                    "missing",
                )
            })?;
        lengths
            .iter()
            .map(|v| {
                v.as_str()
                    .and_then(|s| s.parse().ok())
                    .or_else(|| v.as_u64().map(|n| n as usize))
                    .ok_or_else(|| {
                        DataError::field(
                            &info_path,
                            format!("splits[{split}].shardLengths"),
                            format!("{v}: expected a count"),
                        )
                    })
            })
            .collect()
    }

    /// The shard files of `split`, in order, from the split's file template.
    pub fn shards(&self, split: &str) -> Result<Vec<PathBuf>> {
        let n = self.split_lengths(split)?.len();
        let template = self
            .split(split)?
            .get("filepathTemplate")
            .and_then(Value::as_str)
            .unwrap_or(DEFAULT_TEMPLATE);
        let files: Vec<PathBuf> = (0..n)
            .map(|i| {
                self.root
                    .join(shard_name(template, &self.name, split, i, n))
            })
            .collect();
        for f in &files {
            if !f.exists() {
                return Err(DataError::field(
                    self.root.join("dataset_info.json"),
                    format!("splits[{split}]"),
                    format!("shard {} is missing", f.display()),
                ));
            }
        }
        Ok(files)
    }
}

/// A shard's file name from TFDS's template.
pub fn shard_name(template: &str, name: &str, split: &str, i: usize, n: usize) -> String {
    template
        .replace("{DATASET}", name)
        .replace("{SPLIT}", split)
        .replace("{FILEFORMAT}", "tfrecord")
        .replace("{SHARD_X_OF_Y}", &format!("{i:05}-of-{n:05}"))
        .replace("{SHARD_INDEX}", &format!("{i:05}"))
        .replace("{NUM_SHARDS}", &format!("{n:05}"))
}

/// The highest `X.Y.Z` folder under `dir` that holds a dataset_info.json.
fn latest_version(dir: &Path) -> Result<PathBuf> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut best: Option<(Vec<u64>, PathBuf)> = None;
    for e in entries {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        let Some(v) = p.file_name().and_then(|n| n.to_str()).and_then(|n| {
            n.split('.')
                .map(|x| x.parse::<u64>().ok())
                .collect::<Option<Vec<u64>>>()
        }) else {
            continue;
        };
        if p.join("dataset_info.json").exists() && best.as_ref().is_none_or(|(b, _)| v > *b) {
            best = Some((v, p));
        }
    }
    best.map(|(_, p)| p).ok_or_else(|| {
        DataError::Invalid(format!(
            "{}: not a TFDS dataset directory (no dataset_info.json here or in a version folder beneath)",
            dir.display()
        ))
    })
}
