//! [`JobStore`] on sqlx: SQLite (file or memory) and Postgres with one set of portable queries.
//!
//! The queries use `$n` placeholders, `RETURNING`, `ON CONFLICT` upserts and row-value
//! comparisons, which both engines understand; only the DDL differs (see `migrations/`).
//! Each method's body is written once and compiled for both pool types by [`on_pool!`], so
//! there is no generic-bound soup and no `Any` driver.

use std::collections::BTreeMap;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use super::chunk;
use super::{
    CheckpointRow, EvaluationRow, JobFilter, JobRecord, JobStore, JobUpdate, MetricSample, NewJob,
    Point, PointQuery, RunFailureRow, RunRecord, SeriesSummary, StoreError, StoreResult,
    migrations,
};
use crate::evaluation::EvaluationState;
use crate::ids::{JobId, RunId, WorkerId};
use crate::job_state::JobState;
use crate::restart::FailureKind;
use crate::sweep::SweepStore;

/// A job store on SQLite or Postgres.
#[derive(Debug, Clone)]
pub struct SqlJobStore {
    backend: Backend,
}

/// The pool of one backend. Crate-visible so the sweep tables (`crate::sweep::sql_store`),
/// which live in the same database, are queried over the same pool.
#[derive(Debug, Clone)]
pub(crate) enum Backend {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Runs `$body` once per backend with `$pool` bound to that backend's concrete pool, so one
/// body compiles against both drivers.
macro_rules! on_pool {
    ($store:expr, $pool:ident => $body:expr) => {
        match &$store.backend {
            Backend::Sqlite($pool) => $body,
            Backend::Postgres($pool) => $body,
        }
    };
}

/// Columns of `jobs` in the order of [`JobRow`].
macro_rules! job_columns {
    () => {
        "seq, spec_json, state, failure_reason, run_id, worker_ids_json, submitted_ms, \
         scheduled_ms, finished_ms, sweep_id"
    };
}

type JobRow = (
    i64,
    String,
    String,
    String,
    i64,
    String,
    i64,
    i64,
    i64,
    Option<String>,
);
type RunRow = (i64, i64, i64, String, i64);
type SeriesRow = (String, i64, i64, Option<f64>, i64);
type CheckpointTuple = (i64, i64, i64, String, String, i64);
type EvaluationTuple = (i64, String, String, i64, String, String, i64, i64);

impl SqlJobStore {
    /// Connects by URL and applies the migrations. `sqlite://path?mode=rwc` (a file, created
    /// if missing), `sqlite::memory:` (one private in-memory database), or
    /// `postgres://user:password@host/db`.
    pub async fn connect(url: &str) -> StoreResult<SqlJobStore> {
        let backend = if url.starts_with("sqlite:") {
            Backend::Sqlite(connect_sqlite(url).await?)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            let pool = PgPoolOptions::new()
                .max_connections(8)
                .acquire_timeout(Duration::from_secs(10))
                .connect(url)
                .await?;
            Backend::Postgres(pool)
        } else {
            return Err(StoreError::UnsupportedUrl(url.to_string()));
        };
        let store = SqlJobStore { backend };
        store.migrate().await?;
        Ok(store)
    }

    /// The pool, for the queries of the sweep tables.
    pub(crate) fn backend(&self) -> &Backend {
        &self.backend
    }

    /// Which backend this is ("sqlite" or "postgres"), for logs.
    pub fn backend_name(&self) -> &'static str {
        match self.backend {
            Backend::Sqlite(_) => "sqlite",
            Backend::Postgres(_) => "postgres",
        }
    }

    async fn migrate(&self) -> StoreResult<()> {
        match &self.backend {
            Backend::Sqlite(pool) => {
                migrations::migrator(migrations::SQLITE)
                    .await?
                    .run(pool)
                    .await?
            }
            Backend::Postgres(pool) => {
                migrations::migrator(migrations::POSTGRES)
                    .await?
                    .run(pool)
                    .await?
            }
        }
        Ok(())
    }

    async fn series_id(&self, job_id: JobId, name: &str) -> StoreResult<Option<i64>> {
        const SQL: &str = "SELECT series_id FROM metric_series WHERE job_id = $1 AND name = $2";
        let row: Option<(i64,)> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).bind(name).fetch_optional(pool).await?
        });
        Ok(row.map(|(series_id,)| series_id))
    }
}

async fn connect_sqlite(url: &str) -> StoreResult<SqlitePool> {
    let in_memory = url.contains(":memory:") || url.contains("mode=memory");
    let options = SqliteConnectOptions::from_str(url)?
        .create_if_missing(true)
        .busy_timeout(Duration::from_secs(10))
        .foreign_keys(true);
    if in_memory {
        // Every connection to `:memory:` is its own database: keep exactly one, forever.
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .idle_timeout(None)
            .max_lifetime(None)
            .connect_with(options)
            .await?;
        return Ok(pool);
    }
    let options = options
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal);
    Ok(SqlitePoolOptions::new()
        .max_connections(4)
        .connect_with(options)
        .await?)
}

#[async_trait]
impl JobStore for SqlJobStore {
    fn sweep_store(&self) -> Option<Arc<dyn SweepStore>> {
        Some(Arc::new(self.clone()))
    }

    async fn insert_job(&self, job: NewJob) -> StoreResult<JobRecord> {
        const SQL: &str = concat!(
            "INSERT INTO jobs (name, priority, world_size, device, spec_json, state, submitted_ms, \
             sweep_id) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING ",
            job_columns!()
        );
        let spec_json = serde_json::to_string(&job.spec).expect("a JobSpec always serializes");
        let device = sgwam_proto::v1::DeviceKind::try_from(job.spec.device)
            .map(|kind| kind.as_str_name())
            .unwrap_or("DEVICE_KIND_UNSPECIFIED");
        let row: JobRow = on_pool!(self, pool => {
            sqlx::query_as(SQL)
                .bind(&job.spec.name)
                .bind(i64::from(job.spec.priority))
                .bind(i64::from(job.spec.world_size.unwrap_or(1)))
                .bind(device)
                .bind(&spec_json)
                .bind(JobState::Queued.as_str())
                .bind(job.submitted_ms)
                .bind(&job.sweep_id)
                .fetch_one(pool)
                .await?
        });
        job_from_row(row)
    }

    async fn get_job(&self, job_id: JobId) -> StoreResult<Option<JobRecord>> {
        const SQL: &str = concat!("SELECT ", job_columns!(), " FROM jobs WHERE seq = $1");
        let row: Option<JobRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_optional(pool).await?
        });
        row.map(job_from_row).transpose()
    }

    async fn list_jobs(&self, filter: &JobFilter) -> StoreResult<Vec<JobRecord>> {
        // A fixed number of state binds keeps the SQL static: unused slots repeat a state.
        const SQL: &str = concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE seq < $1 AND state IN ($2, $3, $4, $5, $6, $7) \
             ORDER BY seq DESC LIMIT $8"
        );
        let states: Vec<JobState> = if filter.states.is_empty() {
            JobState::ALL.to_vec()
        } else {
            filter.states.clone()
        };
        let slot = |index: usize| states.get(index).unwrap_or(&states[0]).as_str();
        let before = filter.before.map(|job_id| job_id.0).unwrap_or(i64::MAX);
        let rows: Vec<JobRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL)
                .bind(before)
                .bind(slot(0))
                .bind(slot(1))
                .bind(slot(2))
                .bind(slot(3))
                .bind(slot(4))
                .bind(slot(5))
                .bind(i64::from(filter.limit))
                .fetch_all(pool)
                .await?
        });
        rows.into_iter().map(job_from_row).collect()
    }

    async fn queued_jobs(&self) -> StoreResult<Vec<JobRecord>> {
        const SQL: &str = concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE state = $1 ORDER BY priority DESC, seq ASC"
        );
        let rows: Vec<JobRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(JobState::Queued.as_str()).fetch_all(pool).await?
        });
        rows.into_iter().map(job_from_row).collect()
    }

    async fn count_jobs_by_state(&self) -> StoreResult<Vec<(JobState, u64)>> {
        const SQL: &str = "SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state";
        let rows: Vec<(String, i64)> = on_pool!(self, pool => {
            sqlx::query_as(SQL).fetch_all(pool).await?
        });
        let mut counts = Vec::with_capacity(rows.len());
        for (state, count) in rows {
            counts.push((parse_state(&state)?, count as u64));
        }
        Ok(counts)
    }

    async fn update_job(
        &self,
        job_id: JobId,
        expected: JobState,
        update: &JobUpdate,
    ) -> StoreResult<Option<JobRecord>> {
        const SQL: &str = concat!(
            "UPDATE jobs SET state = COALESCE($3, state), \
             failure_reason = COALESCE($4, failure_reason), run_id = COALESCE($5, run_id), \
             worker_ids_json = COALESCE($6, worker_ids_json), \
             scheduled_ms = COALESCE($7, scheduled_ms), finished_ms = COALESCE($8, finished_ms) \
             WHERE seq = $1 AND state = $2 RETURNING ",
            job_columns!()
        );
        let worker_ids_json = update.worker_ids.as_ref().map(|ids| {
            let ids: Vec<&str> = ids.iter().map(|id| id.0.as_str()).collect();
            serde_json::to_string(&ids).expect("strings serialize")
        });
        let row: Option<JobRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL)
                .bind(job_id.0)
                .bind(expected.as_str())
                .bind(update.state.map(JobState::as_str))
                .bind(update.failure_reason.as_deref())
                .bind(update.run_id.map(i64::from))
                .bind(worker_ids_json.as_deref())
                .bind(update.scheduled_ms)
                .bind(update.finished_ms)
                .fetch_optional(pool)
                .await?
        });
        row.map(job_from_row).transpose()
    }

    async fn insert_run(&self, run: &RunRecord) -> StoreResult<()> {
        const SQL: &str = "INSERT INTO runs (job_id, run_id, resume_step, resume_checkpoint_uri, \
                           scheduled_ms) VALUES ($1, $2, $3, $4, $5) \
                           ON CONFLICT (job_id, run_id) DO NOTHING";
        on_pool!(self, pool => {
            sqlx::query(SQL)
                .bind(run.job_id.0)
                .bind(i64::from(run.run_id))
                .bind(run.resume_step as i64)
                .bind(&run.resume_checkpoint_uri)
                .bind(run.scheduled_ms)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    async fn list_runs(&self, job_id: JobId) -> StoreResult<Vec<RunRecord>> {
        const SQL: &str = "SELECT job_id, run_id, resume_step, resume_checkpoint_uri, scheduled_ms \
                           FROM runs WHERE job_id = $1 ORDER BY run_id";
        let rows: Vec<RunRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_all(pool).await?
        });
        let mut runs = Vec::with_capacity(rows.len());
        for (job_id, run_id, resume_step, resume_checkpoint_uri, scheduled_ms) in rows {
            runs.push(RunRecord {
                job_id: JobId(job_id),
                run_id: to_run_id(run_id)?,
                resume_step: resume_step as u64,
                resume_checkpoint_uri,
                scheduled_ms,
            });
        }
        Ok(runs)
    }

    async fn record_run_failure(&self, failure: &RunFailureRow) -> StoreResult<()> {
        const SQL: &str = "INSERT INTO run_failures (job_id, run_id, kind, reason, counted, \
                           ended_ms) VALUES ($1, $2, $3, $4, $5, $6) \
                           ON CONFLICT (job_id, run_id) DO NOTHING";
        on_pool!(self, pool => {
            sqlx::query(SQL)
                .bind(failure.job_id.0)
                .bind(i64::from(failure.run_id))
                .bind(failure.kind.as_str())
                .bind(&failure.reason)
                .bind(i64::from(failure.counted))
                .bind(failure.ended_ms)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    async fn list_run_failures(&self, job_id: JobId) -> StoreResult<Vec<RunFailureRow>> {
        const SQL: &str = "SELECT run_id, kind, reason, counted, ended_ms FROM run_failures \
                           WHERE job_id = $1 ORDER BY run_id";
        let rows: Vec<(i64, String, String, i64, i64)> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_all(pool).await?
        });
        let mut failures = Vec::with_capacity(rows.len());
        for (run_id, kind, reason, counted, ended_ms) in rows {
            failures.push(RunFailureRow {
                job_id,
                run_id: to_run_id(run_id)?,
                kind: FailureKind::parse(&kind).ok_or_else(|| {
                    StoreError::Corrupt(format!("job {job_id}: unknown failure kind `{kind}`"))
                })?,
                reason,
                counted: counted != 0,
                ended_ms,
            });
        }
        Ok(failures)
    }

    async fn reject_checkpoint(
        &self,
        job_id: JobId,
        run_id: RunId,
        step: u64,
        reason: &str,
    ) -> StoreResult<()> {
        const SQL: &str = "INSERT INTO checkpoint_rejections (job_id, run_id, step, reason, \
                           rejected_ms) VALUES ($1, $2, $3, $4, $5) \
                           ON CONFLICT (job_id, run_id, step) DO NOTHING";
        on_pool!(self, pool => {
            sqlx::query(SQL)
                .bind(job_id.0)
                .bind(i64::from(run_id))
                .bind(step.min(i64::MAX as u64) as i64)
                .bind(reason)
                .bind(crate::control::now_ms())
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    async fn rejected_checkpoints(&self, job_id: JobId) -> StoreResult<Vec<(RunId, u64)>> {
        const SQL: &str = "SELECT run_id, step FROM checkpoint_rejections WHERE job_id = $1 \
                           ORDER BY step, run_id";
        let rows: Vec<(i64, i64)> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_all(pool).await?
        });
        rows.into_iter()
            .map(|(run_id, step)| Ok((to_run_id(run_id)?, step as u64)))
            .collect()
    }

    async fn append_metrics(
        &self,
        job_id: JobId,
        run_id: RunId,
        samples: &[MetricSample],
        received_ms: i64,
    ) -> StoreResult<usize> {
        const UPSERT_SERIES: &str = "INSERT INTO metric_series \
            (job_id, name, last_run_id, last_step, last_value, updated_ms) \
            VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (job_id, name) DO UPDATE SET \
            last_value = CASE WHEN (excluded.last_run_id, excluded.last_step) >= \
                (metric_series.last_run_id, metric_series.last_step) \
                THEN excluded.last_value ELSE metric_series.last_value END, \
            last_run_id = CASE WHEN (excluded.last_run_id, excluded.last_step) >= \
                (metric_series.last_run_id, metric_series.last_step) \
                THEN excluded.last_run_id ELSE metric_series.last_run_id END, \
            last_step = CASE WHEN (excluded.last_run_id, excluded.last_step) >= \
                (metric_series.last_run_id, metric_series.last_step) \
                THEN excluded.last_step ELSE metric_series.last_step END, \
            updated_ms = excluded.updated_ms \
            RETURNING series_id";
        const CHUNKS_FROM: &str = "SELECT first_step, data FROM metric_chunks \
            WHERE series_id = $1 AND run_id = $2 AND last_step >= $3 ORDER BY first_step";
        const TAIL_CHUNK: &str = "SELECT first_step, n_points, data FROM metric_chunks \
            WHERE series_id = $1 AND run_id = $2 ORDER BY first_step DESC LIMIT 1";
        const DELETE_CHUNK: &str =
            "DELETE FROM metric_chunks WHERE series_id = $1 AND run_id = $2 AND first_step = $3";
        const INSERT_CHUNK: &str = "INSERT INTO metric_chunks \
            (series_id, run_id, first_step, last_step, n_points, data) VALUES ($1, $2, $3, $4, $5, $6)";
        // One point per (name, step), in step order: a resend within a batch keeps the last.
        let mut by_name: BTreeMap<&str, BTreeMap<u64, &MetricSample>> = BTreeMap::new();
        for sample in samples {
            by_name
                .entry(sample.name.as_str())
                .or_default()
                .insert(sample.step, sample);
        }
        let mut written = 0;
        on_pool!(self, pool => {
            let mut transaction = pool.begin().await?;
            for (name, points) in &by_name {
                let (_, latest) = points.last_key_value().expect("a name has >= 1 point");
                let (series_id,): (i64,) = sqlx::query_as(UPSERT_SERIES)
                    .bind(job_id.0)
                    .bind(*name)
                    .bind(i64::from(run_id))
                    .bind(latest.step as i64)
                    .bind(finite_or_null(latest.value))
                    .bind(received_ms)
                    .fetch_one(&mut *transaction)
                    .await?;
                let new_points: Vec<Point> = points
                    .values()
                    .map(|sample| Point {
                        step: sample.step,
                        value: sample.value,
                        run_id,
                        wall_time_ms: sample.wall_time_ms,
                    })
                    .collect();
                let first_new_step = new_points[0].step as i64;
                // The chunks the batch can touch: every chunk ending at or after its first
                // step (usually none or the tail), else the tail if it has room.
                let mut touched: Vec<(i64, Vec<u8>)> = sqlx::query_as(CHUNKS_FROM)
                    .bind(series_id)
                    .bind(i64::from(run_id))
                    .bind(first_new_step)
                    .fetch_all(&mut *transaction)
                    .await?;
                if touched.is_empty() {
                    let tail: Option<(i64, i64, Vec<u8>)> = sqlx::query_as(TAIL_CHUNK)
                        .bind(series_id)
                        .bind(i64::from(run_id))
                        .fetch_optional(&mut *transaction)
                        .await?;
                    if let Some((first_step, n_points, data)) = tail
                        && (n_points as usize) < chunk::POINTS_PER_CHUNK
                    {
                        touched.push((first_step, data));
                    }
                }
                let mut existing = Vec::new();
                for (first_step, data) in &touched {
                    chunk::decode_into(data, run_id, &mut existing).map_err(StoreError::Corrupt)?;
                    sqlx::query(DELETE_CHUNK)
                        .bind(series_id)
                        .bind(i64::from(run_id))
                        .bind(*first_step)
                        .execute(&mut *transaction)
                        .await?;
                }
                let merged = chunk::merge(existing, &new_points);
                for points in merged.chunks(chunk::POINTS_PER_CHUNK) {
                    sqlx::query(INSERT_CHUNK)
                        .bind(series_id)
                        .bind(i64::from(run_id))
                        .bind(points[0].step as i64)
                        .bind(points[points.len() - 1].step as i64)
                        .bind(points.len() as i64)
                        .bind(chunk::encode(points))
                        .execute(&mut *transaction)
                        .await?;
                }
                written += new_points.len();
            }
            transaction.commit().await?;
        });
        Ok(written)
    }

    async fn metric_series(&self, job_id: JobId) -> StoreResult<Vec<SeriesSummary>> {
        const SQL: &str = "SELECT name, last_run_id, last_step, last_value, updated_ms \
                           FROM metric_series WHERE job_id = $1 ORDER BY name";
        let rows: Vec<SeriesRow> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_all(pool).await?
        });
        let mut series = Vec::with_capacity(rows.len());
        for (name, last_run_id, last_step, last_value, updated_ms) in rows {
            series.push(SeriesSummary {
                name,
                last_run_id: to_run_id(last_run_id)?,
                last_step: last_step as u64,
                last_value: last_value.unwrap_or(f64::NAN),
                updated_ms,
            });
        }
        Ok(series)
    }

    async fn metric_points(&self, query: &PointQuery) -> StoreResult<Vec<Point>> {
        const SQL: &str = "SELECT run_id, data FROM metric_chunks \
                           WHERE series_id = $1 AND last_step > $2 AND first_step <= $3 \
                           AND ($4 < 0 OR run_id = $4) ORDER BY first_step, run_id";
        let Some(series_id) = self.series_id(query.job_id, &query.name).await? else {
            return Ok(Vec::new());
        };
        let after = query
            .after_step
            .map(|step| step.min(i64::MAX as u64) as i64)
            .unwrap_or(-1);
        let until = query
            .until_step
            .map(|step| step.min(i64::MAX as u64) as i64)
            .unwrap_or(i64::MAX);
        let run = query.run_id.map(i64::from).unwrap_or(-1);
        let rows: Vec<(i64, Vec<u8>)> = on_pool!(self, pool => {
            sqlx::query_as(SQL)
                .bind(series_id)
                .bind(after)
                .bind(until)
                .bind(run)
                .fetch_all(pool)
                .await?
        });
        let mut points = Vec::new();
        let mut runs_seen: Vec<RunId> = Vec::new();
        for (run_id, data) in &rows {
            let run_id = to_run_id(*run_id)?;
            if !runs_seen.contains(&run_id) {
                runs_seen.push(run_id);
            }
            chunk::decode_into(data, run_id, &mut points).map_err(StoreError::Corrupt)?;
        }
        // Chunks overlap the range; points outside it are cut here.
        let (after, until) = (after.max(-1), until as u64);
        points.retain(|point| (point.step as i64) > after && point.step <= until);
        if runs_seen.len() > 1 {
            // Chunks of different runs interleave; each run's points are already in order, so
            // this stable sort only merges sorted runs.
            points.sort_by_key(|point| (point.step, point.run_id));
        }
        Ok(points)
    }

    async fn upsert_checkpoint(&self, checkpoint: &CheckpointRow) -> StoreResult<()> {
        const SQL: &str = "INSERT INTO checkpoints (job_id, run_id, step, uri, metrics_json, \
                           created_ms) VALUES ($1, $2, $3, $4, $5, $6) \
                           ON CONFLICT (job_id, run_id, step) DO UPDATE SET uri = excluded.uri, \
                           metrics_json = excluded.metrics_json, created_ms = excluded.created_ms";
        let metrics_json = metrics_to_json(&checkpoint.metrics);
        on_pool!(self, pool => {
            sqlx::query(SQL)
                .bind(checkpoint.job_id.0)
                .bind(i64::from(checkpoint.run_id))
                .bind(checkpoint.step as i64)
                .bind(&checkpoint.uri)
                .bind(&metrics_json)
                .bind(checkpoint.created_ms)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    async fn delete_checkpoints(&self, job_id: JobId, steps: &[u64]) -> StoreResult<()> {
        const SQL: &str = "DELETE FROM checkpoints WHERE job_id = $1 AND step = $2";
        for &step in steps {
            on_pool!(self, pool => {
                sqlx::query(SQL)
                    .bind(job_id.0)
                    .bind(step as i64)
                    .execute(pool)
                    .await?;
            });
        }
        Ok(())
    }

    async fn list_checkpoints(
        &self,
        job_id: JobId,
        run_id: Option<RunId>,
    ) -> StoreResult<Vec<CheckpointRow>> {
        const SQL: &str = "SELECT job_id, run_id, step, uri, metrics_json, created_ms \
                           FROM checkpoints WHERE job_id = $1 AND ($2 < 0 OR run_id = $2) \
                           ORDER BY step, run_id";
        let run = run_id.map(i64::from).unwrap_or(-1);
        let rows: Vec<CheckpointTuple> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).bind(run).fetch_all(pool).await?
        });
        let mut checkpoints = Vec::with_capacity(rows.len());
        for (job_id, run_id, step, uri, metrics_json, created_ms) in rows {
            checkpoints.push(CheckpointRow {
                job_id: JobId(job_id),
                run_id: to_run_id(run_id)?,
                step: step as u64,
                uri,
                metrics: metrics_from_json(&metrics_json)?,
                created_ms,
            });
        }
        Ok(checkpoints)
    }

    async fn upsert_evaluation(&self, evaluation: &EvaluationRow) -> StoreResult<()> {
        const SQL: &str = "INSERT INTO job_evaluations (job_id, run_id, state, message, \
                           checkpoint_step, checkpoint_uri, suites_json, started_ms, finished_ms) \
                           VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
                           ON CONFLICT (job_id) DO UPDATE SET run_id = excluded.run_id, \
                           state = excluded.state, message = excluded.message, \
                           checkpoint_step = excluded.checkpoint_step, \
                           checkpoint_uri = excluded.checkpoint_uri, \
                           suites_json = excluded.suites_json, \
                           started_ms = excluded.started_ms, finished_ms = excluded.finished_ms";
        let suites_json =
            serde_json::to_string(&evaluation.suites).expect("rates of plain numbers serialize");
        on_pool!(self, pool => {
            sqlx::query(SQL)
                .bind(evaluation.job_id.0)
                .bind(i64::from(evaluation.run_id))
                .bind(evaluation.state.as_str())
                .bind(&evaluation.message)
                .bind(evaluation.checkpoint_step.min(i64::MAX as u64) as i64)
                .bind(&evaluation.checkpoint_uri)
                .bind(&suites_json)
                .bind(evaluation.started_ms)
                .bind(evaluation.finished_ms)
                .execute(pool)
                .await?;
        });
        Ok(())
    }

    async fn get_evaluation(&self, job_id: JobId) -> StoreResult<Option<EvaluationRow>> {
        const SQL: &str = "SELECT run_id, state, message, checkpoint_step, checkpoint_uri, \
                           suites_json, started_ms, finished_ms FROM job_evaluations \
                           WHERE job_id = $1";
        let row: Option<EvaluationTuple> = on_pool!(self, pool => {
            sqlx::query_as(SQL).bind(job_id.0).fetch_optional(pool).await?
        });
        row.map(|row| evaluation_from_row(job_id, row)).transpose()
    }
}

fn evaluation_from_row(job_id: JobId, row: EvaluationTuple) -> StoreResult<EvaluationRow> {
    let (run_id, state, message, checkpoint_step, checkpoint_uri, suites_json, started, finished) =
        row;
    let state = EvaluationState::parse(&state).ok_or_else(|| {
        StoreError::Corrupt(format!("job {job_id}: unknown evaluation state `{state}`"))
    })?;
    let suites = serde_json::from_str(&suites_json)
        .map_err(|error| StoreError::Corrupt(format!("job {job_id} evaluation: {error}")))?;
    Ok(EvaluationRow {
        job_id,
        run_id: to_run_id(run_id)?,
        state,
        message,
        checkpoint_step: checkpoint_step as u64,
        checkpoint_uri,
        suites,
        started_ms: started,
        finished_ms: finished,
    })
}

fn job_from_row(row: JobRow) -> StoreResult<JobRecord> {
    let (
        seq,
        spec_json,
        state,
        failure_reason,
        run_id,
        worker_ids_json,
        submitted_ms,
        scheduled_ms,
        finished_ms,
        sweep_id,
    ) = row;
    let spec = serde_json::from_str(&spec_json)
        .map_err(|error| StoreError::Corrupt(format!("job {seq} spec: {error}")))?;
    let worker_ids: Vec<String> = serde_json::from_str(&worker_ids_json)
        .map_err(|error| StoreError::Corrupt(format!("job {seq} worker ids: {error}")))?;
    Ok(JobRecord {
        id: JobId(seq),
        spec,
        state: parse_state(&state)?,
        failure_reason,
        run_id: to_run_id(run_id)?,
        worker_ids: worker_ids.into_iter().map(WorkerId).collect(),
        submitted_ms,
        scheduled_ms,
        finished_ms,
        sweep_id,
    })
}

fn parse_state(text: &str) -> StoreResult<JobState> {
    JobState::parse(text).ok_or_else(|| StoreError::Corrupt(format!("unknown job state `{text}`")))
}

fn to_run_id(value: i64) -> StoreResult<RunId> {
    RunId::try_from(value).map_err(|_| StoreError::Corrupt(format!("run id {value} out of range")))
}

/// SQLite turns a bound NaN into NULL; both backends store NaN as NULL so they agree.
fn finite_or_null(value: f64) -> Option<f64> {
    (!value.is_nan()).then_some(value)
}

fn metrics_to_json(metrics: &BTreeMap<String, f64>) -> String {
    let encoded: BTreeMap<&str, Option<f64>> = metrics
        .iter()
        .map(|(name, value)| (name.as_str(), value.is_finite().then_some(*value)))
        .collect();
    serde_json::to_string(&encoded).expect("a map of numbers serializes")
}

fn metrics_from_json(text: &str) -> StoreResult<BTreeMap<String, f64>> {
    let decoded: BTreeMap<String, Option<f64>> = serde_json::from_str(text)
        .map_err(|error| StoreError::Corrupt(format!("checkpoint metrics: {error}")))?;
    Ok(decoded
        .into_iter()
        .map(|(name, value)| (name, value.unwrap_or(f64::NAN)))
        .collect())
}
