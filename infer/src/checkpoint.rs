//! Reading a LeRobot ACT checkpoint directory (`save_pretrained` layout): config.json in LeRobot's
//! field names, model.safetensors, and the normalizer/unnormalizer processor files with their
//! statistics.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_model::{ActConfig, ActFeatures, Activation};
use serde_json::Value;

use crate::normalize::{Affine, Mode, parse_mode, read_stats, stats_for};
use crate::{InferError, ckpt_err};

pub use act_model::normalize::{ACTION, ENV_STATE, STATE};

fn read_json(path: &Path) -> Result<Value, InferError> {
    let text = std::fs::read_to_string(path).map_err(|e| ckpt_err(path, e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| ckpt_err(path, format!("invalid JSON: {e}")))
}

/// Camera input shapes (C, H, W) by key, in config order.
pub type CameraShapes = Vec<(String, [usize; 3])>;

/// The largest camera side a checkpoint may declare.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// LeRobot's config.json as an [`ActConfig`], plus the camera shapes the policy expects.
pub fn read_config(path: &Path) -> Result<(ActConfig, CameraShapes), InferError> {
    let v = read_json(path)?;
    if v.get("type").and_then(Value::as_str) != Some("act") {
        return Err(ckpt_err(
            path,
            format!("`type` is {:?}, expected \"act\"", v.get("type")),
        ));
    }
    let shape = |f: &Value| -> Vec<usize> {
        f.get("shape")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(Value::as_u64)
                    .map(|x| x as usize)
                    .collect()
            })
            .unwrap_or_default()
    };
    let inputs = v
        .get("input_features")
        .and_then(Value::as_object)
        .ok_or_else(|| ckpt_err(path, "missing `input_features`"))?;
    let mut state_dim = None;
    let mut env_state_dim = None;
    let mut cameras = Vec::new();
    for (k, f) in inputs {
        let s = shape(f);
        match f.get("type").and_then(Value::as_str) {
            Some("STATE") => state_dim = s.first().copied(),
            Some("ENV") => env_state_dim = s.first().copied(),
            Some("VISUAL") => {
                let chw: [usize; 3] = s
                    .clone()
                    .try_into()
                    .map_err(|_| ckpt_err(path, format!("`{k}` shape {s:?} is not [C, H, W]")))?;
                cameras.push((k.clone(), chw));
            }
            other => {
                return Err(ckpt_err(
                    path,
                    format!("input feature `{k}` has type {other:?}"),
                ));
            }
        }
    }
    let action_dim = v
        .pointer("/output_features/action/shape/0")
        .and_then(Value::as_u64)
        .ok_or_else(|| ckpt_err(path, "missing `output_features.action.shape`"))?
        as usize;
    let features = ActFeatures {
        state_dim,
        env_state_dim,
        cameras: cameras.iter().map(|(k, _)| k.clone()).collect(),
        action_dim,
    };
    let mut c = ActConfig::new(features);
    // A key that is absent (or null) takes LeRobot's default; one of the wrong type is an error.
    let get = |k: &str| v.get(k).filter(|x| !x.is_null());
    let wrong =
        |k: &str, x: &Value, want: &str| ckpt_err(path, format!("`{k}` = {x}: expected {want}"));
    let u = |k: &str, d: usize| match get(k) {
        None => Ok(d),
        Some(x) => x
            .as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| wrong(k, x, "a non-negative integer")),
    };
    let b = |k: &str, d: bool| match get(k) {
        None => Ok(d),
        Some(x) => x.as_bool().ok_or_else(|| wrong(k, x, "true or false")),
    };
    let f = |k: &str, d: f64| match get(k) {
        None => Ok(d),
        Some(x) => x.as_f64().ok_or_else(|| wrong(k, x, "a number")),
    };
    c.chunk_size = u("chunk_size", c.chunk_size)?;
    c.n_action_steps = u("n_action_steps", c.n_action_steps)?;
    c.dim_model = u("dim_model", c.dim_model)?;
    c.n_heads = u("n_heads", c.n_heads)?;
    c.dim_feedforward = u("dim_feedforward", c.dim_feedforward)?;
    c.n_encoder_layers = u("n_encoder_layers", c.n_encoder_layers)?;
    c.n_decoder_layers = u("n_decoder_layers", c.n_decoder_layers)?;
    c.n_vae_encoder_layers = u("n_vae_encoder_layers", c.n_vae_encoder_layers)?;
    c.latent_dim = u("latent_dim", c.latent_dim)?;
    c.use_vae = b("use_vae", c.use_vae)?;
    c.pre_norm = b("pre_norm", c.pre_norm)?;
    c.replace_final_stride_with_dilation = b("replace_final_stride_with_dilation", false)?;
    c.dropout = f("dropout", c.dropout)?;
    c.kl_weight = f("kl_weight", c.kl_weight)?;
    c.temporal_ensemble_coeff = match get("temporal_ensemble_coeff") {
        None => None,
        Some(x) => Some(
            x.as_f64()
                .ok_or_else(|| wrong("temporal_ensemble_coeff", x, "a number or null"))?,
        ),
    };
    c.feedforward_activation = match v
        .get("feedforward_activation")
        .and_then(Value::as_str)
        .unwrap_or("relu")
    {
        "relu" => Activation::Relu,
        "gelu" => Activation::Gelu,
        "glu" => Activation::Glu,
        other => return Err(ckpt_err(path, format!("feedforward_activation `{other}`"))),
    };
    if let Some(m) = v.get("normalization_mapping").and_then(Value::as_object) {
        c.normalization_mapping = m
            .iter()
            .map(|(t, mode)| Ok((t.clone(), parse_mode(mode.as_str().unwrap_or(""), path)?)))
            .collect::<Result<_, InferError>>()?;
    }
    if u("n_obs_steps", 1)? != 1 {
        return Err(ckpt_err(path, "ACT supports n_obs_steps = 1 only"));
    }
    if let Some(bb) = v
        .get("vision_backbone")
        .and_then(Value::as_str)
        .filter(|b| *b != "resnet18")
    {
        return Err(ckpt_err(
            path,
            format!("vision_backbone `{bb}`: only resnet18 is supported"),
        ));
    }
    c.validate().map_err(|e| ckpt_err(path, e.to_string()))?;
    for (k, [ch, h, w]) in &cameras {
        if *ch != 3 || !(1..=MAX_IMAGE_SIDE).contains(h) || !(1..=MAX_IMAGE_SIDE).contains(w) {
            return Err(ckpt_err(
                path,
                format!(
                    "`input_features.{k}.shape` = [{ch}, {h}, {w}]: expected [3, H, W] with H and W from 1 to {MAX_IMAGE_SIDE}"
                ),
            ));
        }
    }
    Ok((c, cameras))
}

/// The transforms a policy applies: inputs normalized, the action unnormalized.
#[derive(Debug, Clone)]
pub struct Normalization {
    pub inputs: BTreeMap<String, Affine>,
    pub action: Affine,
}

/// The processor step named `registry`, with its config and state file.
fn step(dir: &Path, file: &str, registry: &str) -> Result<(Value, PathBuf, PathBuf), InferError> {
    let path = dir.join(file);
    let v = read_json(&path)?;
    let steps = v
        .get("steps")
        .and_then(Value::as_array)
        .ok_or_else(|| ckpt_err(&path, "missing `steps`"))?;
    let s = steps
        .iter()
        .find(|s| s.get("registry_name").and_then(Value::as_str) == Some(registry))
        .ok_or_else(|| {
            ckpt_err(
                &path,
                format!("no `{registry}` step: the checkpoint carries no normalization"),
            )
        })?;
    let state = s
        .get("state_file")
        .and_then(Value::as_str)
        .ok_or_else(|| ckpt_err(&path, format!("`{registry}` has no state_file")))?;
    Ok((
        s.get("config").cloned().unwrap_or(Value::Null),
        path,
        dir.join(state),
    ))
}

fn modes(cfg: &Value, path: &Path) -> Result<BTreeMap<String, (Mode, usize)>, InferError> {
    let map = cfg
        .get("norm_map")
        .and_then(Value::as_object)
        .ok_or_else(|| ckpt_err(path, "missing `norm_map`"))?;
    let feats = cfg
        .get("features")
        .and_then(Value::as_object)
        .ok_or_else(|| ckpt_err(path, "missing `features`"))?;
    let mut out = BTreeMap::new();
    for (k, f) in feats {
        let ty = f.get("type").and_then(Value::as_str).unwrap_or("");
        let mode = match map.get(ty).and_then(Value::as_str) {
            Some(m) => parse_mode(m, path)?,
            None => Mode::Identity,
        };
        let dim = if ty == "VISUAL" {
            3
        } else {
            f.pointer("/shape/0").and_then(Value::as_u64).unwrap_or(0) as usize
        };
        out.insert(k.clone(), (mode, dim));
    }
    Ok(out)
}

pub fn read_normalization(dir: &Path, config: &ActConfig) -> Result<Normalization, InferError> {
    let (pre, pre_path, pre_state) = step(dir, "policy_preprocessor.json", "normalizer_processor")?;
    let eps = pre.get("eps").and_then(Value::as_f64).unwrap_or(1e-8) as f32;
    let stats = read_stats(&pre_state)?;
    let mut inputs = BTreeMap::new();
    let m = modes(&pre, &pre_path)?;
    let mut wanted: Vec<String> = config.features.cameras.clone();
    if config.features.state_dim.is_some() {
        wanted.push(STATE.into());
    }
    if config.features.env_state_dim.is_some() {
        wanted.push(ENV_STATE.into());
    }
    for key in wanted {
        let (mode, dim) = *m.get(&key).ok_or_else(|| {
            ckpt_err(
                &pre_path,
                format!("the normalizer does not list input `{key}`"),
            )
        })?;
        inputs.insert(
            key.clone(),
            Affine::normalize(
                mode,
                stats_for(&stats, &key, mode, dim, &pre_state)?,
                eps,
                dim,
            ),
        );
    }
    let (post, post_path, post_state) =
        step(dir, "policy_postprocessor.json", "unnormalizer_processor")?;
    let eps = post.get("eps").and_then(Value::as_f64).unwrap_or(1e-8) as f32;
    let (mode, dim) = *modes(&post, &post_path)?
        .get(ACTION)
        .ok_or_else(|| ckpt_err(&post_path, "the unnormalizer does not list `action`"))?;
    let post_stats = read_stats(&post_state)?;
    let action = Affine::unnormalize(
        mode,
        stats_for(&post_stats, ACTION, mode, dim, &post_state)?,
        eps,
        dim,
    );
    Ok(Normalization { inputs, action })
}
