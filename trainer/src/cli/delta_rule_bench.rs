//! `sgwam-trainer delta-rule-bench`: the gated delta rule's forward and backward as one chunk
//! (what a GPU runs up to 256 tokens) against 64-token chunks, each with either form of the
//! UT transform, per sequence length, with the largest difference from the reference.

use clap::Args;
use sgwam_trainer::qwen3_5::delta_rule_bench::{DeltaRuleShape, compare_chunk_sizes};

use super::{Dtype, parse_device};

#[derive(Debug, Args)]
pub struct DeltaRuleBenchArgs {
    /// `cuda`, `cuda:N`, `cpu` or `auto`.
    #[arg(long, default_value = "auto")]
    device: String,
    #[arg(long, value_enum, default_value_t = Dtype::F32)]
    dtype: Dtype,
    #[arg(long, default_value_t = 64)]
    batch: i64,
    /// Sequence lengths (tokens) to time.
    #[arg(long, value_delimiter = ',', default_value = "170,256,600")]
    seq: Vec<i64>,
    /// Value heads (the delta rule runs on the keys repeated to this many heads).
    #[arg(long, default_value_t = 4)]
    heads: i64,
    #[arg(long, default_value_t = 32)]
    key_dim: i64,
    #[arg(long, default_value_t = 32)]
    value_dim: i64,
    #[arg(long, default_value_t = 3)]
    warmup: u32,
    #[arg(long, default_value_t = 20)]
    iterations: u32,
}

pub fn run(args: DeltaRuleBenchArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let kind = args.dtype.kind();
    println!(
        "gated delta rule, forward + backward, {:?} {:?}, batch {}, {} heads, d_k {}, d_v {}",
        device, kind, args.batch, args.heads, args.key_dim, args.value_dim
    );
    println!(
        "| tokens | chunk | UT transform | forward + backward | transform alone | max |diff| from 64 by substitution | relative |"
    );
    println!("|---|---|---|---|---|---|---|");
    for &seq in &args.seq {
        anyhow::ensure!(seq > 0, "--seq: lengths must be positive, got {seq}");
        let shape = DeltaRuleShape {
            batch: args.batch,
            seq,
            heads: args.heads,
            key_dim: args.key_dim,
            value_dim: args.value_dim,
        };
        for row in compare_chunk_sizes(shape, kind, device, args.warmup, args.iterations) {
            let transform = row
                .transform_ms
                .map_or_else(|| "-".to_owned(), |ms| format!("{ms:.3} ms"));
            println!(
                "| {seq} | {} | {:?} | {:.3} ms | {transform} | {:.2e} | {:.2e} |",
                row.chunk_size, row.solve, row.ms, row.max_abs_diff, row.max_rel_diff
            );
        }
    }
    Ok(())
}
