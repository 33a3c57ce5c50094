//! The training loop, in the order a reader expects (nanoGPT style):
//! batch → losses → backward → all-reduce → clip → step → EMA → metrics → checkpoint.
//!
//! Randomness (flow noise, τ) is re-seeded at every step from `(seed, step, rank)`, so the
//! RNG state is a function of the step and an exact resume needs only the step number.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use super::config::{DataConfig, DynamicsTokenGroup, Precision, StepExecution, TrainConfig};
use super::device_step::{
    PendingValues, StepGraphs, StepSettings, ValuesLayout, device_step, pack_values,
};
use super::flops::BatchShape;
use super::generated::{GeneratedSource, GeneratedSourceConfig};
use super::grad_sync::{GradientSync, SingleProcess};
use super::metrics::{MetricsSink, StepMetrics};
use super::model::{ModelBatch, ModelBatchBuilder, Policy};
use super::phases::PhaseTimer;
use super::prefetch::DataPipeline;
use super::store_source::StoreSource;
use crate::baselines::{BaselineBatchBuilder, BaselinePolicy, PolicyKind};
use crate::checkpoint::{Checkpoint, CheckpointRoot};
use crate::optim::adamw::AdamWImplementation;
use crate::optim::{AdamW, GradNorm, LrSchedule, ParamGroup, clip_grad_norm_on_device};
use crate::preprocess::{ImageProcessorConfig, PixelStage, QwenTokenizer, bpe, smart_resize};
use crate::qwen3_5::Qwen3_5Config;
use crate::qwen3_5::checkpointing::Recompute;
use crate::qwen3_5::layout::LayoutSpec;
use crate::sgwam::batch::{BatchBuilder, TrainingSample};
use crate::sgwam::config::TokenizerConfig;
use crate::sgwam::policy::{ACTION_EXPERT, DYNAMICS_TOKENS, VLM};
use crate::sgwam::{Losses, SgWamPolicy, TrainingBatch};

/// Checkpoint file names.
pub const ONLINE_FILE: &str = "online.safetensors";
pub const EMA_FILE: &str = "ema.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "trainer_state.json";
pub const CONFIG_FILE: &str = "config.json";
/// The VLM's architecture (SG-WAM), so a checkpoint builds its model without the backbone's
/// original folder.
pub const BACKBONE_CONFIG_FILE: &str = "backbone_config.json";
/// The pretrained backbone's tokenizer, copied unchanged (absent for the byte-level one of
/// the small presets, which is embedded).
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// The action (and state) normaliser training used, so that a checkpoint maps its outputs
/// to actions without the training store.
pub const NORMALIZER_FILE: &str = "normalizer.json";

/// A source of training samples whose position can be saved and restored exactly. `Send`,
/// so that it can read ahead on the prefetch thread ([`super::prefetch`]).
pub trait SampleSource: Send {
    fn next_batch(&mut self, batch_size: usize) -> anyhow::Result<Vec<TrainingSample>>;
    fn cursor(&self) -> serde_json::Value;
    fn restore(&mut self, cursor: &serde_json::Value) -> anyhow::Result<()>;
    /// Every instruction the source can yield, which a trained tokenizer learns from
    /// (`model.backbone.tokenizer: {kind: bpe}`).
    /// The normaliser the source's actions (and states) were mapped with, if any.
    fn normalizer(&self) -> Option<sgwam_dataset::Normalizer> {
        None
    }

    fn instructions(&self) -> anyhow::Result<Vec<String>> {
        anyhow::bail!(
            "this data source does not list its instructions, which \
             model.backbone.tokenizer: {{kind: bpe}} trains on"
        )
    }
}

impl SampleSource for GeneratedSource {
    fn next_batch(&mut self, batch_size: usize) -> anyhow::Result<Vec<TrainingSample>> {
        Ok(GeneratedSource::next_batch(self, batch_size))
    }

    fn cursor(&self) -> serde_json::Value {
        serde_json::to_value(self.cursor).expect("a cursor serializes")
    }

    fn restore(&mut self, cursor: &serde_json::Value) -> anyhow::Result<()> {
        self.cursor =
            serde_json::from_value(cursor.clone()).context("restoring the data cursor")?;
        Ok(())
    }

    fn instructions(&self) -> anyhow::Result<Vec<String>> {
        Ok(GeneratedSource::instructions())
    }
}

/// What a [`RunHooks::on_step`] wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepControl {
    Continue,
    /// End the run after this step (cancellation, early stopping).
    Stop,
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOutcome {
    Completed,
    Stopped { step: u64 },
}

/// Callbacks of [`Trainer::run`]: progress bars, cancellation, checkpoint reports.
pub trait RunHooks {
    fn on_step(&mut self, _metrics: &StepMetrics) -> StepControl {
        StepControl::Continue
    }

    /// A checkpoint was committed at `url` (`file://…` for a local root); `retired` are the
    /// steps whose checkpoints retention then deleted.
    fn on_checkpoint(
        &mut self,
        _step: u64,
        _url: &str,
        _metrics: &StepMetrics,
        _retired: &[u64],
    ) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Hooks that do nothing.
pub struct NoHooks;

impl RunHooks for NoHooks {}

/// What a checkpoint records besides tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub step: u64,
    pub skipped_steps: u64,
    pub optimizer_steps: u64,
    pub seed: i64,
    pub data_cursor: serde_json::Value,
    /// The last step's metrics (for "best by metric" retention and for humans).
    pub last_metrics: Option<StepMetrics>,
}

pub struct Trainer {
    pub config: TrainConfig,
    pub policy: Policy,
    pub optimizer: AdamW,
    schedule: LrSchedule,
    data: DataPipeline,
    sync: Box<dyn GradientSync>,
    step: u64,
    skipped_steps: u64,
    last_metrics: Option<StepMetrics>,
    /// Set by the benchmark: times each phase of every step (synchronising the device).
    pub phases: Option<PhaseTimer>,
    /// The shape of the last step's batch (for FLOP counts).
    pub last_batch_shape: Option<BatchShape>,
    /// The `tokenizer.json` trained on the data's instructions, which every checkpoint keeps.
    trained_tokenizer: Option<String>,
    /// The data's normaliser, which every checkpoint keeps.
    normalizer: Option<sgwam_dataset::Normalizer>,
    /// Where a step's skip is decided and when its values are read.
    execution: StepExecution,
    /// The step's CUDA graphs, with `train.step_execution: cuda_graph`.
    graphs: Option<StepGraphs>,
    /// When the last step was finished (for its throughput).
    last_finished: Option<Instant>,
}

/// A step queued on the device whose values are not read yet.
pub struct LaunchedStep {
    /// Its number (1-based, as [`StepMetrics::step`]).
    step: u64,
    samples: usize,
    started: Instant,
    /// How long queuing it took (the whole step where the device runs in the host's time,
    /// as a CPU does).
    queuing: std::time::Duration,
    lr: BTreeMap<String, f64>,
    values: LaunchedValues,
}

enum LaunchedValues {
    /// Read at the step's end, the skip already applied.
    Read { values: StepValues, skipped: bool },
    /// On their way to the host; found_inf says whether the device skipped the step.
    Pending(PendingValues),
}

impl Trainer {
    /// A trainer on one process with the configured data source.
    pub fn new(config: TrainConfig, device: Device) -> anyhow::Result<Self> {
        let source = default_source(&config, 0, 1)?;
        Self::with_parts(config, device, source, Box::new(SingleProcess))
    }

    /// A trainer with an explicit data source and gradient synchronisation (data-parallel
    /// ranks pass their collective and their shard of the data).
    pub fn with_parts(
        config: TrainConfig,
        device: Device,
        source: Box<dyn SampleSource>,
        sync: Box<dyn GradientSync>,
    ) -> anyhow::Result<Self> {
        config.validate()?;
        tch::manual_seed(config.train.seed);
        let mut sync = sync;
        if config.model.kind.is_baseline() {
            return Self::baseline(config, device, source, sync);
        }
        let mut policy = SgWamPolicy::new(&config.model, device)?;
        // Every rank starts from rank 0's parameters (and its EMA copies), whatever the seed.
        let mut parameters = sorted(policy.vs.variables());
        if let Some(ema) = &policy.ema {
            parameters.extend(sorted(ema.named_tensors()));
        }
        let tensors: Vec<Tensor> = parameters.into_iter().map(|(_, t)| t).collect();
        sync.broadcast_from_root(&tensors)?;
        // After the broadcast, so that every rank rounds the same fp32 values.
        if config.train.precision == Precision::Bf16 {
            policy.convert_to_bf16();
        }
        let optimizer = AdamW::new(
            parameter_groups(&policy, &config),
            config.optim.adamw.clone(),
        )?;
        // With bf16 parameters the EMA follows the optimizer's fp32 masters, not their
        // roundings.
        if config.train.precision == Precision::Bf16
            && let Some(ema) = &mut policy.ema
        {
            let by_name: HashMap<&str, &Tensor> = optimizer.masters().collect();
            ema.follow_masters(|name| by_name.get(name).copied())
                .map_err(|missing| {
                    anyhow::anyhow!("the EMA pathway's {missing:?} have no fp32 master")
                })?;
        }
        let (tokenizer, trained_tokenizer) = training_tokenizer(&config, source.as_ref())?;
        let builder = ModelBatchBuilder::SgWam(builder_with(tokenizer, &config, &policy));
        let mut trainer = Self::assemble(
            config,
            device,
            Policy::SgWam(policy),
            optimizer,
            source,
            builder,
            sync,
        );
        trainer.trained_tokenizer = trained_tokenizer;
        let execution = trainer.config.train.step_execution;
        trainer.set_step_execution(execution)?;
        Ok(trainer)
    }

    /// [`Self::with_parts`] for a baseline (`model.kind` other than `sgwam`): no EMA pathway,
    /// fp32, every parameter at the action expert's learning rate.
    fn baseline(
        config: TrainConfig,
        device: Device,
        source: Box<dyn SampleSource>,
        mut sync: Box<dyn GradientSync>,
    ) -> anyhow::Result<Self> {
        let policy = BaselinePolicy::new(&config.model, device)?;
        let tensors: Vec<Tensor> = sorted(policy.variables())
            .into_iter()
            .map(|(_, t)| t)
            .collect();
        sync.broadcast_from_root(&tensors)?;
        let optimizer = AdamW::new(
            baseline_parameter_groups(&policy, &config),
            config.optim.adamw.clone(),
        )?;
        let builder = ModelBatchBuilder::Baseline(BaselineBatchBuilder::new(&config.model));
        Ok(Self::assemble(
            config,
            device,
            Policy::Baseline(policy),
            optimizer,
            source,
            builder,
            sync,
        ))
    }

    fn assemble(
        config: TrainConfig,
        device: Device,
        policy: Policy,
        optimizer: AdamW,
        source: Box<dyn SampleSource>,
        builder: ModelBatchBuilder,
        sync: Box<dyn GradientSync>,
    ) -> Self {
        let normalizer = source.normalizer();
        let data = DataPipeline::new(
            source,
            builder,
            config.train.batch_size,
            config.train.prefetch_batches,
            device,
        );
        Self {
            schedule: config.schedule(),
            config,
            policy,
            optimizer,
            data,
            sync,
            step: 0,
            skipped_steps: 0,
            last_metrics: None,
            phases: None,
            last_batch_shape: None,
            trained_tokenizer: None,
            normalizer,
            execution: StepExecution::Host,
            graphs: None,
            last_finished: None,
        }
    }

    /// How steps run (`train.step_execution`, which the trainer starts with):
    /// [`StepExecution::CudaGraph`] needs a CUDA device; it and [`StepExecution::Device`]
    /// need an SG-WAM policy and the fused AdamW on the parameters' device (a CPU runs it
    /// with `optim.adamw.implementation: fused`).
    pub fn set_step_execution(&mut self, execution: StepExecution) -> anyhow::Result<()> {
        if execution != StepExecution::Host {
            let Policy::SgWam(policy) = &self.policy else {
                bail!("a step decided on the device is SG-WAM's; a baseline trains on the host");
            };
            let device = policy.vs.device();
            if execution == StepExecution::CudaGraph && !device.is_cuda() {
                bail!(
                    "train.step_execution: cuda_graph captures the step on a CUDA device; this \
                     run trains on {device:?} (device or host run anywhere)"
                );
            }
            let implementation = self.config.optim.adamw.implementation;
            if implementation.resolve(device.is_cuda()) != AdamWImplementation::Fused {
                bail!(
                    "train.step_execution: {execution:?} needs the fused AdamW on {device:?}: \
                     set optim.adamw.implementation: fused"
                );
            }
        }
        self.graphs = match execution {
            StepExecution::CudaGraph => Some(StepGraphs::new(
                self.policy.expect_sgwam().vs.device(),
                self.config.train.cuda_graph_max_shapes,
            )),
            _ => None,
        };
        self.execution = execution;
        Ok(())
    }

    pub fn step_execution(&self) -> StepExecution {
        self.execution
    }

    /// How many batch shapes have a captured step.
    pub fn captured_shapes(&self) -> usize {
        self.graphs.as_ref().map_or(0, StepGraphs::len)
    }

    /// The next batch of the data pipeline, on the training device, outside any step (for
    /// the benchmark's checks of one pass).
    pub fn next_batch(&mut self) -> anyhow::Result<ModelBatch> {
        Ok(self.data.next_batch()?.0)
    }

    /// Optimizer steps completed (skipped steps included).
    pub fn step(&self) -> u64 {
        self.step
    }

    /// One step of the loop, finished; returns its metrics.
    pub fn train_step(&mut self) -> anyhow::Result<StepMetrics> {
        let launched = self.launch_step()?;
        self.finish_step(launched)
    }

    /// Queues the next step. With [`StepExecution::Host`] it has run when this returns;
    /// otherwise [`Self::finish_step`] reads its values, before or after the next step is
    /// queued (one may be queued ahead, as [`Self::run`] does, not two).
    pub fn launch_step(&mut self) -> anyhow::Result<LaunchedStep> {
        let started = Instant::now();
        tch::manual_seed(step_seed(
            self.config.train.seed,
            self.step,
            self.sync.rank(),
        ));
        if let Some(timer) = &mut self.phases {
            timer.begin_step();
        }
        let (batch, samples) = self.data.next_batch()?;
        self.optimizer
            .set_lr_factor(self.schedule.lr_factor(self.step))?;
        let lr = self.optimizer.group_lrs().into_iter().collect();
        let values = match self.execution {
            StepExecution::Host => self.host_step(&batch)?,
            StepExecution::Device | StepExecution::CudaGraph => self.queue_device_step(batch)?,
        };
        self.step += 1;
        Ok(LaunchedStep {
            step: self.step,
            samples,
            started,
            queuing: started.elapsed(),
            lr,
            values,
        })
    }

    /// Waits for a launched step's values, settles the optimizer's counts where the device
    /// decided the skip, and returns the step's metrics.
    pub fn finish_step(&mut self, launched: LaunchedStep) -> anyhow::Result<StepMetrics> {
        let (read, skipped) = match launched.values {
            LaunchedValues::Read { values, skipped } => (values, skipped),
            LaunchedValues::Pending(pending) => {
                let layout = pending.layout;
                let raw = pending.wait()?;
                let (values, found_inf) = unpack_values(&raw, layout);
                let skipped = found_inf.is_some_and(|flag| flag > 0.5);
                self.optimizer.settle_gated_step(skipped);
                (values, skipped)
            }
        };
        let (loss_total, grad_norm) = (read.losses.total, read.grad_norm);
        if skipped {
            self.skipped_steps += 1;
            tracing::warn!(
                step = launched.step,
                loss_total,
                grad_norm = grad_norm.total_norm,
                "skipped a non-finite step"
            );
            if self.skipped_steps > self.config.train.max_nonfinite_steps {
                bail!(
                    "{} steps had a non-finite loss or gradient (train.max_nonfinite_steps = {})",
                    self.skipped_steps,
                    self.config.train.max_nonfinite_steps
                );
            }
        }
        // Pipelined steps overlap: each is charged the time since the one before finished,
        // or the time it took to queue where that was longer.
        let now = Instant::now();
        let since = match self.last_finished {
            Some(last) if last > launched.started => last,
            _ => launched.started,
        };
        self.last_finished = Some(now);
        let seconds = (now - since).max(launched.queuing).as_secs_f64();
        let metrics = StepMetrics {
            step: launched.step,
            loss_act: read.losses.act,
            loss_geo: read.losses.geo,
            loss_pred: read.losses.pred,
            loss_total,
            grad_norm: grad_norm.total_norm,
            lr: launched.lr,
            samples_per_sec: launched.samples as f64 / seconds,
            skipped_steps: self.skipped_steps,
            skipped,
        };
        self.last_metrics = Some(metrics.clone());
        Ok(metrics)
    }

    /// The eager step with the host's skip: forward, backward, all-reduce, clip, read,
    /// then AdamW and the EMA update unless the loss or the norm is not finite.
    fn host_step(&mut self, batch: &ModelBatch) -> anyhow::Result<LaunchedValues> {
        self.optimizer.zero_grad();
        let losses = self.forward_backward(batch)?;
        let grads = self.optimizer.gradients()?;
        self.sync.all_reduce_mean(&grads)?;
        self.mark("all_reduce");
        let clip =
            clip_grad_norm_on_device(self.optimizer.params(), self.config.optim.grad_clip_norm)?;
        let (packed, layout) = pack_values(&losses, clip.as_ref(), None);
        let (values, _) = unpack_values(&Vec::<f64>::try_from(&packed)?, layout);
        let skipped = !(values.losses.total.is_finite() && values.grad_norm.total_norm.is_finite());
        if skipped {
            self.optimizer.zero_grad();
        } else {
            self.optimizer.step()?;
            self.mark("optimizer");
            if let Policy::SgWam(policy) = &self.policy {
                policy.update_ema()?;
            }
        }
        self.mark("ema_update");
        Ok(LaunchedValues::Read { values, skipped })
    }

    /// Queues SG-WAM's step with the skip decided on the device (replayed from its graph
    /// under [`StepExecution::CudaGraph`]) and the copy of its values to the host.
    fn queue_device_step(&mut self, batch: ModelBatch) -> anyhow::Result<LaunchedValues> {
        let (Policy::SgWam(policy), ModelBatch::SgWam(mut batch)) = (&self.policy, batch) else {
            bail!("a step decided on the device needs an SG-WAM policy and batch");
        };
        self.last_batch_shape = Some(batch_shape(&batch));
        // Drawn before the step: a replayed graph reads its inputs and uploads nothing.
        batch.flow_draws = Some(policy.draw_flow(&batch));
        self.optimizer.write_gated_lrs()?;
        let settings = StepSettings::of(&self.config);
        let (optimizer, sync) = (&mut self.optimizer, self.sync.as_mut());
        let step = match &mut self.graphs {
            Some(graphs) => graphs.step(policy, optimizer, sync, &batch, settings)?,
            None => device_step(policy, optimizer, sync, &batch, settings)?,
        };
        Ok(LaunchedValues::Pending(PendingValues::start(
            &step.values,
            step.layout,
        )?))
    }

    /// The losses of `batch` with their gradients accumulated: for SG-WAM the EMA target
    /// pass, the online pass (checkpointed as configured) and its backward; for a baseline
    /// its one forward and backward.
    fn forward_backward(&mut self, batch: &ModelBatch) -> anyhow::Result<Losses> {
        let (policy, batch) = match (&self.policy, batch) {
            (Policy::SgWam(policy), ModelBatch::SgWam(batch)) => (policy, batch),
            (Policy::Baseline(policy), ModelBatch::Baseline(batch)) => {
                self.last_batch_shape = None;
                mark(&mut self.phases, "data");
                let act = policy.loss(batch)?;
                mark(&mut self.phases, "online_forward");
                act.backward();
                mark(&mut self.phases, "backward");
                return Ok(Losses {
                    total: act.shallow_clone(),
                    act,
                    geo: None,
                    pred: None,
                });
            }
            _ => bail!("the data pipeline built a batch for another policy kind"),
        };
        self.last_batch_shape = Some(batch_shape(batch));
        mark(&mut self.phases, "data");
        let targets = policy.ema_targets(batch)?;
        mark(&mut self.phases, "ema_forward");
        let mode = self.config.train.activation_checkpointing;
        let mut recompute = Recompute::new();
        let losses =
            policy.losses_checkpointed(batch, targets.as_ref(), mode, Some(&mut recompute))?;
        mark(&mut self.phases, "online_forward");
        recompute.backward(&losses.total);
        mark(&mut self.phases, "backward");
        Ok(losses)
    }

    fn mark(&mut self, phase: &'static str) {
        mark(&mut self.phases, phase);
    }

    /// Trains until `train.total_steps` (or until `hooks` asks to stop), writing a
    /// checkpoint every `checkpoint_every` steps and at the end when `checkpoint_root` is
    /// given (rank 0 only). The sink is flushed at every checkpoint, so the metrics of the
    /// steps a checkpoint holds are stored with it.
    ///
    /// Where the device decides the skip ([`StepExecution::Device`], `CudaGraph`), each step is
    /// finished after the next one is queued, so the host reads nothing while the device
    /// could run: the metrics and hooks see a step once its successor is on its way. A step
    /// a checkpoint is due at, and the last, are finished before anything is queued after
    /// them. A run asked to stop ends after the step in flight, one step later than asked
    /// (with that step's checkpoint where one is due).
    pub fn run(
        &mut self,
        sink: &mut dyn MetricsSink,
        checkpoint_root: Option<&CheckpointRoot>,
        hooks: &mut dyn RunHooks,
    ) -> anyhow::Result<RunOutcome> {
        let total = self.config.train.total_steps;
        let mut in_flight: Option<LaunchedStep> = None;
        while self.step < total || in_flight.is_some() {
            let done = match in_flight.take() {
                Some(done) if self.may_queue_after(done.step) => {
                    in_flight = Some(self.launch_logged()?);
                    done
                }
                Some(done) => done,
                None => {
                    in_flight = Some(self.launch_logged()?);
                    continue;
                }
            };
            let metrics = self.finish_step(done)?;
            sink.record(&metrics)?;
            let control = hooks.on_step(&metrics);
            if in_flight.is_none() {
                self.checkpoint_if_due(&metrics, checkpoint_root, sink, hooks)?;
            }
            if control == StepControl::Stop {
                if let Some(last) = in_flight.take() {
                    let metrics = self.finish_step(last)?;
                    sink.record(&metrics)?;
                    hooks.on_step(&metrics);
                    self.checkpoint_if_due(&metrics, checkpoint_root, sink, hooks)?;
                }
                sink.flush()?;
                return Ok(RunOutcome::Stopped { step: self.step });
            }
        }
        sink.flush()?;
        Ok(RunOutcome::Completed)
    }

    fn launch_logged(&mut self) -> anyhow::Result<LaunchedStep> {
        let span = tracing::info_span!("step", step = self.step + 1);
        let _entered = span.enter();
        self.launch_step()
    }

    /// Whether the step after `step` may be queued before `step` is finished: never on the
    /// host's path, nor after the last step or one a checkpoint is due at (the checkpoint
    /// holds the state `step` leaves).
    fn may_queue_after(&self, step: u64) -> bool {
        let every = self.config.train.checkpoint_every;
        let due =
            step == self.config.train.total_steps || (every > 0 && step.is_multiple_of(every));
        self.execution != StepExecution::Host && !due && self.step < self.config.train.total_steps
    }

    /// Writes the checkpoint due after the step of `metrics` (nothing in flight), applies
    /// retention and reports both to `hooks`.
    fn checkpoint_if_due(
        &mut self,
        metrics: &StepMetrics,
        checkpoint_root: Option<&CheckpointRoot>,
        sink: &mut dyn MetricsSink,
        hooks: &mut dyn RunHooks,
    ) -> anyhow::Result<()> {
        let every = self.config.train.checkpoint_every;
        let last = self.step == self.config.train.total_steps;
        let Some(root) = checkpoint_root else {
            return Ok(());
        };
        if self.sync.rank() != 0 || !(last || (every > 0 && self.step.is_multiple_of(every))) {
            return Ok(());
        }
        let url = self.save_checkpoint(root)?;
        tracing::info!(step = self.step, %url, "checkpoint written");
        // The new checkpoint is reported even when retention fails, then the error.
        let retired = self.retire_checkpoints(root);
        let retired_steps = retired.as_deref().unwrap_or(&[]);
        hooks.on_checkpoint(self.step, &url, metrics, retired_steps)?;
        retired?;
        sink.flush()?;
        Ok(())
    }

    /// Writes online and EMA parameters, optimizer state, trainer state and config as one
    /// atomic checkpoint under `root`, with what serving needs besides (the backbone's
    /// architecture and tokenizer), and returns its URL.
    pub fn save_checkpoint(&self, root: &CheckpointRoot) -> anyhow::Result<String> {
        let mut writer = root.begin(self.step)?;
        writer.tensors(ONLINE_FILE, &sorted(self.policy.variables()))?;
        if let Some(ema) = self.policy.ema_tensors() {
            writer.tensors(EMA_FILE, &sorted(ema))?;
        }
        writer.tensors(OPTIMIZER_FILE, &self.optimizer.state_tensors())?;
        writer.json(STATE_FILE, &self.state())?;
        writer.json(CONFIG_FILE, &self.config)?;
        if let Some(normalizer) = &self.normalizer {
            writer.json(NORMALIZER_FILE, normalizer)?;
        }
        if let Policy::SgWam(policy) = &self.policy {
            writer.json(BACKBONE_CONFIG_FILE, &policy.backbone)?;
            if let Some(dir) = &self.config.model.backbone.pretrained {
                let path = dir.join(TOKENIZER_FILE);
                let bytes = std::fs::read(&path)
                    .with_context(|| format!("reading the backbone's {}", path.display()))?;
                writer.bytes(TOKENIZER_FILE, &bytes)?;
            } else if let Some(json) = &self.trained_tokenizer {
                writer.bytes(TOKENIZER_FILE, json.as_bytes())?;
            }
        }
        Ok(writer.commit()?)
    }

    /// Applies `train.checkpoint_retention` under `root` after a commit; returns the steps
    /// it deleted.
    fn retire_checkpoints(&self, root: &CheckpointRoot) -> anyhow::Result<Vec<u64>> {
        let policy = &self.config.train.checkpoint_retention;
        let metric = policy.keep_best.as_ref().map(|best| best.metric.as_str());
        let removed = root.apply_retention(policy, |step| {
            let name = metric?;
            checkpoint_metric(&root.read_file(step, STATE_FILE)?, name)
        })?;
        if !removed.is_empty() {
            tracing::info!(?removed, "retired checkpoints");
        }
        Ok(removed)
    }

    /// Restores everything a checkpoint holds; continuing then gives the same parameters as
    /// a run that never stopped.
    pub fn resume(&mut self, checkpoint: &Checkpoint) -> anyhow::Result<()> {
        let saved = checkpoint_config(checkpoint)?;
        if saved.model != self.config.model {
            bail!(
                "{} was written by a different model configuration",
                checkpoint.location
            );
        }
        let state: TrainerState = serde_json::from_value(checkpoint.json(STATE_FILE)?)
            .with_context(|| format!("{}: {STATE_FILE}", checkpoint.location))?;
        match &self.policy {
            Policy::SgWam(policy) => load_policy_weights(policy, checkpoint)?,
            Policy::Baseline(policy) => copy_into(
                &policy.variables(),
                &checkpoint.tensor_map(ONLINE_FILE)?,
                ONLINE_FILE,
            )?,
        }
        self.optimizer.load_state(
            &checkpoint.tensor_map(OPTIMIZER_FILE)?,
            state.optimizer_steps,
        )?;
        self.data.restore(&state.data_cursor)?;
        self.step = state.step;
        self.skipped_steps = state.skipped_steps;
        self.last_metrics = state.last_metrics;
        Ok(())
    }

    pub fn state(&self) -> TrainerState {
        TrainerState {
            step: self.step,
            skipped_steps: self.skipped_steps,
            optimizer_steps: self.optimizer.step_count(),
            seed: self.config.train.seed,
            data_cursor: self.data.cursor(),
            last_metrics: self.last_metrics.clone(),
        }
    }
}

/// The tokenizer a run trains with: the pretrained backbone's, the embedded byte-level one,
/// or byte-level BPE trained now on `source`'s instructions (with its `tokenizer.json`,
/// which checkpoints keep). Every rank lists the same instructions, so every rank trains the
/// same tokenizer.
pub fn training_tokenizer(
    config: &TrainConfig,
    source: &dyn SampleSource,
) -> anyhow::Result<(QwenTokenizer, Option<String>)> {
    if let Some(dir) = &config.model.backbone.pretrained {
        return Ok((QwenTokenizer::from_file(&dir.join(TOKENIZER_FILE))?, None));
    }
    Ok(match config.model.backbone.tokenizer {
        TokenizerConfig::Bytes => (QwenTokenizer::byte_level(), None),
        TokenizerConfig::Bpe { vocab_size } => {
            let instructions = source.instructions()?;
            let (tokenizer, json) = bpe::train_tokenizer(&instructions, vocab_size)?;
            tracing::info!(
                instructions = instructions.len(),
                vocab_size,
                "trained a byte-level BPE tokenizer on the data's instructions"
            );
            (tokenizer, Some(json))
        }
    })
}

/// The batch builder of a checkpoint's policy, with the checkpoint's own tokenizer.
pub fn checkpoint_batch_builder(
    checkpoint: &Checkpoint,
    config: &TrainConfig,
    policy: &SgWamPolicy,
) -> anyhow::Result<BatchBuilder> {
    Ok(builder_with(
        checkpoint_tokenizer(checkpoint, config)?,
        config,
        policy,
    ))
}

fn builder_with(
    tokenizer: QwenTokenizer,
    config: &TrainConfig,
    policy: &SgWamPolicy,
) -> BatchBuilder {
    BatchBuilder {
        tokenizer,
        image_config: ImageProcessorConfig::default(),
        image_token_id: policy.backbone.image_token_id,
        layout: LayoutSpec::of(&policy.backbone),
        teacher_dim: config.model.geometry.teacher_dim,
        pixel_stage: PixelStage::for_device(policy.vs.device(), config.train.preprocess_on_device),
        pad_tokens_to_multiple: config.train.pad_tokens_to_multiple,
    }
}

/// The tokenizer a checkpoint was trained with: the copy it holds of a pretrained backbone's,
/// else the byte-level one of the small presets. A checkpoint written before checkpoints held
/// their tokenizer falls back to the backbone's folder.
pub fn checkpoint_tokenizer(
    checkpoint: &Checkpoint,
    config: &TrainConfig,
) -> anyhow::Result<QwenTokenizer> {
    Ok(match checkpoint_tokenizer_file(checkpoint, config)? {
        Some(path) => QwenTokenizer::from_file(&path)?,
        None => preset_tokenizer(&config.model, &checkpoint.location)?,
    })
}

/// The tokenizer of a preset backbone whose policy folder holds no `tokenizer.json`: the
/// byte-level one, unless the policy was trained with its own (then the file is missing).
pub fn preset_tokenizer(
    model: &crate::sgwam::SgWamConfig,
    location: &str,
) -> anyhow::Result<QwenTokenizer> {
    match model.backbone.tokenizer {
        TokenizerConfig::Bytes => Ok(QwenTokenizer::byte_level()),
        TokenizerConfig::Bpe { .. } => bail!(
            "{location} was trained with its own tokenizer (model.backbone.tokenizer: bpe) \
             but holds no {TOKENIZER_FILE}"
        ),
    }
}

/// The `tokenizer.json` of a checkpoint's policy (see [`checkpoint_tokenizer`]); `None` for
/// the embedded byte-level tokenizer.
pub fn checkpoint_tokenizer_file(
    checkpoint: &Checkpoint,
    config: &TrainConfig,
) -> anyhow::Result<Option<std::path::PathBuf>> {
    if checkpoint.has_file(TOKENIZER_FILE) {
        return Ok(Some(checkpoint.file_path(TOKENIZER_FILE)?));
    }
    Ok(config
        .model
        .backbone
        .pretrained
        .as_ref()
        .map(|dir| dir.join(TOKENIZER_FILE)))
}

/// The training config a checkpoint was written under.
pub fn checkpoint_config(checkpoint: &Checkpoint) -> anyhow::Result<TrainConfig> {
    serde_json::from_value(checkpoint.json(CONFIG_FILE)?)
        .with_context(|| format!("{}: {CONFIG_FILE}", checkpoint.location))
}

/// The architecture a checkpoint was trained with, built with fresh weights, and its config.
/// The checkpoint holds the VLM's weights and architecture, so the original backbone's folder
/// is not read (only a checkpoint written before checkpoints held `backbone_config.json`
/// reads the folder's `config.json`).
pub fn checkpoint_architecture(
    checkpoint: &Checkpoint,
    device: Device,
) -> anyhow::Result<(SgWamPolicy, TrainConfig)> {
    let config = checkpoint_config(checkpoint)?;
    if config.model.kind.is_baseline() {
        bail!(
            "{} holds a {} baseline, not an SG-WAM policy (serve or evaluate it instead)",
            checkpoint.location,
            config.model.kind.name()
        );
    }
    let backbone = if checkpoint.has_file(BACKBONE_CONFIG_FILE) {
        let path = checkpoint.file_path(BACKBONE_CONFIG_FILE)?;
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: {BACKBONE_CONFIG_FILE}", checkpoint.location))?;
        Qwen3_5Config::from_json_str(&text)
            .with_context(|| format!("{}: {BACKBONE_CONFIG_FILE}", checkpoint.location))?
    } else {
        config.model.backbone_config()?
    };
    let policy = SgWamPolicy::build(&config.model, backbone, device)?;
    Ok((policy, config))
}

/// Copies a checkpoint's online parameters, and its EMA pathway's when the policy has one,
/// into `policy`.
pub fn load_policy_weights(policy: &SgWamPolicy, checkpoint: &Checkpoint) -> anyhow::Result<()> {
    copy_into(
        &policy.vs.variables(),
        &checkpoint.tensor_map(ONLINE_FILE)?,
        ONLINE_FILE,
    )?;
    if let Some(ema) = &policy.ema {
        copy_into(
            &ema.named_tensors(),
            &checkpoint.tensor_map(EMA_FILE)?,
            EMA_FILE,
        )?;
        ema.refresh_from_masters();
    }
    Ok(())
}

/// The configured data source for one rank.
pub fn default_source(
    config: &TrainConfig,
    rank: u64,
    world_size: u64,
) -> anyhow::Result<Box<dyn SampleSource>> {
    Ok(match &config.data {
        DataConfig::Store {
            url,
            image_size,
            threads,
            normalization,
            augmentation,
            teacher_cache,
            teacher_sha256,
        } => {
            // Teacher features are read only when the geometry loss uses them.
            let geometry = config.model.geometry.enabled && !config.model.kind.is_baseline();
            let loader = sgwam_dataset::LoaderConfig {
                horizon: config.model.action_expert.horizon as usize,
                delta: config.model.world_model.delta as usize,
                image_size: Some(sgwam_dataset::ImageSize::square(*image_size)),
                seed: config.train.seed as u64,
                rank: rank as usize,
                world_size: world_size as usize,
                batch_size: config.train.batch_size,
                num_threads: *threads,
                normalization: *normalization,
                augmentation: augmentation.clone(),
                teacher_cache: teacher_cache.clone().filter(|_| geometry),
                teacher_sha256: teacher_sha256.clone().filter(|_| geometry),
                // The state baseline reads states on the scale its actions have.
                normalize_state: config.model.kind.reads_state(&config.model.baseline),
                // Only SG-WAM's EMA target reads the future views, only camera policies
                // the current ones.
                views: match config.model.kind {
                    PolicyKind::Sgwam => sgwam_dataset::LoaderViews::CurrentAndFuture,
                    PolicyKind::PixelResnet => sgwam_dataset::LoaderViews::Current,
                    PolicyKind::StateMlp => sgwam_dataset::LoaderViews::None,
                },
                ..Default::default()
            };
            let source = StoreSource::new(url, loader)?;
            if geometry {
                source.check_teacher_layout(
                    main_view_tokens(*image_size),
                    config.model.geometry.teacher_dim as usize,
                )?;
            }
            Box::new(source)
        }
        DataConfig::Synthetic {
            episodes,
            image_size,
            seed,
        } => {
            // The teacher describes the main view on the VLM's merged token grid.
            let tokens = main_view_tokens(*image_size);
            Box::new(GeneratedSource::new(GeneratedSourceConfig {
                episodes: *episodes,
                image_size: *image_size,
                seed: *seed,
                horizon: config.model.action_expert.horizon as usize,
                delta: config.model.world_model.delta as usize,
                teacher_tokens: tokens,
                teacher_dim: if config.model.geometry.enabled && !config.model.kind.is_baseline() {
                    config.model.geometry.teacher_dim as usize
                } else {
                    0
                },
                rank,
                world_size,
            }))
        }
    })
}

/// Tokens of a square main view of side `image_size` in the VLM (after the processor's
/// smart resize and the 2×2 merge): the number of teacher targets per frame.
pub fn main_view_tokens(image_size: u32) -> usize {
    let processor = ImageProcessorConfig::default();
    let factor = processor.patch_size * processor.merge_size;
    let side = image_size as i64;
    let (h, w) = smart_resize(
        side,
        side,
        factor,
        processor.min_pixels,
        processor.max_pixels,
    )
    .expect("a square view resizes");
    ((h / factor) * (w / factor)) as usize
}

/// Parameter groups: VLM, train-only modules, action expert (each split into decayed
/// matrices and undecayed vectors), with Q in the configured group.
pub fn parameter_groups(policy: &SgWamPolicy, config: &TrainConfig) -> Vec<ParamGroup> {
    let optim = &config.optim;
    let token_group = match optim.dynamics_tokens_group {
        DynamicsTokenGroup::Vlm => VLM,
        DynamicsTokenGroup::Modules => "modules",
        DynamicsTokenGroup::ActionExpert => ACTION_EXPERT,
    };
    let mut groups: BTreeMap<(&str, bool), Vec<(String, Tensor)>> = BTreeMap::new();
    let trainable = policy
        .vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    for (name, tensor) in sorted(trainable) {
        let kind = if name == DYNAMICS_TOKENS {
            token_group
        } else if name.starts_with(&format!("{VLM}.")) {
            VLM
        } else if name.starts_with(&format!("{ACTION_EXPERT}.")) {
            ACTION_EXPERT
        } else {
            "modules"
        };
        let decayed = tensor.dim() >= 2 && name != DYNAMICS_TOKENS;
        groups
            .entry((kind, decayed))
            .or_default()
            .push((name, tensor));
    }
    groups
        .into_iter()
        .map(|((kind, decayed), params)| ParamGroup {
            name: if decayed {
                kind.to_string()
            } else {
                format!("{kind}_no_decay")
            },
            lr: match kind {
                VLM => optim.lr_vlm,
                ACTION_EXPERT => optim.lr_action_expert,
                _ => optim.lr_modules,
            },
            weight_decay: Some(if decayed { optim.weight_decay } else { 0.0 }),
            params,
        })
        .collect()
}

/// A baseline's parameter groups: all of it learns at the action expert's rate (it is an
/// action model end to end), matrices decayed, vectors not.
pub fn baseline_parameter_groups(policy: &BaselinePolicy, config: &TrainConfig) -> Vec<ParamGroup> {
    let (decayed, undecayed): (Vec<_>, Vec<_>) = sorted(policy.variables())
        .into_iter()
        .partition(|(_, t)| t.dim() >= 2);
    [(decayed, true), (undecayed, false)]
        .into_iter()
        .filter(|(params, _)| !params.is_empty())
        .map(|(params, decayed)| ParamGroup {
            name: if decayed {
                ACTION_EXPERT.to_string()
            } else {
                format!("{ACTION_EXPERT}_no_decay")
            },
            lr: config.optim.lr_action_expert,
            weight_decay: Some(if decayed {
                config.optim.weight_decay
            } else {
                0.0
            }),
            params,
        })
        .collect()
}

/// Ends `phase` of the step when the benchmark times phases.
/// A step's losses and gradient norm on the host.
struct StepValues {
    losses: LossValues,
    grad_norm: GradNorm,
}

/// The losses' values, as [`Losses`] holds them on the device.
struct LossValues {
    total: f64,
    act: f64,
    geo: Option<f64>,
    pred: Option<f64>,
}

/// A step's values as [`pack_values`] laid them out (read back in one transfer: each read
/// on its own would make the host wait for the GPU once more), and found_inf where packed.
fn unpack_values(read: &[f64], layout: ValuesLayout) -> (StepValues, Option<f64>) {
    let mut next = read.iter().copied();
    let mut take = || next.next().expect("one value a packed tensor");
    let (total, act) = (take(), take());
    let geo = layout.geo.then(&mut take);
    let pred = layout.pred.then(&mut take);
    let grad_norm = match layout.clip {
        true => {
            let total_norm = take();
            GradNorm {
                total_norm,
                clipped: take() < 1.0,
            }
        }
        false => GradNorm {
            total_norm: 0.0,
            clipped: false,
        },
    };
    let found_inf = layout.found_inf.then(&mut take);
    let values = StepValues {
        losses: LossValues {
            total,
            act,
            geo,
            pred,
        },
        grad_norm,
    };
    (values, found_inf)
}

/// The shape of an SG-WAM batch, for FLOP counts.
fn batch_shape(batch: &TrainingBatch) -> BatchShape {
    BatchShape {
        batch: batch.actions.size()[0],
        sequence: batch.current.input_ids.size()[1],
        patches_per_image: batch
            .current
            .image_grid_thw
            .first()
            .map_or(0, |[t, h, w]| t * h * w),
        images_per_sample: (batch.current.image_grid_thw.len() as i64)
            / batch.actions.size()[0].max(1),
    }
}

fn mark(phases: &mut Option<PhaseTimer>, phase: &'static str) {
    if let Some(timer) = phases {
        timer.mark(phase);
    }
}

/// The value of metric `name` in a checkpoint's trainer state (`trainer_state.json`: its last
/// step's metrics); None when the file is damaged or the metric was not logged.
pub fn checkpoint_metric(trainer_state: &[u8], name: &str) -> Option<f64> {
    let state: TrainerState = serde_json::from_slice(trainer_state).ok()?;
    state
        .last_metrics?
        .scalars()
        .into_iter()
        .find_map(|(metric, value)| (metric == name).then_some(value))
}

/// A well-mixed per-step seed; distinct ranks draw distinct noise.
fn step_seed(seed: i64, step: u64, rank: usize) -> i64 {
    let mut z = (seed as u64)
        ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (rank as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    (z >> 1) as i64
}

fn sorted(variables: HashMap<String, Tensor>) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = variables.into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// Copies saved tensors into live variables by name; every variable must be present.
pub fn copy_into(
    variables: &HashMap<String, Tensor>,
    saved: &HashMap<String, Tensor>,
    file: &str,
) -> anyhow::Result<()> {
    tch::no_grad(|| {
        for (name, variable) in variables {
            let value = saved
                .get(name)
                .with_context(|| format!("{file} has no tensor `{name}`"))?;
            if value.size() != variable.size() {
                bail!(
                    "{file}: `{name}` has shape {:?}, the model has {:?}",
                    value.size(),
                    variable.size()
                );
            }
            variable.shallow_clone().f_copy_(value)?;
        }
        Ok(())
    })
}
