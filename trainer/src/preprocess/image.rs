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
    /// A `side × side` test image whose bytes follow `seed`.
    #[cfg(test)]
    pub(crate) fn pattern(side: i64, seed: u8) -> Self {
        let pixels = (0..side * side * 3)
            .map(|i| ((i * 7 + seed as i64 * 31) % 251) as u8)
            .collect();
        Self {
            height: side,
            width: side,
            pixels,
        }
    }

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

/// The size the processor resizes a `height × width` image to ([`smart_resize`] with the
/// config's factor and area bounds).
pub fn processed_size(
    height: i64,
    width: i64,
    config: &ImageProcessorConfig,
) -> Result<(i64, i64), String> {
    smart_resize(
        height,
        width,
        config.patch_size * config.merge_size,
        config.min_pixels,
        config.max_pixels,
    )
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
    let (patches, grid) = patches_of(&stack_images(images), config)?;
    let per_image = grid[1] * grid[2];
    Ok((patches.split(per_image, 0), grid))
}

/// Images of one size as one `[N, 3, H, W]` uint8 tensor.
pub(crate) fn stack_images(images: &[&RgbImage]) -> Tensor {
    let stacked: Vec<Tensor> = images.iter().map(|image| image.to_tensor()).collect();
    Tensor::cat(&stacked, 0)
}

/// A batch's images on their way to the vision tower.
#[derive(Debug)]
pub enum Pixels {
    /// `[N, C·T_p·p·p]` float patches in merge-window order, as the HF processor emits them.
    Patches(Tensor),
    /// The images themselves, `[N, 3, H, W]` uint8 and all of one size, with the settings
    /// that turn them into patches. [`Pixels::patches`] resizes, normalises and patchifies
    /// them on the device that reads them, so a GPU is sent the bytes alone: a 128 px view is
    /// 49 KB, its patches at 256 px with the temporal repeat 1.5 MB.
    Images {
        images: Tensor,
        config: ImageProcessorConfig,
    },
}

impl Pixels {
    /// The `[N, C·T_p·p·p]` float patches on `device`.
    pub fn patches(&self, device: Device) -> Result<Tensor, String> {
        match self {
            Self::Patches(patches) => Ok(patches.to_device(device)),
            Self::Images { images, config } => Ok(patches_of(&images.to_device(device), config)?.0),
        }
    }

    /// The same pixels with `f` applied to the tensor held (a copy to pinned memory, say).
    pub fn map(self, f: impl FnOnce(Tensor) -> Tensor) -> Self {
        match self {
            Self::Patches(patches) => Self::Patches(f(patches)),
            Self::Images { images, config } => Self::Images {
                images: f(images),
                config,
            },
        }
    }

    /// The tensor held.
    pub fn tensor(&self) -> &Tensor {
        match self {
            Self::Patches(patches) => patches,
            Self::Images { images, .. } => images,
        }
    }

    /// The settings that turn the images into patches (None for patches), as text.
    pub fn settings(&self) -> Option<String> {
        match self {
            Self::Patches(_) => None,
            Self::Images { config, .. } => Some(format!("{config:?}")),
        }
    }

    pub fn shallow_clone(&self) -> Self {
        match self {
            Self::Patches(patches) => Self::Patches(patches.shallow_clone()),
            Self::Images { images, config } => Self::Images {
                images: images.shallow_clone(),
                config: config.clone(),
            },
        }
    }
}

/// `[N, 3, H, W]` uint8 images of one size, on any device, to `[N·h·w, C·T_p·p·p]` float
/// patches on that device and the images' common grid.
fn patches_of(pixels: &Tensor, config: &ImageProcessorConfig) -> Result<(Tensor, GridThw), String> {
    let size = pixels.size();
    let (height, width) = processed_size(size[2], size[3], config)?;
    let resized = resize(pixels, height, width);
    let device = pixels.device();
    // Filled on the device: no host buffer to copy from, so the pass stays capturable.
    let channel_values = |values: [f64; 3]| {
        let channels = values.map(|v| Tensor::full([1], v * 255.0, (Kind::Float, device)));
        Tensor::cat(&channels, 0).view([1, 3, 1, 1])
    };
    let (mean, std) = (
        channel_values(config.image_mean),
        channel_values(config.image_std),
    );
    Ok(patchify(&((resized - mean) / std), config))
}

/// Uint8 images resized to `height × width` with the antialiased bicubic kernel, as float
/// values on the 0..255 scale. The CPU runs torchvision's uint8 kernel; CUDA has no uint8
/// kernel, so other devices take [`resize_like_uint8`].
fn resize(pixels: &Tensor, height: i64, width: i64) -> Tensor {
    let size = pixels.size();
    if (size[2], size[3]) == (height, width) {
        pixels.to_kind(Kind::Float)
    } else if pixels.device() == Device::Cpu {
        // Every image of the batch is treated on its own.
        pixels
            .internal_upsample_bicubic2d_aa([height, width], false, None, None)
            .to_kind(Kind::Float)
    } else {
        resize_like_uint8(pixels, height, width)
    }
}

/// The uint8 kernel's result from the float kernel: it resizes the width, then the height,
/// and rounds to the 0..255 levels after each pass, as the uint8 kernel does. Its integer
/// weights leave it within two levels of this (`float_resize_is_within_two_levels_of_uint8`).
fn resize_like_uint8(pixels: &Tensor, height: i64, width: i64) -> Tensor {
    let source_height = pixels.size()[2];
    let to_levels = |t: Tensor| t.round().clamp(0.0, 255.0);
    let wide = to_levels(pixels.to_kind(Kind::Float).internal_upsample_bicubic2d_aa(
        [source_height, width],
        false,
        None,
        None,
    ));
    to_levels(wide.internal_upsample_bicubic2d_aa([height, width], false, None, None))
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
    (patches, [1, gh, gw])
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

    fn striped(height: i64, width: i64, seed: u8) -> RgbImage {
        // Hard edges and flat runs: what a rendered scene has and what makes bicubic overshoot.
        RgbImage {
            height,
            width,
            pixels: (0..height * width * 3)
                .map(|i| {
                    let (x, y) = ((i / 3) % width, (i / 3) / width);
                    if (x / 3 + y / 5 + seed as i64) % 2 == 0 {
                        250
                    } else {
                        (i % 7) as u8 * 3
                    }
                })
                .collect(),
        }
    }

    /// The path a GPU takes (float kernel, two rounded passes) against the CPU's uint8 kernel.
    #[test]
    fn float_resize_is_within_two_levels_of_uint8() {
        // Rendered-like edges and pure noise, the worst case for rounding.
        let noise = RgbImage {
            height: 32,
            width: 48,
            pixels: (0..32 * 48 * 3u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
                .collect(),
        };
        let images = [striped(32, 48, 0), striped(32, 48, 1), noise];
        let refs: Vec<&RgbImage> = images.iter().collect();
        let pixels = stack_images(&refs);
        let exact = resize(&pixels, 64, 96);
        let emulated = resize_like_uint8(&pixels, 64, 96);
        let diff = (&exact - &emulated).abs();
        let max = f64::try_from(diff.max()).unwrap();
        let differing = f64::try_from(diff.gt(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        println!(
            "max |diff| {max} levels, {:.4} % of values differ",
            differing * 100.0
        );
        assert!(max <= 2.0, "the float path is {max} levels off");
        assert!(differing < 0.01, "{differing} of the values differ");
        // Clamping matters: these edges overshoot below 0 and above 255 before rounding.
        let unclamped =
            pixels
                .to_kind(Kind::Float)
                .internal_upsample_bicubic2d_aa([64, 96], false, None, None);
        assert!(f64::try_from(unclamped.max()).unwrap() > 255.5);
    }

    /// Deferred pixels become the patches the host path makes, and keep their grid.
    #[test]
    fn deferred_images_give_the_host_patches() {
        let config = ImageProcessorConfig {
            patch_size: 4,
            temporal_patch_size: 2,
            merge_size: 2,
            min_pixels: 64 * 64,
            max_pixels: 128 * 128,
            ..Default::default()
        };
        let images = [striped(32, 32, 0), striped(32, 32, 1)];
        let refs: Vec<&RgbImage> = images.iter().collect();
        let host = preprocess_images(&refs, &config).unwrap();
        let deferred = Pixels::Images {
            images: stack_images(&refs),
            config: config.clone(),
        }
        .patches(Device::Cpu)
        .unwrap();
        let host = Tensor::cat(
            &host
                .iter()
                .map(|(p, _)| p.shallow_clone())
                .collect::<Vec<_>>(),
            0,
        );
        assert_eq!(deferred.size(), host.size());
        assert_eq!(f64::try_from((deferred - host).abs().max()).unwrap(), 0.0);
    }
}
