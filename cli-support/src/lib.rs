//! What every SG-WAM binary does the same way at the process level.
//!
//! A program whose standard output is piped into `head` (or any reader that stops early) sees
//! its next write fail with `EPIPE`: Rust ignores `SIGPIPE`, so `println!` panics ("failed
//! printing to stdout: Broken pipe") with a backtrace hint, and a `write!` returns an error
//! that `main` would report. Neither is a failure of the program: the reader has what it
//! wanted. [`exit_quietly_on_closed_stdout`] turns the first into a quiet exit with status 0,
//! and [`is_broken_pipe`] lets `main` treat the second the same way.
//!
//! The exit keeps status 0 (rather than restoring `SIGPIPE`, which would end the process by
//! the signal, status 141 in a shell) so that `set -o pipefail` scripts reading the head of a
//! listing do not fail.

use std::error::Error;
use std::io;
use std::panic::PanicHookInfo;
use std::sync::Once;

/// The start of the panic message of `print!`/`println!` when writing to standard output fails
/// (`std::io::stdio::print_to`).
const STDOUT_PRINT_PANIC: &str = "failed printing to stdout";

/// Installs (once) a panic hook that ends the process with status 0, printing nothing, when
/// the panic is `println!` meeting a closed standard output; any other panic goes to the hook
/// that was installed before. Call it first thing in `main`.
pub fn exit_quietly_on_closed_stdout() {
    static INSTALL: Once = Once::new();
    INSTALL.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info: &PanicHookInfo<'_>| {
            if is_closed_stdout_panic(info.payload_as_str()) {
                std::process::exit(0);
            }
            previous(info);
        }));
    });
}

/// Whether a panic message is `print!` failing because standard output's reader is gone.
fn is_closed_stdout_panic(message: Option<&str>) -> bool {
    let broken_pipe = io::Error::from(io::ErrorKind::BrokenPipe).to_string();
    message.is_some_and(|message| {
        message.starts_with(STDOUT_PRINT_PANIC)
            && (message.contains("Broken pipe") || message.contains(&broken_pipe))
    })
}

/// Whether `error` or any error in its chain of sources is an I/O error of kind
/// [`io::ErrorKind::BrokenPipe`]: what a write to a closed pipe returns.
pub fn is_broken_pipe(error: &(dyn Error + 'static)) -> bool {
    let mut current = Some(error);
    while let Some(error) = current {
        if let Some(io) = error.downcast_ref::<io::Error>()
            && io.kind() == io::ErrorKind::BrokenPipe
        {
            return true;
        }
        current = error.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_closed_stdout_panic_is_quiet() {
        assert!(is_closed_stdout_panic(Some(
            "failed printing to stdout: Broken pipe (os error 32)"
        )));
        assert!(!is_closed_stdout_panic(Some(
            "failed printing to stdout: No space left on device (os error 28)"
        )));
        assert!(!is_closed_stdout_panic(Some(
            "failed printing to stderr: Broken pipe (os error 32)"
        )));
        assert!(!is_closed_stdout_panic(Some("index out of bounds")));
        assert!(!is_closed_stdout_panic(None));
    }

    #[derive(Debug)]
    struct Wrapped(io::Error);

    impl std::fmt::Display for Wrapped {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("writing the table")
        }
    }

    impl Error for Wrapped {
        fn source(&self) -> Option<&(dyn Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn a_broken_pipe_is_found_anywhere_in_the_chain() {
        let direct = io::Error::from(io::ErrorKind::BrokenPipe);
        assert!(is_broken_pipe(&direct));
        let wrapped = Wrapped(io::Error::from(io::ErrorKind::BrokenPipe));
        assert!(is_broken_pipe(&wrapped));
        let other = Wrapped(io::Error::from(io::ErrorKind::PermissionDenied));
        assert!(!is_broken_pipe(&other));
    }

    #[test]
    fn a_real_write_to_a_closed_pipe_is_a_broken_pipe() {
        use std::io::Write;
        let (reader, mut writer) = io::pipe().expect("a pipe");
        drop(reader);
        let error = writer.write_all(b"row\n").expect_err("no reader");
        assert!(is_broken_pipe(&error), "{error:?}");
    }
}
