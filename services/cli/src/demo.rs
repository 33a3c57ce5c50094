//! `sgwam demo`: the README's main job on embedded defaults. It writes a small synthetic store
//! and its teacher-feature cache from a random-weight VGGT teacher (see `demo_teacher`),
//! starts a coordinator (SQLite job store, local object store under the demo directory) and N
//! CPU workers as child processes on loopback, submits a job that trains the small SG-WAM on
//! the store with data parallelism over the workers, follows it with a progress bar, then
//! saves the loss curves as CSV and prints where they and the checkpoints are.
//!
//! The coordinator and workers are the real binaries (next to this one), so the demo crosses
//! every process and network boundary a cluster run crosses; the CLI itself stays free of
//! libtorch.

use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use sgwam_proto::v1::{
    DeviceKind, GetMetricsRequest, JobSpec, ListCheckpointsRequest, SubmitJobRequest,
    TrainingConfig,
};

use crate::client::{JobClient, connect};
use crate::commands::{self, status_error};

/// What `sgwam demo` runs.
#[derive(Debug, Clone)]
pub struct DemoArgs {
    /// Everything the demo writes: job store, logs, checkpoints, curves.
    pub dir: PathBuf,
    pub workers: u32,
    pub steps: u64,
    pub batch_size: u32,
}

/// Child processes that are killed when the demo ends, however it ends.
struct Children(Vec<(String, Child)>);

impl Drop for Children {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    if args.dir.exists() {
        std::fs::remove_dir_all(&args.dir)
            .with_context(|| format!("clearing {}", args.dir.display()))?;
    }
    std::fs::create_dir_all(&args.dir)?;
    let dir = args.dir.canonicalize()?;
    let token = format!(
        "demo-{}-{}",
        std::process::id(),
        Instant::now().elapsed().as_nanos()
    );
    let grpc = format!("127.0.0.1:{}", free_port()?);
    let http = format!("127.0.0.1:{}", free_port()?);
    let address = format!("http://{grpc}");
    let checkpoints = dir.join("checkpoints");

    let data = crate::demo_teacher::prepare(&dir, &sibling_binary("sgwam-dataset")?)?;
    let mut children = Children(Vec::new());
    let coordinator = Command::new(sibling_binary("sgwam-coordinator")?)
        .args(["--grpc-addr", &grpc, "--http-addr", &http])
        .arg("--database-url")
        .arg(format!(
            "sqlite://{}?mode=rwc",
            dir.join("jobs.db").display()
        ))
        .arg("--output-root")
        .arg(&checkpoints)
        .env("SGWAM_AUTH_TOKEN", &token)
        .stdout(log_file(&dir, "coordinator.log")?)
        .stderr(log_file(&dir, "coordinator.log")?)
        .spawn()
        .context("starting sgwam-coordinator")?;
    children.0.push(("coordinator".into(), coordinator));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
    let threads = (cores / args.workers).max(1);
    for rank in 0..args.workers {
        let worker = Command::new(sibling_binary("sgwam-worker")?)
            .args([
                "--coordinator",
                &address,
                "--device",
                "cpu",
                "--threads",
                &threads.to_string(),
            ])
            .env("SGWAM_AUTH_TOKEN", &token)
            .stdout(log_file(&dir, &format!("worker-{rank}.log"))?)
            .stderr(log_file(&dir, &format!("worker-{rank}.log"))?)
            .spawn()
            .context("starting sgwam-worker")?;
        children.0.push((format!("worker {rank}"), worker));
    }
    println!(
        "demo: coordinator on {grpc} (SQLite at {}), {} CPU workers; logs in {}",
        dir.join("jobs.db").display(),
        args.workers,
        dir.display()
    );

    let mut client = connect_when_up(&address, &token, &mut children).await?;
    let mut spec = demo_spec(&args);
    spec.dataset_url = data.store_url.clone();
    spec.teacher_cache_url = data.teacher_cache_url.clone();
    let job = client
        .submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .map_err(status_error)?
        .into_inner()
        .job
        .context("the coordinator returned no job")?;
    println!(
        "submitted job {}: SG-WAM (tiny Qwen3.5 backbone, random init) on the synthetic store, \
         L_geo against the random-weight VGGT teacher ({}), {} steps, {} ranks x batch {}",
        job.job_id,
        crate::demo_teacher::TEACHER_PRESET,
        args.steps,
        args.workers,
        args.batch_size
    );
    let watched = commands::watch(&mut client, &job.job_id).await;
    let curves = save_curves(&mut client, &job.job_id, &dir.join("metrics.csv")).await?;
    let saved = client
        .list_checkpoints(ListCheckpointsRequest {
            job_id: job.job_id.clone(),
            run_id: None,
        })
        .await
        .map_err(status_error)?
        .into_inner()
        .checkpoints;
    watched?;
    println!(
        "loss curves ({curves} series): {}",
        dir.join("metrics.csv").display()
    );
    for checkpoint in &saved {
        println!(
            "checkpoint step {:>5}: {} (online.safetensors + ema.safetensors + optimizer)",
            checkpoint.step, checkpoint.uri
        );
    }
    if saved.is_empty() {
        bail!("the job succeeded but reported no checkpoint");
    }
    Ok(())
}

fn demo_spec(args: &DemoArgs) -> JobSpec {
    JobSpec {
        name: "demo".into(),
        world_size: Some(args.workers),
        device: DeviceKind::Cpu as i32,
        checkpoint_every: Some((args.steps / 3).max(1)),
        training: Some(TrainingConfig {
            backbone_preset: Some("tiny".into()),
            total_steps: Some(args.steps),
            warmup_steps: Some((args.steps / 10).max(1)),
            batch_size: Some(args.batch_size),
            seed: Some(0),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Writes every metric point as `name,step,run_id,value` and returns the number of series.
async fn save_curves(client: &mut JobClient, job_id: &str, path: &Path) -> anyhow::Result<usize> {
    let request = GetMetricsRequest {
        job_id: job_id.into(),
        max_points: 100_000,
        ..Default::default()
    };
    let series = client
        .get_metrics(request)
        .await
        .map_err(status_error)?
        .into_inner()
        .series;
    let mut file = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(file, "name,step,run_id,value")?;
    for s in &series {
        for point in &s.points {
            writeln!(
                file,
                "{},{},{},{}",
                s.name, point.step, point.run_id, point.value
            )?;
        }
    }
    file.flush()?;
    Ok(series.len())
}

async fn connect_when_up(
    address: &str,
    token: &str,
    children: &mut Children,
) -> anyhow::Result<JobClient> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Ok(client) = connect(address, Some(token), None).await {
            return Ok(client);
        }
        for (name, child) in &mut children.0 {
            if let Some(status) = child.try_wait()? {
                bail!("{name} exited with {status} during start-up (see its log)");
            }
        }
        if Instant::now() > deadline {
            bail!("the coordinator did not come up within 60 s");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Runs `sgwam-policy <command> <args>` (next to this binary) in the foreground and fails
/// with its exit status: `sgwam serve` and `sgwam eval` without linking libtorch here.
pub fn run_policy_tool(command: &str, args: &[String]) -> anyhow::Result<()> {
    let status = std::process::Command::new(sibling_binary("sgwam-policy")?)
        .arg(command)
        .args(args)
        .status()
        .context("starting sgwam-policy")?;
    if !status.success() {
        bail!("sgwam-policy {command} failed ({status})");
    }
    Ok(())
}

/// A binary of this workspace, next to the running `sgwam`.
fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let path = exe
        .parent()
        .context("the executable has a folder")?
        .join(name);
    if !path.exists() {
        bail!(
            "{} not found: build the workspace first (cargo build --workspace)",
            path.display()
        );
    }
    Ok(path)
}

fn log_file(dir: &Path, name: &str) -> anyhow::Result<Stdio> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join(name))?;
    Ok(Stdio::from(file))
}

fn free_port() -> anyhow::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}
