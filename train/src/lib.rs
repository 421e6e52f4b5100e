//! act-train: trains ACT on a LeRobot dataset with LeRobot's recipe (AdamW with a backbone learning
//! rate, global gradient-norm clipping, the masked L1 + KL loss), and writes checkpoints that
//! LeRobot and act-infer both load, with the state for an exact resume.
//!
//! - [`config`]: the TOML run file and `--set` overrides.
//! - [`optim`]: torch's AdamW, parameter groups, `clip_grad_norm_`.
//! - [`schedule`]: constant, or warmup + cosine.
//! - [`inputs`]: a batch from act-data, normalized into the model's input.
//! - [`checkpoint`]: the checkpoint directory, written atomically.
//! - [`metrics`]: metrics.jsonl and loss.png.
//! - [`trainer`]: the loop.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod inputs;
pub mod metrics;
pub mod optim;
pub mod schedule;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{Outcome, train};

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("training state: {0}")]
    State(String),
    #[error(
        "step {step}: the loss is {value}; stopping. Last good checkpoint: {}",
        last_checkpoint.as_ref().map_or("none yet".to_string(), |p| p.display().to_string())
    )]
    NonFinite {
        step: u64,
        value: f64,
        last_checkpoint: Option<PathBuf>,
    },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Data(#[from] act_data::DataError),
    #[error(transparent)]
    Model(#[from] act_model::ModelError),
}

impl TrainError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
