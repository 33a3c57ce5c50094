//! The loop's guarantees: it learns, it resumes exactly, and it refuses broken checkpoints.

use std::collections::HashMap;
use std::path::PathBuf;

use tch::{Device, Tensor};

use super::config::TrainConfig;
use super::metrics::MemorySink;
use super::trainer::{ONLINE_FILE, SampleSource, Trainer, default_source};
use crate::checkpoint::{CheckpointRoot, latest_valid, open_checkpoint, read_checkpoint};
use crate::sgwam::batch::TrainingSample;
use crate::train::grad_sync::SingleProcess;

/// The directory of a local checkpoint's `file://` URL.
fn local_dir(url: &str) -> PathBuf {
    PathBuf::from(url.strip_prefix("file://").expect("a local checkpoint"))
}

/// Always the same samples: for overfitting a fixed batch.
struct FixedSource(Vec<TrainingSample>);

impl SampleSource for FixedSource {
    fn next_batch(&mut self, _batch_size: usize) -> anyhow::Result<Vec<TrainingSample>> {
        Ok(self.0.clone())
    }
    fn cursor(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    fn restore(&mut self, _cursor: &serde_json::Value) -> anyhow::Result<()> {
        Ok(())
    }
}

fn small_config(steps: u64) -> TrainConfig {
    let mut config = TrainConfig::demo();
    config.train.total_steps = steps;
    config.train.batch_size = 2;
    config.optim.warmup_steps = 0;
    config.data = super::config::DataConfig::Synthetic {
        episodes: 8,
        image_size: 32,
        seed: 2,
    };
    config
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn all_state(trainer: &Trainer) -> HashMap<String, Tensor> {
    let mut state: HashMap<String, Tensor> = trainer
        .policy
        .variables()
        .into_iter()
        .map(|(n, t)| (format!("online.{n}"), t))
        .collect();
    for (name, t) in trainer.policy.ema_tensors().unwrap() {
        state.insert(format!("ema.{name}"), t);
    }
    for (name, t) in trainer.optimizer.state_tensors() {
        state.insert(format!("optimizer.{name}"), t);
    }
    state
}

#[test]
fn overfitting_a_fixed_batch_drives_every_loss_down() {
    let mut config = small_config(60);
    config.optim.lr_vlm = 1e-3;
    config.optim.lr_modules = 1e-3;
    config.optim.lr_action_expert = 1e-3;
    let samples = default_source(&config, 0, 1)
        .unwrap()
        .next_batch(2)
        .unwrap();
    let mut trainer = Trainer::with_parts(
        config,
        Device::Cpu,
        Box::new(FixedSource(samples)),
        Box::new(SingleProcess),
    )
    .unwrap();
    let mut sink = MemorySink::default();
    trainer.run(&mut sink, None, &mut super::NoHooks).unwrap();
    let mean = |f: &dyn Fn(&super::StepMetrics) -> f64, range: std::ops::Range<usize>| -> f64 {
        let n = range.len() as f64;
        sink.records[range].iter().map(f).sum::<f64>() / n
    };
    for (name, f) in [
        (
            "act",
            &(|m: &super::StepMetrics| m.loss_act) as &dyn Fn(&super::StepMetrics) -> f64,
        ),
        ("geo", &|m: &super::StepMetrics| m.loss_geo.unwrap()),
        ("pred", &|m: &super::StepMetrics| m.loss_pred.unwrap()),
        ("total", &|m: &super::StepMetrics| m.loss_total),
    ] {
        let first = mean(f, 0..5);
        let last = mean(f, 50..60);
        println!("L_{name}: first 5 steps {first:.4}, last 10 steps {last:.4}");
        assert!(last < 0.5 * first, "L_{name} went from {first} to {last}");
    }
}

#[test]
fn resuming_from_a_checkpoint_is_exact() {
    let root = scratch("resume");
    let config = small_config(6);
    let mut straight = Trainer::new(config.clone(), Device::Cpu).unwrap();
    straight
        .run(&mut MemorySink::default(), None, &mut super::NoHooks)
        .unwrap();

    let mut first_half_config = config.clone();
    first_half_config.train.total_steps = 3;
    let mut first = Trainer::new(config.clone(), Device::Cpu).unwrap();
    for _ in 0..3 {
        first.train_step().unwrap();
    }
    first
        .save_checkpoint(&CheckpointRoot::local(&root))
        .unwrap();
    drop(first);
    let mut resumed = Trainer::new(config, Device::Cpu).unwrap();
    resumed
        .resume(&latest_valid(&root).unwrap().expect("a checkpoint"))
        .unwrap();
    assert_eq!(resumed.step(), 3);
    resumed
        .run(&mut MemorySink::default(), None, &mut super::NoHooks)
        .unwrap();

    let expected = all_state(&straight);
    let actual = all_state(&resumed);
    assert_eq!(expected.len(), actual.len());
    for (name, tensor) in &expected {
        assert!(tensor.equal(&actual[name]), "{name} differs after resume");
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_corrupted_checkpoint_is_refused_and_latest_falls_back() {
    let root = scratch("corrupt");
    let mut trainer = Trainer::new(small_config(4), Device::Cpu).unwrap();
    trainer.train_step().unwrap();
    let older = trainer
        .save_checkpoint(&CheckpointRoot::local(&root))
        .unwrap();
    trainer.train_step().unwrap();
    let newer = trainer
        .save_checkpoint(&CheckpointRoot::local(&root))
        .unwrap();
    let (older, newer) = (local_dir(&older), local_dir(&newer));
    let file = newer.join(ONLINE_FILE);
    let mut bytes = std::fs::read(&file).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xFF;
    std::fs::write(&file, &bytes).unwrap();
    let err = read_checkpoint(&newer).unwrap_err().to_string();
    assert!(err.contains(ONLINE_FILE), "{err}");
    assert_eq!(latest_valid(&root).unwrap().unwrap().dir, older);
    // A truncated file is refused the same way.
    std::fs::write(&file, &bytes[..middle]).unwrap();
    assert!(
        read_checkpoint(&newer)
            .unwrap_err()
            .to_string()
            .contains(ONLINE_FILE)
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Wraps a source and makes the samples of chosen steps overflow: actions of 1e30 are finite
/// (the batch builder accepts them) but their squared error is infinite in fp32, which is how
/// a diverging run looks to the loop.
struct OverflowAt {
    inner: Box<dyn SampleSource>,
    steps: Vec<u64>,
    served: u64,
}

impl SampleSource for OverflowAt {
    fn next_batch(&mut self, batch_size: usize) -> anyhow::Result<Vec<TrainingSample>> {
        let mut samples = self.inner.next_batch(batch_size)?;
        self.served += 1;
        if self.steps.contains(&self.served) {
            for sample in &mut samples {
                sample.actions[0][0] = 1e30;
            }
        }
        Ok(samples)
    }
    fn cursor(&self) -> serde_json::Value {
        self.inner.cursor()
    }
    fn restore(&mut self, cursor: &serde_json::Value) -> anyhow::Result<()> {
        self.inner.restore(cursor)
    }
}

#[test]
fn non_finite_steps_are_skipped_counted_and_fail_the_run_past_the_limit() {
    let mut config = small_config(8);
    config.train.max_nonfinite_steps = 2;
    let source = OverflowAt {
        inner: default_source(&config, 0, 1).unwrap(),
        steps: vec![2, 4, 6],
        served: 0,
    };
    let mut trainer = Trainer::with_parts(
        config,
        Device::Cpu,
        Box::new(source),
        Box::new(SingleProcess),
    )
    .unwrap();
    let first = trainer.train_step().unwrap();
    assert!(!first.skipped && first.loss_total.is_finite());
    let before = all_state(&trainer);
    let skipped = trainer.train_step().unwrap();
    assert!(skipped.skipped, "step 2 overflows");
    assert!(!skipped.loss_total.is_finite());
    assert_eq!(skipped.skipped_steps, 1);
    // A skipped step changes no parameter, EMA copy or optimizer moment.
    let after = all_state(&trainer);
    for (name, tensor) in &before {
        assert!(
            tensor.equal(&after[name]),
            "{name} changed on a skipped step"
        );
    }
    assert_eq!(
        trainer.step(),
        2,
        "a skipped step still advances the step count"
    );
    assert!(!trainer.train_step().unwrap().skipped);
    assert_eq!(trainer.train_step().unwrap().skipped_steps, 2);
    assert!(!trainer.train_step().unwrap().skipped);
    let err = trainer.train_step().unwrap_err().to_string();
    assert!(
        err.contains("3 steps had a non-finite loss or gradient")
            && err.contains("train.max_nonfinite_steps = 2"),
        "{err}"
    );
}

#[test]
fn retention_keeps_the_latest_and_the_best_checkpoints() {
    use crate::checkpoint::{KeepBest, MetricGoal, RetentionPolicy, list_checkpoints};
    let root = scratch("retention");
    let mut config = small_config(6);
    config.train.checkpoint_every = 1;
    config.train.checkpoint_retention = RetentionPolicy {
        keep_last: 2,
        keep_best: Some(KeepBest {
            metric: "loss/total".into(),
            goal: MetricGoal::Minimize,
            count: 1,
        }),
    };
    let mut trainer = Trainer::new(config, Device::Cpu).unwrap();
    let mut sink = MemorySink::default();
    let mut hooks = RetiredSteps::default();
    trainer
        .run(&mut sink, Some(&CheckpointRoot::local(&root)), &mut hooks)
        .unwrap();
    let best = sink
        .records
        .iter()
        .min_by(|a, b| a.loss_total.total_cmp(&b.loss_total))
        .unwrap()
        .step;
    let mut expected = vec![best, 5, 6];
    expected.sort_unstable();
    expected.dedup();
    let kept: Vec<u64> = list_checkpoints(&root)
        .unwrap()
        .into_iter()
        .map(|(step, _)| step)
        .collect();
    assert_eq!(kept, expected, "best step by loss/total is {best}");
    // The hooks heard of every checkpoint and of each deletion, so a listing built from
    // them (the coordinator's) holds exactly what is on disk.
    assert_eq!(hooks.written, [1, 2, 3, 4, 5, 6]);
    let mut listed = hooks.written.clone();
    listed.retain(|step| !hooks.retired.contains(step));
    assert_eq!(listed, expected);
    // Nothing hidden is left behind, and every survivor is valid.
    let names: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), kept.len(), "{names:?}");
    for (_, dir) in list_checkpoints(&root).unwrap() {
        read_checkpoint(&dir).unwrap();
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// Hooks that record every checkpoint written and every step retired.
#[derive(Default)]
struct RetiredSteps {
    written: Vec<u64>,
    retired: Vec<u64>,
}

impl super::RunHooks for RetiredSteps {
    fn on_checkpoint(
        &mut self,
        step: u64,
        _url: &str,
        _metrics: &crate::train::StepMetrics,
        retired: &[u64],
    ) -> anyhow::Result<()> {
        self.written.push(step);
        self.retired.extend_from_slice(retired);
        Ok(())
    }
}

#[test]
fn a_bad_retention_policy_names_its_field() {
    let mut config = small_config(2);
    config.train.checkpoint_retention.keep_best = Some(crate::checkpoint::KeepBest {
        metric: "loss/total".into(),
        goal: crate::checkpoint::MetricGoal::Minimize,
        count: 0,
    });
    let err = config.validate().unwrap_err().to_string();
    assert!(
        err.contains("train.checkpoint_retention.keep_best.count"),
        "{err}"
    );
}

#[test]
fn bf16_training_follows_fp32_and_resumes_exactly() {
    use super::config::Precision;
    let root = scratch("bf16");
    let fp32 = small_config(4);
    let mut bf16 = fp32.clone();
    bf16.train.precision = Precision::Bf16;

    let mut reference = Trainer::new(fp32, Device::Cpu).unwrap();
    let mut straight = Trainer::new(bf16.clone(), Device::Cpu).unwrap();
    let (a, b) = (
        reference.train_step().unwrap(),
        straight.train_step().unwrap(),
    );
    // Same initial fp32 weights rounded to bf16, same data and noise: the first losses
    // differ by bf16 rounding only.
    for (name, x, y) in [
        ("act", a.loss_act, b.loss_act),
        ("geo", a.loss_geo.unwrap(), b.loss_geo.unwrap()),
        ("pred", a.loss_pred.unwrap(), b.loss_pred.unwrap()),
    ] {
        let relative = (x - y).abs() / x.abs().max(1e-6);
        println!("L_{name}: fp32 {x:.6}, bf16 {y:.6}, relative difference {relative:.2e}");
        assert!(relative < 5e-2, "L_{name}: fp32 {x} vs bf16 {y}");
    }
    for (name, tensor) in straight.policy.variables() {
        assert_eq!(tensor.kind(), tch::Kind::BFloat16, "{name}");
    }
    for (name, tensor) in straight.policy.ema_tensors().unwrap() {
        assert_eq!(tensor.kind(), tch::Kind::Float, "EMA master {name}");
    }
    straight.train_step().unwrap();
    straight
        .save_checkpoint(&CheckpointRoot::local(&root))
        .unwrap();
    for _ in 0..2 {
        straight.train_step().unwrap();
    }

    let mut resumed = Trainer::new(bf16, Device::Cpu).unwrap();
    resumed
        .resume(&latest_valid(&root).unwrap().expect("a checkpoint"))
        .unwrap();
    for _ in 0..2 {
        resumed.train_step().unwrap();
    }
    let expected = all_state(&straight);
    let actual = all_state(&resumed);
    assert_eq!(expected.len(), actual.len());
    for (name, tensor) in &expected {
        assert!(
            tensor.equal(&actual[name]),
            "{name} differs after a bf16 resume"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn the_fused_optimizer_trains_through_flat_gradient_buffers_as_the_per_parameter_one() {
    use super::config::Precision;
    use sgwam_config::adamw::AdamWImplementation;
    let root = scratch("fused");
    let mut per_parameter = small_config(4);
    per_parameter.train.precision = Precision::Bf16;
    let mut fused = per_parameter.clone();
    fused.optim.adamw.implementation = AdamWImplementation::Fused;

    let mut reference = Trainer::new(per_parameter, Device::Cpu).unwrap();
    let mut straight = Trainer::new(fused.clone(), Device::Cpu).unwrap();
    for step in 0..3 {
        let (a, b) = (
            reference.train_step().unwrap(),
            straight.train_step().unwrap(),
        );
        let relative = (a.loss_total - b.loss_total).abs() / a.loss_total.abs();
        println!(
            "step {step}: per-parameter {}, fused {}",
            a.loss_total, b.loss_total
        );
        assert!(relative < 1e-3, "step {step}: {a:?} vs {b:?}");
        if step == 0 {
            straight
                .save_checkpoint(&CheckpointRoot::local(&root))
                .unwrap();
        }
    }
    // bf16 and fp32 parameters: a buffer each, holding every gradient.
    assert!(straight.optimizer.flat_gradient_buffers() >= 1);
    let in_buffers: i64 = straight
        .optimizer
        .gradients()
        .unwrap()
        .iter()
        .map(|g| g.numel() as i64)
        .sum();
    let all: i64 = straight.optimizer.params().map(|p| p.numel() as i64).sum();
    assert_eq!(in_buffers, all);
    let (ours, theirs) = (all_state(&straight), all_state(&reference));
    for (name, master) in theirs
        .iter()
        .filter(|(n, _)| n.starts_with("optimizer.master."))
    {
        let diff = (master - &ours[name]).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "{name} differs by {diff}");
    }

    // Resuming a fused run rebuilds its buffers and continues bit for bit.
    let mut resumed = Trainer::new(fused, Device::Cpu).unwrap();
    resumed
        .resume(&latest_valid(&root).unwrap().expect("a checkpoint"))
        .unwrap();
    for _ in 0..2 {
        resumed.train_step().unwrap();
    }
    let (expected, actual) = (all_state(&straight), all_state(&resumed));
    for (name, tensor) in &expected {
        assert!(
            tensor.equal(&actual[name]),
            "{name} differs after a fused resume"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn the_probe_scores_what_training_scores_and_each_swap_reaches_the_model() {
    use super::probe::{ConditioningProbe, Swap};
    use super::trainer::checkpoint_batch_builder;

    let config = small_config(2);
    let dir = scratch("probe");
    let mut trainer = Trainer::new(config.clone(), Device::Cpu).unwrap();
    trainer.train_step().unwrap();
    trainer.train_step().unwrap();
    let checkpoint = open_checkpoint(
        &trainer
            .save_checkpoint(&CheckpointRoot::local(&dir))
            .unwrap(),
    )
    .unwrap();
    let samples = default_source(&config, 0, 1)
        .unwrap()
        .next_batch(4)
        .unwrap();
    assert_eq!(samples.len(), 4);
    assert!(
        samples
            .windows(2)
            .any(|pair| pair[0].instruction != pair[1].instruction),
        "the generated episodes' instructions differ"
    );

    let mut probe = ConditioningProbe::new(
        &checkpoint,
        Box::new(FixedSource(samples.clone())),
        samples.len(),
        Device::Cpu,
    )
    .unwrap();
    let report = probe.run(2).unwrap();
    assert_eq!((report.batches, report.samples), (2, 8));
    // The recorded condition is the trained policy's own loss on those samples.
    let policy = trainer.policy.expect_sgwam();
    let batch = checkpoint_batch_builder(&checkpoint, &config, policy)
        .unwrap()
        .build(&samples, Device::Cpu)
        .unwrap();
    let losses = tch::no_grad(|| policy.losses(&batch)).unwrap();
    let recorded = report.row(Swap::None);
    assert!((recorded.act.mean - losses.act.double_value(&[])).abs() < 1e-6);
    assert!(
        (recorded.geo.as_ref().unwrap().mean - losses.geo.unwrap().double_value(&[])).abs() < 1e-6
    );
    assert!(
        (recorded.pred.as_ref().unwrap().mean - losses.pred.unwrap().double_value(&[])).abs()
            < 1e-6
    );
    assert_eq!(
        recorded.act.stderr, 0.0,
        "the same batch twice scores the same"
    );
    assert_eq!(recorded.act.change, None);
    // Each swap reaches the model.
    for swap in [Swap::Images, Swap::Instruction] {
        let (change, _) = report.row(swap).act.change.unwrap();
        assert!(
            change.abs() > 1e-6,
            "{swap:?} left the action loss unchanged"
        );
    }

    // Where every sample has the same instruction, swapping it changes nothing at all.
    let same: Vec<TrainingSample> = samples
        .iter()
        .map(|sample| TrainingSample {
            instruction: samples[0].instruction.clone(),
            ..sample.clone()
        })
        .collect();
    let mut probe = ConditioningProbe::new(
        &checkpoint,
        Box::new(FixedSource(same.clone())),
        4,
        Device::Cpu,
    )
    .unwrap();
    let report = probe.run(1).unwrap();
    assert_eq!(report.same_instruction_donors, 4);
    assert_eq!(report.row(Swap::Instruction).act.change, Some((0.0, 0.0)));
    // The sampled chunks start from the same noise in every condition, so the unchanged
    // input samples the same chunk, and a second probe samples what the first did.
    assert_eq!(
        report.row(Swap::Instruction).chunk_error.change,
        Some((0.0, 0.0))
    );
    let chunk_error = report.row(Swap::None).chunk_error.mean;
    assert!(
        chunk_error.is_finite() && chunk_error > 0.0,
        "{chunk_error}"
    );
    assert!(report.constant_chunk_error.mean > 0.0);
    // Per action dimension, averaging to the overall error.
    assert_eq!(report.chunk_error_by_dim.len(), 7);
    assert_eq!(report.constant_chunk_error_by_dim.len(), 7);
    let by_dim_mean = report.chunk_error_by_dim.iter().sum::<f64>() / 7.0;
    assert!(
        (by_dim_mean - chunk_error).abs() < 1e-9,
        "{by_dim_mean} vs {chunk_error}"
    );
    let again = ConditioningProbe::new(
        &checkpoint,
        Box::new(FixedSource(same.clone())),
        4,
        Device::Cpu,
    )
    .unwrap()
    .run(1)
    .unwrap();
    assert_eq!(again.row(Swap::None).chunk_error.mean, chunk_error);
    assert!(report.table().contains("| instruction swapped | "));
    assert!(report.table().contains("sampled chunk error"));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_tokenizer_trained_on_the_instructions_is_used_and_kept_in_every_checkpoint() {
    use super::generated::GeneratedSource;
    use super::trainer::checkpoint_tokenizer;
    use crate::serving::{PolicyInput, ServedPolicy};
    use crate::sgwam::config::TokenizerConfig;

    let mut config = small_config(1);
    config.model.backbone.tokenizer = TokenizerConfig::Bpe { vocab_size: 512 };
    let dir = scratch("bpe-tokenizer");
    let mut trainer = Trainer::new(config.clone(), Device::Cpu).unwrap();
    // The embedding table is the tokenizer's width, not the byte tokenizer's 320.
    assert_eq!(
        trainer
            .policy
            .expect_sgwam()
            .backbone
            .text_config
            .vocab_size,
        512
    );
    trainer.train_step().unwrap();
    let url = trainer
        .save_checkpoint(&CheckpointRoot::local(&dir))
        .unwrap();
    let checkpoint = open_checkpoint(&url).unwrap();
    assert!(checkpoint.has_file(super::trainer::TOKENIZER_FILE));
    let tokenizer = checkpoint_tokenizer(&checkpoint, &config).unwrap();
    for instruction in GeneratedSource::instructions() {
        let ids = tokenizer.encode(&instruction).unwrap();
        assert_eq!(ids.len(), instruction.split(' ').count(), "{instruction}");
        assert!(ids.iter().all(|&id| (320..512).contains(&id)), "{ids:?}");
    }
    // A resumed run trains the same tokenizer, so its checkpoints agree.
    let mut resumed = Trainer::new(config.clone(), Device::Cpu).unwrap();
    resumed.resume(&checkpoint).unwrap();
    let again = open_checkpoint(
        &resumed
            .save_checkpoint(&CheckpointRoot::local(dir.join("again")))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(
        std::fs::read(again.file_path(super::trainer::TOKENIZER_FILE).unwrap()).unwrap(),
        std::fs::read(
            checkpoint
                .file_path(super::trainer::TOKENIZER_FILE)
                .unwrap()
        )
        .unwrap()
    );
    // Serving reads it.
    let served = ServedPolicy::load(&url, Device::Cpu, None).unwrap();
    let sample = default_source(&config, 0, 1)
        .unwrap()
        .next_batch(1)
        .unwrap()
        .remove(0);
    let view = |image: &crate::preprocess::RgbImage| sgwam_dataset::RgbImage {
        height: image.height as u32,
        width: image.width as u32,
        data: image.pixels.clone(),
    };
    let input = PolicyInput {
        images: vec![view(&sample.main_image), view(&sample.wrist_image)],
        instruction: sample.instruction.clone(),
        state: Vec::new(),
    };
    assert_eq!(served.predict(&[input]).unwrap().len(), 1);
    // A policy folder without the file is refused rather than served with bytes.
    let err = super::trainer::preset_tokenizer(&config.model, "exported/")
        .err()
        .expect("refused");
    assert!(
        err.to_string()
            .contains("exported/ was trained with its own tokenizer"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_maps_its_outputs_to_actions_without_the_training_store() {
    use crate::serving::{PolicyInput, ServedPolicy};
    use sgwam_dataset::synth::{SynthConfig, write_synthetic_store};

    let dir = scratch("normalizer");
    let store = dir.join("store");
    let store_url = store.to_str().unwrap().to_owned();
    let synth = SynthConfig {
        episodes: 2,
        image_size: 16,
        threads: 1,
        ..Default::default()
    };
    write_synthetic_store(&store_url, &synth, |_| {}).unwrap();
    let mut config: TrainConfig = serde_yaml::from_str(
        &std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../examples/ladder/state_mlp.yaml"),
        )
        .unwrap(),
    )
    .unwrap();
    config.model.baseline.hidden = 32;
    config.train.batch_size = 4;
    config.train.total_steps = 2;
    config.optim.warmup_steps = 1;
    if let super::config::DataConfig::Store { url, threads, .. } = &mut config.data {
        *url = store_url.clone();
        *threads = 1;
    }
    let mut trainer = Trainer::new(config, Device::Cpu).unwrap();
    trainer.train_step().unwrap();
    let url = trainer
        .save_checkpoint(&CheckpointRoot::local(dir.join("run")))
        .unwrap();
    assert!(
        open_checkpoint(&url)
            .unwrap()
            .has_file(super::trainer::NORMALIZER_FILE)
    );

    let sim = sgwam_dataset::sim::TabletopSim::new(
        sgwam_dataset::sim::SimConfig {
            image_size: 16,
            max_steps: 10,
            ..sgwam_dataset::sim::SimConfig::default()
        },
        sgwam_dataset::sim::Suite::Spatial.task(0),
        3,
    );
    let observation = sim.observe();
    let mut state = observation.state.clone();
    state.extend(sim.privileged_state());
    let input = PolicyInput {
        images: vec![observation.main, observation.wrist],
        instruction: sim.instruction().to_string(),
        state,
    };
    let with_store = ServedPolicy::load(&url, Device::Cpu, Some(&store_url))
        .unwrap()
        .predict(std::slice::from_ref(&input))
        .unwrap();
    std::fs::remove_dir_all(&store).unwrap();
    let without = ServedPolicy::load(&url, Device::Cpu, None)
        .unwrap()
        .predict(std::slice::from_ref(&input))
        .unwrap();
    assert_eq!(without, with_store);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Stops the run after step `at`.
struct StopAt(u64);

impl super::RunHooks for StopAt {
    fn on_step(&mut self, metrics: &super::StepMetrics) -> super::StepControl {
        if metrics.step == self.at() {
            super::StepControl::Stop
        } else {
            super::StepControl::Continue
        }
    }
}

impl StopAt {
    fn at(&self) -> u64 {
        self.0
    }
}

#[test]
fn the_step_decided_on_the_device_trains_as_the_host_step_and_resumes_exactly() {
    use super::StepExecution;
    use super::trainer::RunOutcome;
    use sgwam_config::adamw::AdamWImplementation;

    let mut config = small_config(6);
    config.optim.adamw.implementation = AdamWImplementation::Fused;
    config.train.checkpoint_every = 3;
    // Step 2 overflows (counted from the run's first step, so not after a resume).
    let trainer_with = |execution: StepExecution, overflow: Vec<u64>| {
        let source = OverflowAt {
            inner: default_source(&config, 0, 1).unwrap(),
            steps: overflow,
            served: 0,
        };
        let mut trainer = Trainer::with_parts(
            config.clone(),
            Device::Cpu,
            Box::new(source),
            Box::new(SingleProcess),
        )
        .unwrap();
        trainer.set_step_execution(execution).unwrap();
        trainer
    };
    let trainer = |execution: StepExecution| trainer_with(execution, vec![2]);
    let run = |execution: StepExecution, root: &PathBuf| {
        let mut trainer = trainer(execution);
        let mut sink = MemorySink::default();
        let root = CheckpointRoot::local(root);
        let outcome = trainer.run(&mut sink, Some(&root), &mut super::NoHooks);
        assert_eq!(outcome.unwrap(), RunOutcome::Completed);
        (trainer, sink.records)
    };
    let (host_root, device_root) = (scratch("host-step"), scratch("device-step"));
    let (host, host_records) = run(StepExecution::Host, &host_root);
    let (device, device_records) = run(StepExecution::Device, &device_root);

    // Step by step the same losses, the same skipped step, the same rates.
    assert_eq!(host_records.len(), 6);
    assert_eq!(device_records.len(), 6);
    for (a, b) in host_records.iter().zip(&device_records) {
        assert_eq!(
            (a.step, a.skipped, a.skipped_steps),
            (b.step, b.skipped, b.skipped_steps)
        );
        assert_eq!(a.lr, b.lr);
        if a.skipped {
            assert!(!b.loss_total.is_finite(), "step {}: {b:?}", b.step);
            continue;
        }
        // The gated kernel reads its rate as float32: rounding that this small model's
        // clipped, chaotic first steps grow from 0 (step 1) to about 1e-4 by step 6.
        let relative = (a.loss_total - b.loss_total).abs() / a.loss_total.abs();
        let tolerance = if a.step == 1 { 0.0 } else { 1e-3 };
        assert!(
            relative <= tolerance,
            "step {}: {a:?} against {b:?}",
            a.step
        );
    }
    assert!(host_records[1].skipped, "step 2 overflows");
    assert_eq!(host.optimizer.step_count(), 5);
    assert_eq!(device.optimizer.step_count(), 5);
    // And the same state, to that rounding.
    let (expected, actual) = (all_state(&host), all_state(&device));
    assert_eq!(expected.len(), actual.len());
    for (name, tensor) in &expected {
        let diff = crate::test_support::max_abs_diff(tensor, &actual[name]);
        assert!(diff < 1e-3, "{name} differs by {diff}");
    }
    // The step the device skipped changed nothing at all: parameters, EMA, moments, counts.
    let mut stepped = trainer(StepExecution::Device);
    stepped.train_step().unwrap();
    let before = all_state(&stepped);
    assert!(stepped.train_step().unwrap().skipped);
    let after = all_state(&stepped);
    for (name, tensor) in &before {
        assert!(
            tensor.equal(&after[name]),
            "{name} changed on a skipped step"
        );
    }
    assert_eq!(stepped.optimizer.step_count(), 1);

    // The checkpoint at step 3 holds the state after step 3, not after the step queued
    // behind it: resumed there, the device run ends where the straight one did.
    let at_three = device_root.join(crate::checkpoint::step_dir_name(3));
    let mut resumed = trainer_with(StepExecution::Device, vec![]);
    resumed
        .resume(&read_checkpoint(&at_three).unwrap())
        .unwrap();
    assert_eq!(resumed.step(), 3);
    resumed
        .run(&mut MemorySink::default(), None, &mut super::NoHooks)
        .unwrap();
    let (straight, resumed) = (all_state(&device), all_state(&resumed));
    for (name, tensor) in &straight {
        assert!(tensor.equal(&resumed[name]), "{name} differs after resume");
    }

    // Asked to stop after step 4, the host stops there and the device after the step in
    // flight.
    for (execution, stopped) in [(StepExecution::Host, 4), (StepExecution::Device, 5)] {
        let mut trainer = trainer(execution);
        let mut sink = MemorySink::default();
        let outcome = trainer.run(&mut sink, None, &mut StopAt(4)).unwrap();
        assert_eq!(outcome, RunOutcome::Stopped { step: stopped });
        assert_eq!(sink.records.len() as u64, stopped);
        assert_eq!(trainer.state().optimizer_steps, stopped - 1);
    }
    // Asked to stop after step 5, the device ends after step 6, which a checkpoint is due at:
    // it is written.
    let stop_root = scratch("device-stop");
    let mut stopped = trainer(StepExecution::Device);
    let outcome = stopped.run(
        &mut MemorySink::default(),
        Some(&CheckpointRoot::local(&stop_root)),
        &mut StopAt(5),
    );
    assert_eq!(outcome.unwrap(), RunOutcome::Stopped { step: 6 });
    assert_eq!(latest_valid(&stop_root).unwrap().unwrap().step, 6);
    for root in [host_root, device_root, stop_root] {
        let _ = std::fs::remove_dir_all(&root);
    }
}

#[test]
fn a_captured_step_is_refused_off_cuda_and_a_device_step_needs_the_fused_optimizer() {
    use super::StepExecution;
    let mut config = small_config(2);
    config.train.step_execution = super::StepExecution::CudaGraph;
    let err = Trainer::new(config.clone(), Device::Cpu)
        .err()
        .expect("no CUDA graph on a CPU")
        .to_string();
    assert!(
        err.contains("cuda_graph") && err.contains("CUDA device"),
        "{err}"
    );
    config.train.step_execution = super::StepExecution::Host;
    let mut trainer = Trainer::new(config, Device::Cpu).unwrap();
    // On a CPU `auto` is the per-parameter AdamW.
    let err = trainer
        .set_step_execution(StepExecution::Device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("optim.adamw.implementation"), "{err}");
    assert_eq!(trainer.step_execution(), StepExecution::Host);
}
