//! `sgwam-trainer export`: a checkpoint's deployed policy (online VLM, dynamics tokens,
//! action expert) as a directory `predict` and serving load; the geometry projector, the
//! world predictor and the EMA pathway stay behind.

use std::path::PathBuf;

use clap::Args;

use sgwam_trainer::serving::policy_from_checkpoint;
use sgwam_trainer::sgwam::SgWamPolicy;

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A checkpoint directory (`.../checkpoints/step-NNNNNNNN`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The policy directory to write.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let (policy, _, _) = policy_from_checkpoint(&args.checkpoint, tch::Device::Cpu)?;
    policy.export_deployed(&args.out)?;
    let parameters: i64 = policy
        .vs
        .variables()
        .iter()
        .filter(|(name, _)| SgWamPolicy::is_deployed_parameter(name))
        .map(|(_, t)| t.numel() as i64)
        .sum();
    println!(
        "exported the deployed policy ({parameters} parameters) to {}",
        args.out.display()
    );
    Ok(())
}
