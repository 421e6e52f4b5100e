//! ALOHA HDF5 import: a folder of `episode_N.hdf5` in the original ACT layout into a LeRobot v3.0
//! dataset.
//!
//! Each file holds `/observations/qpos` (T, D), optionally `/observations/qvel` (T, D),
//! `/observations/images/<camera>` (T, H, W, 3) uint8 and `/action` (T, A), float32 or float64,
//! and file attributes such as `sim` and `control_freq`. They become `observation.state`,
//! `observation.velocity`, `observation.images.<camera>` and `action`.
//!
//! The files are read by libhdf5, a C library that can crash on a damaged file (1.10.8
//! segfaulted in its attribute decoder on mutated episodes in our tests). `act-data convert`
//! therefore reads each file in a process of its own (`act-data read-hdf5 FILE`, which streams
//! the episode back; [`ConvertConfig::reader`]), so such a file is an error that names it.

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
    /// An act-data executable to read each episode file in, through its `read-hdf5` command;
    /// `None`: read in this process, where a file that crashes libhdf5 crashes the caller.
    pub reader: Option<PathBuf>,
}

impl Default for ConvertConfig {
    fn default() -> Self {
        Self {
            fps: None,
            task: "ALOHA task".into(),
            image_storage: ImageStorage::Video,
            reader: None,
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

/// The most a dataset may hold per byte of its file: deflate, HDF5's usual filter, cannot pack
/// more than 1032 bytes into one, so a dataset declared larger than this is a damaged header,
/// refused before anything is allocated for it.
const MAX_EXPANSION: u64 = 1100;

/// Refuses a dataset whose declared size (its shape's product of `elem_bytes`) the file cannot
/// hold, before it is read.
fn check_declared(path: &Path, name: &str, shape: &[usize], elem_bytes: u64) -> Result<()> {
    let file_len = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    let declared = shape
        .iter()
        .try_fold(elem_bytes, |n, &d| n.checked_mul(d as u64));
    match declared {
        Some(n) if n <= MAX_EXPANSION.saturating_mul(file_len.max(1)) => Ok(()),
        _ => Err(h5err(
            path,
            name,
            format!(
                "shape {shape:?} declares more data than a {file_len}-byte file can hold (a damaged header)"
            ),
        )),
    }
}

/// Reads a (T, D) float dataset as f32.
fn read_matrix(file: &hdf5::File, path: &Path, name: &str) -> Result<(usize, usize, Vec<f32>)> {
    let ds = file
        .dataset(name)
        .map_err(|e| h5err(path, name, format!("cannot open: {e}")))?;
    let shape = ds.shape();
    check_declared(path, name, &shape, 8)?;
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

/// Reads one episode file whole, as [`convert`] does (in the `reader` executable's process when
/// given), and returns its frame count: a check of a file before a conversion, and the entry of
/// the HDF5 robustness tests.
pub fn episode_frames(path: &Path, reader: Option<&Path>) -> Result<usize> {
    load(path, reader).map(|e| e.len)
}

fn load(path: &Path, reader: Option<&Path>) -> Result<RawEpisode> {
    match reader {
        Some(exe) => read_isolated(exe, path),
        None => read_episode(path),
    }
}

/// The header line of an episode streamed by [`write_episode`]; the arrays' bytes follow in
/// its order, little-endian.
#[derive(Serialize, serde::Deserialize)]
struct Streamed {
    len: usize,
    control_freq: Option<f64>,
    sim: Option<bool>,
    /// (name, shape): `qpos`, `qvel`, `action` as float32 (T, D); `image:<camera>` as uint8
    /// (T, H, W, 3).
    arrays: Vec<(String, Vec<usize>)>,
}

/// Reads the episode file `path` and streams it to `out` (what `act-data read-hdf5` does, for
/// [`ConvertConfig::reader`]).
pub fn write_episode(path: &Path, out: &mut impl std::io::Write) -> Result<()> {
    let ep = read_episode(path)?;
    let t = ep.len;
    let mut arrays = vec![("qpos".to_string(), vec![t, ep.qpos.0])];
    if let Some((d, _)) = &ep.qvel {
        arrays.push(("qvel".into(), vec![t, *d]));
    }
    arrays.push(("action".into(), vec![t, ep.action.0]));
    for (cam, (h, w, _)) in &ep.images {
        arrays.push((format!("image:{cam}"), vec![t, *h, *w, 3]));
    }
    let header = Streamed {
        len: t,
        control_freq: ep.control_freq,
        sim: ep.sim,
        arrays,
    };
    let io = |e| DataError::io("<stdout>", e);
    let line = serde_json::to_string(&header).map_err(|e| DataError::Invalid(e.to_string()))?;
    writeln!(out, "{line}").map_err(io)?;
    let floats = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    out.write_all(&floats(&ep.qpos.1)).map_err(io)?;
    if let Some((_, v)) = &ep.qvel {
        out.write_all(&floats(v)).map_err(io)?;
    }
    out.write_all(&floats(&ep.action.1)).map_err(io)?;
    for (_, _, v) in ep.images.values() {
        out.write_all(v).map_err(io)?;
    }
    out.flush().map_err(io)
}

/// [`read_episode`] in a child process (`exe read-hdf5 path`): a crash there is an error here.
fn read_isolated(exe: &Path, path: &Path) -> Result<RawEpisode> {
    use std::io::{BufReader, Read};
    use std::process::{Command, Stdio};
    let mut child = Command::new(exe)
        .arg("read-hdf5")
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| DataError::io(exe, e))?;
    // Drained beside stdout, so a long message cannot fill its pipe and stall the child.
    let mut stderr = child.stderr.take().expect("piped");
    let errors = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
    let streamed = read_streamed(&mut stdout);
    drop(stdout);
    let status = child.wait().map_err(|e| DataError::io(exe, e))?;
    let stderr = errors.join().unwrap_or_default();
    if !status.success() {
        #[cfg(unix)]
        if let Some(sig) = std::os::unix::process::ExitStatusExt::signal(&status) {
            return Err(h5err(
                path,
                "/",
                format!(
                    "reading it crashed libhdf5 (signal {sig}): the file is damaged or not an HDF5 file"
                ),
            ));
        }
        // The child's own error, which names the file and the dataset.
        let msg = stderr
            .lines()
            .rev()
            .find_map(|l| l.strip_prefix("error: "))
            .unwrap_or(stderr.trim());
        return Err(DataError::Invalid(msg.to_string()));
    }
    streamed.map_err(|e| h5err(path, "/", format!("{} read-hdf5: {e}", exe.display())))
}

/// An episode as [`write_episode`] streams it.
fn read_streamed(r: &mut impl std::io::BufRead) -> std::result::Result<RawEpisode, String> {
    use std::io::{BufRead, Read};
    let mut line = String::new();
    r.take(1 << 20)
        .read_line(&mut line)
        .map_err(|e| e.to_string())?;
    let h: Streamed = serde_json::from_str(&line).map_err(|e| e.to_string())?;
    let mut ep = RawEpisode {
        qpos: (0, Vec::new()),
        qvel: None,
        action: (0, Vec::new()),
        images: BTreeMap::new(),
        len: h.len,
        control_freq: h.control_freq,
        sim: h.sim,
    };
    for (name, shape) in h.arrays {
        let elem = if name.starts_with("image:") { 1 } else { 4 };
        let n = shape
            .iter()
            .try_fold(elem, |n: usize, &d| n.checked_mul(d))
            .ok_or("an array's size overflows")?;
        let mut bytes = Vec::new();
        r.take(n as u64)
            .read_to_end(&mut bytes)
            .map_err(|e| e.to_string())?;
        if bytes.len() != n {
            return Err(format!("`{name}` ended after {} of {n} bytes", bytes.len()));
        }
        let floats = || {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect::<Vec<f32>>()
        };
        let cols = shape.get(1).copied().unwrap_or(0);
        match name.as_str() {
            "qpos" => ep.qpos = (cols, floats()),
            "qvel" => ep.qvel = Some((cols, floats())),
            "action" => ep.action = (cols, floats()),
            _ => {
                let cam = name.trim_start_matches("image:").to_string();
                let (h, w) = (cols, shape.get(2).copied().unwrap_or(0));
                ep.images.insert(cam, (h, w, bytes));
            }
        }
    }
    Ok(ep)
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
            check_declared(path, &name, &shape, 1)?;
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
    let reader = cfg.reader.as_deref();
    let first = load(&files[0], reader)?;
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
            None => load(path, reader)?,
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
