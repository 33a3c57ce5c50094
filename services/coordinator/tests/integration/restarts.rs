//! Fault tolerance of the coordinator over loopback, with fake workers: a lost worker restarts
//! the job from its latest checkpoint and the dead branch of its curve is hidden; restarts are
//! counted by failure kind up to `max_restarts`; an unreadable checkpoint is skipped for the
//! one before it; a peer-lost report waits for its cause; a restarted coordinator recovers
//! running jobs from the store; a store outage answers Unavailable and corrupts nothing.

use std::sync::Arc;
use std::time::Duration;

use crate::support::*;
use sgwam_coordinator::config::CoordinatorConfig;
use sgwam_coordinator::server::{RunningCoordinator, start, start_with_store};
use sgwam_coordinator::store::faulty::FaultyStore;
use sgwam_coordinator::store::{JobStore, SqlJobStore};
use sgwam_proto::v1::*;
use tonic::Code;

/// A gang member: the fake worker and its assignment.
struct Member {
    worker: FakeWorker,
    assignment: Assignment,
}

/// Two workers take their assignments of one run; returned by rank.
async fn gang_of_two(mut a: FakeWorker, mut b: FakeWorker) -> (Member, Member) {
    let first = a.start().await;
    let second = b.start().await;
    let (first, second) = (
        Member {
            worker: a,
            assignment: first,
        },
        Member {
            worker: b,
            assignment: second,
        },
    );
    if first.assignment.rank == 0 {
        (first, second)
    } else {
        (second, first)
    }
}

async fn succeed(member: &mut Member) {
    member
        .worker
        .report_state(
            &member.assignment,
            RunState::Succeeded,
            FailureKind::Unspecified,
            "",
        )
        .await
        .unwrap();
}

async fn fail(member: &mut Member, kind: FailureKind, reason: &str) {
    member
        .worker
        .report_state(&member.assignment, RunState::Failed, kind, reason)
        .await
        .unwrap();
}

#[tokio::test]
async fn a_lost_worker_restarts_the_job_from_its_latest_checkpoint_and_hides_the_dead_branch() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let a = FakeWorker::join(&workers, Some("w-a")).await;
    let b = FakeWorker::join(&workers, Some("w-b")).await;
    // max_restarts 0: a lost node does not count against it, so the job still restarts.
    let job = submit(&mut jobs, job_spec("lost", 2, Some(0))).await;
    let (mut rank0, rank1) = gang_of_two(a, b).await;
    assert_eq!(rank0.assignment.resume_checkpoint_uri, "");
    // Rank 0 logs steps 1..=7 and checkpoints 2, 4, 6; then rank 1 dies.
    rank0
        .worker
        .report_metrics(&rank0.assignment, 1..=7)
        .await
        .unwrap();
    for step in [2, 4, 6] {
        rank0
            .worker
            .report_checkpoint(&rank0.assignment, step)
            .await;
    }
    let spare = FakeWorker::join(&workers, Some("w-c")).await;
    rank1.worker.go_silent();
    let stop = rank0.worker.wait_for_stop(&rank0.assignment).await;
    assert_eq!(stop.reason, StopReason::GangFailed as i32);
    assert!(
        stop.message.contains(&rank1.worker.worker_id),
        "{}",
        stop.message
    );
    let requeued = wait_for(&mut jobs, &job.job_id, |j| j.run_id == 1).await;
    assert!(requeued.failure_reason.is_empty(), "{requeued:?}");

    // The survivor stops; the new gang is the survivor and the spare, resuming from step 6.
    rank0.worker.set_running(None);
    let (mut new0, mut new1) = gang_of_two(rank0.worker, spare).await;
    for member in [&new0, &new1] {
        assert_eq!(member.assignment.run_id, 1);
        assert_eq!(member.assignment.resume_step, 6);
        assert_eq!(
            member.assignment.resume_checkpoint_uri,
            checkpoint_uri(&job.job_id, 6)
        );
    }
    new0.worker
        .report_metrics(&new0.assignment, 7..=10)
        .await
        .unwrap();
    succeed(&mut new1).await;
    succeed(&mut new0).await;
    let done = wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    assert_eq!(done.run_id, 1);

    // One branch: 1..=6 of run 0, 7..=10 of run 1; run 0's step 7 is hidden but kept.
    let visible = curve(&mut jobs, &job.job_id, "loss/total", None).await;
    let expected: Vec<(u64, u32)> = (1..=10).map(|s| (s, u32::from(s > 6))).collect();
    assert_eq!(visible, expected);
    let dead_run = curve(&mut jobs, &job.job_id, "loss/total", Some(0)).await;
    assert_eq!(
        dead_run.last(),
        Some(&(7, 0)),
        "the hidden point keeps its run id"
    );
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_rank_that_finished_may_leave_before_rank_0_does() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let a = FakeWorker::join(&workers, None).await;
    let b = FakeWorker::join(&workers, None).await;
    let job = submit(&mut jobs, job_spec("leaves", 2, Some(0))).await;
    let (mut rank0, mut rank1) = gang_of_two(a, b).await;
    succeed(&mut rank1).await;
    rank1.worker.go_silent();
    // Rank 0 still writes its final checkpoint, past rank 1's heartbeat timeout.
    tokio::time::sleep(Duration::from_millis(1_500)).await;
    let still = get_job(&mut jobs, &job.job_id).await;
    assert_eq!(
        (still.state, still.run_id),
        (JobState::Running as i32, 0),
        "{still:?}"
    );
    succeed(&mut rank0).await;
    let done = wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    assert_eq!(done.run_id, 0);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn restarts_are_counted_by_kind_up_to_max_restarts() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, None).await;

    // Training failures count: max_restarts 1 allows one restart, the second failure ends it.
    let job = submit(&mut jobs, job_spec("counted", 1, Some(1))).await;
    for run in 0..2 {
        let assignment = worker.start().await;
        assert_eq!(assignment.run_id, run);
        worker
            .report_state(
                &assignment,
                RunState::Failed,
                FailureKind::Training,
                "CUDA out of memory",
            )
            .await
            .unwrap();
    }
    let failed = wait_for_state(&mut jobs, &job.job_id, JobState::Failed).await;
    assert_eq!(failed.run_id, 1);
    let reason = &failed.failure_reason;
    assert!(
        reason.contains("failed (training): CUDA out of memory"),
        "{reason}"
    );
    assert!(
        reason.contains("restarts exhausted: 1 of max_restarts 1"),
        "{reason}"
    );

    // Fatal kinds fail at once, however many restarts are left.
    let disk = submit(&mut jobs, job_spec("disk", 1, Some(5))).await;
    let assignment = worker.start().await;
    assert_eq!(assignment.job_id, disk.job_id);
    worker
        .report_state(
            &assignment,
            RunState::Failed,
            FailureKind::Storage,
            "No space left on device",
        )
        .await
        .unwrap();
    let failed = wait_for_state(&mut jobs, &disk.job_id, JobState::Failed).await;
    assert_eq!(failed.run_id, 0);
    assert!(
        failed
            .failure_reason
            .contains("a storage failure, which is not restarted"),
        "{}",
        failed.failure_reason
    );

    // A stop nobody ordered counts like a training failure.
    let stray = submit(&mut jobs, job_spec("stray", 1, Some(0))).await;
    let assignment = worker.start().await;
    worker
        .report_state(
            &assignment,
            RunState::Cancelled,
            FailureKind::Unspecified,
            "",
        )
        .await
        .unwrap();
    let failed = wait_for_state(&mut jobs, &stray.job_id, JobState::Failed).await;
    assert!(
        failed.failure_reason.contains("without a stop order"),
        "{failed:?}"
    );

    // An unknown kind is refused, naming the field.
    let bad = submit(&mut jobs, job_spec("bad-kind", 1, None)).await;
    let assignment = worker.start().await;
    assert_eq!(assignment.job_id, bad.job_id);
    let refused = worker
        .client
        .report_run_state(ReportRunStateRequest {
            worker_id: worker.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: 0,
            rank: 0,
            state: RunState::Failed as i32,
            reason: "x".into(),
            failure_kind: 99,
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert!(
        refused.message().starts_with("failure_kind: "),
        "{}",
        refused.message()
    );
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn an_unreadable_checkpoint_is_skipped_for_the_one_before_it() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, None).await;
    let job = submit(&mut jobs, job_spec("corrupt", 1, Some(1))).await;
    let first = worker.start().await;
    worker.report_metrics(&first, 1..=5).await.unwrap();
    worker.report_checkpoint(&first, 2).await;
    worker.report_checkpoint(&first, 4).await;
    worker
        .report_state(&first, RunState::Failed, FailureKind::Training, "segfault")
        .await
        .unwrap();
    let second = worker.start().await;
    assert_eq!((second.run_id, second.resume_step), (1, 4));
    // Step 4's checkpoint turns out corrupt: skipped without using the last restart.
    worker
        .report_state(
            &second,
            RunState::Failed,
            FailureKind::CheckpointUnreadable,
            "online.safetensors is corrupted: sha256 mismatch",
        )
        .await
        .unwrap();
    let third = worker.start().await;
    assert_eq!((third.run_id, third.resume_step), (2, 2));
    assert_eq!(third.resume_checkpoint_uri, checkpoint_uri(&job.job_id, 2));
    worker.report_metrics(&third, 3..=10).await.unwrap();
    worker
        .report_state(&third, RunState::Succeeded, FailureKind::Unspecified, "")
        .await
        .unwrap();
    wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    let visible = curve(&mut jobs, &job.job_id, "loss/total", None).await;
    let expected: Vec<(u64, u32)> = (1..=10).map(|s| (s, if s <= 2 { 0 } else { 2 })).collect();
    assert_eq!(visible, expected, "run 0's steps 3..=5 are hidden");
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_peer_lost_report_waits_for_its_cause() {
    let mut config = test_config("sqlite::memory:");
    config.restart.peer_failure_grace_ms = 2_000;
    let running = start(&config).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let a = FakeWorker::join(&workers, None).await;
    let b = FakeWorker::join(&workers, None).await;
    // max_restarts 0: a peer loss would restart the job, a training failure ends it.
    let job = submit(&mut jobs, job_spec("cause", 2, Some(0))).await;
    let (mut rank0, mut rank1) = gang_of_two(a, b).await;
    fail(
        &mut rank1,
        FailureKind::PeerLost,
        "connection reset by peer",
    )
    .await;
    // The gang is told to stop at once, but the decision waits.
    let stop = rank0.worker.wait_for_stop(&rank0.assignment).await;
    assert!(stop.message.contains("peer_lost"), "{}", stop.message);
    assert_eq!(
        get_job(&mut jobs, &job.job_id).await.state,
        JobState::Running as i32
    );
    fail(
        &mut rank0,
        FailureKind::Training,
        "NaN in the optimizer state",
    )
    .await;
    let failed = wait_for_state(&mut jobs, &job.job_id, JobState::Failed).await;
    assert!(
        failed.failure_reason.contains("rank 0") && failed.failure_reason.contains("training"),
        "{}",
        failed.failure_reason
    );

    // Without a cause within the grace, the peer loss decides: an uncounted restart.
    let job = submit(&mut jobs, job_spec("no-cause", 2, Some(0))).await;
    rank0.worker.set_running(None);
    rank1.worker.set_running(None);
    let (_rank0, mut rank1) = gang_of_two(rank0.worker, rank1.worker).await;
    fail(&mut rank1, FailureKind::PeerLost, "broken pipe").await;
    let requeued = wait_for(&mut jobs, &job.job_id, |j| j.run_id == 1).await;
    assert_eq!(requeued.state, JobState::Queued as i32);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_restarted_coordinator_recovers_running_jobs_from_the_store() {
    let (dir, url) = temp_database("recover");
    let mut config = test_config(&url);
    config.heartbeat_timeout_ms = 1_500;
    let first = start(&config).await.unwrap();
    let addr = first.grpc_addr;
    let (mut jobs, workers) = clients(&first);
    let a = FakeWorker::join(&workers, Some("w-1")).await;
    let b = FakeWorker::join(&workers, Some("w-2")).await;
    let job = submit(&mut jobs, job_spec("survives", 2, Some(0))).await;
    let (mut rank0, mut rank1) = gang_of_two(a, b).await;
    rank0
        .worker
        .report_metrics(&rank0.assignment, 1..=3)
        .await
        .unwrap();
    rank0.worker.report_checkpoint(&rank0.assignment, 2).await;
    let idle = FakeWorker::join(&workers, Some("w-3")).await;
    let other = submit(&mut jobs, job_spec("queued", 3, None)).await;

    // The coordinator goes away and comes back on the same database and port.
    first.shutdown().await.unwrap();
    config.grpc_addr = addr;
    let second = start(&config).await.unwrap();
    // The gang carries on: its reports are accepted for the same run.
    rank0
        .worker
        .report_metrics(&rank0.assignment, 4..=6)
        .await
        .unwrap();
    rank0.worker.reopen().await;
    rank1.worker.reopen().await;
    // The idle worker is told to register again (it does, under its id) and is schedulable.
    let mut idle = idle;
    idle.reopen().await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    let recovered = get_job(&mut jobs, &job.job_id).await;
    assert_eq!(recovered.state, JobState::Running as i32);
    assert_eq!(recovered.run_id, 0, "the run carried on: {recovered:?}");
    succeed(&mut rank1).await;
    succeed(&mut rank0).await;
    wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    let visible = curve(&mut jobs, &job.job_id, "loss/total", None).await;
    assert_eq!(visible, (1..=6).map(|s| (s, 0)).collect::<Vec<_>>());
    let listed = jobs
        .list_jobs(ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(listed.len(), 2, "no job lost or duplicated");
    // The three-rank job gets the whole pool now.
    for worker in [&mut rank0.worker, &mut rank1.worker, &mut idle] {
        let assignment = worker.assignment().await;
        assert_eq!(assignment.job_id, other.job_id);
    }

    // A member that comes back idle left its run: the job restarts from its checkpoint.
    let third = start(&{
        second.shutdown().await.unwrap();
        config.clone()
    })
    .await
    .unwrap();
    let restarted = wait_for(&mut jobs, &other.job_id, |j| j.run_id == 1).await;
    assert!(
        [JobState::Queued as i32, JobState::Scheduled as i32].contains(&restarted.state),
        "{restarted:?}"
    );
    third.shutdown().await.unwrap();
    std::fs::remove_dir_all(dir).unwrap();
}

/// A coordinator database in a fresh temporary folder (removed by the caller).
fn temp_database(name: &str) -> (std::path::PathBuf, String) {
    let dir = std::env::temp_dir().join(format!("sgwam-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let url = format!("sqlite://{}?mode=rwc", dir.join("jobs.db").display());
    (dir, url)
}

/// A coordinator on `config` whose two workers (w-1, w-2) run a fresh two-rank job.
struct RunningGang {
    coordinator: RunningCoordinator,
    jobs: Jobs,
    job: Job,
    rank0: Member,
    rank1: Member,
}

async fn running_gang(config: &CoordinatorConfig, name: &str) -> RunningGang {
    let coordinator = start(config).await.unwrap();
    let (mut jobs, workers) = clients(&coordinator);
    let a = FakeWorker::join(&workers, Some("w-1")).await;
    let b = FakeWorker::join(&workers, Some("w-2")).await;
    let job = submit(&mut jobs, job_spec(name, 2, Some(0))).await;
    let (rank0, rank1) = gang_of_two(a, b).await;
    RunningGang {
        coordinator,
        jobs,
        job,
        rank0,
        rank1,
    }
}

#[tokio::test]
async fn a_shutdown_ends_the_streams_at_once_and_hands_running_jobs_to_the_successor() {
    let (dir, url) = temp_database("handover");
    let mut config = test_config(&url);
    // Far beyond the test: a shutdown that drained only once its workers timed out would hang.
    config.heartbeat_timeout_ms = 600_000;
    let RunningGang {
        coordinator: first,
        mut jobs,
        job,
        mut rank0,
        mut rank1,
    } = running_gang(&config, "handover").await;
    rank0
        .worker
        .report_metrics(&rank0.assignment, 1..=3)
        .await
        .unwrap();

    config.grpc_addr = first.grpc_addr;
    tokio::time::timeout(WAIT, first.shutdown())
        .await
        .expect("the shutdown waited on the open assignment streams")
        .unwrap();
    rank0.worker.wait_for_stream_end().await;
    rank1.worker.wait_for_stream_end().await;

    let second = start(&config).await.unwrap();
    let carried_on = get_job(&mut jobs, &job.job_id).await;
    assert_eq!(carried_on.state, JobState::Running as i32, "{carried_on:?}");
    assert_eq!(carried_on.run_id, 0, "{carried_on:?}");
    rank0
        .worker
        .report_metrics(&rank0.assignment, 4..=6)
        .await
        .expect("the successor takes the same run's reports");
    second.shutdown().await.unwrap();
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test]
async fn workers_silent_during_a_shutdown_fail_no_run() {
    let (dir, url) = temp_database("quiet-shutdown");
    let mut config = test_config(&url);
    config.heartbeat_timeout_ms = 300;
    let RunningGang {
        coordinator: running,
        mut jobs,
        job,
        rank0,
        rank1,
    } = running_gang(&config, "quiet").await;

    // A draining server's workers cannot reach it: their silence is not a lost worker.
    running.coordinator.begin_shutdown();
    rank0.worker.go_silent();
    rank1.worker.go_silent();
    tokio::time::sleep(Duration::from_millis(5 * config.heartbeat_timeout_ms)).await;
    let kept = get_job(&mut jobs, &job.job_id).await;
    assert_eq!(kept.state, JobState::Running as i32, "{kept:?}");
    assert_eq!(kept.run_id, 0, "{kept:?}");
    running.shutdown().await.unwrap();
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test]
async fn a_store_outage_answers_unavailable_and_corrupts_nothing() {
    let inner: Arc<dyn JobStore> = Arc::new(SqlJobStore::connect("sqlite::memory:").await.unwrap());
    let store = Arc::new(FaultyStore::new(inner));
    let running = start_with_store(&test_config("unused"), store.clone())
        .await
        .unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, None).await;
    let job = submit(&mut jobs, job_spec("outage", 1, Some(0))).await;
    let assignment = worker.start().await;
    worker.report_metrics(&assignment, 1..=3).await.unwrap();

    store.set_down(true);
    let refused = jobs
        .submit_job(SubmitJobRequest {
            spec: Some(job_spec("lost-in-outage", 1, None)),
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable);
    assert!(
        refused.message().contains("job store unavailable"),
        "{}",
        refused.message()
    );
    let metrics = worker.report_metrics(&assignment, 4..=6).await.unwrap_err();
    assert_eq!(metrics.code(), Code::Unavailable);
    // The worker dies during the outage: the liveness pass cannot record it yet.
    worker.go_silent();
    tokio::time::sleep(Duration::from_millis(1_500)).await;
    assert!(store.refused() > 0);
    store.set_down(false);

    // Back: the lost worker's run fails and the job restarts; nothing half-written.
    let restarted = wait_for(&mut jobs, &job.job_id, |j| j.run_id == 1).await;
    assert_eq!(restarted.state, JobState::Queued as i32);
    let listed = jobs
        .list_jobs(ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(listed.len(), 1, "the refused submit left no job");
    let visible = curve(&mut jobs, &job.job_id, "loss/total", None).await;
    assert_eq!(visible, (1..=3).map(|s| (s, 0)).collect::<Vec<_>>());
    running.shutdown().await.unwrap();
}
