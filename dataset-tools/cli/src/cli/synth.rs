//! `sgwam-dataset synth`.

use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use sgwam_dataset::ImageCodec;
use sgwam_dataset::sim::Suite;
use sgwam_dataset::synth::{
    SynthConfig, write_geometry_teacher_cache, write_synthetic_store_with_geometry,
};

use crate::cli::progress;

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Where to write the store.
    #[arg(long)]
    out: String,
    /// Number of episodes.
    #[arg(long, default_value_t = 40)]
    episodes: u64,
    /// Comma-separated suites: spatial, object, goal, long, or all.
    #[arg(long, default_value = "all")]
    suite: String,
    /// Only these tasks, in turn, as SUITE:ID (comma-separated, e.g. `spatial:0` for a
    /// single-task store); replaces --suite.
    #[arg(long, conflicts_with = "suite")]
    tasks: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Side of both square camera images.
    #[arg(long, default_value_t = 128)]
    image_size: u32,
    /// Image encoding: png (default), raw, or jpeg:QUALITY.
    #[arg(long, default_value = "png")]
    codec: String,
    /// Replace an existing store.
    #[arg(long)]
    overwrite: bool,
    /// Simulation threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Also write the simulator's geometry teacher (main-view depth and 3-D point
    /// statistics per 8x8 cell, a stand-in for VGGT on this benchmark) as the store's
    /// teacher cache, with features of this width (the policy's teacher_dim, 2048 for the
    /// VGGT-sized projector).
    #[arg(long, value_name = "DIM", num_args = 0..=1, default_missing_value = "2048")]
    geometry_teacher: Option<u32>,
    /// Probability per step that the gripper starts a 5-step drift in a random direction
    /// while the expert's commands are still recorded, so the demonstrations show how the
    /// expert recovers from a miss (DART); 0 executes what is recorded.
    #[arg(long, default_value_t = 0.0)]
    perturbation: f32,
    /// Start every episode from the layout drawn from this seed, the same for every task of
    /// a scene: on the `goal` suite only the instruction then tells the tasks apart (the
    /// check of instruction grounding without localisation).
    #[arg(long, value_name = "SEED")]
    shared_layout: Option<u64>,
    /// Print one JSON document (the store, its counts, its teacher cache) instead of the
    /// lines for people.
    #[arg(long)]
    json: bool,
}

/// What `synth --json` prints.
#[derive(Debug, serde::Serialize)]
struct SynthJson<'a> {
    /// Where the store is.
    store: &'a str,
    episodes: usize,
    frames: u64,
    tasks: usize,
    shards: usize,
    /// The geometry teacher's cache, with `--geometry-teacher`: the job's `teacher_cache_url`.
    teacher_cache: Option<String>,
}

/// Parses `png`, `raw`, `jpeg` or `jpeg:90`.
pub fn parse_codec(text: &str) -> anyhow::Result<ImageCodec> {
    match text.split_once(':') {
        None if text == "png" => Ok(ImageCodec::Png),
        None if text == "raw" => Ok(ImageCodec::Raw),
        None if text == "jpeg" => Ok(ImageCodec::Jpeg { quality: 95 }),
        Some(("jpeg", quality)) => Ok(ImageCodec::Jpeg {
            quality: quality.parse().context("jpeg quality")?,
        }),
        _ => anyhow::bail!("unknown codec {text:?}: expected png, raw or jpeg[:QUALITY]"),
    }
}

/// Parses `spatial:0,object:3`.
pub fn parse_tasks(text: &str) -> anyhow::Result<Vec<(Suite, u32)>> {
    text.split(',')
        .map(|item| {
            let (suite, id) = item.trim().split_once(':').with_context(|| {
                format!("--tasks: {item:?} is not SUITE:ID (for example spatial:0)")
            })?;
            let id: u32 = id
                .parse()
                .with_context(|| format!("--tasks: {item:?}: the task id is not a number"))?;
            Ok((suite.parse::<Suite>()?, id))
        })
        .collect()
}

/// Parses a comma-separated suite list, `all` meaning all four.
pub fn parse_suites(text: &str) -> anyhow::Result<Vec<Suite>> {
    if text == "all" {
        return Ok(Suite::ALL.to_vec());
    }
    text.split(',')
        .map(|s| s.trim().parse::<Suite>().map_err(anyhow::Error::from))
        .collect()
}

pub fn run(args: SynthArgs) -> anyhow::Result<ExitCode> {
    let defaults = SynthConfig::default();
    let config = SynthConfig {
        episodes: args.episodes,
        suites: parse_suites(&args.suite)?,
        tasks: args.tasks.as_deref().map(parse_tasks).transpose()?,
        seed: args.seed,
        image_size: args.image_size,
        codec: parse_codec(&args.codec)?,
        overwrite: args.overwrite,
        threads: args.threads.unwrap_or(defaults.threads),
        geometry_teacher_dim: args.geometry_teacher,
        perturbation: args.perturbation,
        shared_layout: args.shared_layout,
        ..defaults
    };
    if args.geometry_teacher == Some(0) {
        anyhow::bail!("--geometry-teacher: the feature width must be at least 1");
    }
    let bar = progress::bar(config.episodes, "episodes");
    let (manifest, geometry) =
        write_synthetic_store_with_geometry(&args.out, &config, |done| bar.set_position(done))
            .with_context(|| format!("writing synthetic store to {}", args.out))?;
    bar.finish_and_clear();
    let teacher_cache = match args.geometry_teacher {
        Some(dim) => Some(
            write_geometry_teacher_cache(&args.out, &manifest, &geometry, dim)
                .context("writing the geometry teacher's cache")?,
        ),
        None => None,
    };
    if args.json {
        let document = SynthJson {
            store: &args.out,
            episodes: manifest.episodes.len(),
            frames: manifest.total_frames,
            tasks: manifest.tasks.len(),
            shards: manifest.shards.len(),
            teacher_cache,
        };
        println!("{}", serde_json::to_string_pretty(&document)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "wrote {}: {} episodes, {} frames, {} tasks, {} shards",
        args.out,
        manifest.episodes.len(),
        manifest.total_frames,
        manifest.tasks.len(),
        manifest.shards.len()
    );
    if let (Some(url), Some(dim)) = (teacher_cache, args.geometry_teacher) {
        println!(
            "teacher cache: {url} (simulator geometry teacher, [64, {dim}] per frame); set it \
             as the job's teacher_cache_url"
        );
    }
    Ok(ExitCode::SUCCESS)
}
