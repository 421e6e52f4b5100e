//! RLDS into LeRobot v3.0: every episode (one `tf.train.Example` per TFRecord record) becomes a
//! LeRobot episode, its steps the frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use prost::Message;
use serde::Serialize;
use serde_json::Value;

use super::dataset_dir::{DatasetDir, STEPS};
use super::example::{Example, Feature, Kind};
use super::features::{Spec, kind_of};
use super::tfrecord::Records;
use crate::error::{DataError, Result};
use crate::info::{Dtype, Feature as LeFeature};
use crate::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};

/// The LeRobot name `--map` gives the language instruction.
pub const TASK: &str = "task";

#[derive(Debug, Clone)]
pub struct ImportConfig {
    /// Frames per second: RLDS has no timestamps. Default: `fps` in the dataset's metadata.json.
    pub fps: Option<f64>,
    pub split: String,
    /// `(step key, LeRobot feature)` overrides, in order: several keys to one feature are
    /// concatenated; an empty feature drops the key's default mapping.
    pub maps: Vec<(String, String)>,
    /// The task of episodes without a language instruction (default: the dataset's name).
    pub task: Option<String>,
    pub image_storage: ImageStorage,
}

impl Default for ImportConfig {
    fn default() -> Self {
        Self {
            fps: None,
            split: "train".into(),
            maps: Vec::new(),
            task: None,
            image_storage: ImageStorage::Video,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub output: PathBuf,
    pub source: PathBuf,
    pub name: String,
    pub version: String,
    pub split: String,
    pub episodes: usize,
    pub frames: usize,
    pub fps: f64,
    /// `steps/KEY -> feature` as imported.
    pub mapping: Vec<(String, String)>,
    /// Step keys that were not imported.
    pub skipped: Vec<String>,
    pub shards: Vec<PathBuf>,
}

/// Where one LeRobot feature comes from.
#[derive(Debug, Clone)]
enum Target {
    Numeric {
        name: String,
        sources: Vec<NumericSource>,
    },
    Camera {
        name: String,
        key: String,
        /// `(h, w)` when features.json fixes it.
        size: Option<(usize, usize)>,
    },
    Task {
        key: String,
    },
}

#[derive(Debug, Clone)]
struct NumericSource {
    key: String,
    per_step: usize,
    dtype: String,
    shape: Vec<i64>,
    raw_bytes: bool,
}

impl Target {
    fn name(&self) -> &str {
        match self {
            Target::Numeric { name, .. } | Target::Camera { name, .. } => name,
            Target::Task { .. } => TASK,
        }
    }
}

/// Parses `KEY=FEATURE`.
pub fn parse_map(s: &str) -> Result<(String, String), String> {
    let (k, f) = s.split_once('=').ok_or_else(|| {
        format!("`{s}`: expected STEP_KEY=FEATURE, e.g. observation/joint_pos=observation.state")
    })?;
    let k = k.trim().trim_start_matches("steps/").trim_matches('/');
    if k.is_empty() {
        return Err(format!("`{s}`: empty step key"));
    }
    Ok((k.to_string(), f.trim().to_string()))
}

fn is_numeric(dtype: &str) -> bool {
    dtype == "bool"
        || dtype.starts_with("float")
        || dtype.starts_with("int")
        || dtype.starts_with("uint")
        || dtype == "bfloat16"
}

/// The default mapping: `observation/state` to `observation.state`, every image under
/// `observation/` to `observation.images.<name>`, `action` to `action`, and
/// `language_instruction` to the task; then the `--map` overrides.
fn mapping(
    steps: &[(String, Spec)],
    maps: &[(String, String)],
    features_json: &Path,
) -> Result<Vec<(String, String)>> {
    let mut pairs: Vec<(String, String)> = Vec::new();
    for (key, spec) in steps {
        let target = match (key.as_str(), spec) {
            ("observation/state", Spec::Tensor { .. }) => Some("observation.state".to_string()),
            ("action", Spec::Tensor { .. }) => Some("action".to_string()),
            ("language_instruction", Spec::Text) => Some(TASK.to_string()),
            (k, Spec::Image { .. }) => k
                .strip_prefix("observation/")
                .map(|cam| format!("observation.images.{}", cam.replace('/', "."))),
            _ => None,
        };
        if let Some(t) = target {
            pairs.push((key.clone(), t));
        }
    }
    let known: Vec<&str> = steps.iter().map(|(k, _)| k.as_str()).collect();
    let mut explicit: Vec<(String, String)> = Vec::new();
    for (key, feature) in maps {
        if !known.contains(&key.as_str()) {
            return Err(DataError::field(
                features_json,
                format!("{STEPS}/{key}"),
                format!(
                    "--map names a step key features.json does not have (step keys: {known:?})"
                ),
            ));
        }
        pairs.retain(|(k, _)| k != key);
        if !feature.is_empty() {
            explicit.push((key.clone(), feature.clone()));
        }
    }
    // An explicitly mapped feature replaces its default source.
    pairs.retain(|(_, f)| !explicit.iter().any(|(_, g)| g == f));
    pairs.extend(explicit);
    Ok(pairs)
}

fn targets(
    steps: &[(String, Spec)],
    pairs: &[(String, String)],
    features_json: &Path,
) -> Result<Vec<Target>> {
    let spec_of = |k: &str| {
        steps
            .iter()
            .find(|(s, _)| s == k)
            .map(|(_, s)| s)
            .expect("mapped keys exist")
    };
    let bad = |k: &str, msg: String| DataError::field(features_json, format!("{STEPS}/{k}"), msg);
    let mut out: Vec<Target> = Vec::new();
    for (key, feature) in pairs {
        let spec = spec_of(key);
        if feature == TASK {
            if !matches!(spec, Spec::Text) {
                return Err(bad(
                    key,
                    format!("is {}: the task needs text", kind_of(spec)),
                ));
            }
            if out.iter().any(|t| matches!(t, Target::Task { .. })) {
                return Err(bad(key, "a second step key mapped to the task".into()));
            }
            out.push(Target::Task { key: key.clone() });
        } else if feature.starts_with("observation.images.") {
            let Spec::Image { shape, .. } = spec else {
                return Err(bad(
                    key,
                    format!(
                        "is {}: camera feature `{feature}` needs an image",
                        kind_of(spec)
                    ),
                ));
            };
            if out.iter().any(|t| t.name() == feature) {
                return Err(bad(
                    key,
                    format!("a second step key mapped to camera `{feature}`"),
                ));
            }
            let size = match shape.as_slice() {
                [h, w, c] if *c == 3 || *c == -1 => {
                    (*h > 0 && *w > 0).then_some((*h as usize, *w as usize))
                }
                _ => {
                    return Err(bad(
                        key,
                        format!("image shape {shape:?}: expected [height, width, 3]"),
                    ));
                }
            };
            out.push(Target::Camera {
                name: feature.clone(),
                key: key.clone(),
                size,
            });
        } else {
            let Spec::Tensor {
                shape,
                dtype,
                encoding,
            } = spec
            else {
                return Err(bad(
                    key,
                    format!("is {}: `{feature}` needs a numeric tensor", kind_of(spec)),
                ));
            };
            if !is_numeric(dtype) {
                return Err(bad(
                    key,
                    format!("dtype {dtype}: `{feature}` needs numbers"),
                ));
            }
            let per_step = Spec::per_step(shape).ok_or_else(|| {
                bad(
                    key,
                    format!("shape {shape:?} has an unknown dimension: act-data imports fixed-shape step features"),
                )
            })?;
            let raw_bytes = match encoding.as_str() {
                "none" | "" => false,
                "bytes" => true,
                other => {
                    return Err(bad(
                        key,
                        format!("tensor encoding `{other}`: act-data reads `none` and `bytes`"),
                    ));
                }
            };
            let src = NumericSource {
                key: key.clone(),
                per_step,
                dtype: dtype.clone(),
                shape: shape.clone(),
                raw_bytes,
            };
            match out.iter_mut().find(|t| t.name() == feature) {
                Some(Target::Numeric { sources, .. }) => sources.push(src),
                Some(_) => unreachable!("cameras and the task have their own names"),
                None => out.push(Target::Numeric {
                    name: feature.clone(),
                    sources: vec![src],
                }),
            }
        }
    }
    if !out.iter().any(|t| t.name() == "action") {
        let action_keys: Vec<&str> = steps
            .iter()
            .map(|(k, _)| k.as_str())
            .filter(|k| k.starts_with("action"))
            .collect();
        return Err(DataError::field(
            features_json,
            format!("{STEPS}/action"),
            format!(
                "no step tensor maps to `action` (action keys here: {action_keys:?}); \
                 name them with --map KEY=action (several are concatenated in order)"
            ),
        ));
    }
    // LeRobot's order: observations, cameras, then the action.
    out.sort_by_key(|t| match t {
        Target::Numeric { name, .. } if name == "action" => 2,
        Target::Camera { .. } => 1,
        Target::Task { .. } => 3,
        Target::Numeric { .. } => 0,
    });
    Ok(out)
}

/// One record's step features, found and shape-checked.
struct EpisodeReader<'a> {
    shard: &'a Path,
    record: usize,
    features: BTreeMap<String, Feature>,
}

impl EpisodeReader<'_> {
    fn bad(&self, key: &str, msg: String) -> DataError {
        DataError::field(self.shard, format!("record {} `{key}`", self.record), msg)
    }

    fn get(&self, key: &str) -> Result<&Kind> {
        self.features
            .get(key)
            .and_then(|f| f.kind.as_ref())
            .ok_or_else(|| self.bad(key, "missing (features.json declares it)".into()))
    }

    /// The number of steps: `is_first`'s length where present, else the first source's.
    fn steps(&self, targets: &[Target]) -> Result<usize> {
        let key = format!("{STEPS}/is_first");
        if let Ok(Kind::Int64List(l)) = self.get(&key) {
            return Ok(l.value.len());
        }
        let first = targets.first().expect("action is always a target");
        match first {
            Target::Numeric { sources, .. } => {
                let s = &sources[0];
                let key = format!("{STEPS}/{}", s.key);
                Ok(match self.get(&key)? {
                    Kind::FloatList(l) => l.value.len() / s.per_step.max(1),
                    Kind::Int64List(l) => l.value.len() / s.per_step.max(1),
                    Kind::BytesList(l) => l.value.len(),
                })
            }
            Target::Camera { key, .. } | Target::Task { key } => {
                match self.get(&format!("{STEPS}/{key}"))? {
                    Kind::BytesList(l) => Ok(l.value.len()),
                    other => Err(self.bad(key, format!("{}: expected bytes", kind_name(other)))),
                }
            }
        }
    }

    fn numeric(&self, s: &NumericSource, n: usize) -> Result<Vec<f32>> {
        let key = format!("{STEPS}/{}", s.key);
        let want = n * s.per_step;
        let values: Vec<f32> = match (self.get(&key)?, s.raw_bytes) {
            (Kind::FloatList(l), false) => l.value.clone(),
            (Kind::Int64List(l), false) => l.value.iter().map(|&v| v as f32).collect(),
            (Kind::BytesList(l), true) => {
                if l.value.len() != n {
                    return Err(self.bad(
                        &key,
                        format!("{} encoded tensors for {n} steps", l.value.len()),
                    ));
                }
                let mut out = Vec::with_capacity(want);
                for (t, b) in l.value.iter().enumerate() {
                    let v = from_le_bytes(b, &s.dtype).ok_or_else(|| {
                        self.bad(
                            &key,
                            format!(
                                "step {t}: {} bytes do not hold {} {}",
                                b.len(),
                                s.per_step,
                                s.dtype
                            ),
                        )
                    })?;
                    if v.len() != s.per_step {
                        return Err(self.bad(
                            &key,
                            format!(
                                "step {t}: {} values, expected {} (shape {:?})",
                                v.len(),
                                s.per_step,
                                s.shape
                            ),
                        ));
                    }
                    out.extend(v);
                }
                out
            }
            (other, _) => {
                return Err(self.bad(
                    &key,
                    format!(
                        "holds a {}: features.json declares {} {:?}",
                        kind_name(other),
                        s.dtype,
                        s.shape
                    ),
                ));
            }
        };
        if values.len() != want {
            return Err(self.bad(
                &key,
                format!(
                    "{} values for {n} steps: expected {n} x {} (shape {:?} per step; a step whose shape changes?)",
                    values.len(),
                    s.per_step,
                    s.shape
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(self.bad(
                &key,
                format!(
                    "non-finite value {} at step {}, index {}",
                    values[i],
                    i / s.per_step,
                    i % s.per_step
                ),
            ));
        }
        Ok(values)
    }

    fn bytes(&self, key: &str, n: usize) -> Result<&[Vec<u8>]> {
        let key = format!("{STEPS}/{key}");
        match self.get(&key)? {
            Kind::BytesList(l) if l.value.len() == n => Ok(&l.value),
            Kind::BytesList(l) => {
                Err(self.bad(&key, format!("{} entries for {n} steps", l.value.len())))
            }
            other => Err(self.bad(
                &key,
                format!("holds a {}: expected bytes", kind_name(other)),
            )),
        }
    }

    /// `is_first` only at step 0, `is_last` only at the last step, where the flags are present.
    fn check_flags(&self, n: usize) -> Result<()> {
        for (flag, at) in [("is_first", 0), ("is_last", n.saturating_sub(1))] {
            let key = format!("{STEPS}/{flag}");
            let Some(f) = self.features.get(&key) else {
                continue;
            };
            let Some(Kind::Int64List(l)) = &f.kind else {
                return Err(self.bad(
                    &key,
                    format!("holds a {}: expected booleans", f.kind_name()),
                ));
            };
            if l.value.len() != n {
                return Err(self.bad(&key, format!("{} flags for {n} steps", l.value.len())));
            }
            if let Some(t) = (0..n).find(|&t| (l.value[t] != 0) != (t == at)) {
                return Err(self.bad(
                    &key,
                    format!(
                        "step {t} of {n} has {flag} = {}: expected true at step {at} only",
                        l.value[t] != 0
                    ),
                ));
            }
        }
        Ok(())
    }
}

fn kind_name(k: &Kind) -> &'static str {
    match k {
        Kind::BytesList(_) => "bytes_list",
        Kind::FloatList(_) => "float_list",
        Kind::Int64List(_) => "int64_list",
    }
}

/// Raw little-endian values of `dtype` (TFDS's `encoding="bytes"`).
fn from_le_bytes(b: &[u8], dtype: &str) -> Option<Vec<f32>> {
    macro_rules! read {
        ($t:ty) => {{
            const N: usize = std::mem::size_of::<$t>();
            if !b.len().is_multiple_of(N) {
                return None;
            }
            b.chunks_exact(N)
                .map(|c| <$t>::from_le_bytes(c.try_into().expect("N bytes")) as f32)
                .collect()
        }};
    }
    Some(match dtype {
        "float32" => read!(f32),
        "float64" => read!(f64),
        "int8" => read!(i8),
        "uint8" => read!(u8),
        "int16" => read!(i16),
        "uint16" => read!(u16),
        "int32" => read!(i32),
        "uint32" => read!(u32),
        "int64" => read!(i64),
        "uint64" => read!(u64),
        "bool" => b.iter().map(|&v| f32::from(v != 0)).collect(),
        _ => return None,
    })
}

/// The fps: `--fps`, else `fps` (or `control_frequency`) in metadata.json.
fn fps(dir: &DatasetDir, given: Option<f64>) -> Result<(f64, String)> {
    if let Some(f) = given {
        if !(f.is_finite() && f > 0.0) {
            return Err(DataError::Invalid(format!(
                "--fps {f}: expected a positive number"
            )));
        }
        return Ok((f, "--fps".into()));
    }
    let meta = dir.root.join("metadata.json");
    if meta.exists() {
        let v: Value = crate::error::read_json(&meta)?;
        for key in ["fps", "control_frequency", "control_freq"] {
            if let Some(f) = v.get(key).and_then(Value::as_f64)
                && f.is_finite()
                && f > 0.0
            {
                return Ok((f, format!("{} `{key}`", meta.display())));
            }
        }
    }
    Err(DataError::Invalid(format!(
        "{}: RLDS stores no timestamps and the dataset's metadata.json gives no `fps`: \
         pass --fps F (the rate the steps were recorded at)",
        dir.root.display()
    )))
}

/// Converts split `cfg.split` of the RLDS dataset at `dir` into a LeRobot v3.0 dataset at `out`.
pub fn import(dir: &Path, out: &Path, cfg: &ImportConfig) -> Result<ImportReport> {
    let dir = DatasetDir::open(dir)?;
    let (fps, fps_from) = fps(&dir, cfg.fps)?;
    let features_json = dir.root.join("features.json");
    let pairs = mapping(&dir.features.steps, &cfg.maps, &features_json)?;
    let targets = targets(&dir.features.steps, &pairs, &features_json)?;
    let shards = dir.shards(&cfg.split)?;
    let expected: usize = dir.split_lengths(&cfg.split)?.iter().sum();
    let default_task = cfg.task.clone().unwrap_or_else(|| dir.name.clone());

    // Camera sizes come from features.json where fixed, else from the first frame.
    let mut camera_size: BTreeMap<String, (usize, usize)> = targets
        .iter()
        .filter_map(|t| match t {
            Target::Camera {
                name,
                size: Some(s),
                ..
            } => Some((name.clone(), *s)),
            _ => None,
        })
        .collect();

    let mut writer: Option<DatasetWriter> = None;
    let mut frames = 0;
    let mut episodes = 0;
    let bar = crate::progress::bar(expected as u64, "episodes", "importing RLDS");
    for shard in &shards {
        for (record, bytes) in Records::open(shard)?.enumerate() {
            let bytes = bytes?;
            let example = Example::decode(bytes.as_slice()).map_err(|e| {
                DataError::field(
                    shard,
                    format!("record {record}"),
                    format!("not a tf.train.Example: {e}"),
                )
            })?;
            let ep = EpisodeReader {
                shard,
                record,
                features: example.features.map(|f| f.feature).unwrap_or_default(),
            };
            let n = ep.steps(&targets)?;
            if n == 0 {
                tracing::warn!(shard = %shard.display(), record, "an episode with no steps: skipped");
                continue;
            }
            ep.check_flags(n)?;
            let mut data = EpisodeData {
                tasks: vec![default_task.clone(); n],
                ..Default::default()
            };
            for t in &targets {
                match t {
                    Target::Numeric { name, sources } => {
                        let cols: Vec<Vec<f32>> = sources
                            .iter()
                            .map(|s| ep.numeric(s, n))
                            .collect::<Result<_>>()?;
                        let dim: usize = sources.iter().map(|s| s.per_step).sum();
                        let mut v = Vec::with_capacity(n * dim);
                        for step in 0..n {
                            for (s, c) in sources.iter().zip(&cols) {
                                v.extend_from_slice(&c[step * s.per_step..(step + 1) * s.per_step]);
                            }
                        }
                        data.numeric.insert(name.clone(), v);
                    }
                    Target::Camera { name, key, .. } => {
                        let encoded = ep.bytes(key, n)?;
                        let mut rgb = Vec::new();
                        for (step, b) in encoded.iter().enumerate() {
                            let at = || format!("record {record} step {step} `{STEPS}/{key}`");
                            let (size, pixels) = crate::video::decode_rgb(b).map_err(|e| {
                                DataError::field(
                                    shard,
                                    at(),
                                    format!("the image does not decode: {e}"),
                                )
                            })?;
                            let want = *camera_size.entry(name.clone()).or_insert(size);
                            if size != want {
                                return Err(DataError::field(
                                    shard,
                                    at(),
                                    format!(
                                        "a {}x{} image (HxW), expected {}x{}: a camera's frames must keep one size",
                                        size.0, size.1, want.0, want.1
                                    ),
                                ));
                            }
                            rgb.extend_from_slice(&pixels);
                        }
                        data.images.insert(name.clone(), rgb);
                    }
                    Target::Task { key } => {
                        for (step, b) in ep.bytes(key, n)?.iter().enumerate() {
                            let s = std::str::from_utf8(b).map_err(|e| {
                                DataError::field(
                                    shard,
                                    format!("record {record} step {step} `{STEPS}/{key}`"),
                                    format!("not UTF-8 text: {e}"),
                                )
                            })?;
                            if !s.is_empty() {
                                data.tasks[step] = s.to_string();
                            }
                        }
                    }
                }
            }
            if writer.is_none() {
                writer = Some(DatasetWriter::create(
                    out,
                    writer_config(
                        &dir,
                        &targets,
                        &data,
                        &camera_size,
                        fps,
                        &fps_from,
                        cfg,
                        &pairs,
                    )?,
                )?);
            }
            frames += n;
            episodes += 1;
            writer
                .as_mut()
                .expect("created above")
                .add_episode(data)
                .map_err(|e| {
                    DataError::Invalid(format!("{} record {record}: {e}", shard.display()))
                })?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    if episodes != expected {
        tracing::warn!(
            read = episodes,
            expected,
            "dataset_info.json's shard lengths disagree with the records read"
        );
    }
    let writer = writer.ok_or_else(|| {
        DataError::Invalid(format!(
            "{}: split `{}` holds no episodes with steps",
            dir.root.display(),
            cfg.split
        ))
    })?;
    let output = writer.finish()?;
    let mapped: Vec<&str> = pairs.iter().map(|(k, _)| k.as_str()).collect();
    Ok(ImportReport {
        output,
        source: dir.root.clone(),
        name: dir.name.clone(),
        version: dir.version.clone(),
        split: cfg.split.clone(),
        episodes,
        frames,
        fps,
        mapping: pairs
            .iter()
            .map(|(k, f)| (format!("{STEPS}/{k}"), f.clone()))
            .collect(),
        skipped: dir
            .features
            .steps
            .iter()
            .map(|(k, _)| k.as_str())
            .filter(|k| !mapped.contains(k))
            .map(|k| format!("{STEPS}/{k}"))
            .collect(),
        shards,
    })
}

#[allow(clippy::too_many_arguments)]
fn writer_config(
    dir: &DatasetDir,
    targets: &[Target],
    first: &EpisodeData,
    camera_size: &BTreeMap<String, (usize, usize)>,
    fps: f64,
    fps_from: &str,
    cfg: &ImportConfig,
    pairs: &[(String, String)],
) -> Result<WriterConfig> {
    let mut features = IndexMap::new();
    for t in targets {
        match t {
            Target::Numeric { name, sources } => {
                let dim = first.numeric[name].len() / first.len();
                let names: Vec<String> = sources
                    .iter()
                    .flat_map(|s| {
                        let leaf = s.key.rsplit('/').next().unwrap_or(&s.key).to_string();
                        (0..s.per_step).map(move |i| {
                            if s.per_step == 1 {
                                leaf.clone()
                            } else {
                                format!("{leaf}_{i}")
                            }
                        })
                    })
                    .collect();
                features.insert(
                    name.clone(),
                    LeFeature {
                        names: serde_json::json!({ "axes": names }),
                        ..LeFeature::new(Dtype::Float32, &[dim])
                    },
                );
            }
            Target::Camera { name, .. } => {
                let (h, w) = camera_size[name];
                features.insert(name.clone(), LeFeature::new(Dtype::Video, &[h, w, 3]));
            }
            Target::Task { .. } => {}
        }
    }
    let mut wc = WriterConfig::new(fps, features);
    wc.image_storage = cfg.image_storage;
    wc.notes = vec![
        format!(
            "Imported from the RLDS (TFDS) dataset `{}` version {}, split `{}`, at {}, by `act-data convert --from rlds`.",
            dir.name,
            dir.version,
            cfg.split,
            dir.root.display()
        ),
        format!(
            "Step keys: {}.",
            pairs
                .iter()
                .map(|(k, f)| format!("`{STEPS}/{k}` to `{f}`"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        format!("Timestamps are frame_index / {fps} (RLDS has none; the rate from {fps_from})."),
    ];
    Ok(wc)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensor(shape: &[i64]) -> Spec {
        Spec::Tensor {
            shape: shape.to_vec(),
            dtype: "float32".into(),
            encoding: "none".into(),
        }
    }

    #[test]
    fn maps_override_and_concatenate() {
        let steps = vec![
            ("observation/state".to_string(), tensor(&[7])),
            ("observation/joint_pos".to_string(), tensor(&[6])),
            (
                "observation/image".to_string(),
                Spec::Image {
                    shape: vec![64, 64, 3],
                    format: "jpeg".into(),
                },
            ),
            ("action/world_vector".to_string(), tensor(&[3])),
            ("action/gripper".to_string(), tensor(&[])),
            ("language_instruction".to_string(), Spec::Text),
        ];
        let p = Path::new("features.json");
        // Without a map there is no `action` tensor: the error names the action keys.
        let pairs = mapping(&steps, &[], p).unwrap();
        let err = targets(&steps, &pairs, p).unwrap_err().to_string();
        assert!(
            err.contains("action/world_vector") && err.contains("--map"),
            "{err}"
        );
        let maps: Vec<(String, String)> = [
            "action/world_vector=action",
            "steps/action/gripper=action",
            "observation/joint_pos=observation.state",
        ]
        .iter()
        .map(|s| parse_map(s).unwrap())
        .collect();
        let pairs = mapping(&steps, &maps, p).unwrap();
        let t = targets(&steps, &pairs, p).unwrap();
        let names: Vec<&str> = t.iter().map(Target::name).collect();
        assert_eq!(
            names,
            [
                "observation.state",
                "observation.images.image",
                "action",
                "task"
            ]
        );
        let Target::Numeric { sources, .. } = &t[0] else {
            panic!()
        };
        assert_eq!(sources.len(), 1);
        assert_eq!(sources[0].key, "observation/joint_pos");
        let Target::Numeric { sources, .. } = &t[2] else {
            panic!()
        };
        assert_eq!(
            sources.iter().map(|s| s.per_step).collect::<Vec<_>>(),
            [3, 1]
        );
        let err = mapping(&steps, &[parse_map("observation/nope=action").unwrap()], p)
            .unwrap_err()
            .to_string();
        assert!(err.contains("steps/observation/nope"), "{err}");
    }
}
