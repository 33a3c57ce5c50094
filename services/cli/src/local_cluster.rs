//! A cluster of the real binaries on loopback: one `sgwam-coordinator` (a SQLite file under the
//! cluster's directory, a local output root, a bearer token) and `sgwam-worker`s started and
//! stopped by name, each logging to `<name>.log` (standard output) and `<name>.err` (standard
//! error) in that directory. `sgwam demo`, `sgwam replicate` and the workspace's cluster tests
//! all start their clusters here.
//!
//! The coordinator runs from a config file in the directory on a port fixed at start, so a
//! coordinator killed and started again ([`LocalCluster::kill_coordinator`],
//! [`LocalCluster::start_coordinator`]) is found where the old one was and carries on from the
//! same database. Dropping the cluster kills every process it started.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::client::{JobClient, SweepClient, connect, connect_sweeps};

/// Why a cluster could not be started or driven.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    /// A binary is not in the binaries' folder.
    #[error(
        "{path} not found: build the workspace's binaries first (cargo build --workspace --bins)"
    )]
    MissingBinary {
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A file or folder of the cluster could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A process could not be started.
    #[error("starting {binary}: {source}")]
    Spawn {
        /// The binary.
        binary: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A process of the cluster ended while it should run.
    #[error("{name} exited with {status} (see {log})")]
    Exited {
        /// `coordinator` or the worker's name.
        name: String,
        /// How it ended.
        status: std::process::ExitStatus,
        /// Its standard error.
        log: PathBuf,
    },
    /// The coordinator did not accept connections in time.
    #[error("the coordinator did not listen on {addr} within {seconds} s (see {log})")]
    NotListening {
        /// Its gRPC address.
        addr: SocketAddr,
        /// How long was waited.
        seconds: u64,
        /// Its standard error.
        log: PathBuf,
    },
    /// The config file could not be written as YAML.
    #[error("the coordinator's config: {0}")]
    Config(#[from] serde_yaml::Error),
    /// A name the cluster does not know, or knows already.
    #[error("{0}")]
    Name(String),
    /// The client could not connect.
    #[error("connecting to the coordinator: {0:#}")]
    Connect(anyhow::Error),
}

type Result<T> = std::result::Result<T, ClusterError>;

/// How the coordinator of a [`LocalCluster`] runs.
#[derive(Debug, Clone)]
pub struct CoordinatorOptions {
    /// Serve the HTTP endpoint (dashboard, `/metrics`) on a port of its own.
    pub http: bool,
    /// The period workers heartbeat at.
    pub heartbeat_interval_ms: u64,
    /// A worker not heard from for this long is dropped and its gang stopped.
    pub heartbeat_timeout_ms: u64,
    /// How often the scheduler runs when nothing wakes it.
    pub schedule_interval_ms: u64,
    /// The `restart:` section of the coordinator's config (the restart policy's fields).
    pub restart: serde_yaml::Mapping,
}

impl Default for CoordinatorOptions {
    /// Short periods, so that a cluster on one machine schedules and notices a lost worker
    /// within a second; the coordinator's own defaults are sized for a network.
    fn default() -> CoordinatorOptions {
        CoordinatorOptions {
            http: false,
            heartbeat_interval_ms: 200,
            heartbeat_timeout_ms: 10_000,
            schedule_interval_ms: 200,
            restart: serde_yaml::Mapping::new(),
        }
    }
}

/// How a worker of a [`LocalCluster`] runs.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// `cpu`, `cuda`, `cuda:N`.
    pub device: String,
    /// libtorch intra-op threads (0: libtorch's default, one per core).
    pub threads: u32,
    /// Variables added to the worker's environment (object-store credentials, ...).
    pub env: Vec<(String, String)>,
}

impl Default for WorkerOptions {
    fn default() -> WorkerOptions {
        WorkerOptions {
            device: "cpu".into(),
            threads: 1,
            env: Vec::new(),
        }
    }
}

/// What a [`LocalCluster`] is started with.
#[derive(Debug, Clone)]
pub struct ClusterSpec {
    /// Where the binaries are (`target/debug`, the folder of the running `sgwam`).
    pub bin_dir: PathBuf,
    /// The cluster's folder: config, database, logs, and `out/` unless `output_root` says.
    pub dir: PathBuf,
    /// The bearer token every process and client uses.
    pub token: String,
    /// Where jobs without an `output_url` write (default `<dir>/out`).
    pub output_root: Option<PathBuf>,
    pub coordinator: CoordinatorOptions,
}

/// The coordinator's config file, as `sgwam-coordinator --config` reads it.
#[derive(Debug, Serialize)]
struct CoordinatorFile {
    grpc_addr: SocketAddr,
    http_addr: Option<SocketAddr>,
    database_url: String,
    auth_token: String,
    heartbeat_interval_ms: u64,
    heartbeat_timeout_ms: u64,
    schedule_interval_ms: u64,
    output_root: PathBuf,
    #[serde(skip_serializing_if = "serde_yaml::Mapping::is_empty")]
    restart: serde_yaml::Mapping,
}

/// A started cluster; every process it started is killed when it is dropped.
#[derive(Debug)]
pub struct LocalCluster {
    spec: ClusterSpec,
    grpc_addr: SocketAddr,
    http_addr: Option<SocketAddr>,
    config: PathBuf,
    coordinator: Option<Child>,
    workers: BTreeMap<String, Child>,
}

impl Drop for LocalCluster {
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

/// `bin_dir/name`, if it exists.
pub fn binary_in(bin_dir: &Path, name: &str) -> Result<PathBuf> {
    let path = bin_dir.join(name);
    if !path.exists() {
        return Err(ClusterError::MissingBinary { path });
    }
    Ok(path)
}

/// The folder of the running executable: where `sgwam` finds the other binaries it starts.
pub fn current_bin_dir() -> std::io::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    exe.parent()
        .map(Path::to_path_buf)
        .ok_or_else(|| std::io::Error::other("the executable has no folder"))
}

/// A loopback port nothing listens on right now.
pub fn free_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> ClusterError + '_ {
    move |source| ClusterError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A log file of the cluster, appended to (a restarted process continues its log).
fn log_file(path: &Path) -> Result<File> {
    OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io_error(path))
}

fn loopback(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

impl LocalCluster {
    /// Writes the coordinator's config into `spec.dir` (created if missing) and starts the
    /// coordinator; workers are started with [`LocalCluster::start_worker`].
    pub fn start(spec: ClusterSpec) -> Result<LocalCluster> {
        std::fs::create_dir_all(&spec.dir).map_err(io_error(&spec.dir))?;
        binary_in(&spec.bin_dir, "sgwam-coordinator")?;
        binary_in(&spec.bin_dir, "sgwam-worker")?;
        let port = |_| free_port().map_err(io_error(&spec.dir));
        let grpc_addr = loopback(port(())?);
        let http_addr = if spec.coordinator.http {
            Some(loopback(port(())?))
        } else {
            None
        };
        let file = CoordinatorFile {
            grpc_addr,
            http_addr,
            database_url: format!("sqlite://{}?mode=rwc", spec.dir.join("jobs.db").display()),
            auth_token: spec.token.clone(),
            heartbeat_interval_ms: spec.coordinator.heartbeat_interval_ms,
            heartbeat_timeout_ms: spec.coordinator.heartbeat_timeout_ms,
            schedule_interval_ms: spec.coordinator.schedule_interval_ms,
            output_root: spec
                .output_root
                .clone()
                .unwrap_or_else(|| spec.dir.join("out")),
            restart: spec.coordinator.restart.clone(),
        };
        let config = spec.dir.join("coordinator.yaml");
        std::fs::write(&config, serde_yaml::to_string(&file)?).map_err(io_error(&config))?;
        let mut cluster = LocalCluster {
            spec,
            grpc_addr,
            http_addr,
            config,
            coordinator: None,
            workers: BTreeMap::new(),
        };
        cluster.start_coordinator()?;
        Ok(cluster)
    }

    /// The cluster's folder.
    pub fn dir(&self) -> &Path {
        &self.spec.dir
    }

    /// The bearer token.
    pub fn token(&self) -> &str {
        &self.spec.token
    }

    /// The coordinator's gRPC URL, `http://127.0.0.1:<port>`.
    pub fn grpc_url(&self) -> String {
        format!("http://{}", self.grpc_addr)
    }

    /// The coordinator's HTTP URL, when it serves one.
    pub fn http_url(&self) -> Option<String> {
        self.http_addr.map(|addr| format!("http://{addr}"))
    }

    /// Where the job store is.
    pub fn database(&self) -> PathBuf {
        self.spec.dir.join("jobs.db")
    }

    /// A binary of the cluster's binaries' folder.
    pub fn binary(&self, name: &str) -> Result<PathBuf> {
        binary_in(&self.spec.bin_dir, name)
    }

    /// The log files (standard output, standard error) of `name`.
    pub fn logs(&self, name: &str) -> (PathBuf, PathBuf) {
        (
            self.spec.dir.join(format!("{name}.log")),
            self.spec.dir.join(format!("{name}.err")),
        )
    }

    fn spawn(&self, name: &str, command: &mut Command) -> Result<Child> {
        let (out, err) = self.logs(name);
        command
            .stdout(Stdio::from(log_file(&out)?))
            .stderr(Stdio::from(log_file(&err)?))
            .stdin(Stdio::null())
            .spawn()
            .map_err(|source| ClusterError::Spawn {
                binary: PathBuf::from(command.get_program()),
                source,
            })
    }

    /// Starts the coordinator (again) on the same config, database and port.
    pub fn start_coordinator(&mut self) -> Result<()> {
        if self.coordinator.is_some() {
            return Err(ClusterError::Name("the coordinator runs already".into()));
        }
        let mut command = Command::new(self.binary("sgwam-coordinator")?);
        command.arg("--config").arg(&self.config);
        self.coordinator = Some(self.spawn("coordinator", &mut command)?);
        Ok(())
    }

    /// SIGKILLs the coordinator and waits until it is gone.
    pub fn kill_coordinator(&mut self) -> Result<()> {
        let mut child = self
            .coordinator
            .take()
            .ok_or_else(|| ClusterError::Name("no coordinator runs".into()))?;
        let _ = child.kill();
        child.wait().map_err(io_error(&self.spec.dir))?;
        Ok(())
    }

    /// Starts a worker registering as `name` (its id at the coordinator, and its logs' name).
    pub fn start_worker(&mut self, name: &str, options: &WorkerOptions) -> Result<()> {
        if self.workers.contains_key(name) {
            return Err(ClusterError::Name(format!("worker {name} runs already")));
        }
        let mut command = Command::new(self.binary("sgwam-worker")?);
        command
            .arg("--coordinator")
            .arg(self.grpc_url())
            .args(["--device", &options.device])
            .args(["--threads", &options.threads.to_string()])
            .args(["--worker-id", name])
            .envs(options.env.iter().map(|(key, value)| (key, value)))
            .env("SGWAM_AUTH_TOKEN", &self.spec.token);
        let child = self.spawn(name, &mut command)?;
        self.workers.insert(name.to_string(), child);
        Ok(())
    }

    /// Starts `count` workers named `worker-0`, `worker-1`, ...
    pub fn start_workers(&mut self, count: usize, options: &WorkerOptions) -> Result<()> {
        for rank in 0..count {
            self.start_worker(&format!("worker-{rank}"), options)?;
        }
        Ok(())
    }

    /// SIGKILLs the worker `name` and waits until it is gone.
    pub fn kill_worker(&mut self, name: &str) -> Result<()> {
        let mut child = self
            .workers
            .remove(name)
            .ok_or_else(|| ClusterError::Name(format!("no worker {name} runs")))?;
        let _ = child.kill();
        child.wait().map_err(io_error(&self.spec.dir))?;
        Ok(())
    }

    /// Fails with the first process that has exited.
    pub fn check_running(&mut self) -> Result<()> {
        let mut processes: Vec<(&str, &mut Child)> = Vec::new();
        if let Some(child) = self.coordinator.as_mut() {
            processes.push(("coordinator", child));
        }
        for (name, child) in self.workers.iter_mut() {
            processes.push((name, child));
        }
        for (name, child) in processes {
            if let Some(status) = child.try_wait().map_err(io_error(&self.spec.dir))? {
                return Err(ClusterError::Exited {
                    name: name.to_string(),
                    status,
                    log: self.spec.dir.join(format!("{name}.err")),
                });
            }
        }
        Ok(())
    }

    /// Waits until the coordinator accepts connections, failing early if a process exits.
    pub fn wait_until_listening(&mut self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            self.check_running()?;
            if TcpStream::connect_timeout(&self.grpc_addr, Duration::from_millis(200)).is_ok() {
                return Ok(());
            }
            if Instant::now() > deadline {
                return Err(ClusterError::NotListening {
                    addr: self.grpc_addr,
                    seconds: timeout.as_secs(),
                    log: self.logs("coordinator").1,
                });
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A job client with the token, once the coordinator listens (within `timeout`).
    pub async fn jobs(&mut self, timeout: Duration) -> Result<JobClient> {
        self.wait_until_listening(timeout)?;
        connect(&self.grpc_url(), Some(&self.spec.token), None)
            .await
            .map_err(ClusterError::Connect)
    }

    /// A sweep client with the token, once the coordinator listens (within `timeout`).
    pub async fn sweeps(&mut self, timeout: Duration) -> Result<SweepClient> {
        self.wait_until_listening(timeout)?;
        connect_sweeps(&self.grpc_url(), Some(&self.spec.token), None)
            .await
            .map_err(ClusterError::Connect)
    }

    /// `sgwam --coordinator <this cluster>` with the token, to add a command to and run.
    pub fn sgwam(&self) -> Result<Command> {
        let mut command = Command::new(self.binary("sgwam")?);
        command
            .arg("--coordinator")
            .arg(self.grpc_url())
            .env("SGWAM_AUTH_TOKEN", &self.spec.token);
        Ok(command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("sgwam-cli-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_missing_binary_is_named() {
        let dir = scratch("no-binaries");
        let error = LocalCluster::start(ClusterSpec {
            bin_dir: dir.clone(),
            dir: dir.join("cluster"),
            token: "t".into(),
            output_root: None,
            coordinator: CoordinatorOptions::default(),
        })
        .unwrap_err();
        let message = error.to_string();
        assert!(
            message.contains(&dir.join("sgwam-coordinator").display().to_string()),
            "{message}"
        );
        assert!(message.contains("cargo build"), "{message}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_config_file_is_what_the_coordinator_reads() {
        let mut restart = serde_yaml::Mapping::new();
        restart.insert("peer_failure_grace_ms".into(), 500.into());
        let file = CoordinatorFile {
            grpc_addr: loopback(5000),
            http_addr: None,
            database_url: "sqlite:///tmp/x/jobs.db?mode=rwc".into(),
            auth_token: "secret".into(),
            heartbeat_interval_ms: 200,
            heartbeat_timeout_ms: 2_000,
            schedule_interval_ms: 200,
            output_root: "/tmp/x/out".into(),
            restart,
        };
        let text = serde_yaml::to_string(&file).unwrap();
        // The coordinator's own config type (deny_unknown_fields) reads it back.
        let config: sgwam_coordinator::config::CoordinatorConfig =
            serde_yaml::from_str(&text).unwrap();
        assert_eq!(config.grpc_addr, loopback(5000));
        assert_eq!(config.http_addr, None);
        assert_eq!(config.auth_token.as_deref(), Some("secret"));
        assert_eq!(config.heartbeat_timeout_ms, 2_000);
        assert_eq!(config.output_root, "/tmp/x/out");
        assert_eq!(config.restart.peer_failure_grace_ms, 500);
    }
}
