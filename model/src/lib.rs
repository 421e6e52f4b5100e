//! act-model: the ACT network (Action Chunking with Transformers) in burn 0.22, matching LeRobot's
//! `modeling_act.py` layer for layer and name for name.
//!
//! - [`config::ActConfig`]: LeRobot's config fields and defaults.
//! - [`backbone`]: ResNet-18 to layer4 with frozen batch norm.
//! - [`position`]: the VAE encoder's sinusoid table and the 2-D sine embedding.
//! - [`transformer`]: DETR-style encoder/decoder layers (position into queries and keys only).
//! - [`cvae`]: the CVAE encoder (training only).
//! - [`act::Act`]: the whole network; [`loss::act_loss`]: masked L1 + KL.
//! - [`normalize`]: LeRobot's feature normalization, for training and the runtime alike.
//! - [`weights`]: `model.safetensors` in LeRobot's names, both ways.
//!
//! Beneath the network, [`cpu`] holds the CPU kernels it runs on for inference and training;
//! [`runtime`] the device choice and the process utilities.

pub mod act;
pub mod backbone;
pub mod config;
pub mod cpu;
pub mod cvae;
pub mod error;
pub mod loss;
pub mod normalize;
pub mod position;
pub mod runtime;
#[cfg(test)]
mod testing;
pub mod transformer;
pub mod weights;

pub use act::{Act, ActInput, ActOutput};
pub use config::{ActConfig, ActFeatures, Activation, Preset};
pub use error::ModelError;
