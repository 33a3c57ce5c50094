//! The two background loops: scheduling and liveness. Each pass is a method that tests can
//! call directly; the loops only decide when to call them.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use tokio::task::JoinHandle;

use super::{AssignmentData, Coordinator, WorkerEvent, now_ms};
use crate::curves::RunStart;
use crate::error::CoordinatorResult;
use crate::job_config;
use crate::job_state::{JobEvent, JobState};
use crate::membership::AssignedRun;
use crate::restart::{self, FailureKind, RunFailure};
use crate::scheduler::{self, Device, QueuedJob};
use crate::store::{JobFilter, JobRecord, JobUpdate, RunRecord};

impl Coordinator {
    /// One scheduling pass: places every gang the idle workers allow and sends the
    /// assignments. Returns the number of jobs scheduled.
    pub async fn schedule_once(&self) -> CoordinatorResult<usize> {
        let queued = self.store.queued_jobs().await?;
        if queued.is_empty() {
            return Ok(0);
        }
        let mut state = self.state.lock().await;
        let candidates: Vec<QueuedJob> = queued.iter().map(queued_job).collect();
        let plan = scheduler::schedule(&candidates, &state.membership.slots());
        let mut scheduled = 0;
        for gang in plan {
            let job = queued
                .iter()
                .find(|job| job.id == gang.job_id)
                .expect("planned from the queue");
            let config = match job_config::resolve(&job.spec) {
                Ok(config) => config,
                Err(error) => {
                    // Resolved at submit; only a spec stored by a version with other config
                    // rules can get here.
                    tracing::error!(job_id = %job.id, %error, "stored spec does not resolve");
                    continue;
                }
            };
            let config_json = serde_json::to_string(&config).expect("a config serializes");
            let update = JobUpdate {
                worker_ids: Some(gang.workers.clone()),
                scheduled_ms: Some(now_ms()),
                ..JobUpdate::default()
            };
            let Some(job) = self.transition(job, JobEvent::GangAssigned, update).await? else {
                continue; // cancelled meanwhile
            };
            let (resume_checkpoint_uri, resume_step) = self.resume_point(&job).await?;
            let run = RunRecord {
                job_id: job.id,
                run_id: job.run_id,
                resume_step,
                resume_checkpoint_uri: resume_checkpoint_uri.clone(),
                scheduled_ms: job.scheduled_ms,
            };
            self.store.insert_run(&run).await?;
            if job.run_id > 0 {
                tracing::info!(job_id = %job.id, run_id = job.run_id, resume_step, uri = %resume_checkpoint_uri, "restarted run resumes");
            }
            let world_size = gang.workers.len() as u32;
            for (rank, worker_id) in gang.workers.iter().enumerate() {
                let assignment = AssignmentData {
                    job_id: job.id,
                    run_id: job.run_id,
                    rank: rank as u32,
                    world_size,
                    device: device_of(&job),
                    config_json: config_json.clone(),
                    dataset_url: job.spec.dataset_url.clone(),
                    teacher_cache_url: job.spec.teacher_cache_url.clone(),
                    output_url: job_config::output_url(
                        &job.spec,
                        &self.settings.output_root,
                        job.id,
                    ),
                    checkpoint_every: config.train.checkpoint_every,
                    resume_checkpoint_uri: resume_checkpoint_uri.clone(),
                    resume_step,
                    job_name: job.spec.name.clone(),
                    evaluation: job.spec.evaluation.clone().map(Box::new),
                };
                let run = AssignedRun {
                    job_id: job.id,
                    run_id: job.run_id,
                    rank: rank as u32,
                    stop: None,
                    restored: false,
                };
                let assigned = state.membership.assign(worker_id, run);
                debug_assert!(assigned, "the scheduler only picks idle workers");
                state
                    .assignments
                    .insert(worker_id.clone(), assignment.clone());
                state.send(worker_id, WorkerEvent::Assign(assignment));
            }
            tracing::info!(job_id = %job.id, run_id = job.run_id, workers = ?gang.workers, "gang scheduled");
            self.telemetry
                .gangs_scheduled
                .fetch_add(1, Ordering::Relaxed);
            scheduled += 1;
        }
        Ok(scheduled)
    }

    /// One liveness pass at `now`: drops workers silent past the timeout and fails the runs
    /// they were in, then decides the peer-lost failures whose grace ran out and fails the
    /// active runs whose gang names a worker that is gone (a pass that failed on the store
    /// half-way leaves such runs behind; the next pass finds them). Returns the dropped
    /// workers' count.
    pub async fn check_liveness_once(&self, now: Instant) -> CoordinatorResult<usize> {
        let expired = {
            let mut state = self.state.lock().await;
            let expired = state
                .membership
                .expired(now, self.settings.heartbeat_timeout);
            for worker_id in &expired {
                if state.membership.remove(worker_id).is_none() {
                    continue;
                }
                state.streams.remove(worker_id);
                state.assignments.remove(worker_id);
                self.telemetry.workers_lost.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(worker_id = %worker_id, "worker lost: no heartbeat within the timeout");
            }
            expired.len()
        };
        self.resolve_pending_failures_once(now).await?;
        self.fail_runs_of_lost_workers().await?;
        Ok(expired)
    }

    /// Fails every active run whose stored gang names a worker that is not registered.
    async fn fail_runs_of_lost_workers(&self) -> CoordinatorResult<usize> {
        let active = self.active_jobs().await?;
        let mut state = self.state.lock().await;
        state.finished_ranks.retain(|(job_id, run_id, _)| {
            active
                .iter()
                .any(|j| j.id == *job_id && j.run_id == *run_id)
        });
        let mut failed = 0;
        for job in active {
            let lost = job.worker_ids.iter().enumerate().find(|(_, worker_id)| {
                state.membership.get(worker_id).is_none()
                    && !state
                        .finished_ranks
                        .contains(&(job.id, job.run_id, (*worker_id).clone()))
            });
            let Some((rank, worker_id)) = lost else {
                continue;
            };
            // Re-read under the lock: a report may have moved the job since the listing.
            let Some(job) = self.store.get_job(job.id).await? else {
                continue;
            };
            if !job.state.holds_workers() || job.worker_ids.get(rank) != Some(worker_id) {
                continue;
            }
            let timeout = self.settings.heartbeat_timeout;
            let failure = RunFailure {
                kind: FailureKind::WorkerLost,
                reason: format!(
                    "worker {worker_id} (rank {rank}) lost: no heartbeat for {timeout:?}"
                ),
            };
            self.fail_run(&mut state, &job, failure).await?;
            failed += 1;
        }
        Ok(failed)
    }

    /// Jobs that hold (or are about to hold) workers.
    pub(super) async fn active_jobs(&self) -> CoordinatorResult<Vec<JobRecord>> {
        let filter = JobFilter {
            states: vec![JobState::Scheduled, JobState::Running],
            before: None,
            limit: u32::MAX,
        };
        Ok(self.store.list_jobs(&filter).await?)
    }

    /// Where a new run resumes: the latest valid checkpoint on the job's surviving branch for
    /// a restart (see [`restart::resume_checkpoint`]), nothing for a first run.
    async fn resume_point(&self, job: &JobRecord) -> CoordinatorResult<(String, u64)> {
        if job.run_id == 0 {
            return Ok((String::new(), 0));
        }
        let checkpoints = self.store.list_checkpoints(job.id, None).await?;
        let runs: Vec<RunStart> = self
            .store
            .list_runs(job.id)
            .await?
            .iter()
            .map(|run| RunStart {
                run_id: run.run_id,
                resume_step: run.resume_step,
            })
            .collect();
        let rejected = self.store.rejected_checkpoints(job.id).await?;
        Ok(restart::resume_checkpoint(&checkpoints, &runs, &rejected)
            .map(|c| (c.uri.clone(), c.step))
            .unwrap_or_default())
    }
}

/// Starts the scheduling and liveness loops. They end after their current pass once
/// [`Coordinator::begin_shutdown`] is called (a pass is never cut half-way); aborting the
/// handles stops them at once.
pub fn spawn_background_tasks(coordinator: &Arc<Coordinator>) -> Vec<JoinHandle<()>> {
    let scheduling = {
        let coordinator = Arc::clone(coordinator);
        tokio::spawn(async move {
            while !coordinator.is_stopping() {
                if let Err(error) = coordinator.schedule_once().await {
                    tracing::error!(%error, "scheduling pass failed");
                }
                tokio::select! {
                    _ = coordinator.stopped() => {}
                    _ = coordinator.scheduler_wakeup.notified() => {}
                    _ = tokio::time::sleep(coordinator.settings.schedule_interval) => {}
                }
            }
        })
    };
    let liveness = {
        let coordinator = Arc::clone(coordinator);
        tokio::spawn(async move {
            let period = (coordinator.settings.heartbeat_interval / 2)
                .max(std::time::Duration::from_millis(50));
            loop {
                tokio::select! {
                    _ = coordinator.stopped() => break,
                    _ = tokio::time::sleep(period) => {}
                }
                if let Err(error) = coordinator.check_liveness_once(Instant::now()).await {
                    tracing::error!(%error, "liveness pass failed");
                }
            }
        })
    };
    vec![scheduling, liveness]
}

fn queued_job(job: &JobRecord) -> QueuedJob {
    QueuedJob {
        job_id: job.id,
        priority: job.priority(),
        submit_seq: job.id.0,
        world_size: job.world_size(),
        device: device_of(job),
    }
}

pub(super) fn device_of(job: &JobRecord) -> Device {
    if job.spec.device == sgwam_proto::v1::DeviceKind::Cuda as i32 {
        Device::Cuda
    } else {
        Device::Cpu
    }
}
