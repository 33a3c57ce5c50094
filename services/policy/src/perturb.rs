//! The seven perturbation kinds of LIBERO-Plus, as they can be made on the synthetic
//! tabletop: two change the simulated scene before the episode (object layout, robot
//! initial state), one rewrites the instruction (language), four change what the cameras
//! deliver (camera viewpoint, lighting, background, sensor noise). Each is drawn once per
//! episode from its seed, except sensor noise, which is fresh every frame.

use serde::{Deserialize, Serialize};
use sgwam_dataset::RgbImage;
use sgwam_dataset::rng::{Rng, derive_seed};
use sgwam_dataset::sim::{Observation, TabletopSim};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Perturbation {
    /// The main camera moved: its image shifted by up to 8 % and zoomed by up to ±8 %.
    Camera,
    /// The gripper starts up to 0.1 table units (and 0.1 rad) away from its usual pose.
    RobotInit,
    /// The instruction said in other words ("put" → "place", "pick up" → "grab", …).
    Language,
    /// Brighter or darker light with a colour cast (gain 0.6–1.4 per image, ±20 tint).
    Lighting,
    /// The table's colour replaced by another (pixels within the table's colour range).
    Background,
    /// Gaussian pixel noise, σ = 12 levels, fresh every frame.
    Noise,
    /// Every object moved by up to 0.08 table units (the layout stays solvable).
    Layout,
}

impl Perturbation {
    pub const ALL: [Perturbation; 7] = [
        Perturbation::Camera,
        Perturbation::RobotInit,
        Perturbation::Language,
        Perturbation::Lighting,
        Perturbation::Background,
        Perturbation::Noise,
        Perturbation::Layout,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Perturbation::Camera => "camera",
            Perturbation::RobotInit => "robot_init",
            Perturbation::Language => "language",
            Perturbation::Lighting => "lighting",
            Perturbation::Background => "background",
            Perturbation::Noise => "noise",
            Perturbation::Layout => "layout",
        }
    }

    /// Parses a name of [`Self::name`].
    pub fn parse(name: &str) -> anyhow::Result<Self> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|p| p.name()).collect();
                anyhow::anyhow!(
                    "perturbation `{name}`: expected one of {}",
                    names.join(", ")
                )
            })
    }

    /// Changes the scene before the first step; returns the first observation.
    pub fn prepare(self, sim: &mut TabletopSim, seed: u64) -> Observation {
        match self {
            Perturbation::Layout => sim.perturb_layout(seed, 0.08),
            Perturbation::RobotInit => sim.perturb_gripper_start(seed, 0.1),
            _ => sim.observe(),
        }
    }

    /// The instruction the policy is given.
    pub fn instruction(self, original: &str, seed: u64) -> String {
        if self != Perturbation::Language {
            return original.to_string();
        }
        paraphrase(original, seed)
    }

    /// Applies the camera-side perturbations to one observation's views.
    pub fn apply_to_views(
        self,
        main: &mut RgbImage,
        wrist: &mut RgbImage,
        episode_seed: u64,
        frame_rng: &mut Rng,
    ) {
        match self {
            Perturbation::Camera => {
                // Drawn from the episode's seed: the same every frame (the camera moved once).
                let mut rng = Rng::new(derive_seed(&[episode_seed, 0xCA3E]));
                let (dx, dy) = (rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08));
                let zoom = rng.uniform(0.92, 1.08);
                *main = shift_and_zoom(main, dx, dy, zoom);
            }
            Perturbation::Lighting => {
                let mut rng = Rng::new(derive_seed(&[episode_seed, 0x119B]));
                let gain = rng.uniform(0.6, 1.4);
                let tint = [
                    rng.uniform(-20.0, 20.0),
                    rng.uniform(-20.0, 20.0),
                    rng.uniform(-20.0, 20.0),
                ];
                for image in [main, wrist] {
                    map_pixels(image, |p| {
                        std::array::from_fn(|c| p[c] as f32 * gain + tint[c])
                    });
                }
            }
            Perturbation::Background => {
                let mut rng = Rng::new(derive_seed(&[episode_seed, 0xBAC6]));
                let colour = [
                    rng.uniform(40.0, 220.0),
                    rng.uniform(40.0, 220.0),
                    rng.uniform(40.0, 220.0),
                ];
                for image in [main, wrist] {
                    map_pixels(image, |p| {
                        if is_table(p) {
                            colour
                        } else {
                            p.map(f32::from)
                        }
                    });
                }
            }
            Perturbation::Noise => {
                for image in [main, wrist] {
                    map_pixels(image, |p| p.map(|v| v as f32 + 12.0 * frame_rng.normal()));
                }
            }
            Perturbation::RobotInit | Perturbation::Language | Perturbation::Layout => {}
        }
    }
}

/// Pixels of the table's wood (the renderer's table colour with its shading).
fn is_table(p: [u8; 3]) -> bool {
    let [r, g, b] = p.map(i32::from);
    r > g && g > b && (r - b) > 40 && (r - b) < 110 && r > 90 && r < 235
}

fn map_pixels(image: &mut RgbImage, mut f: impl FnMut([u8; 3]) -> [f32; 3]) {
    for pixel in image.data.chunks_exact_mut(3) {
        let out = f([pixel[0], pixel[1], pixel[2]]);
        for (dst, v) in pixel.iter_mut().zip(out) {
            *dst = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// The image seen by a camera moved by (dx, dy) of the image size and zoomed by `zoom`
/// (nearest sampling; edges repeat).
fn shift_and_zoom(image: &RgbImage, dx: f32, dy: f32, zoom: f32) -> RgbImage {
    let (w, h) = (image.width, image.height);
    let mut out = image.clone();
    for y in 0..h {
        for x in 0..w {
            let u = ((x as f32 + 0.5) / w as f32 - 0.5) / zoom + 0.5 + dx;
            let v = ((y as f32 + 0.5) / h as f32 - 0.5) / zoom + 0.5 + dy;
            let sx = ((u * w as f32) as i64).clamp(0, w as i64 - 1) as u32;
            let sy = ((v * h as f32) as i64).clamp(0, h as i64 - 1) as u32;
            out.set_pixel(x, y, image.pixel(sx, sy));
        }
    }
    out
}

/// Rewrites an instruction with synonyms of its verbs and nouns, keeping what it asks.
pub fn paraphrase(instruction: &str, seed: u64) -> String {
    const SWAPS: &[(&str, &[&str])] = &[
        ("pick up ", &["grab ", "take ", "lift "]),
        (
            " and place it ",
            &[" and put it ", " and set it ", " then put it "],
        ),
        ("put both ", &["move both ", "place both "]),
        ("put ", &["place ", "move ", "set "]),
        (
            " on the plate",
            &[" onto the plate", " on top of the plate"],
        ),
        (
            " in the basket",
            &[" into the basket", " inside the basket"],
        ),
        (" in the bowl", &[" into the bowl", " inside the bowl"]),
        ("block", &["cube", "brick"]),
        ("at the left of the table", &["on the table's left side"]),
        ("at the right of the table", &["on the table's right side"]),
    ];
    let mut rng = Rng::new(derive_seed(&[seed, 0x1A96]));
    let mut text = instruction.to_string();
    for (from, options) in SWAPS {
        if text.contains(from) {
            let to = options[rng.below(options.len() as u64) as usize];
            text = text.replacen(from, to, 1);
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgwam_dataset::sim::{SimConfig, Suite};

    #[test]
    fn every_perturbation_changes_what_it_names_and_only_that() {
        let config = SimConfig {
            image_size: 48,
            max_steps: 50,
            ..SimConfig::default()
        };
        let task = Suite::Object.task(2);
        let plain = TabletopSim::new(config, task.clone(), 4);
        let base = plain.observe();
        for p in Perturbation::ALL {
            let mut sim = plain.clone();
            let first = p.prepare(&mut sim, 4);
            let (mut main, mut wrist) = (first.main.clone(), first.wrist.clone());
            let mut rng = Rng::new(9);
            p.apply_to_views(&mut main, &mut wrist, 4, &mut rng);
            let instruction = p.instruction(plain.instruction(), 4);
            let scene_changed = first.main.data != base.main.data;
            let views_changed = main.data != first.main.data || wrist.data != first.wrist.data;
            let words_changed = instruction != plain.instruction();
            let expected = match p {
                Perturbation::Layout | Perturbation::RobotInit => (true, false, false),
                Perturbation::Language => (false, false, true),
                _ => (false, true, false),
            };
            assert_eq!(
                (scene_changed, views_changed, words_changed),
                expected,
                "{p:?}"
            );
            assert_eq!(Perturbation::parse(p.name()).unwrap(), p);
        }
        assert!(
            Perturbation::parse("fog")
                .unwrap_err()
                .to_string()
                .contains("camera")
        );
    }

    #[test]
    fn paraphrases_keep_the_objects_and_are_seeded() {
        let text = "pick up the red block on the left and place it on the plate";
        let a = paraphrase(text, 1);
        assert_ne!(a, text);
        assert_eq!(a, paraphrase(text, 1));
        assert!(
            a.contains("red") && a.contains("left") && a.contains("plate"),
            "{a}"
        );
    }
}
