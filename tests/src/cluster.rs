//! A cluster of the real binaries on loopback whose processes the fault tests kill (SIGKILL)
//! and start again: one `sgwam-coordinator` (a SQLite file, a fixed port, so a restarted one
//! is found where the old one was) and named `sgwam-worker`s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sgwam_proto::v1::job_service_client::JobServiceClient;
use sgwam_proto::v1::{GetJobRequest, Job, JobSpec, JobState, SubmitJobRequest};
use tonic::transport::Channel;

/// The bearer token of test clusters.
pub const TOKEN: &str = "fault-test-token";

/// A job client with the token.
pub type JobClient = JobServiceClient<
    tonic::service::interceptor::InterceptedService<
        Channel,
        fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>,
    >,
>;

/// Coordinator and workers of one test; every process is killed on drop.
pub struct Cluster {
    /// Logs, the database, checkpoints.
    pub dir: PathBuf,
    /// `http://127.0.0.1:<port>`.
    pub address: String,
    config: PathBuf,
    coordinator: Option<Child>,
    coordinator_starts: usize,
    workers: BTreeMap<String, Child>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if let Some(mut child) = self.coordinator.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        for child in self.workers.values_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// A built binary of the workspace (`cargo build --workspace --bins` first).
pub fn binary(name: &str) -> PathBuf {
    // target/debug/deps/<test>-<hash> -> target/debug/<name>
    let exe = std::env::current_exe().expect("the test binary has a path");
    let path = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/debug")
        .join(name);
    assert!(
        path.exists(),
        "{} is missing: run `cargo build --workspace --bins` first",
        path.display()
    );
    path
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|address| address.port())
        .expect("a free loopback port")
}

fn log(dir: &Path, name: &str) -> Stdio {
    Stdio::from(std::fs::File::create(dir.join(name)).expect("a log file"))
}

impl Cluster {
    /// A cluster in a fresh directory named after the test; `restart_yaml` is the `restart:`
    /// section of the coordinator's config (indented by two spaces), or empty. The coordinator
    /// is started; workers are started by name.
    pub fn start(name: &str, heartbeat_timeout_ms: u64, restart_yaml: &str) -> Cluster {
        let dir = std::env::temp_dir().join(format!("sgwam-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("the cluster directory");
        let port = free_port();
        let config = dir.join("coordinator.yaml");
        let restart = if restart_yaml.is_empty() {
            String::new()
        } else {
            format!("restart:\n{restart_yaml}\n")
        };
        let yaml = format!(
            "grpc_addr: 127.0.0.1:{port}\nhttp_addr: null\n\
             database_url: sqlite://{db}?mode=rwc\nauth_token: {TOKEN}\n\
             heartbeat_interval_ms: 200\nheartbeat_timeout_ms: {heartbeat_timeout_ms}\n\
             schedule_interval_ms: 200\noutput_root: {out}\n{restart}",
            db = dir.join("jobs.db").display(),
            out = dir.join("out").display(),
        );
        std::fs::write(&config, yaml).expect("the coordinator config");
        let mut cluster = Cluster {
            dir,
            address: format!("http://127.0.0.1:{port}"),
            config,
            coordinator: None,
            coordinator_starts: 0,
            workers: BTreeMap::new(),
        };
        cluster.start_coordinator();
        cluster
    }

    /// Starts the coordinator (again) on the same config, database and port.
    pub fn start_coordinator(&mut self) {
        assert!(self.coordinator.is_none(), "the coordinator runs already");
        let n = self.coordinator_starts;
        self.coordinator_starts += 1;
        let child = Command::new(binary("sgwam-coordinator"))
            .arg("--config")
            .arg(&self.config)
            .stdout(log(&self.dir, &format!("coordinator-{n}.log")))
            .stderr(log(&self.dir, &format!("coordinator-{n}.err")))
            .spawn()
            .expect("spawning the coordinator");
        self.coordinator = Some(child);
    }

    /// SIGKILLs the coordinator and waits until it is gone.
    pub fn kill_coordinator(&mut self) {
        let mut child = self.coordinator.take().expect("a running coordinator");
        child.kill().expect("SIGKILL");
        child.wait().expect("reaping the coordinator");
    }

    /// Starts a CPU worker (one libtorch thread) registering as `worker_id`.
    pub fn start_worker(&mut self, worker_id: &str) {
        let child = Command::new(binary("sgwam-worker"))
            .args(["--coordinator", &self.address, "--device", "cpu"])
            .args(["--threads", "1", "--worker-id", worker_id])
            .env("SGWAM_AUTH_TOKEN", TOKEN)
            .stdout(log(&self.dir, &format!("{worker_id}.log")))
            .stderr(log(&self.dir, &format!("{worker_id}.err")))
            .spawn()
            .expect("spawning a worker");
        self.workers.insert(worker_id.to_string(), child);
    }

    /// SIGKILLs a worker and waits until it is gone.
    pub fn kill_worker(&mut self, worker_id: &str) {
        let mut child = self.workers.remove(worker_id).expect("a running worker");
        child.kill().expect("SIGKILL");
        child.wait().expect("reaping the worker");
    }

    /// A job client, once the coordinator answers.
    pub async fn jobs(&self) -> JobClient {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(channel) = Channel::from_shared(self.address.clone())
                .expect("a valid URL")
                .connect()
                .await
            {
                return JobServiceClient::with_interceptor(channel, with_token as fn(_) -> _);
            }
            assert!(Instant::now() < deadline, "the coordinator did not come up");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

fn with_token(mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    let value = format!("Bearer {TOKEN}")
        .parse()
        .map_err(|_| tonic::Status::internal("token"))?;
    request.metadata_mut().insert("authorization", value);
    Ok(request)
}

/// Submits `spec` and returns the new job's id.
pub async fn submit(client: &mut JobClient, spec: JobSpec) -> String {
    client
        .submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .expect("SubmitJob")
        .into_inner()
        .job
        .expect("a job")
        .job_id
}

/// The job now; retries while the coordinator is away (it may be restarting).
pub async fn job(client: &mut JobClient, job_id: &str) -> Job {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let request = GetJobRequest {
            job_id: job_id.into(),
        };
        match client.get_job(request).await {
            Ok(response) => return response.into_inner().job.expect("a job"),
            Err(status) => assert!(Instant::now() < deadline, "GetJob kept failing: {status}"),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Polls (every 50 ms) until `done` holds, failing after `timeout` with the logs' folder.
pub async fn wait_for(
    client: &mut JobClient,
    job_id: &str,
    timeout: Duration,
    logs: &Path,
    done: impl Fn(&Job) -> bool,
) -> Job {
    let deadline = Instant::now() + timeout;
    loop {
        let current = job(client, job_id).await;
        if done(&current) {
            return current;
        }
        assert!(
            Instant::now() < deadline,
            "job {job_id} stuck: {current:?} (logs in {})",
            logs.display()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Whether the job is SUCCEEDED, FAILED or CANCELLED.
pub fn terminal(job: &Job) -> bool {
    matches!(
        JobState::try_from(job.state),
        Ok(JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    )
}
