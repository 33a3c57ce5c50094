//! `sgwam-coordinator`: loads the config, starts the coordinator, stops on Ctrl-C or SIGTERM.

use anyhow::Context;
use clap::Parser;
use sgwam_coordinator::config::CoordinatorArgs;
use sgwam_coordinator::telemetry::init_logging;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    // A reader that stops early (`| head`) ends the program quietly instead of a panic.
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    let args = CoordinatorArgs::parse();
    let check_only = args.check_config;
    let config = args.resolve().context("failed to load configuration")?;
    if check_only {
        let report = sgwam_coordinator::config_check::check(&config)
            .context("failed to load configuration")?;
        println!("{report}");
        return Ok(());
    }
    init_logging(config.log_format);
    let running = sgwam_coordinator::start(&config)
        .await
        .context("failed to start the coordinator")?;
    shutdown_signal().await;
    tracing::info!("shutting down");
    running
        .shutdown()
        .await
        .context("coordinator stopped with an error")?;
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
