//! TFDS's `features.json`: the serialized `FeaturesDict`, as TFDS's `FeatureConnector.to_json`
//! writes it (`pythonClassName` plus the feature's own proto as JSON). RLDS puts the steps under
//! `steps`, a `Dataset` of a `FeaturesDict`, with `episode_metadata` beside it.

use indexmap::IndexMap;
use serde_json::{Value, json};

const DICT: &str = "tensorflow_datasets.core.features.features_dict.FeaturesDict";
const DATASET: &str = "tensorflow_datasets.core.features.dataset_feature.Dataset";
const TENSOR: &str = "tensorflow_datasets.core.features.tensor_feature.Tensor";
const SCALAR: &str = "tensorflow_datasets.core.features.scalar.Scalar";
const IMAGE: &str = "tensorflow_datasets.core.features.image_feature.Image";
const TEXT: &str = "tensorflow_datasets.core.features.text_feature.Text";

/// One feature of the tree.
#[derive(Debug, Clone, PartialEq)]
pub enum Spec {
    Dict(IndexMap<String, Spec>),
    /// `Tensor`, `Scalar` (shape `[]`) and `ClassLabel` (an int64 scalar); `-1` for an unknown
    /// dimension.
    Tensor {
        shape: Vec<i64>,
        dtype: String,
        /// `none` (a float_list or int64_list) or `bytes` (each step's raw little-endian
        /// values in a bytes_list); TFDS also has `zlib`.
        encoding: String,
    },
    /// Encoded images (`png` or `jpeg`; TFDS's default when unset is PNG).
    Image {
        shape: Vec<i64>,
        format: String,
    },
    Text,
    /// `Dataset` and `Sequence`: the feature repeated, stacked along a new first axis.
    Sequence {
        feature: Box<Spec>,
        dataset: bool,
    },
    /// A feature class act-data does not read (named in errors when a mapping needs it).
    Other(String),
}

fn dims(v: &Value) -> Result<Vec<i64>, String> {
    match v.get("shape").and_then(|s| s.get("dimensions")) {
        None => Ok(Vec::new()),
        Some(Value::Array(a)) => a
            .iter()
            .map(|d| match d {
                Value::String(s) => s.parse().map_err(|_| format!("dimension `{s}`")),
                Value::Number(n) => n.as_i64().ok_or_else(|| format!("dimension {n}")),
                other => Err(format!("dimension {other}")),
            })
            .collect(),
        Some(other) => Err(format!("shape.dimensions {other}: expected a list")),
    }
}

impl Spec {
    /// Parses one feature's JSON; `at` names where it sits, for errors.
    pub fn parse(v: &Value, at: &str) -> Result<Spec, String> {
        let class = v
            .get("pythonClassName")
            .and_then(Value::as_str)
            .ok_or_else(|| format!("`{at}`: no pythonClassName"))?;
        let short = class.rsplit('.').next().unwrap_or(class);
        let err = |e: String| format!("`{at}` ({short}): {e}");
        Ok(match short {
            "FeaturesDict" => {
                let fs = v
                    .get("featuresDict")
                    .and_then(|d| d.get("features"))
                    .and_then(Value::as_object)
                    .ok_or_else(|| err("no featuresDict.features".into()))?;
                let mut out = IndexMap::new();
                for (k, f) in fs {
                    let path = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}/{k}")
                    };
                    out.insert(k.clone(), Spec::parse(f, &path)?);
                }
                Spec::Dict(out)
            }
            "Tensor" | "Scalar" => {
                let t = v
                    .get("tensor")
                    .ok_or_else(|| err("no `tensor` entry".into()))?;
                Spec::Tensor {
                    shape: dims(t).map_err(err)?,
                    dtype: t
                        .get("dtype")
                        .and_then(Value::as_str)
                        .ok_or_else(|| err("no dtype".into()))?
                        .to_string(),
                    encoding: t
                        .get("encoding")
                        .and_then(Value::as_str)
                        .unwrap_or("none")
                        .to_string(),
                }
            }
            "ClassLabel" => Spec::Tensor {
                shape: Vec::new(),
                dtype: "int64".into(),
                encoding: "none".into(),
            },
            "Image" => {
                let i = v
                    .get("image")
                    .ok_or_else(|| err("no `image` entry".into()))?;
                Spec::Image {
                    shape: dims(i).map_err(err)?,
                    format: i
                        .get("encodingFormat")
                        .and_then(Value::as_str)
                        .unwrap_or("png")
                        .to_string(),
                }
            }
            "Text" => Spec::Text,
            "Dataset" | "Sequence" => {
                let s = v
                    .get("sequence")
                    .ok_or_else(|| err("no `sequence` entry".into()))?;
                let f = s
                    .get("feature")
                    .ok_or_else(|| err("no sequence.feature".into()))?;
                Spec::Sequence {
                    feature: Box::new(Spec::parse(f, at)?),
                    dataset: short == "Dataset",
                }
            }
            _ => Spec::Other(class.to_string()),
        })
    }

    /// The JSON TFDS writes for this feature.
    pub fn to_json(&self) -> Value {
        match self {
            Spec::Dict(fs) => json!({
                "pythonClassName": DICT,
                "featuresDict": {"features": fs.iter().map(|(k, f)| (k.clone(), f.to_json())).collect::<serde_json::Map<_, _>>()},
            }),
            Spec::Tensor {
                shape,
                dtype,
                encoding,
            } => {
                let pyclass = if shape.is_empty() { SCALAR } else { TENSOR };
                let shape = if shape.is_empty() {
                    json!({})
                } else {
                    json!({"dimensions": shape.iter().map(|d| d.to_string()).collect::<Vec<_>>()})
                };
                json!({
                    "pythonClassName": pyclass,
                    "tensor": {"shape": shape, "dtype": dtype, "encoding": encoding},
                })
            }
            Spec::Image { shape, format } => json!({
                "pythonClassName": IMAGE,
                "image": {
                    "shape": {"dimensions": shape.iter().map(|d| d.to_string()).collect::<Vec<_>>()},
                    "dtype": "uint8",
                    "encodingFormat": format,
                },
            }),
            Spec::Text => json!({"pythonClassName": TEXT, "text": {}}),
            Spec::Sequence { feature, dataset } => json!({
                "pythonClassName": if *dataset { DATASET } else { "tensorflow_datasets.core.features.sequence_feature.Sequence" },
                "sequence": {"feature": feature.to_json(), "length": "-1"},
            }),
            Spec::Other(class) => json!({"pythonClassName": class}),
        }
    }

    /// The leaves under this feature with their `/`-joined paths, in order.
    pub fn leaves<'a>(&'a self, prefix: &str, out: &mut Vec<(String, &'a Spec)>) {
        match self {
            Spec::Dict(fs) => {
                for (k, f) in fs {
                    let p = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}/{k}")
                    };
                    f.leaves(&p, out);
                }
            }
            leaf => out.push((prefix.to_string(), leaf)),
        }
    }

    /// Values per step of a fixed-shape tensor.
    pub fn per_step(shape: &[i64]) -> Option<usize> {
        shape
            .iter()
            .try_fold(1usize, |n, &d| usize::try_from(d).ok().map(|d| n * d))
    }
}

/// The root of an RLDS `features.json`: the step features (flattened) and the episode-level
/// ones.
#[derive(Debug)]
pub struct RldsFeatures {
    pub steps: Vec<(String, Spec)>,
    pub episode: Vec<(String, Spec)>,
}

impl RldsFeatures {
    /// Parses `features.json`; an error says what is missing for RLDS.
    pub fn parse(v: &Value) -> Result<Self, String> {
        let root = Spec::parse(v, "")?;
        let Spec::Dict(top) = root else {
            return Err("the root is not a FeaturesDict".into());
        };
        let steps = match top.get("steps") {
            Some(Spec::Sequence { feature, .. }) => match feature.as_ref() {
                Spec::Dict(_) => feature.as_ref(),
                _ => {
                    return Err(
                        "`steps` is a Dataset, but not of a FeaturesDict of step features".into(),
                    );
                }
            },
            Some(other) => {
                return Err(format!(
                    "`steps` is not a Dataset of steps (found {})",
                    kind_of(other)
                ));
            }
            None => {
                return Err(format!(
                    "no `steps` feature: this does not describe RLDS episodes (top-level features: {:?})",
                    top.keys().collect::<Vec<_>>()
                ));
            }
        };
        let mut out = Vec::new();
        steps.leaves("", &mut out);
        let steps = out.into_iter().map(|(k, s)| (k, s.clone())).collect();
        let mut episode = Vec::new();
        for (k, f) in &top {
            if k != "steps" {
                let mut out = Vec::new();
                f.leaves(k, &mut out);
                episode.extend(out.into_iter().map(|(k, s)| (k, s.clone())));
            }
        }
        Ok(Self { steps, episode })
    }
}

pub fn kind_of(s: &Spec) -> String {
    match s {
        Spec::Dict(_) => "a FeaturesDict".into(),
        Spec::Tensor { shape, dtype, .. } => format!("a {dtype} tensor of shape {shape:?}"),
        Spec::Image { shape, format } => format!("a {format} image of shape {shape:?}"),
        Spec::Text => "text".into(),
        Spec::Sequence { .. } => "a Sequence".into(),
        Spec::Other(c) => format!("a {c}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_features_parse_back() {
        let steps = Spec::Dict(IndexMap::from([
            (
                "observation".to_string(),
                Spec::Dict(IndexMap::from([
                    (
                        "state".to_string(),
                        Spec::Tensor {
                            shape: vec![6],
                            dtype: "float32".into(),
                            encoding: "none".into(),
                        },
                    ),
                    (
                        "top".to_string(),
                        Spec::Image {
                            shape: vec![24, 32, 3],
                            format: "png".into(),
                        },
                    ),
                ])),
            ),
            (
                "is_first".to_string(),
                Spec::Tensor {
                    shape: vec![],
                    dtype: "bool".into(),
                    encoding: "none".into(),
                },
            ),
            ("language_instruction".to_string(), Spec::Text),
        ]));
        let root = Spec::Dict(IndexMap::from([(
            "steps".to_string(),
            Spec::Sequence {
                feature: Box::new(steps),
                dataset: true,
            },
        )]));
        let f = RldsFeatures::parse(&root.to_json()).unwrap();
        let keys: Vec<&str> = f.steps.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(
            keys,
            [
                "observation/state",
                "observation/top",
                "is_first",
                "language_instruction"
            ]
        );
        let no_steps = Spec::Dict(IndexMap::from([("x".to_string(), Spec::Text)]));
        let err = RldsFeatures::parse(&no_steps.to_json()).unwrap_err();
        assert!(err.contains("no `steps`"), "{err}");
    }
}
