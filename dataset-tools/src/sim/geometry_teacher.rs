//! A geometry teacher with real geometric signal for the synthetic world, the stand-in for
//! VGGT on this benchmark: where VGGT infers 3-D structure from pixels, the simulator knows
//! it. For every cell of the main view's pooled 8 × 8 grid it takes the 3-D points the
//! camera sees there ([`super::render::render_main_points`]) and summarises them (mean
//! position, height spread and range, how much of the cell is above the table), then lifts
//! the summary to `D_g` dimensions with fixed random Fourier features, so that the cosine of
//! two cells' features falls smoothly with the distance of their geometry (an RBF kernel),
//! which is what SG-WAM's cosine loss L_geo then asks the VLM's main-view tokens to match.
//!
//! Its features are written as an ordinary teacher cache at synth time
//! (`sgwam-dataset synth --geometry-teacher`), keyed by the store and by this teacher's
//! identity, so a job selects it with `teacher_cache_url` exactly as it selects VGGT's.

use sha2::{Digest, Sha256};

use crate::image::ImageSize;
use crate::rng::Rng;

/// Version of the features below; part of the teacher's identity (hence of the cache key).
pub const SIM_GEOMETRY_TEACHER_VERSION: u32 = 1;

/// Summary values per grid cell.
pub const CELL_STATISTICS: usize = 7;

/// The simulator's geometry teacher.
#[derive(Clone, Debug)]
pub struct SimGeometryTeacher {
    /// Side of the pooled grid (8: 64 tokens, one per VLM main-view token at 256 × 256).
    pub grid: u32,
    /// Feature width `D_g` (2048, as VGGT-1B's, so the policy's projector is unchanged).
    pub dim: u32,
    /// `[dim][CELL_STATISTICS]` frequencies and `[dim]` phases of the Fourier features.
    frequencies: Vec<[f32; CELL_STATISTICS]>,
    phases: Vec<f32>,
}

/// Bandwidth of the kernel: statistics that differ by about 1/BANDWIDTH give features whose
/// cosine has fallen by about a third.
const BANDWIDTH: f32 = 6.0;

impl SimGeometryTeacher {
    pub fn new(grid: u32, dim: u32) -> Self {
        let mut rng = Rng::new(0x6E0_7EAC);
        let frequencies = (0..dim)
            .map(|_| std::array::from_fn(|_| BANDWIDTH * rng.normal()))
            .collect();
        let phases = (0..dim)
            .map(|_| rng.uniform(0.0, std::f32::consts::TAU))
            .collect();
        Self {
            grid,
            dim,
            frequencies,
            phases,
        }
    }

    /// What the teacher is, for the cache's `teacher` field.
    pub fn description(&self) -> String {
        format!(
            "simulator geometry teacher v{SIM_GEOMETRY_TEACHER_VERSION} (point-map statistics, \
             {g}x{g} grid, {d} Fourier features): a stand-in for VGGT on the synthetic benchmark",
            g = self.grid,
            d = self.dim
        )
    }

    /// The teacher's identity in the cache key (what VGGT's weights hash is for VGGT).
    pub fn sha256(&self) -> String {
        let id = format!(
            "sgwam-sim-geometry-teacher/v{SIM_GEOMETRY_TEACHER_VERSION}/grid{}/dim{}/bw{BANDWIDTH}",
            self.grid, self.dim
        );
        crate::store::manifest::hex(&Sha256::digest(id.as_bytes()))
    }

    /// `[grid², CELL_STATISTICS]` summaries of a main-view point map of `size`.
    pub fn cell_statistics(
        &self,
        points: &[[f32; 3]],
        size: ImageSize,
    ) -> Vec<[f32; CELL_STATISTICS]> {
        let (w, h, g) = (
            size.width as usize,
            size.height as usize,
            self.grid as usize,
        );
        let mut cells = Vec::with_capacity(g * g);
        for cy in 0..g {
            for cx in 0..g {
                let (r0, r1) = (cy * h / g, ((cy + 1) * h / g).max(cy * h / g + 1));
                let (c0, c1) = (cx * w / g, ((cx + 1) * w / g).max(cx * w / g + 1));
                let mut sum = [0.0f64; 3];
                let mut sum_z2 = 0.0f64;
                let (mut min_z, mut max_z) = (f32::MAX, f32::MIN);
                let mut raised = 0usize;
                let mut n = 0usize;
                for row in r0..r1.min(h) {
                    for col in c0..c1.min(w) {
                        let [x, y, z] = points[row * w + col];
                        sum[0] += x as f64;
                        sum[1] += y as f64;
                        sum[2] += z as f64;
                        sum_z2 += (z as f64) * (z as f64);
                        min_z = min_z.min(z);
                        max_z = max_z.max(z);
                        raised += usize::from(z > 1e-3);
                        n += 1;
                    }
                }
                let n_f = n.max(1) as f64;
                let mean_z = sum[2] / n_f;
                let std_z = (sum_z2 / n_f - mean_z * mean_z).max(0.0).sqrt();
                // Heights are a few tenths of the table's unit side: scale them to weigh
                // like positions.
                cells.push([
                    (sum[0] / n_f) as f32,
                    (sum[1] / n_f) as f32,
                    4.0 * mean_z as f32,
                    4.0 * std_z as f32,
                    4.0 * min_z,
                    4.0 * max_z,
                    raised as f32 / n_f as f32,
                ]);
            }
        }
        cells
    }

    /// `[grid², dim]` features (frame-major, as the teacher cache stores them).
    pub fn features(&self, cells: &[[f32; CELL_STATISTICS]]) -> Vec<f32> {
        let scale = (2.0 / self.dim as f32).sqrt();
        let mut out = Vec::with_capacity(cells.len() * self.dim as usize);
        for cell in cells {
            for (frequency, phase) in self.frequencies.iter().zip(&self.phases) {
                let dot: f32 = frequency.iter().zip(cell).map(|(w, s)| w * s).sum();
                out.push(scale * (dot + phase).cos());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::render::render_main_points;
    use crate::sim::{SimConfig, Suite, TabletopSim};

    fn cosine(a: &[f32], b: &[f32]) -> f32 {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        dot / (norm(a) * norm(b))
    }

    #[test]
    fn features_follow_the_scene_geometry() {
        let teacher = SimGeometryTeacher::new(8, 512);
        let size = ImageSize::square(64);
        let config = SimConfig {
            image_size: 64,
            max_steps: 10,
            ..SimConfig::default()
        };
        let sim = TabletopSim::new(config, Suite::Object.task(1), 5);
        let points = render_main_points(sim.world(), size);
        assert_eq!(points.len(), 64 * 64);
        // Objects stand above the table somewhere in the view, and nothing is below it.
        assert!(points.iter().any(|p| p[2] > 0.01));
        assert!(points.iter().all(|p| p[2] >= 0.0));
        let cells = teacher.cell_statistics(&points, size);
        assert_eq!(cells.len(), 64);
        let features = teacher.features(&cells);
        assert_eq!(features.len(), 64 * 512);
        let cell = |i: usize| &features[i * 512..(i + 1) * 512];
        // Same geometry, same features; a raised cell differs from flat table more than two
        // neighbouring flat cells differ from each other.
        let flat: Vec<usize> = (0..64).filter(|&i| cells[i][6] == 0.0).collect();
        let raised = (0..64)
            .max_by(|&a, &b| cells[a][6].total_cmp(&cells[b][6]))
            .unwrap();
        assert!(
            cells[raised][6] > 0.2,
            "no cell is mostly object: {:?}",
            cells[raised]
        );
        let (a, b) = flat
            .windows(2)
            .map(|w| (w[0], w[1]))
            .find(|(a, b)| b - a == 1)
            .expect("two neighbouring flat cells");
        let near = cosine(cell(a), cell(b));
        let far = cosine(cell(a), cell(raised));
        assert!(
            near > far + 0.1,
            "flat neighbours {near:.3} vs flat/raised {far:.3}"
        );
        assert_eq!(teacher.features(&cells), features);
        // Another layout of the same task changes the features; the identity does not.
        let other = TabletopSim::new(config, Suite::Object.task(1), 6);
        let moved = teacher
            .features(&teacher.cell_statistics(&render_main_points(other.world(), size), size));
        assert_ne!(moved, features);
        assert_eq!(teacher.sha256(), SimGeometryTeacher::new(8, 512).sha256());
        assert_ne!(teacher.sha256(), SimGeometryTeacher::new(8, 256).sha256());
    }
}
