//! NumPy episodes into LeRobot v3.0: a folder of `.npz` files (`np.savez` or
//! `np.savez_compressed`), one episode each, in name order. Arrays are named by LeRobot feature
//! (`observation.state` [T, D], `action` [T, A], `observation.images.NAME` uint8 [T, H, W, 3]),
//! or renamed with `--map ARRAY=FEATURE`; other arrays are left out and reported.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Serialize;

use crate::error::{DataError, Result};
use crate::info::{Dtype, Feature};
use crate::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};

/// Parses `ARRAY=FEATURE`.
pub fn parse_map(s: &str) -> Result<(String, String), String> {
    let (a, f) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected ARRAY=FEATURE, e.g. qpos=observation.state"))?;
    let (a, f) = (a.trim(), f.trim());
    if a.is_empty() || f.is_empty() {
        return Err(format!("`{s}`: expected ARRAY=FEATURE"));
    }
    Ok((a.to_string(), f.to_string()))
}

#[derive(Debug, Clone)]
pub struct ImportConfig {
    pub fps: f64,
    /// The task of every frame (default: the folder's name).
    pub task: Option<String>,
    /// `(array, feature)` renames.
    pub maps: Vec<(String, String)>,
    pub image_storage: ImageStorage,
}

impl ImportConfig {
    pub fn new(fps: f64, maps: Vec<(String, String)>) -> Self {
        Self {
            fps,
            task: None,
            maps,
            image_storage: ImageStorage::Video,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub output: PathBuf,
    pub files: Vec<PathBuf>,
    pub episodes: usize,
    pub frames: usize,
    pub fps: f64,
    /// `array -> feature` as imported.
    pub mapping: Vec<(String, String)>,
    /// Arrays that were not imported.
    pub skipped: Vec<String>,
}

/// One `.npy` array: its shape and values (numbers as f64, or raw bytes for uint8).
#[derive(Debug, Clone)]
pub struct Array {
    pub shape: Vec<usize>,
    pub dtype: String,
    pub data: Values,
}

#[derive(Debug, Clone)]
pub enum Values {
    U8(Vec<u8>),
    F64(Vec<f64>),
}

/// The header dict's value for `key`: `'descr': '<f4'` -> `'<f4'`.
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

/// Parses one `.npy` file's bytes (format 1.0 to 3.0).
pub fn parse_npy(bytes: &[u8]) -> Result<Array, String> {
    let rest = bytes
        .strip_prefix(b"\x93NUMPY")
        .ok_or("not a .npy array (no \\x93NUMPY magic)")?;
    let (&major, rest) = rest.split_first().ok_or("cut off")?;
    let rest = rest.get(1..).ok_or("cut off")?;
    let (len, rest) = match major {
        1 => {
            let b = rest.get(..2).ok_or("cut off")?;
            (u16::from_le_bytes([b[0], b[1]]) as usize, &rest[2..])
        }
        2 | 3 => {
            let b = rest.get(..4).ok_or("cut off")?;
            (
                u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize,
                &rest[4..],
            )
        }
        v => return Err(format!(".npy format version {v}: expected 1, 2 or 3")),
    };
    let header = std::str::from_utf8(rest.get(..len).ok_or("header cut off")?)
        .map_err(|_| "header is not text")?;
    let body = &rest[len..];
    let descr = header_value(header, "descr")
        .ok_or("header without 'descr'")?
        .trim_matches(['\'', '"']);
    let fortran =
        header_value(header, "fortran_order").ok_or("header without 'fortran_order'")? == "True";
    let shape_text = header_value(header, "shape").ok_or("header without 'shape'")?;
    let shape: Vec<usize> = shape_text
        .trim_matches(['(', ')'])
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("shape {shape_text}"))
        })
        .collect::<Result<_, String>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("shape overflows")?;
    let (order, kind) = descr.split_at(1.min(descr.len()));
    let big = order == ">";
    if !matches!(order, "<" | ">" | "|" | "=") {
        return Err(format!(
            "dtype `{descr}`: expected a plain numeric dtype such as <f4"
        ));
    }
    let size: usize = kind.get(1..).and_then(|s| s.parse().ok()).ok_or_else(|| {
        format!("dtype `{descr}`: not a numeric dtype (object arrays are not read)")
    })?;
    let need = n.checked_mul(size).ok_or("size overflows")?;
    if body.len() < need {
        return Err(format!(
            "{need} bytes of data wanted, {} present",
            body.len()
        ));
    }
    let body = &body[..need];
    let word = |i: usize| -> [u8; 8] {
        let mut b = [0u8; 8];
        let s = &body[i * size..(i + 1) * size];
        if big {
            s.iter().rev().enumerate().for_each(|(k, &v)| b[k] = v);
        } else {
            b[..size].copy_from_slice(s);
        }
        b
    };
    let data = match (&kind[..1], size) {
        ("u", 1) | ("b", 1) => Values::U8(body.to_vec()),
        ("f", 4) => Values::F64(
            (0..n)
                .map(|i| {
                    f64::from(f32::from_le_bytes(
                        word(i)[..4].try_into().unwrap_or([0; 4]),
                    ))
                })
                .collect(),
        ),
        ("f", 8) => Values::F64((0..n).map(|i| f64::from_le_bytes(word(i))).collect()),
        ("i", 1 | 2 | 4 | 8) => Values::F64(
            (0..n)
                .map(|i| {
                    let shift = 64 - 8 * size as u32;
                    ((i64::from_le_bytes(word(i)) << shift) >> shift) as f64
                })
                .collect(),
        ),
        ("u", 2 | 4 | 8) => {
            Values::F64((0..n).map(|i| u64::from_le_bytes(word(i)) as f64).collect())
        }
        _ => {
            return Err(format!(
                "dtype `{descr}`: expected float, int, uint or bool"
            ));
        }
    };
    let data = if fortran && shape.len() > 1 {
        c_order(data, &shape)
    } else {
        data
    };
    Ok(Array {
        shape,
        dtype: descr.to_string(),
        data,
    })
}

/// A Fortran-order array in C order.
fn c_order(data: Values, shape: &[usize]) -> Values {
    let n: usize = shape.iter().product();
    // Index i in C order -> its place in Fortran order.
    let src = |i: usize| {
        let (mut rem, mut f, mut stride) = (i, 0, 1);
        let mut strides = vec![0; shape.len()];
        for (k, &d) in shape.iter().enumerate() {
            strides[k] = stride;
            stride *= d;
        }
        for k in (0..shape.len()).rev() {
            f += (rem % shape[k]) * strides[k];
            rem /= shape[k];
        }
        f
    };
    match data {
        Values::U8(v) => Values::U8((0..n).map(|i| v[src(i)]).collect()),
        Values::F64(v) => Values::F64((0..n).map(|i| v[src(i)]).collect()),
    }
}

/// Every array of an `.npz` file, by name (without `.npy`).
pub fn read_npz(path: &Path) -> Result<BTreeMap<String, Array>> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(file)
        .map_err(|e| DataError::record(path, "archive", format!("not an .npz (zip) file: {e}")))?;
    let mut out = BTreeMap::new();
    for i in 0..zip.len() {
        let mut entry = zip
            .by_index(i)
            .map_err(|e| DataError::record(path, format!("entry {i}"), e.to_string()))?;
        let name = entry
            .name()
            .map_err(|e| DataError::record(path, format!("entry {i}"), e.to_string()))?
            .to_string();
        let Some(array) = name.strip_suffix(".npy") else {
            continue;
        };
        // The declared size only sizes the first allocation.
        let mut bytes = Vec::with_capacity((entry.size() as usize).min(1 << 28));
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| DataError::record(path, &name, format!("cannot read: {e}")))?;
        let a = parse_npy(&bytes).map_err(|e| DataError::record(path, &name, e))?;
        out.insert(array.to_string(), a);
    }
    Ok(out)
}

fn is_feature(name: &str) -> bool {
    name == "action" || name.starts_with("observation.")
}

/// `.npz` files of `dir` in name order.
fn npz_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        if p.extension().and_then(|e| e.to_str()) == Some("npz") {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no .npz files",
            dir.display()
        )));
    }
    Ok(files)
}

/// One file's arrays under their feature names, what was renamed, and what was left out.
struct NpzEpisode {
    arrays: BTreeMap<String, Array>,
    mapping: Vec<(String, String)>,
    skipped: Vec<String>,
}

/// One file's arrays under their feature names, checked.
fn episode(path: &Path, maps: &[(String, String)]) -> Result<NpzEpisode> {
    let arrays = read_npz(path)?;
    for (a, _) in maps {
        if !arrays.contains_key(a) {
            return Err(DataError::field(
                path,
                a,
                format!(
                    "no such array (the file has {})",
                    arrays.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    let mut mapping = Vec::new();
    let mut skipped = Vec::new();
    let mut out = BTreeMap::new();
    for (name, a) in arrays {
        let feature = match maps.iter().find(|(k, _)| *k == name) {
            Some((_, f)) => f.clone(),
            None if is_feature(&name) => name.clone(),
            None => {
                skipped.push(name);
                continue;
            }
        };
        let bad = |msg: String| DataError::field(path, &name, msg);
        if feature.starts_with("observation.images.") {
            if a.shape.len() != 4 || a.shape[3] != 3 || !matches!(a.data, Values::U8(_)) {
                return Err(bad(format!(
                    "{} {:?}: a camera is uint8 [T, H, W, 3]",
                    a.dtype, a.shape
                )));
            }
        } else {
            if !(1..=2).contains(&a.shape.len()) {
                return Err(bad(format!("shape {:?}: expected [T] or [T, D]", a.shape)));
            }
            if let Values::F64(v) = &a.data
                && let Some(i) = v.iter().position(|x| !x.is_finite())
            {
                let d = a.shape.get(1).copied().unwrap_or(1);
                return Err(bad(format!(
                    "non-finite value {} at row {}, column {}",
                    v[i],
                    i / d,
                    i % d
                )));
            }
        }
        if out.contains_key(&feature) {
            return Err(bad(format!("a second array for `{feature}`")));
        }
        mapping.push((name.clone(), feature.clone()));
        out.insert(feature, a);
    }
    if out.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no array is a LeRobot feature (observation.state, action, observation.images.NAME); rename with --map ARRAY=FEATURE",
            path.display()
        )));
    }
    let t = out.values().map(|a| a.shape[0]).collect::<Vec<_>>();
    if t.iter().any(|&n| n != t[0]) {
        let lens: Vec<String> = out
            .iter()
            .map(|(k, a)| format!("{k} {}", a.shape[0]))
            .collect();
        return Err(DataError::Invalid(format!(
            "{}: the arrays differ in length: {}",
            path.display(),
            lens.join(", ")
        )));
    }
    Ok(NpzEpisode {
        arrays: out,
        mapping,
        skipped,
    })
}

fn feature_of(name: &str, a: &Array) -> Feature {
    if name.starts_with("observation.images.") {
        Feature::new(Dtype::Video, &a.shape[1..])
    } else {
        Feature::new(Dtype::Float32, &[a.shape.get(1).copied().unwrap_or(1)])
    }
}

/// Converts every `.npz` of `dir` into a LeRobot v3.0 dataset at `out`.
pub fn import(dir: &Path, out: &Path, cfg: &ImportConfig) -> Result<ImportReport> {
    if !(cfg.fps > 0.0 && cfg.fps.is_finite()) {
        return Err(DataError::Invalid(format!(
            "--fps {}: expected a positive frequency",
            cfg.fps
        )));
    }
    let files = npz_files(dir)?;
    let task = cfg.task.clone().unwrap_or_else(|| {
        dir.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "NumPy episodes".into())
    });
    let bar = crate::progress::bar(files.len() as u64, "files", "converting");
    let mut writer: Option<(DatasetWriter, IndexMap<String, Feature>)> = None;
    let mut report = ImportReport {
        output: out.to_path_buf(),
        files: files.clone(),
        episodes: 0,
        frames: 0,
        fps: cfg.fps,
        mapping: Vec::new(),
        skipped: Vec::new(),
    };
    for path in &files {
        bar.inc(1);
        let NpzEpisode {
            arrays,
            mapping,
            skipped,
        } = episode(path, &cfg.maps)?;
        let (w, features) = match &mut writer {
            Some(w) => w,
            None => {
                let features: IndexMap<String, Feature> = arrays
                    .iter()
                    .map(|(k, a)| (k.clone(), feature_of(k, a)))
                    .collect();
                let mut wc = WriterConfig::new(cfg.fps, features.clone());
                wc.image_storage = cfg.image_storage;
                wc.notes = vec![format!(
                    "Converted by `act-data convert --from numpy` from {} .npz files in `{}`, one episode each, at {} fps.",
                    files.len(),
                    dir.display(),
                    cfg.fps
                )];
                report.mapping = mapping;
                report.skipped = skipped;
                writer.insert((DatasetWriter::create(out, wc)?, features))
            }
        };
        let keys: Vec<&String> = arrays.keys().collect();
        if keys.len() != features.len()
            || features.iter().any(|(k, f)| {
                arrays.get(k).map(|a| feature_of(k, a).shape) != Some(f.shape.clone())
            })
        {
            let got: Vec<String> = arrays
                .iter()
                .map(|(k, a)| format!("{k} {:?}", a.shape))
                .collect();
            let want: Vec<String> = features
                .iter()
                .map(|(k, f)| format!("{k} {:?}", f.shape))
                .collect();
            return Err(DataError::Invalid(format!(
                "{}: features {} differ from the first file's ({}): {}",
                path.display(),
                got.join(", "),
                files[0].display(),
                want.join(", ")
            )));
        }
        let len = arrays.values().next().map_or(0, |a| a.shape[0]);
        let mut numeric = BTreeMap::new();
        let mut images = BTreeMap::new();
        for (k, a) in arrays {
            match a.data {
                Values::U8(v) if k.starts_with("observation.images.") => {
                    images.insert(k, v);
                }
                Values::U8(v) => {
                    numeric.insert(k, v.into_iter().map(f32::from).collect());
                }
                Values::F64(v) => {
                    numeric.insert(k, v.into_iter().map(|x| x as f32).collect());
                }
            }
        }
        w.add_episode(EpisodeData {
            tasks: vec![task.clone(); len],
            numeric,
            images,
            timestamps: None,
        })
        .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
        report.episodes += 1;
        report.frames += len;
    }
    bar.finish_and_clear();
    let Some((w, _)) = writer else {
        return Err(DataError::Invalid(format!(
            "{}: no episodes",
            dir.display()
        )));
    };
    report.output = w.finish()?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, fortran: bool, shape: &str, body: &[u8]) -> Vec<u8> {
        let mut h = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
            if fortran { "True" } else { "False" }
        );
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        out.extend_from_slice(h.as_bytes());
        out.extend_from_slice(body);
        out
    }

    #[test]
    fn npy_dtypes_orders_and_shapes() {
        let body: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse_npy(&npy("<f4", false, "(2, 3)", &body)).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        let Values::F64(v) = a.data else { panic!() };
        assert_eq!(v, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        // The same memory in Fortran order is the transpose.
        let a = parse_npy(&npy("<f4", true, "(3, 2)", &body)).unwrap();
        let Values::F64(v) = a.data else { panic!() };
        assert_eq!(v, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
        let be: Vec<u8> = [-2i16, 7].iter().flat_map(|v| v.to_be_bytes()).collect();
        let a = parse_npy(&npy(">i2", false, "(2,)", &be)).unwrap();
        let Values::F64(v) = a.data else { panic!() };
        assert_eq!(v, vec![-2.0, 7.0]);
        assert!(parse_npy(&npy("|O", false, "(2,)", &[0; 16])).is_err());
        assert!(parse_npy(&npy("<f8", false, "(4,)", &[0; 16])).is_err());
    }
}
