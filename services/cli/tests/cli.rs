//! The `sgwam` binary against an in-process coordinator (no workers, so jobs stay queued until
//! cancelled): every `--json` document parses and says what the coordinator holds, `wait` and
//! `sweep wait` exit with the outcome's status (cancelled, timed out), the old `--addr` and
//! `status` names still work, and a closed standard output ends the command quietly with
//! status 0. The succeeded status is checked on a real cluster (tests/tests/integration/cluster.rs).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;
use sgwam_coordinator::{CoordinatorConfig, RunningCoordinator, start};

const TOKEN: &str = "cli-test-token";

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

async fn coordinator(dir: &Path) -> RunningCoordinator {
    let config = CoordinatorConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: None,
        database_url: "sqlite::memory:".into(),
        auth_token: Some(TOKEN.into()),
        schedule_interval_ms: 100,
        output_root: dir.join("out").display().to_string(),
        ..CoordinatorConfig::default()
    };
    start(&config).await.unwrap()
}

/// `sgwam --coordinator <running> args...`, run to its end off the runtime's threads.
async fn sgwam(running: &RunningCoordinator, args: &[&str]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_sgwam"));
    command
        .arg("--coordinator")
        .arg(format!("http://{}", running.grpc_addr))
        .args(args)
        .env("SGWAM_AUTH_TOKEN", TOKEN)
        .env_remove("SGWAM_ADDR");
    tokio::task::spawn_blocking(move || command.output().unwrap())
        .await
        .unwrap()
}

/// The one JSON document a successful command printed.
fn document(output: &Output) -> Value {
    assert!(
        output.status.success(),
        "{}: {}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap_or_else(|error| {
        panic!(
            "not one JSON document ({error}):\n{}",
            String::from_utf8_lossy(&output.stdout)
        )
    })
}

fn job_file(dir: &Path) -> PathBuf {
    let path = dir.join("job.yaml");
    std::fs::write(
        &path,
        "name: cli-json\nworld_size: 1\ndevice: cpu\ntraining:\n  total_steps: 4\n  \
         warmup_steps: 1\n  batch_size: 2\n",
    )
    .unwrap();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_commands_print_json_and_wait_exits_with_the_outcome() {
    let dir = scratch().join("jobs");
    std::fs::create_dir_all(&dir).unwrap();
    let running = coordinator(&dir).await;
    let file = job_file(&dir);

    let submitted = document(&sgwam(&running, &["submit", file.to_str().unwrap(), "--json"]).await);
    let job_id = submitted["job_id"].as_str().unwrap().to_string();
    assert_eq!(submitted["name"], "cli-json");
    assert_eq!(submitted["state"], "queued");
    assert_eq!(submitted["spec"]["training"]["total_steps"], 4);

    let got = document(&sgwam(&running, &["get", &job_id, "--json"]).await);
    assert_eq!(got["job_id"], job_id.as_str());
    assert_eq!(got["state"], "queued");
    assert_eq!(got["world_size"], 1);
    assert_eq!(got["progress"]["step"], 0);
    // `status` is the same command.
    let status = document(&sgwam(&running, &["status", &job_id, "--json"]).await);
    assert_eq!(status["job_id"], job_id.as_str());

    let listed = document(&sgwam(&running, &["list", "--json"]).await);
    let ids: Vec<&str> = listed["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|job| job["job_id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, [job_id.as_str()]);
    assert_eq!(listed["next_page_token"], Value::Null);
    let only_running = document(&sgwam(&running, &["list", "--state", "running", "--json"]).await);
    assert_eq!(only_running["jobs"], serde_json::json!([]));

    let checkpoints = document(&sgwam(&running, &["checkpoints", &job_id, "--json"]).await);
    assert_eq!(checkpoints["job_id"], job_id.as_str());
    assert_eq!(checkpoints["checkpoints"], serde_json::json!([]));
    let metrics = document(&sgwam(&running, &["metrics", &job_id, "--json"]).await);
    assert_eq!(metrics["series"], serde_json::json!([]));

    // No worker: the wait runs out (status 5) and prints the job as it is.
    let timed_out = sgwam(
        &running,
        &[
            "wait",
            &job_id,
            "--timeout",
            "0.5",
            "--interval",
            "0.1",
            "--json",
        ],
    )
    .await;
    assert_eq!(timed_out.status.code(), Some(5), "{timed_out:?}");
    let state: Value = serde_json::from_slice(&timed_out.stdout).unwrap();
    assert_eq!(state["state"], "queued");

    let cancelled = document(
        &sgwam(
            &running,
            &["cancel", &job_id, "--reason", "cli test", "--json"],
        )
        .await,
    );
    assert_eq!(cancelled["state"], "cancelled");
    let waited = sgwam(&running, &["wait", &job_id, "--json"]).await;
    assert_eq!(waited.status.code(), Some(4), "{waited:?}");
    let state: Value = serde_json::from_slice(&waited.stdout).unwrap();
    assert_eq!(state["state"], "cancelled");
    assert_eq!(state["failure_reason"], "cli test");
    // Without --json: one line saying how it ended.
    let waited = sgwam(&running, &["wait", &job_id]).await;
    assert_eq!(waited.status.code(), Some(4));
    let line = String::from_utf8(waited.stdout).unwrap();
    assert!(
        line.starts_with(&format!("job {job_id} cancelled at step")),
        "{line}"
    );

    // An unknown job is an error (status 1) that names the coordinator's answer.
    let unknown = sgwam(&running, &["wait", "999"]).await;
    assert_eq!(unknown.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&unknown.stderr).contains("NotFound"),
        "{unknown:?}"
    );
    running.shutdown().await.unwrap();
}

fn sweep_file(dir: &Path) -> PathBuf {
    let path = dir.join("sweep.yaml");
    std::fs::write(
        &path,
        "name: cli-sweep\nmethod: grid\nparameters:\n  - path: n_dynamics_tokens\n    \
         values: [1, 4]\nmax_concurrent_trials: 1\nbase:\n  name: base\n  device: cpu\n  \
         training:\n    total_steps: 4\n    warmup_steps: 1\n    batch_size: 2\n",
    )
    .unwrap();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweep_commands_print_json_and_sweep_wait_exits_with_the_outcome() {
    let dir = scratch().join("sweeps");
    std::fs::create_dir_all(&dir).unwrap();
    let running = coordinator(&dir).await;
    let file = sweep_file(&dir);

    let submitted = document(
        &sgwam(
            &running,
            &["sweep", "submit", file.to_str().unwrap(), "--json"],
        )
        .await,
    );
    let sweep_id = submitted["sweep_id"].as_str().unwrap().to_string();
    assert_eq!(submitted["name"], "cli-sweep");
    assert_eq!(submitted["state"], "running");
    assert_eq!(
        submitted["parameters"],
        serde_json::json!(["n_dynamics_tokens"])
    );
    let trials = submitted["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 2);
    assert_eq!(trials[0]["values"]["n_dynamics_tokens"], 1);
    assert_eq!(trials[1]["values"]["n_dynamics_tokens"], 4);
    // One at a time: the first trial is a job, the second is not launched yet.
    assert!(trials[0]["job_id"].is_string(), "{submitted}");
    assert_eq!(trials[1]["job_id"], Value::Null);

    let shown = document(&sgwam(&running, &["sweep", "show", &sweep_id, "--json"]).await);
    assert_eq!(shown["sweep_id"], sweep_id.as_str());
    assert_eq!(shown["objective_metric"], "loss/total");
    assert_eq!(shown["spec"]["max_concurrent_trials"], 1);
    let listed = document(&sgwam(&running, &["sweep", "list", "--json"]).await);
    assert_eq!(listed["sweeps"][0]["sweep_id"], sweep_id.as_str());

    let timed_out = sgwam(&running, &["sweep", "wait", &sweep_id, "--timeout", "0.3"]).await;
    assert_eq!(timed_out.status.code(), Some(5), "{timed_out:?}");
    let cancelled = document(&sgwam(&running, &["sweep", "cancel", &sweep_id, "--json"]).await);
    assert_eq!(cancelled["state"], "cancelled");
    let waited = sgwam(&running, &["sweep", "wait", &sweep_id, "--json"]).await;
    assert_eq!(waited.status.code(), Some(4), "{waited:?}");
    let state: Value = serde_json::from_slice(&waited.stdout).unwrap();
    assert_eq!(state["state"], "cancelled");
    running.shutdown().await.unwrap();
}

/// Runs `sgwam args...` with standard output a pipe whose reader is already closed, as
/// `sgwam ... | head -c1` leaves it once head has its byte.
async fn with_closed_stdout(running: &RunningCoordinator, args: &[&str]) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let mut command = Command::new(env!("CARGO_BIN_EXE_sgwam"));
    command
        .arg("--addr")
        .arg(format!("http://{}", running.grpc_addr))
        .args(args)
        .env("SGWAM_AUTH_TOKEN", TOKEN)
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped());
    tokio::task::spawn_blocking(move || command.output().unwrap())
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_closed_standard_output_ends_a_command_quietly() {
    let dir = scratch().join("pipe");
    std::fs::create_dir_all(&dir).unwrap();
    let running = coordinator(&dir).await;
    let file = job_file(&dir);
    let submitted = document(&sgwam(&running, &["submit", file.to_str().unwrap(), "--json"]).await);
    let job_id = submitted["job_id"].as_str().unwrap().to_string();
    for args in [
        vec!["list"],
        vec!["get", &job_id],
        vec!["get", &job_id, "--json"],
        vec!["sweep", "list"],
    ] {
        let output = with_closed_stdout(&running, &args).await;
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(0), "{args:?}: {stderr}");
        assert!(stderr.is_empty(), "{args:?} wrote to stderr: {stderr}");
    }
    running.shutdown().await.unwrap();
}
