//! The rest of a `SweepSpec` besides its search space: name, objective, concurrency and early
//! stopping, validated (every bad field named) and resolved to their defaults.

use sgwam_proto::v1::{MetricGoal, SweepSpec};

use super::asha::{Asha, Goal};
use crate::evaluation;
use crate::validate::{FieldViolation, MAX_STEP};

/// Objective when the spec names none: the trainer's total loss.
pub const DEFAULT_OBJECTIVE: &str = "loss/total";
/// ASHA's reduction factor when the spec leaves it 0 (the paper's recommended η).
pub const DEFAULT_REDUCTION_FACTOR: u32 = 3;
/// Longest sweep name: trial jobs are named `<sweep name> #<index>` and job names are at
/// most 128 characters.
pub const MAX_NAME_CHARS: usize = 100;
/// Most trials unfinished at once that a spec may ask for.
pub const MAX_CONCURRENT_TRIALS: u32 = 1000;

/// A metric and whether it is minimized or maximized.
#[derive(Debug, Clone, PartialEq)]
pub struct Objective {
    /// Metric name.
    pub metric: String,
    /// Its goal.
    pub goal: Goal,
}

/// What the sweep loop needs from a spec, defaults applied.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSettings {
    /// What ranks trials.
    pub objective: Objective,
    /// Trials unfinished at once; 0 means no limit.
    pub max_concurrent_trials: u32,
    /// Early stopping, if asked for.
    pub early_stopping: Option<Asha>,
}

/// Validates the name, objective, concurrency and early stopping of `spec` and resolves them.
pub fn settings_of(spec: &SweepSpec) -> Result<SweepSettings, Vec<FieldViolation>> {
    let mut violations = Vec::new();
    let mut fail = |field: &str, message: String| {
        violations.push(FieldViolation {
            field: field.to_string(),
            message,
        })
    };
    let name = spec.name.trim();
    if name.is_empty() {
        fail("spec.name", "must not be empty".into());
    } else if spec.name.chars().count() > MAX_NAME_CHARS {
        fail(
            "spec.name",
            format!("must be at most {MAX_NAME_CHARS} characters"),
        );
    } else if spec.name.chars().any(char::is_control) {
        fail("spec.name", "must not contain control characters".into());
    }
    if spec.base.is_none() {
        fail(
            "spec.base",
            "is required (the job every trial starts from)".into(),
        );
    }
    if spec.max_concurrent_trials > MAX_CONCURRENT_TRIALS {
        fail(
            "spec.max_concurrent_trials",
            format!("must be at most {MAX_CONCURRENT_TRIALS} (0 means no limit)"),
        );
    }
    let objective_metric = if spec.objective_metric.is_empty() {
        DEFAULT_OBJECTIVE.to_string()
    } else {
        spec.objective_metric.clone()
    };
    if objective_metric.len() > 128 {
        fail("spec.objective_metric", "must be at most 128 bytes".into());
    }
    let evaluated = evaluation::is_evaluation_metric(&objective_metric);
    if evaluated {
        let base_evaluation = spec.base.as_ref().and_then(|base| base.evaluation.as_ref());
        if let Some(problem) = evaluation::objective_problem(&objective_metric, base_evaluation) {
            fail("spec.objective_metric", problem);
        }
    }
    // A loss is minimized, a success rate maximized.
    let default_goal = if evaluated {
        Goal::Maximize
    } else {
        Goal::Minimize
    };
    let objective_goal = match goal_of(spec.objective_goal) {
        Ok(goal) => goal.unwrap_or(default_goal),
        Err(message) => {
            fail("spec.objective_goal", message);
            Goal::Minimize
        }
    };
    let mut early_stopping = None;
    if let Some(rule) = &spec.early_stopping {
        let metric = if rule.metric.is_empty() {
            objective_metric.clone()
        } else {
            rule.metric.clone()
        };
        if metric.len() > 128 {
            fail(
                "spec.early_stopping.metric",
                "must be at most 128 bytes".into(),
            );
        }
        if evaluation::is_evaluation_metric(&metric) {
            fail(
                "spec.early_stopping.metric",
                format!(
                    "must be a training metric, not `{}`: the evaluation runs only after the \
                     last step, so no rung would see it",
                    crate::validate::shown(&metric)
                ),
            );
        }
        let goal = match goal_of(rule.goal) {
            Ok(Some(goal)) => Some(goal),
            Ok(None) if metric == objective_metric => Some(objective_goal),
            Ok(None) => {
                fail(
                    "spec.early_stopping.goal",
                    "is required when early_stopping.metric is not the objective metric".into(),
                );
                None
            }
            Err(message) => {
                fail("spec.early_stopping.goal", message);
                None
            }
        };
        if rule.grace_steps == 0 || rule.grace_steps > MAX_STEP {
            fail(
                "spec.early_stopping.grace_steps",
                "must be >= 1 (the step of the first rung)".into(),
            );
        }
        let reduction_factor = match rule.reduction_factor {
            0 => DEFAULT_REDUCTION_FACTOR,
            factor => factor,
        };
        if !(2..=100).contains(&reduction_factor) {
            fail(
                "spec.early_stopping.reduction_factor",
                "must be 2 to 100 (0 means 3)".into(),
            );
        }
        if let Some(goal) = goal {
            early_stopping = Some(Asha {
                metric,
                goal,
                grace_steps: rule.grace_steps,
                reduction_factor,
            });
        }
    }
    if !violations.is_empty() {
        return Err(violations);
    }
    Ok(SweepSettings {
        objective: Objective {
            metric: objective_metric,
            goal: objective_goal,
        },
        max_concurrent_trials: spec.max_concurrent_trials,
        early_stopping,
    })
}

/// `None` for UNSPECIFIED; an error for numbers the enum does not know.
fn goal_of(value: i32) -> Result<Option<Goal>, String> {
    match MetricGoal::try_from(value) {
        Ok(MetricGoal::Unspecified) => Ok(None),
        Ok(MetricGoal::Minimize) => Ok(Some(Goal::Minimize)),
        Ok(MetricGoal::Maximize) => Ok(Some(Goal::Maximize)),
        Err(_) => Err(format!(
            "unknown goal {value}, expected minimize or maximize"
        )),
    }
}

#[cfg(test)]
mod tests {
    use sgwam_proto::v1::{EarlyStopping, EvaluationSpec, JobSpec};

    use super::*;

    fn spec() -> SweepSpec {
        SweepSpec {
            name: "tokens".into(),
            base: Some(JobSpec::default()),
            ..Default::default()
        }
    }

    #[test]
    fn defaults_minimize_the_total_loss_without_early_stopping() {
        let settings = settings_of(&spec()).unwrap();
        assert_eq!(
            settings.objective,
            Objective {
                metric: "loss/total".into(),
                goal: Goal::Minimize
            }
        );
        assert_eq!(settings.max_concurrent_trials, 0);
        assert_eq!(settings.early_stopping, None);
    }

    #[test]
    fn early_stopping_inherits_the_objective() {
        let settings = settings_of(&SweepSpec {
            objective_metric: "loss/act".into(),
            objective_goal: MetricGoal::Maximize as i32,
            early_stopping: Some(EarlyStopping {
                grace_steps: 100,
                ..Default::default()
            }),
            ..spec()
        })
        .unwrap();
        assert_eq!(
            settings.early_stopping,
            Some(Asha {
                metric: "loss/act".into(),
                goal: Goal::Maximize,
                grace_steps: 100,
                reduction_factor: 3,
            })
        );
    }

    fn evaluated_base() -> JobSpec {
        JobSpec {
            evaluation: Some(EvaluationSpec {
                suites: vec!["spatial".into(), "goal".into()],
                episodes_per_task: 5,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn an_evaluation_objective_is_maximized_by_default() {
        for metric in ["eval/success", "eval/success/goal", "eval/grasp/spatial"] {
            let settings = settings_of(&SweepSpec {
                base: Some(evaluated_base()),
                objective_metric: metric.into(),
                ..spec()
            })
            .unwrap();
            assert_eq!(settings.objective.goal, Goal::Maximize, "{metric}");
        }
    }

    #[test]
    fn an_evaluation_objective_needs_the_base_to_evaluate_it() {
        let messages = |spec: SweepSpec| -> Vec<String> {
            settings_of(&spec)
                .unwrap_err()
                .iter()
                .map(ToString::to_string)
                .collect()
        };
        let unevaluated = messages(SweepSpec {
            objective_metric: "eval/success".into(),
            ..spec()
        });
        assert_eq!(unevaluated.len(), 1, "{unevaluated:?}");
        assert!(
            unevaluated[0]
                .starts_with("spec.objective_metric: `eval/success` needs spec.base.evaluation"),
            "{unevaluated:?}"
        );
        let other_suite = messages(SweepSpec {
            base: Some(evaluated_base()),
            objective_metric: "eval/success/long".into(),
            ..spec()
        });
        assert!(
            other_suite[0].starts_with("spec.objective_metric: suite `long` is not evaluated"),
            "{other_suite:?}"
        );
        let early = messages(SweepSpec {
            base: Some(evaluated_base()),
            objective_metric: "eval/success".into(),
            early_stopping: Some(EarlyStopping {
                grace_steps: 10,
                ..Default::default()
            }),
            ..spec()
        });
        assert_eq!(early.len(), 1, "{early:?}");
        assert!(
            early[0].starts_with("spec.early_stopping.metric: must be a training metric"),
            "{early:?}"
        );
    }

    #[test]
    fn bad_fields_are_named() {
        let bad = SweepSpec {
            name: String::new(),
            base: None,
            max_concurrent_trials: 5000,
            objective_goal: 9,
            early_stopping: Some(EarlyStopping {
                metric: "loss/act".into(),
                goal: 0,
                grace_steps: 0,
                reduction_factor: 1,
            }),
            ..Default::default()
        };
        let messages: Vec<String> = settings_of(&bad)
            .unwrap_err()
            .iter()
            .map(ToString::to_string)
            .collect();
        let expected = [
            "spec.name: must not be empty",
            "spec.base: is required",
            "spec.max_concurrent_trials: must be at most 1000",
            "spec.objective_goal: unknown goal 9",
            "spec.early_stopping.goal: is required",
            "spec.early_stopping.grace_steps: must be >= 1",
            "spec.early_stopping.reduction_factor: must be 2 to 100",
        ];
        for want in expected {
            assert!(
                messages.iter().any(|m| m.starts_with(want)),
                "{want:?} not in {messages:#?}"
            );
        }
        assert_eq!(messages.len(), expected.len(), "{messages:#?}");
    }
}
