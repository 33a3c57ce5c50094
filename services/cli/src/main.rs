//! `sgwam`: the command line of SG-WAM Train.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use sgwam_cli::client::{connect, connect_sweeps, coordinator_url};
use sgwam_cli::commands::{self, MetricsArgs, WaitArgs};
use sgwam_cli::outcome::{EXIT_CODES_HELP, EXIT_ERROR, Outcome};
use sgwam_cli::replicate::ReplicateArgs;
use sgwam_cli::sweep_commands;

#[derive(Debug, Parser)]
#[command(
    name = "sgwam",
    version,
    about = "Submit, watch and inspect SG-WAM training jobs",
    after_help = EXIT_CODES_HELP
)]
struct Cli {
    /// The coordinator's gRPC URL, as the worker names it [default: http://127.0.0.1:50051;
    /// SGWAM_ADDR is read too].
    #[arg(long, visible_alias = "addr", global = true, env = "SGWAM_COORDINATOR")]
    coordinator: Option<String>,
    /// Bearer token of the coordinator.
    #[arg(long, global = true, env = "SGWAM_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) to verify an https:// coordinator.
    #[arg(long, global = true, env = "SGWAM_CA_CERT")]
    ca_cert: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

/// `--json`, on every command that prints state.
#[derive(Debug, Clone, Copy, Args)]
struct JsonFlag {
    /// Print one JSON document (docs/cli.md lists its fields) instead of the table.
    #[arg(long)]
    json: bool,
}

/// How `wait` and `sweep wait` poll.
#[derive(Debug, Clone, Args)]
struct WaitFlags {
    /// Give up after this many seconds (exit status 5, the state as it is printed).
    #[arg(long, value_name = "SECONDS")]
    timeout: Option<f64>,
    /// Seconds between two polls.
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    interval: f64,
    #[command(flatten)]
    output: JsonFlag,
}

impl WaitFlags {
    fn resolve(&self) -> anyhow::Result<WaitArgs> {
        let seconds = |name: &str, value: f64| {
            Duration::try_from_secs_f64(value)
                .map_err(|_| anyhow::anyhow!("--{name}: `{value}` is not a number of seconds"))
        };
        Ok(WaitArgs {
            timeout: self
                .timeout
                .map(|value| seconds("timeout", value))
                .transpose()?,
            interval: seconds("interval", self.interval)?,
            json: self.output.json,
        })
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Submit a job file (YAML; keys are the JobSpec proto field names).
    Submit {
        /// The job file.
        file: PathBuf,
        /// Print the trainer config the job resolves to (YAML) and submit nothing; a bad key
        /// is named as SubmitJob would name it.
        #[arg(long, conflicts_with = "json")]
        dry_run: bool,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// List jobs, newest first.
    List {
        /// Only these states (queued, scheduled, running, succeeded, failed, cancelled).
        #[arg(long = "state", value_delimiter = ',')]
        states: Vec<String>,
        /// At most this many.
        #[arg(long, default_value_t = 50)]
        limit: u32,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Show one job: state, step, workers, latest metrics, evaluation.
    #[command(visible_alias = "status")]
    Get {
        /// Job id.
        id: String,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Follow a job with a live progress bar until it ends; the exit status is how it ended.
    Watch {
        /// Job id.
        id: String,
    },
    /// Wait for a job to end, then print it; the exit status is how it ended (0 succeeded,
    /// 3 failed, 4 cancelled, 5 timed out).
    Wait {
        /// Job id.
        id: String,
        #[command(flatten)]
        flags: WaitFlags,
    },
    /// Show a job's metric series (a summary table, or every point with --csv).
    Metrics {
        /// Job id.
        id: String,
        /// Metric names (comma-separated); default all.
        #[arg(long, value_delimiter = ',')]
        names: Vec<String>,
        /// Print every point as CSV.
        #[arg(long, conflicts_with = "json")]
        csv: bool,
        /// Point budget per series (min/max-preserving downsampling above it).
        #[arg(long, default_value_t = 1000)]
        max_points: u32,
        /// Only this run (restart), including points hidden from the job's curve.
        #[arg(long)]
        run: Option<u32>,
        /// Only steps after this one.
        #[arg(long)]
        since_step: Option<u64>,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// List a job's checkpoints.
    Checkpoints {
        /// Job id.
        id: String,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// The main job on embedded defaults: a coordinator and CPU workers on loopback train the
    /// small SG-WAM on a synthetic store, with a random-weight VGGT teacher's cached features
    /// for the geometry loss; prints where the curves and checkpoints are.
    Demo {
        /// Where the job store, logs, checkpoints and curves go (cleared first).
        #[arg(long, default_value = "runs/demo")]
        dir: PathBuf,
        /// Data-parallel workers (ranks).
        #[arg(long, default_value_t = 2)]
        workers: u32,
        /// Training steps.
        #[arg(long, default_value_t = 300)]
        steps: u64,
        /// Samples per step on each worker.
        #[arg(long, default_value_t = 4)]
        batch_size: u32,
    },
    /// The small-scale replication of the paper's ablations from a spec
    /// (examples/replication/ablations.yaml): synthetic stores, a local cluster running the
    /// spec's sweeps, then a probe and a closed-loop evaluation of every trial.
    Replicate(Box<ReplicateArgs>),
    /// Cancel a job.
    Cancel {
        /// Job id.
        id: String,
        /// Why (recorded on the job).
        #[arg(long, default_value = "")]
        reason: String,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Serve a checkpoint's deployed policy over gRPC (PolicyService): runs
    /// `sgwam-policy serve`, which links libtorch (this client does not). `sgwam serve
    /// --help` lists its options.
    #[command(disable_help_flag = true)]
    Serve {
        /// The checkpoint and `sgwam-policy serve`'s options.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Closed-loop success rates of a checkpoint on the synthetic LIBERO-shaped suites:
    /// runs `sgwam-policy eval`. `sgwam eval --help` lists its options.
    #[command(disable_help_flag = true)]
    Eval {
        /// The checkpoint and `sgwam-policy eval`'s options.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Sweeps: many trials of one job over a search space, compared in one table.
    Sweep {
        #[command(subcommand)]
        command: SweepCommand,
    },
}

#[derive(Debug, Subcommand)]
enum SweepCommand {
    /// Submit a sweep file (YAML; keys are the SweepSpec proto field names, `base` is a job).
    Submit {
        /// The sweep file (examples/sweeps/*.yaml).
        file: PathBuf,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Show a sweep: one row per trial with its values, state, rank and metrics.
    #[command(visible_alias = "get")]
    Show {
        /// Sweep id.
        id: String,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Wait for a sweep to end, then show it; the exit status is how it ended (0 completed,
    /// 3 completed with a failed trial, 4 cancelled, 5 timed out).
    Wait {
        /// Sweep id.
        id: String,
        #[command(flatten)]
        flags: WaitFlags,
    },
    /// Print a sweep's trials as CSV (every swept value and every final metric).
    Export {
        /// Sweep id.
        id: String,
    },
    /// List sweeps, newest first.
    List {
        /// At most this many.
        #[arg(long, default_value_t = 20)]
        limit: u32,
        #[command(flatten)]
        output: JsonFlag,
    },
    /// Cancel a sweep: its running trials are cancelled, the rest never start.
    Cancel {
        /// Sweep id.
        id: String,
        /// Why (recorded on the sweep and its trials).
        #[arg(long, default_value = "")]
        reason: String,
        #[command(flatten)]
        output: JsonFlag,
    },
}

#[tokio::main]
async fn main() -> ExitCode {
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    let cli = Cli::parse();
    match run(cli).await {
        Ok(code) => code,
        // The reader of standard output went away (`sgwam list | head`): not a failure.
        Err(error) if sgwam_cli_support::is_broken_pipe(&*error) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::from(EXIT_ERROR)
        }
    }
}

/// Runs the command; `Ok` holds the exit status (an [`Outcome`]'s for the waits).
async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let done = |result: anyhow::Result<()>| result.map(|()| ExitCode::SUCCESS);
    match &cli.command {
        Command::Serve { args } => return done(sgwam_cli::demo::run_policy_tool("serve", args)),
        Command::Eval { args } => return done(sgwam_cli::demo::run_policy_tool("eval", args)),
        _ => {}
    }
    if let Command::Demo {
        dir,
        workers,
        steps,
        batch_size,
    } = cli.command
    {
        let args = sgwam_cli::demo::DemoArgs {
            dir,
            workers,
            steps,
            batch_size,
        };
        return done(sgwam_cli::demo::run(args).await);
    }
    if let Command::Replicate(args) = cli.command {
        return done(sgwam_cli::replicate::run(*args).await);
    }
    if let Command::Submit {
        file,
        dry_run: true,
        ..
    } = &cli.command
    {
        let spec = sgwam_cli::job_file::read_job_file(file)?;
        print!("{}", sgwam_cli::job_file::resolved_config_yaml(&spec)?);
        return Ok(ExitCode::SUCCESS);
    }
    let address = coordinator_url(cli.coordinator.as_deref());
    let token = cli.token.as_deref();
    let ca_cert = cli.ca_cert.as_deref();
    if let Command::Sweep { command } = cli.command {
        let mut client = connect_sweeps(&address, token, ca_cert).await?;
        return match command {
            SweepCommand::Submit { file, output } => {
                done(sweep_commands::submit(&mut client, &file, output.json).await)
            }
            SweepCommand::Show { id, output } => {
                done(sweep_commands::show(&mut client, &id, output.json).await)
            }
            SweepCommand::Wait { id, flags } => {
                let outcome = sweep_commands::wait(&mut client, &id, &flags.resolve()?).await?;
                Ok(outcome.exit_code())
            }
            SweepCommand::Export { id } => done(sweep_commands::export(&mut client, &id).await),
            SweepCommand::List { limit, output } => {
                done(sweep_commands::list(&mut client, limit, output.json).await)
            }
            SweepCommand::Cancel { id, reason, output } => {
                done(sweep_commands::cancel(&mut client, &id, &reason, output.json).await)
            }
        };
    }
    let mut client = connect(&address, token, ca_cert).await?;
    match cli.command {
        Command::Submit { file, output, .. } => {
            done(commands::submit(&mut client, &file, output.json).await)
        }
        Command::List {
            states,
            limit,
            output,
        } => done(commands::list(&mut client, &states, limit, output.json).await),
        Command::Get { id, output } => done(commands::get(&mut client, &id, output.json).await),
        Command::Watch { id } => {
            let job = commands::watch(&mut client, &id).await?;
            Ok(Outcome::of_job(job.state)
                .unwrap_or(Outcome::Failed)
                .exit_code())
        }
        Command::Wait { id, flags } => {
            let outcome = commands::wait(&mut client, &id, &flags.resolve()?).await?;
            Ok(outcome.exit_code())
        }
        Command::Metrics {
            id,
            names,
            csv,
            max_points,
            run,
            since_step,
            output,
        } => {
            let args = MetricsArgs {
                job_id: id,
                names,
                csv,
                json: output.json,
                max_points,
                run_id: run,
                since_step,
            };
            done(commands::metrics(&mut client, args).await)
        }
        Command::Checkpoints { id, output } => {
            done(commands::checkpoints(&mut client, &id, output.json).await)
        }
        Command::Cancel { id, reason, output } => {
            done(commands::cancel(&mut client, &id, &reason, output.json).await)
        }
        Command::Demo { .. }
        | Command::Replicate(_)
        | Command::Sweep { .. }
        | Command::Serve { .. }
        | Command::Eval { .. } => unreachable!("handled above"),
    }
}
