//! What `act-infer serve` and its clients say to each other over openpi's websocket protocol: the
//! metadata frame sent on connect, observation maps keyed by LeRobot's feature names, and replies
//! with `actions` (chunk mode) or `action` (step mode) and `server_timing`. The server and the
//! [`crate::remote`] client share this module, so both ends read and write the same shapes.

use std::collections::BTreeMap;

use rmpv::{Value, ValueRef};

use crate::checkpoint::{CameraShapes, ENV_STATE, STATE};
use crate::execution::{Chunk, Execution};
use crate::policy::{Image, Observation, Pixels};
use crate::wire::{self, ArrayRef, Kind};

/// The action key of the replies in step mode; chunk mode answers openpi's `actions`.
pub const ACTION: &str = "action";
pub const ACTIONS: &str = "actions";
pub const RESET: &str = "reset";

/// The largest camera frame accepted by default (pixels): 1920x1080.
pub const DEFAULT_MAX_FRAME_PIXELS: usize = 1920 * 1080;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServeMode {
    /// openpi's meaning: each request returns the whole chunk.
    Chunk,
    /// Each connection keeps its own executor; each request returns one action.
    Step,
}

impl ServeMode {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Chunk => "chunk",
            Self::Step => "step",
        }
    }
}

/// What the server tells each client on connect.
#[derive(Debug, Clone, PartialEq)]
pub struct Metadata {
    pub version: String,
    pub checkpoint: String,
    pub mode: ServeMode,
    /// The per-connection execution in step mode.
    pub execution: Option<Execution>,
    pub chunk_size: usize,
    pub n_action_steps: usize,
    pub action_dim: usize,
    pub state_dim: Option<usize>,
    pub env_state_dim: Option<usize>,
    /// `observation.images.<cam>` with the checkpoint's [C, H, W].
    pub cameras: CameraShapes,
    pub max_message_bytes: usize,
    pub max_frame_pixels: usize,
    /// Step mode: actions left when the next chunk is predicted ahead (0: LeRobot's queue).
    pub prefetch: usize,
}

/// The largest frame a policy's observation needs: every camera at up to `max_frame_pixels` as
/// uint8 HxWx3 or at its checkpoint size as float32 3xHxW, whichever is larger, vectors as
/// float64, and 64 KiB for keys and framing.
pub fn message_limit(
    state_dim: Option<usize>,
    env_state_dim: Option<usize>,
    cameras: &CameraShapes,
    max_frame_pixels: usize,
) -> usize {
    let vectors = 8 * (state_dim.unwrap_or(0) + env_state_dim.unwrap_or(0));
    let images: usize = cameras
        .iter()
        .map(|(_, [c, h, w])| (3 * max_frame_pixels).max(4 * c * h * w))
        .sum();
    64 * 1024 + vectors + images
}

fn feature(kind: &str, shape: &[usize], accepts: Vec<Value>) -> Value {
    wire::map(vec![
        ("type", Value::from(kind)),
        (
            "shape",
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
        ("accepts", Value::Array(accepts)),
    ])
}

fn accept(dtype: &str, shape: Vec<Value>, note: &str) -> Value {
    wire::map(vec![
        ("dtype", Value::from(dtype)),
        ("shape", Value::Array(shape)),
        ("note", Value::from(note)),
    ])
}

impl Metadata {
    pub fn to_value(&self) -> Value {
        let mut inputs = Vec::new();
        let vector = |dim: usize| {
            vec![accept(
                "<f4",
                vec![Value::from(dim as u64)],
                "float16/32/64, either byte order; a msgpack list of numbers also",
            )]
        };
        if let Some(d) = self.state_dim {
            inputs.push((Value::from(STATE), feature("STATE", &[d], vector(d))));
        }
        if let Some(d) = self.env_state_dim {
            inputs.push((Value::from(ENV_STATE), feature("ENV", &[d], vector(d))));
        }
        for (key, chw) in &self.cameras {
            let accepts = vec![
                accept(
                    "|u1",
                    vec![Value::from("H"), Value::from("W"), Value::from(3)],
                    "RGB as it comes off the camera, any size, resized",
                ),
                accept(
                    "<f4",
                    vec![Value::from(3), Value::from("H"), Value::from("W")],
                    "values in [0, 1], any size, resized",
                ),
            ];
            inputs.push((Value::from(key.as_str()), feature("VISUAL", chw, accepts)));
        }
        let action_shape = match self.mode {
            ServeMode::Chunk => vec![self.chunk_size, self.action_dim],
            ServeMode::Step => vec![self.action_dim],
        };
        let execution = match self.execution {
            None => Value::Nil,
            Some(e) => execution_value(&e),
        };
        wire::map(vec![
            ("policy_type", Value::from("act")),
            ("server", Value::from("act-rs")),
            ("act_rs_version", Value::from(self.version.as_str())),
            ("checkpoint", Value::from(self.checkpoint.as_str())),
            ("mode", Value::from(self.mode.name())),
            ("execution", execution),
            ("chunk_size", Value::from(self.chunk_size as u64)),
            ("n_action_steps", Value::from(self.n_action_steps as u64)),
            ("input_features", Value::Map(inputs)),
            (
                "action",
                wire::map(vec![
                    (
                        "key",
                        Value::from(match self.mode {
                            ServeMode::Chunk => ACTIONS,
                            ServeMode::Step => ACTION,
                        }),
                    ),
                    (
                        "shape",
                        Value::Array(
                            action_shape
                                .iter()
                                .map(|&d| Value::from(d as u64))
                                .collect(),
                        ),
                    ),
                    ("dtype", Value::from("<f4")),
                ]),
            ),
            (
                "max_message_bytes",
                Value::from(self.max_message_bytes as u64),
            ),
            (
                "max_frame_pixels",
                Value::from(self.max_frame_pixels as u64),
            ),
            ("prefetch", Value::from(self.prefetch as u64)),
        ])
    }

    /// Reads a metadata frame (what [`Self::to_value`] writes).
    pub fn from_value(v: &ValueRef) -> Result<Self, String> {
        let ValueRef::Map(m) = v else {
            return Err(format!(
                "the metadata is {}, expected a map",
                wire::describe(v)
            ));
        };
        let text = |k: &str| -> Result<String, String> {
            match wire::get(m, k) {
                Some(ValueRef::String(s)) => Ok(s.as_str().unwrap_or_default().to_string()),
                other => Err(format!("metadata `{k}` is {other:?}, expected a string")),
            }
        };
        let uint = |v: Option<&ValueRef>, k: &str| -> Result<usize, String> {
            match v {
                Some(ValueRef::Integer(i)) => i
                    .as_u64()
                    .map(|x| x as usize)
                    .ok_or_else(|| format!("metadata `{k}` is {i}")),
                other => Err(format!("metadata `{k}` is {other:?}, expected an integer")),
            }
        };
        if text("policy_type")? != "act" {
            return Err(format!(
                "the server serves a `{}` policy, expected `act`",
                text("policy_type")?
            ));
        }
        let mode = match text("mode")?.as_str() {
            "chunk" => ServeMode::Chunk,
            "step" => ServeMode::Step,
            other => return Err(format!("metadata `mode` is `{other}`")),
        };
        let Some(ValueRef::Map(inputs)) = wire::get(m, "input_features") else {
            return Err("metadata lacks `input_features`".into());
        };
        let (mut state_dim, mut env_state_dim, mut cameras) = (None, None, Vec::new());
        for (k, f) in inputs {
            let key = wire::key_str(k).ok_or("an input feature key is not a string")?;
            let ValueRef::Map(f) = f else {
                return Err(format!("input feature `{key}` is not a map"));
            };
            let shape: Vec<usize> = match wire::get(f, "shape") {
                Some(ValueRef::Array(a)) => a
                    .iter()
                    .map(|d| uint(Some(d), "shape"))
                    .collect::<Result<_, _>>()?,
                _ => return Err(format!("input feature `{key}` lacks `shape`")),
            };
            match (key, shape.as_slice()) {
                (STATE, [d]) => state_dim = Some(*d),
                (ENV_STATE, [d]) => env_state_dim = Some(*d),
                (k, [c, h, w]) if k.starts_with("observation.images.") => {
                    cameras.push((k.to_string(), [*c, *h, *w]))
                }
                (k, s) => return Err(format!("input feature `{k}` of shape {s:?} is not ACT's")),
            }
        }
        let action = match wire::get(m, "action") {
            Some(ValueRef::Map(a)) => a,
            _ => return Err("metadata lacks `action`".into()),
        };
        let action_dim = match wire::get(action, "shape") {
            Some(ValueRef::Array(s)) if !s.is_empty() => uint(s.last(), "action.shape")?,
            _ => return Err("metadata lacks `action.shape`".into()),
        };
        let execution = match wire::get(m, "execution") {
            None | Some(ValueRef::Nil) => None,
            Some(e) => Some(execution_from(e)?),
        };
        Ok(Self {
            version: text("act_rs_version")?,
            checkpoint: text("checkpoint")?,
            mode,
            execution,
            chunk_size: uint(wire::get(m, "chunk_size"), "chunk_size")?,
            n_action_steps: uint(wire::get(m, "n_action_steps"), "n_action_steps")?,
            action_dim,
            state_dim,
            env_state_dim,
            cameras,
            max_message_bytes: uint(wire::get(m, "max_message_bytes"), "max_message_bytes")?,
            max_frame_pixels: uint(wire::get(m, "max_frame_pixels"), "max_frame_pixels")?,
            prefetch: match wire::get(m, "prefetch") {
                None => 0,
                v => uint(v, "prefetch")?,
            },
        })
    }
}

fn execution_value(e: &Execution) -> Value {
    match *e {
        Execution::Queue { n_action_steps } => wire::map(vec![
            ("kind", Value::from("queue")),
            ("n_action_steps", Value::from(n_action_steps as u64)),
        ]),
        Execution::Ensemble { coeff } => wire::map(vec![
            ("kind", Value::from("ensemble")),
            ("coeff", Value::from(coeff)),
        ]),
        Execution::Blend {
            query_freq,
            temperature,
        } => wire::map(vec![
            ("kind", Value::from("blend")),
            ("query_freq", Value::from(query_freq as u64)),
            ("temperature", Value::from(temperature)),
        ]),
    }
}

fn execution_from(v: &ValueRef) -> Result<Execution, String> {
    let ValueRef::Map(m) = v else {
        return Err("metadata `execution` is not a map".into());
    };
    let num = |k: &str| -> Result<f64, String> {
        match wire::get(m, k) {
            Some(ValueRef::F64(x)) => Ok(*x),
            Some(ValueRef::F32(x)) => Ok(*x as f64),
            Some(ValueRef::Integer(i)) => i.as_f64().ok_or_else(|| format!("`{k}` is {i}")),
            other => Err(format!("metadata `execution.{k}` is {other:?}")),
        }
    };
    match wire::get(m, "kind").and_then(wire::key_str) {
        Some("queue") => Ok(Execution::Queue {
            n_action_steps: num("n_action_steps")? as usize,
        }),
        Some("ensemble") => Ok(Execution::Ensemble {
            coeff: num("coeff")?,
        }),
        Some("blend") => Ok(Execution::Blend {
            query_freq: num("query_freq")? as usize,
            temperature: num("temperature")?,
        }),
        other => Err(format!("metadata `execution.kind` is {other:?}")),
    }
}

/// One decoded request.
#[derive(Debug)]
pub struct Request {
    /// `{"reset": true}`: a new episode starts (step mode's executor is cleared first).
    pub reset: bool,
    /// None for a reset alone.
    pub observation: Option<Observation>,
}

/// `key`'s shape without a leading batch dimension of 1.
fn unbatched(shape: &[usize], rank: usize) -> Option<&[usize]> {
    match shape.len() {
        n if n == rank => Some(shape),
        n if n == rank + 1 && shape[0] == 1 => Some(&shape[1..]),
        _ => None,
    }
}

fn vector(key: &str, v: &ValueRef, dim: usize) -> Result<Vec<f32>, String> {
    let a = wire::array(v)
        .ok_or_else(|| {
            format!(
                "`{key}` is {}, expected a float array of shape [{dim}]",
                wire::describe(v)
            )
        })?
        .map_err(|e| format!("`{key}`: {e}"))?;
    if unbatched(&a.shape, 1) != Some(&[dim][..]) {
        return Err(format!("`{key}` has shape {:?}, expected [{dim}]", a.shape));
    }
    let x = a
        .to_f32()
        .map_err(|e| format!("`{key}` has {e} (float32 or float64)"))?;
    if let Some(p) = x.iter().position(|x| !x.is_finite()) {
        return Err(format!(
            "`{key}`[{p}] is {}, expected a finite number",
            x[p]
        ));
    }
    Ok(x)
}

fn image(key: &str, a: &ArrayRef, chw: [usize; 3], max_pixels: usize) -> Result<Image, String> {
    let expected = format!(
        "expected uint8 [H, W, 3] or float32 [3, H, W] in [0, 1] (the checkpoint's size is {}x{})",
        chw[1], chw[2]
    );
    let (h, w, image) = match (a.dtype.kind, a.dtype.size) {
        (Kind::Uint, 1) => match unbatched(&a.shape, 3) {
            Some(&[h, w, 3]) => (h, w, Image::rgb8(h, w, a.data.to_vec())),
            _ => {
                return Err(format!(
                    "`{key}` is uint8 of shape {:?}; {expected}",
                    a.shape
                ));
            }
        },
        (Kind::Float, _) => match unbatched(&a.shape, 3) {
            Some(&[3, h, w]) => {
                let v = a.to_f32()?;
                if let Some(p) = v.iter().position(|x| !(0.0..=1.0).contains(x)) {
                    return Err(format!(
                        "`{key}` holds {} at flat index {p}; {expected}",
                        v[p]
                    ));
                }
                (h, w, Image::chw_f32(h, w, v))
            }
            _ => {
                return Err(format!(
                    "`{key}` is {} of shape {:?}; {expected}",
                    a.dtype.name(),
                    a.shape
                ));
            }
        },
        _ => {
            return Err(format!("`{key}` has dtype {}; {expected}", a.dtype.name()));
        }
    };
    if h == 0 || w == 0 || h * w > max_pixels {
        return Err(format!(
            "`{key}` is {h}x{w}; frames of 1 to {max_pixels} pixels are accepted"
        ));
    }
    Ok(image)
}

/// An observation frame, checked against what the policy reads. Errors name the key, what came
/// and what was expected.
pub fn decode_request(frame: &[u8], meta: &Metadata) -> Result<Request, String> {
    let v = wire::decode(frame)?;
    let ValueRef::Map(m) = &v else {
        return Err(format!(
            "the observation is {}, expected a map of LeRobot feature names to arrays",
            wire::describe(&v)
        ));
    };
    let reset = match wire::get(m, RESET) {
        None | Some(ValueRef::Nil) => false,
        Some(ValueRef::Boolean(b)) => *b,
        Some(other) => {
            return Err(format!(
                "`reset` is {}, expected true or false",
                wire::describe(other)
            ));
        }
    };
    let present = meta
        .state_dim
        .map(|_| STATE)
        .into_iter()
        .chain(meta.env_state_dim.map(|_| ENV_STATE))
        .chain(meta.cameras.iter().map(|(k, _)| k.as_str()))
        .any(|k| wire::get(m, k).is_some());
    if reset && !present {
        return Ok(Request {
            reset,
            observation: None,
        });
    }
    let missing = |key: &str| {
        let keys: Vec<String> = m
            .iter()
            .map(|(k, _)| wire::key_str(k).unwrap_or("<not a string>").to_string())
            .collect();
        format!("the observation lacks `{key}`, which the policy reads; it holds {keys:?}")
    };
    let mut obs = Observation::default();
    if let Some(d) = meta.state_dim {
        let v = wire::get(m, STATE).ok_or_else(|| missing(STATE))?;
        obs.state = Some(vector(STATE, v, d)?);
    }
    if let Some(d) = meta.env_state_dim {
        let v = wire::get(m, ENV_STATE).ok_or_else(|| missing(ENV_STATE))?;
        obs.env_state = Some(vector(ENV_STATE, v, d)?);
    }
    let mut images = BTreeMap::new();
    for (key, chw) in &meta.cameras {
        let v = wire::get(m, key).ok_or_else(|| missing(key))?;
        let a = wire::array(v)
            .ok_or_else(|| format!("`{key}` is {}, expected an image array", wire::describe(v)))?
            .map_err(|e| format!("`{key}`: {e}"))?;
        images.insert(key.clone(), image(key, &a, *chw, meta.max_frame_pixels)?);
    }
    obs.images = images;
    Ok(Request {
        reset,
        observation: Some(obs),
    })
}

/// An observation as a client sends it: vectors as float32, frames as they are held (uint8
/// HxWx3 or float32 3xHxW).
pub fn encode_observation(obs: &Observation, reset: bool) -> Vec<u8> {
    let mut entries = Vec::new();
    if reset {
        entries.push((RESET, Value::Boolean(true)));
    }
    if let Some(s) = &obs.state {
        entries.push((STATE, wire::f32_array(&[s.len()], s)));
    }
    if let Some(s) = &obs.env_state {
        entries.push((ENV_STATE, wire::f32_array(&[s.len()], s)));
    }
    for (key, img) in &obs.images {
        let v = match &img.pixels {
            Pixels::Rgb8(rgb) => wire::u8_array(&[img.height, img.width, 3], rgb.clone()),
            Pixels::Chw32(v) => wire::f32_array(&[3, img.height, img.width], v),
        };
        entries.push((key.as_str(), v));
    }
    wire::encode(&wire::map(entries))
}

/// The server's timing of one request, in ms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timing {
    /// The network forward (0 when step mode answered from its queue).
    pub infer_ms: f64,
    /// msgpack decoding and checking the observation.
    pub decode_ms: f64,
    /// Waiting for an inference worker.
    pub queue_ms: f64,
    /// From the frame's arrival to the reply's encoding.
    pub total_ms: f64,
    /// The previous request's total including its send (openpi's `prev_total_ms`).
    pub prev_total_ms: Option<f64>,
}

impl Timing {
    fn to_value(self) -> Value {
        let mut e = vec![
            ("infer_ms", Value::from(self.infer_ms)),
            ("decode_ms", Value::from(self.decode_ms)),
            ("queue_ms", Value::from(self.queue_ms)),
            ("total_ms", Value::from(self.total_ms)),
        ];
        if let Some(p) = self.prev_total_ms {
            e.push(("prev_total_ms", Value::from(p)));
        }
        wire::map(e)
    }

    fn from_value(v: Option<&ValueRef>) -> Self {
        let Some(ValueRef::Map(m)) = v else {
            return Self::default();
        };
        let f = |k: &str| match wire::get(m, k) {
            Some(ValueRef::F64(x)) => Some(*x),
            Some(ValueRef::F32(x)) => Some(*x as f64),
            Some(ValueRef::Integer(i)) => i.as_f64(),
            _ => None,
        };
        Self {
            infer_ms: f("infer_ms").unwrap_or(0.0),
            decode_ms: f("decode_ms").unwrap_or(0.0),
            queue_ms: f("queue_ms").unwrap_or(0.0),
            total_ms: f("total_ms").unwrap_or(0.0),
            prev_total_ms: f("prev_total_ms"),
        }
    }
}

/// A reply's content.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    Chunk(Chunk),
    /// One action, and whether the network ran for it.
    Action(Vec<f32>, bool),
    Reset,
}

/// A reply frame; `warnings` (the connection's new deployment warnings, [`crate::camera_check`])
/// go in a `warnings` list when there are some.
pub fn encode_reply(reply: &Reply, timing: Timing, warnings: &[String]) -> Vec<u8> {
    let mut e = match reply {
        Reply::Chunk(c) => {
            let dim = c.first().map_or(0, Vec::len);
            let flat: Vec<f32> = c.iter().flatten().copied().collect();
            vec![(ACTIONS, wire::f32_array(&[c.len(), dim], &flat))]
        }
        Reply::Action(a, inferred) => vec![
            (ACTION, wire::f32_array(&[a.len()], a)),
            ("inferred", Value::Boolean(*inferred)),
        ],
        Reply::Reset => vec![(RESET, Value::Boolean(true))],
    };
    e.push(("server_timing", timing.to_value()));
    if !warnings.is_empty() {
        let w = warnings.iter().map(|s| Value::from(s.as_str())).collect();
        e.push(("warnings", Value::Array(w)));
    }
    wire::encode(&wire::map(e))
}

pub fn decode_reply(frame: &[u8]) -> Result<(Reply, Timing), String> {
    let v = wire::decode(frame)?;
    let ValueRef::Map(m) = &v else {
        return Err(format!("the reply is {}", wire::describe(&v)));
    };
    let timing = Timing::from_value(wire::get(m, "server_timing"));
    let arr =
        |k: &str| -> Option<Result<ArrayRef<'_>, String>> { wire::get(m, k).and_then(wire::array) };
    if let Some(a) = arr(ACTIONS) {
        let a = a?;
        let &[n, d] = a.shape.as_slice() else {
            return Err(format!("`actions` has shape {:?}", a.shape));
        };
        let v = a.to_f32()?;
        let chunk = (0..n).map(|i| v[i * d..(i + 1) * d].to_vec()).collect();
        return Ok((Reply::Chunk(chunk), timing));
    }
    if let Some(a) = arr(ACTION) {
        let inferred = matches!(wire::get(m, "inferred"), Some(ValueRef::Boolean(true)));
        return Ok((Reply::Action(a?.to_f32()?, inferred), timing));
    }
    if wire::get(m, RESET).is_some() {
        return Ok((Reply::Reset, timing));
    }
    Err("the reply holds neither `actions` nor `action`".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use act_data::mutate::{Mutator, refused};

    /// 3,000 seeded mutations of real observation frames (a state vector, an environment state
    /// and a 24x32 uint8 frame, with and without `reset`; bits flipped, bytes overwritten,
    /// lengths inflated, cuts, repeats) through the server's frame decoder: each is an error or
    /// an observation of the policy's shapes, never a panic, and no declared length is
    /// allocated before it is checked against the frame (an inflated one would abort the test).
    #[test]
    fn mutated_frames_give_errors_not_panics() {
        let meta = Metadata {
            version: "test".into(),
            checkpoint: "test".into(),
            mode: ServeMode::Chunk,
            execution: None,
            chunk_size: 10,
            n_action_steps: 10,
            action_dim: 14,
            state_dim: Some(14),
            env_state_dim: Some(7),
            cameras: vec![("observation.images.top".into(), [3, 24, 32])],
            max_message_bytes: 1 << 20,
            max_frame_pixels: 24 * 32,
            prefetch: 0,
        };
        let mut images = BTreeMap::new();
        let rgb: Vec<u8> = (0..24 * 32 * 3).map(|i| (i * 7 % 251) as u8).collect();
        images.insert(
            "observation.images.top".to_string(),
            Image {
                height: 24,
                width: 32,
                pixels: Pixels::Rgb8(rgb),
            },
        );
        let obs = Observation {
            state: Some((0..14).map(|i| i as f32 * 0.1).collect()),
            env_state: Some(vec![0.5; 7]),
            images,
        };
        let frames = [
            encode_observation(&obs, false),
            encode_observation(&obs, true),
        ];
        let good = decode_request(&frames[0], &meta).unwrap();
        assert_eq!(good.observation.as_ref(), Some(&obs));
        let mut m = Mutator::new(32);
        let (mut errors, mut read) = (0, 0);
        for i in 0..3000 {
            let frame = m.mutate(&frames[i % 2]);
            match refused(|| decode_request(&frame, &meta)) {
                Ok(true) => errors += 1,
                Ok(false) => read += 1,
                Err(panic) => panic!("mutation {i} panicked: {panic}"),
            }
        }
        assert!(errors > 1000 && read > 0, "{errors} errors, {read} read");
    }
}
