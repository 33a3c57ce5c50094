//! `Qwen3_5Model`: the vision tower and text decoder joined by image-token scatter and 3-D
//! position ids. It returns hidden states; SG-WAM's heads read them (no LM head is built).

use std::path::Path;

use tch::{Device, Tensor, nn};

use super::checkpointing::Recompute;
use super::config::Qwen3_5Config;
use super::decoder::TextModel;
use super::layout::{LayoutSpec, SequenceLayout};
use super::upload::upload;
use super::vision::{GridThw, VisionTower};
use crate::error::ModelError;
use crate::preprocess::Pixels;
use crate::weights::{LoadReport, load_checkpoint};

/// A processed multimodal batch, exactly what the HF processor produces.
#[derive(Debug)]
pub struct MultimodalBatch {
    /// `[B, T]` int64, image placeholders expanded.
    pub input_ids: Tensor,
    /// `[B, T]` int64, 1 for tokens, 0 for padding.
    pub attention_mask: Tensor,
    /// All images, in order of appearance: `[N, C·T_p·p·p]` float patches, or the images'
    /// bytes patchified on the vision tower's device.
    pub pixel_values: Pixels,
    /// One `(t, h, w)` per image.
    pub image_grid_thw: Vec<GridThw>,
    /// The batch's positions and image layout, laid out on the host by whoever built it
    /// (the training loader does); None: the model lays it out itself.
    pub layout: Option<SequenceLayout>,
}

/// The embedded sequence the decoder runs on, before any appended tokens.
#[derive(Debug)]
pub struct EmbeddedSequence {
    /// `[B, T, D]` token embeddings with image features scattered in.
    pub embeds: Tensor,
    /// `[3, B, T]` int64 M-RoPE positions.
    pub position_ids: Tensor,
    /// `[B, T]` int64, or `None` when nothing is padded.
    pub padding_mask: Option<Tensor>,
    /// `[B]` int64: per sequence, the position after its last token.
    pub next_position: Tensor,
}

/// The Qwen3.5 vision-language backbone.
#[derive(Debug)]
pub struct Qwen3_5Model {
    pub config: Qwen3_5Config,
    pub language_model: TextModel,
    pub visual: VisionTower,
}

impl Qwen3_5Model {
    /// Builds the model under `root` with HF names (`model.language_model.*`, `model.visual.*`).
    pub fn new(root: &nn::Path, config: &Qwen3_5Config) -> Self {
        let model = root / "model";
        Self {
            config: config.clone(),
            language_model: TextModel::new(&model / "language_model", config),
            visual: VisionTower::new(&model / "visual", config),
        }
    }

    /// Loads `config.json` and the weights of a Hugging Face checkpoint directory into a new
    /// `VarStore` on `device` (fp32). `mtp.*` and a tied `lm_head.weight` are ignored.
    pub fn from_pretrained(
        dir: &Path,
        device: Device,
    ) -> Result<(nn::VarStore, Self, LoadReport), ModelError> {
        let config = Qwen3_5Config::from_file(&dir.join("config.json"))?;
        let vs = nn::VarStore::new(device);
        let model = Self::new(&vs.root(), &config);
        let report = load_checkpoint(&vs, dir, is_ignored_checkpoint_tensor)?;
        Ok((vs, model, report))
    }

    /// Embeds tokens, runs the vision tower, scatters image features into the placeholder
    /// positions and computes M-RoPE positions.
    pub fn embed(&self, batch: &MultimodalBatch) -> Result<EmbeddedSequence, ModelError> {
        self.embed_with(batch, None)
    }

    /// [`Self::embed`], recomputing the vision tower's blocks in the backward pass when
    /// `recompute` is given.
    pub fn embed_with<'a>(
        &'a self,
        batch: &MultimodalBatch,
        recompute: Option<&mut Recompute<'a>>,
    ) -> Result<EmbeddedSequence, ModelError> {
        let device = self.visual.device();
        let laid_out;
        let layout = match &batch.layout {
            Some(layout) => layout,
            None => {
                laid_out = SequenceLayout::of(batch, LayoutSpec::of(&self.config))?;
                &laid_out
            }
        };
        // Nothing below reads the device back: the ids were laid out on the host.
        let layout = layout.to_device(device);
        let input_ids = upload(&batch.input_ids, device);
        let attention_mask = upload(&batch.attention_mask, device);
        let mut embeds = self.language_model.embed(&input_ids);
        if !batch.image_grid_thw.is_empty() {
            let patches =
                batch
                    .pixel_values
                    .patches(device)
                    .map_err(|message| ModelError::Input {
                        name: "pixel_values".into(),
                        message,
                    })?;
            let image_embeds = self
                .visual
                .forward_with(&patches, &layout.patches, recompute)
                .to_kind(embeds.kind());
            // Image features fill the placeholders in reading order (masked_scatter's
            // order), at slots laid out on the host.
            let (b, t, d) = embeds.size3()?;
            embeds = embeds
                .view([b * t, d])
                .index_copy(0, &layout.image_slots, &image_embeds)
                .view([b, t, d]);
        }
        Ok(EmbeddedSequence {
            embeds,
            position_ids: layout.position_ids,
            padding_mask: layout.padded.then_some(attention_mask),
            next_position: layout.next_position,
        })
    }

    /// The post-norm last hidden state `[B, T, D]`, as transformers' `Qwen3_5Model` returns it.
    pub fn forward(&self, batch: &MultimodalBatch) -> Result<Tensor, ModelError> {
        let sequence = self.embed(batch)?;
        Ok(self.language_model.forward_embeds(
            &sequence.embeds,
            &sequence.position_ids,
            sequence.padding_mask.as_ref(),
        ))
    }
}

/// Checkpoint tensors a backbone deliberately does not use: the multi-token-prediction head
/// and the output head (tied to the embedding in 0.8B; SG-WAM reads hidden states only).
pub fn is_ignored_checkpoint_tensor(name: &str) -> bool {
    name.starts_with("mtp.") || name == "lm_head.weight"
}

#[cfg(test)]
mod tests {
    use tch::Kind;

    use super::*;
    use crate::preprocess::{self, ImageProcessorConfig, PromptSample, QwenTokenizer, RgbImage};

    /// Left-pads every sequence of `batch` by `pad` tokens.
    fn left_pad(batch: &MultimodalBatch, pad: i64, pad_id: i64) -> MultimodalBatch {
        let b = batch.input_ids.size()[0];
        let pads = Tensor::full([b, pad], pad_id, (Kind::Int64, Device::Cpu));
        MultimodalBatch {
            input_ids: Tensor::cat(&[pads, batch.input_ids.shallow_clone()], 1),
            attention_mask: Tensor::cat(
                &[
                    Tensor::zeros([b, pad], (Kind::Int64, Device::Cpu)),
                    batch.attention_mask.shallow_clone(),
                ],
                1,
            ),
            pixel_values: batch.pixel_values.shallow_clone(),
            image_grid_thw: batch.image_grid_thw.clone(),
            layout: None,
        }
    }

    #[test]
    fn padding_on_either_side_leaves_token_states_unchanged() {
        tch::manual_seed(0);
        let config = Qwen3_5Config::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Qwen3_5Model::new(&vs.root(), &config);
        let tokenizer = QwenTokenizer::byte_level();
        let images = [RgbImage::pattern(64, 1), RgbImage::pattern(64, 2)];
        let short = PromptSample {
            images: &images,
            instruction: "stack the cups",
        };
        let long = PromptSample {
            images: &images,
            instruction: "open the drawer and put the bowl inside it",
        };
        let image_config = ImageProcessorConfig {
            min_pixels: 64 * 64,
            ..Default::default()
        };
        let alone = preprocess::build_batch(
            &[short],
            &tokenizer,
            &image_config,
            preprocess::PaddingSide::Right,
        )
        .unwrap();
        let right_padded = preprocess::build_batch(
            &[short, long],
            &tokenizer,
            &image_config,
            preprocess::PaddingSide::Right,
        )
        .unwrap();
        let n = alone.input_ids.size()[1];
        let reference = tch::no_grad(|| model.forward(&alone)).unwrap();
        let right = tch::no_grad(|| model.forward(&right_padded)).unwrap();
        let diff = (right.get(0).narrow(0, 0, n) - reference.get(0))
            .abs()
            .max()
            .double_value(&[]);
        println!("right padding: max |diff| {diff:.3e}");
        assert!(diff < 1e-4, "right padding changed token states by {diff}");
        let left = tch::no_grad(|| model.forward(&left_pad(&alone, 5, tokenizer.pad_id))).unwrap();
        let diff = (left.get(0).narrow(0, 5, n) - reference.get(0))
            .abs()
            .max()
            .double_value(&[]);
        println!("left padding: max |diff| {diff:.3e}");
        assert!(diff < 1e-4, "left padding changed token states by {diff}");
        assert!(
            left.isfinite().all().int64_value(&[]) == 1,
            "padding produced non-finite states"
        );
    }

    #[test]
    fn padding_to_a_multiple_lengthens_the_batch_and_leaves_token_states_unchanged() {
        tch::manual_seed(0);
        let config = Qwen3_5Config::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Qwen3_5Model::new(&vs.root(), &config);
        let build = |multiple| {
            preprocess::two_sample_batch(["stack the cups", "open the drawer"], multiple)
        };
        let (longest, bucketed) = (build(1), build(64));
        let (n, padded) = (longest.input_ids.size()[1], bucketed.input_ids.size()[1]);
        assert_eq!(padded % 64, 0);
        assert!(
            padded >= n && padded < n + 64,
            "{n} tokens padded to {padded}"
        );
        let reference = tch::no_grad(|| model.forward(&longest)).unwrap();
        let states = tch::no_grad(|| model.forward(&bucketed)).unwrap();
        let diff = (states.narrow(1, padded - n, n) - reference)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-4, "padding to 64 changed token states by {diff}");
    }
}
