//! A cluster on loopback: the real `sgwam-coordinator` and two `sgwam-worker` processes, driven
//! by the real `sgwam` CLI and a gRPC client. A job submitted with `sgwam submit --json` trains
//! and succeeds (`sgwam wait` exits 0) with its metrics and checkpoints visible through the API
//! and the CLI's `--json` documents; a second job is cancelled, the cancel reaches its workers
//! and `sgwam wait` exits with the cancelled status; a CLI whose standard output is closed
//! exits quietly.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sgwam_proto::v1::{GetMetricsRequest, JobState, ListCheckpointsRequest};
use sgwam_tests::cluster::{Cluster, TOKEN, binary, terminal, wait_for};

/// A job file for `sgwam submit`: two CPU ranks of the default (tiny) model.
fn job_file(dir: &Path, name: &str, steps: u64, checkpoint_every: u64) -> PathBuf {
    let path = dir.join(format!("{name}.yaml"));
    std::fs::write(
        &path,
        format!(
            "name: {name}\nworld_size: 2\ndevice: cpu\ncheckpoint_every: {checkpoint_every}\n\
             training:\n  total_steps: {steps}\n  warmup_steps: 2\n  batch_size: 2\n"
        ),
    )
    .unwrap();
    path
}

/// `sgwam args...` with its standard output a pipe whose reader is gone (`| head -c1` once
/// head has its byte): the status and standard error.
fn sgwam_into_closed_pipe(cluster: &Cluster, args: &[&str]) -> (Option<i32>, String) {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let output = Command::new(binary("sgwam"))
        .arg("--coordinator")
        .arg(&cluster.address)
        .args(args)
        .env("SGWAM_AUTH_TOKEN", TOKEN)
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    (
        output.status.code(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_trains_on_two_workers_and_a_cancel_reaches_them() {
    let mut cluster = Cluster::with_workers("cluster", 2);
    let mut client = cluster.jobs().await;

    let file = job_file(&cluster.dir, "train", 8, 4);
    let submitted = cluster.sgwam_json(&["submit", file.to_str().unwrap()]);
    let job_id = submitted["job_id"].as_str().unwrap().to_string();
    assert_eq!(submitted["state"], "queued", "{submitted}");
    assert_eq!(submitted["world_size"], 2);
    // `sgwam wait` returns once the job has ended, with status 0 for SUCCEEDED.
    let waited = cluster.sgwam_output(&["wait", &job_id, "--timeout", "600", "--json"]);
    assert_eq!(
        waited.status.code(),
        Some(0),
        "{} (logs in {})",
        String::from_utf8_lossy(&waited.stdout),
        cluster.dir.display()
    );
    let ended: serde_json::Value = serde_json::from_slice(&waited.stdout).unwrap();
    assert_eq!(ended["state"], "succeeded");
    let finished = wait_for(
        &mut client,
        &job_id,
        Duration::from_secs(10),
        &cluster.dir,
        terminal,
    )
    .await;
    assert_eq!(
        JobState::try_from(finished.state),
        Ok(JobState::Succeeded),
        "reason: {} (logs in {})",
        finished.failure_reason,
        cluster.dir.display()
    );
    assert_eq!(finished.worker_ids.len(), 2);
    let got = cluster.sgwam_json(&["get", &job_id]);
    assert_eq!(got["state"], "succeeded");
    assert_eq!(got["progress"]["step"], 8);
    assert_eq!(got["progress"]["total_steps"], 8);
    let mut workers: Vec<&str> = got["worker_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap())
        .collect();
    workers.sort();
    assert_eq!(workers, ["worker-0", "worker-1"]);

    let metrics = client
        .get_metrics(GetMetricsRequest {
            job_id: job_id.clone(),
            max_points: 1000,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .series;
    let names: Vec<&str> = metrics.iter().map(|s| s.name.as_str()).collect();
    for name in [
        "loss/act",
        "loss/geo",
        "loss/pred",
        "loss/total",
        "grad_norm",
        "lr/vlm",
    ] {
        assert!(names.contains(&name), "no {name} series in {names:?}");
    }
    let act = metrics.iter().find(|s| s.name == "loss/act").unwrap();
    assert_eq!(
        act.points.iter().map(|p| p.step).collect::<Vec<_>>(),
        (1..=8).collect::<Vec<_>>()
    );
    // The CLI's document holds the same points.
    let cli_metrics = cluster.sgwam_json(&["metrics", &job_id, "--names", "loss/act"]);
    let series = &cli_metrics["series"][0];
    assert_eq!(series["name"], "loss/act");
    assert_eq!(
        series["steps"],
        serde_json::json!((1..=8).collect::<Vec<u64>>())
    );
    // serde_json's default float parsing may round the last bit; the printed text is exact.
    let printed: Vec<f64> = series["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(printed.len(), act.points.len());
    for (printed, point) in printed.iter().zip(&act.points) {
        assert!(
            (printed - point.value).abs() <= 1e-15 * point.value.abs(),
            "step {}: {printed} != {}",
            point.step,
            point.value
        );
    }

    let checkpoints = client
        .list_checkpoints(ListCheckpointsRequest {
            job_id: job_id.clone(),
            run_id: None,
        })
        .await
        .unwrap()
        .into_inner()
        .checkpoints;
    assert_eq!(
        checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(),
        vec![4, 8]
    );
    for record in &checkpoints {
        let dir = record
            .uri
            .strip_prefix("file://")
            .expect("a local checkpoint");
        let checkpoint = sgwam_trainer::checkpoint::read_checkpoint(Path::new(dir)).unwrap();
        assert!(checkpoint.manifest.files.contains_key("ema.safetensors"));
        assert!(checkpoint.manifest.files.contains_key("online.safetensors"));
    }
    let cli_checkpoints = cluster.sgwam_json(&["checkpoints", &job_id]);
    let uris: Vec<&str> = cli_checkpoints["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["uri"].as_str().unwrap())
        .collect();
    assert_eq!(
        uris,
        checkpoints
            .iter()
            .map(|c| c.uri.as_str())
            .collect::<Vec<_>>()
    );

    // A reader that closes the pipe early is not an error: status 0, nothing on stderr.
    for args in [
        vec!["metrics", job_id.as_str()],
        vec!["metrics", job_id.as_str(), "--csv"],
        vec!["get", job_id.as_str(), "--json"],
    ] {
        let (status, stderr) = sgwam_into_closed_pipe(&cluster, &args);
        assert_eq!(status, Some(0), "sgwam {args:?}: {stderr}");
        assert!(stderr.is_empty(), "sgwam {args:?} wrote: {stderr}");
    }

    // A long job, cancelled while it runs: both workers stop and the job ends CANCELLED.
    let file = job_file(&cluster.dir, "long", 100_000, 0);
    let long = cluster.sgwam_json(&["submit", file.to_str().unwrap()]);
    let long_id = long["job_id"].as_str().unwrap().to_string();
    wait_for(
        &mut client,
        &long_id,
        Duration::from_secs(300),
        &cluster.dir,
        |j| j.progress.as_ref().is_some_and(|p| p.step >= 1),
    )
    .await;
    // Still running: the wait runs out with status 5.
    let timed_out = cluster.sgwam_output(&["wait", &long_id, "--timeout", "0.5"]);
    assert_eq!(timed_out.status.code(), Some(5), "{timed_out:?}");
    let cancelled_at = Instant::now();
    let cancelled = cluster.sgwam_json(&["cancel", &long_id, "--reason", "test"]);
    assert_eq!(cancelled["job_id"], long_id.as_str());
    let waited = cluster.sgwam_output(&["wait", &long_id, "--timeout", "60"]);
    assert_eq!(waited.status.code(), Some(4), "{waited:?}");
    let ended = wait_for(
        &mut client,
        &long_id,
        Duration::from_secs(10),
        &cluster.dir,
        terminal,
    )
    .await;
    assert_eq!(JobState::try_from(ended.state), Ok(JobState::Cancelled));
    // The workers learn it and stop training (they log the stopped run).
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let stopped = (0..2)
            .filter(|rank| {
                std::fs::read_to_string(cluster.dir.join(format!("worker-{rank}.err")))
                    .unwrap_or_default()
                    .contains("run stopped")
            })
            .count();
        if stopped == 2 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the cancel did not reach both workers (logs in {})",
            cluster.dir.display()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    println!(
        "cancel reached both workers in {:.1} s",
        cancelled_at.elapsed().as_secs_f64()
    );
}
