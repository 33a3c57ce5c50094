//! The sweep operations (submit, get, list, cancel) and the sweep loop that drives running
//! sweeps: it launches trials as jobs within `max_concurrent_trials`, judges trials at their
//! early-stopping rungs and stops the weak ones, and marks a sweep COMPLETED when every trial
//! ended.
//!
//! Every operation that launches, stops or finishes trials runs under one lock, so a pass of
//! the loop and a CancelSweep never interleave. Each pass reads the trials' jobs afresh, so
//! the loop holds no state a coordinator restart could lose: a sweep resumes where its stored
//! trials and jobs say it is. The one write pair that is not atomic (submit a trial's job,
//! then link it) is made safe by finding the job again by its unique name.

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;
use std::time::Duration;

use sgwam_proto::v1::{JobSpec, SweepSpec};
use tokio::sync::{Mutex, Notify, broadcast};
use tokio::task::JoinHandle;
use tracing::Instrument;

use super::asha::Asha;
use super::plan::{TrialStatus, all_finished, shown_state, trials_to_launch};
use super::search_space::{TrialValues, expand, value_text};
use super::settings::settings_of;
use super::store::{
    NewSweep, RungRecord, SweepFilter, SweepId, SweepRecord, SweepState, SweepStore, TrialRecord,
};
use super::trial_spec::{trial_job_name, trial_job_spec};
use crate::control::{Coordinator, JobView, now_ms};
use crate::error::CoordinatorError;
use crate::ids::JobId;
use crate::job_state::JobState;
use crate::store::{EvaluationRow, StoreError};
use crate::validate::{FieldViolation, validate_job_spec};

/// Least time between two passes that job changes trigger: a running trial reports metrics
/// about twice a second and a pass reads every trial of every running sweep.
const PASS_MIN_GAP: Duration = Duration::from_millis(250);
/// At most this many bad trials are described in a SubmitSweep error.
const MAX_TRIAL_ERRORS: usize = 5;

/// What sweep operations can fail with.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// A spec field is wrong; the message names it.
    #[error("{}", join_violations(.0))]
    InvalidArgument(Vec<FieldViolation>),
    /// No sweep with that id.
    #[error("sweep {0} not found")]
    NotFound(SweepId),
    /// A job operation failed.
    #[error(transparent)]
    Coordinator(#[from] CoordinatorError),
    /// The sweep store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn join_violations(violations: &[FieldViolation]) -> String {
    let parts: Vec<String> = violations.iter().map(ToString::to_string).collect();
    parts.join("; ")
}

/// Result of sweep operations.
pub type SweepResult<T> = Result<T, SweepError>;

/// A sweep with its trials, as the API shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepView {
    /// The stored sweep.
    pub record: SweepRecord,
    /// Its trials by index.
    pub trials: Vec<TrialView>,
}

/// One trial with its job's state and metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialView {
    /// Index in the sweep.
    pub trial_index: u32,
    /// Its job, once launched.
    pub job_id: Option<JobId>,
    /// Values by path.
    pub values: TrialValues,
    /// Its job's state (QUEUED before launch, CANCELLED if the sweep ended first).
    pub state: JobState,
    /// Highest step its job reported.
    pub step: u64,
    /// Its job's `training.total_steps` (0 if unset).
    pub total_steps: u64,
    /// Latest value of each metric.
    pub final_metrics: BTreeMap<String, f64>,
    /// Best value of the objective on its curve (GetSweep only).
    pub best_objective: Option<f64>,
    /// Whether early stopping stopped it.
    pub early_stopped: bool,
    /// Why.
    pub stop_reason: String,
    /// Early-stopping metric at each rung reached.
    pub rung_values: Vec<Option<f64>>,
    /// Its job's evaluation, when the sweep's base asks for one.
    pub evaluation: Option<EvaluationRow>,
}

/// Sweep operations and the sweep loop. Shared by the gRPC service and the dashboard.
pub struct SweepController {
    coordinator: Arc<Coordinator>,
    store: Arc<dyn SweepStore>,
    lock: Mutex<()>,
    wakeup: Notify,
    interval: Duration,
}

impl std::fmt::Debug for SweepController {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("SweepController")
            .field("interval", &self.interval)
            .finish_non_exhaustive()
    }
}

/// What one pass found: the unfinished trial jobs to watch for changes.
struct PassOutcome {
    watched: HashSet<JobId>,
}

impl SweepController {
    /// Sweeps over `store`, launching trials through `coordinator`; the loop also runs every
    /// `interval` without a change notice.
    pub fn new(
        coordinator: Arc<Coordinator>,
        store: Arc<dyn SweepStore>,
        interval: Duration,
    ) -> SweepController {
        SweepController {
            coordinator,
            store,
            lock: Mutex::new(()),
            wakeup: Notify::new(),
            interval,
        }
    }

    /// Validates the spec, stores the sweep with its expanded trials and launches the first
    /// ones.
    pub async fn submit(&self, spec: Option<SweepSpec>) -> SweepResult<SweepView> {
        let Some(spec) = spec else {
            return Err(SweepError::InvalidArgument(vec![FieldViolation {
                field: "spec".into(),
                message: "is required".into(),
            }]));
        };
        let trials = validate_sweep_spec(&spec)?;
        let count = trials.len();
        let record = self
            .store
            .insert_sweep(NewSweep {
                spec,
                submitted_ms: now_ms(),
                trials,
            })
            .await?;
        tracing::info!(sweep_id = %record.id, name = %record.spec.name, trials = count, "sweep submitted");
        {
            // Launch the first trials now, so the answer shows their jobs. A failure here is
            // the loop's to retry: the sweep is stored and will be driven.
            let _guard = self.lock.lock().await;
            if let Err(error) = self.drive(&record).await {
                tracing::warn!(sweep_id = %record.id, %error, "launching the first trials failed");
            }
        }
        self.wakeup.notify_one();
        self.get(record.id).await
    }

    /// One sweep with every trial's state, final metrics and best objective.
    pub async fn get(&self, sweep_id: SweepId) -> SweepResult<SweepView> {
        let record = self.load(sweep_id).await?;
        self.view(record, true).await
    }

    /// A page of sweeps, newest first (without best objectives), and the next page's cursor.
    pub async fn list(
        &self,
        filter: SweepFilter,
    ) -> SweepResult<(Vec<SweepView>, Option<SweepId>)> {
        let probe = SweepFilter {
            limit: filter.limit + 1,
            ..filter
        };
        let mut records = self.store.list_sweeps(&probe).await?;
        let next = if records.len() > filter.limit as usize {
            records.truncate(filter.limit as usize);
            records.last().map(|record| record.id)
        } else {
            None
        };
        let mut views = Vec::with_capacity(records.len());
        for record in records {
            views.push(self.view(record, false).await?);
        }
        Ok((views, next))
    }

    /// Cancels a running sweep: its unfinished trial jobs are cancelled and the rest never
    /// start. An ended sweep is returned unchanged.
    pub async fn cancel(&self, sweep_id: SweepId, reason: String) -> SweepResult<SweepView> {
        let reason = if reason.trim().is_empty() {
            "cancelled by user".to_string()
        } else {
            reason
        };
        let guard = self.lock.lock().await;
        let record = self.load(sweep_id).await?;
        if record.state.is_terminal() {
            drop(guard);
            return self.view(record, true).await;
        }
        let finished = self
            .store
            .finish_sweep(sweep_id, SweepState::Cancelled, now_ms(), &reason)
            .await?;
        if finished.is_some() {
            let job_reason = format!("sweep {sweep_id} cancelled: {reason}");
            for trial in self.store.list_trials(sweep_id).await? {
                if let Some(job_id) = trial.job_id {
                    self.coordinator
                        .cancel_job(job_id, job_reason.clone())
                        .await?;
                }
            }
            tracing::info!(sweep_id = %sweep_id, reason = %reason, "sweep cancelled");
        }
        drop(guard);
        self.get(sweep_id).await
    }

    /// Starts the sweep loop; abort the handle to stop it.
    pub fn spawn_loop(self: &Arc<Self>) -> JoinHandle<()> {
        let controller = Arc::clone(self);
        tokio::spawn(async move {
            let mut changes = controller.coordinator.subscribe_job_changes();
            while !controller.coordinator.is_stopping() {
                let watched = match controller.run_pass().await {
                    Ok(outcome) => outcome.watched,
                    Err(error) => {
                        tracing::error!(%error, "sweep pass failed");
                        HashSet::new()
                    }
                };
                tokio::select! {
                    _ = controller.coordinator.stopped() => {}
                    _ = controller.wakeup.notified() => {}
                    _ = tokio::time::sleep(controller.interval) => {}
                    _ = relevant_change(&mut changes, &watched) => {
                        tokio::time::sleep(PASS_MIN_GAP).await;
                    }
                }
            }
        })
    }

    /// One pass over every running sweep (what the loop runs; tests call it directly).
    pub async fn run_once(&self) -> SweepResult<()> {
        self.run_pass().await.map(|_| ())
    }

    async fn run_pass(&self) -> SweepResult<PassOutcome> {
        let _guard = self.lock.lock().await;
        let mut watched = HashSet::new();
        for record in self.store.running_sweeps().await? {
            let span = tracing::info_span!("sweep", sweep_id = %record.id);
            match self.drive(&record).instrument(span).await {
                Ok(unfinished) => watched.extend(unfinished),
                // One sweep's trouble (say, a trial job deleted by hand) must not stall the
                // others.
                Err(error) => tracing::error!(sweep_id = %record.id, %error, "sweep pass failed"),
            }
        }
        Ok(PassOutcome { watched })
    }

    /// Drives one running sweep a step: judges rungs, launches trials, finishes it when every
    /// trial ended. Returns the trial jobs still unfinished. Runs under the lock.
    async fn drive(&self, record: &SweepRecord) -> SweepResult<Vec<JobId>> {
        let settings = settings_of(&record.spec).map_err(SweepError::InvalidArgument)?;
        let mut trials = self.store.list_trials(record.id).await?;
        let mut jobs: BTreeMap<u32, JobView> = BTreeMap::new();
        for trial in &trials {
            if let Some(job_id) = trial.job_id {
                jobs.insert(trial.trial_index, self.coordinator.get_job(job_id).await?);
            }
        }
        if let Some(asha) = &settings.early_stopping {
            for position in 0..trials.len() {
                let Some(job) = jobs.get(&trials[position].trial_index) else {
                    continue;
                };
                let judged = self
                    .judge_rungs(record, asha, &trials, position, job)
                    .await?;
                if let Some(rungs) = judged {
                    trials[position].rung_values = rungs.rung_values.clone();
                    trials[position].early_stopped = rungs.early_stopped;
                    if rungs.early_stopped {
                        let job = self
                            .coordinator
                            .get_job(trials[position].job_id.expect("judged trials have jobs"))
                            .await?;
                        jobs.insert(trials[position].trial_index, job);
                    }
                }
            }
        }
        let mut statuses: Vec<TrialStatus> = trials
            .iter()
            .map(|trial| TrialStatus {
                trial_index: trial.trial_index,
                job_state: jobs.get(&trial.trial_index).map(|job| job.record.state),
            })
            .collect();
        for index in trials_to_launch(&statuses, settings.max_concurrent_trials) {
            let trial = &trials[index as usize];
            let job_id = self.launch(record, trial).await?;
            let job = self.coordinator.get_job(job_id).await?;
            statuses[index as usize].job_state = Some(job.record.state);
            jobs.insert(index, job);
        }
        if all_finished(&statuses) {
            if self
                .store
                .finish_sweep(record.id, SweepState::Completed, now_ms(), "")
                .await?
                .is_some()
            {
                tracing::info!(sweep_id = %record.id, trials = trials.len(), "sweep completed");
            }
            return Ok(Vec::new());
        }
        Ok(jobs
            .values()
            .filter(|job| !job.record.state.is_terminal())
            .map(|job| job.record.id)
            .collect())
    }

    /// Submits a trial's job and links it; a job a previous pass submitted but did not link
    /// (a restart in between) is linked instead of submitting a second one.
    async fn launch(&self, record: &SweepRecord, trial: &TrialRecord) -> SweepResult<JobId> {
        let name = trial_job_name(&record.spec.name, trial.trial_index);
        let job_id = match self.store.find_trial_job(record.id, &name).await? {
            Some(job_id) => job_id,
            None => {
                let base = record.spec.base.clone().unwrap_or_default();
                let spec =
                    trial_job_spec(&base, &record.spec.name, trial.trial_index, &trial.values)
                        .map_err(|message| {
                            SweepError::InvalidArgument(vec![FieldViolation {
                                field: format!("trials[{}]", trial.trial_index),
                                message,
                            }])
                        })?;
                let job = self
                    .coordinator
                    .submit_sweep_trial(spec, record.id.to_string())
                    .await?;
                job.record.id
            }
        };
        self.store
            .link_trial(record.id, trial.trial_index, job_id)
            .await?;
        tracing::info!(sweep_id = %record.id, trial = trial.trial_index, job_id = %job_id, values = %values_text(&trial.values), "trial launched");
        Ok(job_id)
    }

    /// Records the early-stopping metric at every rung trial `position` reached since the last
    /// pass, stopping it at the first rung where it is not in the kept fraction. Returns the
    /// new record, or `None` when there was nothing to judge.
    async fn judge_rungs(
        &self,
        record: &SweepRecord,
        asha: &Asha,
        trials: &[TrialRecord],
        position: usize,
        job: &JobView,
    ) -> SweepResult<Option<RungRecord>> {
        let trial = &trials[position];
        let reached = asha.rungs_reached(job.progress.step);
        if trial.early_stopped || trial.rung_values.len() >= reached {
            return Ok(None);
        }
        let mut rungs = RungRecord {
            rung_values: trial.rung_values.clone(),
            early_stopped: false,
            stop_reason: String::new(),
        };
        for rung in trial.rung_values.len()..reached {
            let rung_step = asha.rung_step(rung).expect("a reached rung has a step");
            let curve = self
                .coordinator
                .visible_curve(job.record.id, &asha.metric, Some(rung_step))
                .await?;
            let value = curve.last().map(|point| point.value);
            let others: Vec<f64> = trials
                .iter()
                .enumerate()
                .filter(|(other, _)| *other != position)
                .filter_map(|(_, other)| other.rung_values.get(rung).copied().flatten())
                .collect();
            let decision = asha.judge(value, &others);
            rungs.rung_values.push(value);
            if decision.keep || job.record.state.is_terminal() {
                continue;
            }
            let reason = format!(
                "early-stopped by sweep {} at rung {rung} (step {rung_step}): {} = {} ranks {} of {}, \
                 only the best {} continue",
                record.id,
                asha.metric,
                value.map_or_else(|| "-".to_string(), |v| v.to_string()),
                decision.rank,
                decision.recorded,
                decision.kept
            );
            let cancelled = self
                .coordinator
                .cancel_job(job.record.id, reason.clone())
                .await?;
            // It may have ended on its own meanwhile; then it was not stopped.
            if cancelled.record.state == JobState::Cancelled
                && cancelled.record.failure_reason == reason
            {
                tracing::info!(sweep_id = %record.id, trial = trial.trial_index, job_id = %job.record.id, %reason, "trial stopped early");
                rungs.early_stopped = true;
                rungs.stop_reason = reason;
            }
            break;
        }
        self.store
            .record_rungs(record.id, trial.trial_index, &rungs)
            .await?;
        Ok(Some(rungs))
    }

    async fn load(&self, sweep_id: SweepId) -> SweepResult<SweepRecord> {
        self.store
            .get_sweep(sweep_id)
            .await?
            .ok_or(SweepError::NotFound(sweep_id))
    }

    /// A sweep's trials joined with their jobs; the best objective only when asked (it reads
    /// every trial's whole curve).
    async fn view(&self, record: SweepRecord, with_best: bool) -> SweepResult<SweepView> {
        let objective = settings_of(&record.spec).ok().map(|s| s.objective);
        let trials = self.store.list_trials(record.id).await?;
        let mut views = Vec::with_capacity(trials.len());
        for trial in trials {
            let job = match trial.job_id {
                Some(job_id) => Some(self.coordinator.get_job(job_id).await?),
                None => None,
            };
            let best_objective = match (&job, &objective, with_best) {
                (Some(job), Some(objective), true) => {
                    let curve = self
                        .coordinator
                        .visible_curve(job.record.id, &objective.metric, None)
                        .await?;
                    objective.goal.best(curve.iter().map(|point| point.value))
                }
                _ => None,
            };
            views.push(TrialView {
                trial_index: trial.trial_index,
                job_id: trial.job_id,
                values: trial.values,
                state: shown_state(job.as_ref().map(|j| j.record.state), record.state),
                step: job.as_ref().map_or(0, |j| j.progress.step),
                total_steps: job.as_ref().map_or(0, |j| j.progress.total_steps),
                evaluation: job.as_ref().and_then(|j| j.evaluation.clone()),
                final_metrics: job.map(|j| j.progress.latest_metrics).unwrap_or_default(),
                best_objective,
                early_stopped: trial.early_stopped,
                stop_reason: trial.stop_reason,
                rung_values: trial.rung_values,
            });
        }
        Ok(SweepView {
            record,
            trials: views,
        })
    }
}

/// Validates a whole spec (settings, search space, the base job and every trial's job) and
/// returns the trials' values.
pub fn validate_sweep_spec(spec: &SweepSpec) -> SweepResult<Vec<TrialValues>> {
    let mut violations = Vec::new();
    if let Err(mut found) = settings_of(spec) {
        violations.append(&mut found);
    }
    let trials = match expand(spec) {
        Ok(trials) => trials,
        Err(mut found) => {
            violations.append(&mut found);
            Vec::new()
        }
    };
    let mut base_valid = false;
    if let Some(base) = &spec.base {
        // The base's own name does not matter: every trial job is named after the sweep.
        let named = JobSpec {
            name: trial_job_name(&spec.name, 0),
            ..base.clone()
        };
        match validate_job_spec(Some(&named)) {
            Ok(()) => base_valid = true,
            Err(found) => violations.extend(found.into_iter().map(|violation| FieldViolation {
                field: violation.field.replacen("spec", "spec.base", 1),
                message: violation.message,
            })),
        }
    }
    if base_valid && violations.is_empty() {
        let base = spec.base.as_ref().expect("checked above");
        let mut bad_trials = Vec::new();
        for (index, values) in trials.iter().enumerate() {
            let problem = match trial_job_spec(base, &spec.name, index as u32, values) {
                Err(message) => Some(message),
                Ok(trial) => validate_job_spec(Some(&trial))
                    .err()
                    .map(|found| join_violations(&found)),
            };
            if let Some(problem) = problem {
                bad_trials.push(format!(
                    "trial {index} ({}): {problem}",
                    values_text(values)
                ));
            }
        }
        if !bad_trials.is_empty() {
            let count = bad_trials.len();
            let mut message = bad_trials
                .into_iter()
                .take(MAX_TRIAL_ERRORS)
                .collect::<Vec<_>>()
                .join("; ");
            if count > MAX_TRIAL_ERRORS {
                message.push_str(&format!("; and {} more", count - MAX_TRIAL_ERRORS));
            }
            violations.push(FieldViolation {
                field: "spec.parameters".into(),
                message,
            });
        }
    }
    if violations.is_empty() {
        Ok(trials)
    } else {
        Err(SweepError::InvalidArgument(violations))
    }
}

/// `path=value, ...` for logs and messages.
fn values_text(values: &TrialValues) -> String {
    let parts: Vec<String> = values
        .iter()
        .map(|(path, value)| format!("{path}={}", value_text(value)))
        .collect();
    parts.join(", ")
}

/// Returns when one of `watched` changed (or notices were lost, so a pass should run).
async fn relevant_change(changes: &mut broadcast::Receiver<JobId>, watched: &HashSet<JobId>) {
    loop {
        match changes.recv().await {
            Ok(job_id) if watched.contains(&job_id) => return,
            Ok(_) => continue,
            Err(broadcast::error::RecvError::Lagged(_)) => return,
            Err(broadcast::error::RecvError::Closed) => std::future::pending().await,
        }
    }
}
