//! The policy: a checkpoint loaded for control. Observations come in robot units (joint state,
//! optional environment state, camera images as uint8 HxWx3 or float 3xHxW in [0, 1], of any
//! size); actions go out in robot units, one a tick through the [`Executor`].

use std::collections::BTreeMap;
use std::path::Path;

use act_model::{Act, ActConfig, ActInput};
use burn::tensor::{Device, Tensor, TensorData};

use crate::InferError;
use crate::checkpoint::{
    CameraShapes, ENV_STATE, Normalization, STATE, read_config, read_normalization,
};
use crate::execution::{Chunk, Execution, Executor, check_n_action_steps};

/// A camera frame of `height` x `width` pixels, resized to the checkpoint's size when it differs.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub height: usize,
    pub width: usize,
    pub pixels: Pixels,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    /// As it comes off the camera: packed RGB24, row-major HxWx3.
    Rgb8(Vec<u8>),
    /// As LeRobot's datasets hold it: float CHW in [0, 1].
    Chw32(Vec<f32>),
}

impl Image {
    pub fn rgb8(height: usize, width: usize, rgb: Vec<u8>) -> Self {
        Self {
            height,
            width,
            pixels: Pixels::Rgb8(rgb),
        }
    }

    pub fn chw_f32(height: usize, width: usize, chw: Vec<f32>) -> Self {
        Self {
            height,
            width,
            pixels: Pixels::Chw32(chw),
        }
    }

    fn values(&self) -> usize {
        match &self.pixels {
            Pixels::Rgb8(v) => v.len(),
            Pixels::Chw32(v) => v.len(),
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    pub state: Option<Vec<f32>>,
    pub env_state: Option<Vec<f32>>,
    /// By camera key (`observation.images.<cam>`).
    pub images: BTreeMap<String, Image>,
}

pub struct Policy {
    pub model: Act,
    pub config: ActConfig,
    cameras: CameraShapes,
    norm: Normalization,
    device: Device,
    executor: Executor,
}

impl Policy {
    /// Loads a checkpoint directory (LeRobot's `save_pretrained` layout, which act-train writes
    /// too), with the frozen batch norms folded into the convolutions.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, InferError> {
        Self::load_with(dir, device, true)
    }

    /// [`Policy::load`], choosing whether to prepare the network for inference (fold the batch
    /// norms, precompute the decoder's self-attention; `false` measures what that buys).
    pub fn load_with(dir: &Path, device: &Device, prepare: bool) -> Result<Self, InferError> {
        let (config, cameras) = read_config(&dir.join("config.json"))?;
        let norm = read_normalization(dir, &config)?;
        let mut model = Act::new(&config, device)?;
        model.load_lerobot(&dir.join("model.safetensors"))?;
        if prepare {
            model.prepare_inference()?;
        }
        Ok(Self::assemble(model, config, cameras, norm, device))
    }

    /// Switches to temporal ensembling with `coeff` (which executes one step per prediction, so
    /// n_action_steps becomes 1), or back to the action queue with None.
    pub fn set_temporal_ensemble(&mut self, coeff: Option<f64>) {
        self.config.temporal_ensemble_coeff = coeff;
        if coeff.is_some() {
            self.config.n_action_steps = 1;
        }
        self.set_execution(match coeff {
            Some(coeff) => Execution::Ensemble { coeff },
            None => Execution::Queue {
                n_action_steps: self.config.n_action_steps,
            },
        });
    }

    pub fn set_n_action_steps(&mut self, n: usize) -> Result<(), InferError> {
        check_n_action_steps(n, self.config.chunk_size)?;
        self.config.n_action_steps = n;
        if let Execution::Queue { .. } = self.executor.execution() {
            self.set_execution(Execution::Queue { n_action_steps: n });
        }
        self.reset();
        Ok(())
    }

    /// Any of the three execution modes (the queue, LeRobot's ensembling, the guide's blend).
    pub fn set_execution(&mut self, execution: Execution) {
        self.executor = Executor::new(execution, self.config.chunk_size);
    }

    pub fn execution(&self) -> Execution {
        self.executor.execution()
    }

    /// Call at every episode start.
    pub fn reset(&mut self) {
        self.executor.reset();
    }

    /// One action for this control tick.
    pub fn select_action(&mut self, obs: &Observation) -> Result<Vec<f32>, InferError> {
        let chunk = match self.executor.needs_chunk() {
            true => Some(self.predict_chunk(obs)?),
            false => None,
        };
        self.executor
            .step(chunk)
            .ok_or_else(|| InferError::Observation("no action for this step".into()))
    }

    /// The whole chunk predicted from `obs`, unnormalized: `chunk_size` actions.
    pub fn predict_chunk(&self, obs: &Observation) -> Result<Chunk, InferError> {
        let (_, v) = self.run(&self.input(std::slice::from_ref(obs))?)?;
        Ok(v.chunks(self.config.features.action_dim)
            .map(<[f32]>::to_vec)
            .collect())
    }

    /// The model on a normalized input: unnormalized actions `[B, chunk, A]`, flat.
    fn run(&self, input: &ActInput) -> Result<(Vec<usize>, Vec<f32>), InferError> {
        // One hand-over to the thread pool for the whole forward, not one per parallel op.
        let a =
            act_model::runtime::on_rayon_worker(|| self.model.forward(input, false, None))?.actions;
        let shape = a.dims().to_vec();
        let mut v = a
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| InferError::Observation(format!("{e:?}")))?;
        self.norm.action.apply(&mut v);
        Ok((shape, v))
    }

    fn vector(
        &self,
        key: &str,
        v: Option<&Vec<f32>>,
        dim: Option<usize>,
        obs_n: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), InferError> {
        let (Some(dim), Some(v)) = (dim, v) else {
            return match dim {
                Some(_) => Err(InferError::Observation(format!(
                    "observation {obs_n} lacks `{key}`, which the policy reads"
                ))),
                None => Ok(()),
            };
        };
        if v.len() != dim {
            return Err(InferError::Observation(format!(
                "`{key}` has {} values, the policy expects {dim}",
                v.len()
            )));
        }
        if let Some(p) = v.iter().position(|x| !x.is_finite()) {
            return Err(InferError::Observation(format!("`{key}`[{p}] is {}", v[p])));
        }
        let start = out.len();
        out.extend_from_slice(v);
        self.norm.inputs[key].apply(&mut out[start..]);
        Ok(())
    }

    /// Observations to the model's normalized batch.
    pub fn input(&self, obs: &[Observation]) -> Result<ActInput, InferError> {
        let f = &self.config.features;
        let (mut state, mut env) = (Vec::new(), Vec::new());
        let mut images: Vec<Vec<f32>> = vec![Vec::new(); self.cameras.len()];
        for (n, o) in obs.iter().enumerate() {
            self.vector(STATE, o.state.as_ref(), f.state_dim, n, &mut state)?;
            self.vector(
                ENV_STATE,
                o.env_state.as_ref(),
                f.env_state_dim,
                n,
                &mut env,
            )?;
            for (ci, (key, [_, h, w])) in self.cameras.iter().enumerate() {
                let img = o.images.get(key).ok_or_else(|| {
                    InferError::Observation(format!("observation {n} lacks camera `{key}`"))
                })?;
                if img.values() != img.height * img.width * 3 {
                    return Err(InferError::Observation(format!(
                        "`{key}`: {} values for {}x{}x3",
                        img.values(),
                        img.height,
                        img.width
                    )));
                }
                push_chw(img, (*h, *w), &mut images[ci]);
            }
        }
        Ok(self.tensors(obs.len(), state, env, images))
    }

    /// A batch under LeRobot's key names (`observation.state` [B, S],
    /// `observation.environment_state` [B, E], `observation.images.<cam>` [B, 3, H, W] float in
    /// [0, 1], robot units) to the normalized model input.
    pub fn input_from_batch(
        &self,
        batch: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    ) -> Result<ActInput, InferError> {
        let f = &self.config.features;
        let mut b: Option<usize> = None;
        let mut take = |key: &str, want: &[usize]| -> Result<Vec<f32>, InferError> {
            let (shape, v) = batch
                .get(key)
                .ok_or_else(|| InferError::Observation(format!("the batch lacks `{key}`")))?;
            if shape.len() != want.len() + 1 || shape[1..] != *want {
                return Err(InferError::Observation(format!(
                    "`{key}` has shape {shape:?}, expected [B, {want:?}]"
                )));
            }
            let bs = *b.get_or_insert(shape[0]);
            if bs != shape[0] {
                return Err(InferError::Observation(format!(
                    "`{key}` has batch size {}, the other inputs {bs}",
                    shape[0]
                )));
            }
            if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                return Err(InferError::Observation(format!(
                    "`{key}` holds {} at flat index {p}",
                    v[p]
                )));
            }
            Ok(v.clone())
        };
        let mut state = match f.state_dim {
            Some(d) => take(STATE, &[d])?,
            None => Vec::new(),
        };
        let mut env = match f.env_state_dim {
            Some(d) => take(ENV_STATE, &[d])?,
            None => Vec::new(),
        };
        let mut images = Vec::new();
        for (key, chw) in &self.cameras {
            images.push(take(key, chw)?);
        }
        let b = b.ok_or_else(|| InferError::Observation("empty batch".into()))?;
        if let Some(a) = self.norm.inputs.get(STATE) {
            a.apply(&mut state);
        }
        if let Some(a) = self.norm.inputs.get(ENV_STATE) {
            a.apply(&mut env);
        }
        Ok(self.tensors(b, state, env, images))
    }

    /// The model input from normalized vectors and CHW images in [0, 1] (normalized here).
    fn tensors(
        &self,
        b: usize,
        state: Vec<f32>,
        env: Vec<f32>,
        mut images: Vec<Vec<f32>>,
    ) -> ActInput {
        let f = &self.config.features;
        for (img, (key, [_, h, w])) in images.iter_mut().zip(&self.cameras) {
            self.norm.inputs[key].apply_chw(img, h * w);
        }
        let d = &self.device;
        let t2 = |v: Vec<f32>, dim: usize| Tensor::<2>::from_data(TensorData::new(v, [b, dim]), d);
        ActInput {
            state: f.state_dim.map(|dim| t2(state, dim)),
            env_state: f.env_state_dim.map(|dim| t2(env, dim)),
            images: images
                .into_iter()
                .zip(&self.cameras)
                .map(|(v, (_, [c, h, w]))| {
                    Tensor::<4>::from_data(TensorData::new(v, [b, *c, *h, *w]), d)
                })
                .collect(),
            action: None,
            action_is_pad: None,
        }
    }

    /// Actions `[B, chunk, A]` for a batch under LeRobot's key names, unnormalized.
    pub fn predict_batch(
        &self,
        batch: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    ) -> Result<(Vec<usize>, Vec<f32>), InferError> {
        self.run(&self.input_from_batch(batch)?)
    }

    /// A policy with random weights and identity normalization, for benchmarks.
    pub fn random(
        config: ActConfig,
        cameras: CameraShapes,
        device: &Device,
        prepare: bool,
    ) -> Result<Self, InferError> {
        let mut model = Act::new(&config, device)?;
        if prepare {
            model.prepare_inference()?;
        }
        let f = &config.features;
        let identity = crate::normalize::Affine::identity;
        let mut inputs = BTreeMap::new();
        if let Some(d) = f.state_dim {
            inputs.insert(STATE.to_string(), identity(d));
        }
        if let Some(d) = f.env_state_dim {
            inputs.insert(ENV_STATE.to_string(), identity(d));
        }
        for (k, _) in &cameras {
            inputs.insert(k.clone(), identity(3));
        }
        let norm = Normalization {
            inputs,
            action: identity(f.action_dim),
        };
        Ok(Self::assemble(model, config, cameras, norm, device))
    }

    fn assemble(
        model: Act,
        config: ActConfig,
        cameras: CameraShapes,
        norm: Normalization,
        device: &Device,
    ) -> Self {
        let execution = match config.temporal_ensemble_coeff {
            Some(coeff) => Execution::Ensemble { coeff },
            None => Execution::Queue {
                n_action_steps: config.n_action_steps,
            },
        };
        let executor = Executor::new(execution, config.chunk_size);
        Self {
            model,
            config,
            cameras,
            norm,
            device: device.clone(),
            executor,
        }
    }

    /// How the input `key` is normalized before the network, when it is.
    pub fn input_normalization(&self, key: &str) -> Option<&act_model::normalize::Affine> {
        self.norm.inputs.get(key)
    }

    /// Actions in robot units (any number of `[A]` rows back to back) to the model's normalized
    /// units, in place: what training compares the predictions with.
    pub fn normalize_action(&self, a: &mut [f32]) {
        self.norm.action.inverse().apply(a);
    }

    pub fn cameras(&self) -> &CameraShapes {
        &self.cameras
    }
}

/// A frame (resized to `size` when it differs, with a triangle filter) to float CHW in [0, 1],
/// appended.
fn push_chw(img: &Image, size: (usize, usize), out: &mut Vec<f32>) {
    let (h, w) = size;
    let plane = h * w;
    let base = out.len();
    out.resize(base + 3 * plane, 0.0);
    let same = (img.height, img.width) == (h, w);
    let filter = image::imageops::FilterType::Triangle;
    match &img.pixels {
        Pixels::Rgb8(rgb) => {
            let resized;
            let rgb: &[u8] = if same {
                rgb
            } else {
                let src =
                    image::RgbImage::from_raw(img.width as u32, img.height as u32, rgb.clone())
                        .unwrap_or_default();
                resized = image::imageops::resize(&src, w as u32, h as u32, filter).into_raw();
                &resized
            };
            for (p, px) in rgb.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    out[base + c * plane + p] = px[c] as f32 / 255.0;
                }
            }
        }
        Pixels::Chw32(chw) if same => out[base..].copy_from_slice(chw),
        Pixels::Chw32(chw) => {
            let src_plane = img.height * img.width;
            let hwc: Vec<f32> = (0..src_plane)
                .flat_map(|p| (0..3).map(move |c| chw[c * src_plane + p]))
                .collect();
            let src = image::Rgb32FImage::from_raw(img.width as u32, img.height as u32, hwc)
                .unwrap_or_default();
            let resized = image::imageops::resize(&src, w as u32, h as u32, filter).into_raw();
            for (p, px) in resized.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    out[base + c * plane + p] = px[c];
                }
            }
        }
    }
}
