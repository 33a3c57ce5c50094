//! Turning images and an instruction into a [`MultimodalBatch`] exactly as transformers'
//! Qwen3.5 processor does: images first (main view, then wrist view), each wrapped in
//! `<|vision_start|> … <|vision_end|>`, then the instruction, no chat template.

pub mod byte_tokenizer;
pub mod image;
pub mod tokenizer;

use tch::{Kind, Tensor};

pub use image::{
    ImageProcessorConfig, RgbImage, preprocess_image, preprocess_images, smart_resize,
};
pub use tokenizer::QwenTokenizer;

use crate::error::ModelError;
use crate::qwen3_5::{GridThw, MultimodalBatch};

/// One sample: its images in order and its instruction.
#[derive(Clone, Copy)]
pub struct PromptSample<'a> {
    pub images: &'a [RgbImage],
    pub instruction: &'a str,
}

/// Builds the processor's text for `n_images` images and an instruction, with one
/// `<|image_pad|>` per image (expanded later to the image's token count).
pub fn prompt_text(n_images: usize, instruction: &str) -> String {
    let mut text = "<|vision_start|><|image_pad|><|vision_end|>".repeat(n_images);
    text.push_str(instruction);
    text
}

/// Where padding goes in a batch of sequences of different lengths.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaddingSide {
    /// transformers' default for Qwen tokenizers (used by the parity tests).
    Right,
    /// SG-WAM's layout: padding first keeps Gated DeltaNet's state exactly zero through it,
    /// and puts the appended dynamics tokens at the same indices in every row.
    Left,
}

/// Preprocesses a batch of samples into model inputs, padded with the pad token.
pub fn build_batch(
    samples: &[PromptSample],
    tokenizer: &QwenTokenizer,
    image_config: &ImageProcessorConfig,
    padding: PaddingSide,
) -> Result<MultimodalBatch, ModelError> {
    let merge_area = image_config.merge_size * image_config.merge_size;
    let images: Vec<&RgbImage> = samples.iter().flat_map(|s| s.images.iter()).collect();
    let processed = preprocess_images(&images, image_config).map_err(|(image, message)| {
        // Name the sample the image belongs to.
        let mut seen = 0;
        let index = samples
            .iter()
            .position(|s| {
                seen += s.images.len();
                image < seen
            })
            .unwrap_or(0);
        ModelError::Input {
            name: format!("sample {index} image"),
            message,
        }
    })?;
    let mut processed = processed.into_iter();
    let mut patches = Vec::with_capacity(images.len());
    let mut grids: Vec<GridThw> = Vec::with_capacity(images.len());
    let mut sequences = Vec::with_capacity(samples.len());
    for sample in samples {
        let mut text = String::new();
        for _ in sample.images {
            let (image_patches, grid) = processed.next().expect("one result an image");
            let tokens = grid.iter().product::<i64>() / merge_area;
            text.push_str("<|vision_start|>");
            text.push_str(&"<|image_pad|>".repeat(tokens as usize));
            text.push_str("<|vision_end|>");
            patches.push(image_patches);
            grids.push(grid);
        }
        text.push_str(sample.instruction);
        sequences.push(tokenizer.encode(&text)?);
    }
    let longest = sequences.iter().map(Vec::len).max().unwrap_or(0);
    let mut ids = Vec::with_capacity(samples.len() * longest);
    let mut mask = Vec::with_capacity(samples.len() * longest);
    for sequence in &sequences {
        let pad = longest - sequence.len();
        if padding == PaddingSide::Left {
            ids.extend(std::iter::repeat_n(tokenizer.pad_id, pad));
            mask.extend(std::iter::repeat_n(0i64, pad));
        }
        ids.extend_from_slice(sequence);
        mask.extend(std::iter::repeat_n(1i64, sequence.len()));
        if padding == PaddingSide::Right {
            ids.extend(std::iter::repeat_n(tokenizer.pad_id, pad));
            mask.extend(std::iter::repeat_n(0i64, pad));
        }
    }
    let shape = [samples.len() as i64, longest as i64];
    let pixel_values = if patches.is_empty() {
        let patch_dim = 3
            * image_config.temporal_patch_size
            * image_config.patch_size
            * image_config.patch_size;
        Tensor::zeros([0, patch_dim], (Kind::Float, tch::Device::Cpu))
    } else {
        Tensor::cat(&patches, 0)
    };
    Ok(MultimodalBatch {
        input_ids: Tensor::from_slice(&ids).view(shape),
        attention_mask: Tensor::from_slice(&mask).view(shape),
        pixel_values,
        image_grid_thw: grids,
    })
}
