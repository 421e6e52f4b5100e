//! act-infer: the policy runtime that runs on the robot.
//!
//! [`Policy::load`] reads a checkpoint directory (LeRobot's `save_pretrained` layout: config.json,
//! model.safetensors, the normalizer processor files), [`Policy::select_action`] takes an
//! observation in robot units and returns one action in robot units, with LeRobot's two execution
//! modes (the action queue and temporal ensembling, [`ensemble::TemporalEnsembler`]) and the ACT
//! guide's blended re-query loop ([`blend::ChunkBlender`]). [`serve`] puts a policy behind openpi's
//! websocket protocol; [`remote`] is its client.

pub mod bench;
pub mod blend;
pub mod camera_check;
pub mod checkpoint;
pub mod ensemble;
pub mod execution;
pub mod normalize;
pub mod policy;
pub mod protocol;
pub mod remote;
pub mod serve;
pub mod serve_bench;
pub mod wire;

pub use execution::{Chunk, Execution};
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
    #[error("serve: {0}")]
    Serve(String),
    #[error(transparent)]
    Remote(#[from] remote::RemoteError),
}

/// A `HxW` size argument (`480x640`), both positive.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}`: expected HxW with positive integers, e.g. 480x640");
    let (h, w) = s.split_once('x').ok_or_else(bad)?;
    let p = |v: &str| v.parse::<usize>().ok().filter(|x| *x > 0).ok_or_else(bad);
    Ok((p(h)?, p(w)?))
}

pub(crate) fn ckpt_err(path: &std::path::Path, message: impl Into<String>) -> InferError {
    InferError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// What drives a robot tick by tick: the in-process [`Policy`] or a [`remote::RemotePolicy`].
pub trait Controller {
    /// The cameras read, `observation.images.<cam>` with the checkpoint's [C, H, W].
    fn cameras(&self) -> &checkpoint::CameraShapes;
    fn env_state_dim(&self) -> Option<usize>;
    fn execution(&self) -> Execution;
    /// Call at every episode start.
    fn reset(&mut self) -> Result<(), InferError>;
    fn select_action(&mut self, obs: &Observation) -> Result<Vec<f32>, InferError>;
    /// The deployment checks of the frames it is given, where the controller knows the
    /// training statistics (an in-process policy; a server checks its own frames).
    fn camera_check(&self) -> Option<camera_check::CameraCheck> {
        None
    }
}

impl Controller for Policy {
    fn cameras(&self) -> &checkpoint::CameraShapes {
        Policy::cameras(self)
    }

    fn camera_check(&self) -> Option<camera_check::CameraCheck> {
        Some(camera_check::CameraCheck::for_policy(self))
    }

    fn env_state_dim(&self) -> Option<usize> {
        self.config.features.env_state_dim
    }

    fn execution(&self) -> Execution {
        Policy::execution(self)
    }

    fn reset(&mut self) -> Result<(), InferError> {
        Policy::reset(self);
        Ok(())
    }

    fn select_action(&mut self, obs: &Observation) -> Result<Vec<f32>, InferError> {
        Policy::select_action(self, obs)
    }
}
