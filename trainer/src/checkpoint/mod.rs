//! Checkpoints: self-describing, checksummed, atomically written directories.
//!
//! # Layout
//!
//! A checkpoint of step `N` is the directory `<root>/step-<N as 8 digits>/` holding
//! safetensors files of named tensors (Hugging Face names, so `safetensors.torch.load_file`
//! reads them), JSON documents, and `manifest.json`:
//!
//! ```json
//! { "format_version": 1, "step": 1200, "created_unix_ms": 1767225600000,
//!   "files": { "online.safetensors": { "bytes": 1234, "sha256": "9f86d0…" } } }
//! ```
//!
//! The manifest is the commit record: a directory without a valid one is not a checkpoint.
//!
//! # Write protocol
//!
//! [`CheckpointWriter`] makes a crash at any point leave every earlier checkpoint valid and
//! never a half-written one visible:
//!
//! 1. Everything is written into a fresh sibling `<root>/.tmp-step-<N>-<pid>-<nonce>/`. Names
//!    starting with `.` are never listed as checkpoints.
//! 2. Each file is written and `fsync`ed; its size and sha256 (of the bytes read back) go
//!    into the manifest.
//! 3. `manifest.json` is written last and `fsync`ed, then the temporary directory itself, so
//!    its entries are durable before it becomes visible.
//! 4. If `step-N` already exists (re-checkpoint of a step), it is renamed aside to
//!    `.old-step-<N>-<pid>-<nonce>`. The temporary directory is renamed to `step-N` (atomic on
//!    POSIX), the root is `fsync`ed so the rename is durable, and the old copy is removed.
//!
//! A crash before step 4 leaves only a hidden directory. Within step 4, `step-N` is the old
//! complete copy, the new complete copy, or, between the two renames of a re-checkpoint,
//! absent (the old copy then sits in `.old-step-…` and [`latest_valid`] returns step `N - 1`).
//! Crashes leave hidden directories behind: [`remove_stale_temp_dirs`] deletes them. Only one
//! writer may use a root at a time.
//!
//! # Verification
//!
//! [`read_checkpoint`] refuses a directory unless its manifest parses, has a supported
//! `format_version` and the step of its name, and every listed file exists with the recorded
//! size and sha256, and every tensor file has a consistent safetensors header. Damage after
//! the fact (a truncated copy, bit rot) is thus an error naming the file, and [`latest_valid`]
//! falls back to the newest checkpoint that passes.
//!
//! # Object stores
//!
//! [`CheckpointRoot`] names a root by URL: a local path or `file://` takes the protocol above;
//! `s3://`, `gs://` and `az://` (crate features `s3`, `gcs`, `azure`) take the one of
//! `remote.rs`: the checkpoint is staged by the same writer in a temporary directory, its files
//! are uploaded, the manifest last, and a `step-N/` without a manifest is not a checkpoint.
//! [`open_checkpoint`] reads either by URL, a remote one through a verified temporary copy.
//! All file I/O lives in `write.rs`, `read.rs` and `remote.rs`.

mod error;
mod read;
mod remote;
mod retention;
mod root;
mod write;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use error::CheckpointError;
pub use read::{Checkpoint, latest_valid, list_checkpoints, read_checkpoint};
pub use remote::LocalCopy;
pub use retention::{KeepBest, MetricGoal, RetentionPolicy, apply_retention};
pub use root::{CheckpointRoot, PendingCheckpoint, open_checkpoint};
pub use write::{CheckpointWriter, remove_stale_temp_dirs, write_checkpoint};

/// The manifest layout this build writes and the only one it reads.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;

/// The name of the commit record inside a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// Prefixes of the hidden directories of the write protocol, never listed as checkpoints.
const TEMP_PREFIX: &str = ".tmp-step-";
const ASIDE_PREFIX: &str = ".old-step-";

/// The commit record of a checkpoint: what it holds and how to check it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub step: u64,
    pub created_unix_ms: u64,
    /// By file name, sorted, so the manifest of the same contents is the same bytes.
    pub files: BTreeMap<String, FileEntry>,
}

/// Size and checksum of one file of a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    pub bytes: u64,
    /// Lowercase hex.
    pub sha256: String,
}

/// What a file of a checkpoint holds, told by its extension so a manifest needs no kind field
/// and `ls` tells it too.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FileKind {
    Tensors,
    Json,
    /// Written by a newer build; verified by size and checksum only.
    Other,
}

fn file_kind(name: &str) -> FileKind {
    if name.ends_with(".safetensors") {
        FileKind::Tensors
    } else if name.ends_with(".json") {
        FileKind::Json
    } else {
        FileKind::Other
    }
}

/// The directory name of the checkpoint of `step`.
pub fn step_dir_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// The step of a checkpoint directory name; `None` for anything else, including non-canonical
/// spellings such as `step-7`, so two directories never claim the same step.
pub fn parse_step_dir_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("step-")?;
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let step = digits.parse().ok()?;
    (step_dir_name(step) == name).then_some(step)
}

/// Why `name` cannot be a file of a checkpoint, if it cannot. Names are single plain path
/// components so a manifest can never point outside its directory.
fn invalid_file_name(name: &str) -> Option<&'static str> {
    if name.is_empty() {
        Some("it is empty")
    } else if name.contains(['/', '\\', '\0']) {
        Some("it must be a plain file name, without separators")
    } else if name.starts_with('.') {
        Some("it must not start with `.`")
    } else if name == MANIFEST_FILE {
        Some("manifest.json is written by the checkpoint store itself")
    } else {
        None
    }
}

/// Lowercase hex of a digest.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod name_tests {
    use super::*;

    #[test]
    fn step_names_round_trip_and_reject_other_spellings() {
        assert_eq!(step_dir_name(42), "step-00000042");
        assert_eq!(parse_step_dir_name("step-00000042"), Some(42));
        assert_eq!(parse_step_dir_name("step-123456789"), Some(123_456_789));
        for name in [
            "step-42",
            "step-+0000042",
            "step-0000004a",
            ".tmp-step-00000042",
            "x",
        ] {
            assert_eq!(parse_step_dir_name(name), None, "{name}");
        }
    }

    #[test]
    fn file_names_must_stay_inside_the_directory() {
        for name in [
            "",
            "../x.json",
            "a/b.json",
            ".hidden.json",
            "manifest.json",
            "..",
        ] {
            assert!(invalid_file_name(name).is_some(), "{name}");
        }
        assert_eq!(invalid_file_name("online.safetensors"), None);
        assert_eq!(file_kind("ema.safetensors"), FileKind::Tensors);
        assert_eq!(file_kind("config.json"), FileKind::Json);
        assert_eq!(file_kind("notes.txt"), FileKind::Other);
    }
}
