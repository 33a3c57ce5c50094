//! `sgwam-dataset`: build, import, inspect and check demonstration stores, and compute their
//! teacher-feature caches (with the trainer's VGGT, so this binary links libtorch; the
//! `sgwam-dataset` library does not).

mod cli;

fn main() -> std::process::ExitCode {
    // A reader that stops early (`| head`) ends the program quietly instead of a panic.
    sgwam_cli_support::exit_quietly_on_closed_stdout();
    cli::init_tracing();
    match cli::run() {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
