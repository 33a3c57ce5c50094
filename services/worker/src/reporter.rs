//! Reports about one run, delivered through coordinator restarts.
//!
//! Training never waits for the coordinator: metric points and checkpoint records queue in an
//! outbox and go out in order whenever the coordinator answers. A call it cannot answer now
//! (unavailable, restarting) stays queued; a call it refuses (the run is no longer current, a
//! bad field) is dropped, because sending it again would be refused again. Every report is
//! idempotent on the coordinator (a resent point replaces the stored one, a checkpoint is
//! keyed by its step), so a call that timed out after it was stored cannot duplicate
//! anything. At the end of a run the outbox and the final state are retried for up to
//! [`FINAL_DELIVERY`], so a coordinator that restarts meanwhile still learns all of it.

use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use sgwam_proto::v1::{
    Assignment, EvaluationResult, FailureKind, MetricPoint, ReportCheckpointRequest,
    ReportEvaluationRequest, ReportMetricsRequest, ReportRunStateRequest, RunState, StopRun,
};
use sgwam_trainer::train::StepMetrics;
use tonic::{Code, Status};

use crate::agent::Client;
use crate::run::RunControl;

/// How long the end of a run keeps trying to deliver its reports.
pub const FINAL_DELIVERY: Duration = Duration::from_secs(300);
/// Most points in one ReportMetrics call (the coordinator takes up to 10,000).
const POINTS_PER_CALL: usize = 5_000;
/// First and longest pause between delivery attempts.
const FIRST_RETRY: Duration = Duration::from_millis(200);
const LONGEST_RETRY: Duration = Duration::from_secs(3);

/// Whether a failed call may succeed if sent again later.
pub fn retryable(status: &Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable
            | Code::Unknown
            | Code::DeadlineExceeded
            | Code::Cancelled
            | Code::Aborted
            | Code::Internal
            | Code::ResourceExhausted
    )
}

/// What is waiting to be delivered.
#[derive(Debug, Default)]
struct Outbox {
    points: Vec<MetricPoint>,
    checkpoints: VecDeque<ReportCheckpointRequest>,
}

/// Sends the reports of one run.
pub struct Reporter {
    client: Client,
    worker_id: String,
    assignment: Assignment,
    control: Arc<RunControl>,
    outbox: Mutex<Outbox>,
}

impl Reporter {
    /// A reporter for `assignment`; stop orders in the answers are passed to `control`.
    pub fn new(
        client: Client,
        worker_id: String,
        assignment: Assignment,
        control: Arc<RunControl>,
    ) -> Reporter {
        Reporter {
            client,
            worker_id,
            assignment,
            control,
            outbox: Mutex::default(),
        }
    }

    /// Queues metric points.
    pub fn queue_metrics(&self, points: Vec<MetricPoint>) {
        self.lock().points.extend(points);
    }

    /// Queues the record of a checkpoint rank 0 wrote (at `uri`: `file://…` or an
    /// object-store URL), with the steps retention deleted.
    pub fn queue_checkpoint(
        &self,
        step: u64,
        uri: &str,
        metrics: &StepMetrics,
        retired_steps: Vec<u64>,
    ) {
        let request = ReportCheckpointRequest {
            worker_id: self.worker_id.clone(),
            job_id: self.assignment.job_id.clone(),
            run_id: self.assignment.run_id,
            step,
            uri: uri.to_string(),
            metrics: metrics.scalars().into_iter().collect(),
            retired_steps,
        };
        self.lock().checkpoints.push_back(request);
    }

    /// Tries once to deliver everything queued, points first (they precede the checkpoints
    /// they lead up to). Returns whether the outbox is empty.
    pub async fn flush_once(&self) -> bool {
        loop {
            let batch: Vec<MetricPoint> = {
                let outbox = self.lock();
                outbox
                    .points
                    .iter()
                    .take(POINTS_PER_CALL)
                    .cloned()
                    .collect()
            };
            if batch.is_empty() {
                break;
            }
            let sent = batch.len();
            match self.send_points(batch).await {
                Ok(()) => {
                    self.lock().points.drain(..sent);
                }
                Err(status) if retryable(&status) => {
                    tracing::warn!(%status, queued = self.lock().points.len(), "reporting metrics failed; they stay queued");
                    return false;
                }
                Err(status) => {
                    tracing::warn!(%status, "the coordinator refused metrics; dropping them");
                    self.lock().points.drain(..sent);
                }
            }
        }
        loop {
            let Some(request) = self.lock().checkpoints.front().cloned() else {
                return true;
            };
            let step = request.step;
            match self.client.clone().report_checkpoint(request).await {
                Ok(_) => {
                    self.lock().checkpoints.pop_front();
                }
                Err(status) if retryable(&status) => {
                    tracing::warn!(%status, step, "reporting a checkpoint failed; it stays queued");
                    return false;
                }
                Err(status) => {
                    tracing::warn!(%status, step, "the coordinator refused a checkpoint record");
                    self.lock().checkpoints.pop_front();
                }
            }
        }
    }

    /// Delivers everything queued, retrying for up to [`FINAL_DELIVERY`].
    pub async fn flush_all(&self) {
        let deadline = Instant::now() + FINAL_DELIVERY;
        let mut pause = FIRST_RETRY;
        while !self.flush_once().await {
            if Instant::now() + pause > deadline {
                tracing::error!("the coordinator stayed unreachable: queued reports are lost");
                return;
            }
            tokio::time::sleep(pause).await;
            pause = (pause * 2).min(LONGEST_RETRY);
        }
    }

    /// Reports the rank's state, retrying for up to [`FINAL_DELIVERY`].
    pub async fn state(&self, state: RunState, reason: &str, kind: FailureKind) {
        let request = ReportRunStateRequest {
            worker_id: self.worker_id.clone(),
            job_id: self.assignment.job_id.clone(),
            run_id: self.assignment.run_id,
            rank: self.assignment.rank,
            state: state as i32,
            reason: reason.chars().take(4000).collect(),
            failure_kind: kind as i32,
        };
        let deadline = Instant::now() + FINAL_DELIVERY;
        let mut pause = FIRST_RETRY;
        loop {
            match self.client.clone().report_run_state(request.clone()).await {
                Ok(response) => {
                    self.obey(response.into_inner().stop);
                    return;
                }
                Err(status) if retryable(&status) && Instant::now() + pause < deadline => {
                    tracing::warn!(%status, ?state, "reporting the run state failed; retrying");
                    tokio::time::sleep(pause).await;
                    pause = (pause * 2).min(LONGEST_RETRY);
                }
                Err(status) => {
                    tracing::warn!(%status, ?state, "reporting the run state failed");
                    return;
                }
            }
        }
    }

    /// Reports the evaluation of the run's final checkpoint, retrying for up to
    /// [`FINAL_DELIVERY`]. An error says why the coordinator does not have it: the run must
    /// not then report SUCCEEDED as if it had.
    pub async fn evaluation(&self, result: EvaluationResult) -> Result<(), String> {
        let request = ReportEvaluationRequest {
            worker_id: self.worker_id.clone(),
            job_id: self.assignment.job_id.clone(),
            run_id: self.assignment.run_id,
            result: Some(result),
        };
        let deadline = Instant::now() + FINAL_DELIVERY;
        let mut pause = FIRST_RETRY;
        loop {
            match self.client.clone().report_evaluation(request.clone()).await {
                Ok(response) => {
                    self.obey(response.into_inner().stop);
                    return Ok(());
                }
                Err(status) if retryable(&status) && Instant::now() + pause < deadline => {
                    tracing::warn!(%status, "reporting the evaluation failed; retrying");
                    tokio::time::sleep(pause).await;
                    pause = (pause * 2).min(LONGEST_RETRY);
                }
                Err(status) => {
                    tracing::warn!(%status, "reporting the evaluation failed");
                    return Err(format!(
                        "the coordinator did not take the evaluation report: {}",
                        status.message()
                    ));
                }
            }
        }
    }

    async fn send_points(&self, points: Vec<MetricPoint>) -> Result<(), Status> {
        let request = ReportMetricsRequest {
            worker_id: self.worker_id.clone(),
            job_id: self.assignment.job_id.clone(),
            run_id: self.assignment.run_id,
            points,
        };
        let response = self.client.clone().report_metrics(request).await?;
        self.obey(response.into_inner().stop);
        Ok(())
    }

    /// A stop order for this run in an answer stops training at the next step.
    fn obey(&self, stop: Option<StopRun>) {
        if let Some(stop) = stop
            && self.control.matches(&stop.job_id, stop.run_id)
        {
            tracing::info!(reason = %stop.message, "stop requested");
            self.control.stop.store(true, Ordering::SeqCst);
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Outbox> {
        self.outbox
            .lock()
            .expect("the outbox lock is never poisoned")
    }
}
