//! End to end over loopback: an in-process coordinator on 127.0.0.1:0, real tonic clients for
//! the job API, and fake workers (tonic clients of the worker API) that register, heartbeat,
//! take assignments, rendezvous, report metrics and checkpoints and finish.

use std::time::Duration;

use sgwam_coordinator::CoordinatorConfig;
use sgwam_coordinator::server::{RunningCoordinator, start};
use sgwam_proto::v1::job_service_client::JobServiceClient;
use sgwam_proto::v1::watch_assignments_response::Event;
use sgwam_proto::v1::worker_service_client::WorkerServiceClient;
use sgwam_proto::v1::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Code, Request, Status, Streaming};

const TOKEN: &str = "test-token";
const WAIT: Duration = Duration::from_secs(10);

/// Sends `authorization: Bearer <token>` (or nothing).
#[derive(Debug, Clone)]
struct Auth(Option<&'static str>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(token) = self.0 {
            request
                .metadata_mut()
                .insert("authorization", format!("Bearer {token}").parse().unwrap());
        }
        Ok(request)
    }
}
type Jobs = JobServiceClient<InterceptedService<Channel, Auth>>;
type Workers = WorkerServiceClient<InterceptedService<Channel, Auth>>;

async fn start_coordinator() -> RunningCoordinator {
    let output_root = std::env::temp_dir().join(format!("sgwam-e2e-{}", std::process::id()));
    let config = CoordinatorConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: Some("127.0.0.1:0".parse().unwrap()),
        database_url: "sqlite::memory:".into(),
        auth_token: Some(TOKEN.into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 800,
        schedule_interval_ms: 100,
        output_root: output_root.display().to_string(),
        ..CoordinatorConfig::default()
    };
    start(&config).await.unwrap()
}

async fn channel(running: &RunningCoordinator) -> Channel {
    Channel::from_shared(format!("http://{}", running.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap()
}

fn auth(token: Option<&'static str>) -> Auth {
    Auth(token)
}

async fn clients(running: &RunningCoordinator) -> (Jobs, Workers) {
    let channel = channel(running).await;
    (
        JobServiceClient::with_interceptor(channel.clone(), auth(Some(TOKEN))),
        WorkerServiceClient::with_interceptor(channel, auth(Some(TOKEN))),
    )
}

fn job_spec(name: &str, world_size: u32, total_steps: u64) -> JobSpec {
    JobSpec {
        name: name.into(),
        world_size: Some(world_size),
        device: DeviceKind::Cpu as i32,
        checkpoint_every: Some(50),
        training: Some(TrainingConfig {
            backbone_preset: Some("tiny".into()),
            n_dynamics_tokens: Some(4),
            total_steps: Some(total_steps),
            warmup_steps: Some(1),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A fake worker: registered, with its assignment stream open and a background task that
/// heartbeats (idle) every 100 ms until [`FakeWorker::go_silent`] or drop, so slow test
/// machines do not lose it.
struct FakeWorker {
    client: Workers,
    worker_id: String,
    stream: Streaming<WatchAssignmentsResponse>,
    heartbeats: tokio::task::JoinHandle<()>,
}

impl Drop for FakeWorker {
    fn drop(&mut self) {
        self.heartbeats.abort();
    }
}

impl FakeWorker {
    async fn join(client: &Workers) -> FakeWorker {
        let mut client = client.clone();
        let capabilities = WorkerCapabilities {
            device_kind: DeviceKind::Cpu as i32,
            device_count: 1,
            memory_bytes: 8 << 30,
            hostname: "localhost".into(),
        };
        let registered = client
            .register(RegisterRequest {
                worker_id: String::new(),
                capabilities: Some(capabilities),
                version: "test".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(registered.heartbeat_interval_ms, 100);
        let request = WatchAssignmentsRequest {
            worker_id: registered.worker_id.clone(),
        };
        let stream = client
            .watch_assignments(request)
            .await
            .unwrap()
            .into_inner();
        let heartbeats = {
            let mut client = client.clone();
            let worker_id = registered.worker_id.clone();
            tokio::spawn(async move {
                loop {
                    let beat = HeartbeatRequest {
                        worker_id: worker_id.clone(),
                        ..Default::default()
                    };
                    let _ = client.heartbeat(beat).await;
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            })
        };
        FakeWorker {
            client,
            worker_id: registered.worker_id,
            stream,
            heartbeats,
        }
    }

    /// Stops the background heartbeats, as a killed worker would.
    fn go_silent(&self) {
        self.heartbeats.abort();
    }

    async fn next_event(&mut self) -> Event {
        let message = tokio::time::timeout(WAIT, self.stream.message())
            .await
            .expect("an event in time");
        message
            .unwrap()
            .expect("stream open")
            .event
            .expect("event set")
    }

    async fn assignment(&mut self) -> Assignment {
        match self.next_event().await {
            Event::Assignment(assignment) => assignment,
            other => panic!("expected an assignment, got {other:?}"),
        }
    }

    async fn heartbeat(&mut self, running: Option<&Assignment>) -> HeartbeatResponse {
        let request = HeartbeatRequest {
            worker_id: self.worker_id.clone(),
            job_id: running.map(|a| a.job_id.clone()).unwrap_or_default(),
            run_id: running.map_or(0, |a| a.run_id),
            step: 0,
        };
        self.client.heartbeat(request).await.unwrap().into_inner()
    }

    async fn report_state(
        &mut self,
        assignment: &Assignment,
        state: RunState,
        reason: &str,
    ) -> ReportRunStateResponse {
        let request = ReportRunStateRequest {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: assignment.run_id,
            rank: assignment.rank,
            state: state as i32,
            reason: reason.into(),
            failure_kind: FailureKind::Unspecified as i32,
        };
        self.client
            .report_run_state(request)
            .await
            .unwrap()
            .into_inner()
    }

    async fn report_metrics(
        &mut self,
        assignment: &Assignment,
        steps: std::ops::RangeInclusive<u64>,
    ) -> ReportMetricsResponse {
        let mut points = Vec::new();
        for step in steps {
            let loss = 2.0 / (step as f64 + 1.0);
            points.push(MetricPoint {
                name: "loss/act".into(),
                step,
                value: loss,
                wall_time_unix_ms: 0,
            });
            points.push(MetricPoint {
                name: "loss/total".into(),
                step,
                value: loss * 1.2,
                wall_time_unix_ms: 0,
            });
        }
        let request = ReportMetricsRequest {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: assignment.run_id,
            points,
        };
        self.client
            .report_metrics(request)
            .await
            .unwrap()
            .into_inner()
    }
}

async fn wait_for_state(jobs: &mut Jobs, job_id: &str, state: JobState) -> Job {
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        let job = jobs
            .get_job(GetJobRequest {
                job_id: job_id.into(),
            })
            .await
            .unwrap()
            .into_inner()
            .job
            .unwrap();
        if job.state == state as i32 {
            return job;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "job {job_id} never reached {state:?}: {job:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn a_job_runs_to_success_with_metrics_and_checkpoints() {
    let running = start_coordinator().await;
    let (mut jobs, workers) = clients(&running).await;
    let mut worker = FakeWorker::join(&workers).await;

    let submitted = jobs
        .submit_job(SubmitJobRequest {
            spec: Some(job_spec("e2e", 1, 100)),
        })
        .await
        .unwrap();
    let job = submitted.into_inner().job.unwrap();
    assert_eq!(job.state, JobState::Queued as i32);
    let mut watch = jobs
        .watch_job(WatchJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();

    let assignment = worker.assignment().await;
    assert_eq!(
        (
            assignment.job_id.as_str(),
            assignment.run_id,
            assignment.rank,
            assignment.world_size
        ),
        (job.job_id.as_str(), 0, 0, 1)
    );
    // The complete trainer config, resolved by the coordinator.
    let config: serde_json::Value = serde_json::from_str(&assignment.config_json).unwrap();
    assert_eq!(config["model"]["n_dynamics_tokens"], 4);
    assert_eq!(config["model"]["backbone"]["preset"], "tiny");
    assert_eq!(config["train"]["checkpoint_every"], 50);
    assert_eq!(config["optim"]["warmup_steps"], 1);
    assert!(
        assignment
            .output_url
            .ends_with(&format!("job-{}", job.job_id)),
        "{}",
        assignment.output_url
    );
    assert_eq!(
        (
            assignment.resume_checkpoint_uri.as_str(),
            assignment.resume_step
        ),
        ("", 0)
    );
    wait_for_state(&mut jobs, &job.job_id, JobState::Scheduled).await;

    // Rendezvous: rank 0 publishes its address, then reads it back like any rank would.
    let publish = PublishRendezvousRequest {
        worker_id: worker.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 0,
        rank: 0,
        payload: b"127.0.0.1:29500".to_vec(),
    };
    worker.client.publish_rendezvous(publish).await.unwrap();
    let get = GetRendezvousRequest {
        worker_id: worker.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 0,
        rank: 0,
        wait_ms: 100,
    };
    let rendezvous = worker
        .client
        .get_rendezvous(get)
        .await
        .unwrap()
        .into_inner();
    assert!(rendezvous.ready);
    assert_eq!(rendezvous.payload, b"127.0.0.1:29500");

    worker
        .report_state(&assignment, RunState::Running, "")
        .await;
    wait_for_state(&mut jobs, &job.job_id, JobState::Running).await;
    assert!(worker.heartbeat(Some(&assignment)).await.stop.is_none());

    let first = worker.report_metrics(&assignment, 1..=60).await;
    assert_eq!(first.accepted, 120);
    assert!(first.stop.is_none());
    worker.report_metrics(&assignment, 61..=100).await;
    // The report at 100 says retention deleted step 25's checkpoint.
    for (step, retired_steps) in [(25, vec![]), (50, vec![]), (100, vec![25])] {
        let request = ReportCheckpointRequest {
            worker_id: worker.worker_id.clone(),
            job_id: job.job_id.clone(),
            run_id: 0,
            step,
            uri: format!("{}/ckpt/{step:010}", assignment.output_url),
            metrics: [("loss/total".to_string(), 0.1)].into(),
            retired_steps,
        };
        worker.client.report_checkpoint(request).await.unwrap();
    }
    // A report cannot retire the checkpoint it reports.
    let request = ReportCheckpointRequest {
        worker_id: worker.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 0,
        step: 100,
        uri: format!("{}/ckpt/{:010}", assignment.output_url, 100),
        metrics: Default::default(),
        retired_steps: vec![100],
    };
    let refused = worker.client.report_checkpoint(request).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    assert!(refused.message().contains("retired_steps"), "{refused:?}");
    worker
        .report_state(&assignment, RunState::Succeeded, "")
        .await;
    let done = wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    let progress = done.progress.unwrap();
    assert_eq!((progress.step, progress.total_steps), (100, 100));
    assert!(progress.latest_metrics.contains_key("loss/act"));
    assert!(done.finished_unix_ms >= done.submitted_unix_ms);

    // The watch saw the job move forward and ended at the terminal state.
    let mut seen = Vec::new();
    while let Some(message) = tokio::time::timeout(WAIT, watch.message())
        .await
        .unwrap()
        .unwrap()
    {
        seen.push(message.job.unwrap().state);
    }
    // Snapshots are coalesced: the first is whatever the job was in when the watch began.
    assert!(seen[0] <= JobState::Scheduled as i32, "{seen:?}");
    assert_eq!(seen.last(), Some(&(JobState::Succeeded as i32)), "{seen:?}");
    assert!(seen.windows(2).all(|pair| pair[0] <= pair[1]), "{seen:?}");

    // Curves: everything, a polling cursor and a downsampled view.
    let metrics = |names: Vec<&str>, since_step, max_points| GetMetricsRequest {
        job_id: job.job_id.clone(),
        names: names.into_iter().map(String::from).collect(),
        run_id: None,
        since_step,
        until_step: None,
        max_points,
    };
    let all = jobs
        .get_metrics(metrics(vec![], None, 0))
        .await
        .unwrap()
        .into_inner()
        .series;
    let names: Vec<&str> = all.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["loss/act", "loss/total"]);
    assert_eq!(all[0].points.len(), 100);
    assert_eq!(all[0].last_step, 100);
    assert!(!all[0].downsampled);
    let polled = jobs
        .get_metrics(metrics(vec!["loss/act"], Some(90), 0))
        .await
        .unwrap()
        .into_inner()
        .series;
    assert_eq!(
        polled[0].points.iter().map(|p| p.step).collect::<Vec<_>>(),
        (91..=100).collect::<Vec<_>>()
    );
    let small = jobs
        .get_metrics(metrics(vec!["loss/act"], None, 8))
        .await
        .unwrap()
        .into_inner()
        .series;
    assert!(small[0].downsampled && small[0].points.len() <= 8 && small[0].points_in_range == 100);
    assert_eq!(small[0].points[0].step, 1, "the first point survives");
    assert_eq!(
        small[0].points.last().unwrap().step,
        100,
        "the last point survives"
    );
    let missing = jobs
        .get_metrics(metrics(vec!["nope"], None, 0))
        .await
        .unwrap()
        .into_inner()
        .series;
    assert!(missing[0].points.is_empty());

    let checkpoints = jobs
        .list_checkpoints(ListCheckpointsRequest {
            job_id: job.job_id.clone(),
            run_id: None,
        })
        .await
        .unwrap()
        .into_inner()
        .checkpoints;
    assert_eq!(
        checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(),
        [50, 100],
        "step 25 was retired"
    );
    assert_eq!(checkpoints[1].metrics["loss/total"], 0.1);

    // A report for a run that is not current is refused.
    let request = ReportMetricsRequest {
        worker_id: worker.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 7,
        points: vec![],
    };
    let refused = worker.client.report_metrics(request).await.unwrap_err();
    assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");

    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn cancel_reaches_the_workers_within_seconds() {
    let running = start_coordinator().await;
    let (mut jobs, workers) = clients(&running).await;
    let mut worker = FakeWorker::join(&workers).await;
    let job = jobs
        .submit_job(SubmitJobRequest {
            spec: Some(job_spec("to-cancel", 1, 1000)),
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    let assignment = worker.assignment().await;
    worker
        .report_state(&assignment, RunState::Running, "")
        .await;

    let cancelled_at = tokio::time::Instant::now();
    let request = CancelJobRequest {
        job_id: job.job_id.clone(),
        reason: "wrong lr".into(),
    };
    let cancelled = jobs
        .cancel_job(request)
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    assert_eq!(cancelled.state, JobState::Cancelled as i32);
    assert_eq!(cancelled.failure_reason, "wrong lr");
    let Event::Stop(stop) = worker.next_event().await else {
        panic!("expected a stop")
    };
    assert!(
        cancelled_at.elapsed() < Duration::from_secs(2),
        "stop took {:?}",
        cancelled_at.elapsed()
    );
    assert_eq!(
        (stop.job_id.as_str(), stop.reason),
        (job.job_id.as_str(), StopReason::Cancelled as i32)
    );
    // The heartbeat and every report answer carry it too.
    let heartbeat = worker.heartbeat(Some(&assignment)).await;
    assert_eq!(
        heartbeat.stop.map(|s| s.reason),
        Some(StopReason::Cancelled as i32)
    );
    let metrics = worker.report_metrics(&assignment, 1..=3).await;
    assert!(metrics.stop.is_some());
    worker
        .report_state(&assignment, RunState::Cancelled, "")
        .await;
    // Cancelling again is a no-op.
    let again = jobs
        .cancel_job(CancelJobRequest {
            job_id: job.job_id.clone(),
            reason: String::new(),
        })
        .await
        .unwrap();
    assert_eq!(again.into_inner().job.unwrap().failure_reason, "wrong lr");

    // The worker is free again: the next job gets it.
    let next = jobs
        .submit_job(SubmitJobRequest {
            spec: Some(job_spec("next", 1, 10)),
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    assert_eq!(worker.assignment().await.job_id, next.job_id);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_gang_of_two_rendezvous_and_a_lost_worker_restarts_the_job() {
    let running = start_coordinator().await;
    let (mut jobs, workers) = clients(&running).await;
    let mut first = FakeWorker::join(&workers).await;
    let job = jobs
        .submit_job(SubmitJobRequest {
            spec: Some(job_spec("gang", 2, 100)),
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        wait_for_state(&mut jobs, &job.job_id, JobState::Queued)
            .await
            .worker_ids
            .len(),
        0,
        "no partial gang"
    );
    let mut second = FakeWorker::join(&workers).await;
    let first_assignment = first.assignment().await;
    let second_assignment = second.assignment().await;
    let (mut rank0, mut rank1, rank1_assignment) = if first_assignment.rank == 0 {
        (first, second, second_assignment)
    } else {
        (second, first, first_assignment)
    };
    assert_eq!((rank1_assignment.rank, rank1_assignment.world_size), (1, 2));
    let scheduled = wait_for_state(&mut jobs, &job.job_id, JobState::Scheduled).await;
    assert_eq!(
        scheduled.worker_ids,
        [rank0.worker_id.clone(), rank1.worker_id.clone()]
    );

    // Rank 1 waits for rank 0's payload, which arrives a little later.
    let mut waiter = rank1.client.clone();
    let get = GetRendezvousRequest {
        worker_id: rank1.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 0,
        rank: 0,
        wait_ms: 5000,
    };
    let waiting = tokio::spawn(async move { waiter.get_rendezvous(get).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let publish = PublishRendezvousRequest {
        worker_id: rank0.worker_id.clone(),
        job_id: job.job_id.clone(),
        run_id: 0,
        rank: 0,
        payload: vec![7; 128],
    };
    rank0.client.publish_rendezvous(publish).await.unwrap();
    let answer = waiting.await.unwrap().unwrap().into_inner();
    assert!(answer.ready && answer.payload == vec![7; 128]);

    // Rank 1 keeps heartbeating, rank 0 goes silent: its loss fails the run and stops rank 1.
    // Only this test's beats, which name the run, keep rank 1 alive: a background idle beat
    // after the stop order would release it (and the loss's reason with it) before they ask.
    rank1.go_silent();
    rank0.go_silent();
    rank1
        .report_state(&rank1_assignment, RunState::Running, "")
        .await;
    let deadline = tokio::time::Instant::now() + WAIT;
    let stop = loop {
        let beat = rank1.heartbeat(Some(&rank1_assignment)).await;
        if let Some(stop) = beat.stop {
            break stop;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "rank 0's loss was never detected"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(stop.reason, StopReason::GangFailed as i32);
    assert!(
        stop.message.contains("lost: no heartbeat"),
        "{}",
        stop.message
    );
    assert!(stop.message.contains(&rank0.worker_id), "{}", stop.message);
    // A lost node does not count against max_restarts: the job is queued for run 1.
    let requeued = wait_for_state(&mut jobs, &job.job_id, JobState::Queued).await;
    assert_eq!(requeued.run_id, 1);
    assert!(requeued.worker_ids.is_empty());
    // The silent worker is unknown now and is told to register again.
    assert!(rank0.heartbeat(None).await.reregister);
    running.shutdown().await.unwrap();
}

/// A job whose trainer config is invalid is refused by SubmitJob, naming what in the spec
/// set the bad key and the key's config path; nothing is queued, so no worker sees it.
#[tokio::test]
async fn a_bad_trainer_config_is_refused_at_submit_with_its_path() {
    let running = start_coordinator().await;
    let (mut jobs, _) = clients(&running).await;
    let mut submit = async |spec: JobSpec| {
        jobs.submit_job(SubmitJobRequest { spec: Some(spec) })
            .await
            .unwrap_err()
    };
    // Warm-up longer than the run: the tiny preset's 20 warm-up steps for 10 steps.
    let mut short = job_spec("short", 1, 10);
    short.training.as_mut().unwrap().warmup_steps = None;
    let refused = submit(short).await;
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert_eq!(
        refused.message(),
        "spec.training.warmup_steps: invalid config key `optim.warmup_steps`: 20 warm-up steps \
         must be fewer than train.total_steps (10)"
    );
    // An unknown override path and a bad override value, each by its path.
    let mut unknown = job_spec("unknown", 1, 100);
    unknown
        .overrides
        .insert("model.world_model.lamda".into(), "0.3".into());
    let refused = submit(unknown).await;
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert!(
        refused.message().starts_with(
            "spec.overrides[\"model.world_model.lamda\"]: invalid config key \
             `model.world_model.lamda`: "
        ),
        "{}",
        refused.message()
    );
    let mut bad_value = job_spec("bad value", 1, 100);
    bad_value
        .overrides
        .insert("optim.adamw.beta2".into(), "1.5".into());
    let refused = submit(bad_value).await;
    assert!(
        refused.message().starts_with(
            "spec.overrides[\"optim.adamw.beta2\"]: invalid config key `optim.adamw.beta2`: \
             must be in [0, 1)"
        ),
        "{}",
        refused.message()
    );
    // A typed field out of range is named by its field.
    let mut no_tokens = job_spec("no tokens", 1, 100);
    no_tokens.training.as_mut().unwrap().n_dynamics_tokens = Some(0);
    let refused = submit(no_tokens).await;
    assert!(
        refused.message().starts_with(
            "spec.training.n_dynamics_tokens: invalid config key `model.n_dynamics_tokens`"
        ),
        "{}",
        refused.message()
    );
    let listed = jobs
        .list_jobs(ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.jobs.is_empty(), "{:?}", listed.jobs);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn bad_specs_and_bad_tokens_are_refused() {
    let running = start_coordinator().await;
    let (mut jobs, _) = clients(&running).await;
    let mut spec = job_spec("bad", 0, 100);
    spec.max_restarts = Some(101);
    let refused = jobs
        .submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::InvalidArgument);
    for field in [
        "spec.world_size: must be >= 1",
        "spec.max_restarts: must be <= 100",
    ] {
        assert!(
            refused.message().contains(field),
            "{field:?} not in {:?}",
            refused.message()
        );
    }
    let no_spec = jobs
        .submit_job(SubmitJobRequest { spec: None })
        .await
        .unwrap_err();
    assert_eq!(
        (no_spec.code(), no_spec.message()),
        (Code::InvalidArgument, "spec: is required")
    );
    let bad_id = jobs
        .get_job(GetJobRequest {
            job_id: "abc".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(bad_id.code(), Code::InvalidArgument);
    let unknown = jobs
        .get_job(GetJobRequest {
            job_id: "999".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);

    let channel = channel(&running).await;
    for token in [Some("wrong"), None] {
        let mut intruder = JobServiceClient::with_interceptor(channel.clone(), auth(token));
        let denied = intruder
            .list_jobs(ListJobsRequest::default())
            .await
            .unwrap_err();
        assert_eq!(denied.code(), Code::Unauthenticated, "token {token:?}");
        let mut worker = WorkerServiceClient::with_interceptor(channel.clone(), auth(token));
        let denied = worker
            .heartbeat(HeartbeatRequest::default())
            .await
            .unwrap_err();
        assert_eq!(denied.code(), Code::Unauthenticated);
    }
    // Health stays open for load balancers and probes.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let serving = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "sgwam.v1.JobService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        serving.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // Reflection lists the served services (what grpcurl needs), behind the token like the API.
    let mut reflection = tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::with_interceptor(
        channel.clone(),
        auth(Some(TOKEN)),
    );
    let list = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter([list]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers
        .message()
        .await
        .unwrap()
        .unwrap()
        .message_response
        .unwrap();
    let tonic_reflection::pb::v1::server_reflection_response::MessageResponse::ListServicesResponse(
        services,
    ) = answer
    else {
        panic!("expected a service list, got {answer:?}");
    };
    let mut names: Vec<String> = services.service.into_iter().map(|s| s.name).collect();
    names.sort();
    // Exactly the services served: not PolicyService, whose descriptor the API also holds.
    assert_eq!(
        names,
        [
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
            "sgwam.v1.JobService",
            "sgwam.v1.SweepService",
            "sgwam.v1.WorkerService",
        ]
    );
    // Sweeps are served (tests/sweeps.rs covers them): an unknown sweep is NotFound.
    let mut sweeps =
        sweep_service_client::SweepServiceClient::with_interceptor(channel, auth(Some(TOKEN)));
    let unknown = sweeps
        .get_sweep(GetSweepRequest {
            sweep_id: "1".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn listing_pages_and_filters_and_metrics_are_scraped() {
    let running = start_coordinator().await;
    let (mut jobs, _) = clients(&running).await;
    let mut ids = Vec::new();
    for index in 0..3 {
        let job = jobs
            .submit_job(SubmitJobRequest {
                spec: Some(job_spec(&format!("list-{index}"), 1, 10)),
            })
            .await
            .unwrap();
        ids.push(job.into_inner().job.unwrap().job_id);
    }
    jobs.cancel_job(CancelJobRequest {
        job_id: ids[0].clone(),
        reason: String::new(),
    })
    .await
    .unwrap();
    let mut seen = Vec::new();
    let mut page_token = String::new();
    loop {
        let page = jobs
            .list_jobs(ListJobsRequest {
                states: vec![],
                page_size: 2,
                page_token,
            })
            .await
            .unwrap()
            .into_inner();
        seen.extend(page.jobs.into_iter().map(|job| job.job_id));
        if page.next_page_token.is_empty() {
            break;
        }
        page_token = page.next_page_token;
    }
    assert_eq!(
        seen,
        [ids[2].clone(), ids[1].clone(), ids[0].clone()],
        "newest first, every job once"
    );
    let filter = ListJobsRequest {
        states: vec![JobState::Cancelled as i32],
        ..Default::default()
    };
    let cancelled: Vec<String> = jobs
        .list_jobs(filter)
        .await
        .unwrap()
        .into_inner()
        .jobs
        .into_iter()
        .map(|j| j.job_id)
        .collect();
    assert_eq!(cancelled, [ids[0].clone()]);

    let scrape = http_get(running.http_addr.unwrap(), "/metrics").await;
    assert!(scrape.contains("sgwam_jobs_submitted_total 3"), "{scrape}");
    assert!(
        scrape.contains("sgwam_jobs{state=\"CANCELLED\"} 1"),
        "{scrape}"
    );
    assert!(
        scrape.contains("method=\"/sgwam.v1.JobService/ListJobs\""),
        "{scrape}"
    );
    running.shutdown().await.unwrap();
}

/// A minimal HTTP/1.1 GET, so the test needs no HTTP client crate.
async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let request = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    response
}
