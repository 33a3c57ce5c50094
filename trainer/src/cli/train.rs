//! `sgwam-trainer train`: a single-process training run from a config file alone, with a
//! progress bar, JSONL metrics and checkpoints, in a local directory or on an object store.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use sgwam_dataset::{StoreLocation, local_path};
use sgwam_trainer::checkpoint::CheckpointRoot;
use sgwam_trainer::collective::{TcpCollective, TcpCollectiveConfig};
use sgwam_trainer::train::trainer::default_source;
use sgwam_trainer::train::{JsonlSink, RunHooks, StepControl, StepMetrics, TrainConfig, Trainer};

use super::parse_device;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// YAML (or JSON) training config. Without it, the embedded demo config: the tiny model
    /// on generated demonstrations.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory: metrics.jsonl, checkpoints/ and the resolved config.yaml. A path or
    /// `file://`, or an object-store URL (`s3://bucket/run`, with the build's features).
    #[arg(long, default_value = "runs/train")]
    out: String,
    /// Override train.total_steps.
    #[arg(long)]
    steps: Option<u64>,
    /// Override any config value by its dotted path, e.g. `--set optim.warmup_steps=10`
    /// (repeatable; values are YAML).
    #[arg(long = "set", value_name = "PATH=VALUE", value_parser = parse_override)]
    overrides: Vec<(String, String)>,
    /// Continue from the latest valid checkpoint in the run directory, if there is one.
    #[arg(long)]
    resume: bool,
    /// `cpu`, `cuda`, `cuda:N`, or `auto`.
    #[arg(long, default_value = "auto")]
    device: String,
    /// This process's rank in a data-parallel run started by hand (torchrun style); the
    /// coordinator's workers set these themselves.
    #[arg(long, default_value_t = 0)]
    rank: usize,
    /// Number of processes of the data-parallel run.
    #[arg(long, default_value_t = 1)]
    world_size: usize,
    /// `host:port` that rank 0 listens on and the other ranks connect to.
    #[arg(long, default_value = "127.0.0.1:29500")]
    master_addr: std::net::SocketAddr,
    /// Seconds to wait for all ranks to join and for any one exchange.
    #[arg(long, default_value_t = 300)]
    collective_timeout: u64,
}

/// `PATH=VALUE` of `--set`.
pub(super) fn parse_override(text: &str) -> Result<(String, String), String> {
    match text.split_once('=') {
        Some((path, value)) if !path.is_empty() => Ok((path.to_string(), value.to_string())),
        _ => Err(format!(
            "{text:?} is not PATH=VALUE (e.g. optim.warmup_steps=10)"
        )),
    }
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    // `--steps` is one more override, the last; the whole config is checked once after all.
    let mut overrides = args.overrides.clone();
    if let Some(steps) = args.steps {
        overrides.push(("train.total_steps".into(), steps.to_string()));
    }
    let config = match &args.config {
        Some(path) => TrainConfig::from_file_with_overrides(path, &overrides)?,
        None => TrainConfig::demo().with_overrides(&overrides)?,
    };
    let device = parse_device(&args.device)?;
    let out = args.out.trim_end_matches('/');
    write_run_file(
        out,
        "config.yaml",
        serde_yaml::to_string(&config)?.into_bytes(),
    )?;
    let checkpoints = CheckpointRoot::open(out)?.child("checkpoints");

    let mut trainer = build_trainer(&args, &config, device)?;
    let mut resumed_at = None;
    if args.resume
        && let Some(checkpoint) = checkpoints.latest_valid()?
    {
        trainer.resume(&checkpoint)?;
        resumed_at = Some(trainer.step());
        println!(
            "resumed from {} (step {})",
            checkpoint.location, checkpoint.step
        );
    }
    let parameters: i64 = trainer
        .policy
        .variables()
        .values()
        .map(|t| t.numel() as i64)
        .sum();
    let what = if config.model.kind.is_baseline() {
        format!("the {} baseline", config.model.kind.name())
    } else {
        format!(
            "SG-WAM ({} backbone{})",
            config.model.backbone.preset,
            if config.model.backbone.pretrained.is_none() {
                ", random init"
            } else {
                ""
            }
        )
    };
    println!(
        "training {what} ({parameters} parameters) on {device:?} for {} steps",
        config.train.total_steps
    );
    let bar = ProgressBar::new(config.train.total_steps).with_position(trainer.step());
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    let metrics_file = match args.rank {
        0 => format!("{out}/metrics.jsonl"),
        rank => format!("{out}/metrics-rank{rank}.jsonl"),
    };
    let mut sink = JsonlSink::open_url(&metrics_file, resumed_at)?;
    trainer.run(
        &mut sink,
        Some(&checkpoints),
        &mut ProgressHooks { bar: &bar },
    )?;
    bar.finish();
    println!("metrics: {metrics_file}");
    if let Some(step) = checkpoints.steps()?.last() {
        let parts = if config.model.kind.is_baseline() {
            "parameters + optimizer"
        } else {
            "online + EMA + optimizer"
        };
        println!(
            "checkpoint ({parts}): {}",
            checkpoints.checkpoint_url(*step)
        );
    }
    Ok(())
}

/// Writes `name` into the run directory `out` (a local directory, created if needed, or an
/// object-store prefix).
fn write_run_file(out: &str, name: &str, bytes: Vec<u8>) -> anyhow::Result<()> {
    if let Some(dir) = local_path(out) {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(name);
        return std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()));
    }
    Ok(StoreLocation::open(out, false)?.put(name, bytes)?)
}

/// A single-process trainer, or one rank of a data-parallel run over the TCP collective.
fn build_trainer(
    args: &TrainArgs,
    config: &TrainConfig,
    device: tch::Device,
) -> anyhow::Result<Trainer> {
    if args.world_size <= 1 {
        return Trainer::new(config.clone(), device);
    }
    let settings = TcpCollectiveConfig {
        rank: args.rank,
        world_size: args.world_size,
        timeout: std::time::Duration::from_secs(args.collective_timeout),
    };
    let collective = if args.rank == 0 {
        let (listener, address) = TcpCollective::bind(args.master_addr)?;
        println!(
            "rank 0 listening on {address} for {} more ranks",
            args.world_size - 1
        );
        TcpCollective::accept(listener, &settings)?
    } else {
        TcpCollective::connect(args.master_addr, &settings)?
    };
    let source = default_source(config, args.rank as u64, args.world_size as u64)?;
    Trainer::with_parts(config.clone(), device, source, Box::new(collective))
}

/// Shows each step on the progress bar.
struct ProgressHooks<'a> {
    bar: &'a ProgressBar,
}

impl RunHooks for ProgressHooks<'_> {
    fn on_step(&mut self, m: &StepMetrics) -> StepControl {
        self.bar.set_position(m.step);
        self.bar.set_message(format!(
            "total {:.4} act {:.4} geo {} pred {} | {:.1} samples/s",
            m.loss_total,
            m.loss_act,
            m.loss_geo.map_or("-".into(), |v| format!("{v:.4}")),
            m.loss_pred.map_or("-".into(), |v| format!("{v:.4}")),
            m.samples_per_sec
        ));
        StepControl::Continue
    }
}
