//! The workspace tests' clusters of the real binaries on loopback: `sgwam_cli`'s
//! [`LocalCluster`] (the launcher `sgwam demo` and `sgwam replicate` use) over the binaries of
//! this target folder, in a fresh directory named after the test, with one token. The fault
//! tests kill (SIGKILL) and start its processes again; the coordinator keeps its port and
//! SQLite file across restarts. Every process is killed on drop, and the directory removed
//! unless the test is failing (its logs stay for reading).

use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, Instant};

pub use sgwam_cli::client::{JobClient, SweepClient};
use sgwam_cli::local_cluster::{ClusterSpec, CoordinatorOptions, LocalCluster, WorkerOptions};
use sgwam_proto::v1::{GetJobRequest, Job, JobSpec, JobState, SubmitJobRequest};

/// The bearer token of test clusters.
pub const TOKEN: &str = "cluster-test-token";

/// How long a test waits for the coordinator to listen.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// Coordinator and workers of one test.
pub struct Cluster {
    /// Logs (`<process>.log` and `.err`), the database, `out/` with the checkpoints.
    pub dir: PathBuf,
    /// `http://127.0.0.1:<port>`.
    pub address: String,
    /// The HTTP endpoint (dashboard, `/metrics`) of a cluster from [`Cluster::with_workers`].
    pub http_url: Option<String>,
    local: Option<LocalCluster>,
    /// Variables set for every worker started from now on (object-store settings).
    worker_env: Vec<(String, String)>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // The processes first, then their folder.
        drop(self.local.take());
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The folder of the workspace's built binaries: target/<profile>, above the test's `deps/`.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary has a path");
    exe.parent()
        .and_then(Path::parent)
        .expect("tests run from target/<profile>/deps")
        .to_path_buf()
}

/// A built binary of the workspace (`cargo build --workspace --bins` first).
pub fn binary(name: &str) -> PathBuf {
    sgwam_cli::local_cluster::binary_in(&bin_dir(), name).unwrap_or_else(|error| panic!("{error}"))
}

impl Cluster {
    /// A cluster in a fresh directory named after the test; `restart_yaml` holds the lines of
    /// the `restart:` section of the coordinator's config (indented by two spaces), or is
    /// empty. The coordinator is started; workers are started by name.
    pub fn start(name: &str, heartbeat_timeout_ms: u64, restart_yaml: &str) -> Cluster {
        #[derive(serde::Deserialize)]
        struct Section {
            restart: Option<serde_yaml::Mapping>,
        }
        let section: Section = serde_yaml::from_str(&format!("restart:\n{restart_yaml}\n"))
            .unwrap_or_else(|error| panic!("restart settings `{restart_yaml}`: {error}"));
        let restart = section.restart.unwrap_or_default();
        Cluster::launch(
            name,
            CoordinatorOptions {
                heartbeat_timeout_ms,
                restart,
                ..CoordinatorOptions::default()
            },
        )
    }

    /// A cluster with its HTTP endpoint and `workers` CPU workers (one libtorch thread each)
    /// named `worker-0`, `worker-1`, ...
    pub fn with_workers(name: &str, workers: usize) -> Cluster {
        let mut cluster = Cluster::launch(
            name,
            CoordinatorOptions {
                http: true,
                ..CoordinatorOptions::default()
            },
        );
        for rank in 0..workers {
            cluster.start_worker(&format!("worker-{rank}"));
        }
        cluster
    }

    fn launch(name: &str, coordinator: CoordinatorOptions) -> Cluster {
        let dir = std::env::temp_dir().join(format!("sgwam-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let local = LocalCluster::start(ClusterSpec {
            bin_dir: bin_dir(),
            dir: dir.clone(),
            token: TOKEN.into(),
            output_root: None,
            coordinator,
        })
        .unwrap_or_else(|error| panic!("starting the cluster: {error}"));
        Cluster {
            dir,
            address: local.grpc_url(),
            http_url: local.http_url(),
            local: Some(local),
            worker_env: Vec::new(),
        }
    }

    fn local(&mut self) -> &mut LocalCluster {
        self.local.as_mut().expect("a started cluster")
    }

    /// Starts the coordinator (again) on the same config, database and port.
    pub fn start_coordinator(&mut self) {
        self.local()
            .start_coordinator()
            .unwrap_or_else(|error| panic!("{error}"));
    }

    /// SIGKILLs the coordinator and waits until it is gone.
    pub fn kill_coordinator(&mut self) {
        self.local()
            .kill_coordinator()
            .unwrap_or_else(|error| panic!("{error}"));
    }

    /// Sets `vars` in the environment of the workers started after this call.
    pub fn set_worker_env(&mut self, vars: Vec<(String, String)>) {
        self.worker_env = vars;
    }

    /// Starts a CPU worker (one libtorch thread) registering as `worker_id`.
    pub fn start_worker(&mut self, worker_id: &str) {
        let options = WorkerOptions {
            env: self.worker_env.clone(),
            ..WorkerOptions::default()
        };
        self.local()
            .start_worker(worker_id, &options)
            .unwrap_or_else(|error| panic!("{error}"));
    }

    /// SIGKILLs a worker and waits until it is gone.
    pub fn kill_worker(&mut self, worker_id: &str) {
        self.local()
            .kill_worker(worker_id)
            .unwrap_or_else(|error| panic!("{error}"));
    }

    /// A job client, once the coordinator listens.
    pub async fn jobs(&mut self) -> JobClient {
        self.local()
            .jobs(START_TIMEOUT)
            .await
            .unwrap_or_else(|error| panic!("{error}"))
    }

    /// A sweep client, once the coordinator listens.
    pub async fn sweeps(&mut self) -> SweepClient {
        self.local()
            .sweeps(START_TIMEOUT)
            .await
            .unwrap_or_else(|error| panic!("{error}"))
    }

    /// Runs the `sgwam` CLI against this cluster to its end, whatever its status.
    pub fn sgwam_output(&self, args: &[&str]) -> Output {
        self.local
            .as_ref()
            .expect("a started cluster")
            .sgwam()
            .unwrap_or_else(|error| panic!("{error}"))
            .args(args)
            .output()
            .expect("sgwam runs")
    }

    /// Runs the `sgwam` CLI against this cluster and returns its standard output; panics with
    /// its standard error if it fails.
    pub fn sgwam(&self, args: &[&str]) -> String {
        let output = self.sgwam_output(args);
        assert!(
            output.status.success(),
            "sgwam {args:?} failed: {}\n{}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8(output.stdout).expect("UTF-8 output")
    }

    /// Runs `sgwam args... --json` and returns its document.
    pub fn sgwam_json(&self, args: &[&str]) -> serde_json::Value {
        let mut args = args.to_vec();
        args.push("--json");
        let text = self.sgwam(&args);
        serde_json::from_str(&text)
            .unwrap_or_else(|error| panic!("sgwam {args:?} printed no JSON ({error}):\n{text}"))
    }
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
