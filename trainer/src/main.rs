//! `sgwam-trainer`: run the model from the command line.

mod cli;

use clap::Parser;

fn main() -> anyhow::Result<()> {
    // A reader that stops early (`| head`) ends the program quietly instead of a panic.
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = cli::Cli::parse();
    cli::run(args)
}
