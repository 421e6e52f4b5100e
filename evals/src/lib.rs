//! act-eval: the MuJoCo ALOHA simulation (gym-aloha in a Python subprocess, evals/sim/server.py)
//! driven from Rust: scripted demonstrations recorded into LeRobot datasets, and policy rollouts
//! with success rates, videos and a summary plot.
//!
//! - [`protocol`]: the length-prefixed frames on the simulator's stdin/stdout.
//! - [`sim`]: the simulator process, with timeouts and its stderr in every error.
//! - [`scripted`]: the original ACT's scripted end-effector policies.
//! - [`record`]: demonstrations into a dataset.
//! - [`rollout`]: policy evaluation.
//! - [`curve`]: success against training minutes, beside the published figures.

pub mod curve;
pub mod interval;
pub mod protocol;
pub mod record;
pub mod rollout;
pub mod scripted;
pub mod sim;

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("simulator: {0}")]
    Sim(String),
    #[error("simulator protocol: {0}")]
    Protocol(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Data(#[from] act_data::DataError),
    #[error(transparent)]
    Policy(#[from] act_infer::InferError),
}

impl EvalError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
