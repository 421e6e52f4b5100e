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
pub mod doctor;
pub mod inputs;
pub mod metrics;
pub mod optim;
pub mod schedule;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{Outcome, train};

use std::path::{Path, PathBuf};

/// Keeps glibc's malloc from handing freed tensor buffers back to the kernel: blocks under 32 MB
/// come from the heap (the default threshold starts at 128 KB and only grows as large blocks
/// are freed), and the heap's top is not trimmed. Without it a training step's tensors of a few
/// MB each came back as fresh pages every step, faulted in and zeroed by the kernel on the
/// thread that allocates (clear_page was 6% of the main worker's samples in a state-only
/// `act-train bench`; page faults 451-590 K against 283-302 K with this, CPUs busy 1.41-1.48
/// against 1.50-1.55). Memory stays at the step's peak, which it reaches every step anyway.
/// A no-op where the C library is not glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets malloc's parameters; it is called before any other thread runs.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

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
    /// The compute device failed (on a GPU: out of memory, a buffer larger than it allows, a
    /// lost device).
    #[error("the device failed {0}")]
    Device(String),
    #[error(transparent)]
    Data(#[from] act_data::DataError),
    #[error(transparent)]
    Model(#[from] act_model::ModelError),
    #[error(transparent)]
    Infer(#[from] act_infer::InferError),
}

impl TrainError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
