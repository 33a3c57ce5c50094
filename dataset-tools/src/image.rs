//! Plain RGB8 images and the few pixel operations the loader needs (flip, crop, resize).
//!
//! The trainer converts these to tensors; keeping them as plain bytes is what lets this crate
//! stay free of libtorch.

use serde::{Deserialize, Serialize};

/// An RGB8 image, row-major HWC: byte `3 * (y * width + x) + c`.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub height: u32,
    pub width: u32,
    pub data: Vec<u8>,
}

/// Height and width of an image in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    pub height: u32,
    pub width: u32,
}

impl ImageSize {
    /// A square size.
    pub fn square(side: u32) -> Self {
        ImageSize {
            height: side,
            width: side,
        }
    }

    /// Bytes of an RGB8 image of this size.
    pub fn rgb_bytes(self) -> usize {
        self.height as usize * self.width as usize * 3
    }
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "RgbImage({}x{}, {} bytes)",
            self.height,
            self.width,
            self.data.len()
        )
    }
}

impl RgbImage {
    /// A black image.
    pub fn new(size: ImageSize) -> Self {
        RgbImage {
            height: size.height,
            width: size.width,
            data: vec![0; size.rgb_bytes()],
        }
    }

    /// Wraps bytes; `None` when the length does not match the size.
    pub fn from_raw(size: ImageSize, data: Vec<u8>) -> Option<Self> {
        (data.len() == size.rgb_bytes()).then_some(RgbImage {
            height: size.height,
            width: size.width,
            data,
        })
    }

    /// The image's size.
    pub fn size(&self) -> ImageSize {
        ImageSize {
            height: self.height,
            width: self.width,
        }
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = 3 * (y as usize * self.width as usize + x as usize);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Sets the pixel at column `x`, row `y`.
    pub fn set_pixel(&mut self, x: u32, y: u32, rgb: [u8; 3]) {
        let i = 3 * (y as usize * self.width as usize + x as usize);
        self.data[i..i + 3].copy_from_slice(&rgb);
    }

    /// Rotates by 180 degrees in place (`img[::-1, ::-1]`): the conversion between raw
    /// LIBERO HDF5 frames and the convention of the LeRobot/RLDS conversions and eval code.
    pub fn rotate_180(&mut self) {
        let pixels = self.data.len() / 3;
        for i in 0..pixels / 2 {
            let j = pixels - 1 - i;
            for c in 0..3 {
                self.data.swap(3 * i + c, 3 * j + c);
            }
        }
    }

    /// The sub-image with top-left corner (`x0`, `y0`) and the given size (clamped to fit).
    pub fn crop(&self, x0: u32, y0: u32, size: ImageSize) -> RgbImage {
        let x0 = x0.min(self.width.saturating_sub(1));
        let y0 = y0.min(self.height.saturating_sub(1));
        let width = size.width.min(self.width - x0);
        let height = size.height.min(self.height - y0);
        let mut data = Vec::with_capacity(width as usize * height as usize * 3);
        for y in y0..y0 + height {
            let start = 3 * (y as usize * self.width as usize + x0 as usize);
            data.extend_from_slice(&self.data[start..start + 3 * width as usize]);
        }
        RgbImage {
            height,
            width,
            data,
        }
    }

    /// Resizes with a bilinear convolution whose support widens when shrinking (so
    /// downscaling averages instead of aliasing). Uses `fast_image_resize`'s SIMD kernels:
    /// resizing was 70% of the loader's time with a scalar filter. Returns a copy when the
    /// size is unchanged.
    pub fn resize(&self, size: ImageSize) -> RgbImage {
        if size == self.size() {
            return self.clone();
        }
        use fast_image_resize::images::{TypedImage, TypedImageRef};
        use fast_image_resize::pixels::U8x3;
        thread_local! {
            static RESIZER: std::cell::RefCell<fast_image_resize::Resizer> =
                std::cell::RefCell::new(fast_image_resize::Resizer::new());
        }
        // The typed entry point: `Resizer::resize` dispatches over all 13 pixel types, and
        // each one's kernels would be compiled into this crate.
        let source = TypedImageRef::<U8x3>::from_buffer(self.width, self.height, &self.data)
            .expect("RgbImage holds height * width * 3 bytes");
        let mut data = vec![0; size.width as usize * size.height as usize * 3];
        let mut target = TypedImage::<U8x3>::from_buffer(size.width, size.height, &mut data)
            .expect("a buffer of height * width * 3 bytes");
        let options = fast_image_resize::ResizeOptions::new().resize_alg(
            fast_image_resize::ResizeAlg::Convolution(fast_image_resize::FilterType::Bilinear),
        );
        RESIZER
            .with(|resizer| {
                resizer
                    .borrow_mut()
                    .resize_typed(&source, &mut target, &options)
            })
            .expect("non-empty sizes");
        drop(target);
        RgbImage {
            height: size.height,
            width: size.width,
            data,
        }
    }

    /// The scalar triangle-filter resize, kept as the reference the SIMD path is tested
    /// against.
    pub fn resize_reference(&self, size: ImageSize) -> RgbImage {
        if size == self.size() {
            return self.clone();
        }
        let columns = filter_weights(self.width, size.width);
        let rows = filter_weights(self.height, size.height);
        // Horizontal pass into f32 rows, then vertical pass into bytes.
        let in_w = self.width as usize;
        let out_w = size.width as usize;
        let mut horizontal = vec![0f32; self.height as usize * out_w * 3];
        for y in 0..self.height as usize {
            let src = &self.data[y * in_w * 3..(y + 1) * in_w * 3];
            let dst = &mut horizontal[y * out_w * 3..(y + 1) * out_w * 3];
            for (x, taps) in columns.iter().enumerate() {
                let mut acc = [0f32; 3];
                for &(i, w) in taps {
                    for c in 0..3 {
                        acc[c] += w * src[3 * i + c] as f32;
                    }
                }
                dst[3 * x..3 * x + 3].copy_from_slice(&acc);
            }
        }
        let mut data = vec![0u8; size.rgb_bytes()];
        for (y, taps) in rows.iter().enumerate() {
            let dst = &mut data[y * out_w * 3..(y + 1) * out_w * 3];
            for (k, out) in dst.iter_mut().enumerate() {
                let mut acc = 0f32;
                for &(i, w) in taps {
                    acc += w * horizontal[i * out_w * 3 + k];
                }
                *out = acc.round().clamp(0.0, 255.0) as u8;
            }
        }
        RgbImage {
            height: size.height,
            width: size.width,
            data,
        }
    }
}

/// For each output index, the (input index, weight) taps of a triangle filter.
fn filter_weights(input: u32, output: u32) -> Vec<Vec<(usize, f32)>> {
    let scale = input as f32 / output as f32;
    let support = scale.max(1.0);
    (0..output)
        .map(|o| {
            let center = (o as f32 + 0.5) * scale;
            let lo = ((center - support).floor().max(0.0)) as usize;
            let hi = ((center + support).ceil() as usize).min(input as usize);
            let mut taps: Vec<(usize, f32)> = (lo..hi)
                .map(|i| {
                    let distance = ((i as f32 + 0.5) - center).abs() / support;
                    (i, (1.0 - distance).max(0.0))
                })
                .filter(|&(_, w)| w > 0.0)
                .collect();
            let total: f32 = taps.iter().map(|&(_, w)| w).sum();
            if total <= 0.0 {
                let nearest = (center as usize).min(input as usize - 1);
                return vec![(nearest, 1.0)];
            }
            for tap in &mut taps {
                tap.1 /= total;
            }
            taps
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(size: ImageSize) -> RgbImage {
        let mut image = RgbImage::new(size);
        for y in 0..size.height {
            for x in 0..size.width {
                image.set_pixel(x, y, [x as u8, y as u8, (x + y) as u8]);
            }
        }
        image
    }

    #[test]
    fn rotate_180_twice_is_identity_and_moves_corners() {
        let original = gradient(ImageSize {
            height: 3,
            width: 5,
        });
        let mut rotated = original.clone();
        rotated.rotate_180();
        assert_eq!(rotated.pixel(0, 0), original.pixel(4, 2));
        assert_eq!(rotated.pixel(4, 2), original.pixel(0, 0));
        rotated.rotate_180();
        assert_eq!(rotated, original);
    }

    #[test]
    fn resize_of_constant_image_is_constant() {
        let size = ImageSize::square(17);
        let mut image = RgbImage::new(size);
        image.data.fill(200);
        for target in [
            ImageSize::square(8),
            ImageSize::square(40),
            ImageSize {
                height: 5,
                width: 9,
            },
        ] {
            let resized = image.resize(target);
            assert_eq!(resized.size(), target);
            assert!(resized.data.iter().all(|&v| v == 200), "{target:?}");
        }
    }

    #[test]
    fn resize_keeps_a_gradient_monotone() {
        let image = gradient(ImageSize::square(64));
        let resized = image.resize(ImageSize::square(16));
        for x in 1..16 {
            assert!(resized.pixel(x, 0)[0] > resized.pixel(x - 1, 0)[0]);
        }
    }

    #[test]
    fn simd_resize_matches_the_reference_filter() {
        let image = gradient(ImageSize::square(64));
        for target in [
            ImageSize::square(56),
            ImageSize::square(20),
            ImageSize {
                height: 80,
                width: 70,
            },
        ] {
            let fast = image.resize(target);
            let reference = image.resize_reference(target);
            let worst = fast
                .data
                .iter()
                .zip(&reference.data)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(worst <= 3, "{target:?}: differs by {worst}");
        }
    }

    #[test]
    fn crop_takes_the_requested_window() {
        let image = gradient(ImageSize::square(10));
        let crop = image.crop(
            2,
            3,
            ImageSize {
                height: 4,
                width: 5,
            },
        );
        assert_eq!(
            crop.size(),
            ImageSize {
                height: 4,
                width: 5
            }
        );
        assert_eq!(crop.pixel(0, 0), image.pixel(2, 3));
        assert_eq!(crop.pixel(4, 3), image.pixel(6, 6));
    }
}
