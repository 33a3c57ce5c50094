//! A sweep on the demo setting, end to end on loopback: the real coordinator and two real
//! CPU workers train the tiny SG-WAM on generated demonstrations for every trial of
//! n_dynamics_tokens {1, 4, 8, 16} x lambda_pred {0, 0.1}; the sweep is submitted with
//! `sgwam sweep submit` and its table is read with `sgwam sweep show`.
//!
//! The table is checked against what the trials really did: each row's values against the
//! grid, its best and final losses against the job's own curve (GetMetrics), its rank against
//! the order of the best losses, and the values against the trainer itself: the checkpoint of
//! every trial holds `n_dynamics_tokens` dynamics tokens, and its total loss is
//! `L_act + 0.1 L_geo + lambda_pred L_pred` with the trial's lambda_pred.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use sgwam_proto::v1::{
    GetMetricsRequest, GetSweepRequest, JobState, ListCheckpointsRequest, Sweep, SweepState,
};
use sgwam_tests::cluster::{Cluster, SweepClient};

const TOKENS: [u32; 4] = [1, 4, 8, 16];
const LAMBDA_PRED: [f64; 2] = [0.0, 0.1];
const STEPS: u64 = 4;

fn sweep_file(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("tokens_x_lambda_pred.yaml");
    let text = format!(
        "name: demo-tokens-x-lambda-pred\n\
         method: grid\n\
         parameters:\n  \
           - path: n_dynamics_tokens\n    values: [1, 4, 8, 16]\n  \
           - path: lambda_pred\n    values: [0, 0.1]\n\
         max_concurrent_trials: 2\n\
         objective_metric: loss/total\n\
         base:\n  \
           name: demo\n  world_size: 1\n  device: cpu\n  checkpoint_every: 0\n  \
           training:\n    backbone_preset: tiny\n    lambda_geo: 0.1\n    \
           total_steps: {STEPS}\n    warmup_steps: 1\n    batch_size: 2\n    seed: 0\n"
    );
    std::fs::write(&path, text).unwrap();
    path
}

async fn get_sweep(client: &mut SweepClient, sweep_id: &str) -> Sweep {
    client
        .get_sweep(GetSweepRequest {
            sweep_id: sweep_id.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap()
}

/// The rows of `sgwam sweep show` under its TRIAL header, as cells (columns are separated by
/// at least two spaces; no cell holds two spaces).
fn table_rows(text: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let lines: Vec<&str> = text.lines().collect();
    let start = lines
        .iter()
        .position(|line| line.starts_with("TRIAL"))
        .unwrap_or_else(|| panic!("no table in:\n{text}"));
    let split = |line: &str| -> Vec<String> {
        line.split("  ")
            .map(str::trim)
            .filter(|cell| !cell.is_empty())
            .map(String::from)
            .collect()
    };
    let header = split(lines[start]);
    let rows = lines[start + 1..].iter().map(|line| split(line)).collect();
    (header, rows)
}

/// The CLI's number format (4 significant digits), as the table prints them.
fn cli_number(value: f64) -> String {
    let magnitude = value.abs();
    if value == 0.0 || !value.is_finite() {
        value.to_string()
    } else if !(1e-3..1e5).contains(&magnitude) {
        format!("{value:.3e}")
    } else {
        format!("{value:.4}")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_count_by_lambda_pred_sweep_runs_to_the_end_and_its_table_is_right() {
    let started = Instant::now();
    let mut cluster = Cluster::with_workers("sweep-cluster", 2);
    let mut sweeps = cluster.sweeps().await;
    let mut jobs = cluster.jobs().await;

    let submitted = cluster.sgwam(&[
        "sweep",
        "submit",
        sweep_file(&cluster.dir).to_str().unwrap(),
    ]);
    let sweep_id = submitted
        .strip_prefix("submitted sweep ")
        .and_then(|rest| rest.split_whitespace().next())
        .unwrap_or_else(|| panic!("unexpected submit output: {submitted}"))
        .to_string();
    assert!(
        submitted.contains("8 trials over n_dynamics_tokens, lambda_pred, 2 launched"),
        "{submitted}"
    );

    let deadline = Instant::now() + Duration::from_secs(600);
    let sweep = loop {
        let sweep = get_sweep(&mut sweeps, &sweep_id).await;
        if sweep.state != SweepState::Running as i32 {
            break sweep;
        }
        let unfinished = sweep
            .trials
            .iter()
            .filter(|t| !t.job_id.is_empty())
            .filter(|t| {
                !matches!(
                    JobState::try_from(t.state),
                    Ok(JobState::Succeeded | JobState::Failed | JobState::Cancelled)
                )
            })
            .count();
        assert!(
            unfinished <= 2,
            "more than max_concurrent_trials at once: {sweep:?}"
        );
        assert!(
            Instant::now() < deadline,
            "sweep stuck (logs in {}): {sweep:?}",
            cluster.dir.display()
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    let ran_for = started.elapsed();
    assert_eq!(sweep.state, SweepState::Completed as i32, "{sweep:?}");
    assert_eq!(sweep.trials.len(), 8);

    // What each trial really did, from its job's curves and checkpoint.
    let mut best_by_trial = HashMap::new();
    let mut final_by_trial = HashMap::new();
    for trial in &sweep.trials {
        assert_eq!(
            JobState::try_from(trial.state),
            Ok(JobState::Succeeded),
            "trial {} (logs in {})",
            trial.trial_index,
            cluster.dir.display()
        );
        let index = trial.trial_index as usize;
        let (tokens, lambda_pred) = (TOKENS[index / 2], LAMBDA_PRED[index % 2]);
        assert_eq!(trial.values["n_dynamics_tokens"], tokens.to_string());
        assert_eq!(
            trial.values["lambda_pred"].parse::<f64>().unwrap(),
            lambda_pred
        );
        let series = jobs
            .get_metrics(GetMetricsRequest {
                job_id: trial.job_id.clone(),
                names: vec![
                    "loss/total".into(),
                    "loss/act".into(),
                    "loss/geo".into(),
                    "loss/pred".into(),
                ],
                max_points: 1000,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .series;
        let curve = |name: &str| -> Vec<f64> {
            let s = series.iter().find(|s| s.name == name).unwrap();
            assert_eq!(s.points.len() as u64, STEPS, "{name} of trial {index}");
            s.points.iter().map(|p| p.value).collect()
        };
        let (total, act, geo, pred) = (
            curve("loss/total"),
            curve("loss/act"),
            curve("loss/geo"),
            curve("loss/pred"),
        );
        let best = total.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(trial.best_objective, Some(best), "trial {index}");
        assert_eq!(trial.final_metrics["loss/total"], total[total.len() - 1]);
        assert_eq!((trial.step, trial.total_steps), (STEPS, STEPS));
        // The trainer used the trial's lambda_pred: total = act + 0.1 geo + lambda_pred pred.
        for step in 0..total.len() {
            let expected = act[step] + 0.1 * geo[step] + lambda_pred * pred[step];
            assert!(
                (total[step] - expected).abs() <= 1e-5 * expected.abs().max(1.0),
                "trial {index} step {}: total {} != {expected}",
                step + 1,
                total[step]
            );
        }
        // ... and its n_dynamics_tokens: the checkpoint holds that many tokens.
        let checkpoints = jobs
            .list_checkpoints(ListCheckpointsRequest {
                job_id: trial.job_id.clone(),
                run_id: None,
            })
            .await
            .unwrap()
            .into_inner()
            .checkpoints;
        let last = checkpoints.last().expect("a final checkpoint");
        assert_eq!(last.step, STEPS);
        let dir = Path::new(last.uri.strip_prefix("file://").unwrap());
        let online = sgwam_tests::read_tensors(&dir.join("online.safetensors")).unwrap();
        assert_eq!(
            online["dynamics_tokens"].size()[0],
            i64::from(tokens),
            "trial {index}'s checkpoint"
        );
        best_by_trial.insert(trial.trial_index.to_string(), best);
        final_by_trial.insert(trial.trial_index.to_string(), total[total.len() - 1]);
    }
    let mut ranked: Vec<(&String, &f64)> = best_by_trial.iter().collect();
    ranked.sort_by(|a, b| a.1.total_cmp(b.1));

    // The table `sgwam sweep show` prints.
    let shown = cluster.sgwam(&["sweep", "show", &sweep_id]);
    println!("{shown}");
    assert!(shown.contains("state      completed"), "{shown}");
    assert!(
        shown.contains("trials     8 (8 ended, at most 2 at once)"),
        "{shown}"
    );
    let (header, rows) = table_rows(&shown);
    let column = |name: &str| {
        header
            .iter()
            .position(|cell| cell == name)
            .unwrap_or_else(|| panic!("no {name} column in {header:?}"))
    };
    assert_eq!(rows.len(), 8, "{shown}");
    for row in &rows {
        let trial = &sweep.trials[row[column("TRIAL")].parse::<usize>().unwrap()];
        let index = trial.trial_index as usize;
        assert_eq!(row[column("JOB")], trial.job_id);
        assert_eq!(row[column("STATE")], "succeeded");
        assert_eq!(
            row[column("n_dynamics_tokens")],
            TOKENS[index / 2].to_string()
        );
        assert_eq!(
            row[column("lambda_pred")].parse::<f64>().unwrap(),
            LAMBDA_PRED[index % 2]
        );
        assert_eq!(row[column("STEP")], format!("{STEPS}/{STEPS}"));
        let key = trial.trial_index.to_string();
        assert_eq!(
            row[column("BEST loss/total")],
            cli_number(best_by_trial[&key])
        );
        assert_eq!(
            row[column("FINAL loss/total")],
            cli_number(final_by_trial[&key])
        );
        let rank = ranked.iter().position(|(trial, _)| **trial == key).unwrap() + 1;
        assert_eq!(row[column("RANK")], rank.to_string(), "trial {key}");
    }

    // `sgwam sweep wait` on the ended sweep: status 0 (completed, no trial failed), and its
    // document holds the same trials, values, ranks and best objectives.
    let waited = cluster.sgwam_output(&["sweep", "wait", &sweep_id, "--json"]);
    assert_eq!(waited.status.code(), Some(0), "{waited:?}");
    let document: serde_json::Value = serde_json::from_slice(&waited.stdout).unwrap();
    assert_eq!(document["state"], "completed");
    assert_eq!(document["objective_metric"], "loss/total");
    let trials = document["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 8);
    for trial in trials {
        let index = trial["trial_index"].as_u64().unwrap() as usize;
        let key = index.to_string();
        assert_eq!(trial["state"], "succeeded");
        assert_eq!(trial["values"]["n_dynamics_tokens"], TOKENS[index / 2]);
        assert_eq!(trial["values"]["lambda_pred"], LAMBDA_PRED[index % 2]);
        // To the last bit but one: serde_json's default float parsing may round it.
        let best = trial["best_objective"].as_f64().unwrap();
        assert!(
            (best - best_by_trial[&key]).abs() <= 1e-15 * best.abs(),
            "trial {key}: {best} != {}",
            best_by_trial[&key]
        );
        let rank = ranked.iter().position(|(trial, _)| **trial == key).unwrap() + 1;
        assert_eq!(trial["rank"], rank, "trial {key}");
    }

    // The CSV export carries the same trials.
    let csv = cluster.sgwam(&["sweep", "export", &sweep_id]);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 9, "{csv}");
    assert!(lines[0].starts_with("trial_index,job_id,state,n_dynamics_tokens,lambda_pred,step,total_steps,best loss/total"), "{}", lines[0]);
    for (index, line) in lines[1..].iter().enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells[0], index.to_string());
        assert_eq!(cells[3], TOKENS[index / 2].to_string());
        assert_eq!(
            cells[7].parse::<f64>().unwrap(),
            best_by_trial[&index.to_string()]
        );
    }
    println!(
        "sweep of 8 trials x {STEPS} steps on 2 CPU workers: {:.1} s from start to COMPLETED",
        ran_for.as_secs_f64()
    );
}
