//! Writes a few simulator frames as PNG files, to look at: `cargo run --example sim_frames -- DIR`.

use sgwam_dataset::sim::{ScriptedExpert, SimConfig, Suite, TabletopSim};

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "sim-frames".into());
    std::fs::create_dir_all(&dir)?;
    for suite in Suite::ALL {
        let mut sim = TabletopSim::new(
            SimConfig {
                image_size: 256,
                max_steps: 400,
                ..SimConfig::default()
            },
            suite.task(1),
            5,
        );
        let mut expert = ScriptedExpert::new(5);
        let mut step = 0;
        loop {
            if step % 25 == 0 {
                let observation = sim.observe();
                for (view, image) in [("main", &observation.main), ("wrist", &observation.wrist)] {
                    let path = format!("{dir}/{}-{step:03}-{view}.png", suite.name());
                    image::save_buffer(
                        &path,
                        &image.data,
                        image.width,
                        image.height,
                        image::ExtendedColorType::Rgb8,
                    )?;
                }
            }
            let outcome = sim.step(&expert.act(&sim));
            step += 1;
            if (outcome.success && expert.is_done()) || outcome.done && !outcome.success {
                println!(
                    "{}: {} -> success {} in {step} steps",
                    suite.name(),
                    sim.instruction(),
                    outcome.success
                );
                break;
            }
        }
    }
    Ok(())
}
