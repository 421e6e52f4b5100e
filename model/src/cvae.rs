//! The CVAE encoder: a BERT-style encoder over [cls, robot state, action chunk] whose cls output
//! gives the latent's mean and log variance. It runs only in training, only with `use_vae`; at
//! inference the latent is zero.

use burn::module::{Module, Param};
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Tensor};

use crate::config::ActConfig;
use crate::cpu::linear::linear;
use crate::position::sinusoid_table;
use crate::transformer::Encoder;

#[derive(Module, Debug)]
pub struct VaeEncoder {
    pub encoder: Encoder,
    pub cls_embed: Embedding,
    pub robot_state_input_proj: Option<Linear>,
    pub action_input_proj: Linear,
    pub latent_output_proj: Linear,
    /// Fixed sinusoid table `[1, tokens, D]` (LeRobot's `vae_encoder_pos_enc` buffer).
    pub pos_enc: Param<Tensor<3>>,
    #[module(skip)]
    pub latent_dim: usize,
}

/// The latent distribution's parameters, each `[B, latent_dim]`.
#[derive(Debug, Clone)]
pub struct Latent {
    pub mu: Tensor<2>,
    /// log(σ²), LeRobot's `log_sigma_x2`.
    pub log_sigma_x2: Tensor<2>,
}

impl VaeEncoder {
    pub fn new(c: &ActConfig, device: &Device) -> Self {
        let tokens = 1 + c.chunk_size + c.features.state_dim.is_some() as usize;
        Self {
            encoder: Encoder::new(c, c.n_vae_encoder_layers, device),
            cls_embed: EmbeddingConfig::new(1, c.dim_model).init(device),
            robot_state_input_proj: c
                .features
                .state_dim
                .map(|d| LinearConfig::new(d, c.dim_model).init(device)),
            action_input_proj: LinearConfig::new(c.features.action_dim, c.dim_model).init(device),
            latent_output_proj: LinearConfig::new(c.dim_model, 2 * c.latent_dim).init(device),
            pos_enc: Param::from_tensor(
                sinusoid_table(tokens, c.dim_model, device).unsqueeze_dim(0),
            )
            .set_require_grad(false),
            latent_dim: c.latent_dim,
        }
    }

    /// `state`: `[B, S]`; `action`: `[B, chunk, A]`; `action_is_pad`: `[B, chunk]`.
    pub fn forward(
        &self,
        state: Option<&Tensor<2>>,
        action: Tensor<3>,
        action_is_pad: Tensor<2, Bool>,
    ) -> Latent {
        let [b, _, _] = action.dims();
        let device = action.device();
        let d = self.cls_embed.weight.dims()[1];
        let mut tokens = vec![
            self.cls_embed
                .weight
                .val()
                .unsqueeze_dim::<3>(0)
                .expand([b, 1, d]),
        ];
        if let (Some(proj), Some(s)) = (&self.robot_state_input_proj, state) {
            tokens.push(linear(proj, s.clone()).unsqueeze_dim(1));
        }
        let n_prefix = tokens.len();
        tokens.push(linear(&self.action_input_proj, action));
        let x = Tensor::cat(tokens, 1);
        // cls and state are never padding; the action tokens are where `action_is_pad` says.
        let prefix = Tensor::<2, Bool>::full([b, n_prefix], false, &device);
        let mask = Tensor::cat(vec![prefix, action_is_pad], 1);
        let pos = self.pos_enc.val();
        let cls = self
            .encoder
            .forward_first(x, Some(&pos), Some(mask), 1)
            .squeeze_dim::<2>(1);
        let params = linear(&self.latent_output_proj, cls);
        Latent {
            mu: params.clone().narrow(1, 0, self.latent_dim),
            log_sigma_x2: params.narrow(1, self.latent_dim, self.latent_dim),
        }
    }
}
