//! `println!` into a pipe whose reader is gone, in a real process: with the hook of
//! `exit_quietly_on_closed_stdout` the process exits with status 0 and writes nothing to
//! standard error; without it, it panics ("failed printing to stdout").
//!
//! The process is this test program run again with `SGWAM_CLOSED_STDOUT_CHILD` set, which
//! makes it print rows (the test has no libtest harness, so the child's standard output holds
//! only what it prints).

use std::process::{Command, Output, Stdio};

const CHILD: &str = "SGWAM_CLOSED_STDOUT_CHILD";
const TEST: &str = "a_closed_stdout_ends_the_process_quietly_with_the_hook";

fn main() {
    // The part of libtest's command line that test runners (cargo-nextest) list tests with.
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|arg| arg == "--list") {
        if !args.iter().any(|arg| arg == "--ignored") {
            println!("{TEST}: test");
        }
        return;
    }
    match std::env::var(CHILD) {
        Ok(mode) => child(&mode),
        Err(_) => {
            a_closed_stdout_ends_the_process_quietly_with_the_hook();
            println!("{TEST}: ok");
        }
    }
}

/// Prints rows until the closed pipe stops it.
fn child(mode: &str) {
    if mode == "hook" {
        sgwam_cli_support::exit_quietly_on_closed_stdout();
    }
    for row in 0..1_000_000 {
        println!("row {row}");
    }
    // Unreachable: the first row already meets the closed pipe.
    std::process::exit(77);
}

fn run_child(mode: &str) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    Command::new(std::env::current_exe().unwrap())
        .env(CHILD, mode)
        .env("RUST_BACKTRACE", "1")
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

fn a_closed_stdout_ends_the_process_quietly_with_the_hook() {
    let quiet = run_child("hook");
    let stderr = String::from_utf8_lossy(&quiet.stderr);
    assert_eq!(quiet.status.code(), Some(0), "{stderr}");
    assert!(stderr.is_empty(), "{stderr}");

    // The same program without the hook panics: what the hook is for.
    let loud = run_child("none");
    let stderr = String::from_utf8_lossy(&loud.stderr);
    assert_ne!(loud.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("failed printing to stdout"), "{stderr}");
}
