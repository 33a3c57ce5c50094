//! Writing checkpoints with the protocol of the module documentation: a hidden temporary
//! directory, fsynced files, the manifest last, then an atomic rename.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sha2::{Digest, Sha256};
use tch::{Device, Tensor};

use super::{
    ASIDE_PREFIX, CHECKPOINT_FORMAT_VERSION, CheckpointError, FileEntry, FileKind, MANIFEST_FILE,
    Manifest, TEMP_PREFIX, file_kind, hex, invalid_file_name, step_dir_name,
};

/// A checkpoint being written. Files go into a hidden temporary directory; [`Self::commit`]
/// publishes it as `step-N`. Dropping the writer uncommitted (an error on the way) removes the
/// temporary directory, so failed writes leave nothing behind.
#[derive(Debug)]
pub struct CheckpointWriter {
    root: PathBuf,
    step: u64,
    temp: PathBuf,
    files: BTreeMap<String, FileEntry>,
    committed: bool,
}

impl CheckpointWriter {
    /// Starts the checkpoint of `step` under `root`, creating `root` if needed.
    pub fn begin(root: &Path, step: u64) -> Result<Self, CheckpointError> {
        fs::create_dir_all(root).map_err(CheckpointError::io(root, ".", "create"))?;
        let temp = root.join(format!("{TEMP_PREFIX}{step:08}-{}", unique_suffix()));
        // `create_dir`, not `create_dir_all`: it fails if the name is somehow taken, so two
        // writers never share a temporary directory.
        fs::create_dir(&temp).map_err(CheckpointError::io(root, &file_name(&temp), "create"))?;
        Ok(Self {
            root: root.to_path_buf(),
            step,
            temp,
            files: BTreeMap::new(),
            committed: false,
        })
    }

    /// Writes named tensors (of any device, layout and supported dtype) as one safetensors
    /// file. Names must be unique: the safetensors writer would silently produce a header
    /// that disagrees with its data otherwise.
    pub fn tensors<S: AsRef<str>>(
        &mut self,
        file: &str,
        tensors: &[(S, Tensor)],
    ) -> Result<(), CheckpointError> {
        self.check_new_name(file, FileKind::Tensors)?;
        let mut seen = BTreeSet::new();
        for (name, _) in tensors {
            if !seen.insert(name.as_ref()) {
                return Err(
                    self.invalid(file, format!("tensor `{}` is listed twice", name.as_ref()))
                );
            }
        }
        // tch's writer refuses non-contiguous tensors; copying to the CPU first also keeps a
        // CUDA tensor's device-to-host copy out of the per-tensor serialization callback.
        // `no_grad`: the copies of trainable parameters must not extend an autograd graph.
        let cpu: Vec<(&str, Tensor)> = tch::no_grad(|| {
            tensors
                .iter()
                .map(|(name, tensor)| (name.as_ref(), tensor.to_device(Device::Cpu).contiguous()))
                .collect()
        });
        let path = self.temp.join(file);
        Tensor::write_safetensors(&cpu, &path).map_err(|source| CheckpointError::Torch {
            dir: self.temp.clone(),
            file: file.to_string(),
            source,
        })?;
        // The safetensors crate flushes but does not fsync; the data must be on disk before
        // the manifest vouches for it.
        let handle = File::open(&path).map_err(CheckpointError::io(&self.temp, file, "open"))?;
        handle
            .sync_all()
            .map_err(CheckpointError::io(&self.temp, file, "fsync"))?;
        let entry = hash_file(handle).map_err(CheckpointError::io(&self.temp, file, "hash"))?;
        self.files.insert(file.to_string(), entry);
        Ok(())
    }

    /// Writes `value` as a pretty-printed JSON document.
    pub fn json<T: Serialize + ?Sized>(
        &mut self,
        file: &str,
        value: &T,
    ) -> Result<(), CheckpointError> {
        self.check_new_name(file, FileKind::Json)?;
        let bytes = serde_json::to_vec_pretty(value).map_err(|source| CheckpointError::Json {
            dir: self.temp.clone(),
            file: file.to_string(),
            source,
        })?;
        write_synced(&self.temp, file, &bytes)?;
        self.files.insert(file.to_string(), entry_of(&bytes));
        Ok(())
    }

    /// Writes `bytes` unchanged as `file` (a `.json` must hold JSON: the reader checks it), for
    /// documents that come as files, such as a backbone's tokenizer.
    pub fn bytes(&mut self, file: &str, bytes: &[u8]) -> Result<(), CheckpointError> {
        self.check_new_name(file, file_kind(file))?;
        write_synced(&self.temp, file, bytes)?;
        self.files.insert(file.to_string(), entry_of(bytes));
        Ok(())
    }

    /// The step being written.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Writes the manifest and publishes the checkpoint as `<root>/step-N`, replacing an
    /// existing checkpoint of the same step. Returns the final directory.
    pub fn commit(mut self) -> Result<PathBuf, CheckpointError> {
        let manifest = Manifest {
            format_version: CHECKPOINT_FORMAT_VERSION,
            step: self.step,
            created_unix_ms: unix_ms(),
            files: std::mem::take(&mut self.files),
        };
        let bytes = serde_json::to_vec_pretty(&manifest).expect("a manifest always serializes");
        write_synced(&self.temp, MANIFEST_FILE, &bytes)?;
        sync_dir(&self.temp, &self.temp)?;
        let final_dir = self.root.join(step_dir_name(self.step));
        publish(&self.root, &self.temp, &final_dir)?;
        self.committed = true;
        Ok(final_dir)
    }

    fn check_new_name(&self, file: &str, kind: FileKind) -> Result<(), CheckpointError> {
        if let Some(reason) = invalid_file_name(file) {
            return Err(self.invalid(file, reason.to_string()));
        }
        if file_kind(file) != kind {
            let extension = match kind {
                FileKind::Tensors => ".safetensors",
                _ => ".json",
            };
            return Err(self.invalid(file, format!("its name must end with {extension}")));
        }
        if self.files.contains_key(file) {
            return Err(self.invalid(file, "it is written twice".to_string()));
        }
        Ok(())
    }

    fn invalid(&self, file: &str, reason: String) -> CheckpointError {
        CheckpointError::InvalidName {
            dir: self.temp.clone(),
            file: file.to_string(),
            reason,
        }
    }
}

impl Drop for CheckpointWriter {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.temp);
        }
    }
}

/// Writes a whole checkpoint in one call: the tensor files, then the JSON documents.
pub fn write_checkpoint(
    root: &Path,
    step: u64,
    tensor_files: &[(&str, &[(String, Tensor)])],
    json_files: &[(&str, serde_json::Value)],
) -> Result<PathBuf, CheckpointError> {
    let mut writer = CheckpointWriter::begin(root, step)?;
    for (file, tensors) in tensor_files {
        writer.tensors(file, tensors)?;
    }
    for (file, value) in json_files {
        writer.json(file, value)?;
    }
    writer.commit()
}

/// Removes the hidden directories that crashed writes leave under `root` and returns them.
/// Call it only while no writer uses `root`, e.g. when a run starts: it cannot tell a crashed
/// write from a running one.
pub fn remove_stale_temp_dirs(root: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let entries = match fs::read_dir(root) {
        Ok(entries) => entries,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(err) => return Err(CheckpointError::io(root, ".", "list")(err)),
    };
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry.map_err(CheckpointError::io(root, ".", "list"))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(TEMP_PREFIX) || name.starts_with(ASIDE_PREFIX) {
            fs::remove_dir_all(entry.path()).map_err(CheckpointError::io(root, &name, "remove"))?;
            removed.push(entry.path());
        }
    }
    Ok(removed)
}

/// A fresh hidden name under `root` for the checkpoint directory `name` (`step-N`) while it is
/// replaced or removed; [`remove_stale_temp_dirs`] deletes what a crash leaves there.
pub(super) fn aside_path(root: &Path, name: &str) -> PathBuf {
    root.join(format!(
        "{ASIDE_PREFIX}{}-{}",
        name.trim_start_matches("step-"),
        unique_suffix()
    ))
}

/// Renames `temp` to `final_dir`, moving an existing `final_dir` aside first because a
/// directory cannot be renamed onto a non-empty one.
fn publish(root: &Path, temp: &Path, final_dir: &Path) -> Result<(), CheckpointError> {
    let final_name = file_name(final_dir);
    let aside = match fs::symlink_metadata(final_dir) {
        Ok(_) => {
            let aside = aside_path(root, &final_name);
            fs::rename(final_dir, &aside).map_err(CheckpointError::io(
                root,
                &final_name,
                "move aside",
            ))?;
            Some(aside)
        }
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => None,
        Err(err) => return Err(CheckpointError::io(root, &final_name, "inspect")(err)),
    };
    if let Err(err) = fs::rename(temp, final_dir) {
        // Put the old copy back so a failed (not crashed) re-write changes nothing.
        if let Some(aside) = &aside {
            let _ = fs::rename(aside, final_dir);
        }
        return Err(CheckpointError::io(root, &final_name, "rename into place")(
            err,
        ));
    }
    sync_dir(root, root)?;
    if let Some(aside) = aside
        && let Err(err) = fs::remove_dir_all(&aside)
    {
        // The new checkpoint is committed; a leftover hidden directory is only litter.
        tracing::warn!(dir = %aside.display(), %err, "cannot remove the replaced checkpoint");
    }
    Ok(())
}

/// Writes `bytes` to `dir/file` and fsyncs it.
fn write_synced(dir: &Path, file: &str, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut handle =
        File::create(dir.join(file)).map_err(CheckpointError::io(dir, file, "create"))?;
    handle
        .write_all(bytes)
        .map_err(CheckpointError::io(dir, file, "write"))?;
    handle
        .sync_all()
        .map_err(CheckpointError::io(dir, file, "fsync"))
}

/// Fsyncs a directory so the names created or renamed in it survive a power loss.
fn sync_dir(report_dir: &Path, dir: &Path) -> Result<(), CheckpointError> {
    File::open(dir)
        .and_then(|handle| handle.sync_all())
        .map_err(CheckpointError::io(report_dir, ".", "fsync"))
}

/// Size and sha256 of a whole file, read in large chunks.
pub(super) fn hash_file(mut file: File) -> std::io::Result<FileEntry> {
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buffer)?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
        bytes += n as u64;
    }
    Ok(FileEntry {
        bytes,
        sha256: hex(&hasher.finalize()),
    })
}

fn entry_of(bytes: &[u8]) -> FileEntry {
    FileEntry {
        bytes: bytes.len() as u64,
        sha256: hex(&Sha256::digest(bytes)),
    }
}

/// `<pid>-<nonce>`: the pid separates processes on one host, the nonce (time and a counter)
/// separates writers of one process and hosts sharing a file system.
fn unique_suffix() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or_default();
    let count = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("{}-{nanos:016x}{count:x}", std::process::id())
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or_default()
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_default()
}
