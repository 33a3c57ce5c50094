//! A self-contained source of training samples generated in memory: a coloured block that a
//! scripted expert pushes towards a target marker. It needs no store or files, so the trainer's
//! own tests (and a laptop run from a config alone) have data whose actions really determine
//! the future frames and whose "teacher" features really depend on the main view.
//!
//! Real demonstrations come from `sgwam-dataset` stores; this source is the trainer's
//! dependency-free stand-in.

use serde::{Deserialize, Serialize};

use crate::preprocess::RgbImage;
use crate::sgwam::batch::TrainingSample;

const COLORS: [(&str, [u8; 3]); 4] = [
    ("red", [220, 40, 40]),
    ("green", [40, 200, 60]),
    ("blue", [50, 80, 230]),
    ("yellow", [230, 210, 40]),
];
const CORNERS: [(&str, [f32; 2]); 4] = [
    ("top left", [0.2, 0.2]),
    ("top right", [0.8, 0.2]),
    ("bottom left", [0.2, 0.8]),
    ("bottom right", [0.8, 0.8]),
];
const EPISODE_LEN: usize = 24;
const SPEED: f32 = 0.05;

/// Where the sampler is: resumable exactly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GeneratedCursor {
    pub next_index: u64,
}

/// Draws (episode, frame) samples deterministically from `(seed, index)`.
#[derive(Debug, Clone)]
pub struct GeneratedSource {
    episodes: u64,
    image_size: u32,
    seed: u64,
    horizon: usize,
    delta: usize,
    teacher_tokens: usize,
    teacher_dim: usize,
    /// Disjoint interleaving of the index stream between data-parallel ranks.
    rank: u64,
    world_size: u64,
    pub cursor: GeneratedCursor,
}

pub struct GeneratedSourceConfig {
    pub episodes: u64,
    pub image_size: u32,
    pub seed: u64,
    pub horizon: usize,
    pub delta: usize,
    /// Teacher features per sample: `teacher_tokens × teacher_dim` (0 dims: none).
    pub teacher_tokens: usize,
    pub teacher_dim: usize,
    pub rank: u64,
    pub world_size: u64,
}

impl GeneratedSource {
    pub fn new(config: GeneratedSourceConfig) -> Self {
        Self {
            episodes: config.episodes.max(1),
            image_size: config.image_size,
            seed: config.seed,
            horizon: config.horizon,
            delta: config.delta,
            teacher_tokens: config.teacher_tokens,
            teacher_dim: config.teacher_dim,
            rank: config.rank,
            world_size: config.world_size.max(1),
            cursor: GeneratedCursor { next_index: 0 },
        }
    }

    /// Every instruction an episode can have.
    pub fn instructions() -> Vec<String> {
        (0..COLORS.len())
            .flat_map(|color| (0..CORNERS.len()).map(move |corner| (color, corner)))
            .map(|(color, corner)| {
                Episode {
                    color,
                    corner,
                    start: [0.5, 0.5],
                }
                .instruction()
            })
            .collect()
    }

    /// The next `batch_size` samples of this rank.
    pub fn next_batch(&mut self, batch_size: usize) -> Vec<TrainingSample> {
        (0..batch_size)
            .map(|_| {
                let global = self.cursor.next_index * self.world_size + self.rank;
                self.cursor.next_index += 1;
                self.sample(global)
            })
            .collect()
    }

    /// Sample number `index` of the global stream.
    pub fn sample(&self, index: u64) -> TrainingSample {
        let mut rng = SplitMix::new(self.seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let episode = Episode::new(self.seed, rng.next() % self.episodes);
        let t = (rng.next() % EPISODE_LEN as u64) as usize;
        let chunk = |len: usize| -> (Vec<Vec<f32>>, Vec<bool>) {
            (0..len)
                .map(|k| match episode.action(t + k) {
                    Some(a) => (a.to_vec(), true),
                    None => (vec![0.0; 7], false),
                })
                .unzip()
        };
        let (actions, action_mask) = chunk(self.horizon);
        let (intervening_actions, _) = chunk(self.delta);
        let future = (t + self.delta).min(EPISODE_LEN);
        let main_image = episode.render_main(t, self.image_size);
        let teacher_features = (self.teacher_dim > 0).then(|| self.teacher_features(&main_image));
        TrainingSample {
            wrist_image: episode.render_wrist(t, self.image_size),
            future_main_image: episode.render_main(future, self.image_size),
            future_wrist_image: episode.render_wrist(future, self.image_size),
            main_image,
            instruction: episode.instruction(),
            actions,
            action_mask,
            intervening_actions,
            teacher_features,
            state: Vec::new(),
            noise_seed: SplitMix::new(
                self.seed ^ 0x5EED ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93),
            )
            .next(),
        }
    }

    /// A fixed random projection of each grid cell's mean colour: a stand-in teacher whose
    /// features are a deterministic function of the main view's layout.
    fn teacher_features(&self, image: &RgbImage) -> Vec<f32> {
        let side = (self.teacher_tokens as f64).sqrt() as usize;
        let mut projection = SplitMix::new(self.seed ^ 0x7EAC_4E55);
        let weights: Vec<f32> = (0..4 * self.teacher_dim)
            .map(|_| projection.uniform() * 2.0 - 1.0)
            .collect();
        let (cell_h, cell_w) = (image.height as usize / side, image.width as usize / side);
        let area = (cell_h * cell_w).max(1) as f32;
        let mut features = Vec::with_capacity(self.teacher_tokens * self.teacher_dim);
        for cell in 0..self.teacher_tokens {
            let (cy, cx) = (cell / side, cell % side);
            // The cell's mean colour, plus a constant input.
            let mut inputs = [0f32, 0.0, 0.0, 1.0];
            for y in cy * cell_h..(cy + 1) * cell_h {
                for x in cx * cell_w..(cx + 1) * cell_w {
                    let offset = (y * image.width as usize + x) * 3;
                    for (c, input) in inputs.iter_mut().take(3).enumerate() {
                        *input += image.pixels[offset + c] as f32 / 255.0 / area;
                    }
                }
            }
            for j in 0..self.teacher_dim {
                features.push(
                    (0..4)
                        .map(|i| inputs[i] * weights[i * self.teacher_dim + j])
                        .sum(),
                );
            }
        }
        features
    }
}

/// One generated episode: a block of one colour pushed to one corner.
struct Episode {
    color: usize,
    corner: usize,
    start: [f32; 2],
}

impl Episode {
    fn new(seed: u64, episode: u64) -> Self {
        let mut rng = SplitMix::new(seed.wrapping_add(episode.wrapping_mul(0xA24B_AED4_963E_E407)));
        Self {
            color: (rng.next() % COLORS.len() as u64) as usize,
            corner: (rng.next() % CORNERS.len() as u64) as usize,
            start: [0.3 + 0.4 * rng.uniform(), 0.3 + 0.4 * rng.uniform()],
        }
    }

    fn instruction(&self) -> String {
        format!(
            "push the {} block to the {} corner",
            COLORS[self.color].0, CORNERS[self.corner].0
        )
    }

    fn position(&self, t: usize) -> [f32; 2] {
        let mut p = self.start;
        for k in 0..t.min(EPISODE_LEN) {
            if let Some(a) = self.action_at(p, k) {
                p = [p[0] + a[0] * SPEED, p[1] + a[1] * SPEED];
            }
        }
        p
    }

    fn action_at(&self, p: [f32; 2], _t: usize) -> Option<[f32; 7]> {
        let goal = CORNERS[self.corner].1;
        let (dx, dy) = (goal[0] - p[0], goal[1] - p[1]);
        let norm = (dx * dx + dy * dy).sqrt().max(1e-6);
        let scale = (norm / SPEED).min(1.0) / norm;
        Some([
            dx * scale,
            dy * scale,
            0.0,
            0.0,
            0.0,
            0.0,
            if norm < 0.05 { 1.0 } else { -1.0 },
        ])
    }

    /// The expert's action at step `t`, or `None` past the episode end.
    fn action(&self, t: usize) -> Option<[f32; 7]> {
        (t < EPISODE_LEN)
            .then(|| self.action_at(self.position(t), t))
            .flatten()
    }

    fn render_main(&self, t: usize, size: u32) -> RgbImage {
        let p = self.position(t);
        let goal = CORNERS[self.corner].1;
        render(size, |x, y| {
            if (x - p[0]).abs() < 0.08 && (y - p[1]).abs() < 0.08 {
                COLORS[self.color].1
            } else if ((x - goal[0]).powi(2) + (y - goal[1]).powi(2)).sqrt() < 0.07 {
                [250, 250, 250]
            } else {
                [(90.0 + 60.0 * x) as u8, (90.0 + 60.0 * y) as u8, 120]
            }
        })
    }

    /// The wrist camera looks at a 0.4-wide window centred on the block.
    fn render_wrist(&self, t: usize, size: u32) -> RgbImage {
        let p = self.position(t);
        render(size, |x, y| {
            let (wx, wy) = (p[0] + (x - 0.5) * 0.4, p[1] + (y - 0.5) * 0.4);
            if (wx - p[0]).abs() < 0.08 && (wy - p[1]).abs() < 0.08 {
                COLORS[self.color].1
            } else {
                [
                    (90.0 + 60.0 * wx.clamp(0.0, 1.0)) as u8,
                    (90.0 + 60.0 * wy.clamp(0.0, 1.0)) as u8,
                    120,
                ]
            }
        })
    }
}

fn render(size: u32, color_at: impl Fn(f32, f32) -> [u8; 3]) -> RgbImage {
    let n = size as usize;
    let mut pixels = Vec::with_capacity(n * n * 3);
    for row in 0..n {
        for col in 0..n {
            pixels.extend_from_slice(&color_at(
                (col as f32 + 0.5) / n as f32,
                (row as f32 + 0.5) / n as f32,
            ));
        }
    }
    RgbImage {
        height: size as i64,
        width: size as i64,
        pixels,
    }
}

/// SplitMix64: a tiny, well-mixed, seedable generator (no dependency, same on every platform).
struct SplitMix(u64);

impl SplitMix {
    fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(rank: u64, world_size: u64) -> GeneratedSource {
        GeneratedSource::new(GeneratedSourceConfig {
            episodes: 8,
            image_size: 32,
            seed: 3,
            horizon: 8,
            delta: 8,
            teacher_tokens: 64,
            teacher_dim: 16,
            rank,
            world_size,
        })
    }

    #[test]
    fn samples_are_deterministic_and_ranks_are_disjoint() {
        let a = source(0, 1).sample(5);
        let b = source(0, 1).sample(5);
        assert_eq!(a.main_image, b.main_image);
        assert_eq!(a.actions, b.actions);
        let mut whole = source(0, 1);
        let mut rank0 = source(0, 2);
        let mut rank1 = source(1, 2);
        let all = whole.next_batch(4);
        let r0 = rank0.next_batch(2);
        let r1 = rank1.next_batch(2);
        assert_eq!(all[0].actions, r0[0].actions);
        assert_eq!(all[1].actions, r1[0].actions);
        assert_eq!(all[2].actions, r0[1].actions);
    }

    #[test]
    fn actions_move_the_block_and_chunks_are_masked_at_the_end() {
        let episode = Episode::new(1, 2);
        assert_ne!(episode.render_main(0, 32), episode.render_main(8, 32));
        assert!(episode.action(EPISODE_LEN).is_none());
        let s = source(0, 1);
        let padded = (0..200)
            .map(|i| s.sample(i))
            .find(|x| x.action_mask.contains(&false))
            .unwrap();
        let first_pad = padded.action_mask.iter().position(|m| !m).unwrap();
        assert!(
            padded.actions[first_pad..]
                .iter()
                .all(|a| a.iter().all(|&v| v == 0.0))
        );
        assert_eq!(padded.teacher_features.as_ref().unwrap().len(), 64 * 16);
    }
}
