//! `--json`: what the commands print for programs. Every command prints one JSON document on
//! standard output, built from these structs (never from the tables people read), so field
//! names are stable: they follow the proto's field names, states are lower-case names
//! (`running`), times are Unix milliseconds, and a spec is printed in the job/sweep file
//! format. docs/cli.md lists the documents; [`crate::output::json`] writes them.

use std::collections::BTreeMap;

use serde::Serialize;
use sgwam_proto::v1::{
    CheckpointRecord, EvaluationRate, EvaluationResult, Job, JobSpec, MetricSeries, Sweep,
    SweepSpec, SweepTrial,
};

use crate::format::{evaluation_state_name, state_name};
use crate::sweep_format::{objective, ranks, sweep_state_name, swept_paths};

/// A job (`submit`, `get`, `cancel`, `wait`, and each element of `list`).
#[derive(Debug, Clone, Serialize)]
pub struct JobJson {
    pub job_id: String,
    pub name: String,
    /// `queued`, `scheduled`, `running`, `succeeded`, `failed` or `cancelled`.
    pub state: String,
    /// Why it failed or was cancelled (empty otherwise).
    pub failure_reason: String,
    /// The current run (0 until the first restart).
    pub run_id: u32,
    /// The sweep it is a trial of.
    pub sweep_id: Option<String>,
    pub world_size: u32,
    pub worker_ids: Vec<String>,
    pub submitted_unix_ms: i64,
    pub scheduled_unix_ms: i64,
    pub finished_unix_ms: i64,
    pub progress: ProgressJson,
    /// The evaluation of its final checkpoint, when its spec asks for one.
    pub evaluation: Option<EvaluationJson>,
    /// The spec as submitted, in the job-file format (proto field names).
    pub spec: JobSpec,
}

/// Where a job's training is.
#[derive(Debug, Clone, Serialize)]
pub struct ProgressJson {
    pub step: u64,
    /// 0 when not yet known.
    pub total_steps: u64,
    /// The last reported value of every metric.
    pub latest_metrics: BTreeMap<String, f64>,
    pub updated_unix_ms: i64,
}

/// A job's evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvaluationJson {
    /// `pending`, `running`, `done` or `failed`.
    pub state: String,
    pub message: String,
    pub checkpoint_step: u64,
    pub checkpoint_uri: String,
    pub run_id: u32,
    /// One row per suite, then `all`.
    pub suites: Vec<SuiteJson>,
    pub started_unix_ms: i64,
    pub finished_unix_ms: i64,
}

/// One suite's rates.
#[derive(Debug, Clone, Serialize)]
pub struct SuiteJson {
    pub suite: String,
    pub success: Option<RateJson>,
    pub grasp: Option<RateJson>,
}

/// A rate with its Wilson 95 % interval (`low`, `high`), as fractions.
#[derive(Debug, Clone, Serialize)]
pub struct RateJson {
    pub successes: u32,
    pub episodes: u32,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

/// `sgwam list --json`.
#[derive(Debug, Clone, Serialize)]
pub struct JobListJson {
    pub jobs: Vec<JobJson>,
    /// Set when more jobs match than `--limit` allowed.
    pub next_page_token: Option<String>,
}

/// `sgwam metrics --json`: one entry per series, its points as parallel arrays.
#[derive(Debug, Clone, Serialize)]
pub struct MetricsJson {
    pub job_id: String,
    pub series: Vec<SeriesJson>,
}

/// One metric's points (the dashboard's `/api/v1` uses the same shape).
#[derive(Debug, Clone, Serialize)]
pub struct SeriesJson {
    pub name: String,
    pub steps: Vec<u64>,
    pub values: Vec<f64>,
    pub run_ids: Vec<u32>,
    pub wall_times_unix_ms: Vec<i64>,
    /// Points in the asked range before downsampling.
    pub points_in_range: u64,
    pub downsampled: bool,
    pub last_step: u64,
}

/// `sgwam checkpoints --json`.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointsJson {
    pub job_id: String,
    pub checkpoints: Vec<CheckpointJson>,
}

/// One checkpoint record.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointJson {
    pub step: u64,
    pub run_id: u32,
    pub uri: String,
    pub metrics: BTreeMap<String, f64>,
    pub created_unix_ms: i64,
}

/// A sweep (`sweep submit`, `sweep show`, `sweep cancel`, `sweep wait`, each element of
/// `sweep list`).
#[derive(Debug, Clone, Serialize)]
pub struct SweepJson {
    pub sweep_id: String,
    pub name: String,
    /// `running`, `completed` or `cancelled`.
    pub state: String,
    pub cancel_reason: String,
    pub submitted_unix_ms: i64,
    pub finished_unix_ms: i64,
    /// The swept paths, in the spec's order.
    pub parameters: Vec<String>,
    /// The objective as the coordinator reads it (defaults resolved).
    pub objective_metric: String,
    /// `minimize` or `maximize`.
    pub objective_goal: String,
    pub trials: Vec<TrialJson>,
    /// The spec as submitted, in the sweep-file format.
    pub spec: SweepSpec,
}

/// One trial of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct TrialJson {
    pub trial_index: u32,
    /// Absent until the trial is launched.
    pub job_id: Option<String>,
    /// The trial's value of every swept path, as JSON values (`8`, `0.1`, `"tiny"`).
    pub values: BTreeMap<String, serde_json::Value>,
    /// The trial's job state (`queued` before it is launched).
    pub state: String,
    pub step: u64,
    pub total_steps: u64,
    pub final_metrics: BTreeMap<String, f64>,
    pub best_objective: Option<f64>,
    /// 1 is the best objective; absent without one.
    pub rank: Option<usize>,
    pub early_stopped: bool,
    pub stop_reason: String,
    pub evaluation: Option<EvaluationJson>,
}

/// `sgwam sweep list --json`.
#[derive(Debug, Clone, Serialize)]
pub struct SweepListJson {
    pub sweeps: Vec<SweepJson>,
    pub next_page_token: Option<String>,
}

fn non_empty(text: &str) -> Option<String> {
    (!text.is_empty()).then(|| text.to_string())
}

fn sorted<V: Clone>(map: &std::collections::HashMap<String, V>) -> BTreeMap<String, V> {
    map.iter()
        .map(|(key, value)| (key.clone(), value.clone()))
        .collect()
}

/// The document of one job.
pub fn job(job: &Job) -> JobJson {
    let spec = job.spec.clone().unwrap_or_default();
    let progress = job.progress.clone().unwrap_or_default();
    JobJson {
        job_id: job.job_id.clone(),
        name: spec.name.clone(),
        state: state_name(job.state),
        failure_reason: job.failure_reason.clone(),
        run_id: job.run_id,
        sweep_id: non_empty(&job.sweep_id),
        world_size: spec.world_size.unwrap_or(1),
        worker_ids: job.worker_ids.clone(),
        submitted_unix_ms: job.submitted_unix_ms,
        scheduled_unix_ms: job.scheduled_unix_ms,
        finished_unix_ms: job.finished_unix_ms,
        progress: ProgressJson {
            step: progress.step,
            total_steps: progress.total_steps,
            latest_metrics: sorted(&progress.latest_metrics),
            updated_unix_ms: progress.updated_unix_ms,
        },
        evaluation: job.evaluation.as_ref().map(evaluation),
        spec,
    }
}

fn rate(rate: &EvaluationRate) -> RateJson {
    RateJson {
        successes: rate.successes,
        episodes: rate.episodes,
        rate: rate.rate,
        low: rate.low,
        high: rate.high,
    }
}

/// The document of an evaluation.
pub fn evaluation(result: &EvaluationResult) -> EvaluationJson {
    EvaluationJson {
        state: evaluation_state_name(result.state),
        message: result.message.clone(),
        checkpoint_step: result.checkpoint_step,
        checkpoint_uri: result.checkpoint_uri.clone(),
        run_id: result.run_id,
        suites: result
            .suites
            .iter()
            .map(|suite| SuiteJson {
                suite: suite.suite.clone(),
                success: suite.success.as_ref().map(rate),
                grasp: suite.grasp.as_ref().map(rate),
            })
            .collect(),
        started_unix_ms: result.started_unix_ms,
        finished_unix_ms: result.finished_unix_ms,
    }
}

/// The document of `sgwam list`.
pub fn job_list(jobs: &[Job], next_page_token: &str) -> JobListJson {
    JobListJson {
        jobs: jobs.iter().map(job).collect(),
        next_page_token: non_empty(next_page_token),
    }
}

/// The document of `sgwam metrics`.
pub fn metrics(job_id: &str, series: &[MetricSeries]) -> MetricsJson {
    MetricsJson {
        job_id: job_id.to_string(),
        series: series
            .iter()
            .map(|s| SeriesJson {
                name: s.name.clone(),
                steps: s.points.iter().map(|p| p.step).collect(),
                values: s.points.iter().map(|p| p.value).collect(),
                run_ids: s.points.iter().map(|p| p.run_id).collect(),
                wall_times_unix_ms: s.points.iter().map(|p| p.wall_time_unix_ms).collect(),
                points_in_range: s.points_in_range,
                downsampled: s.downsampled,
                last_step: s.last_step,
            })
            .collect(),
    }
}

/// The document of `sgwam checkpoints`.
pub fn checkpoints(job_id: &str, records: &[CheckpointRecord]) -> CheckpointsJson {
    CheckpointsJson {
        job_id: job_id.to_string(),
        checkpoints: records
            .iter()
            .map(|record| CheckpointJson {
                step: record.step,
                run_id: record.run_id,
                uri: record.uri.clone(),
                metrics: sorted(&record.metrics),
                created_unix_ms: record.created_unix_ms,
            })
            .collect(),
    }
}

/// A trial value (JSON text on the wire) as a JSON value; text that is not JSON stays a
/// string.
fn trial_value(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|_| serde_json::Value::String(text.to_string()))
}

fn trial(trial: &SweepTrial, rank: Option<usize>) -> TrialJson {
    TrialJson {
        trial_index: trial.trial_index,
        job_id: non_empty(&trial.job_id),
        values: trial
            .values
            .iter()
            .map(|(path, text)| (path.clone(), trial_value(text)))
            .collect(),
        state: state_name(trial.state),
        step: trial.step,
        total_steps: trial.total_steps,
        final_metrics: sorted(&trial.final_metrics),
        best_objective: trial.best_objective,
        rank,
        early_stopped: trial.early_stopped,
        stop_reason: trial.stop_reason.clone(),
        evaluation: trial.evaluation.as_ref().map(evaluation),
    }
}

/// The document of one sweep.
pub fn sweep(sweep: &Sweep) -> SweepJson {
    let spec = sweep.spec.clone().unwrap_or_default();
    let (objective_metric, maximize) = objective(sweep);
    let ranks = ranks(&sweep.trials, maximize);
    SweepJson {
        sweep_id: sweep.sweep_id.clone(),
        name: spec.name.clone(),
        state: sweep_state_name(sweep.state),
        cancel_reason: sweep.cancel_reason.clone(),
        submitted_unix_ms: sweep.submitted_unix_ms,
        finished_unix_ms: sweep.finished_unix_ms,
        parameters: swept_paths(sweep),
        objective_metric,
        objective_goal: if maximize { "maximize" } else { "minimize" }.into(),
        trials: sweep
            .trials
            .iter()
            .zip(ranks)
            .map(|(t, rank)| trial(t, rank))
            .collect(),
        spec,
    }
}

/// The document of `sgwam sweep list`.
pub fn sweep_list(sweeps: &[Sweep], next_page_token: &str) -> SweepListJson {
    SweepListJson {
        sweeps: sweeps.iter().map(sweep).collect(),
        next_page_token: non_empty(next_page_token),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use sgwam_proto::v1::{
        DeviceKind, EvaluationState, JobProgress, JobState, SearchParameter, SeriesPoint,
        SuiteEvaluation, SweepState, TrainingConfig,
    };

    use super::*;

    fn a_job() -> Job {
        Job {
            job_id: "7".into(),
            spec: Some(JobSpec {
                name: "ablation".into(),
                world_size: Some(2),
                device: DeviceKind::Cpu as i32,
                training: Some(TrainingConfig {
                    total_steps: Some(8),
                    ..Default::default()
                }),
                ..Default::default()
            }),
            state: JobState::Running as i32,
            run_id: 1,
            worker_ids: vec!["w-0".into(), "w-1".into()],
            submitted_unix_ms: 1_000,
            progress: Some(JobProgress {
                step: 3,
                total_steps: 8,
                latest_metrics: HashMap::from([
                    ("loss/total".to_string(), 0.5),
                    ("grad_norm".to_string(), 2.0),
                ]),
                updated_unix_ms: 2_000,
            }),
            evaluation: Some(EvaluationResult {
                state: EvaluationState::Done as i32,
                checkpoint_step: 8,
                suites: vec![SuiteEvaluation {
                    suite: "all".into(),
                    success: Some(EvaluationRate {
                        successes: 3,
                        episodes: 8,
                        rate: 0.375,
                        low: 0.137,
                        high: 0.694,
                    }),
                    grasp: None,
                }],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_job_document_has_stable_names_and_the_spec_in_the_job_file_format() {
        let value = serde_json::to_value(job(&a_job())).unwrap();
        assert_eq!(value["job_id"], "7");
        assert_eq!(value["name"], "ablation");
        assert_eq!(value["state"], "running");
        assert_eq!(value["sweep_id"], serde_json::Value::Null);
        assert_eq!(value["world_size"], 2);
        assert_eq!(value["worker_ids"], serde_json::json!(["w-0", "w-1"]));
        assert_eq!(value["progress"]["step"], 3);
        assert_eq!(value["progress"]["total_steps"], 8);
        assert_eq!(value["progress"]["latest_metrics"]["loss/total"], 0.5);
        assert_eq!(value["evaluation"]["state"], "done");
        assert_eq!(value["evaluation"]["suites"][0]["success"]["rate"], 0.375);
        assert_eq!(
            value["evaluation"]["suites"][0]["grasp"],
            serde_json::Value::Null
        );
        // The spec reads back as a job file.
        assert_eq!(value["spec"]["device"], "cpu");
        assert_eq!(value["spec"]["training"]["total_steps"], 8);
        let spec: JobSpec = serde_json::from_value(value["spec"].clone()).unwrap();
        assert_eq!(spec, a_job().spec.unwrap());
    }

    #[test]
    fn series_are_parallel_arrays() {
        let series = MetricSeries {
            name: "loss/act".into(),
            points: (1..=3)
                .map(|step| SeriesPoint {
                    step,
                    value: step as f64 / 10.0,
                    run_id: 0,
                    wall_time_unix_ms: 100 * step as i64,
                })
                .collect(),
            points_in_range: 3,
            downsampled: false,
            last_step: 3,
        };
        let value = serde_json::to_value(metrics("7", &[series])).unwrap();
        assert_eq!(value["job_id"], "7");
        let first = &value["series"][0];
        assert_eq!(first["name"], "loss/act");
        assert_eq!(first["steps"], serde_json::json!([1, 2, 3]));
        assert_eq!(first["values"], serde_json::json!([0.1, 0.2, 0.3]));
        assert_eq!(
            first["wall_times_unix_ms"],
            serde_json::json!([100, 200, 300])
        );
    }

    #[test]
    fn a_sweep_document_ranks_trials_and_parses_their_values() {
        let trial = |index: u32, tokens: &str, best: Option<f64>| SweepTrial {
            trial_index: index,
            job_id: if best.is_some() {
                (10 + index).to_string()
            } else {
                String::new()
            },
            values: HashMap::from([
                ("n_dynamics_tokens".to_string(), tokens.to_string()),
                ("backbone_preset".to_string(), "\"tiny\"".to_string()),
            ]),
            state: JobState::Succeeded as i32,
            best_objective: best,
            ..Default::default()
        };
        let sweep_message = Sweep {
            sweep_id: "4".into(),
            state: SweepState::Completed as i32,
            spec: Some(SweepSpec {
                name: "tokens".into(),
                parameters: vec![SearchParameter {
                    path: "n_dynamics_tokens".into(),
                    values: vec!["1".into(), "8".into()],
                    ..Default::default()
                }],
                ..Default::default()
            }),
            trials: vec![
                trial(0, "1", Some(0.9)),
                trial(1, "8", Some(0.4)),
                trial(2, "16", None),
            ],
            ..Default::default()
        };
        let value = serde_json::to_value(sweep(&sweep_message)).unwrap();
        assert_eq!(value["state"], "completed");
        assert_eq!(
            value["parameters"],
            serde_json::json!(["n_dynamics_tokens"])
        );
        // The coordinator's default objective: the total loss, minimized.
        assert_eq!(value["objective_metric"], "loss/total");
        assert_eq!(value["objective_goal"], "minimize");
        let trials = value["trials"].as_array().unwrap();
        assert_eq!(trials[0]["rank"], 2);
        assert_eq!(trials[1]["rank"], 1);
        assert_eq!(trials[2]["rank"], serde_json::Value::Null);
        assert_eq!(trials[2]["job_id"], serde_json::Value::Null);
        assert_eq!(trials[1]["job_id"], "11");
        assert_eq!(trials[1]["values"]["n_dynamics_tokens"], 8);
        assert_eq!(trials[1]["values"]["backbone_preset"], "tiny");
        assert_eq!(value["spec"]["name"], "tokens");
    }
}
