//! The ACT network: [latent, state, env_state, camera tokens...] through the transformer encoder,
//! `chunk_size` zero queries with learned positions through the decoder, and the action head.

use std::sync::{Arc, Mutex};

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Distribution, Tensor};

use crate::ModelError;
use crate::backbone::{FEATURE_CHANNELS, ResNet18};
use crate::config::ActConfig;
use crate::cpu::conv::conv2d;
use crate::cpu::linear::linear;
use crate::cpu::trunk::CpuVisionTrunk;
use crate::cvae::{Latent, VaeEncoder};
use crate::position::sine_2d;
use crate::transformer::{Decoder, Encoder};

/// One batch, normalized as the policy's preprocessing leaves it.
#[derive(Debug, Clone)]
pub struct ActInput {
    /// `observation.state` `[B, S]`.
    pub state: Option<Tensor<2>>,
    /// `observation.environment_state` `[B, E]`.
    pub env_state: Option<Tensor<2>>,
    /// One `[B, 3, H, W]` per camera, in `features.cameras` order, ImageNet-normalized.
    pub images: Vec<Tensor<4>>,
    /// The action chunk `[B, chunk, A]` and its padding `[B, chunk]`: training only.
    pub action: Option<Tensor<3>>,
    pub action_is_pad: Option<Tensor<2, Bool>>,
}

#[derive(Debug, Clone)]
pub struct ActOutput {
    /// `[B, chunk_size, action_dim]`.
    pub actions: Tensor<3>,
    /// The latent's parameters when the VAE encoder ran.
    pub latent: Option<Latent>,
}

#[derive(Module, Debug)]
pub struct Act {
    pub vae: Option<VaeEncoder>,
    pub backbone: Option<ResNet18>,
    pub encoder: Encoder,
    pub decoder: Decoder,
    pub encoder_robot_state_input_proj: Option<Linear>,
    pub encoder_env_state_input_proj: Option<Linear>,
    pub encoder_latent_input_proj: Linear,
    pub encoder_img_feat_input_proj: Option<Conv2d>,
    pub encoder_1d_feature_pos_embed: Embedding,
    pub decoder_pos_embed: Embedding,
    pub action_head: Linear,
    #[module(skip)]
    pub config: ActConfig,
    /// The first decoder layer's self-attention block output `(skip, x)` and its
    /// cross-attention's projected query, `[1, chunk, D]` each, set by
    /// [`Act::prepare_inference`]. The decoder's input is zeros plus learned positions, so these
    /// are the same for every observation.
    #[module(skip)]
    pub decoder_prefix: Option<[Tensor<3>; 3]>,
    /// The backbone and image projection packed for our CPU convolution, set by
    /// [`Act::prepare_inference`] on the Flex device.
    #[module(skip)]
    pub cpu_trunk: Option<CpuVisionTrunk>,
    /// The cameras' sine position embeddings at inference, computed once per feature-map size.
    #[module(skip)]
    pub camera_pos: CameraPos,
}

/// The 2D sine position embedding of a camera's feature map, `[1, h * w, D]`, by map size and
/// device: the same for every observation, so inference computes each size once (training
/// computes it every step, as LeRobot does). Clones share the cache.
#[derive(Debug, Clone, Default)]
pub struct CameraPos(Arc<Mutex<Vec<SizedPos>>>);

/// A map size, the device and the embedding there.
type SizedPos = ([usize; 2], Device, Tensor<3>);

impl CameraPos {
    /// The embedding for a `h x w` map of `d` channels.
    fn get(&self, [h, w]: [usize; 2], d: usize, device: &Device) -> Tensor<3> {
        // A poisoned lock only means another thread panicked while holding it: the cache is
        // a list of finished entries either way.
        let mut cache = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, _, t)) = cache
            .iter()
            .find(|(s, dev, _)| *s == [h, w] && dev == device)
        {
            return t.clone();
        }
        let t = camera_pos(d, h, w, device);
        cache.push(([h, w], device.clone(), t.clone()));
        t
    }
}

/// `sine_2d` as tokens: `[1, h * w, d]`.
fn camera_pos(d: usize, h: usize, w: usize, device: &Device) -> Tensor<3> {
    sine_2d(d / 2, h, w, device)
        .reshape([d, h * w])
        .swap_dims(0, 1)
        .unsqueeze_dim::<3>(0)
}

impl Act {
    /// A randomly initialized network (PyTorch's default inits; the backbone is random until
    /// ImageNet weights are loaded).
    pub fn new(config: &ActConfig, device: &Device) -> Result<Self, ModelError> {
        config.validate()?;
        let c = config;
        let f = &c.features;
        let has_cams = !f.cameras.is_empty();
        Ok(Self {
            vae: c.use_vae.then(|| VaeEncoder::new(c, device)),
            backbone: has_cams.then(|| ResNet18::new(device)),
            encoder: Encoder::new(c, c.n_encoder_layers, device),
            decoder: Decoder::new(c, device),
            encoder_robot_state_input_proj: f
                .state_dim
                .map(|d| LinearConfig::new(d, c.dim_model).init(device)),
            encoder_env_state_input_proj: f
                .env_state_dim
                .map(|d| LinearConfig::new(d, c.dim_model).init(device)),
            encoder_latent_input_proj: LinearConfig::new(c.latent_dim, c.dim_model).init(device),
            encoder_img_feat_input_proj: has_cams
                .then(|| Conv2dConfig::new([FEATURE_CHANNELS, c.dim_model], [1, 1]).init(device)),
            encoder_1d_feature_pos_embed: EmbeddingConfig::new(c.n_1d_tokens(), c.dim_model)
                .init(device),
            decoder_pos_embed: EmbeddingConfig::new(c.chunk_size, c.dim_model).init(device),
            action_head: LinearConfig::new(c.dim_model, f.action_dim).init(device),
            config: c.clone(),
            decoder_prefix: None,
            cpu_trunk: None,
            camera_pos: CameraPos::default(),
        })
    }

    /// Prepares the network for inference: folds the frozen batch norms into the convolutions.
    /// Do not train or save (in LeRobot's names) a folded network.
    pub fn fold_batch_norm(&mut self) {
        if let Some(b) = &mut self.backbone {
            b.fold_batch_norm();
        }
    }

    /// Prepares the network for inference: folds the batch norms, computes the first decoder
    /// layer's self-attention block and its cross-attention's query projection once (see
    /// `decoder_prefix`) and, on the CPU, packs the
    /// vision trunk ([`crate::cpu::trunk`]) and the transformer's linear layers
    /// ([`crate::cpu::streamed`]). Do not train or save a prepared network.
    pub fn prepare_inference(&mut self) -> Result<(), ModelError> {
        self.fold_batch_norm();
        let device = self.action_head.weight.device();
        let cpu = device == Device::flex();
        self.cpu_trunk = match (&self.backbone, &self.encoder_img_feat_input_proj) {
            (Some(b), Some(p)) if cpu => Some(CpuVisionTrunk::new(&b.trunk_weights(p)?)?),
            _ => None,
        };
        if cpu {
            self.encoder.pack_for_cpu()?;
            self.decoder.pack_for_cpu()?;
        }
        self.decoder_prefix = self.decoder.layers.first().map(|l0| {
            let c = &self.config;
            let device = self.action_head.weight.device();
            let queries = Tensor::zeros([1, c.chunk_size, c.dim_model], &device);
            let query_pos = self.decoder_pos_embed.weight.val().unsqueeze_dim::<3>(0);
            let (skip, x) = l0.self_attention_block(queries, &query_pos, 1);
            let query = l0.cross_query(&x, &query_pos);
            [skip, x, query]
        });
        Ok(())
    }

    /// The forward pass. With `train` and `use_vae` and actions given, the VAE encoder gives the
    /// latent, sampled with `noise` (`[B, latent_dim]`, drawn from N(0, 1) when None); otherwise the
    /// latent is zero, as at inference.
    pub fn forward(
        &self,
        input: &ActInput,
        train: bool,
        noise: Option<Tensor<2>>,
    ) -> Result<ActOutput, ModelError> {
        let c = &self.config;
        let batch = input
            .images
            .first()
            .map(|i| i.dims()[0])
            .or_else(|| input.env_state.as_ref().map(|e| e.dims()[0]))
            .ok_or_else(|| {
                ModelError::Input("the batch has neither images nor an environment state".into())
            })?;
        let device = self.action_head.weight.device();
        let mut latent_out = None;
        let latent_sample = match (&self.vae, &input.action, &input.action_is_pad, train) {
            (Some(vae), Some(action), pad, true) => {
                let pad = pad.clone().unwrap_or_else(|| {
                    Tensor::<2, Bool>::full([batch, c.chunk_size], false, &device)
                });
                let l = vae.forward(input.state.as_ref(), action.clone(), pad);
                let eps = noise.unwrap_or_else(|| {
                    Tensor::random(
                        [batch, c.latent_dim],
                        Distribution::Normal(0.0, 1.0),
                        &device,
                    )
                });
                let z = l.mu.clone() + (l.log_sigma_x2.clone() / 2.0).exp() * eps;
                latent_out = Some(l);
                z
            }
            _ => Tensor::zeros([batch, c.latent_dim], &device),
        };

        let d = c.dim_model;
        let mut tokens: Vec<Tensor<3>> =
            vec![linear(&self.encoder_latent_input_proj, latent_sample).unsqueeze_dim(1)];
        match (&self.encoder_robot_state_input_proj, &input.state) {
            (Some(p), Some(s)) => tokens.push(linear(p, s.clone()).unsqueeze_dim(1)),
            (Some(_), None) => {
                return Err(ModelError::Input(
                    "the policy reads observation.state, the batch has none".into(),
                ));
            }
            _ => {}
        }
        match (&self.encoder_env_state_input_proj, &input.env_state) {
            (Some(p), Some(e)) => tokens.push(linear(p, e.clone()).unsqueeze_dim(1)),
            (Some(_), None) => {
                return Err(ModelError::Input(
                    "the policy reads observation.environment_state, the batch has none".into(),
                ));
            }
            _ => {}
        }
        let n1 = tokens.len();
        let mut pos: Vec<Tensor<3>> = vec![
            self.encoder_1d_feature_pos_embed
                .weight
                .val()
                .unsqueeze_dim::<3>(0)
                .expand([batch, n1, d]),
        ];
        if let (Some(backbone), Some(proj)) = (&self.backbone, &self.encoder_img_feat_input_proj) {
            if input.images.len() != c.features.cameras.len() {
                return Err(ModelError::Input(format!(
                    "{} camera images for {} cameras",
                    input.images.len(),
                    c.features.cameras.len()
                )));
            }
            for img in &input.images {
                let (feat, [h, w]) = match (&self.cpu_trunk, train) {
                    (Some(trunk), false) => trunk.forward(img.clone(), &device)?,
                    _ => {
                        let feat = backbone.forward(img.clone());
                        let [_, _, h, w] = feat.dims();
                        let feat = conv2d(proj, feat)
                            .reshape([batch, d, h * w])
                            .swap_dims(1, 2);
                        (feat, [h, w])
                    }
                };
                let cam_pos = if train {
                    camera_pos(d, h, w, &device)
                } else {
                    self.camera_pos.get([h, w], d, &device)
                }
                .expand([batch, h * w, d]);
                tokens.push(feat);
                pos.push(cam_pos);
            }
        }
        let tokens = Tensor::cat(tokens, 1);
        let pos = Tensor::cat(pos, 1);
        let memory = self.encoder.forward(tokens, Some(&pos), None);
        let query_pos = self.decoder_pos_embed.weight.val().unsqueeze_dim::<3>(0);
        let out = match (&self.decoder_prefix, train) {
            (Some([skip, x, query]), false) => {
                let query_pos = query_pos.expand([batch, c.chunk_size, d]);
                let b = |t: &Tensor<3>| t.clone().expand([batch, c.chunk_size, d]);
                self.decoder.forward_from(
                    (b(skip), b(x)),
                    Some(b(query)),
                    &memory,
                    &query_pos,
                    &pos,
                )
            }
            _ => {
                // One row of zeros per query, broadcast to the batch by the decoder.
                let queries = Tensor::zeros([1, c.chunk_size, d], &device);
                self.decoder.forward(queries, &memory, &query_pos, &pos)
            }
        };
        Ok(ActOutput {
            actions: linear(&self.action_head, out),
            latent: latent_out,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The inference cache gives each map size its own embedding, the same as computing it,
    /// and computes each size once.
    #[test]
    fn camera_positions_are_cached_per_map_size() {
        let device = Device::flex();
        let cache = CameraPos::default();
        for [h, w] in [[3, 4], [15, 20], [3, 4], [15, 20]] {
            let got = cache.get([h, w], 64, &device).into_data();
            let want = camera_pos(64, h, w, &device).into_data();
            assert_eq!(got, want, "{h}x{w}");
        }
        let sizes: Vec<[usize; 2]> = cache.0.lock().unwrap().iter().map(|(s, _, _)| *s).collect();
        assert_eq!(sizes, [[3, 4], [15, 20]]);
    }
}
