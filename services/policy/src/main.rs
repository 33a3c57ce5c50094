//! `sgwam-policy`: serve a checkpoint's deployed policy over gRPC, or evaluate it closed-loop
//! on the synthetic simulator. `sgwam serve` and `sgwam eval` run this binary.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use sgwam_dataset::sim::Suite;
use sgwam_policy::batcher::{self, BatchingConfig};
use sgwam_policy::eval::{EvalConfig, evaluate, evaluate_expert};
use sgwam_policy::perturb::Perturbation;
use sgwam_policy::service::{PolicyDescription, PolicyServiceImpl, serve};
use sgwam_trainer::serving::ServedPolicy;
use sgwam_trainer::sgwam::action_expert::InferenceSettings;

#[derive(Debug, Parser)]
#[command(name = "sgwam-policy", about = "Serve or evaluate an SG-WAM policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve PolicyService (Infer, GetPolicyInfo) for a checkpoint or exported policy.
    Serve(ServeArgs),
    /// Closed-loop success rates on the synthetic LIBERO-shaped suites.
    Eval(EvalArgs),
    /// The same evaluation with the simulator's scripted expert acting (the ceiling).
    EvalExpert(EvalSettings),
}

#[derive(Debug, clap::Args)]
struct PolicyArgs {
    /// A training checkpoint (`.../checkpoints/step-NNNNNNNN`) or an exported policy: a
    /// directory or an object-store URL.
    checkpoint: String,
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    #[arg(long, default_value = "auto")]
    device: String,
    /// Where the training store is now, for its action statistics (default: the URL in the
    /// checkpoint's config).
    #[arg(long)]
    store: Option<String>,
    /// libtorch seed of the flow-matching noise.
    #[arg(long, default_value_t = 0)]
    seed: i64,
    /// Scale of the noise each chunk is integrated from (default: the checkpoint's
    /// `model.action_expert.inference_noise_scale`, 1 = sample; 0 = one deterministic chunk).
    #[arg(long)]
    noise_scale: Option<f64>,
    /// Euler steps from noise to the chunk (default: the checkpoint's
    /// `model.action_expert.inference_steps`).
    #[arg(long)]
    inference_steps: Option<i64>,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    #[arg(long, default_value = "127.0.0.1:50061")]
    listen: String,
    /// Most requests answered by one forward pass.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// How long a request waits for others to share its forward pass, milliseconds.
    #[arg(long, default_value_t = 5)]
    batch_window_ms: u64,
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    #[command(flatten)]
    settings: EvalSettings,
    /// Evaluate the checkpoint's architecture with random weights instead (sanity floor).
    #[arg(long)]
    random_weights: bool,
}

/// What an evaluation runs, whoever acts.
#[derive(Debug, clap::Args)]
struct EvalSettings {
    /// Suites: spatial, object, goal, long (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "spatial,object,goal,long"
    )]
    suite: Vec<String>,
    /// Perturbation kinds to repeat the suites under: `all`, `none`, or a list of camera,
    /// robot_init, language, lighting, background, noise, layout.
    #[arg(long, value_delimiter = ',', default_value = "none")]
    perturbations: Vec<String>,
    #[arg(long, default_value_t = 5)]
    episodes_per_task: u32,
    #[arg(long, default_value_t = 10)]
    tasks_per_suite: u32,
    #[arg(long, default_value_t = 5)]
    replan_steps: usize,
    #[arg(long, default_value_t = 400)]
    max_steps: u32,
    /// Side of the simulator's camera images.
    #[arg(long, default_value_t = 128)]
    image_size: u32,
    /// Seed of the evaluation layouts.
    #[arg(long, default_value_t = 1_000_003)]
    layout_seed: u64,
    /// Most episodes run in lockstep, one batched policy call serving all of them.
    #[arg(long, default_value_t = 256)]
    batch_episodes: usize,
    /// Start every episode from the layout of this seed, the same for every task of a scene
    /// (as `sgwam-dataset synth --shared-layout`); add `--perturbations layout` to move the
    /// objects a little around it.
    #[arg(long, value_name = "SEED")]
    shared_layout: Option<u64>,
    /// Writes eval.json, eval.md and rollout strips (strips/*.png) here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `eval.json`: the report and the policy it measured.
#[derive(serde::Serialize)]
struct EvalOutput<'a> {
    /// The checkpoint evaluated; `None` for the scripted expert.
    checkpoint: Option<&'a str>,
    /// `model.kind` of the policy (`scripted_expert` for the expert).
    kind: &'a str,
    step: u64,
    random_weights: bool,
    /// `model.action_expert.inference_noise_scale` of the evaluated policy (SG-WAM only).
    noise_scale: Option<f64>,
    /// `model.action_expert.inference_steps` of the evaluated policy (SG-WAM only).
    inference_steps: Option<i64>,
    #[serde(flatten)]
    report: &'a sgwam_policy::eval::EvalReport,
}

fn main() -> anyhow::Result<()> {
    // A reader that stops early (`| head`) ends the program quietly instead of a panic.
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => run_serve(args),
        Command::Eval(args) => run_eval(args),
        Command::EvalExpert(settings) => run_eval_expert(settings),
    }
}

fn load(args: &PolicyArgs, random_weights: bool) -> anyhow::Result<ServedPolicy> {
    let device = sgwam_trainer::parse_device(&args.device).map_err(anyhow::Error::msg)?;
    tch::manual_seed(args.seed);
    let mut policy = if random_weights {
        ServedPolicy::random_like(&args.checkpoint, device, args.store.as_deref())?
    } else {
        ServedPolicy::load(&args.checkpoint, device, args.store.as_deref())?
    };
    policy.set_inference_flags(InferenceSettings {
        noise_scale: args.noise_scale,
        steps: args.inference_steps,
    })?;
    Ok(policy)
}

fn run_serve(args: ServeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.max_batch > 0, "--max-batch must be at least 1");
    let policy = load(&args.policy, false)?;
    let description = PolicyDescription {
        checkpoint: policy.info.source.clone(),
        step: policy.info.step,
        horizon: policy.horizon() as u32,
        action_dim: policy.action_dim() as u32,
        integration_steps: policy.integration_steps() as u32,
        device: format!("{:?}", policy.device()),
    };
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("--listen {}", args.listen))?;
        let address = listener.local_addr()?;
        let (handle, _thread) = batcher::spawn(
            policy,
            BatchingConfig {
                max_batch: args.max_batch,
                window: Duration::from_millis(args.batch_window_ms),
            },
        );
        // One line a script or test can wait for.
        println!(
            "serving {} (step {}) on {address}",
            description.checkpoint, description.step
        );
        let service = PolicyServiceImpl::new(handle, description);
        serve(service, listener, async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await
    })
}

impl EvalSettings {
    /// The evaluator's config; errors name the flag.
    fn config(&self) -> anyhow::Result<EvalConfig> {
        let suites = self
            .suite
            .iter()
            .map(|s| {
                s.parse::<Suite>()
                    .map_err(|e| anyhow::anyhow!("--suite: {e}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let perturbations = match self.perturbations.as_slice() {
            [one] if one == "none" => Vec::new(),
            [one] if one == "all" => Perturbation::ALL.to_vec(),
            names => names
                .iter()
                .map(|n| Perturbation::parse(n).context("--perturbations"))
                .collect::<anyhow::Result<Vec<_>>>()?,
        };
        anyhow::ensure!(self.replan_steps > 0, "--replan-steps must be at least 1");
        anyhow::ensure!(
            self.batch_episodes > 0,
            "--batch-episodes must be at least 1"
        );
        anyhow::ensure!(
            self.episodes_per_task > 0,
            "--episodes-per-task must be at least 1"
        );
        Ok(EvalConfig {
            suites,
            perturbations,
            tasks_per_suite: self.tasks_per_suite,
            episodes_per_task: self.episodes_per_task,
            replan_steps: self.replan_steps,
            max_steps: self.max_steps,
            image_size: self.image_size,
            seed: self.layout_seed,
            strips: self.out.as_ref().map(|d| d.join("strips")),
            batch_episodes: self.batch_episodes,
            shared_layout: self.shared_layout,
        })
    }
}

/// A progress bar over the evaluation's tasks.
fn task_bar(config: &EvalConfig) -> ProgressBar {
    let tasks = (1 + config.perturbations.len())
        * config.suites.len()
        * config
            .tasks_per_suite
            .min(sgwam_dataset::sim::TASKS_PER_SUITE) as usize;
    ProgressBar::new(tasks as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} tasks {msg} [{elapsed_precise}]")
            .expect("a valid template"),
    )
}

fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let config = args.settings.config()?;
    let mut policy = load(&args.policy, args.random_weights)?;
    let bar = task_bar(&config);
    let report = evaluate(&mut policy, &config, |done| {
        bar.set_message(done.to_string());
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let weights = if args.random_weights {
        "random weights"
    } else {
        "trained weights"
    };
    let kind = policy.model.kind;
    let noise_scale = policy
        .policy
        .sgwam()
        .map(|_| policy.model.action_expert.inference_noise_scale);
    let inference_steps = policy
        .policy
        .sgwam()
        .map(|_| policy.model.action_expert.inference_steps);
    let sampling = noise_scale
        .zip(inference_steps)
        .map_or(String::new(), |(s, n)| {
            format!(", noise scale {s}, {n} Euler steps")
        });
    let heading = format!(
        "{} ({}, step {}, {weights}{sampling}), {} episodes per task:",
        args.policy.checkpoint,
        kind.name(),
        policy.info.step,
        config.episodes_per_task
    );
    let output = EvalOutput {
        checkpoint: Some(&args.policy.checkpoint),
        kind: kind.name(),
        step: policy.info.step,
        random_weights: args.random_weights,
        noise_scale,
        inference_steps,
        report: &report,
    };
    write_report(&heading, &output, args.settings.out.as_deref())
}

fn run_eval_expert(settings: EvalSettings) -> anyhow::Result<()> {
    let config = settings.config()?;
    let bar = task_bar(&config);
    let report = evaluate_expert(&config, |done| {
        bar.set_message(done.to_string());
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let heading = format!(
        "the scripted expert, {} episodes per task:",
        config.episodes_per_task
    );
    let output = EvalOutput {
        checkpoint: None,
        kind: "scripted_expert",
        step: 0,
        random_weights: false,
        noise_scale: None,
        inference_steps: None,
        report: &report,
    };
    write_report(&heading, &output, settings.out.as_deref())
}

/// Prints the rate tables under `heading` and writes eval.json and eval.md to `out`.
fn write_report(
    heading: &str,
    output: &EvalOutput<'_>,
    out: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let report = output.report;
    let mut table = format!(
        "Success rate:\n\n{}\nGrasped a goal object (the first sub-task):\n\n{}",
        report.table(),
        report.grasp_table()
    );
    if let Some(seed) = report.config.shared_layout {
        // Unperturbed, the episodes of a task share one start state: with a deterministic
        // policy they differ only by the rounding of the batch they ran in, and their
        // interval overstates what is known.
        table.push_str(&format!(
            "\nEvery episode starts from the layout of seed {seed}: unperturbed, the episodes of \
             a task start from the same state, so a deterministic policy (noise scale 0) \
             repeats nearly the same episode in each and its rows count tasks, not \
             independent episodes.\n"
        ));
    }
    println!("{heading}\n{table}");
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        // The report, with what was evaluated: which weights and how chunks were drawn.
        std::fs::write(dir.join("eval.json"), serde_json::to_string_pretty(output)?)?;
        std::fs::write(dir.join("eval.md"), &table)?;
    }
    Ok(())
}
