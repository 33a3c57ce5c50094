//! Rotary position embeddings: interleaved M-RoPE for the text decoder and axial 2-D RoPE for
//! the vision tower.

use tch::{Device, Kind, Tensor};

use super::config::Qwen3_5Config;
use super::upload::DeviceConstant;

/// `cat(-x2, x1)` over the last dimension.
pub fn rotate_half(xs: &Tensor) -> Tensor {
    let half = xs.size().last().copied().unwrap_or(0) / 2;
    let x1 = xs.narrow(-1, 0, half);
    let x2 = xs.narrow(-1, half, half);
    Tensor::cat(&[x2.neg(), x1], -1)
}

/// Interleaved multimodal RoPE of the text decoder.
///
/// Each of the `rotary_dim / 2` frequencies follows one of the three position axes
/// (temporal, height, width): frequency `f` follows height when `f % 3 == 1` and
/// `f < 3 * section[1]`, width when `f % 3 == 2` and `f < 3 * section[2]`, and the temporal
/// axis otherwise. For text all three axes are equal, which reduces to ordinary 1-D RoPE.
#[derive(Debug)]
pub struct TextRotaryEmbedding {
    /// `[F]` fp32 inverse frequencies.
    inv_freq: DeviceConstant,
    /// `[F]` int64: which position axis (0 = T, 1 = H, 2 = W) drives each frequency.
    axis_of_frequency: DeviceConstant,
}

impl TextRotaryEmbedding {
    pub fn new(config: &Qwen3_5Config) -> Self {
        let rope = config.text_rope();
        let dim = config.rotary_dim();
        let inv_freq = (0..dim)
            .step_by(2)
            .map(|i| (1.0 / rope.rope_theta.powf(i as f64 / dim as f64)) as f32)
            .collect::<Vec<_>>();
        let n = inv_freq.len() as i64;
        let axis_of_frequency: Vec<i64> = (0..n)
            .map(|f| {
                if f % 3 == 1 && f < 3 * rope.mrope_section[1] {
                    1
                } else if f % 3 == 2 && f < 3 * rope.mrope_section[2] {
                    2
                } else {
                    0
                }
            })
            .collect();
        Self {
            inv_freq: DeviceConstant::new(Tensor::from_slice(&inv_freq)),
            axis_of_frequency: DeviceConstant::new(Tensor::from_slice(&axis_of_frequency)),
        }
    }

    /// `position_ids`: `[3, B, T]` int64. Returns `(cos, sin)`, each `[B, T, rotary_dim]`, in
    /// `kind` (computed in fp32 first, as transformers does).
    pub fn cos_sin(&self, position_ids: &Tensor, kind: Kind) -> (Tensor, Tensor) {
        let device = position_ids.device();
        let inv_freq = self.inv_freq.on(device);
        // [3, B, T, F]
        let freqs = position_ids.to_kind(Kind::Float).unsqueeze(-1) * inv_freq;
        let size = freqs.size();
        let axis = self
            .axis_of_frequency
            .on(device)
            .view([1, 1, 1, -1])
            .expand([1, size[1], size[2], size[3]], false);
        let freqs = freqs.gather(0, &axis, false).squeeze_dim(0);
        let emb = Tensor::cat(&[&freqs, &freqs], -1);
        (emb.cos().to_kind(kind), emb.sin().to_kind(kind))
    }

    /// `[F]` inverse frequencies on the host.
    pub fn inv_freq(&self) -> Tensor {
        self.inv_freq.on(Device::Cpu)
    }
}

/// Applies partial rotary embeddings to the first `rotary_dim` dimensions of `q` and `k`
/// (`[B, H, T, head_dim]`); `cos`/`sin` are `[B, T, rotary_dim]`.
pub fn apply_partial_rotary(
    q: &Tensor,
    k: &Tensor,
    cos: &Tensor,
    sin: &Tensor,
) -> (Tensor, Tensor) {
    let cos = cos.unsqueeze(1);
    let sin = sin.unsqueeze(1);
    let rotary_dim = cos.size()[3];
    let rotate = |x: &Tensor| {
        let head_dim = x.size()[3];
        let x_rot = x.narrow(-1, 0, rotary_dim);
        let x_pass = x.narrow(-1, rotary_dim, head_dim - rotary_dim);
        let embedded = &x_rot * &cos + rotate_half(&x_rot) * &sin;
        Tensor::cat(&[embedded, x_pass], -1)
    };
    (rotate(q), rotate(k))
}

/// Axial 2-D RoPE of the vision tower: half of each head's frequencies follow the patch row,
/// half the column, and the angles rotate the whole head dimension.
#[derive(Debug)]
pub struct VisionRotaryEmbedding {
    /// `[F]` fp32 inverse frequencies.
    inv_freq: DeviceConstant,
}

impl VisionRotaryEmbedding {
    pub fn new(head_dim: i64, theta: f64) -> Self {
        let spatial_dim = head_dim / 2;
        let inv_freq: Vec<f32> = (0..spatial_dim)
            .step_by(2)
            .map(|i| (1.0 / theta.powf(i as f64 / spatial_dim as f64)) as f32)
            .collect();
        Self {
            inv_freq: DeviceConstant::new(Tensor::from_slice(&inv_freq)),
        }
    }

    /// `rows`, `cols`: the fp32 patch coordinates `[N]`. Returns fp32 `(cos, sin)`,
    /// `[N, head_dim]`, on their device.
    pub fn cos_sin(&self, rows: &Tensor, cols: &Tensor) -> (Tensor, Tensor) {
        let inv_freq = self.inv_freq.on(rows.device());
        let freq_h = rows.unsqueeze(-1) * &inv_freq;
        let freq_w = cols.unsqueeze(-1) * &inv_freq;
        let hw = Tensor::cat(&[freq_h, freq_w], -1);
        let emb = Tensor::cat(&[&hw, &hw], -1);
        (emb.cos(), emb.sin())
    }
}

/// Full rotary on `q`, `k` (`[N, H, head_dim]`) in fp32, cast back to their kind.
pub fn apply_vision_rotary(q: &Tensor, k: &Tensor, cos: &Tensor, sin: &Tensor) -> (Tensor, Tensor) {
    let cos = cos.unsqueeze(-2);
    let sin = sin.unsqueeze(-2);
    let rotate = |x: &Tensor| {
        let xf = x.to_kind(Kind::Float);
        (&xf * &cos + rotate_half(&xf) * &sin).to_kind(x.kind())
    };
    (rotate(q), rotate(k))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smallest chord distance `sqrt(Σ_f |e^{iθ_f(a)} − e^{iθ_f(b)}|²)` between the
    /// rotations of any two cells of a `side` x `side` merged image grid: how well the
    /// decoder's attention can tell image positions apart.
    fn closest_cells(config: &Qwen3_5Config, side: i64) -> f64 {
        let rope = TextRotaryEmbedding::new(config);
        let start = 5; // an image after a few text tokens: t = p, h = p + row, w = p + column
        let cells: Vec<(i64, i64)> = (0..side)
            .flat_map(|r| (0..side).map(move |c| (r, c)))
            .collect();
        let axes: Vec<i64> = [
            cells.iter().map(|_| start).collect::<Vec<_>>(),
            cells.iter().map(|&(r, _)| start + r).collect(),
            cells.iter().map(|&(_, c)| start + c).collect(),
        ]
        .concat();
        let positions = Tensor::from_slice(&axes).view([3, 1, cells.len() as i64]);
        let (cos, sin) = rope.cos_sin(&positions, Kind::Double);
        let half = cos.size()[2] / 2;
        let (cos, sin) = (cos.get(0).narrow(1, 0, half), sin.get(0).narrow(1, 0, half));
        let mut closest = f64::INFINITY;
        for a in 0..cells.len() as i64 {
            for b in a + 1..cells.len() as i64 {
                let d = (cos.get(a) - cos.get(b)).square().sum(Kind::Double)
                    + (sin.get(a) - sin.get(b)).square().sum(Kind::Double);
                closest = closest.min(d.sqrt().double_value(&[]));
            }
        }
        closest
    }

    #[test]
    fn tiny_2d_gives_distinct_rotations_to_distinct_image_cells() {
        // `tiny` barely separates neighbouring columns (3e-4 rad a token); `tiny-2d` does
        // about as well as the 0.8B model on the 8 x 8 grid of a 256-pixel view.
        let tiny = closest_cells(&Qwen3_5Config::tiny(), 8);
        let tiny_2d = closest_cells(&Qwen3_5Config::tiny_2d(), 8);
        let full = closest_cells(&Qwen3_5Config::qwen3_5_0p8b(), 8);
        assert!(tiny < 1e-3, "tiny: {tiny}");
        assert!(tiny_2d > 0.3, "tiny-2d: {tiny_2d}");
        assert!(
            tiny_2d > 0.75 * full,
            "tiny-2d {tiny_2d} against 0.8B {full}"
        );
        assert_eq!(Qwen3_5Config::tiny_2d().rotary_dim(), 32);
        Qwen3_5Config::tiny_2d().validate().unwrap();
    }

    #[test]
    fn the_0p8b_layout_interleaves_h_and_w() {
        let rope = TextRotaryEmbedding::new(&Qwen3_5Config::qwen3_5_0p8b());
        assert_eq!(rope.inv_freq().size(), [32]);
        let axis = Vec::<i64>::try_from(rope.axis_of_frequency.on(Device::Cpu)).unwrap();
        let h: Vec<i64> = (0..32).filter(|&f| axis[f as usize] == 1).collect();
        let w: Vec<i64> = (0..32).filter(|&f| axis[f as usize] == 2).collect();
        assert_eq!(h, (1..33).step_by(3).collect::<Vec<_>>());
        assert_eq!(w, (2..30).step_by(3).collect::<Vec<_>>());
        assert_eq!(h.len(), 11);
        assert_eq!(w.len(), 10);
    }

    #[test]
    fn equal_axes_reduce_to_1d_rope() {
        let rope = TextRotaryEmbedding::new(&Qwen3_5Config::tiny());
        let positions = Tensor::arange(5, (Kind::Int64, Device::Cpu))
            .view([1, 1, 5])
            .expand([3, 1, 5], false);
        let (cos, _) = rope.cos_sin(&positions, Kind::Float);
        let inv = rope.inv_freq();
        let expected = (Tensor::arange(5, (Kind::Float, Device::Cpu)).unsqueeze(-1) * inv).cos();
        let expected = Tensor::cat(&[&expected, &expected], -1).unsqueeze(0);
        assert!(cos.allclose(&expected, 1e-6, 1e-6, false));
    }
}
