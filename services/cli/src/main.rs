//! `sgwam`: the command line of SG-WAM Train.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sgwam_cli::client::{connect, connect_sweeps};
use sgwam_cli::commands::{self, MetricsArgs};
use sgwam_cli::sweep_commands;

#[derive(Debug, Parser)]
#[command(
    name = "sgwam",
    version,
    about = "Submit, watch and inspect SG-WAM training jobs"
)]
struct Cli {
    /// Coordinator address.
    #[arg(
        long,
        global = true,
        env = "SGWAM_ADDR",
        default_value = "http://127.0.0.1:50051"
    )]
    addr: String,
    /// Bearer token of the coordinator.
    #[arg(long, global = true, env = "SGWAM_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) to verify an https:// coordinator.
    #[arg(long, global = true, env = "SGWAM_CA_CERT")]
    ca_cert: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Submit a job file (YAML; keys are the JobSpec proto field names).
    Submit {
        /// The job file.
        file: PathBuf,
    },
    /// List jobs, newest first.
    List {
        /// Only these states (queued, scheduled, running, succeeded, failed, cancelled).
        #[arg(long = "state", value_delimiter = ',')]
        states: Vec<String>,
        /// At most this many.
        #[arg(long, default_value_t = 50)]
        limit: u32,
    },
    /// Show one job.
    Status {
        /// Job id.
        id: String,
    },
    /// Follow a job with a live progress bar until it ends.
    Watch {
        /// Job id.
        id: String,
    },
    /// Show a job's metric series (a summary table, or every point with --csv).
    Metrics {
        /// Job id.
        id: String,
        /// Metric names (comma-separated); default all.
        #[arg(long, value_delimiter = ',')]
        names: Vec<String>,
        /// Print every point as CSV.
        #[arg(long)]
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
    },
    /// List a job's checkpoints.
    Checkpoints {
        /// Job id.
        id: String,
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
    /// Cancel a job.
    Cancel {
        /// Job id.
        id: String,
        /// Why (recorded on the job).
        #[arg(long, default_value = "")]
        reason: String,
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
    },
    /// Show a sweep: one row per trial with its values, state, rank and metrics.
    Show {
        /// Sweep id.
        id: String,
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
    },
    /// Cancel a sweep: its running trials are cancelled, the rest never start.
    Cancel {
        /// Sweep id.
        id: String,
        /// Why (recorded on the sweep and its trials).
        #[arg(long, default_value = "")]
        reason: String,
    },
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Serve { args } => return sgwam_cli::demo::run_policy_tool("serve", args),
        Command::Eval { args } => return sgwam_cli::demo::run_policy_tool("eval", args),
        _ => {}
    }
    if let Command::Demo {
        dir,
        workers,
        steps,
        batch_size,
    } = cli.command
    {
        return sgwam_cli::demo::run(sgwam_cli::demo::DemoArgs {
            dir,
            workers,
            steps,
            batch_size,
        })
        .await;
    }
    if let Command::Sweep { command } = cli.command {
        let mut client =
            connect_sweeps(&cli.addr, cli.token.as_deref(), cli.ca_cert.as_deref()).await?;
        return match command {
            SweepCommand::Submit { file } => sweep_commands::submit(&mut client, &file).await,
            SweepCommand::Show { id } => sweep_commands::show(&mut client, &id).await,
            SweepCommand::Export { id } => sweep_commands::export(&mut client, &id).await,
            SweepCommand::List { limit } => sweep_commands::list(&mut client, limit).await,
            SweepCommand::Cancel { id, reason } => {
                sweep_commands::cancel(&mut client, &id, &reason).await
            }
        };
    }
    let mut client = connect(&cli.addr, cli.token.as_deref(), cli.ca_cert.as_deref()).await?;
    match cli.command {
        Command::Submit { file } => commands::submit(&mut client, &file).await,
        Command::List { states, limit } => commands::list(&mut client, &states, limit).await,
        Command::Status { id } => commands::status(&mut client, &id).await,
        Command::Watch { id } => commands::watch(&mut client, &id).await,
        Command::Metrics {
            id,
            names,
            csv,
            max_points,
            run,
            since_step,
        } => {
            let args = MetricsArgs {
                job_id: id,
                names,
                csv,
                max_points,
                run_id: run,
                since_step,
            };
            commands::metrics(&mut client, args).await
        }
        Command::Checkpoints { id } => commands::checkpoints(&mut client, &id).await,
        Command::Cancel { id, reason } => commands::cancel(&mut client, &id, &reason).await,
        Command::Demo { .. }
        | Command::Sweep { .. }
        | Command::Serve { .. }
        | Command::Eval { .. } => unreachable!("handled above"),
    }
}
