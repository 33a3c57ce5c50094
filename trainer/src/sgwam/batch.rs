//! Assembling a [`TrainingBatch`] from decoded samples: both views and the future views
//! through the Qwen processor path (left-padded), actions as tensors, and the main-view token
//! indices the geometry branch reads.

use tch::{Device, Kind, Tensor};

use super::policy::TrainingBatch;
use crate::error::ModelError;
use crate::preprocess::{
    self, ImageProcessorConfig, PaddingSide, PixelStage, PromptSample, QwenTokenizer, RgbImage,
};
use crate::qwen3_5::MultimodalBatch;
use crate::qwen3_5::layout::{LayoutSpec, SequenceLayout};
use crate::qwen3_5::upload::{pinned, upload};

/// One decoded training sample (what the data loader hands the trainer).
#[derive(Debug, Clone)]
pub struct TrainingSample {
    pub main_image: RgbImage,
    pub wrist_image: RgbImage,
    pub future_main_image: RgbImage,
    pub future_wrist_image: RgbImage,
    pub instruction: String,
    /// a_t..a_{t+H−1}, normalised; entries past the episode end are zeros.
    pub actions: Vec<Vec<f32>>,
    /// False for chunk steps past the episode end.
    pub action_mask: Vec<bool>,
    /// a_t..a_{t+Δ−1}, zeros past the episode end.
    pub intervening_actions: Vec<Vec<f32>>,
    /// `[N_v^m × D_g]` row-major teacher features of the main view, if a teacher is used.
    pub teacher_features: Option<Vec<f32>>,
    /// The store's state at t (normalised when a policy reads it; empty for the generated
    /// source). SG-WAM does not read it; the state baseline does.
    pub state: Vec<f32>,
    /// Seed of this sample's flow-matching draws: a function of the run and the sample's place
    /// in the data stream, never of the rank, so data parallelism does not change the noise.
    pub noise_seed: u64,
}

/// Turns samples into batches for one model.
pub struct BatchBuilder {
    pub tokenizer: QwenTokenizer,
    pub image_config: ImageProcessorConfig,
    pub image_token_id: i64,
    /// What the batch's positions and image layout depend on: laid out here, off the
    /// training thread, so the forward pass reads nothing back from the device.
    pub layout: LayoutSpec,
    pub teacher_dim: i64,
    /// Where the views become patches: on the host, or on the training device.
    pub pixel_stage: PixelStage,
    /// Sequences are left-padded to a multiple of this many tokens (`train.pad_tokens_to_multiple`).
    pub pad_tokens_to_multiple: usize,
}

impl BatchBuilder {
    pub fn build(
        &self,
        samples: &[TrainingSample],
        device: Device,
    ) -> Result<TrainingBatch, ModelError> {
        if samples.is_empty() {
            return Err(ModelError::Input {
                name: "batch".into(),
                message: "no samples".into(),
            });
        }
        let current_views: Vec<[RgbImage; 2]> = samples
            .iter()
            .map(|s| [s.main_image.clone(), s.wrist_image.clone()])
            .collect();
        let future_views: Vec<[RgbImage; 2]> = samples
            .iter()
            .map(|s| [s.future_main_image.clone(), s.future_wrist_image.clone()])
            .collect();
        let current = self.laid_out(self.multimodal(&current_views, samples)?)?;
        let future = self.laid_out(self.multimodal(&future_views, samples)?)?;
        if current.input_ids.size() != future.input_ids.size() {
            return Err(ModelError::Input {
                name: "future images".into(),
                message: "future views must have the size of the current views".into(),
            });
        }
        let main_tokens = (current.image_grid_thw[0].iter().product::<i64>()
            / (self.image_config.merge_size * self.image_config.merge_size))
            as usize;
        let main_view_tokens =
            main_view_token_indices(&current.input_ids, self.image_token_id, main_tokens)?;
        let teacher_features = self.teacher_features(samples, main_tokens as i64)?;
        let batch = TrainingBatch {
            current,
            future,
            main_view_tokens,
            actions: action_tensor(samples.iter().map(|s| &s.actions), "actions")?,
            action_mask: mask_tensor(samples)?,
            intervening_actions: action_tensor(
                samples.iter().map(|s| &s.intervening_actions),
                "intervening_actions",
            )?,
            teacher_features,
            noise_seeds: samples.iter().map(|s| (s.noise_seed >> 1) as i64).collect(),
            flow_draws: None,
        };
        Ok(batch.to_device(device))
    }

    fn laid_out(&self, batch: MultimodalBatch) -> Result<MultimodalBatch, ModelError> {
        let layout = SequenceLayout::of(&batch, self.layout)?;
        Ok(MultimodalBatch {
            layout: Some(layout),
            ..batch
        })
    }

    fn multimodal(
        &self,
        views: &[[RgbImage; 2]],
        samples: &[TrainingSample],
    ) -> Result<MultimodalBatch, ModelError> {
        let prompts: Vec<PromptSample> = views
            .iter()
            .zip(samples)
            .map(|(images, sample)| PromptSample {
                images,
                instruction: &sample.instruction,
            })
            .collect();
        preprocess::build_batch_padded(
            &prompts,
            &self.tokenizer,
            &self.image_config,
            PaddingSide::Left,
            self.pixel_stage,
            self.pad_tokens_to_multiple,
        )
    }

    fn teacher_features(
        &self,
        samples: &[TrainingSample],
        tokens: i64,
    ) -> Result<Option<Tensor>, ModelError> {
        let present = samples
            .iter()
            .filter(|s| s.teacher_features.is_some())
            .count();
        if present == 0 {
            return Ok(None);
        }
        let mut flat = Vec::with_capacity(samples.len() * (tokens * self.teacher_dim) as usize);
        for (index, sample) in samples.iter().enumerate() {
            let features = sample
                .teacher_features
                .as_ref()
                .ok_or_else(|| ModelError::Input {
                    name: format!("sample {index} teacher_features"),
                    message: "missing while other samples of the batch have them".into(),
                })?;
            if features.len() as i64 != tokens * self.teacher_dim {
                return Err(ModelError::Input {
                    name: format!("sample {index} teacher_features"),
                    message: format!(
                        "has {} values, expected {tokens} tokens x {} dims",
                        features.len(),
                        self.teacher_dim
                    ),
                });
            }
            flat.extend_from_slice(features);
        }
        Ok(Some(Tensor::from_slice(&flat).view([
            samples.len() as i64,
            tokens,
            self.teacher_dim,
        ])))
    }
}

/// The first `count` image-token positions of every row: the main view, which comes first.
fn main_view_token_indices(
    input_ids: &Tensor,
    image_token_id: i64,
    count: usize,
) -> Result<Tensor, ModelError> {
    let (b, t) = input_ids.size2()?;
    let ids = Vec::<i64>::try_from(input_ids.flatten(0, -1))?;
    let mut indices = Vec::with_capacity(b as usize * count);
    for (row, chunk) in ids.chunks(t as usize).enumerate() {
        let found: Vec<i64> = (0..t)
            .filter(|&i| chunk[i as usize] == image_token_id)
            .take(count)
            .collect();
        if found.len() != count {
            return Err(ModelError::Input {
                name: format!("sample {row} input_ids"),
                message: format!(
                    "has {} image tokens, the main view needs {count}",
                    found.len()
                ),
            });
        }
        indices.extend(found);
    }
    Ok(Tensor::from_slice(&indices).view([b, count as i64]))
}

fn action_tensor<'a>(
    rows: impl Iterator<Item = &'a Vec<Vec<f32>>>,
    name: &str,
) -> Result<Tensor, ModelError> {
    let rows: Vec<&Vec<Vec<f32>>> = rows.collect();
    let steps = rows[0].len();
    let dim = rows[0].first().map_or(0, Vec::len);
    let mut flat: Vec<f32> = Vec::with_capacity(rows.len() * steps * dim);
    for (index, row) in rows.iter().enumerate() {
        if row.len() != steps || row.iter().any(|a| a.len() != dim) {
            return Err(ModelError::Input {
                name: format!("sample {index} {name}"),
                message: format!("expected {steps} steps of {dim} values"),
            });
        }
        if row.iter().flatten().any(|v| !v.is_finite()) {
            return Err(ModelError::Input {
                name: format!("sample {index} {name}"),
                message: "contains a non-finite value".into(),
            });
        }
        flat.extend(row.iter().flatten());
    }
    Ok(Tensor::from_slice(&flat).view([rows.len() as i64, steps as i64, dim as i64]))
}

fn mask_tensor(samples: &[TrainingSample]) -> Result<Tensor, ModelError> {
    let steps = samples[0].action_mask.len();
    let mut flat = Vec::with_capacity(samples.len() * steps);
    for (index, sample) in samples.iter().enumerate() {
        if sample.action_mask.len() != steps || sample.actions.len() != steps {
            return Err(ModelError::Input {
                name: format!("sample {index} action_mask"),
                message: format!("expected {steps} entries, one per chunk step"),
            });
        }
        flat.extend(sample.action_mask.iter().map(|&m| m as i64 as f32));
    }
    Ok(Tensor::from_slice(&flat)
        .view([samples.len() as i64, steps as i64])
        .to_kind(Kind::Float))
}

impl TrainingBatch {
    /// Every tensor on `device` but the token ids and masks, which stay on the host: the
    /// model lays out positions from them there and uploads them itself without waiting.
    /// From pinned host memory the copies are asynchronous on the current stream, which
    /// orders them before the kernels that read them.
    pub fn to_device(self, device: Device) -> Self {
        self.map(|t| upload(&t, device), |t| t)
    }

    /// Every tensor in page-locked host memory, so copies to `device` (a GPU) can overlap.
    pub fn pinned(self, device: Device) -> Self {
        let pin = |t: Tensor| pinned(t, device);
        self.map(pin, pin)
    }

    /// A copy of every tensor on `device`, token ids and masks included: the buffers a
    /// captured step reads, which later batches of the same shape are copied into.
    pub fn static_copy(&self, device: Device) -> Self {
        let copy = |t: Tensor| t.to_device(device).copy();
        self.shallow_clone().map(copy, copy)
    }

    /// The batch sharing its tensors.
    pub fn shallow_clone(&self) -> Self {
        let multimodal = |b: &MultimodalBatch| MultimodalBatch {
            input_ids: b.input_ids.shallow_clone(),
            attention_mask: b.attention_mask.shallow_clone(),
            pixel_values: b.pixel_values.shallow_clone(),
            image_grid_thw: b.image_grid_thw.clone(),
            layout: b.layout.as_ref().map(|l| l.map(Tensor::shallow_clone)),
        };
        Self {
            current: multimodal(&self.current),
            future: multimodal(&self.future),
            main_view_tokens: self.main_view_tokens.shallow_clone(),
            actions: self.actions.shallow_clone(),
            action_mask: self.action_mask.shallow_clone(),
            intervening_actions: self.intervening_actions.shallow_clone(),
            teacher_features: self.teacher_features.as_ref().map(Tensor::shallow_clone),
            noise_seeds: self.noise_seeds.clone(),
            flow_draws: self
                .flow_draws
                .as_ref()
                .map(|d| d.map(Tensor::shallow_clone)),
        }
    }

    /// Every tensor of the batch, in a fixed order.
    pub fn tensors(&self) -> Vec<&Tensor> {
        let mut out = Vec::new();
        for b in [&self.current, &self.future] {
            out.extend([&b.input_ids, &b.attention_mask, b.pixel_values.tensor()]);
            if let Some(l) = &b.layout {
                out.extend([&l.position_ids, &l.next_position, &l.image_slots]);
                let p = &l.patches;
                out.extend([&p.rows, &p.cols, &p.taps, &p.tap_weights]);
            }
        }
        out.extend([
            &self.main_view_tokens,
            &self.actions,
            &self.action_mask,
            &self.intervening_actions,
        ]);
        out.extend(&self.teacher_features);
        if let Some(draws) = &self.flow_draws {
            out.extend([&draws.tau, &draws.noise]);
        }
        out
    }

    /// What fixes the kernels a step of this batch runs: every tensor's shape and dtype and
    /// the host-side layout (grids, padding, attention segments, pixel settings). Batches
    /// with the same key can share one captured step.
    pub fn shape_key(&self) -> String {
        let tensors: Vec<(Vec<i64>, Kind)> = self
            .tensors()
            .iter()
            .map(|t| (t.size(), t.kind()))
            .collect();
        let host = |b: &MultimodalBatch| {
            let layout = b
                .layout
                .as_ref()
                .map(|l| (l.padded, l.patches.segments.clone()));
            (b.image_grid_thw.clone(), layout, b.pixel_values.settings())
        };
        format!(
            "{tensors:?} {:?} {:?} {}",
            host(&self.current),
            host(&self.future),
            self.noise_seeds.len()
        )
    }

    /// `f` over the batch's tensors, `tokens` over its token ids and masks.
    fn map(self, f: impl Fn(Tensor) -> Tensor, tokens: impl Fn(Tensor) -> Tensor) -> Self {
        let multimodal = |b: MultimodalBatch| MultimodalBatch {
            input_ids: tokens(b.input_ids),
            attention_mask: tokens(b.attention_mask),
            pixel_values: b.pixel_values.map(&f),
            image_grid_thw: b.image_grid_thw,
            layout: b.layout.map(|layout| layout.map(|t| f(t.shallow_clone()))),
        };
        Self {
            current: multimodal(self.current),
            future: multimodal(self.future),
            main_view_tokens: f(self.main_view_tokens),
            actions: f(self.actions),
            action_mask: f(self.action_mask),
            intervening_actions: f(self.intervening_actions),
            teacher_features: self.teacher_features.map(&f),
            noise_seeds: self.noise_seeds,
            flow_draws: self
                .flow_draws
                .map(|draws| draws.map(|t| f(t.shallow_clone()))),
        }
    }
}
