//! The training step with nothing read back inside it, and its CUDA graphs
//! (`train.step_execution`: `device`, `cuda_graph`).
//!
//! The eager loop reads the losses and the gradient norm at the end of every step and skips
//! a non-finite step on the host. Here the skip is decided on the device instead:
//!
//! ```text
//! found_inf = ¬(isfinite(L_total) ∧ isfinite(‖g‖))          (one float32 element)
//! AdamW:  lr, step counts and the update gated by found_inf  (AdamW::step_gated)
//! EMA:    θ̄ ← lerp(θ̄, θ, (1 − μ)(1 − found_inf))             (EmaTarget::update_gated)
//! ```
//!
//! so a step is a fixed sequence of kernels over fixed buffers: capturable as one CUDA graph
//! and replayable with one launch. Its values (losses, norm, found_inf) go to the host in
//! one copy queued behind the step, with an event, and are read when the step is finished;
//! the loop finishes each step after queuing the next ([`super::Trainer::run`]), so the
//! host never waits for the device in between.
//!
//! A graph replays kernels on the addresses it captured, so each batch shape gets static
//! input buffers that every batch of that shape is copied into, and every upload happens
//! before the step (the flow-matching draws too: [`SgWamPolicy::draw_flow`]). A shape's
//! first batch runs eagerly, which allocates and initialises what the step uses lazily
//! (optimizer state, flat gradient buffers, device constants); its second is captured on a
//! side stream, then replayed; later ones are replayed.

use std::collections::{HashMap, HashSet};

use anyhow::{Context, bail};
use tch::{Device, Kind, Tensor};

use super::config::TrainConfig;
use super::grad_sync::GradientSync;
use crate::cuda_graph::{CudaEvent, CudaGraph};
use crate::optim::{AdamW, DeviceGradNorm, GatedUpdates, clip_grad_norm_on_device};
use crate::qwen3_5::checkpointing::{ActivationCheckpointing, Recompute};
use crate::qwen3_5::upload::upload;
use crate::sgwam::{Losses, SgWamPolicy, TrainingBatch};

/// Zeroed gradients, the EMA target pass, the online pass and its backward: the model's
/// half of a step.
pub fn model_half(
    policy: &SgWamPolicy,
    optimizer: &mut AdamW,
    batch: &TrainingBatch,
    mode: ActivationCheckpointing,
) -> anyhow::Result<Losses> {
    optimizer.zero_grad();
    let targets = tch::no_grad(|| policy.ema_targets(batch))?;
    let mut recompute = Recompute::new();
    let losses = policy.losses_checkpointed(batch, targets.as_ref(), mode, Some(&mut recompute))?;
    recompute.backward(&losses.total);
    Ok(losses)
}

/// One queued step: its packed values ([`StepValues`] layout) on the device.
#[derive(Debug)]
pub struct DeviceStep {
    /// float64 `[n]`: see [`ValuesLayout`]; found_inf last.
    pub values: Tensor,
    pub layout: ValuesLayout,
}

/// What a step does besides its inputs: the configured activation checkpointing and the
/// gradient norm it clips to.
#[derive(Debug, Clone, Copy)]
pub struct StepSettings {
    pub checkpointing: ActivationCheckpointing,
    pub clip_norm: f64,
}

impl StepSettings {
    pub fn of(config: &TrainConfig) -> Self {
        Self {
            checkpointing: config.train.activation_checkpointing,
            clip_norm: config.optim.grad_clip_norm,
        }
    }
}

/// [`model_half`], the gradients' all-reduce, clipping, and AdamW and the EMA update gated
/// by found_inf: a whole step that never reads the device, at the rates
/// [`AdamW::write_gated_lrs`] last wrote. The optimizer's host counts wait for
/// [`AdamW::settle_gated_step`].
pub fn device_step(
    policy: &SgWamPolicy,
    optimizer: &mut AdamW,
    sync: &mut dyn GradientSync,
    batch: &TrainingBatch,
    settings: StepSettings,
) -> anyhow::Result<DeviceStep> {
    let losses = model_half(policy, optimizer, batch, settings.checkpointing)?;
    let grads = optimizer.gradients()?;
    sync.all_reduce_mean(&grads)?;
    let clip = clip_grad_norm_on_device(optimizer.params(), settings.clip_norm)?
        .context("the step has no gradients")?;
    let found_inf = losses
        .total
        .detach()
        .isfinite()
        .logical_and(&clip.total.isfinite())
        .logical_not()
        .to_kind(Kind::Float)
        .reshape([] as [i64; 0]);
    optimizer.step_gated(&found_inf)?;
    policy.update_ema_gated(&found_inf)?;
    let (values, layout) = pack_values(&losses, Some(&clip), Some(&found_inf));
    Ok(DeviceStep { values, layout })
}

/// Which values a packed step holds, in order: total, act, then geo and pred where the
/// policy has them, then the gradient norm and the clip factor, then found_inf.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValuesLayout {
    pub geo: bool,
    pub pred: bool,
    pub clip: bool,
    pub found_inf: bool,
}

/// A step's values as one float64 tensor, so they come back in one transfer.
pub fn pack_values(
    losses: &Losses,
    clip: Option<&DeviceGradNorm>,
    found_inf: Option<&Tensor>,
) -> (Tensor, ValuesLayout) {
    let scalar = |t: &Tensor| t.detach().to_kind(Kind::Double).reshape([1]);
    let mut values = vec![scalar(&losses.total), scalar(&losses.act)];
    values.extend(losses.geo.iter().chain(&losses.pred).map(scalar));
    if let Some(clip) = clip {
        values.extend([scalar(&clip.total), scalar(&clip.coef)]);
    }
    values.extend(found_inf.map(scalar));
    let layout = ValuesLayout {
        geo: losses.geo.is_some(),
        pred: losses.pred.is_some(),
        clip: clip.is_some(),
        found_inf: found_inf.is_some(),
    };
    (Tensor::cat(&values, 0), layout)
}

/// A step's values on their way to the host.
pub struct PendingValues {
    /// On the host (page-locked when copied from a GPU): valid once `event` has passed.
    host: Tensor,
    event: Option<CudaEvent>,
    pub layout: ValuesLayout,
}

impl PendingValues {
    /// Queues the copy of `step`'s values to the host, behind the step, without waiting.
    pub fn start(values: &Tensor, layout: ValuesLayout) -> anyhow::Result<Self> {
        let device = values.device();
        if !device.is_cuda() {
            return Ok(Self {
                host: values.shallow_clone(),
                event: None,
                layout,
            });
        }
        // A non-blocking copy to the host lands in page-locked memory; the event says when.
        let host = values.to_device_(Device::Cpu, Kind::Double, true, true);
        let event = CudaEvent::record(device)?;
        Ok(Self {
            host,
            event: Some(event),
            layout,
        })
    }

    /// Waits for the copy (and so for the step) and returns the values in layout order.
    pub fn wait(self) -> anyhow::Result<Vec<f64>> {
        if let Some(event) = &self.event {
            event.synchronize()?;
        }
        Ok(Vec::<f64>::try_from(&self.host)?)
    }
}

/// The CUDA graphs of a run's step, one per batch shape.
pub struct StepGraphs {
    device: Device,
    max_shapes: usize,
    /// Shapes whose first batch ran eagerly.
    seen: HashSet<String>,
    captured: HashMap<String, CapturedStep>,
    /// Whether a shape past `max_shapes` was reported.
    reported_full: bool,
}

struct CapturedStep {
    graph: CudaGraph,
    /// The batch tensors the graph reads; every batch of the shape is copied in.
    inputs: TrainingBatch,
    /// The packed values the graph writes at every replay.
    values: Tensor,
    layout: ValuesLayout,
    /// What the captured AdamW step updates, for the host's counts.
    updates: GatedUpdates,
}

impl StepGraphs {
    /// Graphs on `device`, a CUDA device.
    pub fn new(device: Device, max_shapes: usize) -> Self {
        Self {
            device,
            max_shapes,
            seen: HashSet::new(),
            captured: HashMap::new(),
            reported_full: false,
        }
    }

    /// How many shapes have a graph.
    pub fn len(&self) -> usize {
        self.captured.len()
    }

    pub fn is_empty(&self) -> bool {
        self.captured.is_empty()
    }

    /// Queues [`device_step`] of `batch`: a replay of its shape's graph, its capture (the
    /// shape's second batch, while fewer than `max_shapes` have one), or the eager step.
    /// The returned values are rewritten by the shape's next replay: start their read
    /// before queuing it.
    pub fn step(
        &mut self,
        policy: &SgWamPolicy,
        optimizer: &mut AdamW,
        sync: &mut dyn GradientSync,
        batch: &TrainingBatch,
        settings: StepSettings,
    ) -> anyhow::Result<DeviceStep> {
        let key = batch.shape_key();
        if let Some(captured) = self.captured.get(&key) {
            load_inputs(&captured.inputs, batch, self.device)?;
            captured.graph.replay()?;
            optimizer.count_replayed_step(&captured.updates)?;
            return Ok(DeviceStep {
                values: captured.values.shallow_clone(),
                layout: captured.layout,
            });
        }
        let first = self.seen.insert(key.clone());
        let room = self.captured.len() < self.max_shapes;
        if first || !room {
            if !first && !self.reported_full {
                self.reported_full = true;
                tracing::warn!(
                    max_shapes = self.max_shapes,
                    "more batch shapes than train.cuda_graph_max_shapes: the others run eagerly"
                );
            }
            return device_step(policy, optimizer, sync, batch, settings);
        }
        let inputs = batch.static_copy(self.device);
        // One memory pool for every shape's graph: they replay one at a time, and what each
        // keeps (its inputs and values) stays allocated, so their scratch can be shared and
        // a few shapes cost about one step's activations, not one each.
        let share = self.captured.values().next().map(|c| &c.graph);
        let (graph, step) = CudaGraph::capture_into(self.device, share, || {
            device_step(policy, optimizer, sync, &inputs, settings)
        })
        .context("capturing the training step as a CUDA graph (train.step_execution)")?;
        let step =
            step.context("capturing the training step as a CUDA graph (train.step_execution)")?;
        let updates = optimizer
            .gated_updates()
            .context("the captured step updated no parameter")?;
        // Capture queued nothing: the replay is this step.
        graph.replay()?;
        tracing::info!(
            shapes = self.captured.len() + 1,
            "captured the training step"
        );
        let values = step.values.shallow_clone();
        self.captured.insert(
            key,
            CapturedStep {
                graph,
                inputs,
                values: step.values,
                layout: step.layout,
                updates,
            },
        );
        Ok(DeviceStep {
            values,
            layout: step.layout,
        })
    }
}

/// Copies `batch` into the graph's input buffers, asynchronously: host tensors go up first
/// (pinned, so without waiting), then device-to-device.
fn load_inputs(
    inputs: &TrainingBatch,
    batch: &TrainingBatch,
    device: Device,
) -> anyhow::Result<()> {
    let (to, from) = (inputs.tensors(), batch.tensors());
    if to.len() != from.len() {
        bail!("a batch of the graph's shape holds other tensors than the graph's inputs");
    }
    for (to, from) in to.into_iter().zip(from) {
        // A copy would broadcast a smaller batch into the buffers: refuse it.
        if to.size() != from.size() || to.kind() != from.kind() {
            bail!(
                "a batch tensor of shape {:?} ({:?}) does not fit the graph's input {:?} ({:?})",
                from.size(),
                from.kind(),
                to.size(),
                to.kind()
            );
        }
        let from = upload(from, device);
        to.shallow_clone().f_copy_(&from)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Trainer;
    use crate::train::config::{DataConfig, TrainConfig};
    use crate::train::model::ModelBatch;

    /// What a replay relies on: a batch copied into another batch's buffers is, for the
    /// step, that batch (every tensor the step reads is among the buffers, draws included),
    /// and batches that can share buffers share a key.
    #[test]
    fn a_batch_loaded_into_a_graphs_input_buffers_trains_as_itself() {
        let mut config = TrainConfig::demo();
        config.train.batch_size = 2;
        config.train.pad_tokens_to_multiple = 64;
        config.data = DataConfig::Synthetic {
            episodes: 8,
            image_size: 32,
            seed: 2,
        };
        let mut trainer = Trainer::new(config.clone(), Device::Cpu).unwrap();
        let mut next = || match trainer.next_batch().unwrap() {
            ModelBatch::SgWam(batch) => batch,
            ModelBatch::Baseline(_) => unreachable!("an SG-WAM config"),
        };
        let (mut first, mut second) = (next(), next());
        let policy = trainer.policy.expect_sgwam();
        for batch in [&mut first, &mut second] {
            batch.flow_draws = Some(policy.draw_flow(batch));
        }
        assert_eq!(first.shape_key(), second.shape_key());
        let inputs = first.static_copy(Device::Cpu);
        load_inputs(&inputs, &second, Device::Cpu).unwrap();
        for (loaded, source) in inputs.tensors().into_iter().zip(second.tensors()) {
            assert!(loaded.equal(source));
        }
        // The buffers are copies: loading did not write into the batch they came from.
        assert!(!first.actions.equal(&second.actions));
        assert!(!inputs.actions.equal(&first.actions));
        let loss = |batch: &TrainingBatch| policy.losses(batch).unwrap().total.double_value(&[]);
        assert_eq!(loss(&inputs), loss(&second));
        // Another batch size is another shape.
        let mut smaller = config;
        smaller.train.batch_size = 1;
        let mut other = Trainer::new(smaller, Device::Cpu).unwrap();
        let ModelBatch::SgWam(mut single) = other.next_batch().unwrap() else {
            unreachable!("an SG-WAM config")
        };
        single.flow_draws = Some(policy.draw_flow(&single));
        assert_ne!(single.shape_key(), first.shape_key());
        let error = load_inputs(&inputs, &single, Device::Cpu).unwrap_err();
        assert!(error.to_string().contains("does not fit"), "{error}");
    }
}
