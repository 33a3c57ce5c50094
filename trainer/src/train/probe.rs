//! The conditioning probe: how much a checkpoint's losses depend on what the policy sees and
//! on what it is told.
//!
//! A policy that completes no task may still fit its demonstrations by reading only part of
//! its input: a multi-task policy that ignores the instruction can move its gripper well and
//! still never know which object to pick. The probe scores the same batches three ways, with
//! every sample as recorded, with each sample's views (current and future, and the teacher
//! features that describe them) replaced by the next sample's in the batch, and with each
//! sample's instruction replaced by the next sample's. Everything else, the action chunk and
//! the flow-matching draws (τ, ε come from the sample's own seed), stays with the sample, so
//! the three scores are paired and their difference is what that input contributes. Nothing
//! is trained: the losses run under no-grad on the checkpoint's online and EMA parameters.
//!
//! The flow-matching loss depends on how τ is drawn, so it does not compare policies trained
//! under different τ laws, and it is not what a rollout executes. Each condition therefore
//! also scores the chunk the policy samples (its inference integration from noise seeded per
//! batch, the same in every condition) against the recorded chunk: the open-loop action error
//! that openpi and LeRobot report. The error of the best constant chunk (each batch's mean
//! action) puts it on a scale.

use std::borrow::Cow;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

use super::config::DataConfig;
use super::trainer::{
    SampleSource, checkpoint_architecture, checkpoint_batch_builder, checkpoint_config,
    default_source, load_policy_weights,
};
use crate::checkpoint::Checkpoint;
use crate::sgwam::SgWamPolicy;
use crate::sgwam::batch::{BatchBuilder, TrainingSample};
use crate::sgwam::policy::TrainingBatch;

/// Which input of every sample is replaced by the next sample's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Swap {
    /// Every sample as recorded.
    None,
    /// Both views, now and Δ steps ahead, with their teacher features.
    Images,
    /// The instruction.
    Instruction,
}

impl Swap {
    pub const ALL: [Swap; 3] = [Swap::None, Swap::Images, Swap::Instruction];

    /// How a report names the condition.
    pub fn label(self) -> &'static str {
        match self {
            Swap::None => "as recorded",
            Swap::Images => "images swapped",
            Swap::Instruction => "instruction swapped",
        }
    }

    /// `samples` with this input of sample i taken from sample i + 1 (the last from the
    /// first); the samples themselves, uncopied, for [`Swap::None`].
    pub fn apply(self, samples: &[TrainingSample]) -> Cow<'_, [TrainingSample]> {
        if self == Swap::None {
            return Cow::Borrowed(samples);
        }
        let count = samples.len();
        (0..count)
            .map(|i| {
                let donor = &samples[(i + 1) % count];
                let mut sample = samples[i].clone();
                match self {
                    Swap::None => {}
                    Swap::Images => {
                        sample.main_image = donor.main_image.clone();
                        sample.wrist_image = donor.wrist_image.clone();
                        sample.future_main_image = donor.future_main_image.clone();
                        sample.future_wrist_image = donor.future_wrist_image.clone();
                        sample.teacher_features = donor.teacher_features.clone();
                    }
                    Swap::Instruction => sample.instruction = donor.instruction.clone(),
                }
                sample
            })
            .collect::<Vec<_>>()
            .into()
    }
}

/// The mean of one loss over the probed batches, and its paired change against the samples
/// as recorded (None for the recorded condition itself).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LossSummary {
    pub mean: f64,
    /// Standard error of the mean over batches.
    pub stderr: f64,
    /// Mean of (this condition − as recorded) over the same batches, and its standard error.
    pub change: Option<(f64, f64)>,
}

/// One condition's losses; a term the model does not have is `None`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeRow {
    pub swap: Swap,
    pub act: LossSummary,
    /// Mean squared error of the sampled chunk against the recorded one over valid steps
    /// (normalised action units).
    pub chunk_error: LossSummary,
    pub geo: Option<LossSummary>,
    pub pred: Option<LossSummary>,
}

/// What [`ConditioningProbe::run`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeReport {
    pub batches: usize,
    pub samples: usize,
    /// Samples whose donor carries the same instruction: the instruction swap leaves them
    /// unchanged (tasks repeat within a batch by chance).
    pub same_instruction_donors: usize,
    /// [`ProbeRow::chunk_error`] of a policy that answers every sample of a batch with that
    /// batch's mean recorded action at every step: the scale an error is read against.
    pub constant_chunk_error: LossSummary,
    /// The recorded condition's chunk error per action dimension (x, y, z, roll, pitch, yaw,
    /// gripper for the simulator), mean over batches: which parts of the action the policy
    /// gets right.
    pub chunk_error_by_dim: Vec<f64>,
    /// The constant chunk's error per action dimension.
    pub constant_chunk_error_by_dim: Vec<f64>,
    pub rows: Vec<ProbeRow>,
}

impl ProbeReport {
    /// The row of one condition.
    pub fn row(&self, swap: Swap) -> &ProbeRow {
        self.rows
            .iter()
            .find(|row| row.swap == swap)
            .expect("every condition is probed")
    }

    /// A Markdown table: each loss as mean ± standard error, with its paired change.
    pub fn table(&self) -> String {
        let cell = |summary: &Option<&LossSummary>| match summary {
            None => "-".to_string(),
            Some(s) => match s.change {
                None => format!("{:.4} ± {:.4}", s.mean, s.stderr),
                Some((change, stderr)) => {
                    format!(
                        "{:.4} ± {:.4} ({change:+.4} ± {stderr:.4})",
                        s.mean, s.stderr
                    )
                }
            },
        };
        let mut out = String::from(
            "| inputs | loss/act | loss/geo | loss/pred | sampled chunk error |\n|---|---|---|---|---|\n",
        );
        for row in &self.rows {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                row.swap.label(),
                cell(&Some(&row.act)),
                cell(&row.geo.as_ref()),
                cell(&row.pred.as_ref()),
                cell(&Some(&row.chunk_error)),
            ));
        }
        out.push_str(&format!(
            "\n{} batches, {} samples ({} with a same-instruction donor); in brackets the paired change against the samples as recorded. A constant chunk (each batch's mean action) has a chunk error of {}.\n",
            self.batches,
            self.samples,
            self.same_instruction_donors,
            cell(&Some(&self.constant_chunk_error)),
        ));
        let dims = |values: &[f64]| {
            values
                .iter()
                .map(|v| format!("{v:.4}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        out.push_str(&format!(
            "Chunk error per action dimension, as recorded: [{}]; constant chunk: [{}].\n",
            dims(&self.chunk_error_by_dim),
            dims(&self.constant_chunk_error_by_dim),
        ));
        out
    }
}

/// A store to probe on instead of the training data: held-out demonstrations.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeldOutStore {
    pub url: String,
    /// Its teacher-feature cache; without one the geometry loss is not scored.
    pub teacher_cache: Option<String>,
}

/// The data the probe reads: `trained` with augmentation off, or `held_out` read like it.
fn probe_data(trained: DataConfig, held_out: Option<HeldOutStore>) -> DataConfig {
    let mut data = match (trained, &held_out) {
        (DataConfig::Synthetic { image_size, .. }, Some(_)) => DataConfig::Store {
            url: String::new(),
            image_size,
            threads: 1,
            normalization: Default::default(),
            augmentation: Default::default(),
            teacher_cache: None,
            teacher_sha256: None,
        },
        (trained, _) => trained,
    };
    if let DataConfig::Store {
        url,
        augmentation,
        teacher_cache,
        teacher_sha256,
        ..
    } = &mut data
    {
        augmentation.photometric = false;
        augmentation.spatial = false;
        if let Some(store) = held_out {
            *url = store.url;
            *teacher_cache = store.teacher_cache;
            *teacher_sha256 = None;
        }
    }
    data
}

/// A checkpoint's policy, with its batches' source.
pub struct ConditioningProbe {
    policy: SgWamPolicy,
    builder: BatchBuilder,
    source: Box<dyn SampleSource>,
    batch_size: usize,
    device: Device,
}

impl ConditioningProbe {
    /// The policy of `checkpoint` (online and EMA parameters) over `source`.
    pub fn new(
        checkpoint: &Checkpoint,
        source: Box<dyn SampleSource>,
        batch_size: usize,
        device: Device,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            batch_size >= 2,
            "batch_size: the probe swaps inputs between samples, so it needs at least 2, got {batch_size}"
        );
        let (policy, config) = checkpoint_architecture(checkpoint, device)?;
        load_policy_weights(&policy, checkpoint)?;
        let builder = checkpoint_batch_builder(checkpoint, &config, &policy)?;
        Ok(Self {
            policy,
            builder,
            source,
            batch_size,
            device,
        })
    }

    /// [`Self::new`] over the checkpoint's own training data, or over the store `held_out`
    /// when given (read with the training data's image size and normalisation mode; the
    /// action statistics are that store's own). Augmentation is off either way.
    pub fn with_data(
        checkpoint: &Checkpoint,
        held_out: Option<HeldOutStore>,
        batch_size: usize,
        device: Device,
    ) -> anyhow::Result<Self> {
        let mut config = checkpoint_config(checkpoint)?;
        config.data = probe_data(config.data, held_out);
        config.train.batch_size = batch_size;
        let source = default_source(&config, 0, 1)?;
        Self::new(checkpoint, source, batch_size, device)
    }

    /// Sets how the sampled chunks are integrated (noise scale, Euler steps).
    pub fn set_inference(
        &mut self,
        settings: crate::sgwam::action_expert::InferenceSettings,
    ) -> Result<(), crate::ModelError> {
        self.policy.set_inference(settings)
    }

    /// Scores `batches` batches under every [`Swap`].
    pub fn run(&mut self, batches: usize) -> anyhow::Result<ProbeReport> {
        anyhow::ensure!(batches >= 1, "batches: must be at least 1");
        let mut scores: Vec<Vec<BatchLosses>> = vec![Vec::new(); Swap::ALL.len()];
        let mut samples = 0;
        let mut same_instruction_donors = 0;
        let mut constant_errors: Vec<Vec<f64>> = Vec::with_capacity(batches);
        for index in 0..batches {
            let batch = self.source.next_batch(self.batch_size)?;
            anyhow::ensure!(
                batch.len() >= 2,
                "the data source gave a batch of {} samples; the probe needs at least 2",
                batch.len()
            );
            samples += batch.len();
            same_instruction_donors += (0..batch.len())
                .filter(|&i| batch[i].instruction == batch[(i + 1) % batch.len()].instruction)
                .count();
            for (slot, swap) in Swap::ALL.iter().enumerate() {
                let (losses, built) = self.score(&swap.apply(&batch), index)?;
                scores[slot].push(losses);
                // Every swap keeps the sample's actions: the constant chunk is scored once.
                if *swap == Swap::None {
                    constant_errors.push(constant_chunk_error_by_dim(&built));
                }
            }
        }
        let recorded = &scores[0];
        let rows = Swap::ALL
            .iter()
            .zip(&scores)
            .map(|(&swap, these)| {
                let baseline = (swap != Swap::None).then_some(recorded.as_slice());
                let summary =
                    |pick: fn(&BatchLosses) -> Option<f64>| summarize(these, baseline, pick);
                ProbeRow {
                    swap,
                    act: summary(|b| Some(b.act)).expect("every batch has an action loss"),
                    chunk_error: summary(|b| Some(b.chunk_error)).expect("every batch samples"),
                    geo: summary(|b| b.geo),
                    pred: summary(|b| b.pred),
                }
            })
            .collect();
        let constant_overall: Vec<f64> = constant_errors.iter().map(|d| mean(d)).collect();
        let (constant_mean, constant_stderr) = mean_and_stderr(&constant_overall);
        Ok(ProbeReport {
            batches,
            samples,
            same_instruction_donors,
            constant_chunk_error: LossSummary {
                mean: constant_mean,
                stderr: constant_stderr,
                change: None,
            },
            chunk_error_by_dim: mean_by_dim(recorded.iter().map(|b| b.chunk_by_dim.as_slice())),
            constant_chunk_error_by_dim: mean_by_dim(constant_errors.iter().map(Vec::as_slice)),
            rows,
        })
    }

    /// The losses and sampled chunk error of one batch under one condition, and the batch
    /// they were computed on. The `index`-th batch's sampling noise is the same in every
    /// condition.
    fn score(
        &self,
        samples: &[TrainingSample],
        index: usize,
    ) -> anyhow::Result<(BatchLosses, TrainingBatch)> {
        let batch = self.builder.build(samples, self.device)?;
        let losses = tch::no_grad(|| self.policy.losses(&batch))?;
        tch::manual_seed(SAMPLING_SEED + index as i64);
        let sampled = self.policy.predict_actions(&batch.current)?;
        let chunk_by_dim = chunk_error_by_dim(&sampled, &batch.actions, &batch.action_mask);
        Ok((
            BatchLosses {
                act: losses.act.double_value(&[]),
                geo: losses.geo.map(|t| t.double_value(&[])),
                pred: losses.pred.map(|t| t.double_value(&[])),
                chunk_error: mean(&chunk_by_dim),
                chunk_by_dim,
            },
            batch,
        ))
    }
}

/// Base seed of the probe's sampling noise (batch i draws from `SAMPLING_SEED + i`).
const SAMPLING_SEED: i64 = 0x50_0BE0;

/// Mean squared error of `predicted` against `recorded` chunks `[B, H, A]` over the valid
/// steps of `mask` `[B, H]`, per action dimension: per sample over its valid steps, then over
/// the batch, as the action loss reduces. Their mean is the error over all dimensions.
fn chunk_error_by_dim(predicted: &Tensor, recorded: &Tensor, mask: &Tensor) -> Vec<f64> {
    let squared = (predicted.to_kind(Kind::Float) - recorded.to_kind(Kind::Float)).square();
    let mask = mask.to_kind(Kind::Float).unsqueeze(-1);
    let per_sample = (squared * &mask).sum_dim_intlist(1, false, Kind::Float)
        / mask.sum_dim_intlist(1, false, Kind::Float).clamp_min(1.0);
    Vec::<f64>::try_from(per_sample.mean_dim(0, false, Kind::Double))
        .expect("a [A] tensor converts")
}

/// [`chunk_error_by_dim`] of the constant chunk that repeats the batch's mean valid action.
fn constant_chunk_error_by_dim(batch: &TrainingBatch) -> Vec<f64> {
    let mask = batch.action_mask.to_kind(Kind::Float).unsqueeze(-1);
    let batch_mean = (&batch.actions * &mask).sum_dim_intlist([0, 1].as_slice(), true, Kind::Float)
        / mask.sum(Kind::Float).clamp_min(1.0);
    chunk_error_by_dim(
        &batch_mean.expand_as(&batch.actions),
        &batch.actions,
        &batch.action_mask,
    )
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

/// The element-wise mean of equally long rows.
fn mean_by_dim<'a>(rows: impl Iterator<Item = &'a [f64]>) -> Vec<f64> {
    let rows: Vec<&[f64]> = rows.collect();
    let width = rows.first().map_or(0, |r| r.len());
    (0..width)
        .map(|d| rows.iter().map(|r| r[d]).sum::<f64>() / rows.len() as f64)
        .collect()
}

/// One batch's losses under one condition.
#[derive(Debug, Clone)]
struct BatchLosses {
    act: f64,
    geo: Option<f64>,
    pred: Option<f64>,
    chunk_error: f64,
    chunk_by_dim: Vec<f64>,
}

/// Mean and standard error of one loss over batches, with the paired change against
/// `baseline` when given; None when the model has no such loss.
fn summarize(
    these: &[BatchLosses],
    baseline: Option<&[BatchLosses]>,
    pick: fn(&BatchLosses) -> Option<f64>,
) -> Option<LossSummary> {
    let values: Vec<f64> = these.iter().map(pick).collect::<Option<_>>()?;
    let change = baseline.map(|recorded| {
        let base: Vec<f64> = recorded.iter().filter_map(pick).collect();
        let differences: Vec<f64> = values.iter().zip(&base).map(|(a, b)| a - b).collect();
        mean_and_stderr(&differences)
    });
    let (mean, stderr) = mean_and_stderr(&values);
    Some(LossSummary {
        mean,
        stderr,
        change,
    })
}

/// The mean and its standard error (0 for a single value).
fn mean_and_stderr(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let variance = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (variance / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_out_store_replaces_the_training_store_and_augmentation_is_off() {
        let trained = DataConfig::Store {
            url: "/data/train".into(),
            image_size: 128,
            threads: 3,
            normalization: sgwam_dataset::Normalization::Q01Q99,
            augmentation: sgwam_dataset::AugmentationConfig {
                photometric: true,
                ..Default::default()
            },
            teacher_cache: Some("/data/train/teacher-cache/a".into()),
            teacher_sha256: Some("ab".into()),
        };
        let held_out = HeldOutStore {
            url: "/data/val".into(),
            teacher_cache: None,
        };
        let DataConfig::Store {
            url,
            image_size,
            normalization,
            augmentation,
            teacher_cache,
            teacher_sha256,
            ..
        } = probe_data(trained.clone(), Some(held_out))
        else {
            panic!("a store");
        };
        assert_eq!((url.as_str(), image_size), ("/data/val", 128));
        assert_eq!(normalization, sgwam_dataset::Normalization::Q01Q99);
        assert!(!augmentation.photometric);
        assert_eq!((teacher_cache, teacher_sha256), (None, None));
        let DataConfig::Store {
            url, augmentation, ..
        } = probe_data(trained, None)
        else {
            panic!("a store");
        };
        assert_eq!(url, "/data/train");
        assert!(!augmentation.photometric);
    }

    #[test]
    fn the_chunk_error_averages_each_sample_over_its_valid_steps_per_dimension() {
        // Sample 0: two valid steps with squared errors 1 and 3 (per-step means over the
        // two action dims); its third step is past the episode end and off by 100.
        // Sample 1: one valid step with squared error 4.
        let recorded = Tensor::zeros([2, 3, 2], (Kind::Float, Device::Cpu));
        let predicted = Tensor::from_slice(&[
            1.0f32, 1.0, 1.0, 2.236_068, 100.0, 100.0, //
            2.0, 2.0, 50.0, 50.0, 50.0, 50.0,
        ])
        .view([2, 3, 2]);
        let mask = Tensor::from_slice(&[1i64, 1, 0, 1, 0, 0]).view([2, 3]);
        let by_dim = chunk_error_by_dim(&predicted, &recorded, &mask);
        // Dim 0: sample 0 (1 + 1) / 2 = 1, sample 1 4: 2.5. Dim 1: (1 + 5) / 2 = 3 and 4: 3.5.
        assert_eq!(by_dim.len(), 2);
        assert!((by_dim[0] - 2.5).abs() < 1e-5, "{by_dim:?}");
        assert!((by_dim[1] - 3.5).abs() < 1e-5, "{by_dim:?}");
        // Over both dimensions: (1 + 3) / 2 = 2 for sample 0, 4 for sample 1, mean 3.
        assert!((mean(&by_dim) - 3.0).abs() < 1e-5, "{by_dim:?}");
    }

    #[test]
    fn the_standard_error_is_that_of_the_mean() {
        assert_eq!(mean_and_stderr(&[2.0]), (2.0, 0.0));
        let (mean, stderr) = mean_and_stderr(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(mean, 2.5);
        // Sample variance 5/3, over n = 4.
        assert!((stderr - (5.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-12);
    }
}
