//! act-infer: the policy runtime that runs on the robot.
//!
//! [`Policy::load`] reads a checkpoint directory (LeRobot's `save_pretrained` layout: config.json,
//! model.safetensors, the normalizer processor files), [`Policy::select_action`] takes an
//! observation in robot units and returns one action in robot units, with LeRobot's two execution
//! modes: the action queue and temporal ensembling ([`ensemble::TemporalEnsembler`]).

pub mod bench;
pub mod checkpoint;
pub mod ensemble;
pub mod normalize;
pub mod policy;

pub use policy::{Observation, Policy};

#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("{path}: {message}")]
    Checkpoint {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("observation: {0}")]
    Observation(String),
    #[error(transparent)]
    Model(#[from] act_model::ModelError),
}

pub(crate) fn ckpt_err(path: &std::path::Path, message: impl Into<String>) -> InferError {
    InferError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}
