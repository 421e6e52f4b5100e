//! ALOHA HDF5 import: a folder of `episode_N.hdf5` in the original ACT layout into a LeRobot v3.0
//! dataset.
//!
//! Each file holds `/observations/qpos` (T, D), optionally `/observations/qvel` (T, D),
//! `/observations/images/<camera>` (T, H, W, 3) uint8 and `/action` (T, A), float32 or float64,
//! and file attributes such as `sim` and `control_freq`. They become `observation.state`,
//! `observation.velocity`, `observation.images.<camera>` and `action`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Serialize;
use serde_json::json;

use crate::error::{DataError, Result};
use crate::info::{Dtype, Feature};
use crate::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};

/// ALOHA's joint order (6 joints and a gripper per arm, left then right), as LeRobot names them.
pub const ALOHA_MOTORS: [&str; 14] = [
    "left_waist",
    "left_shoulder",
    "left_elbow",
    "left_forearm_roll",
    "left_wrist_angle",
    "left_wrist_rotate",
    "left_gripper",
    "right_waist",
    "right_shoulder",
    "right_elbow",
    "right_forearm_roll",
    "right_wrist_angle",
    "right_wrist_rotate",
    "right_gripper",
];

/// ALOHA's control period (DT = 0.02 s).
pub const ALOHA_FPS: f64 = 50.0;

#[derive(Debug, Clone)]
pub struct ConvertConfig {
    /// Frames per second; default: the files' `control_freq` attribute, else 50.
    pub fps: Option<f64>,
    pub task: String,
    pub image_storage: ImageStorage,
}

impl Default for ConvertConfig {
    fn default() -> Self {
        Self {
            fps: None,
            task: "ALOHA task".into(),
            image_storage: ImageStorage::Video,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ConvertReport {
    pub output: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub fps: f64,
    pub cameras: Vec<String>,
    pub sim: Option<bool>,
    pub files: Vec<PathBuf>,
}

fn h5err(path: &Path, dataset: &str, e: impl std::fmt::Display) -> DataError {
    DataError::field(path, dataset, e.to_string())
}

/// One HDF5 episode in memory.
struct RawEpisode {
    qpos: (usize, Vec<f32>),
    qvel: Option<(usize, Vec<f32>)>,
    action: (usize, Vec<f32>),
    /// camera -> (H, W, frames)
    images: BTreeMap<String, (usize, usize, Vec<u8>)>,
    len: usize,
    control_freq: Option<f64>,
    sim: Option<bool>,
}

/// Reads a (T, D) float dataset as f32.
fn read_matrix(file: &hdf5::File, path: &Path, name: &str) -> Result<(usize, usize, Vec<f32>)> {
    let ds = file
        .dataset(name)
        .map_err(|e| h5err(path, name, format!("cannot open: {e}")))?;
    let shape = ds.shape();
    if shape.len() != 2 {
        return Err(h5err(
            path,
            name,
            format!("shape {shape:?}, expected (T, D)"),
        ));
    }
    let v: Vec<f64> = ds
        .read_raw::<f64>()
        .map_err(|e| h5err(path, name, format!("cannot read as floats: {e}")))?;
    if let Some(p) = v.iter().position(|x| !x.is_finite()) {
        return Err(h5err(
            path,
            name,
            format!(
                "non-finite value {} at row {}, column {}",
                v[p],
                p / shape[1],
                p % shape[1]
            ),
        ));
    }
    Ok((
        shape[0],
        shape[1],
        v.into_iter().map(|x| x as f32).collect(),
    ))
}

fn read_attr_f64(file: &hdf5::File, name: &str) -> Option<f64> {
    let a = file.attr(name).ok()?;
    a.read_scalar::<f64>()
        .ok()
        .or_else(|| a.read_scalar::<i64>().ok().map(|v| v as f64))
}

fn read_attr_bool(file: &hdf5::File, name: &str) -> Option<bool> {
    let a = file.attr(name).ok()?;
    a.read_scalar::<bool>()
        .ok()
        .or_else(|| a.read_scalar::<i64>().ok().map(|v| v != 0))
}

fn read_episode(path: &Path) -> Result<RawEpisode> {
    let file = hdf5::File::open(path)
        .map_err(|e| h5err(path, "/", format!("not a readable HDF5 file: {e}")))?;
    let (t, d, qpos) = read_matrix(&file, path, "/observations/qpos")?;
    let (ta, a, action) = read_matrix(&file, path, "/action")?;
    if ta != t {
        return Err(h5err(
            path,
            "/action",
            format!("{ta} rows, /observations/qpos has {t}"),
        ));
    }
    let qvel = match file.dataset("/observations/qvel") {
        Ok(_) => {
            let (tv, dv, v) = read_matrix(&file, path, "/observations/qvel")?;
            if tv != t {
                return Err(h5err(
                    path,
                    "/observations/qvel",
                    format!("{tv} rows, /observations/qpos has {t}"),
                ));
            }
            Some((dv, v))
        }
        Err(_) => None,
    };
    let mut images = BTreeMap::new();
    if let Ok(group) = file.group("/observations/images") {
        let names = group
            .member_names()
            .map_err(|e| h5err(path, "/observations/images", e))?;
        for cam in names {
            let name = format!("/observations/images/{cam}");
            let ds = file.dataset(&name).map_err(|e| h5err(path, &name, e))?;
            let shape = ds.shape();
            if shape.len() != 4 || shape[3] != 3 {
                return Err(h5err(
                    path,
                    &name,
                    format!("shape {shape:?}, expected (T, H, W, 3) uint8"),
                ));
            }
            if shape[0] != t {
                return Err(h5err(
                    path,
                    &name,
                    format!("{} frames, /observations/qpos has {t}", shape[0]),
                ));
            }
            let v: Vec<u8> = ds
                .read_raw::<u8>()
                .map_err(|e| h5err(path, &name, format!("cannot read as uint8: {e}")))?;
            images.insert(cam, (shape[1], shape[2], v));
        }
    }
    Ok(RawEpisode {
        qpos: (d, qpos),
        qvel,
        action: (a, action),
        images,
        len: t,
        control_freq: read_attr_f64(&file, "control_freq"),
        sim: read_attr_bool(&file, "sim"),
    })
}

/// `episode_N.hdf5` files of `dir`, ordered by N.
pub fn episode_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if let Some(n) = name
            .strip_prefix("episode_")
            .and_then(|s| s.strip_suffix(".hdf5"))
            && let Ok(n) = n.parse()
        {
            files.push((n, p));
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no episode_N.hdf5 files",
            dir.display()
        )));
    }
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

fn names(d: usize) -> serde_json::Value {
    if d == ALOHA_MOTORS.len() {
        json!({"motors": ALOHA_MOTORS})
    } else {
        serde_json::Value::Null
    }
}

/// Converts every episode of `dir` into a LeRobot v3.0 dataset at `out`.
pub fn convert(dir: &Path, out: &Path, cfg: &ConvertConfig) -> Result<ConvertReport> {
    let files = episode_files(dir)?;
    let first = read_episode(&files[0])?;
    let fps = cfg.fps.or(first.control_freq).unwrap_or(ALOHA_FPS);
    let mut features = IndexMap::new();
    let with_names = |d: usize| Feature {
        names: names(d),
        ..Feature::new(Dtype::Float32, &[d])
    };
    features.insert("observation.state".to_string(), with_names(first.qpos.0));
    if let Some((d, _)) = &first.qvel {
        features.insert("observation.velocity".to_string(), with_names(*d));
    }
    for (cam, (h, w, _)) in &first.images {
        features.insert(
            format!("observation.images.{cam}"),
            Feature::new(Dtype::Video, &[*h, *w, 3]),
        );
    }
    features.insert("action".to_string(), with_names(first.action.0));
    let mut wc = WriterConfig::new(fps, features.clone());
    wc.image_storage = cfg.image_storage;
    wc.robot_type = Some("aloha".into());
    let mut writer = DatasetWriter::create(out, wc)?;
    let cameras: Vec<String> = first.images.keys().cloned().collect();
    let sim = first.sim;
    let mut frames = 0;
    let mut next = Some(first);
    let bar = crate::progress::bar(files.len() as u64, "episodes", "converting");
    for (i, path) in files.iter().enumerate() {
        bar.inc(1);
        let ep = match next.take() {
            Some(ep) => ep,
            None => read_episode(path)?,
        };
        // Every file must have the first file's layout.
        let mismatch = |what: &str, msg: String| {
            h5err(
                path,
                what,
                format!("{msg} (the first file, {}, differs)", files[0].display()),
            )
        };
        if ep.qpos.0 != features["observation.state"].shape[0] {
            return Err(mismatch(
                "/observations/qpos",
                format!("{} columns", ep.qpos.0),
            ));
        }
        if ep.action.0 != features["action"].shape[0] {
            return Err(mismatch("/action", format!("{} columns", ep.action.0)));
        }
        if ep.qvel.is_some() != features.contains_key("observation.velocity") {
            return Err(mismatch(
                "/observations/qvel",
                "present in one file only".into(),
            ));
        }
        if ep.images.keys().collect::<Vec<_>>() != cameras.iter().collect::<Vec<_>>() {
            return Err(mismatch(
                "/observations/images",
                format!("cameras {:?}", ep.images.keys().collect::<Vec<_>>()),
            ));
        }
        let mut numeric = BTreeMap::from([
            ("observation.state".to_string(), ep.qpos.1),
            ("action".to_string(), ep.action.1),
        ]);
        if let Some((_, v)) = ep.qvel {
            numeric.insert("observation.velocity".to_string(), v);
        }
        let mut images = BTreeMap::new();
        for (cam, (h, w, v)) in ep.images {
            let key = format!("observation.images.{cam}");
            if features[&key].shape[..2] != [h, w] {
                return Err(mismatch(
                    &format!("/observations/images/{cam}"),
                    format!("frames of {w}x{h}"),
                ));
            }
            images.insert(key, v);
        }
        frames += ep.len;
        writer
            .add_episode(EpisodeData {
                tasks: vec![cfg.task.clone(); ep.len],
                numeric,
                images,
                timestamps: None,
            })
            .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
        tracing::debug!(episode = i, file = %path.display(), "converted");
    }
    bar.finish_and_clear();
    let output = writer.finish()?;
    Ok(ConvertReport {
        output,
        episodes: files.len(),
        frames,
        fps,
        cameras,
        sim,
        files,
    })
}
