//! `ActConfig`: LeRobot's ACT configuration, field for field (configuration_act.py), plus the
//! input and output features the network is built for.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::normalize::{NormMode, default_mapping};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Gelu,
    Glu,
}

/// What the network reads and predicts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActFeatures {
    /// `observation.state` dimension (joint positions), if the policy reads it.
    pub state_dim: Option<usize>,
    /// `observation.environment_state` dimension (object poses), if the policy reads it.
    pub env_state_dim: Option<usize>,
    /// Camera keys in token order (`observation.images.<cam>`); all share the backbone.
    pub cameras: Vec<String>,
    pub action_dim: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActConfig {
    #[serde(default = "d::chunk_size")]
    pub chunk_size: usize,
    #[serde(default = "d::chunk_size")]
    pub n_action_steps: usize,
    #[serde(default = "d::replace_final_stride_with_dilation")]
    pub replace_final_stride_with_dilation: bool,
    #[serde(default = "d::pre_norm")]
    pub pre_norm: bool,
    #[serde(default = "d::dim_model")]
    pub dim_model: usize,
    #[serde(default = "d::n_heads")]
    pub n_heads: usize,
    #[serde(default = "d::dim_feedforward")]
    pub dim_feedforward: usize,
    #[serde(default = "d::feedforward_activation")]
    pub feedforward_activation: Activation,
    #[serde(default = "d::n_encoder_layers")]
    pub n_encoder_layers: usize,
    #[serde(default = "d::n_decoder_layers")]
    pub n_decoder_layers: usize,
    #[serde(default = "d::use_vae")]
    pub use_vae: bool,
    #[serde(default = "d::latent_dim")]
    pub latent_dim: usize,
    #[serde(default = "d::n_vae_encoder_layers")]
    pub n_vae_encoder_layers: usize,
    #[serde(default)]
    pub temporal_ensemble_coeff: Option<f64>,
    #[serde(default = "d::dropout")]
    pub dropout: f64,
    #[serde(default = "d::kl_weight")]
    pub kl_weight: f64,
    /// Per feature type (`VISUAL`, `STATE`, `ENV`, `ACTION`), how the policy normalizes it; a type
    /// left out is not normalized. LeRobot's default leaves out `ENV`.
    #[serde(default = "default_mapping")]
    pub normalization_mapping: BTreeMap<String, NormMode>,
    pub features: ActFeatures,
}

/// The largest sizes a config may ask for: well above any ACT trained (LeRobot's defaults are
/// chunk 100, width 512, feed-forward 3200, 4 + 1 layers), well below what would exhaust memory
/// before the network is built.
pub const MAX_CHUNK: usize = 10_000;
pub const MAX_WIDTH: usize = 8192;
pub const MAX_FEEDFORWARD: usize = 65_536;
pub const MAX_LAYERS: usize = 64;
pub const MAX_FEATURE: usize = 4096;

/// LeRobot's defaults.
mod d {
    use super::Activation;
    pub fn chunk_size() -> usize {
        100
    }
    pub fn replace_final_stride_with_dilation() -> bool {
        false
    }
    pub fn pre_norm() -> bool {
        false
    }
    pub fn dim_model() -> usize {
        512
    }
    pub fn n_heads() -> usize {
        8
    }
    pub fn dim_feedforward() -> usize {
        3200
    }
    pub fn feedforward_activation() -> Activation {
        Activation::Relu
    }
    pub fn n_encoder_layers() -> usize {
        4
    }
    pub fn n_decoder_layers() -> usize {
        1
    }
    pub fn use_vae() -> bool {
        true
    }
    pub fn latent_dim() -> usize {
        32
    }
    pub fn n_vae_encoder_layers() -> usize {
        4
    }
    pub fn dropout() -> f64 {
        0.1
    }
    pub fn kl_weight() -> f64 {
        10.0
    }
}

impl ActConfig {
    /// LeRobot's defaults for the given features (the ALOHA sim policy with one `top` camera:
    /// `ActFeatures { state_dim: Some(14), env_state_dim: None, cameras: vec!["observation.images.top".into()], action_dim: 14 }`).
    pub fn new(features: ActFeatures) -> Self {
        Self {
            chunk_size: d::chunk_size(),
            n_action_steps: d::chunk_size(),
            replace_final_stride_with_dilation: d::replace_final_stride_with_dilation(),
            pre_norm: d::pre_norm(),
            dim_model: d::dim_model(),
            n_heads: d::n_heads(),
            dim_feedforward: d::dim_feedforward(),
            feedforward_activation: d::feedforward_activation(),
            n_encoder_layers: d::n_encoder_layers(),
            n_decoder_layers: d::n_decoder_layers(),
            use_vae: d::use_vae(),
            latent_dim: d::latent_dim(),
            n_vae_encoder_layers: d::n_vae_encoder_layers(),
            temporal_ensemble_coeff: None,
            dropout: d::dropout(),
            kl_weight: d::kl_weight(),
            normalization_mapping: default_mapping(),
            features,
        }
    }

    /// Every value checked before a network is built from it: the ranges it must lie in (so no
    /// assertion of burn's and no absurd allocation is reachable from a file), then the checks
    /// LeRobot's config makes. Errors name the field, the value and what is allowed.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Config(m));
        if !(self.dropout.is_finite() && (0.0..1.0).contains(&self.dropout)) {
            return bad(format!(
                "`dropout` = {}: expected a probability in [0, 1)",
                self.dropout
            ));
        }
        if !(self.kl_weight.is_finite() && self.kl_weight >= 0.0) {
            return bad(format!(
                "`kl_weight` = {}: expected a finite number >= 0",
                self.kl_weight
            ));
        }
        if let Some(c) = self.temporal_ensemble_coeff
            && !c.is_finite()
        {
            return bad(format!(
                "`temporal_ensemble_coeff` = {c}: expected a finite number"
            ));
        }
        let f = &self.features;
        let sizes = [
            ("chunk_size", Some(self.chunk_size), MAX_CHUNK),
            ("n_action_steps", Some(self.n_action_steps), MAX_CHUNK),
            ("dim_model", Some(self.dim_model), MAX_WIDTH),
            ("n_heads", Some(self.n_heads), MAX_WIDTH),
            (
                "dim_feedforward",
                Some(self.dim_feedforward),
                MAX_FEEDFORWARD,
            ),
            ("n_encoder_layers", Some(self.n_encoder_layers), MAX_LAYERS),
            ("n_decoder_layers", Some(self.n_decoder_layers), MAX_LAYERS),
            ("latent_dim", Some(self.latent_dim), MAX_WIDTH),
            (
                "n_vae_encoder_layers",
                self.use_vae.then_some(self.n_vae_encoder_layers),
                MAX_LAYERS,
            ),
            ("features.action_dim", Some(f.action_dim), MAX_FEATURE),
            ("features.state_dim", f.state_dim, MAX_FEATURE),
            ("features.env_state_dim", f.env_state_dim, MAX_FEATURE),
        ];
        for (name, v, max) in sizes {
            if let Some(v) = v
                && !(1..=max).contains(&v)
            {
                return bad(format!("`{name}` = {v}: expected 1 to {max}"));
            }
        }
        if f.cameras.is_empty() && f.env_state_dim.is_none() {
            return bad("ACT needs at least one camera or an environment state".into());
        }
        if self.n_action_steps > self.chunk_size {
            return bad(format!(
                "n_action_steps {} exceeds chunk_size {}",
                self.n_action_steps, self.chunk_size
            ));
        }
        if self.temporal_ensemble_coeff.is_some() && self.n_action_steps > 1 {
            return bad("temporal ensembling needs n_action_steps = 1".into());
        }
        if !self.dim_model.is_multiple_of(self.n_heads) {
            return bad(format!(
                "dim_model {} is not divisible by n_heads {}",
                self.dim_model, self.n_heads
            ));
        }
        if self.feedforward_activation == Activation::Glu {
            // LeRobot applies F.glu, which halves dim_feedforward before linear2 expects it whole:
            // its own forward fails. Not offered until LeRobot defines the shapes.
            return bad("feedforward_activation `glu` halves the feed-forward width and LeRobot's linear2 cannot take it; use relu or gelu".into());
        }
        if self.replace_final_stride_with_dilation {
            // torchvision's BasicBlock raises on dilation > 1, so LeRobot fails the same way.
            return bad("replace_final_stride_with_dilation needs a dilated layer4, which ResNet-18's BasicBlock does not support (torchvision raises too)".into());
        }
        if let Some(t) = self
            .normalization_mapping
            .keys()
            .find(|t| !["VISUAL", "STATE", "ENV", "ACTION"].contains(&t.as_str()))
        {
            return bad(format!(
                "normalization_mapping: unknown feature type `{t}` (VISUAL, STATE, ENV, ACTION)"
            ));
        }
        Ok(())
    }

    /// Tokens the transformer encoder sees before the image tokens: latent, state, env state.
    pub fn n_1d_tokens(&self) -> usize {
        1 + self.features.state_dim.is_some() as usize
            + self.features.env_state_dim.is_some() as usize
    }
}

/// The benchmark configurations, shared by `act-infer bench` and `act-train bench` and their
/// PyTorch counterparts (tests/interop/bench_lerobot_*.py): LeRobot's default ACT with 14-D state
/// and action and one `top` camera at 480x640 or 96x128, or no camera and a 7-D environment state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Preset {
    /// LeRobot's ALOHA sim defaults: 14-D state and action, one 480x640 camera, dim 512.
    Aloha,
    /// The same at 96x128.
    Aloha96x128,
    /// Joint state and environment state, no camera, dim 512.
    StateOnly,
}

impl Preset {
    /// The config, the cameras with their (C, H, W), and a description.
    pub fn config(self) -> (ActConfig, Vec<(String, [usize; 3])>, &'static str) {
        let cam = |h, w| vec![("observation.images.top".to_string(), [3usize, h, w])];
        let (env, cams, name) = match self {
            Preset::Aloha => (None, cam(480, 640), "aloha (1 camera 480x640)"),
            Preset::Aloha96x128 => (None, cam(96, 128), "aloha (1 camera 96x128)"),
            Preset::StateOnly => (Some(7), vec![], "state-only (state 14 + env 7)"),
        };
        let f = ActFeatures {
            state_dim: Some(14),
            env_state_dim: env,
            cameras: cams.iter().map(|(k, _)| k.clone()).collect(),
            action_dim: 14,
        };
        (ActConfig::new(f), cams, name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state_only() -> ActConfig {
        Preset::StateOnly.config().0
    }

    /// Each out-of-range value is refused, naming the field and the value.
    #[test]
    fn every_value_is_checked_before_a_network_is_built() {
        assert!(state_only().validate().is_ok());
        type Edit = fn(&mut ActConfig);
        let cases: [(Edit, &str); 12] = [
            (
                |c| c.dropout = 9.223372036854776e18,
                "`dropout` = 9223372036854776000",
            ),
            (|c| c.dropout = 1.0, "`dropout` = 1"),
            (|c| c.dropout = f64::NAN, "`dropout` = NaN"),
            (|c| c.kl_weight = -1.0, "`kl_weight` = -1"),
            (|c| c.chunk_size = 0, "`chunk_size` = 0"),
            (
                |c| c.dim_model = 1 << 40,
                "`dim_model` = 1099511627776: expected 1 to 8192",
            ),
            (|c| c.n_heads = 0, "`n_heads` = 0"),
            (|c| c.n_heads = 7, "not divisible by n_heads 7"),
            (|c| c.dim_feedforward = 0, "`dim_feedforward` = 0"),
            (|c| c.n_decoder_layers = 1000, "`n_decoder_layers` = 1000"),
            (
                |c| c.features.state_dim = Some(0),
                "`features.state_dim` = 0",
            ),
            (
                |c| c.n_action_steps = 101,
                "n_action_steps 101 exceeds chunk_size 100",
            ),
        ];
        for (edit, want) in cases {
            let mut c = state_only();
            edit(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{e:?} lacks {want:?}");
        }
        // The VAE's own depth only matters with the VAE.
        let mut c = state_only();
        c.use_vae = false;
        c.n_vae_encoder_layers = 0;
        assert!(c.validate().is_ok());
    }
}
