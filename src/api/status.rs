//! The one mapping from [`EngineError`] to a gRPC [`Status`] (`docs/API.md#status-codes`).
//!
//! Invariant: the match is exhaustive, so a new engine error cannot reach a client
//! unmapped; only `Internal` is logged here as an error (it is a bug or a model failure,
//! never bad input).

use tonic::Status;

use crate::engine::error::EngineError;

impl From<EngineError> for Status {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::InvalidInput { field, rule } => {
                Status::invalid_argument(format!("{field}: {rule}"))
            }
            EngineError::NotFound(m) => Status::not_found(m),
            EngineError::ResourceExhausted(m) => Status::resource_exhausted(m),
            EngineError::FailedPrecondition(m) => Status::failed_precondition(m),
            EngineError::DeadlineExceeded(m) => Status::deadline_exceeded(m),
            EngineError::Unavailable(m) => Status::unavailable(m),
            EngineError::Internal(m) => {
                tracing::error!("internal error: {m}");
                Status::internal(m)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use tonic::Code;

    use super::*;

    #[test]
    fn every_error_maps_to_its_code() {
        let cases = [
            (
                EngineError::invalid("observation.state", "must have 8 values"),
                Code::InvalidArgument,
            ),
            (EngineError::NotFound("x".into()), Code::NotFound),
            (
                EngineError::ResourceExhausted("x".into()),
                Code::ResourceExhausted,
            ),
            (
                EngineError::FailedPrecondition("x".into()),
                Code::FailedPrecondition,
            ),
            (
                EngineError::DeadlineExceeded("x".into()),
                Code::DeadlineExceeded,
            ),
            (EngineError::Unavailable("x".into()), Code::Unavailable),
            (EngineError::Internal("x".into()), Code::Internal),
        ];
        for (e, code) in cases {
            assert_eq!(Status::from(e).code(), code);
        }
        let s = Status::from(EngineError::invalid(
            "observation.state",
            "must have 8 values",
        ));
        assert_eq!(s.message(), "observation.state: must have 8 values");
    }
}
