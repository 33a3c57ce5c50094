//! The evaluation a job asks for, run by rank 0 on the run's final checkpoint: the spec
//! becomes an `EvalConfig`, the checkpoint a `ServedPolicy` (what `sgwam eval` and the policy
//! server run, so what is measured is what is served), and the report the wire result.

use anyhow::Context;
use sgwam_dataset::sim::{Suite, TASKS_PER_SUITE};
use sgwam_policy::eval::{EvalConfig, EvalReport, Rate, RateRows, evaluate};
use sgwam_proto::v1::{
    EvaluationRate, EvaluationResult, EvaluationSpec, EvaluationState, SuiteEvaluation,
};
use sgwam_trainer::serving::ServedPolicy;
use tch::Device;

/// The name the evaluator gives the row over every suite.
const ALL_SUITES: &str = "all";

/// The evaluator's configuration for `spec`: nominal conditions only, the spec's suites (all
/// four when it lists none), and the evaluator's defaults where the spec leaves a field unset.
pub fn eval_config(spec: &EvaluationSpec) -> anyhow::Result<EvalConfig> {
    let suites = if spec.suites.is_empty() {
        Suite::ALL.to_vec()
    } else {
        spec.suites
            .iter()
            .map(|name| {
                name.parse::<Suite>()
                    .map_err(|error| anyhow::anyhow!("evaluation.suites: {error}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?
    };
    anyhow::ensure!(
        spec.episodes_per_task >= 1,
        "evaluation.episodes_per_task: must be at least 1"
    );
    let defaults = EvalConfig::default();
    Ok(EvalConfig {
        suites,
        perturbations: Vec::new(),
        tasks_per_suite: spec.tasks_per_suite.unwrap_or(TASKS_PER_SUITE),
        episodes_per_task: spec.episodes_per_task,
        max_steps: spec.max_steps.unwrap_or(defaults.max_steps),
        seed: spec.seed.unwrap_or(defaults.seed),
        strips: None,
        ..defaults
    })
}

/// Loads the checkpoint at `uri` (a path or URL) and runs every episode of `spec` on it
/// (blocking: call it from a blocking thread). Progress goes to the log after each task.
pub fn run(uri: &str, device: Device, spec: &EvaluationSpec) -> anyhow::Result<EvalReport> {
    let config = eval_config(spec)?;
    let mut policy = ServedPolicy::load(uri, device, None)
        .with_context(|| format!("loading the checkpoint {uri}"))?;
    policy
        .set_inference_flags(sgwam_trainer::sgwam::action_expert::InferenceSettings {
            noise_scale: spec.noise_scale,
            steps: None,
        })
        .context("evaluation.noise_scale")?;
    let tasks = config.suites.len() as u32 * config.tasks_per_suite.min(TASKS_PER_SUITE);
    let mut done = 0;
    evaluate(&mut policy, &config, |task| {
        done += 1;
        tracing::info!(task, done, tasks, "evaluated a task");
    })
}

/// The DONE result of `report` on the checkpoint at `step` (`uri`): one entry per evaluated
/// suite in the report's order, then "all".
pub fn done_result(report: &EvalReport, step: u64, uri: &str) -> anyhow::Result<EvaluationResult> {
    let mut suites: Vec<SuiteEvaluation> = Vec::new();
    let names = report
        .config
        .suites
        .iter()
        .map(|suite| suite.name())
        .chain(std::iter::once(ALL_SUITES));
    for name in names {
        suites.push(SuiteEvaluation {
            suite: name.to_string(),
            success: Some(wire_rate(nominal(&report.rates, name)?)),
            grasp: Some(wire_rate(nominal(&report.grasp_rates, name)?)),
        });
    }
    Ok(EvaluationResult {
        state: EvaluationState::Done as i32,
        checkpoint_step: step,
        checkpoint_uri: uri.to_string(),
        suites,
        ..Default::default()
    })
}

/// The rate of `suite` without a perturbation (the evaluation runs nominal conditions only, so
/// every row is nominal; the first condition is the nominal one).
fn nominal<'a>(rows: &'a RateRows, suite: &str) -> anyhow::Result<&'a Rate> {
    let nominal = rows
        .first()
        .map(|(perturbation, _, _)| perturbation.as_str());
    rows.iter()
        .find(|(perturbation, name, _)| Some(perturbation.as_str()) == nominal && name == suite)
        .map(|(_, _, rate)| rate)
        .with_context(|| format!("the evaluator reported no rate for suite `{suite}`"))
}

fn wire_rate(rate: &Rate) -> EvaluationRate {
    EvaluationRate {
        successes: rate.successes,
        episodes: rate.episodes,
        rate: rate.rate,
        low: rate.low,
        high: rate.high,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spec_becomes_the_evaluator_config_with_its_defaults() {
        let spec = EvaluationSpec {
            suites: vec!["long".into(), "spatial".into()],
            episodes_per_task: 3,
            tasks_per_suite: Some(1),
            max_steps: Some(20),
            ..Default::default()
        };
        let config = eval_config(&spec).unwrap();
        assert_eq!(config.suites, [Suite::Long, Suite::Spatial]);
        assert_eq!(config.tasks_per_suite, 1);
        assert_eq!(config.episodes_per_task, 3);
        assert_eq!(config.max_steps, 20);
        assert!(config.perturbations.is_empty());
        assert_eq!(config.seed, EvalConfig::default().seed);
        let all = eval_config(&EvaluationSpec {
            episodes_per_task: 1,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(all.suites, Suite::ALL);
        assert_eq!(all.tasks_per_suite, TASKS_PER_SUITE);
        let bad = eval_config(&EvaluationSpec {
            suites: vec!["kitchen".into()],
            episodes_per_task: 1,
            ..Default::default()
        });
        assert!(
            bad.unwrap_err()
                .to_string()
                .starts_with("evaluation.suites")
        );
    }
}
