//! How fast the host builds a config's training batches: the loader's samples (shard reads,
//! decoding, assembly, augmentation, teacher features) on one thread, then the batch builder
//! (tokens, layout, pixels as a GPU run sends them: bytes, patchified on the card) on
//! BUILDERS threads at once, as the training loop's `train.prefetch_batches` builders run.
//!
//!   cargo run --release -p sgwam-trainer --example data_bench -- \
//!       CONFIG BATCHES BUILDERS [PATH=VALUE ...]
//!
//! Each builder runs libtorch's operators on one thread, as the pipeline's builders do;
//! BUILDER_THREADS=N gives each N instead (N = the cores is libtorch's default), to tell the
//! builders' own cost from their contention for the cores.

use std::time::Instant;

use anyhow::Context;
use sgwam_trainer::preprocess::{ImageProcessorConfig, PixelStage};
use sgwam_trainer::qwen3_5::layout::LayoutSpec;
use sgwam_trainer::sgwam::SgWamPolicy;
use sgwam_trainer::sgwam::batch::BatchBuilder;
use sgwam_trainer::train::TrainConfig;
use sgwam_trainer::train::config::DataConfig;
use sgwam_trainer::train::trainer::{default_source, training_tokenizer};
use tch::Device;

const USAGE: &str = "usage: data_bench CONFIG BATCHES BUILDERS [PATH=VALUE ...]";

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let config = args.next().context(USAGE)?;
    let batches: usize = args.next().context(USAGE)?.parse().context("BATCHES")?;
    let builders: usize = args.next().context(USAGE)?.parse().context("BUILDERS")?;
    let overrides: Vec<(String, String)> = args
        .map(|pair| {
            let (path, value) = pair.split_once('=').context("PATH=VALUE")?;
            Ok((path.to_string(), value.to_string()))
        })
        .collect::<anyhow::Result<_>>()?;
    let config = TrainConfig::from_file_with_overrides(config.as_ref(), &overrides)?;
    let builder_threads: usize = match std::env::var("BUILDER_THREADS") {
        Ok(threads) => threads.parse().context("BUILDER_THREADS")?,
        Err(_) => 1,
    };
    let mut source = default_source(&config, 0, 1)?;
    let policy = SgWamPolicy::new(&config.model, Device::Cpu)?;
    let (tokenizer, _) = training_tokenizer(&config, source.as_ref())?;
    let builder = BatchBuilder {
        tokenizer,
        image_config: ImageProcessorConfig::default(),
        image_token_id: policy.backbone.image_token_id,
        layout: LayoutSpec::of(&policy.backbone),
        teacher_dim: config.model.geometry.teacher_dim,
        pixel_stage: PixelStage::Device,
        pad_tokens_to_multiple: config.train.pad_tokens_to_multiple,
    };
    let batch_size = config.train.batch_size;
    // One untimed batch: the shards' first reads and the caches.
    builder.build(&source.next_batch(batch_size)?, Device::Cpu)?;
    let total = batches * builders;
    let started = Instant::now();
    let loaded = (0..total)
        .map(|_| source.next_batch(batch_size))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let loading = started.elapsed().as_secs_f64();
    let started = Instant::now();
    std::thread::scope(|scope| {
        let workers: Vec<_> = loaded
            .chunks(batches)
            .map(|mine| {
                let builder = &builder;
                scope.spawn(move || {
                    sgwam_trainer::aten_ext::intra_op_threads_here(builder_threads);
                    mine.iter()
                        .try_for_each(|samples| builder.build(samples, Device::Cpu).map(|_| ()))
                })
            })
            .collect();
        workers
            .into_iter()
            .try_for_each(|worker| worker.join().expect("a builder panicked"))
    })?;
    let building = started.elapsed().as_secs_f64();
    let samples = (total * batch_size) as f64;
    println!(
        "batch {batch_size}, {total} batches: loader {:.0} samples/s ({} decoding threads), \
         {builders} builders of {builder_threads} libtorch threads {:.0} samples/s together",
        samples / loading,
        match &config.data {
            DataConfig::Store { threads, .. } => *threads,
            DataConfig::Synthetic { .. } => 0,
        },
        samples / building,
    );
    Ok(())
}
