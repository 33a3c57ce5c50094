//! The job store: jobs, runs, metric series and checkpoint records.
//!
//! [`JobStore`] is the seam; [`SqlJobStore`] implements it on SQLite (a file by default, or
//! in memory for tests) and Postgres (by URL) with the same portable SQL. The [`conformance`]
//! suite runs against every backend. The store holds no policy: state transitions are decided
//! by [`crate::job_state`] and applied here with a compare-and-set on the current state.

pub mod chunk;
pub mod conformance;
pub mod faulty;
mod migrations;
pub(crate) mod sql;

use std::collections::BTreeMap;

use async_trait::async_trait;
use sgwam_proto::v1::JobSpec;

pub use crate::downsample::Point;
use crate::evaluation::{EvaluationState, SuiteRates};
use crate::ids::{JobId, RunId, WorkerId};
use crate::job_state::JobState;
use crate::restart::FailureKind;
pub use sql::SqlJobStore;

/// Errors of the job store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database answered with an error or could not be reached.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying the embedded migrations failed.
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The URL names no backend this build supports.
    #[error("unsupported database url `{0}`, expected sqlite:... or postgres://...")]
    UnsupportedUrl(String),
    /// A stored row could not be decoded (written by an incompatible version).
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

/// Result of store operations.
pub type StoreResult<T> = Result<T, StoreError>;

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// The validated spec.
    pub spec: JobSpec,
    /// Submit time in ms since the Unix epoch.
    pub submitted_ms: i64,
    /// The sweep it belongs to, if any.
    pub sweep_id: Option<String>,
}

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// Id (= submit sequence number).
    pub id: JobId,
    /// The spec as submitted.
    pub spec: JobSpec,
    /// Current state.
    pub state: JobState,
    /// Why it failed or was cancelled ("" otherwise).
    pub failure_reason: String,
    /// Current run.
    pub run_id: RunId,
    /// Current gang by rank (empty while queued).
    pub worker_ids: Vec<WorkerId>,
    /// Submit time (ms since the epoch).
    pub submitted_ms: i64,
    /// When the current run was scheduled (0 if never).
    pub scheduled_ms: i64,
    /// When it became terminal (0 if not).
    pub finished_ms: i64,
    /// Its sweep, if any.
    pub sweep_id: Option<String>,
}

impl JobRecord {
    /// Priority from the spec.
    pub fn priority(&self) -> i32 {
        self.spec.priority
    }

    /// Ranks from the spec (unset means 1).
    pub fn world_size(&self) -> u32 {
        self.spec.world_size.unwrap_or(1)
    }
}

/// A state change to apply with compare-and-set; `None` fields keep their stored value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobUpdate {
    /// The new state (required; the caller got it from [`crate::job_state::next_state`]).
    pub state: Option<JobState>,
    /// New failure reason.
    pub failure_reason: Option<String>,
    /// New run id.
    pub run_id: Option<RunId>,
    /// New gang.
    pub worker_ids: Option<Vec<WorkerId>>,
    /// New scheduled time.
    pub scheduled_ms: Option<i64>,
    /// New finished time.
    pub finished_ms: Option<i64>,
}

/// Which jobs to list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobFilter {
    /// Only these states; empty means all.
    pub states: Vec<JobState>,
    /// Only jobs with a smaller id (the page cursor); `None` starts at the newest.
    pub before: Option<JobId>,
    /// At most this many.
    pub limit: u32,
}

/// Where a run of a job started from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunRecord {
    /// The job.
    pub job_id: JobId,
    /// The run.
    pub run_id: RunId,
    /// Step it resumed from (0: fresh).
    pub resume_step: u64,
    /// Checkpoint it resumed from ("" when fresh).
    pub resume_checkpoint_uri: String,
    /// When it was scheduled.
    pub scheduled_ms: i64,
}

/// How a run of a job ended badly (one row per failed run), for the restart budget and the
/// record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunFailureRow {
    /// The job.
    pub job_id: JobId,
    /// The run that failed.
    pub run_id: RunId,
    /// What kind of failure.
    pub kind: FailureKind,
    /// What happened.
    pub reason: String,
    /// Whether its restart used up one of the job's `max_restarts`.
    pub counted: bool,
    /// When it was recorded (ms since the epoch).
    pub ended_ms: i64,
}

/// One metric sample to append.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricSample {
    /// Metric name.
    pub name: String,
    /// Step (<= i64::MAX; validated by the caller).
    pub step: u64,
    /// Value (NaN allowed).
    pub value: f64,
    /// Wall time in ms since the epoch.
    pub wall_time_ms: i64,
}

/// The latest point of one metric of a job.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesSummary {
    /// Metric name.
    pub name: String,
    /// Run of the latest point.
    pub last_run_id: RunId,
    /// Step of the latest point.
    pub last_step: u64,
    /// Value of the latest point.
    pub last_value: f64,
    /// When the coordinator last stored a point of it (ms since the epoch).
    pub updated_ms: i64,
}

/// A range of one series.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointQuery {
    /// The job.
    pub job_id: JobId,
    /// The metric.
    pub name: String,
    /// Only this run's points; `None` returns every run's points (the caller hides branches).
    pub run_id: Option<RunId>,
    /// Only points with step > this.
    pub after_step: Option<u64>,
    /// Only points with step <= this.
    pub until_step: Option<u64>,
}

/// A checkpoint record.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointRow {
    /// The job.
    pub job_id: JobId,
    /// The run that wrote it.
    pub run_id: RunId,
    /// Its step.
    pub step: u64,
    /// Where it is.
    pub uri: String,
    /// Metrics attached by the worker.
    pub metrics: BTreeMap<String, f64>,
    /// When it was recorded (ms since the epoch).
    pub created_ms: i64,
}

/// The evaluation of a job's final checkpoint as stored: one row per job, replaced by every
/// report of its rank 0 (the latest run's evaluation wins).
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluationRow {
    /// The job.
    pub job_id: JobId,
    /// The run whose rank 0 reported it.
    pub run_id: RunId,
    /// Where it is.
    pub state: EvaluationState,
    /// Why it failed ("" otherwise).
    pub message: String,
    /// Step of the checkpoint it measures.
    pub checkpoint_step: u64,
    /// Where that checkpoint is.
    pub checkpoint_uri: String,
    /// When DONE: per suite in the spec's order, then "all".
    pub suites: Vec<SuiteRates>,
    /// When it started (ms since the epoch; 0 if it never did).
    pub started_ms: i64,
    /// When it ended (0 while it runs).
    pub finished_ms: i64,
}

/// Persistent state of the coordinator.
#[async_trait]
pub trait JobStore: Send + Sync + 'static {
    /// The sweep tables of the same database, if this backend has them (the SQL store does);
    /// without them the sweep API answers that sweeps are not available.
    fn sweep_store(&self) -> Option<std::sync::Arc<dyn crate::sweep::SweepStore>> {
        None
    }
    /// Stores a new job as QUEUED (run 0) and returns it with its id.
    async fn insert_job(&self, job: NewJob) -> StoreResult<JobRecord>;
    /// One job.
    async fn get_job(&self, job_id: JobId) -> StoreResult<Option<JobRecord>>;
    /// Jobs matching `filter`, newest first.
    async fn list_jobs(&self, filter: &JobFilter) -> StoreResult<Vec<JobRecord>>;
    /// Every QUEUED job, by priority (high first) then id.
    async fn queued_jobs(&self) -> StoreResult<Vec<JobRecord>>;
    /// Number of jobs per state (states without jobs are absent).
    async fn count_jobs_by_state(&self) -> StoreResult<Vec<(JobState, u64)>>;
    /// Applies `update` if the job is still in `expected`; returns the updated job, or `None`
    /// when the job is unknown or moved meanwhile.
    async fn update_job(
        &self,
        job_id: JobId,
        expected: JobState,
        update: &JobUpdate,
    ) -> StoreResult<Option<JobRecord>>;
    /// Records where a run started (idempotent).
    async fn insert_run(&self, run: &RunRecord) -> StoreResult<()>;
    /// The job's runs by run id.
    async fn list_runs(&self, job_id: JobId) -> StoreResult<Vec<RunRecord>>;
    /// Records the failure of a run; the first record of a run wins (idempotent).
    async fn record_run_failure(&self, failure: &RunFailureRow) -> StoreResult<()>;
    /// The job's run failures by run id.
    async fn list_run_failures(&self, job_id: JobId) -> StoreResult<Vec<RunFailureRow>>;
    /// Marks a checkpoint unreadable, so no later run resumes from it (idempotent).
    async fn reject_checkpoint(
        &self,
        job_id: JobId,
        run_id: RunId,
        step: u64,
        reason: &str,
    ) -> StoreResult<()>;
    /// The (run, step) of every checkpoint of the job marked unreadable.
    async fn rejected_checkpoints(&self, job_id: JobId) -> StoreResult<Vec<(RunId, u64)>>;
    /// Appends samples of one run. A resent (name, step) of the same run replaces the stored
    /// point. Returns the number of distinct points written.
    async fn append_metrics(
        &self,
        job_id: JobId,
        run_id: RunId,
        samples: &[MetricSample],
        received_ms: i64,
    ) -> StoreResult<usize>;
    /// The latest point of every metric of the job, by name.
    async fn metric_series(&self, job_id: JobId) -> StoreResult<Vec<SeriesSummary>>;
    /// Points of one series in the range, by step then run.
    async fn metric_points(&self, query: &PointQuery) -> StoreResult<Vec<Point>>;
    /// Records a checkpoint (idempotent per job, run and step).
    async fn upsert_checkpoint(&self, checkpoint: &CheckpointRow) -> StoreResult<()>;
    /// Forgets the records of the job's checkpoints at these steps, of any run: retention
    /// deleted their directories (one directory per step, whichever run wrote it last).
    async fn delete_checkpoints(&self, job_id: JobId, steps: &[u64]) -> StoreResult<()>;
    /// Checkpoints of a job (optionally of one run), by step then run.
    async fn list_checkpoints(
        &self,
        job_id: JobId,
        run_id: Option<RunId>,
    ) -> StoreResult<Vec<CheckpointRow>>;
    /// Stores the job's evaluation, replacing the one stored before (idempotent).
    async fn upsert_evaluation(&self, evaluation: &EvaluationRow) -> StoreResult<()>;
    /// The job's evaluation, if rank 0 reported one.
    async fn get_evaluation(&self, job_id: JobId) -> StoreResult<Option<EvaluationRow>>;
}
