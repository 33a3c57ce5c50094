//! Worker operations: registration, heartbeats, the assignment stream, reports and the
//! rendezvous exchange.
//!
//! Reports are authorized by the job record itself: a worker may report for (job, run) only
//! if it is in that run's gang as stored (`worker_ids`), so a rank of an old run can never
//! write into a newer one, and the check survives a coordinator restart.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::jobs::{accepts_reports, check_step};
use super::{ControlState, Coordinator, StopData, WorkerEvent, now_ms};
use crate::error::{CoordinatorError, CoordinatorResult};
use crate::evaluation::{self, EvaluationState, ReportedEvaluation};
use crate::ids::{JobId, RunId, WorkerId};
use crate::job_state::{JobEvent, JobState};
use crate::membership::{Capabilities, StopKind, StopOrder};
use crate::restart::{FailureKind, RunFailure};
use crate::store::{CheckpointRow, EvaluationRow, JobRecord, JobUpdate, MetricSample};

/// Retired steps one checkpoint report may name (retention deletes a few at a time).
const MAX_RETIRED_STEPS: usize = 1024;

/// Most points one ReportMetrics call may carry.
pub const MAX_POINTS_PER_REPORT: usize = 10_000;
/// Longest rendezvous payload (an NCCL unique id is 128 bytes).
pub const MAX_RENDEZVOUS_PAYLOAD: usize = 4096;
/// Default and longest GetRendezvous wait.
const DEFAULT_RENDEZVOUS_WAIT: Duration = Duration::from_secs(10);
const MAX_RENDEZVOUS_WAIT: Duration = Duration::from_secs(30);

/// The answer to Register.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Registration {
    /// Id to use from now on.
    pub worker_id: WorkerId,
    /// Heartbeat period.
    pub heartbeat_interval: Duration,
    /// Silence after which the worker is dropped.
    pub heartbeat_timeout: Duration,
}

/// The answer to Heartbeat.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeartbeatOutcome {
    /// The worker is unknown and must register again.
    pub reregister: bool,
    /// The run it reported must stop.
    pub stop: Option<StopData>,
}

/// Who reports about which run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunReport {
    /// The reporting worker.
    pub worker_id: WorkerId,
    /// The job.
    pub job_id: JobId,
    /// The run.
    pub run_id: RunId,
}

/// A rank's state, as ReportRunState carries it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RankState {
    /// Training.
    Running,
    /// Finished every step.
    Succeeded,
    /// Failed: what kind of failure and why.
    Failed(RunFailure),
    /// Stopped after a stop order.
    Cancelled,
}

impl Coordinator {
    /// Adds a worker to the pool (or refreshes a reconnecting one) and wakes the scheduler.
    pub async fn register_worker(
        &self,
        requested: Option<WorkerId>,
        capabilities: Capabilities,
    ) -> Registration {
        let mut state = self.state.lock().await;
        let hostname = capabilities.hostname.clone();
        let device = capabilities.device;
        let worker_id = state
            .membership
            .register(requested, capabilities, Instant::now());
        drop(state);
        tracing::info!(worker_id = %worker_id, hostname = %hostname, ?device, "worker registered");
        self.wake_scheduler();
        Registration {
            worker_id,
            heartbeat_interval: self.settings.heartbeat_interval,
            heartbeat_timeout: self.settings.heartbeat_timeout,
        }
    }

    /// Records a heartbeat. `running` is the run the worker says it is in (None when idle).
    pub async fn heartbeat(
        &self,
        worker_id: &WorkerId,
        running: Option<(JobId, RunId)>,
    ) -> CoordinatorResult<HeartbeatOutcome> {
        let mut state = self.state.lock().await;
        let Some(entry) = state.membership.touch(worker_id, Instant::now()) else {
            return Ok(HeartbeatOutcome {
                reregister: true,
                stop: None,
            });
        };
        let assignment = entry.assignment.clone();
        if running.is_none()
            && let Some(run) = &assignment
            && run.stop.is_some()
        {
            // It was told to stop and now says it is idle: it stopped.
            state.release(worker_id, run.job_id, run.run_id);
            self.wake_scheduler();
        }
        if let Some(run) = &assignment
            && run.restored
            && run.stop.is_none()
        {
            if running == Some((run.job_id, run.run_id)) {
                state.membership.confirm(worker_id);
            } else if running.is_none() {
                // Its stored gang still names it, but it trains nothing: it left the run while
                // the coordinator was down (or never got its assignment).
                state.release(worker_id, run.job_id, run.run_id);
                self.wake_scheduler();
                if let Some(job) = self.store.get_job(run.job_id).await?
                    && job.run_id == run.run_id
                {
                    let failure = RunFailure {
                        kind: FailureKind::WorkerLost,
                        reason: format!(
                            "worker {worker_id} (rank {}) left run {} while the coordinator was down",
                            run.rank, run.run_id
                        ),
                    };
                    self.fail_run(&mut state, &job, failure).await?;
                }
            }
        }
        let Some((job_id, run_id)) = running else {
            return Ok(HeartbeatOutcome {
                reregister: false,
                stop: None,
            });
        };
        let stop = match self.store.get_job(job_id).await? {
            None => Some(stale_stop(
                job_id,
                run_id,
                format!("job {job_id} does not exist"),
            )),
            Some(job) if job.run_id != run_id => Some(
                ordered_stop(&state, worker_id, job_id, run_id).unwrap_or_else(|| {
                    stale_stop(
                        job_id,
                        run_id,
                        format!("run {run_id} of job {job_id} is not current"),
                    )
                }),
            ),
            Some(job) => stop_for(&state, worker_id, &job),
        };
        Ok(HeartbeatOutcome {
            reregister: false,
            stop,
        })
    }

    /// Opens (or reopens) a worker's assignment stream; its current assignment and a pending
    /// stop are sent again first.
    pub async fn open_assignments(
        &self,
        worker_id: &WorkerId,
    ) -> CoordinatorResult<mpsc::Receiver<WorkerEvent>> {
        let mut state = self.state.lock().await;
        // Checked under the lock `close_streams` takes, and set before it runs: a stream opened
        // after the close would keep the draining server alive.
        if self.is_stopping() {
            return Err(CoordinatorError::ShuttingDown);
        }
        let Some(entry) = state.membership.get(worker_id) else {
            return Err(CoordinatorError::UnknownWorker(worker_id.clone()));
        };
        let pending_stop = entry.assignment.as_ref().and_then(|run| {
            let order = run.stop.clone()?;
            Some(StopData {
                job_id: run.job_id,
                run_id: run.run_id,
                order,
            })
        });
        let (sender, receiver) = mpsc::channel(16);
        if let Some(assignment) = state.assignments.get(worker_id) {
            let _ = sender.try_send(WorkerEvent::Assign(assignment.clone()));
        }
        if let Some(stop) = pending_stop {
            let _ = sender.try_send(WorkerEvent::Stop(stop));
        }
        state.streams.insert(worker_id.clone(), sender);
        Ok(receiver)
    }

    /// Stores a batch of metric points of a run. Returns how many were stored and a stop
    /// order if the run must end.
    pub async fn report_metrics(
        &self,
        report: RunReport,
        mut samples: Vec<MetricSample>,
    ) -> CoordinatorResult<(usize, Option<StopData>)> {
        if samples.len() > MAX_POINTS_PER_REPORT {
            return Err(CoordinatorError::invalid(
                "points",
                format!("at most {MAX_POINTS_PER_REPORT} per call"),
            ));
        }
        let received_ms = now_ms();
        for (index, sample) in samples.iter_mut().enumerate() {
            if sample.name.is_empty() || sample.name.len() > 128 {
                return Err(CoordinatorError::invalid(
                    format!("points[{index}].name"),
                    "must be 1 to 128 bytes",
                ));
            }
            check_step(&format!("points[{index}].step"), sample.step)?;
            if sample.wall_time_ms == 0 {
                sample.wall_time_ms = received_ms;
            }
        }
        let job = self.current_run(&report).await?;
        let written = self
            .store
            .append_metrics(job.id, job.run_id, &samples, received_ms)
            .await?;
        self.telemetry
            .points_ingested
            .fetch_add(written as u64, Ordering::Relaxed);
        self.publish(job.id);
        let state = self.state.lock().await;
        Ok((written, stop_for(&state, &report.worker_id, &job)))
    }

    /// Records a checkpoint rank 0 wrote and forgets the ones retention deleted after it.
    pub async fn report_checkpoint(
        &self,
        report: RunReport,
        step: u64,
        uri: String,
        metrics: BTreeMap<String, f64>,
        retired_steps: Vec<u64>,
    ) -> CoordinatorResult<CheckpointRow> {
        check_step("step", step)?;
        if uri.is_empty() || uri.len() > 2048 {
            return Err(CoordinatorError::invalid("uri", "must be 1 to 2048 bytes"));
        }
        if retired_steps.len() > MAX_RETIRED_STEPS {
            return Err(CoordinatorError::invalid(
                "retired_steps",
                format!("at most {MAX_RETIRED_STEPS} a report"),
            ));
        }
        if retired_steps.contains(&step) {
            return Err(CoordinatorError::invalid(
                "retired_steps",
                "must not hold the step being reported",
            ));
        }
        for &retired in &retired_steps {
            check_step("retired_steps", retired)?;
        }
        let job = self.current_run(&report).await?;
        let checkpoint = CheckpointRow {
            job_id: job.id,
            run_id: job.run_id,
            step,
            uri,
            metrics,
            created_ms: now_ms(),
        };
        self.store.upsert_checkpoint(&checkpoint).await?;
        tracing::info!(job_id = %job.id, run_id = job.run_id, step, uri = %checkpoint.uri, "checkpoint recorded");
        if !retired_steps.is_empty() {
            self.store
                .delete_checkpoints(job.id, &retired_steps)
                .await?;
            tracing::info!(job_id = %job.id, ?retired_steps, "retired checkpoints forgotten");
        }
        self.publish(job.id);
        Ok(checkpoint)
    }

    /// Records rank 0's report on the evaluation of its run's final checkpoint. A DONE report
    /// also becomes metric points at the checkpoint's step (`eval/success`, per suite ...), so
    /// curves, trial metrics and sweep objectives see the rates like any other metric.
    pub async fn report_evaluation(
        &self,
        report: RunReport,
        reported: ReportedEvaluation,
    ) -> CoordinatorResult<Option<StopData>> {
        check_step("result.checkpoint_step", reported.checkpoint_step)?;
        let job = self.current_run(&report).await?;
        let Some(spec) = &job.spec.evaluation else {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "job {} asks for no evaluation",
                job.id
            )));
        };
        if job.worker_ids.first() != Some(&report.worker_id) {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "worker {} is not rank 0 of run {} of job {}: only rank 0 evaluates",
                report.worker_id, job.run_id, job.id
            )));
        }
        evaluation::check_report(spec, &reported)
            .map_err(|violation| CoordinatorError::InvalidArgument(vec![violation]))?;
        let now = now_ms();
        // A resent RUNNING (or the DONE after it) keeps the time the evaluation started.
        let started_ms = match self.store.get_evaluation(job.id).await? {
            Some(previous) if previous.run_id == job.run_id && previous.started_ms > 0 => {
                previous.started_ms
            }
            _ => now,
        };
        let row = EvaluationRow {
            job_id: job.id,
            run_id: job.run_id,
            state: reported.state,
            message: reported.message,
            checkpoint_step: reported.checkpoint_step,
            checkpoint_uri: reported.checkpoint_uri,
            suites: reported.suites,
            started_ms,
            finished_ms: if reported.state.is_terminal() { now } else { 0 },
        };
        if row.state == EvaluationState::Done {
            let samples: Vec<MetricSample> = evaluation::metric_values(&row.suites)
                .into_iter()
                .map(|(name, value)| MetricSample {
                    name,
                    step: row.checkpoint_step,
                    value,
                    wall_time_ms: now,
                })
                .collect();
            self.store
                .append_metrics(job.id, job.run_id, &samples, now)
                .await?;
        }
        // After the metrics: whoever sees DONE also finds its metric points.
        self.store.upsert_evaluation(&row).await?;
        tracing::info!(job_id = %job.id, run_id = job.run_id, state = %row.state, step = row.checkpoint_step, message = %row.message, "evaluation reported");
        self.publish(job.id);
        let state = self.state.lock().await;
        Ok(stop_for(&state, &report.worker_id, &job))
    }

    /// Applies a rank's state report to the job and frees the worker when its rank is done.
    pub async fn report_run_state(
        &self,
        report: RunReport,
        rank: u32,
        rank_state: RankState,
    ) -> CoordinatorResult<Option<StopData>> {
        let job = self.current_run(&report).await?;
        if job.worker_ids.get(rank as usize) != Some(&report.worker_id) {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "worker {} is not rank {rank} of run {} of job {}",
                report.worker_id, report.run_id, report.job_id
            )));
        }
        let mut state = self.state.lock().await;
        // Re-read under the lock: the job may have moved since the check above.
        let job = self.load_job(job.id).await?;
        let who = format!("rank {rank} (worker {})", report.worker_id);
        match rank_state {
            RankState::Running => {
                if job.state == JobState::Scheduled {
                    self.transition(&job, JobEvent::RunStarted, JobUpdate::default())
                        .await?;
                }
            }
            RankState::Succeeded => {
                state.release(&report.worker_id, job.id, job.run_id);
                state
                    .finished_ranks
                    .insert((job.id, job.run_id, report.worker_id.clone()));
                self.wake_scheduler();
                if rank == 0 && job.state.holds_workers() {
                    if let Some(missing) = self.missing_evaluation(&job).await? {
                        self.fail_run(&mut state, &job, missing).await?;
                        let job = self.load_job(job.id).await?;
                        return Ok(stop_for(&state, &report.worker_id, &job));
                    }
                    let mut current = job.clone();
                    if current.state == JobState::Scheduled {
                        match self
                            .transition(&current, JobEvent::RunStarted, JobUpdate::default())
                            .await?
                        {
                            Some(running) => current = running,
                            None => {
                                return Ok(stop_for(
                                    &state,
                                    &report.worker_id,
                                    &self.load_job(job.id).await?,
                                ));
                            }
                        }
                    }
                    self.transition(&current, JobEvent::RunSucceeded, JobUpdate::default())
                        .await?;
                }
            }
            RankState::Failed(failure) => {
                state.release(&report.worker_id, job.id, job.run_id);
                self.wake_scheduler();
                let failure = RunFailure {
                    kind: failure.kind,
                    reason: format!("{who} failed ({}): {}", failure.kind, failure.reason),
                };
                self.fail_run(&mut state, &job, failure).await?;
            }
            RankState::Cancelled => {
                let was_told = stop_for(&state, &report.worker_id, &job).is_some();
                state.release(&report.worker_id, job.id, job.run_id);
                self.wake_scheduler();
                if !was_told {
                    let failure = RunFailure {
                        kind: FailureKind::UnexpectedStop,
                        reason: format!("{who} stopped without a stop order"),
                    };
                    self.fail_run(&mut state, &job, failure).await?;
                }
            }
        }
        let job = self.load_job(job.id).await?;
        Ok(stop_for(&state, &report.worker_id, &job))
    }

    /// Why rank 0 of `job`'s current run may not succeed yet: the job asks for an evaluation
    /// and the run has not reported it DONE (a worker that predates evaluations, or one that
    /// lost its report). The job then fails as an evaluation failure, never restarted.
    async fn missing_evaluation(&self, job: &JobRecord) -> CoordinatorResult<Option<RunFailure>> {
        if job.spec.evaluation.is_none() {
            return Ok(None);
        }
        let done = self
            .store
            .get_evaluation(job.id)
            .await?
            .is_some_and(|row| row.run_id == job.run_id && row.state == EvaluationState::Done);
        Ok((!done).then(|| RunFailure {
            kind: FailureKind::Evaluation,
            reason: format!(
                "rank 0 of run {} finished without reporting the evaluation its spec asks for",
                job.run_id
            ),
        }))
    }

    /// Publishes a rank's rendezvous payload for a run.
    pub async fn publish_rendezvous(
        &self,
        report: RunReport,
        rank: u32,
        payload: Vec<u8>,
    ) -> CoordinatorResult<()> {
        if payload.len() > MAX_RENDEZVOUS_PAYLOAD {
            return Err(CoordinatorError::invalid(
                "payload",
                format!("must be at most {MAX_RENDEZVOUS_PAYLOAD} bytes"),
            ));
        }
        let job = self.current_run(&report).await?;
        if job.worker_ids.get(rank as usize) != Some(&report.worker_id) {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "worker {} is not rank {rank} of run {} of job {}",
                report.worker_id, job.run_id, job.id
            )));
        }
        self.rendezvous.publish((job.id, job.run_id, rank), payload);
        Ok(())
    }

    /// Waits (bounded) for a rank's rendezvous payload.
    pub async fn get_rendezvous(
        &self,
        report: RunReport,
        rank: u32,
        wait_ms: u32,
    ) -> CoordinatorResult<Option<Vec<u8>>> {
        let job = self.current_run(&report).await?;
        if rank >= job.world_size() {
            return Err(CoordinatorError::invalid(
                "rank",
                format!("must be < world_size ({})", job.world_size()),
            ));
        }
        let wait = match wait_ms {
            0 => DEFAULT_RENDEZVOUS_WAIT,
            millis => Duration::from_millis(u64::from(millis)).min(MAX_RENDEZVOUS_WAIT),
        };
        Ok(self
            .rendezvous
            .wait_for((job.id, job.run_id, rank), wait)
            .await)
    }

    /// The job, if `report.run_id` is its current run and the worker is in that run's gang.
    async fn current_run(&self, report: &RunReport) -> CoordinatorResult<JobRecord> {
        let job = self.load_job(report.job_id).await?;
        if job.run_id != report.run_id || !accepts_reports(job.state) {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "run {} of job {} is not current (current run is {}, job is {})",
                report.run_id, job.id, job.run_id, job.state
            )));
        }
        if !job.worker_ids.contains(&report.worker_id) {
            return Err(CoordinatorError::FailedPrecondition(format!(
                "worker {} is not in run {} of job {}",
                report.worker_id, job.run_id, job.id
            )));
        }
        Ok(job)
    }
}

/// The stop order pending for `worker_id` in run `run_id` of `job_id`, with its real reason.
fn ordered_stop(
    state: &ControlState,
    worker_id: &WorkerId,
    job_id: JobId,
    run_id: RunId,
) -> Option<StopData> {
    let run = state.membership.get(worker_id)?.assignment.as_ref()?;
    if run.job_id != job_id || run.run_id != run_id {
        return None;
    }
    Some(StopData {
        job_id,
        run_id,
        order: run.stop.clone()?,
    })
}

/// The stop order for `worker_id` in `job`'s current run: its pending order, or one derived
/// from a terminal job (which also covers workers the coordinator no longer tracks).
fn stop_for(state: &ControlState, worker_id: &WorkerId, job: &JobRecord) -> Option<StopData> {
    if let Some(stop) = ordered_stop(state, worker_id, job.id, job.run_id) {
        return Some(stop);
    }
    let kind = match job.state {
        JobState::Cancelled => StopKind::Cancelled,
        JobState::Failed => StopKind::GangFailed,
        _ => return None,
    };
    let order = StopOrder {
        kind,
        message: job.failure_reason.clone(),
    };
    Some(StopData {
        job_id: job.id,
        run_id: job.run_id,
        order,
    })
}

fn stale_stop(job_id: JobId, run_id: RunId, message: String) -> StopData {
    StopData {
        job_id,
        run_id,
        order: StopOrder {
            kind: StopKind::GangFailed,
            message,
        },
    }
}
