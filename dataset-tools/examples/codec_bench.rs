//! Measures the image codecs on simulator frames: bytes per frame and encode/decode cost.
//!
//! `cargo run --release -p sgwam-dataset --example codec_bench`
//!
//! Two kinds of frame per size: the simulator's own rendering (flat shaded shapes on a wood
//! texture) and the same frame with Gaussian pixel noise (sigma 4) standing in for a real
//! rendered scene's texture and sensor noise, where lossless compression does far worse.

use std::time::Instant;

use sgwam_dataset::rng::Rng;
use sgwam_dataset::sim::{ScriptedExpert, SimConfig, Suite, TabletopSim};
use sgwam_dataset::{ImageCodec, RgbImage};

fn frames(size: u32, noisy: bool) -> Vec<RgbImage> {
    let mut out = Vec::new();
    let mut rng = Rng::new(7);
    for suite in Suite::ALL {
        let mut sim = TabletopSim::new(
            SimConfig {
                image_size: size,
                max_steps: 400,
                ..SimConfig::default()
            },
            suite.task(2),
            3,
        );
        let mut expert = ScriptedExpert::new(3);
        for step in 0..60 {
            if step % 6 == 0 {
                let observation = sim.observe();
                for mut image in [observation.main, observation.wrist] {
                    if noisy {
                        for v in image.data.iter_mut() {
                            *v = (*v as f32 + 4.0 * rng.normal()).round().clamp(0.0, 255.0) as u8;
                        }
                    }
                    out.push(image);
                }
            }
            sim.step(&expert.act(&sim));
        }
    }
    out
}

fn main() -> anyhow::Result<()> {
    println!("| frame | codec | bytes/frame | ratio vs raw | encode µs | decode µs |");
    println!("|---|---|---|---|---|---|");
    for size in [128u32, 256] {
        for noisy in [false, true] {
            let images = frames(size, noisy);
            let raw = (size * size * 3) as f64;
            for codec in [
                ImageCodec::Raw,
                ImageCodec::Png,
                ImageCodec::Jpeg { quality: 95 },
            ] {
                let start = Instant::now();
                let encoded: Vec<Vec<u8>> = images
                    .iter()
                    .map(|i| codec.encode(i))
                    .collect::<Result<_, _>>()?;
                let encode_us = start.elapsed().as_secs_f64() * 1e6 / images.len() as f64;
                let repeats = 5;
                let start = Instant::now();
                for _ in 0..repeats {
                    for (bytes, image) in encoded.iter().zip(&images) {
                        std::hint::black_box(codec.decode(bytes, image.size())?);
                    }
                }
                let decode_us =
                    start.elapsed().as_secs_f64() * 1e6 / (images.len() * repeats) as f64;
                let mean_bytes =
                    encoded.iter().map(Vec::len).sum::<usize>() as f64 / encoded.len() as f64;
                println!(
                    "| {size}x{size} {} | {codec:?} | {mean_bytes:.0} | {:.1}x | {encode_us:.0} | {decode_us:.0} |",
                    if noisy { "noisy" } else { "sim" },
                    raw / mean_bytes
                );
            }
        }
    }
    Ok(())
}
