//! LeRobot into RLDS: a TFDS dataset directory that `tfds.builder_from_directory(OUT)` reads
//! without act-rs. One `tf.train.Example` per episode, TFDS's flattened step keys, TFRecord
//! shards of about 200 MB written under a temporary name and renamed into place.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use prost::Message;
use serde::Serialize;
use serde_json::json;

use super::dataset_dir::{DEFAULT_TEMPLATE, STEPS, shard_name};
use super::example::{Example, Feature, Features};
use super::features::Spec;
use super::tfrecord::write_record;
use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result, write_atomic};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// Lossless: the frames read back exactly.
    Png,
    /// Smaller shards; frames within the codec's error.
    Jpeg,
}

impl ImageFormat {
    fn tfds_name(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
        }
    }
}

#[derive(Debug, Clone)]
pub struct ExportConfig {
    pub image_format: ImageFormat,
    /// JPEG quality, 1-100.
    pub jpeg_quality: u8,
    /// The TFDS dataset name (default: the dataset folder's name in snake_case).
    pub name: Option<String>,
    pub version: String,
    /// A shard closes once it holds this many bytes (TFDS aims at 200 MB).
    pub shard_bytes: u64,
}

impl Default for ExportConfig {
    fn default() -> Self {
        Self {
            image_format: ImageFormat::Png,
            jpeg_quality: 95,
            name: None,
            version: "1.0.0".into(),
            shard_bytes: 200 << 20,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub output: PathBuf,
    pub name: String,
    pub version: String,
    pub episodes: usize,
    pub frames: usize,
    pub shards: Vec<PathBuf>,
    pub bytes: u64,
    /// `feature -> steps/KEY` as exported.
    pub mapping: Vec<(String, String)>,
    /// LeRobot features with no RLDS counterpart here.
    pub skipped: Vec<String>,
}

/// TFDS names are snake_case identifiers.
fn tfds_name(s: &str) -> String {
    let mut out = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() {
            if c.is_ascii_uppercase() && !out.is_empty() && !out.ends_with('_') {
                out.push('_');
            }
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('_') {
            out.push('_');
        }
    }
    let out = out.trim_matches('_').to_string();
    match out.chars().next() {
        Some(c) if c.is_ascii_alphabetic() => out,
        Some(_) => format!("d_{out}"),
        None => "dataset".into(),
    }
}

fn scalar(dtype: &str) -> Spec {
    Spec::Tensor {
        shape: Vec::new(),
        dtype: dtype.into(),
        encoding: "none".into(),
    }
}

/// The RLDS step key of a LeRobot numeric feature under `observation`: `observation.state` is
/// `observation/state`, `observation.environment_state` `observation/environment_state`.
fn observation_key(key: &str) -> Option<String> {
    key.strip_prefix("observation.")
        .filter(|k| !k.starts_with("images."))
        .map(|k| k.replace('.', "_"))
}

/// Exports the LeRobot dataset at `dataset` to a TFDS directory `out` (must not exist).
pub fn export(dataset: &Path, out: &Path, cfg: &ExportConfig) -> Result<ExportReport> {
    if out.exists() {
        return Err(DataError::Invalid(format!(
            "{}: already exists",
            out.display()
        )));
    }
    if !(1..=100).contains(&cfg.jpeg_quality) {
        return Err(DataError::Invalid(format!(
            "JPEG quality {}: expected 1-100",
            cfg.jpeg_quality
        )));
    }
    let ds = LeRobotDataset::open(dataset)?;
    let name = cfg.name.clone().unwrap_or_else(|| {
        tfds_name(
            &dataset
                .canonicalize()
                .unwrap_or_else(|_| dataset.to_path_buf())
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        )
    });
    if name != tfds_name(&name) {
        return Err(DataError::Invalid(format!(
            "dataset name `{name}`: TFDS names are snake_case identifiers (e.g. `{}`)",
            tfds_name(&name)
        )));
    }

    // The step features.
    let mut observation: IndexMap<String, Spec> = IndexMap::new();
    let mut mapping: Vec<(String, String)> = Vec::new();
    let mut numeric: Vec<(String, String, usize)> = Vec::new(); // (LeRobot key, step key, dim)
    let mut skipped = Vec::new();
    for (key, col) in &ds.numeric {
        if let Some(k) = observation_key(key) {
            observation.insert(
                k.clone(),
                Spec::Tensor {
                    shape: vec![col.dim as i64],
                    dtype: "float32".into(),
                    encoding: "none".into(),
                },
            );
            numeric.push((key.clone(), format!("observation/{k}"), col.dim));
        } else if key != "action" && key != "next.reward" && key != "next.success" {
            skipped.push(key.clone());
        }
    }
    let cameras = ds.camera_keys();
    for cam in &cameras {
        let (h, w, _) = ds.info.features[cam]
            .hwc()
            .ok_or_else(|| DataError::Invalid(format!("`{cam}` is not a camera feature")))?;
        let k = cam
            .strip_prefix("observation.images.")
            .unwrap_or(cam)
            .replace('.', "_");
        observation.insert(
            k.clone(),
            Spec::Image {
                shape: vec![h as i64, w as i64, 3],
                format: cfg.image_format.tfds_name().into(),
            },
        );
        mapping.push((cam.clone(), format!("{STEPS}/observation/{k}")));
    }
    for (key, k, _) in &numeric {
        mapping.push((key.clone(), format!("{STEPS}/{k}")));
    }
    let action = ds.numeric_feature("action")?;
    mapping.push(("action".into(), format!("{STEPS}/action")));
    let mut steps: IndexMap<String, Spec> = IndexMap::new();
    steps.insert("observation".into(), Spec::Dict(observation));
    steps.insert(
        "action".into(),
        Spec::Tensor {
            shape: vec![action.dim as i64],
            dtype: "float32".into(),
            encoding: "none".into(),
        },
    );
    for (k, d) in [
        ("reward", "float32"),
        ("discount", "float32"),
        ("is_first", "bool"),
        ("is_last", "bool"),
        ("is_terminal", "bool"),
    ] {
        steps.insert(k.into(), scalar(d));
    }
    steps.insert("language_instruction".into(), Spec::Text);
    mapping.push(("task".into(), format!("{STEPS}/language_instruction")));
    let root = Spec::Dict(IndexMap::from([
        (
            STEPS.to_string(),
            Spec::Sequence {
                feature: Box::new(Spec::Dict(steps)),
                dataset: true,
            },
        ),
        (
            "episode_metadata".to_string(),
            Spec::Dict(IndexMap::from([
                ("file_path".to_string(), Spec::Text),
                ("episode_index".to_string(), scalar("int64")),
            ])),
        ),
    ]));

    // The shards, under a temporary directory beside `out`.
    let parent = crate::error::create_parent(out)?;
    let tmp = tempfile::Builder::new()
        .prefix(".act-rlds-")
        .tempdir_in(parent)
        .map_err(|e| DataError::io(parent, e))?;
    let mut shard_lengths: Vec<usize> = Vec::new();
    let mut shard: Option<(BufWriter<std::fs::File>, u64)> = None;
    let mut total_bytes = 0u64;
    let mut frames = 0;
    let mut exported = 0;
    let reward = ds.numeric.get("next.reward");
    let success = ds.numeric.get("next.success");
    let bar = crate::progress::bar(ds.episodes.len() as u64, "episodes", "exporting RLDS");
    for (e, ep) in ds.episodes.iter().enumerate() {
        let (from, n) = (ep.dataset_from_index, ep.length);
        if n == 0 {
            tracing::warn!(
                episode = ep.episode_index,
                "an episode with no frames: not exported"
            );
            bar.inc(1);
            continue;
        }
        let mut f: BTreeMap<String, Feature> = BTreeMap::new();
        for (key, k, dim) in &numeric {
            let col = &ds.numeric[key];
            f.insert(
                format!("{STEPS}/{k}"),
                Feature::floats(col.values[from * dim..(from + n) * dim].to_vec()),
            );
        }
        for cam in &cameras {
            let (h, w, _) = ds.info.features[cam].hwc().expect("checked above");
            let rgb = ds.frames(cam, from, n, None)?;
            let encoded = rgb
                .chunks_exact(h * w * 3)
                .map(|frame| encode(frame, h, w, cfg))
                .collect::<Result<Vec<_>>>()?;
            let k = cam
                .strip_prefix("observation.images.")
                .unwrap_or(cam)
                .replace('.', "_");
            f.insert(format!("{STEPS}/observation/{k}"), Feature::bytes(encoded));
        }
        f.insert(
            format!("{STEPS}/action"),
            Feature::floats(action.values[from * action.dim..(from + n) * action.dim].to_vec()),
        );
        // Reward: the dataset's own where it has one, else 1 on the last step of an episode
        // that ended in success (where that is recorded), else 0.
        let succeeded = success.is_some_and(|s| s.row(from + n - 1)[0] > 0.5);
        let rewards: Vec<f32> = match reward {
            Some(r) => (from..from + n).map(|i| r.row(i)[0]).collect(),
            None => (0..n)
                .map(|t| f32::from(u8::from(t + 1 == n && succeeded)))
                .collect(),
        };
        f.insert(format!("{STEPS}/reward"), Feature::floats(rewards));
        f.insert(format!("{STEPS}/discount"), Feature::floats(vec![1.0; n]));
        let flag = |at: usize| Feature::ints((0..n).map(|t| i64::from(t == at)).collect());
        f.insert(format!("{STEPS}/is_first"), flag(0));
        f.insert(format!("{STEPS}/is_last"), flag(n - 1));
        f.insert(
            format!("{STEPS}/is_terminal"),
            if succeeded {
                flag(n - 1)
            } else {
                Feature::ints(vec![0; n])
            },
        );
        f.insert(
            format!("{STEPS}/language_instruction"),
            Feature::bytes(
                (from..from + n)
                    .map(|i| {
                        crate::sample::task_of(&ds, i)
                            .unwrap_or("")
                            .as_bytes()
                            .to_vec()
                    })
                    .collect(),
            ),
        );
        f.insert(
            "episode_metadata/file_path".into(),
            Feature::bytes(vec![
                format!("{}#episode_{}", ds.root.display(), ep.episode_index).into_bytes(),
            ]),
        );
        f.insert(
            "episode_metadata/episode_index".into(),
            Feature::ints(vec![ep.episode_index as i64]),
        );
        let bytes = Example {
            features: Some(Features { feature: f }),
        }
        .encode_to_vec();
        if shard
            .as_ref()
            .is_some_and(|(_, size)| *size > 0 && size + bytes.len() as u64 + 16 > cfg.shard_bytes)
        {
            let (mut w, _) = shard.take().expect("checked");
            w.flush().map_err(|e| DataError::io(tmp.path(), e))?;
        }
        if shard.is_none() {
            let path = tmp.path().join(format!("shard-{}", shard_lengths.len()));
            let file = std::fs::File::create(&path).map_err(|e| DataError::io(&path, e))?;
            shard = Some((BufWriter::with_capacity(1 << 20, file), 0));
            shard_lengths.push(0);
        }
        let (w, size) = shard.as_mut().expect("opened above");
        let written = write_record(w, &bytes).map_err(|e| DataError::io(tmp.path(), e))?;
        *size += written;
        total_bytes += written;
        *shard_lengths.last_mut().expect("one shard open") += 1;
        frames += n;
        exported += 1;
        tracing::debug!(episode = e, bytes = bytes.len(), "exported");
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some((mut w, _)) = shard.take() {
        w.flush().map_err(|e| DataError::io(tmp.path(), e))?;
    }
    let count = shard_lengths.len();
    let mut shards = Vec::new();
    for i in 0..count {
        let file = shard_name(DEFAULT_TEMPLATE, &name, "train", i, count);
        let from = tmp.path().join(format!("shard-{i}"));
        std::fs::rename(&from, tmp.path().join(&file)).map_err(|e| DataError::io(&from, e))?;
        shards.push(out.join(file));
    }

    let info = json!({
        "name": name,
        "version": cfg.version,
        "fileFormat": "tfrecord",
        "description": format!(
            "Exported by act-data from the LeRobot dataset {} ({} episodes, {} frames at {} fps).",
            ds.root.display(), exported, frames, ds.fps()
        ),
        "moduleName": "act_data.rlds",
        "releaseNotes": {cfg.version.clone(): "Exported by act-data."},
        "splits": [{
            "name": "train",
            "numBytes": total_bytes.to_string(),
            "shardLengths": shard_lengths.iter().map(|n| n.to_string()).collect::<Vec<_>>(),
            "filepathTemplate": DEFAULT_TEMPLATE,
        }],
    });
    let stats = match &ds.stats {
        Some(s) => s.clone(),
        None => crate::cli::compute_stats(&ds)?,
    };
    let metadata = json!({
        "fps": ds.fps(),
        "source": {
            "format": "lerobot",
            "codebase_version": ds.info.codebase_version,
            "path": ds.root,
            "robot_type": ds.info.robot_type,
        },
        "features": mapping.iter().map(|(f, k)| (f.clone(), json!(k))).collect::<serde_json::Map<_, _>>(),
        "normalization_stats": stats.to_json(),
    });
    let pretty = |v: &serde_json::Value| {
        serde_json::to_vec_pretty(v).map_err(|e| DataError::Invalid(e.to_string()))
    };
    write_atomic(&tmp.path().join("dataset_info.json"), &pretty(&info)?)?;
    write_atomic(&tmp.path().join("features.json"), &pretty(&root.to_json())?)?;
    write_atomic(&tmp.path().join("metadata.json"), &pretty(&metadata)?)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // tempfile makes the directory 0700; the dataset is for others to read.
        let _ = std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o755));
    }
    let kept = tmp.keep();
    std::fs::rename(&kept, out).map_err(|e| DataError::io(out, e))?;
    Ok(ExportReport {
        output: out.to_path_buf(),
        name,
        version: cfg.version.clone(),
        episodes: exported,
        frames,
        shards,
        bytes: total_bytes,
        mapping,
        skipped,
    })
}

fn encode(rgb: &[u8], h: usize, w: usize, cfg: &ExportConfig) -> Result<Vec<u8>> {
    match cfg.image_format {
        ImageFormat::Png => Ok(crate::video::encode_png(rgb, h, w)),
        ImageFormat::Jpeg => {
            use image::ImageEncoder;
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, cfg.jpeg_quality)
                .write_image(rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
                .map_err(|e| DataError::Invalid(format!("JPEG encoding: {e}")))?;
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn names_become_tfds_identifiers() {
        assert_eq!(
            super::tfds_name("aloha-sim_TransferCube"),
            "aloha_sim_transfer_cube"
        );
        assert_eq!(super::tfds_name("v30_state"), "v30_state");
        assert_eq!(super::tfds_name("2024 demos"), "d_2024_demos");
    }
}
