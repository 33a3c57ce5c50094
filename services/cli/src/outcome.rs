//! How a job or a sweep ended, and the exit status `sgwam wait`, `sgwam watch` and
//! `sgwam sweep wait` report it with, so a script can branch on the status alone.
//!
//! | status | meaning |
//! | --- | --- |
//! | 0 | the job succeeded; the sweep completed with no failed trial |
//! | 1 | the command itself failed (bad input, the coordinator refused or cannot be reached) |
//! | 2 | the command line is wrong (clap's usage error) |
//! | 3 | the job failed; the sweep completed with at least one failed trial |
//! | 4 | the job or the sweep was cancelled |
//! | 5 | `--timeout` passed before it ended |

use std::process::ExitCode;

use sgwam_proto::v1::{JobState, Sweep, SweepState};

/// The status of a command that failed (`error: ...` on standard error).
pub const EXIT_ERROR: u8 = 1;

/// The exit statuses, for `--help`.
pub const EXIT_CODES_HELP: &str = "\
Exit status of wait, watch and sweep wait: 0 succeeded (a sweep: completed, no trial failed),
3 failed (a sweep: some trial failed), 4 cancelled, 5 --timeout passed first. Any command:
1 error, 2 usage.";

/// How a job or sweep ended, or that the wait for it ran out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Succeeded,
    Failed,
    Cancelled,
    TimedOut,
}

impl Outcome {
    /// The exit status that reports this outcome.
    pub const fn code(self) -> u8 {
        match self {
            Outcome::Succeeded => 0,
            Outcome::Failed => 3,
            Outcome::Cancelled => 4,
            Outcome::TimedOut => 5,
        }
    }

    /// [`Outcome::code`] as the process's exit code.
    pub fn exit_code(self) -> ExitCode {
        ExitCode::from(self.code())
    }

    /// How a job in `state` (the wire's value) ended; `None` while it has not.
    pub fn of_job(state: i32) -> Option<Outcome> {
        match JobState::try_from(state).ok()? {
            JobState::Succeeded => Some(Outcome::Succeeded),
            JobState::Failed => Some(Outcome::Failed),
            JobState::Cancelled => Some(Outcome::Cancelled),
            JobState::Unspecified | JobState::Queued | JobState::Scheduled | JobState::Running => {
                None
            }
        }
    }

    /// How a sweep ended; `None` while it runs. A completed sweep with a failed trial is a
    /// failure: a trial an early-stopping rule stopped is cancelled, which is not.
    pub fn of_sweep(sweep: &Sweep) -> Option<Outcome> {
        match SweepState::try_from(sweep.state).ok()? {
            SweepState::Completed => {
                let failed = sweep
                    .trials
                    .iter()
                    .any(|trial| trial.state == JobState::Failed as i32);
                Some(if failed {
                    Outcome::Failed
                } else {
                    Outcome::Succeeded
                })
            }
            SweepState::Cancelled => Some(Outcome::Cancelled),
            SweepState::Unspecified | SweepState::Running => None,
        }
    }

    /// `succeeded`, `failed`, `cancelled` or `timed out`.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Succeeded => "succeeded",
            Outcome::Failed => "failed",
            Outcome::Cancelled => "cancelled",
            Outcome::TimedOut => "timed out",
        }
    }
}

#[cfg(test)]
mod tests {
    use sgwam_proto::v1::SweepTrial;

    use super::*;

    #[test]
    fn every_outcome_has_its_own_status() {
        let codes: Vec<u8> = [
            Outcome::Succeeded,
            Outcome::Failed,
            Outcome::Cancelled,
            Outcome::TimedOut,
        ]
        .iter()
        .map(|outcome| outcome.code())
        .collect();
        assert_eq!(codes, [0, 3, 4, 5]);
        // Neither clap's usage status nor the error status.
        assert!(!codes.contains(&EXIT_ERROR) && !codes.contains(&2));
    }

    #[test]
    fn only_ended_jobs_have_an_outcome() {
        assert_eq!(
            Outcome::of_job(JobState::Succeeded as i32),
            Some(Outcome::Succeeded)
        );
        assert_eq!(
            Outcome::of_job(JobState::Failed as i32),
            Some(Outcome::Failed)
        );
        assert_eq!(
            Outcome::of_job(JobState::Cancelled as i32),
            Some(Outcome::Cancelled)
        );
        for state in [JobState::Queued, JobState::Scheduled, JobState::Running] {
            assert_eq!(Outcome::of_job(state as i32), None, "{state:?}");
        }
        assert_eq!(Outcome::of_job(99), None);
    }

    #[test]
    fn a_completed_sweep_fails_with_a_failed_trial_but_not_with_a_stopped_one() {
        let sweep = |state: SweepState, trials: &[JobState]| Sweep {
            state: state as i32,
            trials: trials
                .iter()
                .map(|trial| SweepTrial {
                    state: *trial as i32,
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        };
        assert_eq!(
            Outcome::of_sweep(&sweep(SweepState::Running, &[JobState::Failed])),
            None
        );
        assert_eq!(
            Outcome::of_sweep(&sweep(
                SweepState::Completed,
                &[JobState::Succeeded, JobState::Cancelled]
            )),
            Some(Outcome::Succeeded)
        );
        assert_eq!(
            Outcome::of_sweep(&sweep(
                SweepState::Completed,
                &[JobState::Succeeded, JobState::Failed]
            )),
            Some(Outcome::Failed)
        );
        assert_eq!(
            Outcome::of_sweep(&sweep(SweepState::Cancelled, &[JobState::Succeeded])),
            Some(Outcome::Cancelled)
        );
    }
}
