//! Turning images and an instruction into a [`MultimodalBatch`] exactly as transformers'
//! Qwen3.5 processor does: images first (main view, then wrist view), each wrapped in
//! `<|vision_start|> … <|vision_end|>`, then the instruction, no chat template.

pub mod bpe;
pub mod byte_tokenizer;
pub mod image;
pub mod tokenizer;

use tch::{Kind, Tensor};

pub use image::{
    ImageProcessorConfig, Pixels, RgbImage, preprocess_image, preprocess_images, smart_resize,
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

/// Where a batch's images become patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelStage {
    /// On the host while the batch is built, as the HF processor does.
    Host,
    /// On the device that reads the batch: it carries the images' bytes
    /// ([`Pixels::Images`]). A batch that mixes image sizes is patchified on the host.
    Device,
}

impl PixelStage {
    /// [`PixelStage::Device`] on a GPU when `on_device` allows it, else the host.
    pub fn for_device(device: tch::Device, on_device: bool) -> Self {
        if on_device && device.is_cuda() {
            Self::Device
        } else {
            Self::Host
        }
    }
}

/// Preprocesses a batch of samples into model inputs, padded with the pad token.
pub fn build_batch(
    samples: &[PromptSample],
    tokenizer: &QwenTokenizer,
    image_config: &ImageProcessorConfig,
    padding: PaddingSide,
) -> Result<MultimodalBatch, ModelError> {
    build_batch_with(samples, tokenizer, image_config, padding, PixelStage::Host)
}

/// [`build_batch`] with the images patchified at `stage`.
pub fn build_batch_with(
    samples: &[PromptSample],
    tokenizer: &QwenTokenizer,
    image_config: &ImageProcessorConfig,
    padding: PaddingSide,
    stage: PixelStage,
) -> Result<MultimodalBatch, ModelError> {
    build_batch_padded(samples, tokenizer, image_config, padding, stage, 1)
}

/// [`build_batch_with`], padding every sequence to the longest's length rounded up to a
/// multiple of `pad_to_multiple` tokens (1: the longest's own length).
pub fn build_batch_padded(
    samples: &[PromptSample],
    tokenizer: &QwenTokenizer,
    image_config: &ImageProcessorConfig,
    padding: PaddingSide,
    stage: PixelStage,
    pad_to_multiple: usize,
) -> Result<MultimodalBatch, ModelError> {
    let merge_area = image_config.merge_size * image_config.merge_size;
    let images: Vec<&RgbImage> = samples.iter().flat_map(|s| s.images.iter()).collect();
    // Name the sample an image belongs to.
    let image_error = |image: usize, message: String| {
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
    };
    let one_size = images
        .windows(2)
        .all(|pair| (pair[0].height, pair[0].width) == (pair[1].height, pair[1].width));
    if stage == PixelStage::Device && one_size && !images.is_empty() {
        let (height, width) =
            image::processed_size(images[0].height, images[0].width, image_config)
                .map_err(|message| image_error(0, message))?;
        let grid = [
            1,
            height / image_config.patch_size,
            width / image_config.patch_size,
        ];
        let pixels = Pixels::Images {
            images: image::stack_images(&images),
            config: image_config.clone(),
        };
        return assemble(
            samples,
            tokenizer,
            padding,
            pad_to_multiple,
            pixels,
            vec![grid; images.len()],
            merge_area,
        );
    }
    let processed = preprocess_images(&images, image_config)
        .map_err(|(image, message)| image_error(image, message))?;
    let (patches, grids): (Vec<Tensor>, Vec<GridThw>) = processed.into_iter().unzip();
    let pixel_values = if patches.is_empty() {
        let patch_dim = 3
            * image_config.temporal_patch_size
            * image_config.patch_size
            * image_config.patch_size;
        Tensor::zeros([0, patch_dim], (Kind::Float, tch::Device::Cpu))
    } else {
        Tensor::cat(&patches, 0)
    };
    assemble(
        samples,
        tokenizer,
        padding,
        pad_to_multiple,
        Pixels::Patches(pixel_values),
        grids,
        merge_area,
    )
}

/// The token sequences of `samples` around their images (`grids`, in order), padded.
fn assemble(
    samples: &[PromptSample],
    tokenizer: &QwenTokenizer,
    padding: PaddingSide,
    pad_to_multiple: usize,
    pixel_values: Pixels,
    grids: Vec<GridThw>,
    merge_area: i64,
) -> Result<MultimodalBatch, ModelError> {
    let mut image_grids = grids.iter();
    let mut sequences = Vec::with_capacity(samples.len());
    for sample in samples {
        let mut text = String::new();
        for _ in sample.images {
            let grid = image_grids.next().expect("one grid an image");
            let tokens = grid.iter().product::<i64>() / merge_area;
            text.push_str("<|vision_start|>");
            text.push_str(&"<|image_pad|>".repeat(tokens as usize));
            text.push_str("<|vision_end|>");
        }
        text.push_str(sample.instruction);
        sequences.push(tokenizer.encode(&text)?);
    }
    let multiple = pad_to_multiple.max(1);
    let longest = sequences
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(0)
        .div_ceil(multiple)
        * multiple;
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
    Ok(MultimodalBatch {
        input_ids: Tensor::from_slice(&ids).view(shape),
        attention_mask: Tensor::from_slice(&mask).view(shape),
        pixel_values,
        image_grid_thw: grids,
        layout: None,
    })
}

/// Two samples with the given instructions, each with the same two 64 x 64 test views,
/// left-padded to a multiple of `pad_to_multiple` tokens (the byte tokenizer).
#[cfg(test)]
pub(crate) fn two_sample_batch(instructions: [&str; 2], pad_to_multiple: usize) -> MultimodalBatch {
    let images = [RgbImage::pattern(64, 1), RgbImage::pattern(64, 2)];
    let prompts = instructions.map(|instruction| PromptSample {
        images: &images,
        instruction,
    });
    let image_config = ImageProcessorConfig {
        min_pixels: 64 * 64,
        ..Default::default()
    };
    build_batch_padded(
        &prompts,
        &QwenTokenizer::byte_level(),
        &image_config,
        PaddingSide::Left,
        PixelStage::Host,
        pad_to_multiple,
    )
    .expect("the test batch builds")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Views of one size sent as bytes: the same tokens and grids as the host path, and the
    /// same patches once patchified (here on the CPU).
    #[test]
    fn device_stage_batches_match_host_batches() {
        let image = |seed: u8| RgbImage {
            height: 48,
            width: 48,
            pixels: (0..48 * 48 * 3)
                .map(|i| (i as u8).wrapping_mul(13).wrapping_add(seed))
                .collect(),
        };
        let first = [image(1), image(2)];
        let second = [image(3), image(4)];
        let samples = [
            PromptSample {
                images: &first,
                instruction: "put the cube in the bowl",
            },
            PromptSample {
                images: &second,
                instruction: "stack",
            },
        ];
        let config = ImageProcessorConfig {
            min_pixels: 64 * 64,
            ..Default::default()
        };
        let tokenizer = QwenTokenizer::byte_level();
        let build = |stage| {
            build_batch_with(&samples, &tokenizer, &config, PaddingSide::Left, stage).unwrap()
        };
        let (host, device) = (build(PixelStage::Host), build(PixelStage::Device));
        assert!(matches!(host.pixel_values, Pixels::Patches(_)));
        let Pixels::Images { images, .. } = &device.pixel_values else {
            panic!("one-size views are deferred");
        };
        assert_eq!(images.size(), vec![4, 3, 48, 48]);
        assert_eq!(images.kind(), Kind::Uint8);
        assert!(host.input_ids.equal(&device.input_ids));
        assert!(host.attention_mask.equal(&device.attention_mask));
        assert_eq!(host.image_grid_thw, device.image_grid_thw);
        assert_eq!(host.image_grid_thw[0], [1, 4, 4]);
        let patches =
            |batch: &MultimodalBatch| batch.pixel_values.patches(tch::Device::Cpu).unwrap();
        assert_eq!(
            f64::try_from((patches(&host) - patches(&device)).abs().max()).unwrap(),
            0.0
        );
    }
}
