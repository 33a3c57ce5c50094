//! `sgwam replicate SPEC --out DIR`: the small-scale replication of the paper's ablations from
//! a committed spec (`examples/replication/ablations.yaml`), end to end on one machine.
//!
//! 1. `sgwam-dataset synth` writes a store of scripted demonstrations with the simulator's
//!    geometry teacher as its teacher cache (`--store` reuses one an earlier run wrote).
//! 2. A [`LocalCluster`] (SQLite, local output root `OUT/runs`) with `--workers` workers runs
//!    the spec's sweeps, each a grid over the spec's base job with this run's store, steps,
//!    batch and overrides; `--train-deadline` cancels what still runs after it.
//! 3. Every sweep is saved as `sweeps/<name>.{yaml,json,txt,csv}` (what was submitted, its
//!    `--json` document, `sgwam sweep show`, `sgwam sweep export`) and every trial's final
//!    checkpoint, under the name the spec gives it, in `variants.tsv`.
//! 4. `sgwam-trainer probe` scores each final checkpoint on a held-out store (other layouts),
//!    with every input as recorded and with the images or the instructions swapped.
//! 5. `sgwam-policy eval` runs each final checkpoint, and the floor (the spec's `floor`
//!    variant's architecture with random weights) closed loop on the four suites.
//!
//! `replicate.json` summarises the run (sweeps and how they ended, the training time, the
//! stores, every variant); `replicate.log` is its log. `scripts/replication_table.py` turns
//! the results into `replication.md`.

pub mod spec;
pub mod tasks;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::Serialize;
use sgwam_proto::v1::{
    CancelSweepRequest, DeviceKind, ListCheckpointsRequest, SubmitSweepRequest, Sweep, SweepState,
};

use crate::client::JobClient;
use crate::commands::status_error;
use crate::local_cluster::{
    ClusterSpec, CoordinatorOptions, LocalCluster, WorkerOptions, binary_in, current_bin_dir,
};
use crate::outcome::Outcome;
use crate::sweep_commands;
use crate::sweep_format::{sweep_csv, sweep_state_name, sweep_table};
use spec::{ReplicationSpec, RunSettings, SpecSweep, read_spec, resolve, selected};
use tasks::{Task, run_all};

/// What `sgwam replicate` runs.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplicateArgs {
    /// The replication spec (examples/replication/ablations.yaml).
    pub spec: PathBuf,
    /// Where everything goes (its earlier results are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// The folder of the sgwam binaries [default: this sgwam's].
    #[arg(long)]
    pub bin: Option<PathBuf>,
    /// `cpu`, `cuda` or `cuda:N`, for training, probe and evaluation.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Training steps of every trial.
    #[arg(long, default_value_t = 2000)]
    pub steps: u64,
    /// Samples per step.
    #[arg(long, default_value_t = 16)]
    pub batch: u32,
    /// Workers (8 runs every trial of the default sweeps at once).
    #[arg(long, default_value_t = 8)]
    pub workers: u32,
    /// libtorch threads of each worker [default: cores / workers, at least 1].
    #[arg(long)]
    pub threads: Option<u32>,
    /// Episodes of the training store.
    #[arg(long, default_value_t = 400)]
    pub episodes: u32,
    /// A store an earlier run wrote (its synth document beside it as STORE.json), used instead
    /// of writing OUT/store.
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// The sweeps to run (comma-separated) [default: the spec's default_sweeps].
    #[arg(long, value_delimiter = ',')]
    pub sweeps: Vec<String>,
    /// A trainer-config override for every trial's base job (repeatable), e.g.
    /// `--set model.backbone.embedding_init_std=1.0`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Checkpoint period [default: --steps; less keeps a checkpoint of trials the deadline
    /// cancels].
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Cancel the sweeps still running after this many seconds.
    #[arg(long, value_name = "SECONDS")]
    pub train_deadline: Option<u64>,
    /// Skip the probe.
    #[arg(long)]
    pub no_probe: bool,
    /// Episodes of the held-out store.
    #[arg(long, default_value_t = 40)]
    pub probe_episodes: u32,
    /// Batches (of --batch samples) a probe scores.
    #[arg(long, default_value_t = 20)]
    pub probe_batches: u32,
    /// Probes at once.
    #[arg(long, default_value_t = 1)]
    pub probe_jobs: usize,
    /// Stop after training and the probe (variants.tsv names every trial's checkpoint, to
    /// evaluate elsewhere).
    #[arg(long)]
    pub no_eval: bool,
    /// Episodes per task.
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: u32,
    /// Tasks per suite.
    #[arg(long, default_value_t = 10)]
    pub eval_tasks: u32,
    /// Steps per episode.
    #[arg(long, default_value_t = 400)]
    pub eval_max_steps: u32,
    /// Evaluations at once [default: cores / 4, at least 1]; each gets cores / this many
    /// libtorch threads (on 2 cores two at once got through 15x fewer tasks than one after
    /// the other).
    #[arg(long)]
    pub eval_jobs: Option<usize>,
    /// The scale of the noise every probed and evaluated chunk is integrated from (1 samples,
    /// 0 is one deterministic chunk per observation) [default: the checkpoint's].
    #[arg(long)]
    pub noise_scale: Option<f64>,
}

/// `replicate.json`: what a run did.
#[derive(Debug, Serialize)]
pub struct RunSummary {
    pub spec: PathBuf,
    pub store: String,
    pub teacher_cache: String,
    /// Seconds from the first submission until no sweep ran.
    pub training_seconds: f64,
    /// Whether `--train-deadline` cancelled the sweeps.
    pub deadline_passed: bool,
    pub sweeps: Vec<SweepSummary>,
    pub variants: Vec<VariantRow>,
}

/// One sweep of a run.
#[derive(Debug, Serialize)]
pub struct SweepSummary {
    pub name: String,
    pub sweep_id: String,
    /// `completed` or `cancelled`.
    pub state: String,
    /// `succeeded`, `failed` (a trial failed) or `cancelled`, as `sgwam sweep wait` reports it.
    pub outcome: String,
}

/// One trial under its spec name: `variants.tsv` is these rows.
#[derive(Debug, Clone, Serialize)]
pub struct VariantRow {
    pub name: String,
    pub sweep: String,
    pub trial: u32,
    pub job_id: String,
    pub state: String,
    /// The trial's last checkpoint (a path for a local output root), if it wrote one.
    pub checkpoint: Option<String>,
}

/// `[  12s] what happened`, on standard output and in `replicate.log`.
struct Log {
    file: std::fs::File,
    started: Instant,
}

impl Log {
    fn line(&mut self, message: impl AsRef<str>) {
        let line = format!(
            "[{:>5}s] {}",
            self.started.elapsed().as_secs(),
            message.as_ref()
        );
        println!("{line}");
        let _ = writeln!(self.file, "{line}");
    }
}

/// The files a run writes into OUT, removed first so that nothing of an earlier run is read
/// as this one's.
const RESULTS: &[&str] = &[
    "runs",
    "sweeps",
    "probe",
    "eval",
    "replicate.log",
    "replicate.json",
    "variants.tsv",
    "replication.md",
    "coordinator.yaml",
    "coordinator.log",
    "coordinator.err",
];

fn clear_results(out: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))? {
        let path = entry?.path();
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let ours = RESULTS.contains(&name.as_ref())
            || name.starts_with("jobs.db")
            || (name.starts_with("worker-") && (name.ends_with(".log") || name.ends_with(".err")));
        if !ours {
            continue;
        }
        if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        }
        .with_context(|| format!("removing {}", path.display()))?;
    }
    Ok(())
}

fn parse_device(device: &str) -> anyhow::Result<DeviceKind> {
    match device {
        "cpu" => Ok(DeviceKind::Cpu),
        cuda if cuda == "cuda" || cuda.starts_with("cuda:") => Ok(DeviceKind::Cuda),
        other => bail!("--device: `{other}` is not cpu, cuda or cuda:N"),
    }
}

fn parse_overrides(pairs: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    pairs
        .iter()
        .map(|pair| match pair.split_once('=') {
            Some((key, value)) if !key.is_empty() => Ok((key.to_string(), value.to_string())),
            _ => bail!("--set: `{pair}` is not KEY=VALUE"),
        })
        .collect()
}

fn cores() -> u32 {
    std::thread::available_parallelism().map_or(1, |n| n.get()) as u32
}

fn utf8(path: &Path) -> anyhow::Result<&str> {
    path.to_str()
        .with_context(|| format!("{} is not UTF-8", path.display()))
}

/// `sgwam-dataset synth --json`'s document, kept beside a store as `<store>.json`.
#[derive(Debug, serde::Deserialize)]
struct SynthDocument {
    /// The geometry teacher's cache.
    teacher_cache: Option<String>,
}

/// Where the synth document of `store` is kept.
fn synth_document(store: &Path) -> PathBuf {
    let mut name = store.as_os_str().to_owned();
    name.push(".json");
    PathBuf::from(name)
}

/// Writes a store of `episodes` scripted demonstrations at 128 x 128 with the simulator's
/// geometry teacher (64-d) and returns its teacher cache's URL; synth's document is kept as
/// `<store>.json`.
fn synth_store(bin: &Path, store: &Path, episodes: u32, seed: u64) -> anyhow::Result<String> {
    let document = synth_document(store);
    let file = std::fs::File::create(&document)
        .with_context(|| format!("creating {}", document.display()))?;
    let status = Command::new(binary_in(bin, "sgwam-dataset")?)
        .args(["synth", "--out", utf8(store)?])
        .args(["--episodes", &episodes.to_string()])
        .args(["--seed", &seed.to_string()])
        .args([
            "--image-size",
            "128",
            "--geometry-teacher",
            "64",
            "--overwrite",
            "--json",
        ])
        .stdout(Stdio::from(file))
        .status()
        .context("starting sgwam-dataset synth")?;
    if !status.success() {
        bail!(
            "sgwam-dataset synth --out {} failed ({status})",
            store.display()
        );
    }
    cache_of(store)
}

/// The teacher cache of a store from its synth document (`<store>.json`).
fn cache_of(store: &Path) -> anyhow::Result<String> {
    let path = synth_document(store);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("reading the synth document {}", path.display()))?;
    let document: SynthDocument = serde_json::from_str(&text)
        .with_context(|| format!("the synth document {}", path.display()))?;
    document
        .teacher_cache
        .with_context(|| format!("{}: teacher_cache: the store has none", path.display()))
}

/// Runs the replication.
pub async fn run(args: ReplicateArgs) -> anyhow::Result<()> {
    let spec = read_spec(&args.spec)?;
    let sweeps = selected(&spec, &args.sweeps)?;
    let device = parse_device(&args.device)?;
    let overrides = parse_overrides(&args.overrides)?;
    if args.steps == 0 || args.batch == 0 || args.workers == 0 {
        bail!("--steps, --batch and --workers must be at least 1");
    }
    let bin = match &args.bin {
        Some(bin) => bin
            .canonicalize()
            .with_context(|| format!("--bin {}", bin.display()))?,
        None => current_bin_dir()?,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = args.out.canonicalize()?;
    clear_results(&out)?;
    let mut log = Log {
        file: std::fs::File::create(out.join("replicate.log"))?,
        started: Instant::now(),
    };

    let (store, cache) = match &args.store {
        Some(store) => {
            let store = store
                .canonicalize()
                .with_context(|| format!("--store {}", store.display()))?;
            let cache = cache_of(&store)?;
            log.line(format!("store: {} (reused)", store.display()));
            (store, cache)
        }
        None => {
            log.line(format!(
                "store: {} episodes, 128x128, simulator geometry teacher (64-d)",
                args.episodes
            ));
            let store = out.join("store");
            let cache = synth_store(&bin, &store, args.episodes, 0)?;
            (store, cache)
        }
    };
    let run = RunSettings {
        device,
        dataset_url: utf8(&store)?.to_string(),
        teacher_cache_url: cache.clone(),
        total_steps: args.steps,
        batch_size: args.batch,
        checkpoint_every: args.checkpoint_every.unwrap_or(args.steps),
        overrides,
    };
    let trained = train(&args, &spec, &sweeps, &run, &bin, &out, &mut log).await?;
    let summary = RunSummary {
        spec: args.spec.clone(),
        store: run.dataset_url.clone(),
        teacher_cache: cache,
        training_seconds: trained.seconds,
        deadline_passed: trained.deadline_passed,
        sweeps: trained.sweeps,
        variants: trained.variants.clone(),
    };
    std::fs::write(
        out.join("replicate.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;

    if !args.no_probe {
        probe(&args, &bin, &out, &trained.variants, &mut log)?;
    }
    if args.no_eval {
        log.line("trained; evaluation left to the caller (--no-eval)");
        return Ok(());
    }
    evaluate(&args, &spec, &bin, &out, &trained.variants, &mut log)?;
    log.line("evaluation done");
    Ok(())
}

/// What the training stage leaves.
struct Trained {
    seconds: f64,
    deadline_passed: bool,
    sweeps: Vec<SweepSummary>,
    variants: Vec<VariantRow>,
}

/// Starts the cluster, runs the sweeps to their end (or the deadline), saves them and the
/// variants, and stops the cluster.
async fn train(
    args: &ReplicateArgs,
    spec: &ReplicationSpec,
    sweeps: &[&SpecSweep],
    run: &RunSettings,
    bin: &Path,
    out: &Path,
    log: &mut Log,
) -> anyhow::Result<Trained> {
    let mut cluster = LocalCluster::start(ClusterSpec {
        bin_dir: bin.to_path_buf(),
        dir: out.to_path_buf(),
        token: format!("replicate-{}", std::process::id()),
        output_root: Some(out.join("runs")),
        coordinator: CoordinatorOptions::default(),
    })?;
    let threads = args
        .threads
        .unwrap_or_else(|| (cores() / args.workers).max(1));
    let workers = WorkerOptions {
        device: args.device.clone(),
        threads,
        env: Vec::new(),
    };
    cluster.start_workers(args.workers as usize, &workers)?;
    let mut sweep_client = cluster.sweeps(Duration::from_secs(60)).await?;
    let mut job_client = cluster.jobs(Duration::from_secs(60)).await?;
    log.line(format!(
        "coordinator on {}, {} workers ({}, {threads} threads each)",
        cluster.grpc_url(),
        args.workers,
        args.device
    ));

    std::fs::create_dir_all(out.join("sweeps"))?;
    let mut ids = Vec::new();
    for entry in sweeps {
        let resolved = resolve(spec, entry, run);
        let name = &entry.sweep.name;
        std::fs::write(
            out.join("sweeps").join(format!("{name}.yaml")),
            serde_yaml::to_string(&resolved)?,
        )?;
        let submitted = sweep_client
            .submit_sweep(SubmitSweepRequest {
                spec: Some(resolved),
            })
            .await
            .map_err(status_error)
            .with_context(|| format!("submitting sweep {name}"))?
            .into_inner()
            .sweep
            .context("the coordinator returned no sweep")?;
        log.line(format!(
            "sweep {name}: {} ({} trials)",
            submitted.sweep_id,
            submitted.trials.len()
        ));
        ids.push(submitted.sweep_id);
    }
    log.line(format!(
        "sweeps {}: {} steps each, batch {}",
        ids.join(" "),
        args.steps,
        args.batch
    ));

    let started = Instant::now();
    let deadline = args.train_deadline.map(Duration::from_secs);
    let mut deadline_passed = false;
    loop {
        cluster.check_running()?;
        let mut running = 0;
        for id in &ids {
            if sweep_commands::get(&mut sweep_client, id).await?.state == SweepState::Running as i32
            {
                running += 1;
            }
        }
        if running == 0 {
            break;
        }
        if deadline.is_some_and(|deadline| started.elapsed() > deadline) {
            log.line(format!(
                "sweeps still running after {} s: cancelling",
                started.elapsed().as_secs()
            ));
            for id in &ids {
                let request = CancelSweepRequest {
                    sweep_id: id.clone(),
                    reason: "the replication's training deadline passed".into(),
                };
                sweep_client
                    .cancel_sweep(request)
                    .await
                    .map_err(status_error)?;
            }
            deadline_passed = true;
            break;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
    let seconds = started.elapsed().as_secs_f64();
    log.line(format!("sweeps ended after {} s", seconds.round()));

    let mut summaries = Vec::new();
    let mut variants = Vec::new();
    for (entry, id) in sweeps.iter().zip(&ids) {
        let sweep = sweep_commands::get(&mut sweep_client, id).await?;
        let name = &entry.sweep.name;
        let path = |extension: &str| out.join("sweeps").join(format!("{name}.{extension}"));
        std::fs::write(
            path("json"),
            serde_json::to_string_pretty(&crate::json::sweep(&sweep))? + "\n",
        )?;
        std::fs::write(path("txt"), sweep_table(&sweep))?;
        std::fs::write(path("csv"), sweep_csv(&sweep))?;
        let outcome = Outcome::of_sweep(&sweep).unwrap_or(Outcome::Cancelled);
        summaries.push(SweepSummary {
            name: name.clone(),
            sweep_id: sweep.sweep_id.clone(),
            state: sweep_state_name(sweep.state),
            outcome: outcome.name().to_string(),
        });
        for variant in &entry.variants {
            variants.push(variant_row(&mut job_client, entry, &sweep, variant).await?);
        }
    }
    let mut table = String::from("name\tjob\tcheckpoint\n");
    for row in &variants {
        table.push_str(&format!(
            "{}\t{}\t{}\n",
            row.name,
            row.job_id,
            row.checkpoint.as_deref().unwrap_or_default()
        ));
    }
    std::fs::write(out.join("variants.tsv"), table)?;
    drop(cluster);
    Ok(Trained {
        seconds,
        deadline_passed,
        sweeps: summaries,
        variants,
    })
}

/// A trial under its spec name, with its job's last checkpoint.
async fn variant_row(
    jobs: &mut JobClient,
    entry: &SpecSweep,
    sweep: &Sweep,
    variant: &spec::Variant,
) -> anyhow::Result<VariantRow> {
    let trial = sweep
        .trials
        .iter()
        .find(|trial| trial.trial_index == variant.trial)
        .with_context(|| {
            format!(
                "sweep {} has no trial {} ({})",
                entry.sweep.name, variant.trial, variant.name
            )
        })?;
    let mut checkpoint = None;
    if !trial.job_id.is_empty() {
        let records = jobs
            .list_checkpoints(ListCheckpointsRequest {
                job_id: trial.job_id.clone(),
                run_id: None,
            })
            .await
            .map_err(status_error)?
            .into_inner()
            .checkpoints;
        checkpoint = records
            .iter()
            .max_by_key(|record| record.step)
            .map(|record| {
                record
                    .uri
                    .strip_prefix("file://")
                    .unwrap_or(&record.uri)
                    .to_string()
            });
    }
    Ok(VariantRow {
        name: variant.name.clone(),
        sweep: entry.sweep.name.clone(),
        trial: variant.trial,
        job_id: trial.job_id.clone(),
        state: crate::format::state_name(trial.state),
        checkpoint,
    })
}

fn noise_args(command: &mut Command, noise_scale: Option<f64>) {
    if let Some(scale) = noise_scale {
        command.args(["--noise-scale", &scale.to_string()]);
    }
}

/// The probe: a held-out store of other layouts (another seed) with its own teacher cache,
/// and `sgwam-trainer probe` of every variant's checkpoint on it.
fn probe(
    args: &ReplicateArgs,
    bin: &Path,
    out: &Path,
    variants: &[VariantRow],
    log: &mut Log,
) -> anyhow::Result<()> {
    log.line(format!(
        "probe: held-out store of {} episodes, {} batches a trial",
        args.probe_episodes, args.probe_batches
    ));
    let held_out = out.join("held-out");
    let held_cache = synth_store(bin, &held_out, args.probe_episodes, 1)?;
    let dir = out.join("probe");
    std::fs::create_dir_all(&dir)?;
    let trainer = binary_in(bin, "sgwam-trainer")?;
    let mut tasks = Vec::new();
    for variant in variants {
        let Some(checkpoint) = &variant.checkpoint else {
            continue;
        };
        let mut command = Command::new(&trainer);
        command
            .args(["probe", "--checkpoint", checkpoint])
            .args(["--store", utf8(&held_out)?, "--teacher-cache", &held_cache])
            .args(["--batches", &args.probe_batches.to_string()])
            .args(["--batch-size", &args.batch.to_string()])
            .args(["--device", &args.device]);
        noise_args(&mut command, args.noise_scale);
        command
            .arg("--json-out")
            .arg(dir.join(format!("{}.json", variant.name)));
        tasks.push(Task {
            name: format!("probe {} (job {})", variant.name, variant.job_id),
            command,
            log: dir.join(format!("{}.txt", variant.name)),
        });
    }
    for (name, why) in run_all(tasks, args.probe_jobs) {
        log.line(format!("{name} failed: {why}"));
    }
    Ok(())
}

/// Closed-loop evaluation of every variant's checkpoint, and of the floor: the spec's
/// `floor` variant's architecture (else the first variant's) with random weights.
fn evaluate(
    args: &ReplicateArgs,
    spec: &ReplicationSpec,
    bin: &Path,
    out: &Path,
    variants: &[VariantRow],
    log: &mut Log,
) -> anyhow::Result<()> {
    let dir = out.join("eval");
    std::fs::create_dir_all(&dir)?;
    let policy = binary_in(bin, "sgwam-policy")?;
    let jobs = args
        .eval_jobs
        .unwrap_or_else(|| (cores() / 4).max(1) as usize)
        .max(1);
    let threads = (cores() as usize / jobs).max(1);
    let task = |name: &str, checkpoint: &str, random: bool| {
        let mut command = Command::new(&policy);
        command
            .args(["eval", checkpoint, "--device", &args.device])
            .args(["--episodes-per-task", &args.eval_episodes.to_string()])
            .args(["--tasks-per-suite", &args.eval_tasks.to_string()])
            .args(["--max-steps", &args.eval_max_steps.to_string()])
            .env("OMP_NUM_THREADS", threads.to_string());
        noise_args(&mut command, args.noise_scale);
        command.arg("--out").arg(dir.join(name));
        if random {
            command.arg("--random-weights");
        }
        Task {
            name: format!("eval {name}"),
            command,
            log: dir.join(format!("{name}.txt")),
        }
    };
    let mut tasks = Vec::new();
    for variant in variants {
        match &variant.checkpoint {
            Some(checkpoint) => tasks.push(task(&variant.name, checkpoint, false)),
            None => log.line(format!(
                "{} (job {}): no checkpoint",
                variant.name, variant.job_id
            )),
        }
    }
    let floor = spec
        .floor
        .as_ref()
        .and_then(|floor| variants.iter().find(|v| &v.name == floor))
        .and_then(|v| v.checkpoint.as_ref())
        .or_else(|| variants.iter().find_map(|v| v.checkpoint.as_ref()));
    if let Some(checkpoint) = floor {
        tasks.push(task("random", checkpoint, true));
    }
    log.line(format!(
        "evaluation: {} runs, {jobs} at once with {threads} threads each",
        tasks.len()
    ));
    for (name, why) in run_all(tasks, jobs) {
        log.line(format!("{name} failed: {why}"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_and_overrides_are_checked() {
        assert_eq!(parse_device("cpu").unwrap(), DeviceKind::Cpu);
        assert_eq!(parse_device("cuda:1").unwrap(), DeviceKind::Cuda);
        assert!(
            parse_device("tpu")
                .unwrap_err()
                .to_string()
                .contains("--device")
        );
        assert_eq!(
            parse_overrides(&["a.b=1.0".into(), "c=x=y".into()]).unwrap(),
            [
                ("a.b".to_string(), "1.0".to_string()),
                ("c".into(), "x=y".into())
            ]
        );
        let error = parse_overrides(&["novalue".into()]).unwrap_err();
        assert!(error.to_string().contains("`novalue` is not KEY=VALUE"));
    }

    #[test]
    fn only_a_runs_own_files_are_cleared() {
        let dir =
            std::env::temp_dir().join(format!("sgwam-replicate-clear-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for sub in ["runs/job-1", "sweeps", "store", "notes"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        for file in [
            "jobs.db",
            "jobs.db-wal",
            "worker-3.log",
            "replicate.log",
            "store.json",
            "keep.md",
        ] {
            std::fs::write(dir.join(file), "x").unwrap();
        }
        clear_results(&dir).unwrap();
        let mut left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        // The store and its synth document stay: a later run may reuse them.
        assert_eq!(left, ["keep.md", "notes", "store", "store.json"]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
