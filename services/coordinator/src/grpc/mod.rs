//! gRPC adapters: proto <-> domain translation and delegation to [`crate::control`], nothing
//! else. Errors become statuses in [`status_of`] only.

mod auth;
mod convert;
mod jobs;
mod rpc_metrics;
mod sweeps;
mod workers;

use tonic::Status;

pub use auth::BearerAuth;
pub use jobs::JobApi;
pub use rpc_metrics::RpcMetricsLayer;
pub use sweeps::SweepApi;
pub use workers::WorkerApi;

use crate::error::CoordinatorError;
use crate::ids::{JobId, WorkerId};

/// Longest status message: gRPC sends it (percent-encoded) in a header, and a peer refuses
/// an oversized header list with a protocol error instead of showing the message.
const MAX_STATUS_MESSAGE: usize = 2048;

/// The status a client sees for an error.
pub fn status_of(error: CoordinatorError) -> Status {
    match &error {
        CoordinatorError::InvalidArgument(_) => {
            Status::invalid_argument(bounded(error.to_string()))
        }
        CoordinatorError::JobNotFound(_) => Status::not_found(error.to_string()),
        CoordinatorError::UnknownWorker(_) | CoordinatorError::FailedPrecondition(_) => {
            Status::failed_precondition(error.to_string())
        }
        CoordinatorError::ShuttingDown => Status::unavailable(error.to_string()),
        CoordinatorError::Store(store_error) => {
            tracing::error!(error = %store_error, "job store error");
            Status::unavailable("job store unavailable, try again")
        }
    }
}

/// Cuts a message to [`MAX_STATUS_MESSAGE`] bytes on a character boundary.
fn bounded(mut message: String) -> String {
    if message.len() > MAX_STATUS_MESSAGE {
        let mut end = MAX_STATUS_MESSAGE;
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        message.truncate(end);
        message.push('…');
    }
    message
}

/// Parses a job id field, naming the field when it is wrong.
fn parse_job_id(field: &str, text: &str) -> Result<JobId, Status> {
    JobId::parse(text).ok_or_else(|| {
        Status::invalid_argument(format!(
            "{field}: `{}` is not a job id",
            crate::validate::shown(text)
        ))
    })
}

/// Parses a worker id field (non-empty, bounded).
fn parse_worker_id(text: &str) -> Result<WorkerId, Status> {
    if text.is_empty() || text.len() > 128 {
        return Err(Status::invalid_argument(
            "worker_id: must be 1 to 128 bytes (from Register)",
        ));
    }
    Ok(WorkerId(text.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_messages_are_bounded_on_a_character_boundary() {
        let violations = (0..500)
            .map(|index| crate::validate::FieldViolation {
                field: format!("spec.overrides[{index}]"),
                message: "ü is not a known path".into(),
            })
            .collect();
        let status = status_of(CoordinatorError::InvalidArgument(violations));
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().len() <= MAX_STATUS_MESSAGE + '…'.len_utf8());
        assert!(status.message().starts_with("spec.overrides[0]: "));
        let refused = parse_job_id("job_id", &"9".repeat(5000)).unwrap_err();
        assert!(refused.message().len() < 200, "{}", refused.message());
    }
}
