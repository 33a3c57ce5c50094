//! The Qwen3.5 vision tower (`model.visual.*`): patch embedding, interpolated learned position
//! embeddings, 2-D rotary, bidirectional blocks per image, and the 2×2 patch merger.

use super::checkpointing::Recompute;
use tch::{Device, Tensor, nn, nn::Module};

use super::config::Qwen3_5Config;
use super::rotary::{VisionRotaryEmbedding, apply_vision_rotary};
use super::upload::upload;

/// The grid of one image or video in patches: `(t, h, w)`, as `image_grid_thw` rows.
pub type GridThw = [i64; 3];

/// Patch coordinates in merge-window order: every consecutive `m × m` patches form one merge
/// window, windows in raster order. This is the order of the processor's patches and of the
/// merger's `view(-1, m²·E)`.
pub fn merge_window_coordinates(grid: GridThw, merge: i64) -> (Vec<i64>, Vec<i64>) {
    let [t, h, w] = grid;
    let blocks_w = w / merge;
    let mut rows = Vec::with_capacity((t * h * w) as usize);
    let mut cols = Vec::with_capacity((t * h * w) as usize);
    for _ in 0..t {
        for i in 0..h * w {
            let in_col = i % merge;
            let in_row = (i / merge) % merge;
            let block_col = (i / (merge * merge)) % blocks_w;
            let block_row = i / (merge * merge * blocks_w);
            rows.push(block_row * merge + in_row);
            cols.push(block_col * merge + in_col);
        }
    }
    (rows, cols)
}

/// Where each patch of a set of images sits: its coordinates (for the 2-D rotary), its four
/// taps into the learned position grid, and the attention segments (one per frame). It
/// depends only on the images' grids, so it is laid out on the host with the batch and
/// travels to the device with it; the forward pass then uploads nothing.
#[derive(Debug)]
pub struct PatchLayout {
    /// `[N]` fp32 patch rows and columns in merge-window order.
    pub rows: Tensor,
    pub cols: Tensor,
    /// `[4 N]` int64 flat indices into the position grid.
    pub taps: Tensor,
    /// `[N, 4, 1]` fp32 bilinear weights of the taps.
    pub tap_weights: Tensor,
    /// Patch count of each frame, which attends only within itself.
    pub segments: Vec<i64>,
}

impl PatchLayout {
    /// The layout of `grids` for a tower with merge size `merge` and a `grid_side`-square
    /// learned position grid.
    pub fn of(grids: &[GridThw], merge: i64, grid_side: i64) -> Self {
        let (mut rows, mut cols, mut taps, mut weights, mut segments) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &grid in grids {
            let [t, h, w] = grid;
            let (image_rows, image_cols) = merge_window_coordinates(grid, merge);
            for (&row, &col) in image_rows.iter().zip(&image_cols) {
                let (index, weight) = bilinear_taps(row, col, h, w, grid_side);
                taps.extend_from_slice(&index);
                weights.extend_from_slice(&weight);
            }
            rows.extend(image_rows.into_iter().map(|r| r as f32));
            cols.extend(image_cols.into_iter().map(|c| c as f32));
            segments.extend(std::iter::repeat_n(h * w, t as usize));
        }
        Self {
            rows: Tensor::from_slice(&rows),
            cols: Tensor::from_slice(&cols),
            taps: Tensor::from_slice(&taps),
            tap_weights: Tensor::from_slice(&weights).view([-1, 4, 1]),
            segments,
        }
    }

    /// The layout on `device`, uploaded without waiting.
    pub fn to_device(&self, device: Device) -> Self {
        self.map(|t| upload(t, device))
    }

    /// Each tensor through `f` (pinning, moving).
    pub fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> Self {
        Self {
            rows: f(&self.rows),
            cols: f(&self.cols),
            taps: f(&self.taps),
            tap_weights: f(&self.tap_weights),
            segments: self.segments.clone(),
        }
    }
}

/// Bilinear (align-corners) taps into the square `side × side` learned position grid for a
/// patch at `(row, col)` of an `h × w` grid: 4 flat indices and their weights, computed in fp32
/// exactly as `F.interpolate(mode="bilinear", align_corners=True)` would.
fn bilinear_taps(row: i64, col: i64, h: i64, w: i64, side: i64) -> ([i64; 4], [f32; 4]) {
    let axis = |index: i64, size: i64| -> ([i64; 2], [f32; 2]) {
        let src = index as f32 * (side - 1) as f32 / (size - 1).max(1) as f32;
        let floor = src.floor();
        let mut taps = [0; 2];
        let mut weights = [0.0; 2];
        for offset in 0..2 {
            taps[offset] = (floor as i64 + offset as i64).clamp(0, side - 1);
            let distance = (src - floor - offset as f32).abs();
            weights[offset] = (1.0 - distance).max(0.0);
        }
        (taps, weights)
    };
    let (h_taps, h_weights) = axis(row, h);
    let (w_taps, w_weights) = axis(col, w);
    let mut indices = [0; 4];
    let mut weights = [0.0; 4];
    for i in 0..2 {
        for j in 0..2 {
            indices[2 * i + j] = h_taps[i] * side + w_taps[j];
            weights[2 * i + j] = h_weights[i] * w_weights[j];
        }
    }
    (indices, weights)
}

#[derive(Debug)]
struct VisionBlock {
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    fc1: nn::Linear,
    fc2: nn::Linear,
    num_heads: i64,
    approximate_gelu: &'static str,
}

impl VisionBlock {
    fn new(path: nn::Path, config: &Qwen3_5Config) -> Self {
        let vision = &config.vision_config;
        let dim = vision.hidden_size;
        let norm = nn::LayerNormConfig {
            eps: 1e-6,
            ..Default::default()
        };
        Self {
            norm1: nn::layer_norm(&path / "norm1", vec![dim], norm),
            norm2: nn::layer_norm(&path / "norm2", vec![dim], norm),
            qkv: nn::linear(&path / "attn" / "qkv", dim, 3 * dim, Default::default()),
            proj: nn::linear(&path / "attn" / "proj", dim, dim, Default::default()),
            fc1: nn::linear(
                &path / "mlp" / "linear_fc1",
                dim,
                vision.intermediate_size,
                Default::default(),
            ),
            fc2: nn::linear(
                &path / "mlp" / "linear_fc2",
                vision.intermediate_size,
                dim,
                Default::default(),
            ),
            num_heads: vision.num_heads,
            approximate_gelu: gelu_approximation(&vision.hidden_act),
        }
    }

    /// `xs`: `[N, E]` patches of all images; `segments`: patch count of each frame, which
    /// attends only within itself.
    fn forward(&self, xs: &Tensor, cos: &Tensor, sin: &Tensor, segments: &[i64]) -> Tensor {
        let n = xs.size()[0];
        let qkv = self
            .qkv
            .forward(&self.norm1.forward(xs))
            .reshape([n, 3, self.num_heads, -1])
            .permute([1, 0, 2, 3]);
        let (query, key) = apply_vision_rotary(&qkv.get(0), &qkv.get(1), cos, sin);
        let attended = match segments {
            // Frames of one size (every training batch): one batched attention call.
            [first, rest @ ..] if rest.iter().all(|l| l == first) => {
                let frames = segments.len() as i64;
                let by_frame = |x: &Tensor| {
                    x.reshape([frames, *first, self.num_heads, -1])
                        .transpose(1, 2)
                };
                let head_dim = *query.size().last().expect("query has a head dimension");
                Tensor::scaled_dot_product_attention(
                    &by_frame(&query),
                    &by_frame(&key),
                    &by_frame(&qkv.get(2)),
                    None::<Tensor>,
                    0.0,
                    false,
                    Some((head_dim as f64).powf(-0.5)),
                    false,
                )
                .transpose(1, 2)
                .reshape([n, -1])
            }
            _ => self.attend_per_segment(&query, &key, &qkv.get(2), segments),
        };
        let hidden = xs + self.proj.forward(&attended);
        let mlp = self.fc2.forward(
            &self
                .fc1
                .forward(&self.norm2.forward(&hidden))
                .gelu(self.approximate_gelu),
        );
        hidden + mlp
    }

    /// Attention within each frame of `[N, heads, head_dim]` inputs, frame by frame (frames
    /// of different sizes): `[N, heads · head_dim]`.
    fn attend_per_segment(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        segments: &[i64],
    ) -> Tensor {
        let n = query.size()[0];
        let heads_first = |x: &Tensor| x.transpose(0, 1).unsqueeze(0);
        let (query, key, value) = (heads_first(query), heads_first(key), heads_first(value));
        let head_dim = query.size()[3];
        let scale = Some((head_dim as f64).powf(-0.5));
        let mut outputs = Vec::with_capacity(segments.len());
        let mut start = 0;
        for &length in segments {
            let segment = |x: &Tensor| x.narrow(2, start, length);
            let attended = Tensor::scaled_dot_product_attention(
                &segment(&query),
                &segment(&key),
                &segment(&value),
                None::<Tensor>,
                0.0,
                false,
                scale,
                false,
            );
            outputs.push(attended.transpose(1, 2));
            start += length;
        }
        Tensor::cat(&outputs, 1).reshape([n, -1])
    }
}

fn gelu_approximation(hidden_act: &str) -> &'static str {
    if hidden_act == "gelu_pytorch_tanh" {
        "tanh"
    } else {
        "none"
    }
}

/// The vision tower.
#[derive(Debug)]
pub struct VisionTower {
    /// Conv3d weight `[E, C, T_p, p, p]`; with stride = kernel it is a linear map of each
    /// flattened patch, which is how it is applied.
    patch_weight: Tensor,
    patch_bias: Tensor,
    pos_embed: Tensor,
    blocks: Vec<VisionBlock>,
    merger_norm: nn::LayerNorm,
    merger_fc1: nn::Linear,
    merger_fc2: nn::Linear,
    rotary: VisionRotaryEmbedding,
    merge: i64,
    grid_side: i64,
    hidden_size: i64,
}

impl VisionTower {
    pub fn new(path: nn::Path, config: &Qwen3_5Config) -> Self {
        let vision = &config.vision_config;
        let e = vision.hidden_size;
        let patch_dim =
            vision.in_channels * vision.temporal_patch_size * vision.patch_size * vision.patch_size;
        let bound = 1.0 / (patch_dim as f64).sqrt();
        let patch_init = nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let patch = &path / "patch_embed" / "proj";
        let merged = e * vision.spatial_merge_size * vision.spatial_merge_size;
        Self {
            patch_weight: patch.var(
                "weight",
                &[
                    e,
                    vision.in_channels,
                    vision.temporal_patch_size,
                    vision.patch_size,
                    vision.patch_size,
                ],
                patch_init,
            ),
            patch_bias: patch.var("bias", &[e], patch_init),
            pos_embed: (&path / "pos_embed").var(
                "weight",
                &[vision.num_position_embeddings, e],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: vision.initializer_range,
                },
            ),
            blocks: (0..vision.depth)
                .map(|i| VisionBlock::new(&path / "blocks" / i, config))
                .collect(),
            merger_norm: nn::layer_norm(
                &path / "merger" / "norm",
                vec![e],
                nn::LayerNormConfig {
                    eps: 1e-6,
                    ..Default::default()
                },
            ),
            merger_fc1: nn::linear(
                &path / "merger" / "linear_fc1",
                merged,
                merged,
                Default::default(),
            ),
            merger_fc2: nn::linear(
                &path / "merger" / "linear_fc2",
                merged,
                vision.out_hidden_size,
                Default::default(),
            ),
            rotary: VisionRotaryEmbedding::new(e / vision.num_heads, config.vision_rope_theta()),
            merge: vision.spatial_merge_size,
            grid_side: (vision.num_position_embeddings as f64).sqrt() as i64,
            hidden_size: e,
        }
    }

    /// `pixel_values`: `[N, C·T_p·p·p]` patches as the processor emits them; `grids`: one
    /// `(t, h, w)` per image, in order. Returns merged tokens `[N / m², out_hidden_size]`.
    pub fn forward(&self, pixel_values: &Tensor, grids: &[GridThw]) -> Tensor {
        let layout = self.patch_layout(grids).to_device(pixel_values.device());
        self.forward_with(pixel_values, &layout, None)
    }

    /// [`Self::forward`] over a [`PatchLayout`] already on the patches' device, recomputing
    /// the blocks in the backward pass when `recompute` is given (activation checkpointing,
    /// one block at a time).
    pub fn forward_with<'a>(
        &'a self,
        pixel_values: &Tensor,
        layout: &PatchLayout,
        recompute: Option<&mut Recompute<'a>>,
    ) -> Tensor {
        let kind = self.patch_weight.kind();
        let weight = self.patch_weight.reshape([self.hidden_size, -1]);
        let mut hidden = pixel_values
            .to_kind(kind)
            .linear(&weight, Some(&self.patch_bias));

        let n = layout.rows.size()[0];
        let positions = (self
            .pos_embed
            .index_select(0, &layout.taps)
            .view([n, 4, -1])
            * &layout.tap_weights)
            .sum_dim_intlist(1, false, None);
        hidden = hidden + positions.to_kind(kind);

        let (cos, sin) = self.rotary.cos_sin(&layout.rows, &layout.cols);
        let segments = layout.segments.clone();
        hidden = match recompute {
            Some(recompute) => {
                let blocks = &self.blocks;
                recompute.blocks(&hidden, blocks.len(), move |i, hidden| {
                    blocks[i].forward(hidden, &cos, &sin, &segments)
                })
            }
            None => {
                for block in &self.blocks {
                    hidden = block.forward(&hidden, &cos, &sin, &segments);
                }
                hidden
            }
        };
        let merged = self
            .merger_norm
            .forward(&hidden)
            .view([-1, self.hidden_size * self.merge * self.merge]);
        self.merger_fc2
            .forward(&self.merger_fc1.forward(&merged).gelu("none"))
    }

    /// The [`PatchLayout`] of a set of images, on the host.
    pub fn patch_layout(&self, grids: &[GridThw]) -> PatchLayout {
        PatchLayout::of(grids, self.merge, self.grid_side)
    }

    /// The device of the tower's parameters.
    pub fn device(&self) -> Device {
        self.patch_weight.device()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of one size take the batched attention call; it must keep frames apart
    /// exactly as attending to each frame alone does.
    #[test]
    fn frames_of_one_size_attend_only_within_themselves() {
        tch::manual_seed(5);
        let config = Qwen3_5Config::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let tower = VisionTower::new(vs.root() / "visual", &config);
        let v = &config.vision_config;
        let dim = v.in_channels * v.temporal_patch_size * v.patch_size * v.patch_size;
        let grid: GridThw = [1, 4, 6];
        let per_frame = grid.iter().product::<i64>();
        let pixels = Tensor::randn([2 * per_frame, dim], (tch::Kind::Float, Device::Cpu));
        let together = tower.forward(&pixels, &[grid, grid]);
        let first = tower.forward(&pixels.narrow(0, 0, per_frame), &[grid]);
        let second = tower.forward(&pixels.narrow(0, per_frame, per_frame), &[grid]);
        let apart = Tensor::cat(&[first, second], 0);
        let diff = (&together - &apart).abs().max().double_value(&[]);
        assert!(
            diff < 1e-5,
            "batched frames differ from frames alone by {diff}"
        );
        // Frames of different sizes take the per-frame path and agree with it too.
        let small: GridThw = [1, 2, 2];
        let mixed_pixels = pixels.narrow(0, 0, per_frame + 4);
        let mixed = tower.forward(&mixed_pixels, &[grid, small]);
        let tail = tower.forward(&pixels.narrow(0, per_frame, 4), &[small]);
        let diff = (mixed.narrow(0, 0, per_frame / 4) - apart.narrow(0, 0, per_frame / 4))
            .abs()
            .max()
            .double_value(&[])
            .max(
                (mixed.narrow(0, per_frame / 4, 1) - tail)
                    .abs()
                    .max()
                    .double_value(&[]),
            );
        assert!(diff < 1e-5, "per-frame path differs by {diff}");
    }

    #[test]
    fn merge_windows_group_2x2_patches() {
        let (rows, cols) = merge_window_coordinates([1, 4, 4], 2);
        assert_eq!(&rows[..8], &[0, 0, 1, 1, 0, 0, 1, 1]);
        assert_eq!(&cols[..8], &[0, 1, 0, 1, 2, 3, 2, 3]);
        assert_eq!(rows.len(), 16);
    }

    #[test]
    fn bilinear_taps_hit_the_corners_exactly() {
        let (indices, weights) = bilinear_taps(0, 0, 16, 16, 8);
        assert_eq!(indices[0], 0);
        assert_eq!(weights[0], 1.0);
        let (indices, weights) = bilinear_taps(15, 15, 16, 16, 8);
        let total: f32 = weights.iter().sum();
        assert!((total - 1.0).abs() < 1e-6);
        let best = weights
            .iter()
            .cloned()
            .enumerate()
            .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        assert_eq!(indices[best.0], 63);
    }
}
