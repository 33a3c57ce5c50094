//! What happens to a job when its run fails, as plain functions: restart from the latest valid
//! checkpoint or fail, and which checkpoint that is.
//!
//! Like Determined's `max_restarts` and torchrun's whole-gang restarts: a failed run stops its
//! whole gang and the job goes back to the queue for a new run that resumes from the latest
//! checkpoint still on the job's one surviving branch. Each failure has a [`FailureKind`]; the
//! [`RestartPolicy`] says which kinds restart without using up `max_restarts` (a lost node is
//! not the job's fault) and which fail the job at once (restarting cannot cure a full disk or a
//! diverged loss).

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::curves::{RunStart, visibility_ceilings};
use crate::ids::RunId;
use crate::store::{CheckpointRow, RunFailureRow};

/// Why a run ended badly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureKind {
    /// A gang member stopped heartbeating (killed, its node lost or partitioned away), or it
    /// left its run while the coordinator was down.
    WorkerLost,
    /// A rank's collective with its peers broke: a peer died or the network between them did.
    PeerLost,
    /// The trainer failed (a bug, bad data, out of memory).
    Training,
    /// Reading or writing the object store or local disk failed.
    Storage,
    /// The checkpoint the run resumed from could not be read (corrupt or truncated).
    CheckpointUnreadable,
    /// Too many steps had a non-finite loss or gradient.
    NonFinite,
    /// A rank stopped training although nobody told it to.
    UnexpectedStop,
    /// Training completed but the evaluation of its final checkpoint failed (or rank 0 ended
    /// the run without reporting it). Never restarted, whatever the policy lists: a new run
    /// would only resume at the last step and meet the same evaluation.
    Evaluation,
}

impl FailureKind {
    /// Every kind.
    pub const ALL: [FailureKind; 8] = [
        FailureKind::WorkerLost,
        FailureKind::PeerLost,
        FailureKind::Training,
        FailureKind::Storage,
        FailureKind::CheckpointUnreadable,
        FailureKind::NonFinite,
        FailureKind::UnexpectedStop,
        FailureKind::Evaluation,
    ];

    /// The stored and configured name (`worker_lost`).
    pub fn as_str(self) -> &'static str {
        match self {
            FailureKind::WorkerLost => "worker_lost",
            FailureKind::PeerLost => "peer_lost",
            FailureKind::Training => "training",
            FailureKind::Storage => "storage",
            FailureKind::CheckpointUnreadable => "checkpoint_unreadable",
            FailureKind::NonFinite => "non_finite",
            FailureKind::UnexpectedStop => "unexpected_stop",
            FailureKind::Evaluation => "evaluation",
        }
    }

    /// Inverse of [`FailureKind::as_str`].
    pub fn parse(text: &str) -> Option<FailureKind> {
        FailureKind::ALL
            .into_iter()
            .find(|kind| kind.as_str() == text)
    }
}

impl fmt::Display for FailureKind {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(self.as_str())
    }
}

/// A run's failure: its kind and the message for the user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunFailure {
    /// What kind of failure.
    pub kind: FailureKind,
    /// What happened, naming the rank and worker.
    pub reason: String,
}

/// How the coordinator restarts failed jobs (the `restart` section of its config).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RestartPolicy {
    /// `max_restarts` of a job whose spec leaves it unset (Determined's default is 5).
    pub default_max_restarts: u32,
    /// Kinds that restart without counting against `max_restarts`: losing a node or a peer is
    /// the cluster's fault, not the job's, and an unreadable checkpoint is skipped for the one
    /// before it.
    pub uncounted: Vec<FailureKind>,
    /// Uncounted restarts a job may take before further ones count, so a flapping cluster
    /// cannot restart a job forever.
    pub max_uncounted_restarts: u32,
    /// Kinds that fail the job at once: a restart would meet the same full disk or the same
    /// diverged loss again.
    pub fatal: Vec<FailureKind>,
    /// When a rank reports that its peers vanished, how long (ms) to wait for the root cause (a
    /// rank's own failure report or the lost worker's missed heartbeats) before deciding on
    /// the peer's report, so the failure is counted by its cause.
    pub peer_failure_grace_ms: u64,
}

impl Default for RestartPolicy {
    fn default() -> RestartPolicy {
        RestartPolicy {
            default_max_restarts: 5,
            uncounted: vec![
                FailureKind::WorkerLost,
                FailureKind::PeerLost,
                FailureKind::CheckpointUnreadable,
            ],
            max_uncounted_restarts: 20,
            fatal: vec![FailureKind::Storage, FailureKind::NonFinite],
            peer_failure_grace_ms: 1_000,
        }
    }
}

impl RestartPolicy {
    /// Checks what a config file can get wrong; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(kind) = self.uncounted.iter().find(|kind| self.fatal.contains(kind)) {
            return Err(format!(
                "restart.uncounted and restart.fatal both list `{kind}`"
            ));
        }
        if self.uncounted.contains(&FailureKind::Evaluation) {
            return Err(
                "restart.uncounted must not list `evaluation`: an evaluation failure is never \
                 restarted"
                    .into(),
            );
        }
        if self.default_max_restarts > 100 {
            return Err("restart.default_max_restarts must be <= 100".into());
        }
        Ok(())
    }
}

/// What to do with a job whose current run failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RestartDecision {
    /// Queue a new run; `counted` says whether it uses up one of `max_restarts`.
    Restart {
        /// Whether it counts against `max_restarts`.
        counted: bool,
    },
    /// Fail the job with this reason.
    Fail {
        /// The job's failure reason.
        reason: String,
    },
}

/// Decides on a failure of a job's current run. `max_restarts` is the spec's value (unset:
/// the policy's default); `earlier` are the failures of the job's earlier runs (those that
/// were restarted).
pub fn decide(
    policy: &RestartPolicy,
    max_restarts: Option<u32>,
    earlier: &[RunFailureRow],
    failure: &RunFailure,
) -> RestartDecision {
    let max_restarts = max_restarts.unwrap_or(policy.default_max_restarts);
    if failure.kind == FailureKind::Evaluation {
        return RestartDecision::Fail {
            reason: format!(
                "{} (training completed and its checkpoints stay listed; an evaluation failure \
                 is not restarted)",
                failure.reason
            ),
        };
    }
    if policy.fatal.contains(&failure.kind) {
        return RestartDecision::Fail {
            reason: format!(
                "{} (a {} failure, which is not restarted)",
                failure.reason, failure.kind
            ),
        };
    }
    let uncounted_so_far = earlier.iter().filter(|row| !row.counted).count();
    if policy.uncounted.contains(&failure.kind)
        && uncounted_so_far < policy.max_uncounted_restarts as usize
    {
        return RestartDecision::Restart { counted: false };
    }
    let counted_so_far = earlier.iter().filter(|row| row.counted).count();
    if counted_so_far < max_restarts as usize {
        return RestartDecision::Restart { counted: true };
    }
    RestartDecision::Fail {
        reason: format!(
            "{} (restarts exhausted: {counted_so_far} of max_restarts {max_restarts} used)",
            failure.reason
        ),
    }
}

/// The checkpoint a new run resumes from: the latest (by step) that is on the job's surviving
/// branch and was not found unreadable. A checkpoint of run `r` at step `s` is on the branch
/// when no later run resumed from a step before `s` (such a run threw away everything `r`
/// did after its resume point). `None`: start fresh.
pub fn resume_checkpoint<'a>(
    checkpoints: &'a [CheckpointRow],
    runs: &[RunStart],
    rejected: &[(RunId, u64)],
) -> Option<&'a CheckpointRow> {
    let ceilings: BTreeMap<RunId, u64> = visibility_ceilings(runs);
    checkpoints
        .iter()
        .filter(|checkpoint| {
            ceilings
                .get(&checkpoint.run_id)
                .is_none_or(|&ceiling| checkpoint.step <= ceiling)
        })
        .filter(|checkpoint| !rejected.contains(&(checkpoint.run_id, checkpoint.step)))
        .max_by_key(|checkpoint| (checkpoint.step, checkpoint.run_id))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::JobId;

    fn failure(kind: FailureKind) -> RunFailure {
        RunFailure {
            kind,
            reason: "rank 1 (worker w-2) lost".into(),
        }
    }

    fn row(run_id: RunId, kind: FailureKind, counted: bool) -> RunFailureRow {
        RunFailureRow {
            job_id: JobId(1),
            run_id,
            kind,
            reason: String::new(),
            counted,
            ended_ms: 0,
        }
    }

    fn checkpoint(run_id: RunId, step: u64) -> CheckpointRow {
        CheckpointRow {
            job_id: JobId(1),
            run_id,
            step,
            uri: format!("file:///ckpt/{run_id}/{step}"),
            metrics: Default::default(),
            created_ms: 0,
        }
    }

    fn start(run_id: RunId, resume_step: u64) -> RunStart {
        RunStart {
            run_id,
            resume_step,
        }
    }

    #[test]
    fn counted_failures_restart_up_to_max_restarts() {
        let policy = RestartPolicy::default();
        let mut earlier = Vec::new();
        for run in 0..3 {
            let decision = decide(&policy, Some(3), &earlier, &failure(FailureKind::Training));
            assert_eq!(decision, RestartDecision::Restart { counted: true });
            earlier.push(row(run, FailureKind::Training, true));
        }
        let RestartDecision::Fail { reason } =
            decide(&policy, Some(3), &earlier, &failure(FailureKind::Training))
        else {
            panic!("the fourth failure must fail the job");
        };
        assert!(
            reason.contains("restarts exhausted: 3 of max_restarts 3"),
            "{reason}"
        );
        assert!(reason.starts_with("rank 1 (worker w-2) lost"), "{reason}");
    }

    #[test]
    fn an_evaluation_failure_is_never_restarted() {
        // Even a policy that would restart it as uncounted or counted fails the job.
        let policy = RestartPolicy {
            fatal: vec![],
            ..RestartPolicy::default()
        };
        let RestartDecision::Fail { reason } =
            decide(&policy, Some(5), &[], &failure(FailureKind::Evaluation))
        else {
            panic!("an evaluation failure must fail the job");
        };
        assert!(reason.contains("is not restarted"), "{reason}");
        let listed = RestartPolicy {
            uncounted: vec![FailureKind::Evaluation],
            ..RestartPolicy::default()
        };
        assert!(listed.validate().unwrap_err().contains("evaluation"));
    }

    #[test]
    fn unset_max_restarts_takes_the_policy_default_and_zero_never_restarts() {
        let policy = RestartPolicy {
            uncounted: vec![],
            ..RestartPolicy::default()
        };
        let five: Vec<RunFailureRow> = (0..5)
            .map(|run| row(run, FailureKind::Training, true))
            .collect();
        assert!(matches!(
            decide(&policy, None, &five[..4], &failure(FailureKind::WorkerLost)),
            RestartDecision::Restart { counted: true }
        ));
        assert!(matches!(
            decide(&policy, None, &five, &failure(FailureKind::WorkerLost)),
            RestartDecision::Fail { .. }
        ));
        assert!(matches!(
            decide(&policy, Some(0), &[], &failure(FailureKind::Training)),
            RestartDecision::Fail { .. }
        ));
    }

    #[test]
    fn lost_nodes_do_not_count_until_their_own_cap() {
        let policy = RestartPolicy {
            max_uncounted_restarts: 2,
            ..RestartPolicy::default()
        };
        let lost = failure(FailureKind::WorkerLost);
        assert_eq!(
            decide(&policy, Some(0), &[], &lost),
            RestartDecision::Restart { counted: false }
        );
        let earlier = [
            row(0, FailureKind::WorkerLost, false),
            row(1, FailureKind::PeerLost, false),
        ];
        // The uncounted budget is spent: the next loss counts, and max_restarts 0 fails it.
        assert!(matches!(
            decide(&policy, Some(0), &earlier, &lost),
            RestartDecision::Fail { .. }
        ));
        assert_eq!(
            decide(&policy, Some(1), &earlier, &lost),
            RestartDecision::Restart { counted: true }
        );
    }

    #[test]
    fn fatal_kinds_fail_at_once_with_the_kind_named() {
        let policy = RestartPolicy::default();
        for kind in [FailureKind::Storage, FailureKind::NonFinite] {
            let RestartDecision::Fail { reason } = decide(&policy, Some(100), &[], &failure(kind))
            else {
                panic!("{kind} must fail the job");
            };
            assert!(reason.contains(&format!("a {kind} failure")), "{reason}");
        }
    }

    #[test]
    fn the_policy_is_configurable_per_kind() {
        let policy: RestartPolicy = serde_yaml::from_str(
            "uncounted: [training]\nfatal: [worker_lost]\nmax_uncounted_restarts: 1",
        )
        .unwrap();
        policy.validate().unwrap();
        assert_eq!(
            decide(&policy, Some(0), &[], &failure(FailureKind::Training)),
            RestartDecision::Restart { counted: false }
        );
        assert!(matches!(
            decide(&policy, Some(9), &[], &failure(FailureKind::WorkerLost)),
            RestartDecision::Fail { .. }
        ));
        let both = RestartPolicy {
            uncounted: vec![FailureKind::Storage],
            ..RestartPolicy::default()
        };
        assert!(both.validate().unwrap_err().contains("`storage`"));
        let unknown = serde_yaml::from_str::<RestartPolicy>("fatal: [oom]").unwrap_err();
        assert!(unknown.to_string().contains("oom"), "{unknown}");
    }

    #[test]
    fn kind_names_round_trip() {
        for kind in FailureKind::ALL {
            assert_eq!(FailureKind::parse(kind.as_str()), Some(kind));
            let yaml = serde_yaml::to_string(&kind).unwrap();
            assert_eq!(yaml.trim(), kind.as_str());
        }
        assert_eq!(FailureKind::parse("lost"), None);
    }

    #[test]
    fn resume_takes_the_latest_checkpoint() {
        let checkpoints = [checkpoint(0, 2), checkpoint(0, 4), checkpoint(0, 6)];
        let chosen = resume_checkpoint(&checkpoints, &[start(0, 0)], &[]).unwrap();
        assert_eq!((chosen.run_id, chosen.step), (0, 6));
        assert_eq!(resume_checkpoint(&[], &[start(0, 0)], &[]), None);
    }

    #[test]
    fn resume_skips_rejected_checkpoints_and_dead_branches() {
        // Run 0 wrote 2, 4, 6 and died; run 1 resumed from 6, found it unreadable; run 2
        // resumed from 4 and wrote 5, then died. Run 0's step 6 is rejected (and on a branch
        // run 2 threw away), so run 3 resumes from run 2's step 5.
        let checkpoints = [
            checkpoint(0, 2),
            checkpoint(0, 4),
            checkpoint(2, 5),
            checkpoint(0, 6),
        ];
        let runs = [start(0, 0), start(1, 6), start(2, 4)];
        let chosen = resume_checkpoint(&checkpoints, &runs, &[(0, 6)]).unwrap();
        assert_eq!((chosen.run_id, chosen.step), (2, 5));
        // Without run 2's checkpoint, the newest valid one is run 0's step 4: step 6 is past
        // run 2's resume point even if it had not been rejected.
        let chosen = resume_checkpoint(&checkpoints[..2], &runs, &[]).unwrap();
        assert_eq!((chosen.run_id, chosen.step), (0, 4));
        let none_left = resume_checkpoint(&checkpoints[..1], &runs, &[(0, 2)]);
        assert_eq!(none_left, None, "every checkpoint rejected: start fresh");
    }
}
