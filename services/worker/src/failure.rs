//! What kind of failure ended a run, for the coordinator's restart policy.
//!
//! The trainer fails with an `anyhow` error; the worker knows more than the error text: which
//! phase failed (joining the collective, resuming), whether the collective broke (a peer is
//! gone), and whether the trainer's non-finite step budget ran out. [`classify`] turns that
//! into the wire [`FailureKind`], so a lost peer restarts the job without using up its
//! `max_restarts`, a corrupt checkpoint is skipped for the one before it, and a full disk
//! fails the job at once.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use sgwam_dataset::DatasetError;
use sgwam_proto::v1::FailureKind;
use sgwam_trainer::checkpoint::CheckpointError;
use sgwam_trainer::train::GradientSync;
use tch::Tensor;

/// A run's failure: the error and its kind.
#[derive(Debug)]
pub struct RunError {
    /// What failed, with its causes.
    pub error: anyhow::Error,
    /// What kind of failure it is.
    pub kind: FailureKind,
}

impl RunError {
    /// A failure of the trainer itself.
    pub fn training(error: anyhow::Error) -> RunError {
        RunError {
            error,
            kind: FailureKind::Training,
        }
    }

    /// The collective with the other ranks could not be formed or broke.
    pub fn peer_lost(error: anyhow::Error) -> RunError {
        RunError {
            error,
            kind: FailureKind::PeerLost,
        }
    }

    /// The object store or disk failed.
    pub fn storage(error: anyhow::Error) -> RunError {
        RunError {
            error,
            kind: FailureKind::Storage,
        }
    }

    /// The checkpoint to resume from cannot be read or does not fit.
    pub fn unreadable_checkpoint(error: anyhow::Error) -> RunError {
        RunError {
            error: error.context("the checkpoint to resume from is unreadable"),
            kind: FailureKind::CheckpointUnreadable,
        }
    }

    /// Storage when an I/O error caused it, else training (opening the data source).
    pub fn storage_or_training(error: anyhow::Error) -> RunError {
        if is_storage(&error) {
            RunError::storage(error)
        } else {
            RunError::training(error)
        }
    }
}

/// The kind of a failure of [`sgwam_trainer::train::Trainer::run`]: non-finite when the
/// trainer's budget of skipped steps ran out, peer-lost when the collective broke, storage
/// when an I/O error caused it, training otherwise.
pub fn classify(
    error: anyhow::Error,
    non_finite: bool,
    collective_broken: &AtomicBool,
) -> RunError {
    let kind = if non_finite {
        FailureKind::NonFinite
    } else if collective_broken.load(Ordering::SeqCst) {
        FailureKind::PeerLost
    } else if is_storage(&error) {
        FailureKind::Storage
    } else {
        FailureKind::Training
    };
    RunError { error, kind }
}

/// Whether an I/O error (of the disk, a checkpoint file or the object store checkpoints go
/// to) or a missing, unreachable or damaged demonstration store is among the causes.
fn is_storage(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| {
        cause.is::<std::io::Error>()
            || cause
                .downcast_ref::<DatasetError>()
                .is_some_and(DatasetError::is_store_fault)
            || matches!(
                cause.downcast_ref::<CheckpointError>(),
                Some(CheckpointError::Io { .. } | CheckpointError::Store { .. })
            )
    })
}

/// The TCP collective, remembering whether it broke: an error of the collective means a peer
/// died or the network between the ranks failed, not that training went wrong.
pub struct WatchedCollective {
    inner: Box<dyn GradientSync + Send>,
    broken: Arc<AtomicBool>,
}

impl WatchedCollective {
    /// Wraps `inner`; the flag turns true at its first error.
    pub fn new(inner: Box<dyn GradientSync + Send>) -> (WatchedCollective, Arc<AtomicBool>) {
        let broken = Arc::new(AtomicBool::new(false));
        let watched = WatchedCollective {
            inner,
            broken: Arc::clone(&broken),
        };
        (watched, broken)
    }

    fn watch<T>(&self, result: anyhow::Result<T>) -> anyhow::Result<T> {
        if result.is_err() {
            self.broken.store(true, Ordering::SeqCst);
        }
        result
    }
}

impl GradientSync for WatchedCollective {
    fn rank(&self) -> usize {
        self.inner.rank()
    }

    fn world_size(&self) -> usize {
        self.inner.world_size()
    }

    fn all_reduce_mean(&mut self, tensors: &[Tensor]) -> anyhow::Result<()> {
        let result = self.inner.all_reduce_mean(tensors);
        self.watch(result)
    }

    fn broadcast_from_root(&mut self, tensors: &[Tensor]) -> anyhow::Result<()> {
        let result = self.inner.broadcast_from_root(tensors);
        self.watch(result)
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use anyhow::Context;
    use sgwam_dataset::LoaderConfig;
    use sgwam_trainer::train::store_source::StoreSource;

    use super::*;

    #[test]
    fn kinds_follow_what_the_worker_knows() {
        let calm = AtomicBool::new(false);
        let broken = AtomicBool::new(true);
        let bug = || anyhow::anyhow!("shape mismatch");
        assert_eq!(classify(bug(), false, &calm).kind, FailureKind::Training);
        assert_eq!(classify(bug(), true, &broken).kind, FailureKind::NonFinite);
        assert_eq!(classify(bug(), false, &broken).kind, FailureKind::PeerLost);
        let disk_full = CheckpointError::Io {
            dir: PathBuf::from("/ckpt"),
            file: "online.safetensors".into(),
            action: "write",
            source: std::io::Error::other("no space left on device"),
        };
        let wrapped = anyhow::Error::new(disk_full).context("saving the checkpoint at step 8");
        let failure = classify(wrapped, false, &calm);
        assert_eq!(failure.kind, FailureKind::Storage);
        assert!(format!("{:#}", failure.error).contains("no space left"));
        let io = Err::<(), _>(std::io::Error::other("EIO")).context("reading shard 3");
        assert_eq!(
            RunError::storage_or_training(io.unwrap_err()).kind,
            FailureKind::Storage
        );
        // A job whose store does not exist fails as a storage fault, which the default
        // restart policy does not retry.
        let missing = std::env::temp_dir().join("sgwam-no-such-store");
        let opened = StoreSource::new(&missing.display().to_string(), LoaderConfig::default());
        let failure = RunError::storage_or_training(opened.err().expect("no store there"));
        assert_eq!(failure.kind, FailureKind::Storage);
        assert!(
            format!("{:#}", failure.error).contains("no store at"),
            "{:#}",
            failure.error
        );
        let bad_config = DatasetError::config("batch_size", "must be at least 1");
        assert_eq!(
            RunError::storage_or_training(bad_config.into()).kind,
            FailureKind::Training
        );
        let corrupt = RunError::unreadable_checkpoint(bug());
        assert_eq!(corrupt.kind, FailureKind::CheckpointUnreadable);
        assert!(format!("{:#}", corrupt.error).starts_with("the checkpoint to resume from"));
    }

    #[test]
    fn a_failing_collective_raises_the_flag() {
        let (mut single, broken) =
            WatchedCollective::new(Box::new(sgwam_trainer::collective::TcpCollective::single()));
        single.all_reduce_mean(&[]).unwrap();
        assert!(!broken.load(Ordering::SeqCst));
        let _ = single.watch::<()>(Err(anyhow::anyhow!("connection reset by peer")));
        assert!(broken.load(Ordering::SeqCst));
    }
}
