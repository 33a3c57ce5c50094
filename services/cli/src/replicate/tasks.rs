//! Child processes run a few at a time (the probes and evaluations of a replication), each
//! with its output in a log file; a failure is reported, not fatal.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Mutex;

/// One process to run.
#[derive(Debug)]
pub struct Task {
    /// What the log calls it (`probe SG-WAM`).
    pub name: String,
    pub command: Command,
    /// Where its standard output and error go.
    pub log: PathBuf,
}

/// Runs every task, at most `parallel` at once, and returns `(name, why)` of each that could
/// not start or exited unsuccessfully, in the order they ended.
pub fn run_all(tasks: Vec<Task>, parallel: usize) -> Vec<(String, String)> {
    let queue = Mutex::new(VecDeque::from(tasks));
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..parallel.max(1) {
            scope.spawn(|| {
                loop {
                    let next = queue.lock().expect("the task queue").pop_front();
                    let Some(task) = next else { break };
                    if let Err(why) = run_one(task.command, &task.log) {
                        failures
                            .lock()
                            .expect("the failures")
                            .push((task.name, why));
                    }
                }
            });
        }
    });
    failures.into_inner().expect("the failures")
}

fn run_one(mut command: Command, log: &PathBuf) -> Result<(), String> {
    let file = std::fs::File::create(log).map_err(|error| format!("{}: {error}", log.display()))?;
    let err = file
        .try_clone()
        .map_err(|error| format!("{}: {error}", log.display()))?;
    let status = command
        .stdin(Stdio::null())
        .stdout(Stdio::from(file))
        .stderr(Stdio::from(err))
        .status()
        .map_err(|error| format!("starting {:?}: {error}", command.get_program()))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!("{status} (see {})", log.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_runs_and_failures_are_named() {
        let dir = std::env::temp_dir().join(format!("sgwam-tasks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let task = |name: &str, script: &str| {
            let mut command = Command::new("sh");
            command.args(["-c", script]);
            Task {
                name: name.into(),
                command,
                log: dir.join(format!("{name}.txt")),
            }
        };
        let failures = run_all(
            vec![
                task("a", "echo one"),
                task("b", "echo two >&2; exit 3"),
                task("c", "echo three"),
            ],
            2,
        );
        assert_eq!(failures.len(), 1);
        assert_eq!(failures[0].0, "b");
        assert!(
            failures[0].1.contains("exit status: 3"),
            "{}",
            failures[0].1
        );
        let read = |name: &str| std::fs::read_to_string(dir.join(format!("{name}.txt"))).unwrap();
        assert_eq!(read("a"), "one\n");
        assert_eq!(read("b"), "two\n");
        assert_eq!(read("c"), "three\n");
        std::fs::remove_dir_all(&dir).ok();
    }
}
