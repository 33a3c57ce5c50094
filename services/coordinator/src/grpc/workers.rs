//! WorkerService handlers.

use std::pin::Pin;
use std::sync::Arc;

use sgwam_proto::v1::watch_assignments_response::Event;
use sgwam_proto::v1::worker_service_server::WorkerService;
use sgwam_proto::v1::{
    DeviceKind, GetRendezvousRequest, GetRendezvousResponse, HeartbeatRequest, HeartbeatResponse,
    PublishRendezvousRequest, PublishRendezvousResponse, RegisterRequest, RegisterResponse,
    ReportCheckpointRequest, ReportCheckpointResponse, ReportEvaluationRequest,
    ReportEvaluationResponse, ReportMetricsRequest, ReportMetricsResponse, ReportRunStateRequest,
    ReportRunStateResponse, RunState, WatchAssignmentsRequest, WatchAssignmentsResponse,
};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use super::{convert, parse_job_id, parse_worker_id, status_of};
use crate::control::{Coordinator, RankState, RunReport, WorkerEvent};
use crate::evaluation::{EvaluationState, Rate, ReportedEvaluation, SuiteRates};
use crate::membership::Capabilities;
use crate::restart::{FailureKind, RunFailure};
use crate::scheduler::Device;
use crate::store::MetricSample;

/// The WorkerService implementation.
#[derive(Debug, Clone)]
pub struct WorkerApi {
    coordinator: Arc<Coordinator>,
}

impl WorkerApi {
    /// Handlers over `coordinator`.
    pub fn new(coordinator: Arc<Coordinator>) -> WorkerApi {
        WorkerApi { coordinator }
    }
}

type AssignmentStream =
    Pin<Box<dyn Stream<Item = Result<WatchAssignmentsResponse, Status>> + Send>>;

fn run_report(worker_id: &str, job_id: &str, run_id: u32) -> Result<RunReport, Status> {
    Ok(RunReport {
        worker_id: parse_worker_id(worker_id)?,
        job_id: parse_job_id("job_id", job_id)?,
        run_id,
    })
}

#[tonic::async_trait]
impl WorkerService for WorkerApi {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterResponse>, Status> {
        let request = request.into_inner();
        let requested = if request.worker_id.is_empty() {
            None
        } else {
            Some(parse_worker_id(&request.worker_id)?)
        };
        let capabilities = request
            .capabilities
            .ok_or_else(|| Status::invalid_argument("capabilities: is required"))?;
        let device = match DeviceKind::try_from(capabilities.device_kind) {
            Ok(DeviceKind::Cpu) => Device::Cpu,
            Ok(DeviceKind::Cuda) => Device::Cuda,
            _ => {
                return Err(Status::invalid_argument(
                    "capabilities.device_kind: must be cpu or cuda",
                ));
            }
        };
        if capabilities.hostname.len() > 256 {
            return Err(Status::invalid_argument(
                "capabilities.hostname: must be at most 256 bytes",
            ));
        }
        let capabilities = Capabilities {
            device,
            device_count: capabilities.device_count.max(1),
            memory_bytes: capabilities.memory_bytes,
            hostname: capabilities.hostname,
        };
        let registration = self
            .coordinator
            .register_worker(requested, capabilities)
            .await;
        Ok(Response::new(RegisterResponse {
            worker_id: registration.worker_id.0,
            heartbeat_interval_ms: registration.heartbeat_interval.as_millis() as u64,
            heartbeat_timeout_ms: registration.heartbeat_timeout.as_millis() as u64,
        }))
    }

    async fn heartbeat(
        &self,
        request: Request<HeartbeatRequest>,
    ) -> Result<Response<HeartbeatResponse>, Status> {
        let request = request.into_inner();
        let worker_id = parse_worker_id(&request.worker_id)?;
        let running = if request.job_id.is_empty() {
            None
        } else {
            Some((parse_job_id("job_id", &request.job_id)?, request.run_id))
        };
        let outcome = self
            .coordinator
            .heartbeat(&worker_id, running)
            .await
            .map_err(status_of)?;
        Ok(Response::new(HeartbeatResponse {
            reregister: outcome.reregister,
            stop: outcome.stop.map(convert::stop),
        }))
    }

    type WatchAssignmentsStream = AssignmentStream;

    async fn watch_assignments(
        &self,
        request: Request<WatchAssignmentsRequest>,
    ) -> Result<Response<AssignmentStream>, Status> {
        let worker_id = parse_worker_id(&request.into_inner().worker_id)?;
        let receiver = self
            .coordinator
            .open_assignments(&worker_id)
            .await
            .map_err(status_of)?;
        let stream = ReceiverStream::new(receiver).map(|event| {
            let event = match event {
                WorkerEvent::Assign(assignment) => {
                    Event::Assignment(convert::assignment(assignment))
                }
                WorkerEvent::Stop(stop) => Event::Stop(convert::stop(stop)),
            };
            Ok(WatchAssignmentsResponse { event: Some(event) })
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn report_metrics(
        &self,
        request: Request<ReportMetricsRequest>,
    ) -> Result<Response<ReportMetricsResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        let samples = request
            .points
            .into_iter()
            .map(|point| MetricSample {
                name: point.name,
                step: point.step,
                value: point.value,
                wall_time_ms: point.wall_time_unix_ms,
            })
            .collect();
        let (accepted, stop) = self
            .coordinator
            .report_metrics(report, samples)
            .await
            .map_err(status_of)?;
        Ok(Response::new(ReportMetricsResponse {
            accepted: accepted as u32,
            stop: stop.map(convert::stop),
        }))
    }

    async fn report_checkpoint(
        &self,
        request: Request<ReportCheckpointRequest>,
    ) -> Result<Response<ReportCheckpointResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        let metrics = request.metrics.into_iter().collect();
        let row = self
            .coordinator
            .report_checkpoint(
                report,
                request.step,
                request.uri,
                metrics,
                request.retired_steps,
            )
            .await
            .map_err(status_of)?;
        Ok(Response::new(ReportCheckpointResponse {
            checkpoint: Some(convert::checkpoint(row)),
        }))
    }

    async fn report_evaluation(
        &self,
        request: Request<ReportEvaluationRequest>,
    ) -> Result<Response<ReportEvaluationResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        let result = request
            .result
            .ok_or_else(|| Status::invalid_argument("result: is required"))?;
        let reported = reported_evaluation(result)?;
        let stop = self
            .coordinator
            .report_evaluation(report, reported)
            .await
            .map_err(status_of)?;
        Ok(Response::new(ReportEvaluationResponse {
            stop: stop.map(convert::stop),
        }))
    }

    async fn report_run_state(
        &self,
        request: Request<ReportRunStateRequest>,
    ) -> Result<Response<ReportRunStateResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        let rank_state = match RunState::try_from(request.state) {
            Ok(RunState::Running) => RankState::Running,
            Ok(RunState::Succeeded) => RankState::Succeeded,
            Ok(RunState::Failed) if request.reason.trim().is_empty() => {
                return Err(Status::invalid_argument(
                    "reason: is required when state is FAILED",
                ));
            }
            Ok(RunState::Failed) => RankState::Failed(RunFailure {
                kind: failure_kind(request.failure_kind)?,
                reason: truncate(&request.reason, 4096),
            }),
            Ok(RunState::Cancelled) => RankState::Cancelled,
            _ => {
                return Err(Status::invalid_argument(
                    "state: must be RUNNING, SUCCEEDED, FAILED or CANCELLED",
                ));
            }
        };
        let stop = self
            .coordinator
            .report_run_state(report, request.rank, rank_state)
            .await
            .map_err(status_of)?;
        Ok(Response::new(ReportRunStateResponse {
            stop: stop.map(convert::stop),
        }))
    }

    async fn publish_rendezvous(
        &self,
        request: Request<PublishRendezvousRequest>,
    ) -> Result<Response<PublishRendezvousResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        self.coordinator
            .publish_rendezvous(report, request.rank, request.payload)
            .await
            .map_err(status_of)?;
        Ok(Response::new(PublishRendezvousResponse {}))
    }

    async fn get_rendezvous(
        &self,
        request: Request<GetRendezvousRequest>,
    ) -> Result<Response<GetRendezvousResponse>, Status> {
        let request = request.into_inner();
        let report = run_report(&request.worker_id, &request.job_id, request.run_id)?;
        let payload = self
            .coordinator
            .get_rendezvous(report, request.rank, request.wait_ms)
            .await
            .map_err(status_of)?;
        Ok(Response::new(GetRendezvousResponse {
            ready: payload.is_some(),
            payload: payload.unwrap_or_default(),
        }))
    }
}

/// The domain kind of a wire failure kind (unset means a training failure).
fn failure_kind(value: i32) -> Result<FailureKind, Status> {
    use sgwam_proto::v1::FailureKind as Wire;
    match Wire::try_from(value) {
        Ok(Wire::Unspecified | Wire::Training) => Ok(FailureKind::Training),
        Ok(Wire::PeerLost) => Ok(FailureKind::PeerLost),
        Ok(Wire::Storage) => Ok(FailureKind::Storage),
        Ok(Wire::CheckpointUnreadable) => Ok(FailureKind::CheckpointUnreadable),
        Ok(Wire::NonFinite) => Ok(FailureKind::NonFinite),
        Ok(Wire::Evaluation) => Ok(FailureKind::Evaluation),
        Err(_) => Err(Status::invalid_argument(format!(
            "failure_kind: unknown failure kind {value}"
        ))),
    }
}

/// The domain form of a wire evaluation report; the coordinator checks it against the spec.
fn reported_evaluation(
    result: sgwam_proto::v1::EvaluationResult,
) -> Result<ReportedEvaluation, Status> {
    use sgwam_proto::v1::EvaluationState as Wire;
    let state = match Wire::try_from(result.state) {
        Ok(Wire::Running) => EvaluationState::Running,
        Ok(Wire::Done) => EvaluationState::Done,
        Ok(Wire::Failed) => EvaluationState::Failed,
        _ => {
            return Err(Status::invalid_argument(
                "result.state: must be RUNNING, DONE or FAILED",
            ));
        }
    };
    let mut suites = Vec::with_capacity(result.suites.len());
    for (index, suite) in result.suites.into_iter().enumerate() {
        let rate = |rate: Option<sgwam_proto::v1::EvaluationRate>, name: &str| {
            let rate = rate.ok_or_else(|| {
                Status::invalid_argument(format!("result.suites[{index}].{name}: is required"))
            })?;
            Ok::<_, Status>(Rate {
                successes: rate.successes,
                episodes: rate.episodes,
                rate: rate.rate,
                low: rate.low,
                high: rate.high,
            })
        };
        suites.push(SuiteRates {
            success: rate(suite.success, "success")?,
            grasp: rate(suite.grasp, "grasp")?,
            suite: suite.suite,
        });
    }
    Ok(ReportedEvaluation {
        state,
        message: truncate(&result.message, 4096),
        checkpoint_step: result.checkpoint_step,
        checkpoint_uri: result.checkpoint_uri,
        suites,
    })
}

/// Cuts a reason to `max_bytes` on a character boundary.
fn truncate(text: &str, max_bytes: usize) -> String {
    if text.len() <= max_bytes {
        return text.to_string();
    }
    let mut end = max_bytes;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text[..end].to_string()
}
