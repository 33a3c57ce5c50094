//! `sgwam-trainer gdn-bench`: one Gated DeltaNet layer of a backbone preset, forward and
//! backward, whole and stage by stage, at a batch and sequence length.

use clap::Args;
use sgwam_trainer::qwen3_5::config::Qwen3_5Config;
use sgwam_trainer::qwen3_5::gated_delta_net_bench::time_layer;

use super::{Dtype, parse_device};

#[derive(Debug, Args)]
pub struct GdnBenchArgs {
    /// `cuda`, `cuda:N`, `cpu` or `auto`.
    #[arg(long, default_value = "auto")]
    device: String,
    #[arg(long, value_enum, default_value_t = Dtype::Bf16)]
    dtype: Dtype,
    /// Backbone preset whose layer is timed (`tiny`, `tiny-2d`, `qwen3.5-0.8b`).
    #[arg(long, default_value = "qwen3.5-0.8b")]
    preset: String,
    #[arg(long, default_value_t = 16)]
    batch: i64,
    /// Tokens a sample (the full-size step runs 188).
    #[arg(long, default_value_t = 188)]
    seq: i64,
    #[arg(long, default_value_t = 3)]
    warmup: u32,
    #[arg(long, default_value_t = 20)]
    iterations: u32,
}

pub fn run(args: GdnBenchArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    anyhow::ensure!(
        args.batch > 0 && args.seq > 0,
        "--batch and --seq must be positive, got {} and {}",
        args.batch,
        args.seq
    );
    let config = Qwen3_5Config::preset(&args.preset)?;
    let kind = args.dtype.kind();
    println!(
        "Gated DeltaNet layer of {}, {:?} {:?}, batch {} x {} tokens",
        args.preset, device, kind, args.batch, args.seq
    );
    println!("| piece | ms |\n|---|---|");
    let rows = time_layer(
        &config,
        args.batch,
        args.seq,
        kind,
        device,
        args.warmup,
        args.iterations,
    );
    for row in rows {
        println!("| {} | {:.3} |", row.name, row.ms);
    }
    Ok(())
}
