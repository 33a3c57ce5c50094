//! `sgwam demo`: the README's main job on embedded defaults. It writes a small synthetic store
//! and its teacher-feature cache from a random-weight VGGT teacher (see `demo_teacher`),
//! starts a [`LocalCluster`] (SQLite job store, local object store under the demo directory,
//! N CPU workers) on loopback, submits a job that trains the small SG-WAM on the store with
//! data parallelism over the workers, follows it with a progress bar, then saves the loss
//! curves as CSV and prints where they and the checkpoints are.
//!
//! The coordinator and workers are the real binaries (next to this one), so the demo crosses
//! every process and network boundary a cluster run crosses; the CLI itself stays free of
//! libtorch.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use sgwam_proto::v1::{
    DeviceKind, GetMetricsRequest, JobSpec, ListCheckpointsRequest, SubmitJobRequest,
    TrainingConfig,
};

use crate::client::JobClient;
use crate::commands::{self, status_error};
use crate::local_cluster::{
    ClusterSpec, CoordinatorOptions, LocalCluster, WorkerOptions, binary_in, current_bin_dir,
};
use crate::outcome::Outcome;

/// What `sgwam demo` runs.
#[derive(Debug, Clone)]
pub struct DemoArgs {
    /// Everything the demo writes: job store, logs, checkpoints, curves.
    pub dir: PathBuf,
    pub workers: u32,
    pub steps: u64,
    pub batch_size: u32,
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
    let bin_dir = current_bin_dir()?;
    let data = crate::demo_teacher::prepare(&dir, &binary_in(&bin_dir, "sgwam-dataset")?)?;
    let mut cluster = LocalCluster::start(ClusterSpec {
        bin_dir,
        dir: dir.clone(),
        token,
        output_root: Some(dir.join("checkpoints")),
        coordinator: CoordinatorOptions {
            http: true,
            ..CoordinatorOptions::default()
        },
    })?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
    let workers = WorkerOptions {
        threads: (cores / args.workers).max(1),
        ..WorkerOptions::default()
    };
    cluster.start_workers(args.workers as usize, &workers)?;
    println!(
        "demo: coordinator on {} (SQLite at {}, dashboard {}), {} CPU workers; logs in {}",
        cluster.grpc_url(),
        cluster.database().display(),
        cluster.http_url().unwrap_or_default(),
        args.workers,
        dir.display()
    );

    let mut client = cluster.jobs(Duration::from_secs(60)).await?;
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
    cluster.check_running()?;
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
    let ended = watched?;
    if Outcome::of_job(ended.state) != Some(Outcome::Succeeded) {
        bail!(
            "the demo job ended {}: {} (logs in {})",
            crate::format::state_name(ended.state),
            ended.failure_reason,
            dir.display()
        );
    }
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
            // A tenth of the run, so even a few-step demo reaches its peak rate.
            warmup_steps: Some(args.steps / 10),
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

/// Runs `sgwam-policy <command> <args>` (next to this binary) in the foreground and fails
/// with its exit status: `sgwam serve` and `sgwam eval` without linking libtorch here.
pub fn run_policy_tool(command: &str, args: &[String]) -> anyhow::Result<()> {
    let status = std::process::Command::new(binary_in(&current_bin_dir()?, "sgwam-policy")?)
        .arg(command)
        .args(args)
        .status()
        .context("starting sgwam-policy")?;
    if !status.success() {
        bail!("sgwam-policy {command} failed ({status})");
    }
    Ok(())
}
