//! The coordinator's error type. Handlers map it to a gRPC status in one place
//! (`grpc::status_of`), so the codes users see are decided here, not per handler.

use crate::ids::{JobId, WorkerId};
use crate::store::StoreError;
use crate::validate::FieldViolation;

/// What an operation of the coordinator can fail with.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    /// A request field is wrong; the message names the field (`spec.name: must not be empty`).
    #[error("{}", join_violations(.0))]
    InvalidArgument(Vec<FieldViolation>),
    /// No job with that id.
    #[error("job {0} not found")]
    JobNotFound(JobId),
    /// The worker is not (or no longer) registered.
    #[error("worker {0} is not registered, register again")]
    UnknownWorker(WorkerId),
    /// The request is valid but does not apply to the current state (a stale run, a worker
    /// reporting for a run it is not in).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The coordinator is shutting down; the caller retries against its successor.
    #[error("the coordinator is shutting down, try again")]
    ShuttingDown,
    /// The job store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl CoordinatorError {
    /// One bad field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> CoordinatorError {
        CoordinatorError::InvalidArgument(vec![FieldViolation {
            field: field.into(),
            message: message.into(),
        }])
    }
}

fn join_violations(violations: &[FieldViolation]) -> String {
    let parts: Vec<String> = violations.iter().map(ToString::to_string).collect();
    parts.join("; ")
}

/// Result of coordinator operations.
pub type CoordinatorResult<T> = Result<T, CoordinatorError>;
