//! `sgwam-trainer export`: a checkpoint's deployed policy (online VLM, dynamics tokens,
//! action expert) as a directory `predict` and serving load; the geometry projector, the
//! world predictor and the EMA pathway stay behind. The checkpoint alone is enough: it holds
//! the backbone's architecture and tokenizer.

use clap::Args;

use sgwam_trainer::checkpoint::open_checkpoint;
use sgwam_trainer::serving::{export_policy, policy_from_checkpoint};
use sgwam_trainer::sgwam::SgWamPolicy;
use sgwam_trainer::train::trainer::checkpoint_tokenizer_file;

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A checkpoint (`.../checkpoints/step-NNNNNNNN`): a directory or an object-store URL.
    #[arg(long)]
    checkpoint: String,
    /// The policy directory to write: a path or an object-store URL.
    #[arg(long)]
    out: String,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let checkpoint = open_checkpoint(&args.checkpoint)?;
    let (policy, config) = policy_from_checkpoint(&checkpoint, tch::Device::Cpu)?;
    let tokenizer = checkpoint_tokenizer_file(&checkpoint, &config)?;
    export_policy(&policy, tokenizer.as_deref(), &args.out)?;
    let parameters: i64 = policy
        .vs
        .variables()
        .iter()
        .filter(|(name, _)| SgWamPolicy::is_deployed_parameter(name))
        .map(|(_, t)| t.numel() as i64)
        .sum();
    println!(
        "exported the deployed policy ({parameters} parameters) to {}",
        args.out
    );
    Ok(())
}
