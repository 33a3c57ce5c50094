//! A [`JobStore`] decorator that fails on demand, for fault-injection tests: a database that
//! is down, or a disk that is full, behind a real store.
//!
//! While the switch is on every call fails with a database error before it reaches the inner
//! store, so nothing of a failed call is applied; writes of a real backend are transactions, so
//! a failure inside the database leaves nothing half-written either. Tests then check that
//! the coordinator answers `Unavailable`, keeps its state consistent and carries on once the
//! store is back.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use async_trait::async_trait;

use super::{
    CheckpointRow, EvaluationRow, JobFilter, JobRecord, JobStore, JobUpdate, MetricSample, NewJob,
    Point, PointQuery, RunFailureRow, RunRecord, SeriesSummary, StoreError, StoreResult,
};
use crate::ids::{JobId, RunId};
use crate::job_state::JobState;

/// Wraps a store; [`FaultyStore::set_down`] makes every call fail until it is turned off.
pub struct FaultyStore {
    inner: Arc<dyn JobStore>,
    down: AtomicBool,
    refused: AtomicU64,
}

impl std::fmt::Debug for FaultyStore {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("FaultyStore")
            .field("down", &self.down)
            .field("refused", &self.refused)
            .finish_non_exhaustive()
    }
}

impl FaultyStore {
    /// A working store over `inner`.
    pub fn new(inner: Arc<dyn JobStore>) -> FaultyStore {
        FaultyStore {
            inner,
            down: AtomicBool::new(false),
            refused: AtomicU64::new(0),
        }
    }

    /// Turns the fault on (every call fails) or off.
    pub fn set_down(&self, down: bool) {
        self.down.store(down, Ordering::SeqCst);
    }

    /// Calls refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::SeqCst)
    }

    fn check(&self) -> StoreResult<()> {
        if self.down.load(Ordering::SeqCst) {
            self.refused.fetch_add(1, Ordering::SeqCst);
            let io = std::io::Error::other("injected fault: the database is unreachable");
            return Err(StoreError::Database(sqlx::Error::Io(io)));
        }
        Ok(())
    }
}

#[async_trait]
impl JobStore for FaultyStore {
    async fn insert_job(&self, job: NewJob) -> StoreResult<JobRecord> {
        self.check()?;
        self.inner.insert_job(job).await
    }

    async fn get_job(&self, job_id: JobId) -> StoreResult<Option<JobRecord>> {
        self.check()?;
        self.inner.get_job(job_id).await
    }

    async fn list_jobs(&self, filter: &JobFilter) -> StoreResult<Vec<JobRecord>> {
        self.check()?;
        self.inner.list_jobs(filter).await
    }

    async fn queued_jobs(&self) -> StoreResult<Vec<JobRecord>> {
        self.check()?;
        self.inner.queued_jobs().await
    }

    async fn count_jobs_by_state(&self) -> StoreResult<Vec<(JobState, u64)>> {
        self.check()?;
        self.inner.count_jobs_by_state().await
    }

    async fn update_job(
        &self,
        job_id: JobId,
        expected: JobState,
        update: &JobUpdate,
    ) -> StoreResult<Option<JobRecord>> {
        self.check()?;
        self.inner.update_job(job_id, expected, update).await
    }

    async fn insert_run(&self, run: &RunRecord) -> StoreResult<()> {
        self.check()?;
        self.inner.insert_run(run).await
    }

    async fn list_runs(&self, job_id: JobId) -> StoreResult<Vec<RunRecord>> {
        self.check()?;
        self.inner.list_runs(job_id).await
    }

    async fn record_run_failure(&self, failure: &RunFailureRow) -> StoreResult<()> {
        self.check()?;
        self.inner.record_run_failure(failure).await
    }

    async fn list_run_failures(&self, job_id: JobId) -> StoreResult<Vec<RunFailureRow>> {
        self.check()?;
        self.inner.list_run_failures(job_id).await
    }

    async fn reject_checkpoint(
        &self,
        job_id: JobId,
        run_id: RunId,
        step: u64,
        reason: &str,
    ) -> StoreResult<()> {
        self.check()?;
        self.inner
            .reject_checkpoint(job_id, run_id, step, reason)
            .await
    }

    async fn rejected_checkpoints(&self, job_id: JobId) -> StoreResult<Vec<(RunId, u64)>> {
        self.check()?;
        self.inner.rejected_checkpoints(job_id).await
    }

    async fn append_metrics(
        &self,
        job_id: JobId,
        run_id: RunId,
        samples: &[MetricSample],
        received_ms: i64,
    ) -> StoreResult<usize> {
        self.check()?;
        self.inner
            .append_metrics(job_id, run_id, samples, received_ms)
            .await
    }

    async fn metric_series(&self, job_id: JobId) -> StoreResult<Vec<SeriesSummary>> {
        self.check()?;
        self.inner.metric_series(job_id).await
    }

    async fn metric_points(&self, query: &PointQuery) -> StoreResult<Vec<Point>> {
        self.check()?;
        self.inner.metric_points(query).await
    }

    async fn upsert_checkpoint(&self, checkpoint: &CheckpointRow) -> StoreResult<()> {
        self.check()?;
        self.inner.upsert_checkpoint(checkpoint).await
    }

    async fn delete_checkpoints(&self, job_id: JobId, steps: &[u64]) -> StoreResult<()> {
        self.check()?;
        self.inner.delete_checkpoints(job_id, steps).await
    }

    async fn list_checkpoints(
        &self,
        job_id: JobId,
        run_id: Option<RunId>,
    ) -> StoreResult<Vec<CheckpointRow>> {
        self.check()?;
        self.inner.list_checkpoints(job_id, run_id).await
    }

    async fn upsert_evaluation(&self, evaluation: &EvaluationRow) -> StoreResult<()> {
        self.check()?;
        self.inner.upsert_evaluation(evaluation).await
    }

    async fn get_evaluation(&self, job_id: JobId) -> StoreResult<Option<EvaluationRow>> {
        self.check()?;
        self.inner.get_evaluation(job_id).await
    }
}
