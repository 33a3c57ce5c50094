//! Command-line interface of `sgwam-trainer`.

mod bench;
mod delta_rule_bench;
mod export;
mod forward;
mod gdn_bench;
mod predict;
mod probe;
mod teacher_bench;
mod train;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "sgwam-trainer",
    version,
    about = "SG-WAM model and training on libtorch"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the Qwen3.5 backbone forward and write its last hidden state.
    Forward(forward::ForwardArgs),
    /// Train SG-WAM in this process from a config file (or the embedded demo config).
    Train(train::TrainArgs),
    /// Predict an action chunk with a checkpoint's deployed policy.
    Predict(predict::PredictArgs),
    /// How much a checkpoint's losses depend on its images and on its instruction.
    Probe(probe::ProbeArgs),
    /// Export a checkpoint's deployed policy (VLM + dynamics tokens + action expert).
    Export(export::ExportArgs),
    /// Benchmark the full-size training step: samples/s, phase breakdown, memory, MFU.
    Bench(bench::BenchArgs),
    /// Frames per second of the VGGT teacher (random weights) and of a teacher-cache build.
    TeacherBench(teacher_bench::TeacherBenchArgs),
    /// The gated delta rule as one chunk against 64-token chunks, forward and backward.
    DeltaRuleBench(delta_rule_bench::DeltaRuleBenchArgs),
    /// One Gated DeltaNet layer, forward and backward, whole and stage by stage.
    GdnBench(gdn_bench::GdnBenchArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Forward(args) => forward::run(args),
        Command::Train(args) => train::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Export(args) => export::run(args),
        Command::Probe(args) => probe::run(args),
        Command::Bench(args) => bench::run(args),
        Command::TeacherBench(args) => teacher_bench::run(args),
        Command::DeltaRuleBench(args) => delta_rule_bench::run(args),
        Command::GdnBench(args) => gdn_bench::run(args),
    }
}

/// A bench's `--dtype`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Dtype {
    F32,
    Bf16,
}

impl Dtype {
    pub fn kind(self) -> tch::Kind {
        match self {
            Self::F32 => tch::Kind::Float,
            Self::Bf16 => tch::Kind::BFloat16,
        }
    }
}

/// The `--device` flag's value as a device.
pub fn parse_device(name: &str) -> anyhow::Result<tch::Device> {
    sgwam_trainer::parse_device(name).map_err(anyhow::Error::msg)
}
