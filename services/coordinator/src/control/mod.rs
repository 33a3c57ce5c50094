//! The coordinator's control plane: the operations the gRPC handlers delegate to.
//!
//! It owns the store handle, the in-memory worker membership, the open assignment streams and
//! the rendezvous table. Decisions come from the pure modules ([`crate::job_state`],
//! [`crate::scheduler`], [`crate::membership`], [`crate::validate`]); this module sequences
//! them with IO. Every decision that involves workers runs under one async lock, and every job
//! state change is a compare-and-set in the store, so concurrent reports, cancels and
//! scheduling passes cannot interleave into an impossible state.

mod jobs;
mod loops;
mod recovery;
mod rendezvous;
mod sweep_support;
mod workers;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{Mutex, Notify, broadcast, mpsc, watch};

use crate::error::{CoordinatorError, CoordinatorResult};
use crate::evaluation::EvaluationState;
use crate::ids::{JobId, RunId, WorkerId};
use crate::job_state::{JobEvent, next_state};
use crate::membership::{Membership, StopKind, StopOrder};
use crate::restart::{self, FailureKind, RestartDecision, RestartPolicy, RunFailure};
use crate::scheduler::Device;
use crate::store::{EvaluationRow, JobRecord, JobStore, JobUpdate, RunFailureRow, SeriesSummary};
use crate::telemetry::{Gauges, Telemetry};
pub use jobs::{MetricsQuery, SeriesView};
pub use loops::spawn_background_tasks;
pub use recovery::Recovery;
use rendezvous::Rendezvous;
pub use workers::{HeartbeatOutcome, RankState, Registration, RunReport};

/// Runtime settings of the control plane.
#[derive(Debug, Clone)]
pub struct ControlSettings {
    /// Period workers are told to heartbeat at.
    pub heartbeat_interval: Duration,
    /// Silence after which a worker is dropped.
    pub heartbeat_timeout: Duration,
    /// Scheduler period when nothing wakes it earlier.
    pub schedule_interval: Duration,
    /// Default output root (`<root>/job-<id>`).
    pub output_root: String,
    /// How failed runs restart.
    pub restart: RestartPolicy,
}

/// Everything a rank needs for its part of a run (the wire `Assignment`).
#[derive(Debug, Clone, PartialEq)]
pub struct AssignmentData {
    /// The job.
    pub job_id: JobId,
    /// The run.
    pub run_id: RunId,
    /// This rank.
    pub rank: u32,
    /// Number of ranks.
    pub world_size: u32,
    /// Device kind.
    pub device: Device,
    /// Resolved trainer config (JSON object).
    pub config_json: String,
    /// Dataset location ("" = embedded demo set).
    pub dataset_url: String,
    /// Teacher cache location ("" = none).
    pub teacher_cache_url: String,
    /// Output location (resolved).
    pub output_url: String,
    /// Checkpoint period in steps (0 = only at the end).
    pub checkpoint_every: u64,
    /// Checkpoint to resume from ("" = fresh).
    pub resume_checkpoint_uri: String,
    /// Its step (0 = fresh).
    pub resume_step: u64,
    /// Job name, for logs.
    pub job_name: String,
    /// The evaluation rank 0 runs after the last step, if the spec asks for one (boxed: it is
    /// rare and would double every stream event's size).
    pub evaluation: Option<Box<sgwam_proto::v1::EvaluationSpec>>,
}

/// An order to stop one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StopData {
    /// The job.
    pub job_id: JobId,
    /// The run.
    pub run_id: RunId,
    /// Why and details.
    pub order: StopOrder,
}

/// What the assignment stream carries.
#[derive(Debug, Clone, PartialEq)]
pub enum WorkerEvent {
    /// Join a run.
    Assign(AssignmentData),
    /// Stop a run.
    Stop(StopData),
}

/// A job with its progress, as the API shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobView {
    /// The stored job.
    pub record: JobRecord,
    /// Latest progress.
    pub progress: Progress,
    /// The evaluation its spec asks for (PENDING until rank 0 reports); `None` when the spec
    /// asks for none.
    pub evaluation: Option<EvaluationRow>,
}

/// Latest progress of a job, from its metric series.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Progress {
    /// Highest step reported by the latest run.
    pub step: u64,
    /// `training.total_steps`, or 0.
    pub total_steps: u64,
    /// Latest value per metric.
    pub latest_metrics: BTreeMap<String, f64>,
    /// When a point was last stored (ms since the epoch).
    pub updated_ms: i64,
}

/// State guarded by the control lock.
#[derive(Debug)]
struct ControlState {
    membership: Membership,
    streams: HashMap<WorkerId, mpsc::Sender<WorkerEvent>>,
    assignments: HashMap<WorkerId, AssignmentData>,
    /// Peer-lost reports waiting for their root cause, by run.
    pending_failures: HashMap<(JobId, RunId), PendingFailure>,
    /// Ranks that finished their part of a still-running run: their worker may leave (or be
    /// lost) without failing the run.
    finished_ranks: HashSet<(JobId, RunId, WorkerId)>,
}

/// A run failure whose decision waits (see [`RestartPolicy::peer_failure_grace_ms`]).
#[derive(Debug, Clone)]
struct PendingFailure {
    failure: RunFailure,
    since: Instant,
}

impl ControlState {
    /// Pushes an event to a worker's open stream; a full or closed stream is dropped (the
    /// worker still learns stops from heartbeat answers and gets its assignment again when it
    /// reopens the stream).
    fn send(&mut self, worker_id: &WorkerId, event: WorkerEvent) {
        let Some(sender) = self.streams.get(worker_id) else {
            return;
        };
        if sender.try_send(event).is_err() {
            tracing::debug!(worker_id = %worker_id, "assignment stream closed or full");
            self.streams.remove(worker_id);
        }
    }

    /// Frees a worker from a run and forgets its assignment.
    fn release(&mut self, worker_id: &WorkerId, job_id: JobId, run_id: RunId) -> bool {
        let released = self.membership.release(worker_id, job_id, run_id);
        if released {
            self.assignments.remove(worker_id);
        }
        released
    }
}

/// The control plane. Shared by the gRPC services and the background loops.
pub struct Coordinator {
    store: Arc<dyn JobStore>,
    settings: ControlSettings,
    state: Mutex<ControlState>,
    rendezvous: Rendezvous,
    job_changes: broadcast::Sender<JobId>,
    scheduler_wakeup: Notify,
    /// Set once when the coordinator begins to shut down; the loops watch it.
    stopping: watch::Sender<bool>,
    telemetry: Arc<Telemetry>,
}

impl std::fmt::Debug for Coordinator {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("Coordinator")
            .field("settings", &self.settings)
            .finish_non_exhaustive()
    }
}

impl Coordinator {
    /// A control plane over `store`.
    pub fn new(
        store: Arc<dyn JobStore>,
        settings: ControlSettings,
        telemetry: Arc<Telemetry>,
    ) -> Coordinator {
        let boot_tag = format!("{:x}", now_ms() % 0xFFFF_FFFF);
        let (job_changes, _) = broadcast::channel(1024);
        Coordinator {
            store,
            settings,
            state: Mutex::new(ControlState {
                membership: Membership::new(boot_tag),
                streams: HashMap::new(),
                assignments: HashMap::new(),
                pending_failures: HashMap::new(),
                finished_ranks: HashSet::new(),
            }),
            rendezvous: Rendezvous::default(),
            job_changes,
            scheduler_wakeup: Notify::new(),
            stopping: watch::Sender::new(false),
            telemetry,
        }
    }

    /// Begins a shutdown: the background loops finish their pass and stop, and no assignment
    /// stream opens any more. From here on the liveness loop decides nothing: a restart must
    /// find the running jobs as they were, not failed because their workers' heartbeats
    /// stopped reaching a draining server. The successor recovers them from the store.
    pub fn begin_shutdown(&self) {
        self.stopping.send_replace(true);
    }

    /// Ends every open assignment stream (after [`Coordinator::begin_shutdown`]), so the gRPC
    /// server can drain at once; workers reopen their streams against the successor.
    pub async fn close_streams(&self) {
        let mut state = self.state.lock().await;
        let open = state.streams.len();
        state.streams.clear();
        tracing::info!(streams = open, "shutting down: assignment streams closed");
    }

    /// Whether [`Coordinator::begin_shutdown`] was called.
    pub fn is_stopping(&self) -> bool {
        *self.stopping.borrow()
    }

    /// Resolves once a shutdown has begun (at once if it already has).
    pub async fn stopped(&self) {
        let mut stopping = self.stopping.subscribe();
        // The sender lives as long as `self`, so waiting cannot fail.
        let _ = stopping.wait_for(|stopping| *stopping).await;
    }

    /// The settings it runs with.
    pub fn settings(&self) -> &ControlSettings {
        &self.settings
    }

    /// The telemetry counters.
    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    /// Values for the /metrics scrape.
    pub async fn gauges(&self) -> CoordinatorResult<Gauges> {
        let jobs_by_state = self.store.count_jobs_by_state().await?;
        let (workers_registered, workers_idle) = self.state.lock().await.membership.counts();
        Ok(Gauges {
            workers_registered,
            workers_idle,
            jobs_by_state,
        })
    }

    fn publish(&self, job_id: JobId) {
        // No receivers is fine: nobody watches.
        let _ = self.job_changes.send(job_id);
    }

    fn wake_scheduler(&self) {
        self.scheduler_wakeup.notify_one();
    }

    async fn load_job(&self, job_id: JobId) -> CoordinatorResult<JobRecord> {
        self.store
            .get_job(job_id)
            .await?
            .ok_or(CoordinatorError::JobNotFound(job_id))
    }

    async fn job_view(&self, record: JobRecord) -> CoordinatorResult<JobView> {
        let series = self.store.metric_series(record.id).await?;
        let total_steps = record
            .spec
            .training
            .as_ref()
            .and_then(|t| t.total_steps)
            .unwrap_or(0);
        let progress = progress_of(&series, total_steps);
        let evaluation = match record.spec.evaluation {
            Some(_) => Some(shown_evaluation(
                &record,
                self.store.get_evaluation(record.id).await?,
            )),
            None => None,
        };
        Ok(JobView {
            record,
            progress,
            evaluation,
        })
    }

    /// Applies `event` to `job` through the state machine and a compare-and-set in the store.
    /// `Ok(None)` when the job moved meanwhile (the caller lost a race and does nothing).
    async fn transition(
        &self,
        job: &JobRecord,
        event: JobEvent,
        mut update: JobUpdate,
    ) -> CoordinatorResult<Option<JobRecord>> {
        let to = next_state(job.state, &event)
            .map_err(|illegal| CoordinatorError::FailedPrecondition(illegal.to_string()))?;
        update.state = Some(to);
        if let JobEvent::RunFailed { reason } | JobEvent::CancelRequested { reason } = &event {
            update.failure_reason = Some(reason.clone());
        }
        if to.is_terminal() {
            update.finished_ms = Some(now_ms());
        }
        let updated = self.store.update_job(job.id, job.state, &update).await?;
        if let Some(updated) = &updated {
            tracing::info!(job_id = %job.id, from = %job.state, to = %updated.state, "job state changed");
            if to.is_terminal() {
                self.rendezvous.forget_job(job.id);
            }
            self.publish(job.id);
        }
        Ok(updated)
    }

    /// Ends a job's current run after a failure: stops the rest of its gang and, by the restart
    /// policy, queues a new run that resumes from the latest valid checkpoint or fails the job.
    ///
    /// A peer-lost report is a symptom: the decision on it waits up to the policy's grace for
    /// the cause (another rank's own failure report or the lost worker's missed heartbeats), so
    /// that the failure is counted by what really happened; the gang is stopped at once.
    async fn fail_run(
        &self,
        state: &mut ControlState,
        job: &JobRecord,
        failure: RunFailure,
    ) -> CoordinatorResult<()> {
        if !job.state.holds_workers() {
            return Ok(());
        }
        let key = (job.id, job.run_id);
        let grace = Duration::from_millis(self.settings.restart.peer_failure_grace_ms);
        if failure.kind == FailureKind::PeerLost && !grace.is_zero() {
            if let std::collections::hash_map::Entry::Vacant(slot) =
                state.pending_failures.entry(key)
            {
                tracing::info!(job_id = %job.id, run_id = job.run_id, reason = %failure.reason, "a rank lost its peers; waiting for the cause");
                let order = StopOrder {
                    kind: StopKind::GangFailed,
                    message: failure.reason.clone(),
                };
                slot.insert(PendingFailure {
                    failure,
                    since: Instant::now(),
                });
                self.stop_gang(state, job.id, job.run_id, order);
            }
            return Ok(());
        }
        state.pending_failures.remove(&key);
        self.end_failed_run(state, job, failure).await
    }

    /// Decides on a failed run and applies the decision (see [`Coordinator::fail_run`]).
    async fn end_failed_run(
        &self,
        state: &mut ControlState,
        job: &JobRecord,
        failure: RunFailure,
    ) -> CoordinatorResult<()> {
        let earlier: Vec<RunFailureRow> = self
            .store
            .list_run_failures(job.id)
            .await?
            .into_iter()
            .filter(|row| row.run_id < job.run_id)
            .collect();
        let decision = restart::decide(
            &self.settings.restart,
            job.spec.max_restarts,
            &earlier,
            &failure,
        );
        // Recorded before the state change: a crash in between leaves the job running with its
        // failure on record, and the next liveness pass repeats the decision the same way.
        let row = RunFailureRow {
            job_id: job.id,
            run_id: job.run_id,
            kind: failure.kind,
            reason: failure.reason.clone(),
            counted: decision == RestartDecision::Restart { counted: true },
            ended_ms: now_ms(),
        };
        self.store.record_run_failure(&row).await?;
        if failure.kind == FailureKind::CheckpointUnreadable {
            self.reject_resume_checkpoint(job, &failure.reason).await?;
        }
        match decision {
            RestartDecision::Restart { counted } => {
                let update = JobUpdate {
                    run_id: Some(job.run_id.saturating_add(1)),
                    worker_ids: Some(Vec::new()),
                    ..JobUpdate::default()
                };
                if self
                    .transition(job, JobEvent::Requeued, update)
                    .await?
                    .is_none()
                {
                    return Ok(());
                }
                self.rendezvous.forget_job(job.id);
                tracing::warn!(job_id = %job.id, run_id = job.run_id, kind = %failure.kind, counted, reason = %failure.reason, "run failed; the job restarts from its latest checkpoint");
                self.telemetry
                    .runs_restarted
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                self.wake_scheduler();
            }
            RestartDecision::Fail { reason } => {
                let event = JobEvent::RunFailed { reason };
                if self
                    .transition(job, event, JobUpdate::default())
                    .await?
                    .is_none()
                {
                    return Ok(());
                }
            }
        }
        let order = StopOrder {
            kind: StopKind::GangFailed,
            message: failure.reason,
        };
        self.stop_gang(state, job.id, job.run_id, order);
        Ok(())
    }

    /// Marks the checkpoint the job's current run resumed from as unreadable.
    async fn reject_resume_checkpoint(
        &self,
        job: &JobRecord,
        reason: &str,
    ) -> CoordinatorResult<()> {
        let runs = self.store.list_runs(job.id).await?;
        let Some(run) = runs.iter().find(|run| run.run_id == job.run_id) else {
            return Ok(());
        };
        if run.resume_checkpoint_uri.is_empty() {
            return Ok(());
        }
        let rejected = self.store.rejected_checkpoints(job.id).await?;
        let checkpoints = self.store.list_checkpoints(job.id, None).await?;
        // Two runs may have written the same step to the same URI; the one resumed from is the
        // newest that was not rejected yet.
        let resumed = checkpoints
            .iter()
            .filter(|c| c.uri == run.resume_checkpoint_uri && c.step == run.resume_step)
            .filter(|c| !rejected.contains(&(c.run_id, c.step)))
            .max_by_key(|c| c.run_id);
        if let Some(checkpoint) = resumed {
            tracing::warn!(job_id = %job.id, step = checkpoint.step, uri = %checkpoint.uri, "checkpoint unreadable; later runs skip it");
            self.store
                .reject_checkpoint(job.id, checkpoint.run_id, checkpoint.step, reason)
                .await?;
        }
        Ok(())
    }

    /// Decides the peer-lost failures whose grace ran out by `now` (no cause arrived).
    /// Returns how many were decided.
    pub async fn resolve_pending_failures_once(&self, now: Instant) -> CoordinatorResult<usize> {
        let mut state = self.state.lock().await;
        let grace = Duration::from_millis(self.settings.restart.peer_failure_grace_ms);
        let due: Vec<(JobId, RunId)> = state
            .pending_failures
            .iter()
            .filter(|(_, pending)| now.saturating_duration_since(pending.since) >= grace)
            .map(|(key, _)| *key)
            .collect();
        let mut decided = 0;
        for key in due {
            let Some(pending) = state.pending_failures.remove(&key) else {
                continue;
            };
            let job = match self.store.get_job(key.0).await {
                Ok(Some(job)) => job,
                Ok(None) => continue,
                Err(error) => {
                    state.pending_failures.insert(key, pending);
                    return Err(error.into());
                }
            };
            if job.run_id != key.1 {
                continue;
            }
            if let Err(error) = self
                .end_failed_run(&mut state, &job, pending.failure.clone())
                .await
            {
                state.pending_failures.insert(key, pending);
                return Err(error);
            }
            decided += 1;
        }
        Ok(decided)
    }

    /// Orders every member of a run to stop, over their streams now and in later answers.
    fn stop_gang(&self, state: &mut ControlState, job_id: JobId, run_id: RunId, order: StopOrder) {
        let members = state.membership.order_stop(job_id, run_id, &order);
        for worker_id in members {
            let stop = StopData {
                job_id,
                run_id,
                order: order.clone(),
            };
            state.send(&worker_id, WorkerEvent::Stop(stop));
        }
    }
}

/// Progress from a job's series summaries: the step and values of its latest run.
fn progress_of(series: &[SeriesSummary], total_steps: u64) -> Progress {
    let latest_run = series.iter().map(|s| s.last_run_id).max();
    let mut progress = Progress {
        total_steps,
        ..Progress::default()
    };
    for summary in series {
        progress
            .latest_metrics
            .insert(summary.name.clone(), summary.last_value);
        progress.updated_ms = progress.updated_ms.max(summary.updated_ms);
        if Some(summary.last_run_id) == latest_run {
            progress.step = progress.step.max(summary.last_step);
        }
    }
    progress
}

/// The evaluation of a job that asks for one, as users see it: PENDING before rank 0 reports,
/// and PENDING again when a run that was evaluating ended (a restart evaluates anew).
fn shown_evaluation(record: &JobRecord, stored: Option<EvaluationRow>) -> EvaluationRow {
    let pending = EvaluationRow {
        job_id: record.id,
        run_id: record.run_id,
        state: EvaluationState::Pending,
        message: String::new(),
        checkpoint_step: 0,
        checkpoint_uri: String::new(),
        suites: Vec::new(),
        started_ms: 0,
        finished_ms: 0,
    };
    match stored {
        Some(row) if row.state.is_terminal() || row.run_id == record.run_id => row,
        _ => pending,
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|elapsed| elapsed.as_millis() as i64)
        .unwrap_or(0)
}
