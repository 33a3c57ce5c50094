//! Sweeps for people (`sgwam sweep show`: a header and one row per trial) and for programs
//! (`sgwam sweep export`: CSV with every metric).

use std::collections::BTreeSet;
use std::fmt::Write;

use sgwam_proto::v1::{MetricGoal, SearchMethod, Sweep, SweepState, SweepTrial};

use crate::format::{evaluated_suites, number, state_name, suite_success_cell, table};

/// A sweep's state in lower case without the prefix (`running`).
pub fn sweep_state_name(value: i32) -> String {
    let name = SweepState::try_from(value)
        .map(|state| state.as_str_name())
        .unwrap_or("SWEEP_STATE_UNKNOWN");
    name.trim_start_matches("SWEEP_STATE_").to_ascii_lowercase()
}

/// The swept paths in the spec's order.
pub fn swept_paths(sweep: &Sweep) -> Vec<String> {
    sweep
        .spec
        .as_ref()
        .map(|spec| spec.parameters.iter().map(|p| p.path.clone()).collect())
        .unwrap_or_default()
}

/// The objective metric and whether it is maximized (defaults as the coordinator's: a loss
/// is minimized, an evaluation rate `eval/...` maximized).
pub fn objective(sweep: &Sweep) -> (String, bool) {
    let spec = sweep.spec.clone().unwrap_or_default();
    let metric = if spec.objective_metric.is_empty() {
        "loss/total".to_string()
    } else {
        spec.objective_metric
    };
    let maximize = match MetricGoal::try_from(spec.objective_goal) {
        Ok(MetricGoal::Maximize) => true,
        Ok(MetricGoal::Minimize) => false,
        _ => metric.starts_with("eval/"),
    };
    (metric, maximize)
}

/// The suites the sweep's base job evaluates, then "all"; empty when it evaluates none.
pub fn evaluation_columns(sweep: &Sweep) -> Vec<String> {
    let Some(evaluation) = sweep
        .spec
        .as_ref()
        .and_then(|spec| spec.base.as_ref())
        .and_then(|base| base.evaluation.as_ref())
    else {
        return Vec::new();
    };
    let mut suites = evaluated_suites(evaluation);
    suites.push("all".into());
    suites
}

/// A trial value as people read it: JSON strings without their quotes.
pub fn value_cell(text: &str) -> String {
    match serde_json::from_str::<serde_json::Value>(text) {
        Ok(serde_json::Value::String(inner)) => inner,
        _ => text.to_string(),
    }
}

/// Ranks by best objective (1 = best; trials without one have no rank).
pub fn ranks(trials: &[SweepTrial], maximize: bool) -> Vec<Option<usize>> {
    let mut scored: Vec<(usize, f64)> = trials
        .iter()
        .enumerate()
        .filter_map(|(index, trial)| {
            trial
                .best_objective
                .filter(|v| !v.is_nan())
                .map(|v| (index, v))
        })
        .collect();
    scored.sort_by(|a, b| {
        let order = a.1.total_cmp(&b.1);
        if maximize { order.reverse() } else { order }
    });
    let mut ranks = vec![None; trials.len()];
    for (rank, (index, _)) in scored.into_iter().enumerate() {
        ranks[index] = Some(rank + 1);
    }
    ranks
}

/// The loss metrics any trial reported, in a fixed order (total first).
fn loss_columns(trials: &[SweepTrial]) -> Vec<String> {
    let names: BTreeSet<&String> = trials
        .iter()
        .flat_map(|trial| trial.final_metrics.keys())
        .filter(|name| name.starts_with("loss/"))
        .collect();
    let mut ordered: Vec<String> = ["loss/total", "loss/act", "loss/geo", "loss/pred"]
        .iter()
        .filter(|name| names.iter().any(|n| n.as_str() == **name))
        .map(|name| name.to_string())
        .collect();
    for name in names {
        if !ordered.contains(name) {
            ordered.push(name.clone());
        }
    }
    ordered
}

/// `sgwam sweep show`: the sweep's facts, then one row per trial with the swept values, its
/// state and step, its rank and best objective and its final losses.
pub fn sweep_table(sweep: &Sweep) -> String {
    let spec = sweep.spec.clone().unwrap_or_default();
    let (objective_metric, maximize) = objective(sweep);
    let paths = swept_paths(sweep);
    let method = SearchMethod::try_from(spec.method)
        .map(|m| {
            m.as_str_name()
                .trim_start_matches("SEARCH_METHOD_")
                .to_ascii_lowercase()
        })
        .unwrap_or_else(|_| "?".into());
    let ended = sweep
        .trials
        .iter()
        .filter(|t| {
            matches!(
                state_name(t.state).as_str(),
                "succeeded" | "failed" | "cancelled"
            )
        })
        .count();
    let mut out = String::new();
    let _ = writeln!(out, "sweep      {} ({})", sweep.sweep_id, spec.name);
    let _ = writeln!(out, "state      {}", sweep_state_name(sweep.state));
    if !sweep.cancel_reason.is_empty() {
        let _ = writeln!(out, "reason     {}", sweep.cancel_reason);
    }
    let _ = writeln!(out, "search     {method} over {}", paths.join(", "));
    let _ = writeln!(
        out,
        "trials     {} ({ended} ended, at most {} at once)",
        sweep.trials.len(),
        match spec.max_concurrent_trials {
            0 => "all".to_string(),
            n => n.to_string(),
        }
    );
    let _ = writeln!(
        out,
        "objective  {objective_metric} ({})",
        if maximize { "maximize" } else { "minimize" }
    );
    if let Some(rule) = &spec.early_stopping {
        let _ = writeln!(
            out,
            "early stop ASHA from step {}, reduction factor {}",
            rule.grace_steps,
            if rule.reduction_factor == 0 {
                3
            } else {
                rule.reduction_factor
            }
        );
    }
    out.push('\n');
    let losses = loss_columns(&sweep.trials);
    let mut header: Vec<String> = vec!["TRIAL".into(), "JOB".into(), "STATE".into()];
    header.extend(paths.iter().cloned());
    header.push("STEP".into());
    header.push("RANK".into());
    header.push(format!("BEST {objective_metric}"));
    header.extend(losses.iter().map(|name| format!("FINAL {name}")));
    let suites = evaluation_columns(sweep);
    header.extend(suites.iter().map(|suite| format!("SUCCESS {suite}")));
    header.push("EARLY STOP".into());
    let ranks = ranks(&sweep.trials, maximize);
    let rows: Vec<Vec<String>> = sweep
        .trials
        .iter()
        .zip(&ranks)
        .map(|(trial, rank)| {
            let mut row = vec![
                trial.trial_index.to_string(),
                if trial.job_id.is_empty() {
                    "-".into()
                } else {
                    trial.job_id.clone()
                },
                state_name(trial.state),
            ];
            for path in &paths {
                row.push(
                    trial
                        .values
                        .get(path)
                        .map(|text| value_cell(text))
                        .unwrap_or_else(|| "-".into()),
                );
            }
            row.push(step_text(trial));
            row.push(rank.map(|r| r.to_string()).unwrap_or_else(|| "-".into()));
            row.push(
                trial
                    .best_objective
                    .map(number)
                    .unwrap_or_else(|| "-".into()),
            );
            for name in &losses {
                row.push(
                    trial
                        .final_metrics
                        .get(name)
                        .map(|v| number(*v))
                        .unwrap_or_else(|| "-".into()),
                );
            }
            for suite in &suites {
                row.push(suite_success_cell(trial.evaluation.as_ref(), suite));
            }
            row.push(if trial.early_stopped {
                "stopped".into()
            } else {
                String::new()
            });
            row
        })
        .collect();
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    out.push_str(&table(&header, &rows));
    out
}

/// `step/total` or just `step` when the total is unknown.
fn step_text(trial: &SweepTrial) -> String {
    if trial.total_steps > 0 {
        format!("{}/{}", trial.step, trial.total_steps)
    } else {
        trial.step.to_string()
    }
}

/// `sgwam sweep export`: one CSV row per trial with every swept value and every metric.
pub fn sweep_csv(sweep: &Sweep) -> String {
    let paths = swept_paths(sweep);
    let (objective_metric, _) = objective(sweep);
    let metrics: BTreeSet<&String> = sweep
        .trials
        .iter()
        .flat_map(|trial| trial.final_metrics.keys())
        .collect();
    let mut header: Vec<String> = vec!["trial_index".into(), "job_id".into(), "state".into()];
    header.extend(paths.iter().cloned());
    header.push("step".into());
    header.push("total_steps".into());
    header.push(format!("best {objective_metric}"));
    header.push("early_stopped".into());
    header.push("stop_reason".into());
    header.extend(metrics.iter().map(|name| format!("final {name}")));
    let suites = evaluation_columns(sweep);
    if !suites.is_empty() {
        header.push("evaluation".into());
    }
    for suite in &suites {
        for kind in ["success", "grasp"] {
            for part in ["", " low", " high", " successes", " episodes"] {
                header.push(format!("{kind} {suite}{part}"));
            }
        }
    }
    let mut out = String::new();
    let cells: Vec<String> = header.iter().map(|cell| csv_field(cell)).collect();
    let _ = writeln!(out, "{}", cells.join(","));
    for trial in &sweep.trials {
        let mut row = vec![
            trial.trial_index.to_string(),
            trial.job_id.clone(),
            state_name(trial.state),
        ];
        for path in &paths {
            row.push(
                trial
                    .values
                    .get(path)
                    .map(|t| value_cell(t))
                    .unwrap_or_default(),
            );
        }
        row.push(trial.step.to_string());
        row.push(trial.total_steps.to_string());
        row.push(
            trial
                .best_objective
                .map(|v| v.to_string())
                .unwrap_or_default(),
        );
        row.push(trial.early_stopped.to_string());
        row.push(trial.stop_reason.clone());
        for name in &metrics {
            row.push(
                trial
                    .final_metrics
                    .get(*name)
                    .map(|v| v.to_string())
                    .unwrap_or_default(),
            );
        }
        if !suites.is_empty() {
            row.push(
                trial
                    .evaluation
                    .as_ref()
                    .map(|e| crate::format::evaluation_state_name(e.state))
                    .unwrap_or_default(),
            );
        }
        for suite in &suites {
            row.extend(evaluation_cells(trial, suite));
        }
        let cells: Vec<String> = row.iter().map(|cell| csv_field(cell)).collect();
        let _ = writeln!(out, "{}", cells.join(","));
    }
    out
}

/// The CSV cells of one suite of a trial: rate, low, high, successes and episodes, for
/// success then grasp; empty until the evaluation is done.
fn evaluation_cells(trial: &SweepTrial, suite: &str) -> Vec<String> {
    let row = trial
        .evaluation
        .as_ref()
        .and_then(|evaluation| evaluation.suites.iter().find(|row| row.suite == suite));
    let mut cells = Vec::with_capacity(10);
    for rate in [
        row.and_then(|r| r.success.as_ref()),
        row.and_then(|r| r.grasp.as_ref()),
    ] {
        match rate {
            Some(rate) => cells.extend([
                rate.rate.to_string(),
                rate.low.to_string(),
                rate.high.to_string(),
                rate.successes.to_string(),
                rate.episodes.to_string(),
            ]),
            None => cells.extend(std::iter::repeat_n(String::new(), 5)),
        }
    }
    cells
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// `sgwam sweep list`.
pub fn sweeps_table(sweeps: &[Sweep]) -> String {
    let rows: Vec<Vec<String>> = sweeps
        .iter()
        .map(|sweep| {
            let spec = sweep.spec.clone().unwrap_or_default();
            let ended = sweep
                .trials
                .iter()
                .filter(|t| {
                    matches!(
                        state_name(t.state).as_str(),
                        "succeeded" | "failed" | "cancelled"
                    )
                })
                .count();
            vec![
                sweep.sweep_id.clone(),
                spec.name,
                sweep_state_name(sweep.state),
                format!("{ended}/{}", sweep.trials.len()),
                swept_paths(sweep).join(", "),
            ]
        })
        .collect();
    table(&["ID", "NAME", "STATE", "TRIALS", "PARAMETERS"], &rows)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use sgwam_proto::v1::{JobState, SearchParameter, SweepSpec};

    use super::*;

    fn sweep() -> Sweep {
        let trial = |index: u32, tokens: &str, best: Option<f64>, total: f64| SweepTrial {
            trial_index: index,
            job_id: (index + 10).to_string(),
            values: HashMap::from([
                ("n_dynamics_tokens".to_string(), tokens.to_string()),
                ("backbone_preset".to_string(), "\"tiny\"".to_string()),
            ]),
            state: JobState::Succeeded as i32,
            final_metrics: HashMap::from([
                ("loss/total".to_string(), total),
                ("loss/act".to_string(), total - 0.5),
                ("grad_norm".to_string(), 3.0),
            ]),
            best_objective: best,
            step: 5,
            total_steps: 5,
            ..Default::default()
        };
        Sweep {
            sweep_id: "4".into(),
            state: SweepState::Completed as i32,
            spec: Some(SweepSpec {
                name: "tokens".into(),
                method: SearchMethod::Grid as i32,
                parameters: vec![
                    SearchParameter {
                        path: "n_dynamics_tokens".into(),
                        ..Default::default()
                    },
                    SearchParameter {
                        path: "backbone_preset".into(),
                        ..Default::default()
                    },
                ],
                ..Default::default()
            }),
            trials: vec![
                trial(0, "1", Some(0.9), 1.25),
                trial(1, "4", Some(0.7), 1.0),
                trial(2, "8", None, 2.0),
            ],
            ..Default::default()
        }
    }

    #[test]
    fn the_table_has_one_row_per_trial_ranked_by_the_objective() {
        let text = sweep_table(&sweep());
        assert!(
            text.contains("search     grid over n_dynamics_tokens, backbone_preset"),
            "{text}"
        );
        let lines: Vec<&str> = text.lines().collect();
        let header = lines.iter().position(|l| l.starts_with("TRIAL")).unwrap();
        assert!(
            lines[header].contains("BEST loss/total"),
            "{}",
            lines[header]
        );
        assert!(
            lines[header].contains("FINAL loss/total  FINAL loss/act"),
            "{}",
            lines[header]
        );
        let rows = &lines[header + 1..];
        assert_eq!(rows.len(), 3);
        let cells: Vec<Vec<&str>> = rows
            .iter()
            .map(|l| l.split_whitespace().collect())
            .collect();
        // TRIAL JOB STATE tokens preset STEP RANK BEST total act
        assert_eq!(
            cells[0][..7],
            ["0", "10", "succeeded", "1", "tiny", "5/5", "2"]
        );
        assert_eq!(
            cells[1][3..9],
            ["4", "tiny", "5/5", "1", "0.7000", "1.0000"]
        );
        assert_eq!(cells[2][6], "-", "no best, no rank");
    }

    fn evaluated_sweep() -> Sweep {
        use sgwam_proto::v1::{
            EvaluationRate, EvaluationResult, EvaluationSpec, EvaluationState, JobSpec,
            SuiteEvaluation,
        };
        let mut sweep = sweep();
        let spec = sweep.spec.as_mut().unwrap();
        spec.base = Some(JobSpec {
            evaluation: Some(EvaluationSpec {
                suites: vec!["spatial".into()],
                episodes_per_task: 2,
                ..Default::default()
            }),
            ..Default::default()
        });
        spec.objective_metric = "eval/success".into();
        let rate = |successes| EvaluationRate {
            successes,
            episodes: 20,
            rate: f64::from(successes) / 20.0,
            low: 0.25,
            high: 0.75,
        };
        let suites = |successes| {
            ["spatial", "all"]
                .iter()
                .map(|suite| SuiteEvaluation {
                    suite: suite.to_string(),
                    success: Some(rate(successes)),
                    grasp: Some(rate(20)),
                })
                .collect()
        };
        sweep.trials[0].evaluation = Some(EvaluationResult {
            state: EvaluationState::Done as i32,
            suites: suites(10),
            ..Default::default()
        });
        sweep.trials[1].evaluation = Some(EvaluationResult {
            state: EvaluationState::Failed as i32,
            message: "the checkpoint did not load".into(),
            ..Default::default()
        });
        sweep.trials[2].evaluation = Some(EvaluationResult {
            state: EvaluationState::Pending as i32,
            ..Default::default()
        });
        sweep
    }

    #[test]
    fn an_evaluated_sweep_shows_success_per_suite_with_its_interval() {
        let text = sweep_table(&evaluated_sweep());
        assert!(
            text.contains("objective  eval/success (maximize)"),
            "{text}"
        );
        let lines: Vec<&str> = text.lines().collect();
        let header = lines.iter().position(|l| l.starts_with("TRIAL")).unwrap();
        assert!(
            lines[header].contains("SUCCESS spatial") && lines[header].contains("SUCCESS all"),
            "{}",
            lines[header]
        );
        assert!(
            lines[header + 1].contains("50.0% [25.0, 75.0]  50.0% [25.0, 75.0]"),
            "{}",
            lines[header + 1]
        );
        assert!(
            lines[header + 2].contains("failed"),
            "{}",
            lines[header + 2]
        );
        assert!(
            lines[header + 3].contains("pending"),
            "{}",
            lines[header + 3]
        );

        let csv = sweep_csv(&evaluated_sweep());
        let lines: Vec<&str> = csv.lines().collect();
        assert!(
            lines[0].ends_with(
                "evaluation,success spatial,success spatial low,success spatial high,\
                 success spatial successes,success spatial episodes,grasp spatial,\
                 grasp spatial low,grasp spatial high,grasp spatial successes,\
                 grasp spatial episodes,success all,success all low,success all high,\
                 success all successes,success all episodes,grasp all,grasp all low,\
                 grasp all high,grasp all successes,grasp all episodes"
            ),
            "{}",
            lines[0]
        );
        assert!(
            lines[1].ends_with(
                ",done,0.5,0.25,0.75,10,20,1,0.25,0.75,20,20,0.5,0.25,0.75,10,20,1,0.25,0.75,20,20"
            ),
            "{}",
            lines[1]
        );
        assert!(
            lines[2].ends_with(&format!(",failed{}", ",".repeat(20))),
            "{}",
            lines[2]
        );
    }

    #[test]
    fn the_csv_has_every_metric() {
        let csv = sweep_csv(&sweep());
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "trial_index,job_id,state,n_dynamics_tokens,backbone_preset,step,total_steps,\
             best loss/total,early_stopped,stop_reason,final grad_norm,final loss/act,final loss/total"
        );
        assert_eq!(lines[2], "1,11,succeeded,4,tiny,5,5,0.7,false,,3,0.5,1");
        assert_eq!(lines.len(), 4);
    }
}
