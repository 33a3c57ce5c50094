//! `sgwam-worker`: joins a coordinator's pool and trains what it is assigned.

use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "sgwam-worker", version, about = "SG-WAM Train worker")]
struct Args {
    /// The coordinator's gRPC URL.
    #[arg(
        long,
        env = "SGWAM_COORDINATOR",
        default_value = "http://127.0.0.1:50051"
    )]
    coordinator: String,
    /// Bearer token for every RPC.
    #[arg(long, env = "SGWAM_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    #[arg(long, env = "SGWAM_DEVICE", default_value = "cpu")]
    device: String,
    /// Address other ranks use to reach this worker's collective when it is rank 0.
    #[arg(long, env = "SGWAM_ADVERTISE_HOST", default_value = "127.0.0.1")]
    advertise_host: String,
    /// Register under this id (e.g. the pod name) instead of one the coordinator picks.
    #[arg(long, env = "SGWAM_WORKER_ID")]
    worker_id: Option<String>,
    /// Exit after one run instead of waiting for more work.
    #[arg(long)]
    exit_after_one_run: bool,
    /// libtorch intra-op threads (0: libtorch's default, one per core). Set it when several
    /// workers share a machine, so they do not oversubscribe its cores.
    #[arg(long, env = "SGWAM_THREADS", default_value_t = 0)]
    threads: i32,
    /// Log as JSON lines.
    #[arg(long, env = "SGWAM_LOG_JSON")]
    log_json: bool,
    /// Only check the settings, print them (the token redacted) and exit.
    #[arg(long)]
    check_config: bool,
}

fn main() -> anyhow::Result<()> {
    // A reader that stops early (`| head`) ends the program quietly instead of a panic.
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    let args = Args::parse();
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    if args.log_json {
        tracing_subscriber::fmt()
            .json()
            .with_env_filter(filter)
            .init();
    } else {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .init();
    }
    let device = sgwam_trainer::parse_device(&args.device)
        .map_err(|error| anyhow::anyhow!("device (--device / SGWAM_DEVICE): {error}"))?;
    let config = sgwam_worker::WorkerConfig {
        coordinator: args.coordinator,
        token: args.token,
        device,
        advertise_host: args.advertise_host,
        exit_after_one_run: args.exit_after_one_run,
        worker_id: args.worker_id,
    };
    sgwam_worker::config_check::validate(&config, args.threads)?;
    if args.check_config {
        println!(
            "{}",
            sgwam_worker::config_check::report(&config, args.threads)
        );
        return Ok(());
    }
    if args.threads > 0 {
        tch::set_num_threads(args.threads);
    }
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(sgwam_worker::run_worker(config))
}
