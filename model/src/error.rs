//! The model crate's error: what was wrong with a config, an input or a weights file.

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("config: {0}")]
    Config(String),
    #[error("input: {0}")]
    Input(String),
    #[error("weights: {0}")]
    Weights(String),
}
