//! [`EngineError`]: the one error type of the engine layer.
//!
//! Owns the classification of every failure the engine can report. Each variant maps to
//! exactly one gRPC status in `api::status`, and every message is meant for the client:
//! it says what was wrong and, where it can, what to do instead. Bad input is always
//! [`EngineError::InvalidInput`] naming the field and the rule, never `Internal`.

use crate::model::ModelError;

/// What went wrong while serving a request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EngineError {
    /// Malformed input: `field` names it (e.g. `observation.images[1].camera`) and `rule`
    /// says what it must satisfy.
    #[error("{field}: {rule}")]
    InvalidInput { field: String, rule: String },
    /// An unknown, expired or released context.
    #[error("{0}")]
    NotFound(String),
    /// The queue or the context memory is full.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The loaded artifacts cannot serve the request (no critic, no calibration).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The caller's deadline passed before the work was done; the work was skipped.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The engine is loading or shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// A bug or a failure of the model computation.
    #[error("{0}")]
    Internal(String),
}

impl EngineError {
    /// A short stable label for metrics and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            EngineError::InvalidInput { .. } => "invalid_input",
            EngineError::NotFound(_) => "not_found",
            EngineError::ResourceExhausted(_) => "resource_exhausted",
            EngineError::FailedPrecondition(_) => "failed_precondition",
            EngineError::DeadlineExceeded(_) => "deadline_exceeded",
            EngineError::Unavailable(_) => "unavailable",
            EngineError::Internal(_) => "internal",
        }
    }

    /// An [`EngineError::InvalidInput`].
    pub fn invalid(field: impl Into<String>, rule: impl Into<String>) -> Self {
        EngineError::InvalidInput {
            field: field.into(),
            rule: rule.into(),
        }
    }
}

impl From<ModelError> for EngineError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::InvalidInput { field, rule } => EngineError::InvalidInput { field, rule },
            other => EngineError::Internal(format!("model error ({}): {other}", other.kind())),
        }
    }
}
