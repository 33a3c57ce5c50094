//! Formatting answers for people (tables) and for programs (CSV).

use std::fmt::Write;

use sgwam_proto::v1::{
    CheckpointRecord, EvaluationRate, EvaluationResult, EvaluationSpec, EvaluationState, Job,
    JobState, MetricSeries,
};

/// The suites an evaluation spec runs, in order (empty means all four, as the coordinator
/// reads it).
pub fn evaluated_suites(spec: &EvaluationSpec) -> Vec<String> {
    if spec.suites.is_empty() {
        ["spatial", "object", "goal", "long"]
            .iter()
            .map(|suite| suite.to_string())
            .collect()
    } else {
        spec.suites.clone()
    }
}

/// An evaluation's state in lower case without the prefix (`done`).
pub fn evaluation_state_name(value: i32) -> String {
    let name = EvaluationState::try_from(value)
        .map(|state| state.as_str_name())
        .unwrap_or("EVALUATION_STATE_UNKNOWN");
    name.trim_start_matches("EVALUATION_STATE_")
        .to_ascii_lowercase()
}

/// A rate in percent with its Wilson 95 % interval: `37.5% [13.7, 69.4]`.
pub fn rate_text(rate: &EvaluationRate) -> String {
    format!(
        "{:.1}% [{:.1}, {:.1}]",
        100.0 * rate.rate,
        100.0 * rate.low,
        100.0 * rate.high
    )
}

/// The success cell of one suite ("all" for every suite): the rate with its interval when
/// the evaluation is done, else its state (`pending`, `running`, `failed`).
pub fn suite_success_cell(evaluation: Option<&EvaluationResult>, suite: &str) -> String {
    let Some(evaluation) = evaluation else {
        return "-".into();
    };
    evaluation
        .suites
        .iter()
        .find(|row| row.suite == suite)
        .and_then(|row| row.success.as_ref())
        .map(rate_text)
        .unwrap_or_else(|| evaluation_state_name(evaluation.state))
}

/// The evaluation block of `sgwam status`: state and checkpoint, then one row per suite with
/// success and grasp rates, their intervals and the episode counts.
pub fn evaluation_text(evaluation: &EvaluationResult) -> String {
    let mut out = String::new();
    let state = evaluation_state_name(evaluation.state);
    if evaluation.checkpoint_uri.is_empty() {
        let _ = writeln!(out, "evaluation {state}");
    } else {
        let _ = writeln!(
            out,
            "evaluation {state} (step {}, {})",
            evaluation.checkpoint_step, evaluation.checkpoint_uri
        );
    }
    if !evaluation.message.is_empty() {
        let _ = writeln!(out, "  {}", evaluation.message);
    }
    if evaluation.suites.is_empty() {
        return out;
    }
    let cell = |rate: Option<&EvaluationRate>, text: fn(&EvaluationRate) -> String| {
        rate.map(text).unwrap_or_else(|| "-".into())
    };
    let rows: Vec<Vec<String>> = evaluation
        .suites
        .iter()
        .map(|row| {
            vec![
                format!("  {}", row.suite),
                cell(row.success.as_ref(), rate_text),
                cell(row.success.as_ref(), |r| {
                    format!("{}/{}", r.successes, r.episodes)
                }),
                cell(row.grasp.as_ref(), rate_text),
                cell(row.grasp.as_ref(), |r| {
                    format!("{}/{}", r.successes, r.episodes)
                }),
            ]
        })
        .collect();
    out.push_str(&table(
        &["  SUITE", "SUCCESS", "EPISODES", "GRASP", "EPISODES"],
        &rows,
    ));
    out
}

/// A job's state in lower case without the prefix (`running`).
pub fn state_name(value: i32) -> String {
    let name = JobState::try_from(value)
        .map(|state| state.as_str_name())
        .unwrap_or("JOB_STATE_UNKNOWN");
    name.trim_start_matches("JOB_STATE_").to_ascii_lowercase()
}

/// `step/total` or just `step` when the total is unknown.
pub fn progress_text(job: &Job) -> String {
    let Some(progress) = &job.progress else {
        return "-".into();
    };
    if progress.total_steps > 0 {
        format!("{}/{}", progress.step, progress.total_steps)
    } else {
        progress.step.to_string()
    }
}

/// Losses of a job's latest progress, `loss/act=0.123 loss/geo=…`, loss names first.
pub fn losses_text(job: &Job) -> String {
    let Some(progress) = &job.progress else {
        return String::new();
    };
    let mut names: Vec<&String> = progress
        .latest_metrics
        .keys()
        .filter(|name| name.starts_with("loss"))
        .collect();
    names.sort();
    let parts: Vec<String> = names
        .iter()
        .map(|name| format!("{name}={}", number(progress.latest_metrics[*name])))
        .collect();
    parts.join(" ")
}

/// A compact number: 4 significant digits, scientific when tiny or huge.
pub fn number(value: f64) -> String {
    if value == 0.0 || !value.is_finite() {
        return value.to_string();
    }
    let magnitude = value.abs();
    if !(1e-3..1e5).contains(&magnitude) {
        format!("{value:.3e}")
    } else {
        format!("{value:.4}")
    }
}

/// Renders rows as left-aligned columns under a header.
pub fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.len()).collect();
    for row in rows {
        for (index, cell) in row.iter().enumerate() {
            widths[index] = widths[index].max(cell.chars().count());
        }
    }
    let mut out = String::new();
    let mut line = |cells: Vec<&str>| {
        let padded: Vec<String> = cells
            .iter()
            .enumerate()
            .map(|(index, cell)| format!("{cell:<width$}", width = widths[index]))
            .collect();
        let _ = writeln!(out, "{}", padded.join("  ").trim_end());
    };
    line(header.to_vec());
    for row in rows {
        line(row.iter().map(String::as_str).collect());
    }
    out
}

/// The jobs table of `sgwam list`.
pub fn jobs_table(jobs: &[Job]) -> String {
    let rows: Vec<Vec<String>> = jobs
        .iter()
        .map(|job| {
            let spec = job.spec.clone().unwrap_or_default();
            vec![
                job.job_id.clone(),
                spec.name,
                state_name(job.state),
                spec.priority.to_string(),
                spec.world_size.unwrap_or(1).to_string(),
                progress_text(job),
                losses_text(job),
            ]
        })
        .collect();
    table(
        &["ID", "NAME", "STATE", "PRIO", "RANKS", "STEP", "LOSSES"],
        &rows,
    )
}

/// A per-series summary of a GetMetrics answer.
pub fn series_table(series: &[MetricSeries]) -> String {
    let rows: Vec<Vec<String>> = series
        .iter()
        .map(|s| {
            let values = s.points.iter().map(|p| p.value).filter(|v| !v.is_nan());
            let min = values.clone().fold(f64::INFINITY, f64::min);
            let max = values.fold(f64::NEG_INFINITY, f64::max);
            let last = s
                .points
                .last()
                .map(|p| number(p.value))
                .unwrap_or_else(|| "-".into());
            let first_step = s
                .points
                .first()
                .map(|p| p.step.to_string())
                .unwrap_or_else(|| "-".into());
            let shown = if s.downsampled {
                format!("{} of {}", s.points.len(), s.points_in_range)
            } else {
                s.points.len().to_string()
            };
            let range = |v: f64| if v.is_finite() { number(v) } else { "-".into() };
            vec![
                s.name.clone(),
                shown,
                first_step,
                s.last_step.to_string(),
                last,
                range(min),
                range(max),
            ]
        })
        .collect();
    table(
        &["NAME", "POINTS", "FIRST", "LAST STEP", "LAST", "MIN", "MAX"],
        &rows,
    )
}

/// Every point of a GetMetrics answer as CSV (long format).
pub fn series_csv(series: &[MetricSeries]) -> String {
    let mut out = String::from("name,step,value,run_id,wall_time_unix_ms\n");
    for s in series {
        for p in &s.points {
            let _ = writeln!(
                out,
                "{},{},{},{},{}",
                csv_field(&s.name),
                p.step,
                p.value,
                p.run_id,
                p.wall_time_unix_ms
            );
        }
    }
    out
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The table of `sgwam checkpoints`.
pub fn checkpoints_table(checkpoints: &[CheckpointRecord]) -> String {
    let rows: Vec<Vec<String>> = checkpoints
        .iter()
        .map(|c| {
            let mut metrics: Vec<String> = c
                .metrics
                .iter()
                .map(|(name, value)| format!("{name}={}", number(*value)))
                .collect();
            metrics.sort();
            vec![
                c.step.to_string(),
                c.run_id.to_string(),
                c.uri.clone(),
                metrics.join(" "),
            ]
        })
        .collect();
    table(&["STEP", "RUN", "URI", "METRICS"], &rows)
}

#[cfg(test)]
mod tests {
    use sgwam_proto::v1::SeriesPoint;

    use super::*;

    #[test]
    fn table_aligns_columns() {
        let text = table(&["A", "BB"], &[vec!["xxx".into(), "y".into()]]);
        assert_eq!(text, "A    BB\nxxx  y\n");
    }

    #[test]
    fn csv_has_one_line_per_point() {
        let series = MetricSeries {
            name: "loss,act".into(),
            points: vec![SeriesPoint {
                step: 1,
                value: 0.5,
                run_id: 0,
                wall_time_unix_ms: 9,
            }],
            ..Default::default()
        };
        assert_eq!(
            series_csv(&[series]),
            "name,step,value,run_id,wall_time_unix_ms\n\"loss,act\",1,0.5,0,9\n"
        );
    }

    #[test]
    fn the_evaluation_block_has_a_row_per_suite_with_intervals() {
        use sgwam_proto::v1::SuiteEvaluation;
        let rate = |successes, episodes, low, high| EvaluationRate {
            successes,
            episodes,
            rate: f64::from(successes) / f64::from(episodes),
            low,
            high,
        };
        let evaluation = EvaluationResult {
            state: EvaluationState::Done as i32,
            checkpoint_step: 8,
            checkpoint_uri: "file:///out/step-00000008".into(),
            suites: vec![
                SuiteEvaluation {
                    suite: "spatial".into(),
                    success: Some(rate(3, 8, 0.137, 0.694)),
                    grasp: Some(rate(8, 8, 0.676, 1.0)),
                },
                SuiteEvaluation {
                    suite: "all".into(),
                    success: Some(rate(3, 8, 0.137, 0.694)),
                    grasp: Some(rate(8, 8, 0.676, 1.0)),
                },
            ],
            ..Default::default()
        };
        let text = evaluation_text(&evaluation);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "evaluation done (step 8, file:///out/step-00000008)"
        );
        assert!(lines[1].trim_start().starts_with("SUITE"), "{text}");
        assert_eq!(
            lines[2].split_whitespace().collect::<Vec<_>>(),
            [
                "spatial", "37.5%", "[13.7,", "69.4]", "3/8", "100.0%", "[67.6,", "100.0]", "8/8"
            ]
        );
        assert_eq!(
            suite_success_cell(Some(&evaluation), "all"),
            "37.5% [13.7, 69.4]"
        );
        let pending = EvaluationResult {
            state: EvaluationState::Pending as i32,
            ..Default::default()
        };
        assert_eq!(suite_success_cell(Some(&pending), "spatial"), "pending");
        assert_eq!(suite_success_cell(None, "spatial"), "-");
    }

    #[test]
    fn numbers_are_compact() {
        assert_eq!(number(0.123456), "0.1235");
        assert_eq!(number(1e-5), "1.000e-5");
        assert_eq!(state_name(JobState::Running as i32), "running");
    }
}
