//! `sgwam-trainer predict`: the deployed policy (online VLM, dynamics tokens, action
//! expert) of a checkpoint on images and an instruction, through the same path the policy
//! server answers with ([`sgwam_trainer::serving::ServedPolicy`]).

use std::path::PathBuf;

use clap::Args;

use sgwam_trainer::preprocess::RgbImage;
use sgwam_trainer::serving::{PolicyInput, ServedPolicy};
use sgwam_trainer::sgwam::action_expert::InferenceSettings;

use super::parse_device;

#[derive(Debug, Args)]
pub struct PredictArgs {
    /// A checkpoint (`.../checkpoints/step-NNNNNNNN`) or an exported policy: a directory or
    /// an object-store URL.
    #[arg(long)]
    checkpoint: String,
    /// Main view, then wrist view.
    #[arg(long, value_delimiter = ',', required = true)]
    images: Vec<PathBuf>,
    #[arg(long)]
    text: String,
    #[arg(long, default_value = "auto")]
    device: String,
    #[arg(long, default_value_t = 0)]
    seed: i64,
    /// Where the training store is now, for its action statistics (default: the URL in the
    /// checkpoint's config).
    #[arg(long)]
    store: Option<String>,
    /// Scale of the noise the chunk is integrated from (default: the checkpoint's
    /// `model.action_expert.inference_noise_scale`; 0 = one deterministic chunk).
    #[arg(long)]
    noise_scale: Option<f64>,
    /// Euler steps from noise to the chunk (default: the checkpoint's
    /// `model.action_expert.inference_steps`).
    #[arg(long)]
    inference_steps: Option<i64>,
}

pub fn run(args: PredictArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let mut served = ServedPolicy::load(&args.checkpoint, device, args.store.as_deref())?;
    served.set_inference_flags(InferenceSettings {
        noise_scale: args.noise_scale,
        steps: args.inference_steps,
    })?;
    let images = args
        .images
        .iter()
        .map(|path| {
            let image = RgbImage::open(path)?;
            Ok(sgwam_dataset::RgbImage {
                height: image.height as u32,
                width: image.width as u32,
                data: image.pixels,
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    tch::manual_seed(args.seed);
    let chunk = served
        .predict(&[PolicyInput {
            images,
            instruction: args.text.clone(),
            state: Vec::new(),
        }])?
        .remove(0);
    let units = if served.info.normalizer.is_some() {
        "the dataset's units"
    } else {
        "normalised units"
    };
    println!(
        "action chunk ({} steps x {}, {units}):",
        chunk.len(),
        served.action_dim()
    );
    for (step, action) in chunk.iter().enumerate() {
        let row: Vec<String> = action.iter().map(|v| format!("{v:+.4}")).collect();
        println!("  {step}: [{}]", row.join(", "));
    }
    Ok(())
}
