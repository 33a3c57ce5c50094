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
    /// Appends to the local file `path` (created with its directory).
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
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
    /// (its earlier lines are kept, so a resumed run continues the file).
    pub fn open_url(url: &str) -> anyhow::Result<Self> {
        if let Some(path) = local_path(url) {
            return Self::create(&path);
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
        let mut sink = Self::create(&local)?;
        sink.upload = Some(Upload {
            store,
            name: name.to_string(),
            local,
            _staging: staging,
        });
        Ok(sink)
    }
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
