//! `sgwam-trainer teacher-bench`: frames per second of the VGGT teacher (random weights of a
//! preset, VGGT-1B by default) at several batch sizes, and optionally of a whole
//! teacher-cache build of a synthetic store, the numbers `tests/python/vggt_bench.py` gives
//! for the official implementation on the same machine.

use std::time::Instant;

use anyhow::Context;
use clap::Args;
use sgwam_dataset::synth::{SynthConfig, write_synthetic_store};
use sgwam_trainer::vggt::bench::bench_teacher;
use sgwam_trainer::vggt::cache_builder::{CacheBuildOptions, TeacherIdentity, build_teacher_cache};
use sgwam_trainer::vggt::{VggtConfig, VggtTeacher};
use tch::Device;

use super::{Dtype, parse_device};

#[derive(Debug, Args)]
pub struct TeacherBenchArgs {
    /// Architecture preset (random weights): vggt-1b, small, tiny.
    #[arg(long, default_value = "vggt-1b")]
    preset: String,
    /// `cuda`, `cuda:N`, `cpu` or `auto`.
    #[arg(long, default_value = "auto")]
    device: String,
    #[arg(long, value_enum, default_value_t = Dtype::Bf16)]
    dtype: Dtype,
    /// Frames per forward pass to time.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
    batch_sizes: Vec<i64>,
    /// Side of the square uint8 input frames (LIBERO's are 256).
    #[arg(long, default_value_t = 256)]
    frame_side: i64,
    #[arg(long, default_value_t = 3)]
    warmup: u32,
    #[arg(long, default_value_t = 10)]
    iterations: u32,
    /// Also build the teacher cache of a synthetic store of this many episodes (frames of
    /// `--frame-side`) and time it end to end (decode, teacher, f16, write). 0: skip.
    #[arg(long, default_value_t = 0)]
    cache_episodes: u64,
    /// Batch size of that cache build.
    #[arg(long, default_value_t = 32)]
    cache_batch_size: usize,
    /// Where the synthetic store and its cache go (default: a temporary directory, removed).
    #[arg(long)]
    work_dir: Option<std::path::PathBuf>,
}

pub fn run(args: TeacherBenchArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let kind = args.dtype.kind();
    let config = VggtConfig::preset(&args.preset)?;
    tch::manual_seed(0);
    let started = Instant::now();
    let teacher = VggtTeacher::new(&config, device, kind);
    println!(
        "teacher-bench: VGGT aggregator preset {} with RANDOM weights ({} parameters), {kind:?} \
         on {device:?}, built in {:.1} s; {}x{} uint8 frames -> [{}, {}] features",
        args.preset,
        teacher
            .parameter_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<i64>())
            .sum::<i64>(),
        started.elapsed().as_secs_f64(),
        args.frame_side,
        args.frame_side,
        teacher.feature_shape().0,
        teacher.feature_shape().1,
    );
    let rows = bench_teacher(
        &teacher,
        &args.batch_sizes,
        args.frame_side,
        args.warmup,
        args.iterations,
    )?;
    println!("batch  ms/batch  frames/s   (ours, tch)");
    for row in &rows {
        println!(
            "{:>5}  {:>8.2}  {:>8.1}",
            row.batch_size,
            row.milliseconds_per_batch(),
            row.frames_per_second()
        );
    }
    if args.cache_episodes > 0 {
        bench_cache_build(&args, &teacher, device)?;
    }
    Ok(())
}

/// A teacher-cache build of a fresh synthetic store, timed by the builder itself.
fn bench_cache_build(
    args: &TeacherBenchArgs,
    teacher: &VggtTeacher,
    device: Device,
) -> anyhow::Result<()> {
    let temporary = args.work_dir.is_none();
    let dir = args.work_dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("sgwam-teacher-bench-{}", std::process::id()))
    });
    let store = dir.join("store");
    let store_url = store.to_str().context("a UTF-8 work directory")?.to_owned();
    let synth = SynthConfig {
        episodes: args.cache_episodes,
        image_size: args.frame_side as u32,
        overwrite: true,
        ..Default::default()
    };
    let started = Instant::now();
    let manifest = write_synthetic_store(&store_url, &synth, |_| {})?;
    println!(
        "cache build: synthetic store of {} episodes, {} frames in {:.1} s",
        manifest.episodes.len(),
        manifest.total_frames,
        started.elapsed().as_secs_f64()
    );
    let identity = TeacherIdentity {
        weights_sha256: format!("random-{}-seed0", args.preset),
        description: format!("RANDOM weights of preset {} (teacher-bench)", args.preset),
    };
    let options = CacheBuildOptions {
        batch_size: args.cache_batch_size,
        out: Some(dir.join("cache").to_str().context("UTF-8")?.to_owned()),
        decode_threads: if device.is_cuda() { 4 } else { 1 },
        ..Default::default()
    };
    let report = build_teacher_cache(&store_url, teacher, &identity, &options, |_, _| {})?;
    println!(
        "cache build: {} frames in {:.2} s = {:.1} frames/s end to end (batch {}, decode, \
         teacher, f16, write)",
        report.frames_computed,
        report.seconds,
        report.frames_per_second(),
        args.cache_batch_size
    );
    if temporary {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    Ok(())
}
