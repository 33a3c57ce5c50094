//! `sgwam-trainer probe`: how much a checkpoint's losses depend on its images and on its
//! instruction (see [`sgwam_trainer::train::probe`]), on its training data or on a held-out
//! store.

use std::path::PathBuf;

use clap::Args;

use sgwam_trainer::checkpoint::open_checkpoint;
use sgwam_trainer::sgwam::action_expert::InferenceSettings;
use sgwam_trainer::train::probe::{ConditioningProbe, HeldOutStore};

use super::parse_device;

#[derive(Debug, Args)]
pub struct ProbeArgs {
    /// A checkpoint (`.../checkpoints/step-NNNNNNNN`): a directory or an object-store URL.
    #[arg(long)]
    checkpoint: String,
    /// Probe on this store (held-out demonstrations) instead of the training data. Its
    /// actions are normalised with its own statistics.
    #[arg(long)]
    store: Option<String>,
    /// The teacher-feature cache of `--store`; without it the geometry loss is not scored.
    #[arg(long, requires = "store")]
    teacher_cache: Option<String>,
    #[arg(long, default_value_t = 20)]
    batches: usize,
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    #[arg(long, default_value = "auto")]
    device: String,
    /// Scale of the noise the sampled chunks are integrated from (default: the checkpoint's
    /// `model.action_expert.inference_noise_scale`; 0 = one deterministic chunk).
    #[arg(long)]
    noise_scale: Option<f64>,
    /// Euler steps from noise to the chunk (default: the checkpoint's
    /// `model.action_expert.inference_steps`).
    #[arg(long)]
    inference_steps: Option<i64>,
    /// Also write the report as JSON here.
    #[arg(long)]
    json_out: Option<PathBuf>,
}

pub fn run(args: ProbeArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let checkpoint = open_checkpoint(&args.checkpoint)?;
    let held_out = args.store.map(|url| HeldOutStore {
        url,
        teacher_cache: args.teacher_cache,
    });
    let mut probe = ConditioningProbe::with_data(&checkpoint, held_out, args.batch_size, device)?;
    probe
        .set_inference(InferenceSettings {
            noise_scale: args.noise_scale,
            steps: args.inference_steps,
        })
        .map_err(|err| anyhow::anyhow!("--noise-scale / --inference-steps: {err}"))?;
    let report = probe.run(args.batches)?;
    println!("{}", report.table());
    if let Some(path) = &args.json_out {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .map_err(|err| anyhow::anyhow!("writing {}: {err}", path.display()))?;
    }
    Ok(())
}
