//! act-train: the training loop, checkpoints, exact resume, metrics and progress.
//!
//! Not built yet: this crate is filled in by the training issue (#5).
