//! What a batch's token ids and image grids decide, laid out on the host before the batch
//! travels: the decoder's M-RoPE positions, the slots the image features fill, and the
//! vision tower's patch layout.
//!
//! All of it follows from ids and grids the host already holds. Laid out with the batch
//! (the loader does it off the training thread) and moved with it, the forward pass reads
//! nothing back from the device and uploads nothing: no host sync, which also makes the
//! pass capturable as a CUDA graph.

use tch::{Device, Tensor};

use super::config::Qwen3_5Config;
use super::model::MultimodalBatch;
use super::rope_index::rope_positions;
use super::upload::upload;
use super::vision::PatchLayout;
use crate::error::ModelError;

/// The model constants a layout depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayoutSpec {
    pub image_token_id: i64,
    pub spatial_merge_size: i64,
    /// Side of the vision tower's square learned position grid.
    pub position_grid_side: i64,
}

impl LayoutSpec {
    pub fn of(config: &Qwen3_5Config) -> Self {
        let vision = &config.vision_config;
        Self {
            image_token_id: config.image_token_id,
            spatial_merge_size: vision.spatial_merge_size,
            position_grid_side: (vision.num_position_embeddings as f64).sqrt() as i64,
        }
    }
}

/// The layout of one [`MultimodalBatch`].
#[derive(Debug)]
pub struct SequenceLayout {
    /// `[3, B, T]` int64 M-RoPE positions (padding gets 0).
    pub position_ids: Tensor,
    /// `[B]` int64: each sequence's next free position, where appended tokens continue.
    pub next_position: Tensor,
    /// `[n]` int64 flat slots `b · T + i` of the image placeholders, in reading order.
    pub image_slots: Tensor,
    /// Whether any token is padding.
    pub padded: bool,
    pub patches: PatchLayout,
}

impl SequenceLayout {
    /// Lays out `batch` on the host (its ids are read back first if they are on a GPU).
    /// Fails, naming the field, when the ids and the grids disagree.
    pub fn of(batch: &MultimodalBatch, spec: LayoutSpec) -> Result<Self, ModelError> {
        let ids = to_rows(&batch.input_ids, "input_ids")?;
        let mask = to_rows(&batch.attention_mask, "attention_mask")?;
        let image_slots: Vec<i64> = ids
            .iter()
            .flatten()
            .enumerate()
            .filter(|(_, id)| **id == spec.image_token_id)
            .map(|(slot, _)| slot as i64)
            .collect();
        let merge = spec.spatial_merge_size;
        let expected: i64 = batch
            .image_grid_thw
            .iter()
            .map(|[t, h, w]| t * h * w / (merge * merge))
            .sum();
        if image_slots.len() as i64 != expected {
            return Err(ModelError::Input {
                name: "input_ids".into(),
                message: format!(
                    "{} image tokens, but image_grid_thw describes {expected} merged patches",
                    image_slots.len()
                ),
            });
        }
        let positions = rope_positions(
            &ids,
            &mask,
            &batch.image_grid_thw,
            spec.image_token_id,
            merge,
        )
        .map_err(|message| ModelError::Input {
            name: "image_grid_thw".into(),
            message,
        })?;
        let (b, t) = (ids.len() as i64, ids.first().map_or(0, Vec::len) as i64);
        let position_ids = Tensor::stack(
            &positions
                .axes
                .iter()
                .map(|axis| Tensor::from_slice(axis).view([b, t]))
                .collect::<Vec<_>>(),
            0,
        );
        Ok(Self {
            position_ids,
            next_position: Tensor::from_slice(&positions.next_position),
            image_slots: Tensor::from_slice(&image_slots),
            padded: mask.iter().flatten().any(|&m| m == 0),
            patches: PatchLayout::of(&batch.image_grid_thw, merge, spec.position_grid_side),
        })
    }

    /// The layout on `device`, uploaded without waiting (a shallow copy where it already is).
    pub fn to_device(&self, device: Device) -> Self {
        self.map(|t| upload(t, device))
    }

    /// Each tensor through `f` (pinning, moving).
    pub fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> Self {
        Self {
            position_ids: f(&self.position_ids),
            next_position: f(&self.next_position),
            image_slots: f(&self.image_slots),
            padded: self.padded,
            patches: self.patches.map(&f),
        }
    }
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
            .to_kind(tch::Kind::Int64)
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
    use tch::{Kind, nn};

    use super::*;
    use crate::preprocess;
    use crate::qwen3_5::Qwen3_5Model;

    /// Two samples of different lengths (so one is padded), two views each.
    fn batch() -> MultimodalBatch {
        preprocess::two_sample_batch(
            [
                "stack the cups",
                "open the drawer and put the bowl inside it",
            ],
            1,
        )
    }

    #[test]
    fn a_batch_laid_out_beforehand_embeds_as_one_the_model_lays_out() {
        tch::manual_seed(0);
        let config = Qwen3_5Config::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let model = Qwen3_5Model::new(&vs.root(), &config);
        let plain = batch();
        let layout = SequenceLayout::of(&plain, LayoutSpec::of(&config)).unwrap();
        assert!(layout.padded);
        let ids = Vec::<i64>::try_from(plain.input_ids.flatten(0, -1)).unwrap();
        let slots = Vec::<i64>::try_from(&layout.image_slots).unwrap();
        let placeholders: Vec<i64> = (0..ids.len() as i64)
            .filter(|&i| ids[i as usize] == config.image_token_id)
            .collect();
        assert_eq!(slots, placeholders);
        let laid_out = MultimodalBatch {
            layout: Some(layout),
            ..batch()
        };
        let a = tch::no_grad(|| model.forward(&plain)).unwrap();
        let b = tch::no_grad(|| model.forward(&laid_out)).unwrap();
        assert!(a.equal(&b));
        assert!(a.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    #[test]
    fn image_tokens_the_grids_do_not_describe_are_refused_by_name() {
        let config = Qwen3_5Config::tiny();
        let mut broken = batch();
        let ids = broken.input_ids.copy();
        let first = ids
            .eq(config.image_token_id)
            .flatten(0, -1)
            .nonzero()
            .int64_value(&[0, 0]);
        let _ = ids.view([-1]).get(first).fill_(65);
        broken.input_ids = ids;
        let error = SequenceLayout::of(&broken, LayoutSpec::of(&config))
            .unwrap_err()
            .to_string();
        assert!(error.contains("input_ids"), "{error}");
        assert!(error.contains("image tokens"), "{error}");
    }
}
