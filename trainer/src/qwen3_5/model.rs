//! `Qwen3_5Model`: the vision tower and text decoder joined by image-token scatter and 3-D
//! position ids. It returns hidden states; SG-WAM's heads read them (no LM head is built).

use std::path::Path;

use tch::{Device, Kind, Tensor, nn};

use super::checkpointing::Recompute;
use super::config::Qwen3_5Config;
use super::decoder::TextModel;
use super::rope_index::rope_positions;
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
    /// Per sequence, the position after its last token.
    pub next_position: Vec<i64>,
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
        // The ids are read on the host (where the loader leaves them) to lay out positions
        // and image slots, and uploaded without waiting: nothing here reads the device back.
        let ids = to_rows(&batch.input_ids, "input_ids")?;
        let mask = to_rows(&batch.attention_mask, "attention_mask")?;
        let input_ids = upload(&batch.input_ids, device);
        let attention_mask = upload(&batch.attention_mask, device);
        let mut embeds = self.language_model.embed(&input_ids);
        let image_slots: Vec<i64> = ids
            .iter()
            .flatten()
            .enumerate()
            .filter(|(_, id)| **id == self.config.image_token_id)
            .map(|(slot, _)| slot as i64)
            .collect();
        let n_image_tokens = image_slots.len() as i64;
        let merge = self.config.vision_config.spatial_merge_size;
        let expected: i64 = batch
            .image_grid_thw
            .iter()
            .map(|[t, h, w]| t * h * w / (merge * merge))
            .sum();
        if n_image_tokens != expected {
            return Err(ModelError::Input {
                name: "input_ids".into(),
                message: format!(
                    "{n_image_tokens} image tokens, but image_grid_thw describes {expected} merged patches"
                ),
            });
        }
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
                .forward_with(&patches, &batch.image_grid_thw, recompute)
                .to_kind(embeds.kind());
            // Image features fill the placeholders in reading order (masked_scatter's
            // order), at slots known on the host: no count of the mask on the device.
            let (b, t, d) = embeds.size3()?;
            let slots = upload(&Tensor::from_slice(&image_slots), device);
            embeds = embeds
                .view([b * t, d])
                .index_copy(0, &slots, &image_embeds)
                .view([b, t, d]);
        }
        let positions = rope_positions(
            &ids,
            &mask,
            &batch.image_grid_thw,
            self.config.image_token_id,
            merge,
        )
        .map_err(|message| ModelError::Input {
            name: "image_grid_thw".into(),
            message,
        })?;
        let (b, t) = (ids.len() as i64, ids.first().map_or(0, Vec::len) as i64);
        let position_ids = upload(
            &Tensor::stack(
                &positions
                    .axes
                    .iter()
                    .map(|axis| Tensor::from_slice(axis).view([b, t]))
                    .collect::<Vec<_>>(),
                0,
            ),
            device,
        );
        let padded = mask.iter().flatten().any(|&m| m == 0);
        Ok(EmbeddedSequence {
            embeds,
            position_ids,
            padding_mask: padded.then_some(attention_mask),
            next_position: positions.next_position,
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

/// A `[B, T]` tensor's rows on the host (read back, and so waited for, if it is on a GPU).
fn to_rows(tensor: &Tensor, name: &str) -> Result<Vec<Vec<i64>>, ModelError> {
    let size = tensor.size();
    if size.len() != 2 {
        return Err(ModelError::Input {
            name: name.into(),
            message: format!("expected a [B, T] tensor, got shape {size:?}"),
        });
    }
    let flat: Vec<i64> = Vec::<i64>::try_from(
        tensor
            .to_kind(Kind::Int64)
            .to_device(Device::Cpu)
            .flatten(0, -1),
    )?;
    Ok(flat
        .chunks(size[1].max(1) as usize)
        .map(<[i64]>::to_vec)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::{self, ImageProcessorConfig, PromptSample, QwenTokenizer, RgbImage};

    fn view(seed: u8) -> RgbImage {
        let pixels = (0..64 * 64 * 3)
            .map(|i| ((i * 7 + seed as usize * 31) % 251) as u8)
            .collect();
        RgbImage {
            height: 64,
            width: 64,
            pixels,
        }
    }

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
        }
    }

    #[test]
    fn padding_on_either_side_leaves_token_states_unchanged() {
        tch::manual_seed(0);
        let config = Qwen3_5Config::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Qwen3_5Model::new(&vs.root(), &config);
        let tokenizer = QwenTokenizer::byte_level();
        let images = [view(1), view(2)];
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
}
