//! Faults on a real cluster on loopback (the coordinator and worker binaries, SIGKILL):
//!
//! - a worker killed at a random step costs one restart from the latest checkpoint, and the
//!   job's final online and EMA parameters (and its loss curve) equal an uninterrupted run's
//!   bit for bit; a disk error fails a job at once with its reason, and so does a store that
//!   does not exist;
//! - a coordinator killed and started again mid-job loses nothing: the workers reconnect and
//!   carry on, and the metric history is whole (one branch, no gaps, no duplicates);
//! - a job that checkpoints to `s3://` (a real S3-compatible server, moto's) and loses its
//!   worker resumes from its S3 checkpoint to the uninterrupted run's parameters, and
//!   retention deletes there; `sgwam-trainer train --out s3://…` stops, resumes and ends the
//!   same way, its metrics file continued on the store.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sgwam_dataset::StoreLocation;
use sgwam_proto::v1::{
    DeviceKind, GetMetricsRequest, JobSpec, JobState, ListCheckpointsRequest, ListJobsRequest,
    SeriesPoint, TrainingConfig,
};
use sgwam_tests::TestStore;
use sgwam_tests::azure::AzuriteServer;
use sgwam_tests::cluster::{Cluster, JobClient, binary, job, submit, terminal, wait_for};
use sgwam_tests::read_tensors;
use sgwam_tests::s3::S3Server;
use sgwam_trainer::checkpoint::CheckpointRoot;

const JOB_TIMEOUT: Duration = Duration::from_secs(600);

fn spec(name: &str, world_size: u32, steps: u64, checkpoint_every: u64) -> JobSpec {
    JobSpec {
        name: name.into(),
        world_size: Some(world_size),
        device: DeviceKind::Cpu as i32,
        checkpoint_every: Some(checkpoint_every),
        training: Some(TrainingConfig {
            total_steps: Some(steps),
            warmup_steps: Some(2),
            batch_size: Some(2),
            seed: Some(7),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The job's visible curve of `name` (one branch across runs).
async fn curve(
    client: &mut JobClient,
    job_id: &str,
    name: &str,
    run_id: Option<u32>,
) -> Vec<SeriesPoint> {
    let request = GetMetricsRequest {
        job_id: job_id.into(),
        names: vec![name.into()],
        run_id,
        max_points: 100_000,
        ..Default::default()
    };
    let mut series = client
        .get_metrics(request)
        .await
        .expect("GetMetrics")
        .into_inner()
        .series;
    series.remove(0).points
}

/// The final checkpoint's directory (the one at `step`, of the job's last run).
async fn final_checkpoint(client: &mut JobClient, job_id: &str, step: u64) -> String {
    let request = ListCheckpointsRequest {
        job_id: job_id.into(),
        run_id: None,
    };
    let records = client
        .list_checkpoints(request)
        .await
        .expect("ListCheckpoints")
        .into_inner()
        .checkpoints;
    let record = records
        .iter()
        .filter(|record| record.step == step)
        .max_by_key(|record| record.run_id)
        .unwrap_or_else(|| panic!("no checkpoint at step {step} in {records:?}"));
    record
        .uri
        .strip_prefix("file://")
        .expect("a local checkpoint")
        .to_string()
}

/// Asserts two checkpoints hold bit-identical tensors in `file`; returns how many.
fn assert_same_tensors(expected: &Path, actual: &Path, file: &str) -> usize {
    let expected = read_tensors(&expected.join(file)).unwrap();
    let actual: HashMap<_, _> = read_tensors(&actual.join(file)).unwrap();
    assert_eq!(expected.len(), actual.len(), "{file}: tensor count");
    for (name, tensor) in &expected {
        let other = actual
            .get(name)
            .unwrap_or_else(|| panic!("{file}: no {name}"));
        assert!(
            tensor.equal(other),
            "{file}: {name} differs from the uninterrupted run"
        );
    }
    expected.len()
}

/// A seed from the clock, printed, so a failing kill step can be replayed with SGWAM_FAULT_SEED.
fn seed() -> u64 {
    let seed = std::env::var("SGWAM_FAULT_SEED")
        .ok()
        .and_then(|text| text.parse().ok())
        .unwrap_or_else(|| {
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    println!("fault seed {seed} (set SGWAM_FAULT_SEED to replay)");
    seed
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_at_a_random_step_costs_a_restart_and_no_parameter_changes() {
    const STEPS: u64 = 12;
    const EVERY: u64 = 2;
    let mut cluster = Cluster::start("kill-worker", 2_000, "  peer_failure_grace_ms: 500");
    for id in ["w-1", "w-2", "w-3"] {
        cluster.start_worker(id);
    }
    let mut client = cluster.jobs().await;
    let logs = cluster.dir.clone();

    // A disk error (the output location is under a regular file) fails a job at once.
    let blocker = cluster.dir.join("a-file");
    std::fs::write(&blocker, b"not a directory").unwrap();
    let mut disk = spec("disk-error", 1, 3, 1);
    disk.output_url = blocker.join("out").display().to_string();
    let disk = submit(&mut client, disk).await;
    let failed = wait_for(&mut client, &disk, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(failed.state, JobState::Failed as i32, "{failed:?}");
    assert_eq!(failed.run_id, 0, "a storage failure is not restarted");
    assert!(
        failed.failure_reason.contains("(storage)")
            && failed.failure_reason.contains("not restarted"),
        "{}",
        failed.failure_reason
    );
    // A job whose demonstration store does not exist fails at once as a storage fault with
    // the store's message; it is not retried.
    let mut missing = spec("missing-store", 1, 4, 2);
    missing.dataset_url = cluster.dir.join("no-such-store").display().to_string();
    missing.training.as_mut().unwrap().geometry_enabled = Some(false);
    let missing = submit(&mut client, missing).await;
    let failed = wait_for(&mut client, &missing, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(failed.state, JobState::Failed as i32, "{failed:?}");
    assert_eq!(failed.run_id, 0, "a missing store is not retried");
    assert!(
        failed.failure_reason.contains("(storage)")
            && failed.failure_reason.contains("no store at"),
        "{}",
        failed.failure_reason
    );

    // The uninterrupted reference.
    let reference = submit(&mut client, spec("reference", 2, STEPS, EVERY)).await;
    let done = wait_for(&mut client, &reference, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(done.state, JobState::Succeeded as i32, "{done:?}");

    // The same job, with one of its ranks SIGKILLed at a random step.
    let seed = seed();
    let kill_at = 3 + seed % (STEPS - 6);
    let killed = submit(&mut client, spec("killed", 2, STEPS, EVERY)).await;
    let kill = kill_a_rank(&mut cluster, &mut client, &killed, kill_at, seed, false).await;
    let back = kill.killed_at.elapsed();
    let done = wait_for(&mut client, &killed, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(
        done.state,
        JobState::Succeeded as i32,
        "{done:?} (logs in {})",
        logs.display()
    );
    assert_eq!(done.run_id, 1, "exactly one restart");
    assert!(!done.worker_ids.contains(&kill.victim));
    let resumed_from = assert_one_branch_equal_to(&mut client, &reference, &killed, &[0, 1]).await;
    assert!(
        resumed_from <= kill.at_step + EVERY,
        "resumed from step {resumed_from}"
    );
    let (online, ema) = assert_same_final_parameters(&mut client, &reference, &killed, STEPS).await;
    println!(
        "worker {} SIGKILLed at step {}: training again {:.1} s later (heartbeat timeout 2.0 s, \
         peer grace 0.5 s), resumed from step {resumed_from}; final online ({online} tensors) and \
         EMA ({ema} tensors) parameters bit-identical to the uninterrupted run",
        kill.victim,
        kill.at_step,
        back.as_secs_f64()
    );

    // Again, with no spare worker left: the job waits in the queue, the checkpoint it would
    // resume from is corrupted meanwhile, and a replacement worker joins. The restarted run
    // finds the checkpoint unreadable (checksum); the next one resumes from the one before it,
    // still bit-identical in the end.
    let corrupted = submit(&mut client, spec("corrupted", 2, STEPS, EVERY)).await;
    let kill_at = 2 * EVERY + 1 + seed / 13 % (STEPS - 2 * EVERY - 3);
    let kill = kill_a_rank(
        &mut cluster,
        &mut client,
        &corrupted,
        kill_at,
        seed / 11,
        true,
    )
    .await;
    let done = wait_for(&mut client, &corrupted, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(
        done.state,
        JobState::Succeeded as i32,
        "{done:?} (logs in {})",
        logs.display()
    );
    assert_eq!(
        done.run_id, 2,
        "one restart for the kill, one for the corrupt checkpoint"
    );
    let resumed_from =
        assert_one_branch_equal_to(&mut client, &reference, &corrupted, &[0, 2]).await;
    let corrupt_step = kill.corrupted.expect("a checkpoint was corrupted");
    assert_eq!(
        resumed_from,
        corrupt_step - EVERY,
        "skipped to the checkpoint before"
    );
    assert_same_final_parameters(&mut client, &reference, &corrupted, STEPS).await;
    println!(
        "worker {} SIGKILLed at step {} and checkpoint {corrupt_step} corrupted: the restart \
         skipped it, resumed from step {resumed_from}, final parameters bit-identical",
        kill.victim, kill.at_step
    );
}

/// What [`kill_a_rank`] did.
struct Kill {
    victim: String,
    at_step: u64,
    killed_at: Instant,
    /// The step of the checkpoint it corrupted, if asked to.
    corrupted: Option<u64>,
}

/// Waits until the job trained `kill_at` steps, SIGKILLs one of its ranks (picked by `seed`),
/// optionally corrupts the latest checkpoint (and starts a replacement worker), and waits
/// until the job trains again.
async fn kill_a_rank(
    cluster: &mut Cluster,
    client: &mut JobClient,
    job_id: &str,
    kill_at: u64,
    seed: u64,
    corrupt: bool,
) -> Kill {
    let logs = cluster.dir.clone();
    let running = wait_for(client, job_id, JOB_TIMEOUT, &logs, |j| {
        j.progress.as_ref().is_some_and(|p| p.step >= kill_at)
    })
    .await;
    let ranks = running.worker_ids.len() as u64;
    let victim = running.worker_ids[(seed / 7 % ranks) as usize].clone();
    let at_step = running.progress.as_ref().map_or(0, |p| p.step);
    cluster.kill_worker(&victim);
    let killed_at = Instant::now();
    let corrupted = if corrupt {
        // Once the job is queued again, the survivor has reported everything it wrote; with
        // no spare worker the job waits there until the replacement below joins.
        let queued = wait_for(client, job_id, JOB_TIMEOUT, &logs, |j| j.run_id >= 1).await;
        assert_eq!(
            queued.state,
            JobState::Queued as i32,
            "no spare: {queued:?}"
        );
        let request = ListCheckpointsRequest {
            job_id: job_id.into(),
            run_id: None,
        };
        let records = client
            .list_checkpoints(request)
            .await
            .unwrap()
            .into_inner()
            .checkpoints;
        let latest = records.last().expect("a checkpoint before the kill");
        let dir = latest.uri.strip_prefix("file://").unwrap();
        corrupt_file(&Path::new(dir).join("online.safetensors"));
        cluster.start_worker("w-4");
        Some(latest.step)
    } else {
        None
    };
    let deadline = Instant::now() + JOB_TIMEOUT;
    loop {
        let job = job(client, job_id).await;
        if job.run_id >= 1
            && !curve(client, job_id, "loss/total", Some(job.run_id))
                .await
                .is_empty()
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the job never trained again (logs in {})",
            logs.display()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Kill {
        victim,
        at_step,
        killed_at,
        corrupted,
    }
}

/// Flips bytes in the middle of a file (its size, and so its header, stay intact).
fn corrupt_file(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let middle = bytes.len() / 2;
    for byte in &mut bytes[middle..middle + 16] {
        *byte ^= 0x5A;
    }
    std::fs::write(path, bytes).unwrap();
}

/// Asserts that `job`'s visible loss curve is one branch over `runs` (each step once, the
/// first run up to the resume step, the last after it) with the very values of
/// `reference`'s; returns the step the last run resumed from.
async fn assert_one_branch_equal_to(
    client: &mut JobClient,
    reference: &str,
    job_id: &str,
    runs: &[u32; 2],
) -> u64 {
    let expected = curve(client, reference, "loss/total", None).await;
    let actual = curve(client, job_id, "loss/total", None).await;
    let steps: Vec<u64> = actual.iter().map(|p| p.step).collect();
    let all: Vec<u64> = expected.iter().map(|p| p.step).collect();
    assert_eq!(steps, all, "every step once");
    let resumed_from = actual
        .iter()
        .find(|p| p.run_id == runs[1])
        .map(|p| p.step - 1)
        .expect("points of the last run");
    for (point, reference_point) in actual.iter().zip(&expected) {
        let run = if point.step > resumed_from {
            runs[1]
        } else {
            runs[0]
        };
        assert_eq!(point.run_id, run, "step {}", point.step);
        assert_eq!(
            point.value.to_bits(),
            reference_point.value.to_bits(),
            "loss at step {} differs",
            point.step
        );
    }
    resumed_from
}

/// Asserts both jobs' final online and EMA tensors are bit-identical; returns their counts.
async fn assert_same_final_parameters(
    client: &mut JobClient,
    reference: &str,
    job_id: &str,
    steps: u64,
) -> (usize, usize) {
    let expected = final_checkpoint(client, reference, steps).await;
    let actual = final_checkpoint(client, job_id, steps).await;
    let (expected, actual) = (Path::new(&expected), Path::new(&actual));
    (
        assert_same_tensors(expected, actual, "online.safetensors"),
        assert_same_tensors(expected, actual, "ema.safetensors"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_coordinator_killed_and_restarted_mid_job_loses_nothing() {
    const STEPS: u64 = 16;
    const EVERY: u64 = 4;
    let mut cluster = Cluster::start("kill-coordinator", 4_000, "");
    for id in ["w-1", "w-2"] {
        cluster.start_worker(id);
    }
    let mut client = cluster.jobs().await;
    let logs = cluster.dir.clone();
    let job_id = submit(&mut client, spec("survives", 2, STEPS, EVERY)).await;
    let running = wait_for(&mut client, &job_id, JOB_TIMEOUT, &logs, |j| {
        j.progress.as_ref().is_some_and(|p| p.step >= 3)
    })
    .await;
    let at_step = running.progress.as_ref().map_or(0, |p| p.step);
    cluster.kill_coordinator();
    let killed_at = Instant::now();
    tokio::time::sleep(Duration::from_millis(1_500)).await;
    cluster.start_coordinator();
    let mut client = cluster.jobs().await;
    let outage = killed_at.elapsed();
    let done = wait_for(&mut client, &job_id, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(
        done.state,
        JobState::Succeeded as i32,
        "{done:?} (logs in {})",
        logs.display()
    );
    assert_eq!(done.run_id, 0, "the workers reconnected and carried on");

    // Whole: every step once, one run, for every series the workers reported.
    let series = client
        .get_metrics(GetMetricsRequest {
            job_id: job_id.clone(),
            max_points: 100_000,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .series;
    assert!(series.len() >= 5, "{series:?}");
    for one in &series {
        let steps: Vec<(u64, u32)> = one.points.iter().map(|p| (p.step, p.run_id)).collect();
        let expected: Vec<(u64, u32)> = (1..=STEPS).map(|s| (s, 0)).collect();
        assert_eq!(
            steps, expected,
            "{}: the history has a gap or a duplicate",
            one.name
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
    // Retention (the default keeps the last 2) deleted the earlier ones, and the listing
    // forgot them: it offers exactly the checkpoints on disk.
    let steps: Vec<u64> = checkpoints.iter().map(|c| c.step).collect();
    assert_eq!(steps, [STEPS - EVERY, STEPS]);
    for checkpoint in &checkpoints {
        let dir = checkpoint.uri.trim_start_matches("file://");
        assert!(
            std::path::Path::new(dir).join("manifest.json").exists(),
            "listed but not on disk: {}",
            checkpoint.uri
        );
    }
    let jobs = client
        .list_jobs(ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(jobs.len(), 1, "no job lost or duplicated");
    let final_job = job(&mut client, &job_id).await;
    assert_eq!(final_job.progress.map(|p| p.step), Some(STEPS));
    println!(
        "coordinator SIGKILLed at step {at_step} and started again after {:.1} s: the job \
         succeeded in its first run with all {} points of each of {} series",
        outage.as_secs_f64(),
        STEPS,
        series.len()
    );
}

/// A root on a test's object-store server, opened in this process.
fn store_root(store: &dyn TestStore, prefix: &str) -> (CheckpointRoot, StoreLocation) {
    let location = StoreLocation::open_with_options(&store.url(prefix), false, &store.options())
        .expect("the server's bucket");
    (CheckpointRoot::Remote(location.clone()), location)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_checkpointing_to_s3_resumes_from_s3_after_a_kill_and_retires_there() {
    const STEPS: u64 = 10;
    const EVERY: u64 = 2;
    let s3 = S3Server::start("sgwam-runs");
    let mut cluster = Cluster::start("kill-s3", 2_000, "  peer_failure_grace_ms: 500");
    cluster.set_worker_env(s3.env());
    for id in ["s3-1", "s3-2"] {
        cluster.start_worker(id);
    }
    let mut client = cluster.jobs().await;
    let logs = cluster.dir.clone();

    let reference = submit(&mut client, spec("s3-reference", 1, STEPS, EVERY)).await;
    let done = wait_for(&mut client, &reference, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(done.state, JobState::Succeeded as i32, "{done:?}");

    let mut on_s3 = spec("s3-killed", 1, STEPS, EVERY);
    on_s3.output_url = s3.url("jobs/killed");
    let killed = submit(&mut client, on_s3).await;
    // After the checkpoints of steps 2 and 4, so the restart has one on S3 to resume from.
    let seed = seed();
    let kill_at = 5 + seed % 3;
    let kill = kill_a_rank(&mut cluster, &mut client, &killed, kill_at, seed, false).await;
    let done = wait_for(&mut client, &killed, JOB_TIMEOUT, &logs, terminal).await;
    assert_eq!(
        done.state,
        JobState::Succeeded as i32,
        "{done:?} (logs in {})",
        logs.display()
    );
    assert_eq!(done.run_id, 1, "exactly one restart");
    let resumed_from = assert_one_branch_equal_to(&mut client, &reference, &killed, &[0, 1]).await;
    assert!(
        resumed_from >= EVERY && resumed_from <= kill.at_step + EVERY,
        "resumed from step {resumed_from}, killed at {}",
        kill.at_step
    );

    // The coordinator records the S3 URIs, and retention (the default keeps the last two)
    // left exactly those checkpoints in the bucket.
    let records = client
        .list_checkpoints(ListCheckpointsRequest {
            job_id: killed.clone(),
            run_id: None,
        })
        .await
        .unwrap()
        .into_inner()
        .checkpoints;
    let listed: Vec<(u64, &str)> = records.iter().map(|r| (r.step, r.uri.as_str())).collect();
    // The object-store client blocks on a runtime of its own: off this test's runtime.
    let (url, options) = (s3.url("jobs/killed"), s3.options());
    let (root, steps, dirs, from_s3) = tokio::task::spawn_blocking(move || {
        let location = StoreLocation::open_with_options(&url, false, &options).unwrap();
        let root = CheckpointRoot::Remote(location.clone());
        let (steps, dirs) = (root.steps().unwrap(), location.list_dirs("").unwrap());
        let from_s3 = root.read(STEPS).unwrap();
        (root, steps, dirs, from_s3)
    })
    .await
    .unwrap();
    let kept = [STEPS - EVERY, STEPS];
    let expected: Vec<(u64, String)> = kept
        .iter()
        .map(|&step| (step, root.checkpoint_url(step)))
        .collect();
    assert_eq!(
        listed,
        expected
            .iter()
            .map(|(step, uri)| (*step, uri.as_str()))
            .collect::<Vec<_>>()
    );
    assert_eq!(steps, kept);
    assert_eq!(
        dirs,
        ["step-00000008", "step-00000010"],
        "retired checkpoints are gone from the bucket, objects and all"
    );

    // The final parameters, read back from S3, are the uninterrupted run's bit for bit.
    let expected = final_checkpoint(&mut client, &reference, STEPS).await;
    let online = assert_same_tensors(Path::new(&expected), &from_s3.dir, "online.safetensors");
    let ema = assert_same_tensors(Path::new(&expected), &from_s3.dir, "ema.safetensors");
    println!(
        "worker {} SIGKILLed at step {}: resumed from {} (step {resumed_from}); final online \
         ({online} tensors) and EMA ({ema} tensors) parameters on S3 bit-identical to the \
         uninterrupted run",
        kill.victim,
        kill.at_step,
        root.checkpoint_url(resumed_from)
    );
}

/// `sgwam-trainer train` with `args` (the demo config), its store settings from `store`.
fn trainer_cli(store: &dyn TestStore, args: &[&str]) {
    let output = std::process::Command::new(binary("sgwam-trainer"))
        .arg("train")
        .args(["--device", "cpu", "--set", "train.batch_size=2", "--set"])
        .args(["optim.warmup_steps=1", "--set", "train.checkpoint_every=2"])
        .args(args)
        .envs(store.env())
        .output()
        .expect("running sgwam-trainer");
    assert!(
        output.status.success(),
        "sgwam-trainer train {args:?}: {}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn the_trainer_cli_stops_and_resumes_on_s3_with_its_metrics_file_continued() {
    stops_and_resumes_on(&S3Server::start("sgwam-cli"), "s3");
}

#[test]
fn the_trainer_cli_stops_and_resumes_on_azure_with_its_metrics_file_continued() {
    stops_and_resumes_on(&AzuriteServer::start("sgwam-cli"), "azure");
}

/// Two runs (4 steps, then resumed to 6) in a local directory and on `store`, compared.
fn stops_and_resumes_on(store: &dyn TestStore, name: &str) {
    let local = std::env::temp_dir().join(format!("sgwam-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&local);
    // A resume that missed its checkpoint would train from scratch and end elsewhere.
    let run = store.url("runs/demo");
    for out in [local.to_str().unwrap(), run.as_str()] {
        trainer_cli(store, &["--out", out, "--steps", "4"]);
        trainer_cli(store, &["--out", out, "--steps", "6", "--resume"]);
    }

    let (root, location) = store_root(store, "runs/demo");
    let checkpoints = root.child("checkpoints");
    assert_eq!(
        checkpoints.steps().unwrap(),
        [4, 6],
        "retention kept the last two"
    );
    let expected = local.join("checkpoints/step-00000006");
    let resumed = checkpoints.read(6).unwrap();
    assert_same_tensors(&expected, &resumed.dir, "online.safetensors");
    assert_same_tensors(&expected, &resumed.dir, "ema.safetensors");
    // One line per step, the resumed run's appended to the first run's, as the local run's.
    let lines = |text: &str| -> Vec<u64> {
        text.lines()
            .map(|line| {
                serde_json::from_str::<serde_json::Value>(line).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect()
    };
    let metrics = String::from_utf8(location.get("metrics.jsonl").unwrap().unwrap()).unwrap();
    assert_eq!(lines(&metrics), [1, 2, 3, 4, 5, 6]);
    let local_metrics = std::fs::read_to_string(local.join("metrics.jsonl")).unwrap();
    assert_eq!(lines(&local_metrics), lines(&metrics));
    assert!(location.exists("config.yaml").unwrap());
    let _ = std::fs::remove_dir_all(&local);
}
