//! The model layer's error type. Every variant names what was wrong.

use std::path::PathBuf;

pub type Result<T> = std::result::Result<T, ModelError>;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    #[error("missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor { key: String, expected: Vec<usize> },
    #[error("tensor `{key}` has shape {got:?}, expected {expected:?}")]
    TensorShape {
        key: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// Input that the loaded model cannot take (the API maps this to INVALID_ARGUMENT).
    #[error("{field}: {rule}")]
    InvalidInput { field: String, rule: String },
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// A short stable label for metrics and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            ModelError::Io { .. } => "io",
            ModelError::Checkpoint { .. } => "checkpoint",
            ModelError::MissingTensor { .. } => "missing_tensor",
            ModelError::TensorShape { .. } => "tensor_shape",
            ModelError::Tokenizer(_) => "tokenizer",
            ModelError::InvalidInput { .. } => "invalid_input",
            ModelError::Candle(_) => "candle",
        }
    }

    pub(crate) fn invalid(field: impl Into<String>, rule: impl Into<String>) -> Self {
        ModelError::InvalidInput {
            field: field.into(),
            rule: rule.into(),
        }
    }
}
