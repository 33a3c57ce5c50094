//! Per-step metrics as structured records, and the sinks that receive them: JSON lines (on
//! disk or an object store) and in memory; the worker adds one that batches them to the
//! coordinator.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use sgwam_dataset::{StoreLocation, local_path};

use crate::checkpoint::LocalCopy;

/// Everything the loop knows about one optimizer step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    /// The step just completed (1-based: the number of optimizer steps taken so far).
    pub step: u64,
    pub loss_act: f64,
    pub loss_geo: Option<f64>,
    pub loss_pred: Option<f64>,
    pub loss_total: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate of every parameter group at this step.
    pub lr: BTreeMap<String, f64>,
    /// Samples per second of this rank, for this step.
    pub samples_per_sec: f64,
    /// Steps skipped so far because of a non-finite loss or gradient.
    pub skipped_steps: u64,
    /// Whether this step was skipped.
    pub skipped: bool,
}

impl StepMetrics {
    /// The scalar series of this record by metric name, as the dashboard plots them.
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut out = vec![
            ("loss/act".to_string(), self.loss_act),
            ("loss/total".to_string(), self.loss_total),
            ("grad_norm".to_string(), self.grad_norm),
            ("throughput/samples_per_s".to_string(), self.samples_per_sec),
        ];
        if let Some(geo) = self.loss_geo {
            out.push(("loss/geo".into(), geo));
        }
        if let Some(pred) = self.loss_pred {
            out.push(("loss/pred".into(), pred));
        }
        // Decayed and undecayed halves of a group share its rate: report it once.
        for (group, lr) in self
            .lr
            .iter()
            .filter(|(group, _)| !group.ends_with("_no_decay"))
        {
            out.push((format!("lr/{group}"), *lr));
        }
        out
    }
}

/// Receives step metrics.
pub trait MetricsSink {
    fn record(&mut self, metrics: &StepMetrics) -> anyhow::Result<()>;
    fn flush(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Appends one JSON object per step to a file.
pub struct JsonlSink {
    file: std::io::BufWriter<std::fs::File>,
    upload: Option<Upload>,
}

/// Where the lines of a sink on an object store go: the local file is uploaded whole at every
/// flush (an object cannot be appended to), so the object always holds complete lines.
struct Upload {
    store: StoreLocation,
    name: String,
    local: PathBuf,
    _staging: LocalCopy,
}

impl JsonlSink {
    /// Appends to the local file `path` (created with its directory). A last line cut short
    /// (a run killed mid-write) is dropped first, so the lines appended stay whole; a run
    /// resumed at step `resumed_at` also drops the rows of later steps, which it trains again.
    pub fn create(path: &Path, resumed_at: Option<u64>) -> anyhow::Result<Self> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        drop_partial_last_line(path).with_context(|| format!("repairing {}", path.display()))?;
        if let Some(step) = resumed_at {
            drop_rows_after(path, step).with_context(|| {
                format!("dropping the rows after step {step} of {}", path.display())
            })?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(Self {
            file: std::io::BufWriter::new(file),
            upload: None,
        })
    }

    /// Appends to the file at `url`: a local path, `file://`, or an object on an object store
    /// (its earlier lines are kept, so a resumed run continues the file; see [`Self::create`]).
    pub fn open_url(url: &str, resumed_at: Option<u64>) -> anyhow::Result<Self> {
        if let Some(path) = local_path(url) {
            return Self::create(&path, resumed_at);
        }
        let (parent, name) = url
            .rsplit_once('/')
            .filter(|(_, name)| !name.is_empty())
            .with_context(|| format!("{url}: a metrics file URL must end in a file name"))?;
        let store = StoreLocation::open(parent, false)?;
        let staging = LocalCopy::new("metrics").context("staging the metrics file")?;
        let local = staging.path().join(name);
        if store.exists(name)? {
            store.get_to_file(name, &local)?;
        }
        let mut sink = Self::create(&local, resumed_at)?;
        sink.upload = Some(Upload {
            store,
            name: name.to_string(),
            local,
            _staging: staging,
        });
        Ok(sink)
    }
}

/// Truncates `path` after its last newline when it does not end in one.
fn drop_partial_last_line(path: &Path) -> std::io::Result<()> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(err) => return Err(err),
    };
    if bytes.last().is_none_or(|&b| b == b'\n') {
        return Ok(());
    }
    let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    std::fs::OpenOptions::new()
        .write(true)
        .open(path)?
        .set_len(whole as u64)
}

/// Rewrites `path` without the rows whose `step` is past `step`; other lines stay.
fn drop_rows_after(path: &Path, step: u64) -> std::io::Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(err) => return Err(err),
    };
    let later = |line: &str| {
        serde_json::from_str::<serde_json::Value>(line)
            .ok()
            .and_then(|row| row["step"].as_u64())
            .is_some_and(|s| s > step)
    };
    let kept: String = text
        .lines()
        .filter(|line| !later(line))
        .flat_map(|line| [line, "\n"])
        .collect();
    if kept.len() == text.len() {
        return Ok(());
    }
    std::fs::write(path, kept)
}

impl MetricsSink for JsonlSink {
    fn record(&mut self, metrics: &StepMetrics) -> anyhow::Result<()> {
        serde_json::to_writer(&mut self.file, metrics)?;
        self.file.write_all(b"\n")?;
        Ok(())
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        self.file.flush()?;
        if let Some(upload) = &self.upload {
            upload.store.put_file(&upload.name, &upload.local)?;
        }
        Ok(())
    }
}

/// Keeps every record (tests, and callers that forward them elsewhere).
#[derive(Debug, Default)]
pub struct MemorySink {
    pub records: Vec<StepMetrics>,
}

impl MetricsSink for MemorySink {
    fn record(&mut self, metrics: &StepMetrics) -> anyhow::Result<()> {
        self.records.push(metrics.clone());
        Ok(())
    }
}

/// Sends every record to several sinks.
pub struct FanOut<'a>(pub Vec<&'a mut dyn MetricsSink>);

impl MetricsSink for FanOut<'_> {
    fn record(&mut self, metrics: &StepMetrics) -> anyhow::Result<()> {
        for sink in &mut self.0 {
            sink.record(metrics)?;
        }
        Ok(())
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        for sink in &mut self.0 {
            sink.flush()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run killed mid-line leaves half a record; the resumed run's sink drops it, so every
    /// line of the file parses.
    #[test]
    fn a_line_cut_short_is_dropped_before_appending() {
        let dir = std::env::temp_dir().join(format!("sgwam-jsonl-{}", std::process::id()));
        let path = dir.join("metrics.jsonl");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(&path, "{\"step\":1}\n{\"step\":2,\"loss").unwrap();
        let mut sink = JsonlSink::create(&path, None).unwrap();
        sink.record(&StepMetrics {
            step: 2,
            loss_act: 0.5,
            loss_geo: None,
            loss_pred: None,
            loss_total: 0.5,
            grad_norm: 1.0,
            lr: BTreeMap::new(),
            samples_per_sec: 10.0,
            skipped_steps: 0,
            skipped: false,
        })
        .unwrap();
        sink.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let steps: Vec<u64> = text
            .lines()
            .map(|line| {
                serde_json::from_str::<serde_json::Value>(line).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert_eq!(steps, vec![1, 2]);
        // A file that ends whole, or a new one, is left as it is.
        drop_partial_last_line(&path).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
        drop_partial_last_line(&dir.join("missing.jsonl")).unwrap();
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Steps between the checkpoint a run resumes from and the kill are trained again; their
    /// first rows go, so every step has one row.
    #[test]
    fn a_resumed_run_drops_the_rows_it_trains_again() {
        let dir = std::env::temp_dir().join(format!("sgwam-jsonl-resume-{}", std::process::id()));
        let path = dir.join("metrics.jsonl");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            &path,
            "{\"step\":1}\n{\"step\":2}\n{\"step\":3}\n{\"step\":4}\n",
        )
        .unwrap();
        JsonlSink::create(&path, Some(2)).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "{\"step\":1}\n{\"step\":2}\n"
        );
        JsonlSink::create(&path, None).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "{\"step\":1}\n{\"step\":2}\n"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
