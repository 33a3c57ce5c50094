//! Qwen2-VL/Qwen3.5 image preprocessing: smart resize to a multiple of `patch · merge`,
//! bicubic antialiased resampling, normalisation and patchification in merge-window order.
//! It reproduces transformers' `Qwen2VLImageProcessor` (torchvision backend) on CPU.

use std::path::Path;

use tch::{Device, Kind, Tensor};

use crate::error::ModelError;
use crate::qwen3_5::GridThw;

/// The processor settings of Qwen3.5's `preprocessor_config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessorConfig {
    pub patch_size: i64,
    pub temporal_patch_size: i64,
    pub merge_size: i64,
    pub min_pixels: i64,
    pub max_pixels: i64,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
}

impl Default for ImageProcessorConfig {
    fn default() -> Self {
        Self {
            patch_size: 16,
            temporal_patch_size: 2,
            merge_size: 2,
            min_pixels: 65_536,
            max_pixels: 16_777_216,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
        }
    }
}

/// An RGB image, `height × width × 3` bytes, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub height: i64,
    pub width: i64,
    pub pixels: Vec<u8>,
}

impl RgbImage {
    /// Decodes a PNG or JPEG file, converting to RGB.
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let decoded = image::ImageReader::open(path)
            .map_err(|err| ModelError::Image {
                path: path.to_path_buf(),
                message: err.to_string(),
            })?
            .with_guessed_format()
            .map_err(|err| ModelError::Image {
                path: path.to_path_buf(),
                message: err.to_string(),
            })?
            .decode()
            .map_err(|err| ModelError::Image {
                path: path.to_path_buf(),
                message: format!("cannot decode: {err}"),
            })?
            .to_rgb8();
        Ok(Self {
            height: decoded.height() as i64,
            width: decoded.width() as i64,
            pixels: decoded.into_raw(),
        })
    }

    /// `[1, 3, H, W]` uint8.
    fn to_tensor(&self) -> Tensor {
        Tensor::from_slice(&self.pixels)
            .view([self.height, self.width, 3])
            .permute([2, 0, 1])
            .unsqueeze(0)
            .contiguous()
    }
}

/// The size a `height × width` image is resized to: both sides multiples of `factor`, the
/// area within `[min_pixels, max_pixels]`, the aspect ratio kept as closely as possible.
pub fn smart_resize(
    height: i64,
    width: i64,
    factor: i64,
    min_pixels: i64,
    max_pixels: i64,
) -> Result<(i64, i64), String> {
    let (h, w) = (height as f64, width as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(format!("aspect ratio {height}x{width} exceeds 200"));
    }
    let f = factor as f64;
    // Python's round() rounds half to even.
    let round_even = |x: f64| {
        let r = x.round();
        if (x - x.trunc()).abs() == 0.5 {
            2.0 * (x / 2.0).round()
        } else {
            r
        }
    };
    let mut h_bar = round_even(h / f) * f;
    let mut w_bar = round_even(w / f) * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as i64, w_bar as i64))
}

/// Resizes, normalises and patchifies one still image. Returns `[h·w, C·T_p·p·p]` float
/// patches in merge-window order and the image's grid `(1, h, w)` in patches.
pub fn preprocess_image(
    image: &RgbImage,
    config: &ImageProcessorConfig,
) -> Result<(Tensor, GridThw), String> {
    let (mut patches, grid) = preprocess_same_size(&[image], config)?;
    Ok((patches.remove(0), grid))
}

/// [`preprocess_image`] of every image, in order. Images of one size go through resize,
/// normalisation and patchify as one batched tensor: one kernel call a stage that libtorch
/// spreads over its threads, instead of a few small calls an image (a batch of SG-WAM's
/// current and future views is 4 images a sample).
pub fn preprocess_images(
    images: &[&RgbImage],
    config: &ImageProcessorConfig,
) -> Result<Vec<(Tensor, GridThw)>, (usize, String)> {
    let mut out: Vec<Option<(Tensor, GridThw)>> = (0..images.len()).map(|_| None).collect();
    let mut sizes: Vec<(i64, i64)> = images.iter().map(|i| (i.height, i.width)).collect();
    sizes.sort_unstable();
    sizes.dedup();
    for size in sizes {
        let members: Vec<usize> = (0..images.len())
            .filter(|&i| (images[i].height, images[i].width) == size)
            .collect();
        let group: Vec<&RgbImage> = members.iter().map(|&i| images[i]).collect();
        let (patches, grid) =
            preprocess_same_size(&group, config).map_err(|message| (members[0], message))?;
        for (index, patches) in members.into_iter().zip(patches) {
            out[index] = Some((patches, grid));
        }
    }
    Ok(out
        .into_iter()
        .map(|o| o.expect("every image is in a size group"))
        .collect())
}

/// Images of one size: per image, `[h·w, C·T_p·p·p]` patches, and their common grid.
fn preprocess_same_size(
    images: &[&RgbImage],
    config: &ImageProcessorConfig,
) -> Result<(Vec<Tensor>, GridThw), String> {
    let (source_height, source_width) = (images[0].height, images[0].width);
    let factor = config.patch_size * config.merge_size;
    let (height, width) = smart_resize(
        source_height,
        source_width,
        factor,
        config.min_pixels,
        config.max_pixels,
    )?;
    let stacked: Vec<Tensor> = images.iter().map(|image| image.to_tensor()).collect();
    let mut pixels = Tensor::cat(&stacked, 0);
    if (height, width) != (source_height, source_width) {
        // torchvision resizes uint8 with the native antialiased bicubic kernel on CPU; it
        // treats every image of the batch on its own.
        pixels = pixels.internal_upsample_bicubic2d_aa([height, width], false, None, None);
    }
    let mean =
        Tensor::from_slice(&config.image_mean.map(|m| (m * 255.0) as f32)).view([1, 3, 1, 1]);
    let std = Tensor::from_slice(&config.image_std.map(|s| (s * 255.0) as f32)).view([1, 3, 1, 1]);
    let normalized = (pixels.to_kind(Kind::Float) - mean) / std;
    let (patches, grid) = patchify(&normalized, config);
    let per_image = grid[1] * grid[2];
    Ok((patches.split(per_image, 0), grid))
}

/// `[N, C, H, W]` -> `[N·gh·gw, C·T_p·p·p]`, image after image, each image's patches
/// grouped by merge window, each still frame repeated `temporal_patch_size` times, features
/// ordered (C, T_p, p_h, p_w).
fn patchify(images: &Tensor, config: &ImageProcessorConfig) -> (Tensor, GridThw) {
    let (p, m, tp) = (
        config.patch_size,
        config.merge_size,
        config.temporal_patch_size,
    );
    let size = images.size();
    let (n, channels, height, width) = (size[0], size[1], size[2], size[3]);
    let (gh, gw) = (height / p, width / p);
    let patches = images
        .reshape([n, channels, gh / m, m, p, gw / m, m, p])
        .permute([0, 2, 5, 3, 6, 1, 4, 7])
        .unsqueeze(6)
        .expand([n, gh / m, gw / m, m, m, channels, tp, p, p], false)
        .reshape([n * gh * gw, channels * tp * p * p]);
    (patches.to_device(Device::Cpu), [1, gh, gw])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_the_qwen_examples() {
        // starVLA feeds 224x224: too few pixels, scaled up to 256x256.
        assert_eq!(
            smart_resize(224, 224, 32, 65_536, 16_777_216).unwrap(),
            (256, 256)
        );
        assert_eq!(
            smart_resize(256, 256, 32, 65_536, 16_777_216).unwrap(),
            (256, 256)
        );
        assert_eq!(
            smart_resize(200, 300, 32, 65_536, 16_777_216).unwrap(),
            (224, 320)
        );
        assert!(smart_resize(1, 300, 32, 65_536, 16_777_216).is_err());
    }

    #[test]
    fn patches_are_in_merge_window_order() {
        let config = ImageProcessorConfig {
            patch_size: 2,
            temporal_patch_size: 2,
            merge_size: 2,
            ..Default::default()
        };
        // One channel value per pixel = its column index, on a 4x8 image (2x4 patches).
        let image = Tensor::arange(8, (Kind::Float, Device::Cpu))
            .view([1, 1, 1, 8])
            .expand([1, 3, 4, 8], false);
        let (patches, grid) = patchify(&image, &config);
        assert_eq!(grid, [1, 2, 4]);
        assert_eq!(patches.size(), vec![8, 24]);
        // Patch 1 is (row 0, col 1); patch 4 starts the second merge window (cols 4..8).
        assert_eq!(patches.double_value(&[1, 0]), 2.0);
        assert_eq!(patches.double_value(&[4, 0]), 4.0);
    }

    /// Batching is only a speed-up: every image's patches and grid are those it gets alone,
    /// in the input order, whatever the mix of sizes.
    #[test]
    fn batched_preprocessing_matches_one_image_at_a_time() {
        let config = ImageProcessorConfig {
            patch_size: 4,
            temporal_patch_size: 2,
            merge_size: 2,
            min_pixels: 32 * 32,
            max_pixels: 64 * 64,
            ..Default::default()
        };
        let image = |height: i64, width: i64, seed: u8| RgbImage {
            height,
            width,
            pixels: (0..height * width * 3)
                .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
                .collect(),
        };
        let images = [
            image(24, 24, 1),
            image(40, 32, 2),
            image(24, 24, 3),
            image(40, 32, 4),
        ];
        let refs: Vec<&RgbImage> = images.iter().collect();
        let batched = preprocess_images(&refs, &config).unwrap();
        assert_eq!(batched.len(), 4);
        for (image, (patches, grid)) in images.iter().zip(&batched) {
            let (alone, alone_grid) = preprocess_image(image, &config).unwrap();
            assert_eq!(*grid, alone_grid);
            assert_eq!(patches.size(), alone.size());
            assert_eq!(f64::try_from((patches - alone).abs().max()).unwrap(), 0.0);
        }
        // The 24x24 images were scaled up to the minimum area; the others kept their size.
        assert_eq!(batched[0].1, [1, 8, 8]);
        assert_eq!(batched[1].1, [1, 10, 8]);
        assert_ne!(
            f64::try_from((&batched[0].0 - &batched[2].0).abs().max()).unwrap(),
            0.0,
            "distinct images stay distinct"
        );
    }
}
