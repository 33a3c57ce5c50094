//! `sgwam-trainer bench`: the training step's throughput, phase breakdown, memory and MFU,
//! and a check that the NCCL collective leaves a one-rank run's losses unchanged.
//!
//! Per batch size: `--warmup` untimed steps, `--steps` steps timed end to end (the device is
//! synchronised only before the first and after the last, so phases overlap as in training),
//! then `--steps` steps with the device synchronised at every phase boundary for the
//! breakdown. Memory is the device's used memory (`cuMemGetInfo`, as nvidia-smi shows it:
//! the caching allocator's reservation plus the CUDA context) after the timed steps; the
//! caching allocator never returns memory, so it is the peak so far. The allocator's own
//! peaks (what `torch.cuda.max_memory_allocated` / `max_memory_reserved` report) restart
//! with each configuration, so they compare checkpointing modes in one process. FLOPs: see
//! `sgwam_trainer::train::flops`; MFU is given against `--peak-tflops` (the datasheet) and
//! against the device's measured square-matmul rate in the training precision. One more
//! step runs under libtorch's profiler for what a step runs: ATen operators, CUDA kernel
//! launches, GPU kernels and copies.

#![allow(unsafe_code)]

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use serde_json::json;
use tch::{Device, Tensor};

use sgwam_trainer::aten_ext::{CudaMemoryStats, cuda_memory_stats};
use sgwam_trainer::collective::{NcclCollective, NcclConfig, NcclUniqueId};
use sgwam_trainer::profiler::{WorkCounts, count_work};
use sgwam_trainer::train::config::{ActivationCheckpointing, DataConfig, Precision};
use sgwam_trainer::train::flops::step_flops;
use sgwam_trainer::train::phases::{BETWEEN_STEPS, PHASES, PhaseTimer, synchronize};
use sgwam_trainer::train::trainer::default_source;
use sgwam_trainer::train::{SingleProcess, StepExecution, TrainConfig, Trainer};

use super::parse_device;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Training config (YAML/JSON). Without it: the Qwen3.5-0.8B backbone with random
    /// weights, SG-WAM defaults (8 dynamics tokens, geometry and world model on) and
    /// generated 224x224 two-view demonstrations with stand-in teacher features.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override any config value by its dotted path (repeatable; values are YAML), as
    /// `sgwam-trainer train --set`.
    #[arg(long = "set", value_name = "PATH=VALUE", value_parser = super::train::parse_override)]
    overrides: Vec<(String, String)>,
    /// Per-GPU batch sizes to measure.
    #[arg(long, value_delimiter = ',', default_value = "12,16")]
    batch: Vec<usize>,
    /// Untimed steps first. A fresh process loads CUDA kernels as they are first used and
    /// fills its batch pipeline: with 2 the first configuration of a full-size run still
    /// ran 6x its model step end to end, with 8 within 6 % (docs/measurements.md).
    #[arg(long, default_value_t = 8)]
    warmup: u64,
    #[arg(long, default_value_t = 10)]
    steps: u64,
    #[arg(long, default_value = "cuda")]
    device: String,
    /// `fp32` or `bf16` (default: bf16 on CUDA, the config's value elsewhere).
    #[arg(long)]
    precision: Option<String>,
    /// Dense bf16 peak of the card for MFU (H100 SXM: 989.4 TFLOP/s).
    #[arg(long, default_value_t = 989.4)]
    peak_tflops: f64,
    /// Activation checkpointing modes to measure at every batch size (`off`, `decoder`,
    /// `decoder_and_vision`).
    #[arg(long, value_delimiter = ',', default_value = "off")]
    checkpointing: Vec<String>,
    /// Steps of the one-rank NCCL check at the first batch size (0: skip).
    #[arg(long, default_value_t = 0)]
    nccl_check: u64,
    /// Also find, for each checkpointing mode, the largest per-GPU batch whose steps run:
    /// doubled from the last `--batch` until a step runs out of memory, then bisected to
    /// within an eighth, never past this bound (0: skip). One JSON line a mode.
    #[arg(long, default_value_t = 0)]
    largest_batch_up_to: usize,
    /// Also write the JSON lines here.
    #[arg(long)]
    json_out: Option<PathBuf>,
    /// After each configuration, also capture the model's half of a step (the EMA pass, the
    /// online pass and its backward) in a CUDA graph and time its replay against the eager
    /// pass, comparing their losses and gradient norms, then the whole step with the skip
    /// decided on the device (`model_step_graph` in the line).
    #[arg(long)]
    capture_model_step: bool,
}

fn full_size_config() -> TrainConfig {
    let mut config = TrainConfig::default();
    config.model.backbone.preset = "qwen3.5-0.8b".into();
    config.data = DataConfig::Synthetic {
        episodes: 64,
        image_size: 224,
        seed: 0,
    };
    config.optim.warmup_steps = 0;
    config.train.checkpoint_every = 0;
    config
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let mut config = match &args.config {
        Some(path) => TrainConfig::from_file_with_overrides(path, &args.overrides)?,
        None => full_size_config().with_overrides(&args.overrides)?,
    };
    config.train.precision = match args.precision.as_deref() {
        Some("bf16") => Precision::Bf16,
        Some("fp32") => Precision::Fp32,
        Some(other) => bail!("--precision must be fp32 or bf16, got `{other}`"),
        None if device.is_cuda() => Precision::Bf16,
        None => config.train.precision,
    };
    config.train.total_steps = u64::MAX / 2;
    let ceiling = matmul_ceiling_tflops(device, config.train.precision);
    eprintln!(
        "matmul ceiling of this device in {:?}: {ceiling:.1} TFLOP/s",
        config.train.precision
    );
    let mut lines = Vec::new();
    if args.nccl_check > 0 {
        let batch = *args.batch.first().context("--batch is empty")?;
        lines.push(nccl_check(&config, batch, args.nccl_check, device)?);
    }
    let modes = args
        .checkpointing
        .iter()
        .map(|mode| {
            serde_json::from_value::<ActivationCheckpointing>(json!(mode)).with_context(|| {
                format!("--checkpointing: `{mode}` is not off, decoder or decoder_and_vision")
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    for &batch in &args.batch {
        for &mode in &modes {
            let mut config = config.clone();
            config.train.activation_checkpointing = mode;
            lines.push(measure(&config, batch, &args, device, ceiling)?);
        }
    }
    if args.largest_batch_up_to > 0 {
        let start = *args.batch.last().context("--batch is empty")?;
        for &mode in &modes {
            let mut config = config.clone();
            config.train.activation_checkpointing = mode;
            let search = largest_batch(start, args.largest_batch_up_to, |batch| {
                steps_fit(&config, batch, device)
            })?;
            eprintln!(
                "checkpointing {mode:?}: the largest batch that ran is {}, the first that did not {:?}",
                search.largest, search.first_failure
            );
            lines.push(json!({
                "bench": "largest_batch",
                "device": format!("{device:?}"),
                "precision": format!("{:?}", config.train.precision),
                "activation_checkpointing": mode,
                "largest_batch": search.largest,
                "first_failure": search.first_failure,
                "tries": search.tries,
            }));
        }
    }
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    print!("{text}");
    if let Some(path) = &args.json_out {
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn measure(
    config: &TrainConfig,
    batch: usize,
    args: &BenchArgs,
    device: Device,
    matmul_ceiling_tflops: f64,
) -> anyhow::Result<serde_json::Value> {
    let mut config = config.clone();
    config.train.batch_size = batch;
    let mut trainer = Trainer::new(config.clone(), device)?;
    // Peaks from here on: this configuration's model, optimizer state and steps.
    let _ = allocator_stats(device, true);
    for _ in 0..args.warmup {
        trainer.train_step()?;
    }
    synchronize(device);
    let started = Instant::now();
    let mut losses = Vec::new();
    for _ in 0..args.steps {
        losses.push(trainer.train_step()?.loss_total);
    }
    synchronize(device);
    let step_s = started.elapsed().as_secs_f64() / args.steps as f64;
    let memory_used = device_memory_used(device);
    let allocator = allocator_stats(device, false);

    // A step decided on the device (train.step_execution) has no phases to time: timing them
    // would synchronise inside it. Its model step is the whole step.
    let host_step = trainer.step_execution() == StepExecution::Host;
    let (phases, syncs, ema_graph) = if host_step {
        trainer.phases = Some(PhaseTimer::new(device));
        for _ in 0..args.steps {
            trainer.train_step()?;
        }
        let phases = trainer.phases.take().expect("set above").means();
        let syncs = count_host_syncs(&mut trainer, device)?;
        (
            phases,
            syncs,
            ema_forward_graph(&mut trainer, device, args.steps)?,
        )
    } else {
        Default::default()
    };
    let work = count_step_work(&mut trainer, device)?;
    let shape = trainer.last_batch_shape.context("no step ran")?;
    let flops = step_flops(&config.model, shape)?;
    let model_s: f64 = if host_step {
        phases
            .iter()
            .filter(|(name, _)| **name != "data")
            .map(|(_, s)| s)
            .sum()
    } else {
        step_s
    };
    let achieved = flops.step() / model_s;
    let gdn = gated_delta_net_time(
        &config,
        shape.batch,
        shape.sequence + config.model.n_dynamics_tokens,
        device,
    )?;
    let line = json!({
        "bench": "sgwam_train_step",
        "device": format!("{device:?}"),
        "precision": format!("{:?}", config.train.precision),
        "batch": batch,
        "decoder_tokens_per_sample": shape.sequence + config.model.n_dynamics_tokens,
        "vision_patches_per_sample": shape.patches_per_image * shape.images_per_sample,
        "step_s": step_s,
        "samples_per_s": batch as f64 / step_s,
        "phases_s": phases,
        "host_syncs_per_step": syncs,
        "work_per_step": work,
        "ema_forward_graph": ema_graph,
        "model_step_s": model_s,
        "model_samples_per_s": batch as f64 / model_s,
        "flops_per_step": flops.step(),
        "gated_delta_net_flops_share": 3.0 * flops.gated_delta_net_forward / flops.step(),
        "gated_delta_net_time": gdn,
        "gated_delta_net_time_share": gdn["step_s"].as_f64().unwrap_or(0.0) / model_s,
        "achieved_tflops": achieved / 1e12,
        "mfu": achieved / (args.peak_tflops * 1e12),
        "matmul_ceiling_tflops": matmul_ceiling_tflops,
        "mfu_of_matmul_ceiling": achieved / (matmul_ceiling_tflops * 1e12),
        "activation_checkpointing": config.train.activation_checkpointing,
        "step_execution": config.train.step_execution,
        "captured_shapes": trainer.captured_shapes(),
        "prefetch_batches": config.train.prefetch_batches,
        "device_memory_used_bytes": memory_used,
        "allocator": allocator,
        "losses": losses,
    });
    let mut line = line;
    if args.capture_model_step {
        // Last, and contained: a capture that fails half-way leaves the device unusable,
        // and the figures above are already taken.
        let captured = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            model_step_graph(&mut trainer, device, args.steps)
        }));
        line["model_step_graph"] = match captured {
            Ok(Ok(result)) => json!(result),
            Ok(Err(error)) => json!({"error": format!("{error:#}")}),
            Err(panic) => json!({"error": format!("panicked: {}", panic_message(&panic))}),
        };
    }
    print_table(&line);
    Ok(line)
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
        .unwrap_or_default()
}

/// The host syncs of each phase over two more steps, on a CUDA device (None elsewhere, or
/// where libtorch cannot report them).
fn count_host_syncs(
    trainer: &mut Trainer,
    device: Device,
) -> anyhow::Result<Option<std::collections::BTreeMap<&'static str, f64>>> {
    if !device.is_cuda() {
        return Ok(None);
    }
    let counter = match PhaseTimer::counting_syncs(device) {
        Ok(counter) => counter,
        Err(error) => {
            eprintln!("host syncs not counted: {error}");
            return Ok(None);
        }
    };
    trainer.phases = Some(counter);
    let stepped = (0..2).try_for_each(|_| trainer.train_step().map(|_| ()));
    let syncs = trainer.phases.take().and_then(|mut c| c.finish_counting());
    stepped?;
    Ok(syncs)
}

/// What [`largest_batch`] found: the largest batch that ran, the smallest that did not (None
/// when every batch up to the bound ran) and each try in order.
#[derive(Debug, PartialEq)]
struct BatchSearch {
    largest: usize,
    first_failure: Option<usize>,
    tries: Vec<(usize, bool)>,
}

/// The largest batch for which `fits` holds, from `start` doubled until it fails (or reaches
/// `bound`), then bisected until the gap is at most an eighth of what ran: each try builds a
/// model and runs steps, so the search stops short of the exact batch.
fn largest_batch(
    start: usize,
    bound: usize,
    mut fits: impl FnMut(usize) -> anyhow::Result<bool>,
) -> anyhow::Result<BatchSearch> {
    let mut tries = Vec::new();
    let mut attempt = |batch: usize, tries: &mut Vec<(usize, bool)>| -> anyhow::Result<bool> {
        let ran = fits(batch)?;
        tries.push((batch, ran));
        Ok(ran)
    };
    let (mut largest, mut failure) = (0, None);
    let mut batch = start.clamp(1, bound.max(1));
    loop {
        if !attempt(batch, &mut tries)? {
            failure = Some(batch);
            break;
        }
        largest = batch;
        if batch >= bound {
            break;
        }
        batch = (batch * 2).min(bound);
    }
    while let Some(failed) = failure {
        if failed - largest <= (largest / 8).max(1) {
            break;
        }
        let middle = largest + (failed - largest) / 2;
        if attempt(middle, &mut tries)? {
            largest = middle;
        } else {
            failure = Some(middle);
        }
    }
    Ok(BatchSearch {
        largest,
        first_failure: failure,
        tries,
    })
}

/// Whether two training steps of `config` at `batch` run on `device`; false when one runs
/// out of device memory (the model and its tensors are freed again), an error otherwise.
fn steps_fit(config: &TrainConfig, batch: usize, device: Device) -> anyhow::Result<bool> {
    let mut config = config.clone();
    config.train.batch_size = batch;
    let attempt = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let mut trainer = Trainer::new(config, device)?;
        // The second step also holds what the first leaves (flat gradient buffers).
        for _ in 0..2 {
            trainer.train_step()?;
        }
        synchronize(device);
        anyhow::Ok(())
    }));
    let out_of_memory = |message: &str| message.contains("out of memory");
    match attempt {
        Ok(Ok(())) => Ok(true),
        Ok(Err(error)) if out_of_memory(&format!("{error:#}")) => Ok(false),
        Ok(Err(error)) => Err(error),
        // tch panics on the libtorch errors of its non-`f_` calls.
        Err(panic) => {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            if out_of_memory(&message) {
                Ok(false)
            } else {
                std::panic::resume_unwind(panic)
            }
        }
    }
}

/// The device's measured dense matmul rate in the training precision, TFLOP/s: square
/// products (8192 a side on CUDA, 512 elsewhere) after a warm-up, what MFU is also given
/// against beside the datasheet's peak. fp32 is true fp32 (libtorch's default precision).
fn matmul_ceiling_tflops(device: Device, precision: Precision) -> f64 {
    let _guard = tch::no_grad_guard();
    let (n, reps) = if device.is_cuda() {
        (8192i64, 20)
    } else {
        (512, 5)
    };
    let kind = match precision {
        Precision::Bf16 => tch::Kind::BFloat16,
        Precision::Fp32 => tch::Kind::Float,
    };
    let a = tch::Tensor::randn([n, n], (kind, device));
    let b = tch::Tensor::randn([n, n], (kind, device));
    for _ in 0..3 {
        let _ = a.matmul(&b);
    }
    synchronize(device);
    let started = Instant::now();
    for _ in 0..reps {
        let _ = a.matmul(&b);
    }
    synchronize(device);
    let flops = 2.0 * (n as f64).powi(3) * reps as f64;
    flops / started.elapsed().as_secs_f64() / 1e12
}

/// What one more step runs (ATen operators, CUDA kernel launches, GPU kernels and copies),
/// from the profiler; None where it cannot start, which the run says.
fn count_step_work(trainer: &mut Trainer, device: Device) -> anyhow::Result<Option<WorkCounts>> {
    let counted = count_work(device.is_cuda(), || {
        let step = trainer.train_step();
        // The GPU's activities are collected when they end.
        synchronize(device);
        step
    });
    match counted {
        Ok((step, counts)) => {
            step?;
            // Without CUPTI the profiler sees no GPU activity at all: not a count of zero.
            if device.is_cuda() && counts.gpu_kernels == 0 {
                eprintln!("work per step not counted: the profiler saw no GPU activity");
                return Ok(None);
            }
            Ok(Some(counts))
        }
        Err(error) => {
            eprintln!("work per step not counted: {error}");
            Ok(None)
        }
    }
}

/// Mean seconds of `run` over `repeats` runs after one untimed, synchronising around them.
fn mean_seconds(
    device: Device,
    repeats: u64,
    run: &mut dyn FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    run()?;
    synchronize(device);
    let started = Instant::now();
    for _ in 0..repeats.max(1) {
        run()?;
    }
    synchronize(device);
    Ok(started.elapsed().as_secs_f64() / repeats.max(1) as f64)
}

/// The EMA target pass (no gradient) of one batch, eager against replayed from a CUDA graph
/// captured once: how much of that pass is the host's launch cost, and whether the replay
/// computes what the eager pass does. None off CUDA, for a baseline, or without the world
/// model (no EMA pass); a failed capture is reported in the line, not fatal.
fn ema_forward_graph(
    trainer: &mut Trainer,
    device: Device,
    repeats: u64,
) -> anyhow::Result<Option<serde_json::Value>> {
    use sgwam_trainer::cuda_graph::CudaGraph;
    use sgwam_trainer::train::model::{ModelBatch, Policy};

    if !device.is_cuda() {
        return Ok(None);
    }
    let ModelBatch::SgWam(batch) = trainer.next_batch()? else {
        return Ok(None);
    };
    let Policy::SgWam(policy) = &trainer.policy else {
        return Ok(None);
    };
    // Every input on the device, so the capture reads buffers rather than host memory.
    let batch = batch.static_copy(device);
    let pass = || tch::no_grad(|| policy.ema_targets(&batch));
    let Some(eager) = pass()? else {
        return Ok(None);
    };
    let eager_s = mean_seconds(device, repeats, &mut || {
        pass().map(|_| ()).map_err(Into::into)
    })?;
    let captured = CudaGraph::capture(device, pass);
    let (graph, replayed) = match captured {
        Ok((graph, Ok(Some(replayed)))) => (graph, replayed),
        Ok((_, Ok(None))) => return Ok(None),
        Ok((_, Err(error))) => return Ok(Some(json!({"error": error.to_string()}))),
        Err(error) => return Ok(Some(json!({"error": error.to_string()}))),
    };
    let replay_s = mean_seconds(device, repeats, &mut || graph.replay().map_err(Into::into))?;
    let max_abs_diff = (&replayed - &eager)
        .abs()
        .max()
        .to_kind(tch::Kind::Double)
        .double_value(&[]);
    Ok(Some(json!({
        "eager_s": eager_s,
        "replay_s": replay_s,
        "speedup": eager_s / replay_s,
        "max_abs_diff_vs_eager": max_abs_diff,
    })))
}

/// The model's half of a training step (zeroed gradients, the EMA target pass, the online
/// pass and its backward; no clipping or optimizer) eager against replayed from a CUDA graph
/// captured once, then the whole step with the skip decided on the device (gated AdamW and
/// EMA) the same way: whether that work can be captured, what its replay saves of the host's
/// launch cost, and whether the half's replay computes the eager pass's loss and gradient norm
/// (all with the same flow-matching draws, made once; the eager pass is also repeated after
/// it, which must give the same loss for the comparison to mean anything). Off CUDA only the eager figures, and one eager gated step where the optimizer
/// is the fused one; None for a baseline.
fn model_step_graph(
    trainer: &mut Trainer,
    device: Device,
    repeats: u64,
) -> anyhow::Result<Option<serde_json::Value>> {
    use sgwam_trainer::cuda_graph::CudaGraph;
    use sgwam_trainer::optim::adamw::AdamWImplementation;
    use sgwam_trainer::train::model::{ModelBatch, Policy};

    let ModelBatch::SgWam(batch) = trainer.next_batch()? else {
        return Ok(None);
    };
    let mode = trainer.config.train.activation_checkpointing;
    let seed = trainer.config.train.seed;
    let clip_norm = trainer.config.optim.grad_clip_norm;
    let Trainer {
        policy, optimizer, ..
    } = trainer;
    let Policy::SgWam(policy) = &*policy else {
        return Ok(None);
    };
    // The flow-matching draws made once and every input on the device: a capture reads
    // buffers, never host memory, and every pass below computes the same function.
    let mut batch = batch;
    batch.flow_draws = Some(policy.draw_flow(&batch));
    let batch = batch.static_copy(device);
    // The flat buffers the passes accumulate into (the warm-up steps made them), read after each.
    let grads = optimizer.gradients()?;
    let mut pass = || model_half(policy, optimizer, &batch, mode);
    let squared_norm = |grads: &[Tensor]| -> f64 {
        grads
            .iter()
            .map(|g| g.to_kind(tch::Kind::Float).square().sum(tch::Kind::Double))
            .fold(Tensor::from(0.0f64).to_device(device), |a, b| a + b)
            .double_value(&[])
    };
    tch::manual_seed(seed);
    let eager_loss = pass()?.double_value(&[]);
    let eager_norm = squared_norm(&grads).sqrt();
    tch::manual_seed(seed);
    let eager_repeat_loss = pass()?.double_value(&[]);
    let eager = json!({
        "eager_loss": eager_loss,
        "eager_repeat_loss": eager_repeat_loss,
        "eager_grad_norm": eager_norm,
    });
    if !device.is_cuda() {
        // The gated step needs the fused AdamW, which a CPU runs only when configured to.
        let fused = optimizer.config().implementation.resolve(false) == AdamWImplementation::Fused;
        let mut line = eager;
        if fused {
            optimizer.write_gated_lrs()?;
            let found_inf = whole_step(policy, optimizer, &batch, mode, clip_norm)?;
            let skipped = found_inf.double_value(&[]) > 0.5;
            optimizer.settle_gated_step(skipped);
            line["eager_step_skipped"] = json!(skipped);
        }
        return Ok(Some(line));
    }
    let with_error = |error: String| {
        let mut line = eager.clone();
        line["error"] = json!(error);
        line
    };
    let eager_s = mean_seconds(device, repeats, &mut || pass().map(|_| ()))?;
    let (graph, replayed_loss) = match CudaGraph::capture(device, &mut pass) {
        Ok((graph, Ok(loss))) => (graph, loss),
        Ok((_, Err(error))) => return Ok(Some(with_error(format!("{error:#}")))),
        Err(error) => return Ok(Some(with_error(error.to_string()))),
    };
    let replay_s = mean_seconds(device, repeats, &mut || graph.replay().map_err(Into::into))?;
    tch::manual_seed(seed);
    graph.replay()?;
    let replay_loss = replayed_loss.double_value(&[]);
    let replay_norm = squared_norm(&grads).sqrt();
    let mut line = eager;
    for (key, value) in [
        ("eager_s", eager_s),
        ("replay_s", replay_s),
        ("speedup", eager_s / replay_s),
        ("replay_loss", replay_loss),
        ("replay_grad_norm", replay_norm),
    ] {
        line[key] = json!(value);
    }
    drop(graph);
    // The whole step: the same, then clipping, the skip flag, AdamW and the EMA update, all
    // decided on the device; eager, it reads the flag back once to settle the optimizer's
    // counts, as a replayed step would. Timed only: each run trains on.
    let mut step = || -> anyhow::Result<()> {
        optimizer.write_gated_lrs()?;
        let found_inf = whole_step(policy, optimizer, &batch, mode, clip_norm)?;
        optimizer.settle_gated_step(found_inf.double_value(&[]) > 0.5);
        Ok(())
    };
    let eager_step_s = mean_seconds(device, repeats, &mut step)?;
    // The rates stay outside the graph: each replay reads the tensors as they are then.
    optimizer.write_gated_lrs()?;
    let captured = CudaGraph::capture(device, || {
        whole_step(policy, optimizer, &batch, mode, clip_norm)
    });
    optimizer.settle_gated_step(false);
    match captured {
        Ok((graph, Ok(found_inf))) => {
            let replay_step_s = mean_seconds(device, repeats, &mut || {
                graph.replay()?;
                let _ = found_inf.double_value(&[]);
                Ok(())
            })?;
            line["eager_step_s"] = json!(eager_step_s);
            line["replay_step_s"] = json!(replay_step_s);
            line["step_speedup"] = json!(eager_step_s / replay_step_s);
        }
        Ok((_, Err(error))) => line["step_error"] = json!(format!("{error:#}")),
        Err(error) => line["step_error"] = json!(error.to_string()),
    }
    Ok(Some(line))
}

/// Zeroed gradients, the EMA target pass, the online pass and its backward: the total loss.
fn model_half(
    policy: &sgwam_trainer::sgwam::policy::SgWamPolicy,
    optimizer: &mut sgwam_trainer::optim::AdamW,
    batch: &sgwam_trainer::sgwam::policy::TrainingBatch,
    mode: ActivationCheckpointing,
) -> anyhow::Result<Tensor> {
    let losses = sgwam_trainer::train::device_step::model_half(policy, optimizer, batch, mode)?;
    Ok(losses.total.detach())
}

/// The whole step decided on the device ([`sgwam_trainer::train::device_step`]) on one
/// process, at the rates [`sgwam_trainer::optim::AdamW::write_gated_lrs`] last wrote.
/// Returns the skip flag (float64, 1 = skipped).
fn whole_step(
    policy: &sgwam_trainer::sgwam::policy::SgWamPolicy,
    optimizer: &mut sgwam_trainer::optim::AdamW,
    batch: &sgwam_trainer::sgwam::policy::TrainingBatch,
    mode: ActivationCheckpointing,
    clip_norm: f64,
) -> anyhow::Result<Tensor> {
    use sgwam_trainer::train::SingleProcess;
    use sgwam_trainer::train::device_step::{StepSettings, device_step};

    let settings = StepSettings {
        checkpointing: mode,
        clip_norm,
    };
    let step = device_step(policy, optimizer, &mut SingleProcess, batch, settings)?;
    Ok(step.values.get(-1))
}

fn print_table(line: &serde_json::Value) {
    eprintln!(
        "batch {} (checkpointing {}): {:.2} samples/s end to end ({:.1} ms/step); model step {:.1} ms, {:.1} TFLOP/s, MFU {:.1}% ({:.1}% of the measured matmul rate); memory {:.1} GiB used, peak allocated {:.1} GiB, peak reserved {:.1} GiB",
        line["batch"],
        line["activation_checkpointing"],
        line["samples_per_s"].as_f64().unwrap_or(0.0),
        1e3 * line["step_s"].as_f64().unwrap_or(0.0),
        1e3 * line["model_step_s"].as_f64().unwrap_or(0.0),
        line["achieved_tflops"].as_f64().unwrap_or(0.0),
        100.0 * line["mfu"].as_f64().unwrap_or(0.0),
        100.0 * line["mfu_of_matmul_ceiling"].as_f64().unwrap_or(0.0),
        line["device_memory_used_bytes"].as_f64().unwrap_or(0.0) / (1u64 << 30) as f64,
        line["allocator"]["peak_allocated"].as_f64().unwrap_or(0.0) / (1u64 << 30) as f64,
        line["allocator"]["peak_reserved"].as_f64().unwrap_or(0.0) / (1u64 << 30) as f64,
    );
    eprintln!(
        "  Gated DeltaNet layers alone (online forward+backward and EMA forward): {:.1} ms, {:.1}% of the model step",
        1e3 * line["gated_delta_net_time"]["step_s"]
            .as_f64()
            .unwrap_or(0.0),
        100.0 * line["gated_delta_net_time_share"].as_f64().unwrap_or(0.0),
    );
    let syncs = |phase: &str| match line["host_syncs_per_step"][phase].as_f64() {
        Some(count) => format!(", {count} host syncs"),
        None => String::new(),
    };
    for phase in PHASES {
        eprintln!(
            "  {phase:>14}: {:8.2} ms{}",
            1e3 * line["phases_s"][phase].as_f64().unwrap_or(0.0),
            syncs(phase)
        );
    }
    if !line["host_syncs_per_step"].is_null() {
        eprintln!("  {BETWEEN_STEPS:>14}: {}", syncs(BETWEEN_STEPS));
    }
    let work = &line["work_per_step"];
    if !work.is_null() {
        eprintln!(
            "  one step runs {} ATen operators, {} CUDA kernel launches, {} GPU kernels, {} GPU copies",
            work["aten_ops"], work["cuda_launches"], work["gpu_kernels"], work["gpu_copies"],
        );
    }
    let step_graph = &line["model_step_graph"];
    if !step_graph.is_null() {
        let figure = |key: &str| step_graph[key].as_f64().unwrap_or(f64::NAN);
        eprintln!(
            "  model's half of a step: eager {:.1} ms, CUDA graph replay {:.1} ms ({:.2}x); loss {:.6} / {:.6}, gradient norm {:.6} / {:.6} {}",
            1e3 * figure("eager_s"),
            1e3 * figure("replay_s"),
            figure("speedup"),
            figure("eager_loss"),
            figure("replay_loss"),
            figure("eager_grad_norm"),
            figure("replay_grad_norm"),
            step_graph["error"].as_str().unwrap_or(""),
        );
        eprintln!(
            "  whole step, gated on the device: eager {:.1} ms, CUDA graph replay {:.1} ms ({:.2}x) {}",
            1e3 * figure("eager_step_s"),
            1e3 * figure("replay_step_s"),
            figure("step_speedup"),
            step_graph["step_error"].as_str().unwrap_or(""),
        );
    }
    let graph = &line["ema_forward_graph"];
    if !graph.is_null() {
        eprintln!(
            "  EMA forward: eager {:.1} ms, CUDA graph replay {:.1} ms ({:.2}x), max |diff| {:.2e} {}",
            1e3 * graph["eager_s"].as_f64().unwrap_or(f64::NAN),
            1e3 * graph["replay_s"].as_f64().unwrap_or(f64::NAN),
            graph["speedup"].as_f64().unwrap_or(f64::NAN),
            graph["max_abs_diff_vs_eager"].as_f64().unwrap_or(f64::NAN),
            graph["error"].as_str().unwrap_or(""),
        );
    }
}

/// The time the step spends in its Gated DeltaNet layers, measured on one layer of the
/// backbone's shape alone (random weights, the step's `[B, T, D]` in the training dtype):
/// forward + backward (the online pass) plus a no-grad forward (the EMA pass), times the
/// number of linear-attention layers. Isolated, so it counts kernels, not their overlap.
fn gated_delta_net_time(
    config: &TrainConfig,
    batch: i64,
    tokens: i64,
    device: Device,
) -> anyhow::Result<serde_json::Value> {
    use sgwam_trainer::qwen3_5::config::LayerType;
    use sgwam_trainer::qwen3_5::gated_delta_net::GatedDeltaNet;
    use tch::{Kind, Tensor, nn};

    let backbone = config.model.backbone_config()?;
    let layers = backbone
        .layer_types()
        .iter()
        .filter(|t| **t == LayerType::LinearAttention)
        .count();
    let kind = match config.train.precision {
        Precision::Bf16 => Kind::BFloat16,
        Precision::Fp32 => Kind::Float,
    };
    let mut vs = nn::VarStore::new(device);
    let layer = GatedDeltaNet::new(vs.root() / "linear_attn", &backbone);
    vs.set_kind(kind);
    let width = backbone.text_config.hidden_size;
    let x = Tensor::randn([batch, tokens, width], (kind, device)).set_requires_grad(true);
    let time = |f: &dyn Fn()| {
        f();
        synchronize(device);
        let repeats = 5;
        let started = Instant::now();
        for _ in 0..repeats {
            f();
        }
        synchronize(device);
        started.elapsed().as_secs_f64() / repeats as f64
    };
    let train = time(&|| layer.forward(&x, None).sum(Kind::Float).backward());
    let ema = time(&|| {
        let _ = tch::no_grad(|| layer.forward(&x, None));
    });
    Ok(json!({
        "layers": layers,
        "forward_backward_s_per_layer": train,
        "no_grad_forward_s_per_layer": ema,
        "step_s": layers as f64 * (train + ema),
    }))
}

/// Losses of `steps` steps with no collective, again with none (run-to-run noise of the
/// kernels), and with a one-rank NCCL communicator, from the same seed and data.
fn nccl_check(
    config: &TrainConfig,
    batch: usize,
    steps: u64,
    device: Device,
) -> anyhow::Result<serde_json::Value> {
    let mut config = config.clone();
    config.train.batch_size = batch;
    let curve = |sync: Box<dyn sgwam_trainer::train::GradientSync>| -> anyhow::Result<Vec<f64>> {
        let source = default_source(&config, 0, 1)?;
        let mut trainer = Trainer::with_parts(config.clone(), device, source, sync)?;
        (0..steps)
            .map(|_| Ok(trainer.train_step()?.loss_total))
            .collect()
    };
    let plain = curve(Box::new(SingleProcess))?;
    let again = curve(Box::new(SingleProcess))?;
    let id = NcclUniqueId::new()?;
    let nccl = NcclCollective::init(&id, &NcclConfig::new(0, 1), device)?;
    let with_nccl = curve(Box::new(nccl))?;
    let max_diff = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f64, f64::max)
    };
    let line = json!({
        "bench": "nccl_one_rank_check",
        "batch": batch,
        "steps": steps,
        "losses_plain": plain,
        "losses_plain_again": again,
        "losses_nccl": with_nccl,
        "max_abs_diff_plain_vs_again": max_diff(&plain, &again),
        "max_abs_diff_plain_vs_nccl": max_diff(&plain, &with_nccl),
    });
    eprintln!(
        "NCCL one-rank check over {steps} steps: max |loss difference| {:.3e} (two runs without it: {:.3e})",
        line["max_abs_diff_plain_vs_nccl"]
            .as_f64()
            .unwrap_or(f64::NAN),
        line["max_abs_diff_plain_vs_again"]
            .as_f64()
            .unwrap_or(f64::NAN)
    );
    Ok(line)
}

/// The caching allocator's counters (None off CUDA), optionally restarting the peaks.
fn allocator_stats(device: Device, reset_peak: bool) -> Option<CudaMemoryStats> {
    let Device::Cuda(index) = device else {
        return None;
    };
    cuda_memory_stats(index, reset_peak).ok()
}

/// Bytes in use on the device (total − free), or null off CUDA.
fn device_memory_used(device: Device) -> Option<u64> {
    let Device::Cuda(_) = device else {
        return None;
    };
    // libtorch made its context current on this thread when it ran the steps.
    let (free, total) = cudarc::driver::result::mem_get_info().ok()?;
    Some((total - free) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_batch_search_doubles_then_bisects_to_within_an_eighth() {
        let search = largest_batch(16, 1024, |b| Ok(b <= 100)).unwrap();
        assert!(
            search.largest <= 100 && search.largest >= 100 - 100 / 8,
            "{search:?}"
        );
        let failure = search.first_failure.unwrap();
        assert!(failure > 100 && failure - search.largest <= search.largest / 8);
        assert_eq!(
            &search.tries[..4],
            &[(16, true), (32, true), (64, true), (128, false)]
        );
        // Everything up to the bound runs: no failure, the bound itself tried last.
        let all = largest_batch(16, 48, |_| Ok(true)).unwrap();
        assert_eq!((all.largest, all.first_failure), (48, None));
        assert_eq!(all.tries, vec![(16, true), (32, true), (48, true)]);
        // The start fails: the search goes down to the first that does, here none at all.
        let none = largest_batch(16, 1024, |_| Ok(false)).unwrap();
        assert_eq!((none.largest, none.first_failure), (0, Some(1)));
        let batches: Vec<usize> = none.tries.iter().map(|(b, _)| *b).collect();
        assert_eq!(batches, vec![16, 8, 4, 2, 1]);
        // An error that is not a lack of memory ends the search.
        assert!(largest_batch(16, 1024, |_| anyhow::bail!("broken")).is_err());
    }
}
