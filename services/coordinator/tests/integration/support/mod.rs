//! Helpers of the fault and hostile-input tests: an in-process coordinator on loopback, job
//! and worker clients with the bearer token, and a fake worker that speaks the worker
//! protocol (it heartbeats the run it says it is in, in the background, like a real one).

#![allow(dead_code)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use sgwam_coordinator::CoordinatorConfig;
use sgwam_coordinator::server::RunningCoordinator;
use sgwam_proto::v1::job_service_client::JobServiceClient;
use sgwam_proto::v1::watch_assignments_response::Event;
use sgwam_proto::v1::worker_service_client::WorkerServiceClient;
use sgwam_proto::v1::*;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Status, Streaming};

pub const TOKEN: &str = "faults-token";
pub const WAIT: Duration = Duration::from_secs(15);

/// Sends `authorization: Bearer <token>` (or nothing).
#[derive(Debug, Clone)]
pub struct Auth(pub Option<String>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(token) = &self.0
            && let Ok(value) = format!("Bearer {token}").parse()
        {
            request.metadata_mut().insert("authorization", value);
        }
        Ok(request)
    }
}

pub type Jobs = JobServiceClient<InterceptedService<Channel, Auth>>;
pub type Workers = WorkerServiceClient<InterceptedService<Channel, Auth>>;

/// A config for tests: fast heartbeats, a short peer grace, the token, an output root of its
/// own. `database_url` is the caller's.
pub fn test_config(database_url: &str) -> CoordinatorConfig {
    let output_root = std::env::temp_dir().join(format!("sgwam-faults-{}", std::process::id()));
    let mut config = CoordinatorConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: None,
        database_url: database_url.into(),
        auth_token: Some(TOKEN.into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 800,
        schedule_interval_ms: 100,
        output_root: output_root.display().to_string(),
        ..CoordinatorConfig::default()
    };
    config.restart.peer_failure_grace_ms = 300;
    config
}

/// A lazily connecting channel to the coordinator at `addr` (it reconnects after a restart).
pub fn channel(addr: std::net::SocketAddr) -> Channel {
    Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect_lazy()
}

/// Job and worker clients with the token.
pub fn clients(running: &RunningCoordinator) -> (Jobs, Workers) {
    let channel = channel(running.grpc_addr);
    (
        JobServiceClient::with_interceptor(channel.clone(), Auth(Some(TOKEN.into()))),
        WorkerServiceClient::with_interceptor(channel, Auth(Some(TOKEN.into()))),
    )
}

/// A CPU job of `world_size` ranks.
pub fn job_spec(name: &str, world_size: u32, max_restarts: Option<u32>) -> JobSpec {
    JobSpec {
        name: name.into(),
        world_size: Some(world_size),
        device: DeviceKind::Cpu as i32,
        max_restarts,
        checkpoint_every: Some(2),
        training: Some(TrainingConfig {
            total_steps: Some(10),
            warmup_steps: Some(1),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub async fn submit(jobs: &mut Jobs, spec: JobSpec) -> Job {
    jobs.submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap()
}

pub async fn get_job(jobs: &mut Jobs, job_id: &str) -> Job {
    jobs.get_job(GetJobRequest {
        job_id: job_id.into(),
    })
    .await
    .unwrap()
    .into_inner()
    .job
    .unwrap()
}

/// Polls until the job satisfies `done`.
pub async fn wait_for(jobs: &mut Jobs, job_id: &str, done: impl Fn(&Job) -> bool) -> Job {
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        let job = get_job(jobs, job_id).await;
        if done(&job) {
            return job;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "job {job_id} never got there: {job:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub async fn wait_for_state(jobs: &mut Jobs, job_id: &str, state: JobState) -> Job {
    wait_for(jobs, job_id, |job| job.state == state as i32).await
}

/// The (step, run) of every visible point of `name`.
pub async fn curve(
    jobs: &mut Jobs,
    job_id: &str,
    name: &str,
    run_id: Option<u32>,
) -> Vec<(u64, u32)> {
    let series = jobs
        .get_metrics(GetMetricsRequest {
            job_id: job_id.into(),
            names: vec![name.into()],
            run_id,
            max_points: 100_000,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .series;
    series[0]
        .points
        .iter()
        .map(|p| (p.step, p.run_id))
        .collect()
}

/// A fake worker: registered, assignment stream open, heartbeating in the background the run
/// it says it is in ([`FakeWorker::set_running`]); it registers again under its id when the
/// coordinator asks, like the real agent.
pub struct FakeWorker {
    pub client: Workers,
    pub worker_id: String,
    stream: Option<Streaming<WatchAssignmentsResponse>>,
    running: Arc<Mutex<Option<(String, u32)>>>,
    heartbeats: tokio::task::JoinHandle<()>,
}

impl Drop for FakeWorker {
    fn drop(&mut self) {
        self.heartbeats.abort();
    }
}

fn capabilities() -> WorkerCapabilities {
    WorkerCapabilities {
        device_kind: DeviceKind::Cpu as i32,
        device_count: 1,
        memory_bytes: 8 << 30,
        hostname: "localhost".into(),
    }
}

impl FakeWorker {
    /// Registers (under `worker_id` when given) and opens the stream.
    pub async fn join(client: &Workers, worker_id: Option<&str>) -> FakeWorker {
        let mut client = client.clone();
        let registered = client
            .register(RegisterRequest {
                worker_id: worker_id.unwrap_or_default().into(),
                capabilities: Some(capabilities()),
                version: "test".into(),
            })
            .await
            .unwrap()
            .into_inner();
        let running: Arc<Mutex<Option<(String, u32)>>> = Arc::default();
        let heartbeats = spawn_heartbeats(
            client.clone(),
            registered.worker_id.clone(),
            running.clone(),
        );
        let mut worker = FakeWorker {
            client,
            worker_id: registered.worker_id,
            stream: None,
            running,
            heartbeats,
        };
        worker.reopen().await;
        worker
    }

    /// Opens the assignment stream again (after a coordinator restart).
    /// Retries while the coordinator does not know it yet (it re-registers in the background).
    pub async fn reopen(&mut self) {
        let deadline = tokio::time::Instant::now() + WAIT;
        loop {
            let request = WatchAssignmentsRequest {
                worker_id: self.worker_id.clone(),
            };
            match self.client.watch_assignments(request).await {
                Ok(stream) => {
                    self.stream = Some(stream.into_inner());
                    return;
                }
                Err(status) => assert!(
                    tokio::time::Instant::now() < deadline,
                    "cannot reopen the stream: {status}"
                ),
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// What its heartbeats say it runs.
    pub fn set_running(&self, assignment: Option<&Assignment>) {
        *self.running.lock().unwrap() = assignment.map(|a| (a.job_id.clone(), a.run_id));
    }

    /// Stops the background heartbeats, as a killed worker would.
    pub fn go_silent(&self) {
        self.heartbeats.abort();
    }

    pub async fn next_event(&mut self) -> Event {
        let stream = self.stream.as_mut().expect("stream open");
        let message = tokio::time::timeout(WAIT, stream.message())
            .await
            .expect("an event in time");
        message
            .unwrap()
            .expect("stream open")
            .event
            .expect("event set")
    }

    /// Waits until the coordinator ends the assignment stream (as a shutdown does), skipping
    /// the events before the end.
    pub async fn wait_for_stream_end(&mut self) {
        let stream = self.stream.as_mut().expect("stream open");
        loop {
            let message = tokio::time::timeout(WAIT, stream.message())
                .await
                .expect("the assignment stream ended in time");
            if !matches!(message, Ok(Some(_))) {
                self.stream = None;
                return;
            }
        }
    }

    /// The next assignment (stops of older runs before it are skipped).
    pub async fn assignment(&mut self) -> Assignment {
        loop {
            match self.next_event().await {
                Event::Assignment(assignment) => return assignment,
                Event::Stop(_) => continue,
            }
        }
    }

    /// Takes the next assignment, heartbeats it and reports RUNNING.
    pub async fn start(&mut self) -> Assignment {
        let assignment = self.assignment().await;
        self.set_running(Some(&assignment));
        self.report_state(&assignment, RunState::Running, FailureKind::Unspecified, "")
            .await
            .unwrap();
        assignment
    }

    pub async fn heartbeat(&mut self, running: Option<&Assignment>) -> HeartbeatResponse {
        let request = HeartbeatRequest {
            worker_id: self.worker_id.clone(),
            job_id: running.map(|a| a.job_id.clone()).unwrap_or_default(),
            run_id: running.map_or(0, |a| a.run_id),
            step: 0,
        };
        self.client.heartbeat(request).await.unwrap().into_inner()
    }

    /// Waits until a heartbeat about `assignment` carries a stop order.
    pub async fn wait_for_stop(&mut self, assignment: &Assignment) -> StopRun {
        let deadline = tokio::time::Instant::now() + WAIT;
        loop {
            if let Some(stop) = self.heartbeat(Some(assignment)).await.stop {
                return stop;
            }
            assert!(tokio::time::Instant::now() < deadline, "no stop order came");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    pub async fn report_state(
        &mut self,
        assignment: &Assignment,
        state: RunState,
        kind: FailureKind,
        reason: &str,
    ) -> Result<ReportRunStateResponse, Status> {
        let request = ReportRunStateRequest {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: assignment.run_id,
            rank: assignment.rank,
            state: state as i32,
            reason: reason.into(),
            failure_kind: kind as i32,
        };
        let answer = self.client.report_run_state(request).await;
        if matches!(
            state,
            RunState::Succeeded | RunState::Failed | RunState::Cancelled
        ) {
            self.set_running(None);
        }
        answer.map(|response| response.into_inner())
    }

    pub async fn report_metrics(
        &mut self,
        assignment: &Assignment,
        steps: std::ops::RangeInclusive<u64>,
    ) -> Result<ReportMetricsResponse, Status> {
        let points = steps
            .map(|step| MetricPoint {
                name: "loss/total".into(),
                step,
                value: 2.0 / (step as f64 + 1.0),
                wall_time_unix_ms: 0,
            })
            .collect();
        let request = ReportMetricsRequest {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: assignment.run_id,
            points,
        };
        self.client
            .report_metrics(request)
            .await
            .map(|response| response.into_inner())
    }

    pub async fn report_checkpoint(&mut self, assignment: &Assignment, step: u64) {
        let request = ReportCheckpointRequest {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id.clone(),
            run_id: assignment.run_id,
            step,
            uri: checkpoint_uri(&assignment.job_id, step),
            metrics: Default::default(),
            retired_steps: Vec::new(),
        };
        self.client.report_checkpoint(request).await.unwrap();
    }
}

/// Where the fake workers say a checkpoint is.
pub fn checkpoint_uri(job_id: &str, step: u64) -> String {
    format!("file:///ckpt/job-{job_id}/step-{step:08}")
}

fn spawn_heartbeats(
    mut client: Workers,
    worker_id: String,
    running: Arc<Mutex<Option<(String, u32)>>>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            let current = running.lock().unwrap().clone();
            let beat = HeartbeatRequest {
                worker_id: worker_id.clone(),
                job_id: current.as_ref().map(|c| c.0.clone()).unwrap_or_default(),
                run_id: current.as_ref().map_or(0, |c| c.1),
                step: 0,
            };
            if let Ok(answer) = client.heartbeat(beat).await
                && answer.into_inner().reregister
            {
                let _ = client
                    .register(RegisterRequest {
                        worker_id: worker_id.clone(),
                        capabilities: Some(capabilities()),
                        version: "test".into(),
                    })
                    .await;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}
