//! The pixel baseline's view encoder: a small ResNet with GroupNorm, then spatial-softmax
//! keypoints, one encoder per camera (robomimic's `VisualCore`: ResNet18Conv + SpatialSoftmax;
//! Diffusion Policy swaps BatchNorm for GroupNorm, which batch statistics of highly
//! correlated frames make necessary).
//!
//! Spatial softmax (Levine et al. 2016): for each of K feature maps `f_k`, the expected image
//! coordinate under `softmax(f_k / T)` over the H x W positions,
//!
//!     (x_k, y_k) = sum_ij softmax(f_k / T)_ij (u_j, v_i),  u, v in [-1, 1],
//!
//! a 2K-vector that says *where* each learned feature fires: the position signal a policy that
//! must reach an object needs, kept explicit instead of pooled away.

use tch::{Kind, Tensor, nn, nn::Module};

/// One residual block: conv3x3 (stride s) → GN → ReLU → conv3x3 → GN, plus the shortcut
/// (1x1 conv → GN when the shape changes), then ReLU.
#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    norm1: nn::GroupNorm,
    conv2: nn::Conv2D,
    norm2: nn::GroupNorm,
    shortcut: Option<(nn::Conv2D, nn::GroupNorm)>,
}

fn conv(path: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(
        path,
        c_in,
        c_out,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            bias: false,
            ..Default::default()
        },
    )
}

impl BasicBlock {
    fn new(path: nn::Path, c_in: i64, c_out: i64, stride: i64, groups: i64) -> Self {
        let gn = |p: nn::Path| nn::group_norm(p, groups, c_out, Default::default());
        let shortcut = (stride != 1 || c_in != c_out).then(|| {
            (
                conv(&path / "shortcut_conv", c_in, c_out, 1, stride),
                gn(&path / "shortcut_norm"),
            )
        });
        Self {
            conv1: conv(&path / "conv1", c_in, c_out, 3, stride),
            norm1: gn(&path / "norm1"),
            conv2: conv(&path / "conv2", c_out, c_out, 3, 1),
            norm2: gn(&path / "norm2"),
            shortcut,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.norm1.forward(&self.conv1.forward(x)).relu();
        let h = self.norm2.forward(&self.conv2.forward(&h));
        let skip = match &self.shortcut {
            Some((conv, norm)) => norm.forward(&conv.forward(x)),
            None => x.shallow_clone(),
        };
        (h + skip).relu()
    }
}

/// `[B, 3, S, S]` images in [0, 1] → `[B, 2K]` keypoints `[x_1..x_K, y_1..y_K]`.
#[derive(Debug)]
pub struct KeypointEncoder {
    stem: nn::Conv2D,
    stem_norm: nn::GroupNorm,
    blocks: Vec<BasicBlock>,
    to_keypoints: nn::Conv2D,
    /// log T, learned (robomimic's `learnable_temperature`).
    log_temperature: Tensor,
    keypoints: i64,
}

impl KeypointEncoder {
    pub fn new(path: nn::Path, channels: &[i64], groups: i64, keypoints: i64) -> Self {
        let first = channels[0];
        let mut blocks = Vec::with_capacity(channels.len());
        let mut c_in = first;
        for (i, &c) in channels.iter().enumerate() {
            blocks.push(BasicBlock::new(&path / "blocks" / i, c_in, c, 2, groups));
            c_in = c;
        }
        Self {
            stem: conv(&path / "stem", 3, first, 3, 1),
            stem_norm: nn::group_norm(&path / "stem_norm", groups, first, Default::default()),
            blocks,
            to_keypoints: nn::conv2d(
                &path / "to_keypoints",
                c_in,
                keypoints,
                1,
                Default::default(),
            ),
            log_temperature: path.zeros("log_temperature", &[1]),
            keypoints,
        }
    }

    /// Values per view: x and y of every keypoint.
    pub fn out_dim(&self) -> i64 {
        2 * self.keypoints
    }

    pub fn forward(&self, images: &Tensor) -> Tensor {
        // Centred inputs: [0, 1] → [-1, 1].
        let mut h = self
            .stem_norm
            .forward(&self.stem.forward(&(images * 2.0 - 1.0)))
            .relu();
        for block in &self.blocks {
            h = block.forward(&h);
        }
        spatial_softmax(&self.to_keypoints.forward(&h), &self.log_temperature.exp())
    }
}

/// `[B, K, H, W]` feature maps → `[B, 2K]` expected coordinates in [-1, 1] (x is the
/// column, y the row), under a softmax over positions at temperature `temperature` (`[1]`).
pub fn spatial_softmax(features: &Tensor, temperature: &Tensor) -> Tensor {
    let (b, k, h, w) = features.size4().expect("feature maps are [B, K, H, W]");
    let options = (Kind::Float, features.device());
    let attention = (features.view([b, k, h * w]) / temperature).softmax(-1, Kind::Float);
    let xs = Tensor::linspace(-1.0, 1.0, w, options)
        .view([1, w])
        .expand([h, w], false)
        .reshape([1, 1, h * w]);
    let ys = Tensor::linspace(-1.0, 1.0, h, options)
        .view([h, 1])
        .expand([h, w], false)
        .reshape([1, 1, h * w]);
    let x = (&attention * xs).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    let y = (&attention * ys).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    Tensor::cat(&[x, y], -1).to_kind(features.kind())
}

/// Shifts every image of `[B, C, S, S]` by its own random offset of up to `pad` pixels
/// (replicate-padded, then cropped back to S): DrQ's augmentation, drawn from libtorch's RNG
/// (seeded by the trainer every step).
pub fn random_shift(images: &Tensor, pad: i64) -> Tensor {
    if pad == 0 {
        return images.shallow_clone();
    }
    let (b, _, h, w) = images.size4().expect("images are [B, C, H, W]");
    let padded = images.pad([pad, pad, pad, pad], "replicate", None);
    let offsets = Tensor::randint(2 * pad + 1, [b, 2], (Kind::Int64, tch::Device::Cpu));
    let offsets = Vec::<i64>::try_from(offsets.view([-1])).expect("offsets are integers");
    let shifted: Vec<Tensor> = (0..b)
        .map(|i| {
            let (dy, dx) = (offsets[2 * i as usize], offsets[2 * i as usize + 1]);
            padded.get(i).narrow(1, dy, h).narrow(2, dx, w)
        })
        .collect();
    Tensor::stack(&shifted, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn spatial_softmax_finds_a_single_hot_position() {
        // One keypoint map, hot at row 1, column 3 of a 5 x 5 grid (x = 0.5, y = -0.5).
        let mut values = vec![0f32; 25];
        values[5 + 3] = 50.0;
        let features = Tensor::from_slice(&values).view([1, 1, 5, 5]);
        let out = spatial_softmax(&features, &Tensor::from_slice(&[1f32]));
        let out = Vec::<f32>::try_from(out.view([-1])).unwrap();
        assert!(
            (out[0] - 0.5).abs() < 1e-4 && (out[1] + 0.5).abs() < 1e-4,
            "{out:?}"
        );
        // A flat map's expectation is the centre.
        let flat = spatial_softmax(
            &Tensor::zeros([1, 2, 4, 6], (Kind::Float, Device::Cpu)),
            &Tensor::from_slice(&[1f32]),
        );
        assert!(flat.abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn the_encoder_maps_views_to_keypoints_and_moves_them_with_the_scene() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let encoder = KeypointEncoder::new(vs.root(), &[8, 16], 4, 6);
        let image = Tensor::zeros([1, 3, 32, 32], (Kind::Float, Device::Cpu));
        let _ = image.narrow(2, 4, 6).narrow(3, 4, 6).fill_(1.0);
        let moved = image.roll([12, 14], [2, 3]);
        let out = encoder.forward(&Tensor::cat(&[&image, &moved], 0));
        assert_eq!(out.size(), [2, 12]);
        assert_eq!(encoder.out_dim(), 12);
        let difference = (out.get(0) - out.get(1)).abs().max().double_value(&[]);
        assert!(
            difference > 1e-3,
            "keypoints ignore where the square is: {difference}"
        );
    }

    #[test]
    fn random_shift_keeps_the_shape_and_moves_content_by_at_most_pad() {
        tch::manual_seed(3);
        let image = Tensor::arange(2 * 36, (Kind::Float, Device::Cpu)).view([2, 1, 6, 6]);
        let shifted = random_shift(&image, 2);
        assert_eq!(shifted.size(), [2, 1, 6, 6]);
        assert!(random_shift(&image, 0).equal(&image));
        // Each output is a crop of the replicate-padded input at some offset <= 2 * pad.
        let padded = image.pad([2, 2, 2, 2], "replicate", None);
        for i in 0..2 {
            let found = (0..5).any(|dy| {
                (0..5).any(|dx| {
                    padded
                        .get(i)
                        .narrow(1, dy, 6)
                        .narrow(2, dx, 6)
                        .equal(&shifted.get(i))
                })
            });
            assert!(found, "image {i} is not a shifted crop");
        }
    }
}
