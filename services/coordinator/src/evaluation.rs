//! The evaluation a job may ask for on its final checkpoint, as plain functions: checking a
//! submitted `EvaluationSpec`, checking what rank 0 reports against it, the metric points a
//! result becomes, and which metric names are evaluation metrics.
//!
//! The coordinator never runs an episode: rank 0 evaluates (the worker links the simulator and
//! libtorch) and reports the rates; the coordinator checks that they answer the spec (every
//! asked suite with `tasks_per_suite * episodes_per_task` episodes) and records them.

use std::fmt;

use serde::{Deserialize, Serialize};
use sgwam_proto::v1::EvaluationSpec;

use crate::validate::{FieldViolation, shown};

/// The suites of the simulator's benchmark, in their canonical order.
pub const SUITES: [&str; 4] = ["spatial", "object", "goal", "long"];
/// The name of the row over every evaluated suite.
pub const ALL_SUITES: &str = "all";
/// Tasks in each suite (the evaluator's `TASKS_PER_SUITE`).
pub const TASKS_PER_SUITE: u32 = 10;
/// Most episodes per task a spec may ask for.
pub const MAX_EPISODES_PER_TASK: u32 = 1000;
/// Longest episode step limit a spec may ask for.
pub const MAX_EPISODE_STEPS: u32 = 10_000;
/// Prefix of every evaluation metric name.
pub const METRIC_PREFIX: &str = "eval/";

/// Where a job's evaluation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EvaluationState {
    /// Asked for; training has not finished.
    Pending,
    /// Rank 0 runs the episodes.
    Running,
    /// Finished with rates.
    Done,
    /// Could not be run or finished.
    Failed,
}

impl EvaluationState {
    /// Every state.
    pub const ALL: [EvaluationState; 4] = [
        EvaluationState::Pending,
        EvaluationState::Running,
        EvaluationState::Done,
        EvaluationState::Failed,
    ];

    /// The stored name (the proto name without its prefix).
    pub fn as_str(self) -> &'static str {
        match self {
            EvaluationState::Pending => "PENDING",
            EvaluationState::Running => "RUNNING",
            EvaluationState::Done => "DONE",
            EvaluationState::Failed => "FAILED",
        }
    }

    /// Inverse of [`EvaluationState::as_str`].
    pub fn parse(text: &str) -> Option<EvaluationState> {
        EvaluationState::ALL
            .into_iter()
            .find(|state| state.as_str() == text)
    }

    /// Whether the evaluation ended (DONE or FAILED).
    pub fn is_terminal(self) -> bool {
        matches!(self, EvaluationState::Done | EvaluationState::Failed)
    }
}

impl fmt::Display for EvaluationState {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// A rate with its Wilson 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Rate {
    /// Episodes that counted.
    pub successes: u32,
    /// Episodes run.
    pub episodes: u32,
    /// successes / episodes.
    pub rate: f64,
    /// Interval's lower bound.
    pub low: f64,
    /// Interval's upper bound.
    pub high: f64,
}

/// The success and grasp rates of one suite, or of all of them ([`ALL_SUITES`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteRates {
    /// Suite name or "all".
    pub suite: String,
    /// Episodes where every goal held.
    pub success: Rate,
    /// Episodes where a goal object was grasped.
    pub grasp: Rate,
}

/// What rank 0 reports about the evaluation of its run.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportedEvaluation {
    /// RUNNING, DONE or FAILED.
    pub state: EvaluationState,
    /// Why it failed ("" otherwise).
    pub message: String,
    /// Step of the checkpoint it measures.
    pub checkpoint_step: u64,
    /// Where that checkpoint is.
    pub checkpoint_uri: String,
    /// When DONE: one entry per suite of the spec, then "all".
    pub suites: Vec<SuiteRates>,
}

/// The suites a spec evaluates, in order (an empty list means all four).
pub fn suites_of(spec: &EvaluationSpec) -> Vec<String> {
    if spec.suites.is_empty() {
        SUITES.iter().map(|suite| suite.to_string()).collect()
    } else {
        spec.suites.clone()
    }
}

/// Episodes each suite of `spec` runs.
pub fn episodes_per_suite(spec: &EvaluationSpec) -> u32 {
    spec.tasks_per_suite.unwrap_or(TASKS_PER_SUITE) * spec.episodes_per_task
}

/// Checks every field of `spec`; `prefix` is its path in the request (`spec.evaluation`).
pub fn check_spec(prefix: &str, spec: &EvaluationSpec) -> Vec<FieldViolation> {
    let mut violations = Vec::new();
    let mut fail = |field: &str, message: String| {
        violations.push(FieldViolation {
            field: format!("{prefix}.{field}"),
            message,
        })
    };
    for (index, suite) in spec.suites.iter().enumerate() {
        let field = format!("suites[{index}]");
        if !SUITES.contains(&suite.as_str()) {
            fail(
                &field,
                format!(
                    "unknown suite `{}`, expected one of {}",
                    shown(suite),
                    SUITES.join(", ")
                ),
            );
        } else if spec.suites[..index].contains(suite) {
            fail(&field, format!("`{suite}` is listed twice"));
        }
    }
    if spec.episodes_per_task == 0 {
        fail("episodes_per_task", "must be >= 1".into());
    } else if spec.episodes_per_task > MAX_EPISODES_PER_TASK {
        fail(
            "episodes_per_task",
            format!("must be <= {MAX_EPISODES_PER_TASK}"),
        );
    }
    if let Some(tasks) = spec.tasks_per_suite
        && !(1..=TASKS_PER_SUITE).contains(&tasks)
    {
        fail(
            "tasks_per_suite",
            format!("must be 1 to {TASKS_PER_SUITE} (a suite has {TASKS_PER_SUITE} tasks)"),
        );
    }
    if let Some(scale) = spec.noise_scale {
        if !scale.is_finite() {
            fail("noise_scale", "must be finite".into());
        } else if scale < 0.0 {
            fail("noise_scale", "must be >= 0".into());
        }
    }
    if let Some(steps) = spec.max_steps
        && !(1..=MAX_EPISODE_STEPS).contains(&steps)
    {
        fail("max_steps", format!("must be 1 to {MAX_EPISODE_STEPS}"));
    }
    violations
}

/// Checks a report of rank 0 against the job's spec: a FAILED report needs its message, a DONE
/// one exactly the spec's suites then "all", each with the episodes the spec asks for and
/// rates that add up.
pub fn check_report(
    spec: &EvaluationSpec,
    report: &ReportedEvaluation,
) -> Result<(), FieldViolation> {
    let violation = |field: &str, message: String| FieldViolation {
        field: field.to_string(),
        message,
    };
    // A run that failed before it wrote a checkpoint has none to name.
    let needs_uri = report.state != EvaluationState::Failed;
    if (needs_uri && report.checkpoint_uri.is_empty()) || report.checkpoint_uri.len() > 2048 {
        return Err(violation(
            "result.checkpoint_uri",
            "must be 1 to 2048 bytes".into(),
        ));
    }
    if report.message.len() > 4096 {
        return Err(violation(
            "result.message",
            "must be at most 4096 bytes".into(),
        ));
    }
    match report.state {
        EvaluationState::Pending => Err(violation(
            "result.state",
            "must be RUNNING, DONE or FAILED".into(),
        )),
        EvaluationState::Failed if report.message.trim().is_empty() => Err(violation(
            "result.message",
            "is required when state is FAILED".into(),
        )),
        EvaluationState::Running | EvaluationState::Failed => Ok(()),
        EvaluationState::Done => check_rates(spec, &report.suites),
    }
}

fn check_rates(spec: &EvaluationSpec, suites: &[SuiteRates]) -> Result<(), FieldViolation> {
    let mut expected = suites_of(spec);
    expected.push(ALL_SUITES.to_string());
    let reported: Vec<&str> = suites.iter().map(|rates| rates.suite.as_str()).collect();
    if reported != expected {
        return Err(FieldViolation {
            field: "result.suites".into(),
            message: format!(
                "must be {} (the spec's suites, then all), not {}",
                expected.join(", "),
                reported
                    .iter()
                    .map(|suite| shown(suite))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    let per_suite = episodes_per_suite(spec);
    for (index, rates) in suites.iter().enumerate() {
        let episodes = if rates.suite == ALL_SUITES {
            per_suite * (suites.len() as u32 - 1)
        } else {
            per_suite
        };
        for (name, rate) in [("success", &rates.success), ("grasp", &rates.grasp)] {
            let field = format!("result.suites[{index}].{name}");
            if rate.episodes != episodes {
                return Err(FieldViolation {
                    field,
                    message: format!(
                        "has {} episodes, the spec asks for {episodes} in `{}`",
                        rate.episodes, rates.suite
                    ),
                });
            }
            if let Some(problem) = rate_problem(rate) {
                return Err(FieldViolation {
                    field,
                    message: problem,
                });
            }
        }
    }
    Ok(())
}

/// What is inconsistent in a rate, if anything.
fn rate_problem(rate: &Rate) -> Option<String> {
    if rate.successes > rate.episodes {
        return Some("has more successes than episodes".into());
    }
    let in_unit = |value: f64| value.is_finite() && (0.0..=1.0).contains(&value);
    if !(in_unit(rate.rate) && in_unit(rate.low) && in_unit(rate.high)) {
        return Some("rate, low and high must be in [0, 1]".into());
    }
    // A little slack: the worker computes the interval in floating point.
    if rate.low > rate.rate + 1e-9 || rate.rate > rate.high + 1e-9 {
        return Some("must have low <= rate <= high".into());
    }
    None
}

/// The metric points of a finished evaluation: `eval/success` and `eval/grasp` over all
/// suites, `eval/success/<suite>` and `eval/grasp/<suite>` per suite.
pub fn metric_values(suites: &[SuiteRates]) -> Vec<(String, f64)> {
    let mut values = Vec::with_capacity(suites.len() * 2);
    for rates in suites {
        let suffix = if rates.suite == ALL_SUITES {
            String::new()
        } else {
            format!("/{}", rates.suite)
        };
        values.push((
            format!("{METRIC_PREFIX}success{suffix}"),
            rates.success.rate,
        ));
        values.push((format!("{METRIC_PREFIX}grasp{suffix}"), rates.grasp.rate));
    }
    values
}

/// Whether `metric` is one an evaluation writes (rather than one training reports).
pub fn is_evaluation_metric(metric: &str) -> bool {
    metric.starts_with(METRIC_PREFIX)
}

/// What is wrong with ranking trials by the evaluation metric `metric` when their job asks for
/// `spec`, if anything: it must be one an evaluation of that spec writes.
pub fn objective_problem(metric: &str, spec: Option<&EvaluationSpec>) -> Option<String> {
    let rest = metric.strip_prefix(METRIC_PREFIX)?;
    let (kind, suite) = match rest.split_once('/') {
        Some((kind, suite)) => (kind, Some(suite)),
        None => (rest, None),
    };
    if kind != "success" && kind != "grasp" {
        return Some(format!(
            "unknown evaluation metric `{}`, expected eval/success, eval/grasp, \
             eval/success/<suite> or eval/grasp/<suite>",
            shown(metric)
        ));
    }
    let Some(spec) = spec else {
        return Some(format!(
            "`{}` needs spec.base.evaluation (no trial would be evaluated)",
            shown(metric)
        ));
    };
    if let Some(suite) = suite
        && !suites_of(spec).iter().any(|asked| asked == suite)
    {
        return Some(format!(
            "suite `{}` is not evaluated (spec.base.evaluation.suites: {})",
            shown(suite),
            suites_of(spec).join(", ")
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EvaluationSpec {
        EvaluationSpec {
            suites: vec!["spatial".into(), "long".into()],
            episodes_per_task: 2,
            tasks_per_suite: Some(1),
            ..Default::default()
        }
    }

    fn rate(successes: u32, episodes: u32) -> Rate {
        let value = f64::from(successes) / f64::from(episodes);
        Rate {
            successes,
            episodes,
            rate: value,
            low: (value - 0.2).max(0.0),
            high: (value + 0.2).min(1.0),
        }
    }

    fn rates(suite: &str, episodes: u32) -> SuiteRates {
        SuiteRates {
            suite: suite.into(),
            success: rate(1, episodes),
            grasp: rate(episodes, episodes),
        }
    }

    fn done(suites: Vec<SuiteRates>) -> ReportedEvaluation {
        ReportedEvaluation {
            state: EvaluationState::Done,
            message: String::new(),
            checkpoint_step: 8,
            checkpoint_uri: "file:///out/step-00000008".into(),
            suites,
        }
    }

    fn messages(spec: &EvaluationSpec) -> Vec<String> {
        check_spec("spec.evaluation", spec)
            .iter()
            .map(ToString::to_string)
            .collect()
    }

    #[test]
    fn a_small_spec_is_valid_and_empty_suites_mean_all_four() {
        assert!(messages(&spec()).is_empty());
        let all = EvaluationSpec {
            episodes_per_task: 1,
            ..Default::default()
        };
        assert!(messages(&all).is_empty());
        assert_eq!(suites_of(&all), SUITES.to_vec());
        assert_eq!(episodes_per_suite(&all), 10);
        assert_eq!(episodes_per_suite(&spec()), 2);
    }

    #[test]
    fn each_bad_field_is_named() {
        let bad = EvaluationSpec {
            suites: vec!["spatial".into(), "kitchen".into(), "spatial".into()],
            episodes_per_task: 0,
            tasks_per_suite: Some(11),
            seed: None,
            noise_scale: Some(-1.0),
            max_steps: Some(0),
        };
        assert_eq!(
            messages(&bad),
            [
                "spec.evaluation.suites[1]: unknown suite `kitchen`, expected one of spatial, \
                 object, goal, long",
                "spec.evaluation.suites[2]: `spatial` is listed twice",
                "spec.evaluation.episodes_per_task: must be >= 1",
                "spec.evaluation.tasks_per_suite: must be 1 to 10 (a suite has 10 tasks)",
                "spec.evaluation.noise_scale: must be >= 0",
                "spec.evaluation.max_steps: must be 1 to 10000",
            ]
        );
        let too_many = EvaluationSpec {
            episodes_per_task: 1001,
            noise_scale: Some(f64::NAN),
            ..spec()
        };
        assert_eq!(
            messages(&too_many),
            [
                "spec.evaluation.episodes_per_task: must be <= 1000",
                "spec.evaluation.noise_scale: must be finite",
            ]
        );
    }

    #[test]
    fn a_done_report_must_answer_the_spec() {
        let good = done(vec![rates("spatial", 2), rates("long", 2), rates("all", 4)]);
        assert_eq!(check_report(&spec(), &good), Ok(()));

        let missing = done(vec![rates("spatial", 2), rates("all", 2)]);
        let error = check_report(&spec(), &missing).unwrap_err();
        assert_eq!(error.field, "result.suites");
        assert!(
            error.message.starts_with("must be spatial, long, all"),
            "{error}"
        );

        let short = done(vec![rates("spatial", 1), rates("long", 2), rates("all", 3)]);
        let error = check_report(&spec(), &short).unwrap_err();
        assert_eq!(
            error.to_string(),
            "result.suites[0].success: has 1 episodes, the spec asks for 2 in `spatial`"
        );

        let mut inconsistent = good.clone();
        inconsistent.suites[2].grasp.low = 0.9;
        inconsistent.suites[2].grasp.rate = 0.5;
        let error = check_report(&spec(), &inconsistent).unwrap_err();
        assert_eq!(error.field, "result.suites[2].grasp");
    }

    #[test]
    fn a_failed_report_needs_its_message() {
        let failed = ReportedEvaluation {
            state: EvaluationState::Failed,
            suites: Vec::new(),
            ..done(Vec::new())
        };
        let error = check_report(&spec(), &failed).unwrap_err();
        assert_eq!(
            error.to_string(),
            "result.message: is required when state is FAILED"
        );
        let explained = ReportedEvaluation {
            message: "the checkpoint did not load".into(),
            ..failed
        };
        assert_eq!(check_report(&spec(), &explained), Ok(()));
    }

    #[test]
    fn rates_become_metrics_per_suite_and_over_all() {
        let values = metric_values(&[rates("spatial", 2), rates("all", 2)]);
        let names: Vec<&str> = values.iter().map(|(name, _)| name.as_str()).collect();
        assert_eq!(
            names,
            [
                "eval/success/spatial",
                "eval/grasp/spatial",
                "eval/success",
                "eval/grasp"
            ]
        );
        assert_eq!(values[0].1, 0.5);
    }

    #[test]
    fn evaluation_objectives_must_be_written_by_the_spec() {
        assert_eq!(objective_problem("loss/total", None), None);
        assert_eq!(objective_problem("eval/success", Some(&spec())), None);
        assert_eq!(objective_problem("eval/grasp/long", Some(&spec())), None);
        let problem = objective_problem("eval/success", None).unwrap();
        assert!(problem.contains("needs spec.base.evaluation"), "{problem}");
        let problem = objective_problem("eval/success/goal", Some(&spec())).unwrap();
        assert!(
            problem.starts_with("suite `goal` is not evaluated"),
            "{problem}"
        );
        let problem = objective_problem("eval/accuracy", Some(&spec())).unwrap();
        assert!(
            problem.starts_with("unknown evaluation metric"),
            "{problem}"
        );
    }

    #[test]
    fn state_names_round_trip() {
        for state in EvaluationState::ALL {
            assert_eq!(EvaluationState::parse(state.as_str()), Some(state));
        }
        assert!(EvaluationState::Failed.is_terminal());
        assert!(!EvaluationState::Running.is_terminal());
    }
}
