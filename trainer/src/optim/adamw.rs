//! AdamW with named parameter groups and exportable state.
//!
//! The update is torch's `_single_tensor_adam` with decoupled weight decay (what
//! `torch.optim.AdamW(foreach=False)` runs), operation by operation with the same scalars, so
//! on the same libtorch it gives the same bits as Python:
//!
//! ```text
//! t ← t + 1                                  (per parameter, only when it has a gradient)
//! p ← p · (1 − lr·wd)
//! m ← lerp(m, g, 1 − β1)
//! v ← v · β2 + (1 − β2) · g · g
//! p ← p − lr / (1 − β1^t) · m / (√v / (1 − β2^t)^½ + ε)
//! ```
//!
//! State tensors have the parameter's device and kind, as torch's `zeros_like`; our
//! parameters are fp32, so the moments are too.

mod config;
mod flat;
mod state;

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

use tch::{Kind, Tensor};

use config::check_rate;
pub use config::{AdamWConfig, AdamWImplementation};
use flat::{FlatBuffer, FlatSlot};

use super::OptimError;
use crate::aten_ext::{
    DeviceGate, FusedAdamW, foreach_add_scalar_, foreach_add_tensor_, foreach_copy_, fused_adamw_,
};

/// Parameters that share a learning rate and weight decay.
#[derive(Debug)]
pub struct ParamGroup {
    pub name: String,
    /// VarStore names (e.g. `vlm.model.language_model.layers.0.mlp.up_proj.weight`) and the
    /// variables themselves (shallow clones share storage, so updates reach the model).
    pub params: Vec<(String, Tensor)>,
    /// The peak lr; [`AdamW::set_lr_factor`] scales it, as `LambdaLR` scales `initial_lr`.
    pub lr: f64,
    /// `None` takes [`AdamWConfig::weight_decay`].
    pub weight_decay: Option<f64>,
}

#[derive(Debug)]
struct ParamState {
    name: String,
    param: Tensor,
    /// fp32 master copy of a bf16/f16 parameter: the update runs on it (an 8-bit mantissa
    /// would round most AdamW steps away) and the parameter receives its rounded value.
    master: Option<Tensor>,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Steps this parameter took; it lags the optimizer's count while its gradient is
    /// undefined, as torch's per-parameter `step`, so its bias correction starts afresh.
    step: u64,
    /// `step` as the float32 scalar on the parameter's device that the fused kernel reads;
    /// made on first use and after a state load.
    step_tensor: Option<Tensor>,
    /// Where the gradient lives once it is in a flat buffer (fused groups; see [`flat`]).
    flat: Option<FlatSlot>,
}

#[derive(Debug)]
struct Group {
    name: String,
    peak_lr: f64,
    lr: f64,
    weight_decay: f64,
    params: Vec<ParamState>,
    /// `lr` as the float32 scalar on the group's device that a gated step reads
    /// ([`AdamW::step_gated`]); made on first use, rewritten before each such step.
    lr_tensor: Option<Tensor>,
}

/// AdamW over named parameter groups; see the module doc for the update.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    groups: Vec<Group>,
    step_count: u64,
    /// The fused groups' gradients, in flat buffers from their first step on.
    flat: Vec<FlatBuffer>,
    /// The parameters each gated step updated, oldest first, until
    /// [`AdamW::settle_gated_step`] says whether the device skipped it.
    unsettled: VecDeque<GatedUpdates>,
}

/// Gated steps queued before the oldest is settled: the one being read and the one queued
/// behind it ([`crate::train::Trainer::run`]); more means a caller forgot to settle.
const MAX_UNSETTLED: usize = 2;

/// The parameters (group, index) one gated step updated: what a replay of its captured
/// kernels updates again ([`AdamW::count_replayed_step`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GatedUpdates(Vec<(usize, usize)>);

impl AdamW {
    /// Validates hyperparameters and names (as torch does) and allocates zero moments, so
    /// that [`Self::state_tensors`] is complete from the start.
    pub fn new(groups: Vec<ParamGroup>, config: AdamWConfig) -> Result<Self, OptimError> {
        config.validate()?;
        let mut group_names = HashSet::new();
        let mut owner: HashMap<String, String> = HashMap::new();
        let mut built = Vec::with_capacity(groups.len());
        for group in groups {
            if !group_names.insert(group.name.clone()) {
                return Err(OptimError::DuplicateGroup { name: group.name });
            }
            let weight_decay = group.weight_decay.unwrap_or(config.weight_decay);
            check_rate(&format!("groups.{}.lr", group.name), group.lr)?;
            check_rate(&format!("groups.{}.weight_decay", group.name), weight_decay)?;
            let mut params = Vec::with_capacity(group.params.len());
            for (name, param) in group.params {
                if let Some(first) = owner.insert(name.clone(), group.name.clone()) {
                    let second = group.name;
                    return Err(OptimError::DuplicateParam {
                        name,
                        first,
                        second,
                    });
                }
                params.push(ParamState::new(name, param)?);
            }
            built.push(Group {
                name: group.name,
                peak_lr: group.lr,
                lr: group.lr,
                weight_decay,
                params,
                lr_tensor: None,
            });
        }
        Ok(Self {
            config,
            groups: built,
            step_count: 0,
            flat: Vec::new(),
            unsettled: VecDeque::new(),
        })
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    /// Sets the lr of the group named `group`, overriding the schedule until the next
    /// [`Self::set_lr_factor`].
    pub fn set_lr(&mut self, group: &str, lr: f64) -> Result<(), OptimError> {
        check_rate(&format!("groups.{group}.lr"), lr)?;
        let known = self.group_names();
        let found = self.groups.iter_mut().find(|g| g.name == group);
        let found = found.ok_or_else(|| OptimError::UnknownGroup {
            name: group.to_string(),
            known,
        })?;
        found.lr = lr;
        Ok(())
    }

    /// Sets every group's lr to its peak times `factor` (a schedule's `lr_factor`).
    pub fn set_lr_factor(&mut self, factor: f64) -> Result<(), OptimError> {
        check_rate("lr_factor", factor)?;
        for group in &mut self.groups {
            group.lr = group.peak_lr * factor;
        }
        Ok(())
    }

    /// The current lr of the group named `group`.
    pub fn lr(&self, group: &str) -> Option<f64> {
        self.groups.iter().find(|g| g.name == group).map(|g| g.lr)
    }

    /// `(group name, current lr)` in group order, for metrics.
    pub fn group_lrs(&self) -> Vec<(String, f64)> {
        self.groups.iter().map(|g| (g.name.clone(), g.lr)).collect()
    }

    /// How many times [`Self::step`] ran (restored by [`Self::load_state`]).
    pub fn step_count(&self) -> u64 {
        self.step_count
    }

    /// Updates every parameter that has a gradient; those without one are left as they are.
    /// In fused groups the gradients then move into flat buffers, where later backward
    /// passes accumulate them (see [`flat`]).
    pub fn step(&mut self) -> Result<(), OptimError> {
        let _guard = tch::no_grad_guard();
        self.reattach_flat_gradients()?;
        self.cast_flat_gradients()?;
        for group in &mut self.groups {
            let hyper = group.hyper(&self.config);
            let device = group.params.first().map(|s| s.param.device());
            let implementation = self
                .config
                .implementation
                .resolve(device.is_some_and(|device| device.is_cuda()));
            if implementation == AdamWImplementation::Fused {
                fused_group_update(&mut group.params, hyper, None)?;
                continue;
            }
            for state in &mut group.params {
                let grad = state.param.grad();
                if grad.defined() {
                    state.update(&grad, hyper)?;
                }
            }
        }
        self.step_count += 1;
        self.flatten_new_gradients()
    }

    /// [`Self::step`] with the decision to skip it left to the device: every group's update
    /// reads its learning rate from a tensor and leaves parameters, moments and step counts
    /// as they were where `found_inf` (one float32 element on the parameters' device: 1 for
    /// a non-finite loss or gradient, else 0) is 1, as torch's fused AdamW does behind a
    /// gradient scaler. Nothing here reads the device, so a step can be captured in a CUDA
    /// graph and replayed; the host's counts follow once [`Self::settle_gated_step`] tells
    /// whether it counted. The rates are those [`Self::write_gated_lrs`] last wrote. Every
    /// group must run the fused kernel (`optim.implementation` `fused`, or `auto` on a GPU).
    pub fn step_gated(&mut self, found_inf: &Tensor) -> Result<(), OptimError> {
        self.check_unsettled("a gated step")?;
        let _guard = tch::no_grad_guard();
        self.reattach_flat_gradients()?;
        self.cast_flat_gradients()?;
        let counts = found_inf.f_neg()?.f_add_scalar(1.0)?;
        let mut updated = Vec::new();
        for (index, group) in self.groups.iter_mut().enumerate() {
            let Some(device) = group.params.first().map(|s| s.param.device()) else {
                continue;
            };
            if self.config.implementation.resolve(device.is_cuda()) != AdamWImplementation::Fused {
                return Err(OptimError::Config {
                    key: "optim.implementation".into(),
                    message: format!(
                        "a step gated on the device needs the fused kernel; group `{}` runs per parameter",
                        group.name
                    ),
                });
            }
            let lr = group.lr_tensor.as_ref().ok_or_else(|| OptimError::Config {
                key: "optim".into(),
                message: format!(
                    "group `{}` has no learning-rate tensor: write_gated_lrs comes first",
                    group.name
                ),
            })?;
            let lr = lr.shallow_clone();
            let hyper = group.hyper(&self.config);
            let gate = Gate {
                kernel: DeviceGate { lr: &lr, found_inf },
                counts: &counts,
            };
            let active = fused_group_update(&mut group.params, hyper, Some(gate))?;
            updated.extend(active.into_iter().map(|param| (index, param)));
        }
        self.step_count += 1;
        self.unsettled.push_back(GatedUpdates(updated));
        self.flatten_new_gradients()
    }

    /// The parameters the last [`Self::step_gated`] updated, until it is settled: taken
    /// right after capturing a step, for [`Self::count_replayed_step`].
    pub fn gated_updates(&self) -> Option<GatedUpdates> {
        self.unsettled.back().cloned()
    }

    fn check_unsettled(&self, what: &str) -> Result<(), OptimError> {
        if self.unsettled.len() >= MAX_UNSETTLED {
            return Err(OptimError::Config {
                key: "optim".into(),
                message: format!(
                    "{what} ran with {} gated steps before it not settled",
                    self.unsettled.len()
                ),
            });
        }
        Ok(())
    }

    /// Counts a replay of a captured gated step on the host, as [`Self::step_gated`] counts
    /// the step it queues (the replay moved the device's counts by `1 - found_inf`); settled
    /// the same way.
    pub fn count_replayed_step(&mut self, updates: &GatedUpdates) -> Result<(), OptimError> {
        self.check_unsettled("a replayed step")?;
        self.step_count += 1;
        for &(group, param) in &updates.0 {
            self.groups[group].params[param].step += 1;
        }
        self.unsettled.push_back(updates.clone());
        Ok(())
    }

    /// Writes each group's current learning rate into the tensor [`Self::step_gated`] reads
    /// (made on first use on the group's device). Outside a captured step: a replay reads
    /// whatever these hold, so the schedule reaches it through them.
    pub fn write_gated_lrs(&mut self) -> Result<(), OptimError> {
        let _guard = tch::no_grad_guard();
        for group in &mut self.groups {
            let Some(device) = group.params.first().map(|s| s.param.device()) else {
                continue;
            };
            if group.lr_tensor.is_none() {
                group.lr_tensor = Some(Tensor::f_zeros([], (Kind::Float, device))?);
            }
            let lr = group.lr_tensor.as_ref().expect("made above");
            let _ = lr.shallow_clone().f_fill_(group.lr)?;
        }
        Ok(())
    }

    /// Whether the device skipped the oldest unsettled [`Self::step_gated`] (its
    /// `found_inf`, read back): a skipped step is taken back from the host's counts, as if it
    /// had not run. Until then the host's counts include it (the device's own counts, which
    /// the kernel reads, are right all along).
    pub fn settle_gated_step(&mut self, skipped: bool) {
        let Some(GatedUpdates(updated)) = self.unsettled.pop_front() else {
            return;
        };
        if skipped {
            self.step_count -= 1;
            for (group, param) in updated {
                self.groups[group].params[param].step -= 1;
            }
        }
    }

    /// Zeroes the gradients in place. tch cannot reset a gradient to undefined, so this is
    /// torch's `zero_grad(set_to_none=False)`: once a parameter has had a gradient, later
    /// steps update it even when no loss reached it (with a zero gradient). Flat buffers
    /// take one kernel each.
    pub fn zero_grad(&mut self) {
        self.zero_flat_gradients();
        let loose = self.groups.iter_mut().flat_map(|g| g.params.iter_mut());
        for state in loose.filter(|s| s.flat.is_none()) {
            state.param.zero_grad();
        }
    }

    /// Parameter names in group order.
    pub fn param_names(&self) -> Vec<&str> {
        self.param_states().map(|s| s.name.as_str()).collect()
    }

    /// The parameters in group order, e.g. for [`super::clip_grad_norm`].
    pub fn params(&self) -> impl Iterator<Item = &Tensor> {
        self.param_states().map(|s| &s.param)
    }

    /// Each bf16/f16 parameter's name and its fp32 master copy (what the update runs on).
    pub fn masters(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.param_states()
            .filter_map(|s| s.master.as_ref().map(|m| (s.name.as_str(), m)))
    }

    fn param_states(&self) -> impl Iterator<Item = &ParamState> {
        self.groups.iter().flat_map(|g| g.params.iter())
    }

    fn group_names(&self) -> String {
        let names: Vec<&str> = self.groups.iter().map(|g| g.name.as_str()).collect();
        names.join(", ")
    }
}

impl Group {
    /// The scalars of this group's update at its current rate.
    fn hyper(&self, config: &AdamWConfig) -> Hyper {
        Hyper {
            lr: self.lr,
            weight_decay: self.weight_decay,
            beta1: config.beta1,
            beta2: config.beta2,
            eps: config.eps,
        }
    }
}

/// The scalars of one parameter's update.
#[derive(Debug, Clone, Copy)]
struct Hyper {
    lr: f64,
    weight_decay: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl ParamState {
    fn new(name: String, param: Tensor) -> Result<Self, OptimError> {
        if !param.is_floating_point() {
            let kind = format!("{:?}", param.kind());
            return Err(OptimError::ParamKind { name, kind });
        }
        let _guard = tch::no_grad_guard();
        let master = match param.kind() {
            Kind::BFloat16 | Kind::Half => Some(param.f_to_kind(Kind::Float)?.f_detach()?),
            _ => None,
        };
        let moments_like = master.as_ref().unwrap_or(&param);
        Ok(Self {
            exp_avg: moments_like.f_zeros_like()?,
            exp_avg_sq: moments_like.f_zeros_like()?,
            name,
            param,
            master,
            step: 0,
            step_tensor: None,
            flat: None,
        })
    }

    /// One AdamW update, mirroring `_single_tensor_adam` line by line. Where torch passes a
    /// `value=` to addcmul/addcdiv (which tch does not expose), we pre-scale `tensor1` by it:
    /// the kernels compute `self + value·t1·t2` and `self + value·t1/t2`, so feeding
    /// `value·t1` with value 1 rounds identically.
    ///
    /// In-place tch ops also return the tensor they changed; `let _` drops that handle.
    fn update(&mut self, grad: &Tensor, h: Hyper) -> Result<(), OptimError> {
        self.step += 1;
        self.step_tensor = None;
        let target = self.master.as_ref().unwrap_or(&self.param).shallow_clone();
        let grad = grad.f_to_kind(target.kind())?;
        let grad = &grad;
        if h.weight_decay != 0.0 {
            let _ = target
                .shallow_clone()
                .f_mul_scalar_(1.0 - h.lr * h.weight_decay)?;
        }
        let _ = self.exp_avg.f_lerp_(grad, 1.0 - h.beta1)?;
        let _ = self.exp_avg_sq.f_mul_scalar_(h.beta2)?;
        let scaled_grad = grad.f_mul_scalar(1.0 - h.beta2)?;
        let _ = self.exp_avg_sq.f_addcmul_(&scaled_grad, grad)?;
        // Python floats: `beta ** step` and `bias_correction2 ** 0.5` are C `pow`, as here.
        let step = self.step as f64;
        let bias_correction1 = 1.0 - h.beta1.powf(step);
        let bias_correction2 = 1.0 - h.beta2.powf(step);
        let step_size = h.lr / bias_correction1;
        let bias_correction2_sqrt = bias_correction2.powf(0.5);
        let denom = self
            .exp_avg_sq
            .f_sqrt()?
            .f_div_scalar(bias_correction2_sqrt)?
            .f_add_scalar(h.eps)?;
        let scaled_exp_avg = self.exp_avg.f_mul_scalar(-step_size)?;
        let _ = target.shallow_clone().f_addcdiv_(&scaled_exp_avg, &denom)?;
        if self.master.is_some() {
            self.param.f_copy_(&target)?;
        }
        Ok(())
    }
}

/// A gated step's device-side inputs (see [`AdamW::step_gated`]).
#[derive(Clone, Copy)]
struct Gate<'a> {
    kernel: DeviceGate<'a>,
    /// `1 - found_inf`: what each step count moves by.
    counts: &'a Tensor,
}

/// One fused AdamW update of every parameter of a group that has a gradient: the parameters
/// (or their fp32 masters) are partitioned by dtype and device, as the kernel requires, and
/// the bf16 parameters then take their masters' rounded values in one multi-tensor copy.
/// With `gate` the device reads the rate and decides whether the update counts. Returns the
/// indices of the parameters updated.
fn fused_group_update(
    states: &mut [ParamState],
    h: Hyper,
    gate: Option<Gate>,
) -> Result<Vec<usize>, OptimError> {
    let mut active: Vec<(usize, &mut ParamState, Tensor)> = states
        .iter_mut()
        .enumerate()
        .filter_map(|(index, s)| {
            // A flattened gradient is always defined, and fp32 where the update needs it.
            if let Some(slot) = &s.flat {
                let grad = slot.update_grad();
                return Some((index, s, grad));
            }
            let grad = s.param.grad();
            grad.defined().then_some((index, s, grad))
        })
        .collect();
    let mut partitions: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (index, (_, state, grad)) in active.iter_mut().enumerate() {
        state.step += 1;
        let target = state.master.as_ref().unwrap_or(&state.param);
        if grad.kind() != target.kind() {
            *grad = grad.f_to_kind(target.kind())?;
        }
        if state.step_tensor.is_none() {
            let step = Tensor::from((state.step - 1) as f32).f_to_device(target.device())?;
            state.step_tensor = Some(step);
        }
        let key = format!("{:?}/{:?}", target.kind(), target.device());
        partitions.entry(key).or_default().push(index);
    }
    let hyper = FusedAdamW {
        lr: h.lr,
        beta1: h.beta1,
        beta2: h.beta2,
        weight_decay: h.weight_decay,
        eps: h.eps,
    };
    for indices in partitions.values() {
        let members: Vec<&(usize, &mut ParamState, Tensor)> =
            indices.iter().map(|&i| &active[i]).collect();
        let targets: Vec<&Tensor> = members
            .iter()
            .map(|(_, s, _)| s.master.as_ref().unwrap_or(&s.param))
            .collect();
        let grads: Vec<&Tensor> = members.iter().map(|(_, _, g)| g).collect();
        let exp_avgs: Vec<&Tensor> = members.iter().map(|(_, s, _)| &s.exp_avg).collect();
        let exp_avg_sqs: Vec<&Tensor> = members.iter().map(|(_, s, _)| &s.exp_avg_sq).collect();
        let steps: Vec<&Tensor> = members
            .iter()
            .map(|(_, s, _)| s.step_tensor.as_ref().expect("made above"))
            .collect();
        match gate {
            Some(gate) => foreach_add_tensor_(&steps, gate.counts)?,
            None => foreach_add_scalar_(&steps, 1.0)?,
        }
        fused_adamw_(
            &targets,
            &grads,
            &exp_avgs,
            &exp_avg_sqs,
            &steps,
            hyper,
            gate.map(|gate| gate.kernel),
        )?;
        let (params, masters): (Vec<&Tensor>, Vec<&Tensor>) = members
            .iter()
            .filter_map(|(_, s, _)| s.master.as_ref().map(|m| (&s.param, m)))
            .unzip();
        foreach_copy_(&params, &masters)?;
    }
    Ok(active.into_iter().map(|(index, _, _)| index).collect())
}

#[cfg(test)]
mod tests {
    use tch::Kind;

    use super::*;
    use crate::test_support::max_abs_diff;

    fn tensor(values: &[f32]) -> Tensor {
        Tensor::from_slice(values).set_requires_grad(true)
    }

    fn group(name: &str, params: &[(&str, &[f32])], lr: f64) -> ParamGroup {
        let params = params
            .iter()
            .map(|(n, v)| (n.to_string(), tensor(v)))
            .collect();
        ParamGroup {
            name: name.into(),
            params,
            lr,
            weight_decay: None,
        }
    }

    fn two_groups() -> AdamW {
        let groups = vec![
            group("vlm", &[("vlm.w", &[1.0, -2.0]), ("vlm.b", &[0.5])], 1e-3),
            group("head", &[("head.w", &[3.0, 4.0, 5.0])], 1e-2),
        ];
        AdamW::new(groups, AdamWConfig::default()).unwrap()
    }

    #[test]
    fn names_must_be_unique_and_params_floating_point() {
        let twice = vec![
            group("a", &[("p", &[1.0])], 1e-3),
            group("b", &[("p", &[1.0])], 1e-3),
        ];
        let err = AdamW::new(twice, AdamWConfig::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("`p`") && err.contains("`a`") && err.contains("`b`"),
            "{err}"
        );
        let groups = vec![group("a", &[], 1e-3), group("a", &[], 1e-3)];
        assert!(matches!(
            AdamW::new(groups, AdamWConfig::default()),
            Err(OptimError::DuplicateGroup { .. })
        ));
        let ints = ParamGroup {
            name: "a".into(),
            params: vec![("i".into(), Tensor::from_slice(&[1i64]))],
            lr: 1e-3,
            weight_decay: None,
        };
        assert!(matches!(
            AdamW::new(vec![ints], AdamWConfig::default()),
            Err(OptimError::ParamKind { .. })
        ));
    }

    #[test]
    fn group_lrs_follow_set_lr_and_the_schedule_factor() {
        let mut opt = two_groups();
        assert_eq!(
            opt.group_lrs(),
            vec![("vlm".into(), 1e-3), ("head".into(), 1e-2)]
        );
        opt.set_lr_factor(0.5).unwrap();
        assert_eq!((opt.lr("vlm"), opt.lr("head")), (Some(5e-4), Some(5e-3)));
        opt.set_lr("head", 7e-3).unwrap();
        assert_eq!(opt.lr("head"), Some(7e-3));
        let err = opt.set_lr("action", 1.0).unwrap_err().to_string();
        assert!(
            err.contains("`action`") && err.contains("vlm, head"),
            "{err}"
        );
        assert!(opt.set_lr("vlm", -1.0).is_err());
        assert_eq!(opt.lr("nope"), None);
        assert_eq!(opt.param_names(), vec!["vlm.w", "vlm.b", "head.w"]);
        assert_eq!(opt.params().count(), 3);
    }

    #[test]
    fn parameters_without_gradients_are_skipped() {
        let mut opt = two_groups();
        let params: Vec<Tensor> = opt.params().map(Tensor::shallow_clone).collect();
        let before: Vec<Tensor> = params.iter().map(Tensor::copy).collect();
        (&params[0] * 2.0).sum(Kind::Float).backward();
        opt.step().unwrap();
        assert_eq!(opt.step_count(), 1);
        assert!(!params[0].equal(&before[0]));
        assert!(params[1].equal(&before[1]) && params[2].equal(&before[2]));
        let steps: Vec<i64> = opt
            .state_tensors()
            .iter()
            .filter(|(n, _)| n.starts_with("step."))
            .map(|(_, t)| t.int64_value(&[]))
            .collect();
        assert_eq!(steps, vec![1, 0, 0]);
    }

    #[test]
    fn bf16_parameters_update_through_fp32_master_weights() {
        // Values and gradients exactly representable in bf16, so both runs see equal inputs.
        let start = [1.0f32, -0.5, 2.0, 0.25];
        let grads = [[0.5f32, -0.25, 1.0, 0.125], [-1.0, 0.5, 0.75, -0.5]];
        let p32 = Tensor::from_slice(&start).set_requires_grad(true);
        let p16 = Tensor::from_slice(&start)
            .to_kind(Kind::BFloat16)
            .set_requires_grad(true);
        let group = |name: &str, p: &Tensor| ParamGroup {
            name: name.into(),
            params: vec![("w".into(), p.shallow_clone())],
            lr: 1e-4,
            weight_decay: Some(0.1),
        };
        let mut full = AdamW::new(vec![group("g", &p32)], AdamWConfig::default()).unwrap();
        let mut half = AdamW::new(vec![group("g", &p16)], AdamWConfig::default()).unwrap();
        for g in grads {
            full.zero_grad();
            half.zero_grad();
            let g32 = Tensor::from_slice(&g);
            (&p32 * &g32).sum(Kind::Float).backward();
            (&p16 * g32.to_kind(Kind::BFloat16))
                .sum(Kind::Float)
                .backward();
            full.step().unwrap();
            half.step().unwrap();
        }
        let state: HashMap<String, Tensor> = half.state_tensors().into_iter().collect();
        let master = &state["master.w"];
        assert_eq!(master.kind(), Kind::Float);
        assert!(master.equal(&p32), "master {master:?} vs fp32 {p32:?}");
        assert!(p16.equal(&p32.to_kind(Kind::BFloat16)));
        // The steps (about 2e-4) are below bf16's resolution at these magnitudes: without
        // the master the parameters would not have moved at all.
        assert!(p16.equal(&Tensor::from_slice(&start).to_kind(Kind::BFloat16)));
        assert!(!master.equal(&Tensor::from_slice(&start)));
        // Restoring the state restores master and parameter.
        let saved: HashMap<String, Tensor> =
            state.iter().map(|(n, t)| (n.clone(), t.copy())).collect();
        let fresh = Tensor::zeros([4], (Kind::BFloat16, tch::Device::Cpu)).set_requires_grad(true);
        let mut restored = AdamW::new(vec![group("g", &fresh)], AdamWConfig::default()).unwrap();
        restored.load_state(&saved, half.step_count()).unwrap();
        assert!(fresh.equal(&p16));
        let again: HashMap<String, Tensor> = restored.state_tensors().into_iter().collect();
        assert!(again["master.w"].equal(master));
    }

    /// Runs `steps` AdamW steps with `implementation` on fresh copies of `start` (fp32 or,
    /// with `kind` BFloat16, bf16 parameters with fp32 masters); the second parameter gets
    /// no gradient on the first step, so its own step count lags. Returns the fp32 values
    /// the update produced (masters where there are some) and the state.
    fn run(
        implementation: AdamWImplementation,
        kind: Kind,
        steps: usize,
    ) -> (Vec<Tensor>, HashMap<String, Tensor>) {
        let starts = [vec![1.0f32, -0.5, 2.0, 0.25], vec![0.75f32, -3.0]];
        let params: Vec<Tensor> = starts
            .iter()
            .map(|v| Tensor::from_slice(v).to_kind(kind).set_requires_grad(true))
            .collect();
        let config = AdamWConfig {
            implementation,
            ..AdamWConfig::default()
        };
        let groups = vec![ParamGroup {
            name: "g".into(),
            params: vec![
                ("a".into(), params[0].shallow_clone()),
                ("b".into(), params[1].shallow_clone()),
            ],
            lr: 1e-2,
            weight_decay: Some(0.1),
        }];
        let mut opt = AdamW::new(groups, config).unwrap();
        for step in 0..steps {
            opt.zero_grad();
            let g = (step as f64 + 1.0) * 0.5;
            let mut loss = (&params[0] * &params[0]).sum(Kind::Float) * g;
            if step > 0 {
                loss = loss + (&params[1] * g).sum(Kind::Float);
            }
            loss.backward();
            opt.step().unwrap();
        }
        let state: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        let values = ["a", "b"]
            .iter()
            .zip(&params)
            .map(|(name, p)| match state.get(&format!("master.{name}")) {
                Some(master) => master.copy(),
                None => p.copy(),
            })
            .collect();
        (values, state)
    }

    #[test]
    fn fused_adamw_agrees_with_the_per_parameter_update() {
        for kind in [Kind::Float, Kind::BFloat16] {
            let (fused, fused_state) = run(AdamWImplementation::Fused, kind, 5);
            let (single, single_state) = run(AdamWImplementation::PerParameter, kind, 5);
            for (f, s) in fused.iter().zip(&single) {
                assert_eq!(f.kind(), Kind::Float);
                let diff = (f - s).abs().max().double_value(&[]);
                assert!(diff < 1e-6, "{kind:?}: fused {f:?} vs per-parameter {s:?}");
            }
            for (name, tensor) in &single_state {
                let diff = max_abs_diff(&fused_state[name], tensor);
                assert!(diff < 1e-6, "{kind:?}: state `{name}` differs by {diff}");
            }
            // The lagging parameter took one step fewer, in both forms.
            assert_eq!(fused_state["step.b"].int64_value(&[]), 4);
            // The bf16 parameters hold their masters' rounded values.
            if kind == Kind::BFloat16 {
                assert!(fused[0].abs().sum(Kind::Float).double_value(&[]) > 0.0);
            }
        }
    }

    fn fused(params: &[(&str, &Tensor)]) -> AdamW {
        let groups = vec![ParamGroup {
            name: "g".into(),
            params: params
                .iter()
                .map(|(n, p)| (n.to_string(), p.shallow_clone()))
                .collect(),
            lr: 1e-2,
            weight_decay: Some(0.1),
        }];
        let config = AdamWConfig {
            implementation: AdamWImplementation::Fused,
            ..AdamWConfig::default()
        };
        AdamW::new(groups, config).unwrap()
    }

    /// Four steps whose second has a non-finite gradient: skipped by the host (no step) or
    /// on the device (`step_gated` with found_inf = 1, then settled), the parameters, the
    /// moments and every step count end the same, in fp32 and with bf16 parameters.
    #[test]
    fn a_replayed_step_is_counted_as_the_step_it_replays() {
        let a = Tensor::from_slice(&[1.0f32, -0.5]).set_requires_grad(true);
        let b = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let counts = |opt: &AdamW| -> Vec<(String, i64)> {
            let steps = opt.state_tensors().into_iter();
            let steps = steps.filter(|(name, _)| name.starts_with("step."));
            steps.map(|(name, t)| (name, t.int64_value(&[]))).collect()
        };
        let mut opt = fused(&[("a", &a), ("b", &b)]);
        opt.write_gated_lrs().unwrap();
        // Only `a` has a gradient: a replay updates what the captured step updated.
        (&a * &a).sum(Kind::Float).backward();
        assert_eq!(opt.gated_updates(), None);
        opt.step_gated(&Tensor::from(0.0f32)).unwrap();
        let updates = opt.gated_updates().unwrap();
        opt.settle_gated_step(false);
        // Two replays queued, settled oldest first: the first counts, the second is skipped.
        opt.count_replayed_step(&updates).unwrap();
        opt.count_replayed_step(&updates).unwrap();
        assert!(opt.count_replayed_step(&updates).is_err());
        assert_eq!(opt.step_count(), 3);
        opt.settle_gated_step(false);
        opt.settle_gated_step(true);
        assert_eq!(opt.step_count(), 2);
        assert_eq!(
            counts(&opt),
            vec![("step.a".into(), 2), ("step.b".into(), 0)]
        );
    }

    #[test]
    fn a_step_gated_on_the_device_skips_as_the_host_does() {
        for kind in [Kind::Float, Kind::BFloat16] {
            let run = |gated: bool| {
                let a = Tensor::from_slice(&[1.0f32, -0.5, 2.0, 0.25])
                    .to_kind(kind)
                    .set_requires_grad(true);
                let b = Tensor::from_slice(&[0.75f32, -3.0])
                    .to_kind(kind)
                    .set_requires_grad(true);
                let mut opt = fused(&[("a", &a), ("b", &b)]);
                for step in 0..4 {
                    opt.set_lr_factor(1.0 - 0.2 * step as f64).unwrap();
                    opt.zero_grad();
                    let scale = if step == 1 {
                        f64::NAN
                    } else {
                        step as f64 + 1.0
                    };
                    ((&a * &a).sum(Kind::Float) * scale + (&b * 0.5).sum(Kind::Float)).backward();
                    let skipped = step == 1;
                    if gated {
                        let found_inf = Tensor::from(if skipped { 1.0f32 } else { 0.0 });
                        opt.write_gated_lrs().unwrap();
                        opt.step_gated(&found_inf).unwrap();
                        opt.settle_gated_step(skipped);
                    } else if !skipped {
                        opt.step().unwrap();
                    }
                }
                let state: BTreeMap<String, Tensor> = opt.state_tensors().into_iter().collect();
                (opt.step_count(), state, [a, b])
            };
            let (host_steps, host_state, host_params) = run(false);
            let (device_steps, device_state, device_params) = run(true);
            assert_eq!((host_steps, device_steps), (3, 3), "{kind:?}");
            assert_eq!(
                host_state.keys().collect::<Vec<_>>(),
                device_state.keys().collect::<Vec<_>>()
            );
            for (name, host) in &host_state {
                // The gated kernel reads its rate as float32.
                let diff = max_abs_diff(host, &device_state[name]);
                assert!(diff < 1e-6, "{kind:?} {name}: max |diff| {diff}");
            }
            for (host, device) in host_params.iter().zip(&device_params) {
                assert!(host.to_kind(Kind::Float).allclose(
                    &device.to_kind(Kind::Float),
                    1e-6,
                    1e-6,
                    false
                ));
                assert!(
                    device.isfinite().all().int64_value(&[]) == 1,
                    "{kind:?}: {device}"
                );
            }
        }
    }

    #[test]
    fn a_gated_step_needs_the_fused_kernel_and_its_settling() {
        let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
        let mut per_parameter = AdamW::new(
            vec![ParamGroup {
                name: "g".into(),
                params: vec![("a".into(), a.shallow_clone())],
                lr: 1e-2,
                weight_decay: None,
            }],
            AdamWConfig::default(),
        )
        .unwrap();
        (&a * &a).sum(Kind::Float).backward();
        let found_inf = Tensor::from(0.0f32);
        let error = per_parameter
            .step_gated(&found_inf)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("optim.implementation") && error.contains("`g`"),
            "{error}"
        );

        let mut opt = fused(&[("a", &a)]);
        let error = opt.step_gated(&found_inf).unwrap_err().to_string();
        assert!(error.contains("write_gated_lrs"), "{error}");
        opt.write_gated_lrs().unwrap();
        // One step may be queued behind the one being read, not two.
        opt.step_gated(&found_inf).unwrap();
        opt.step_gated(&found_inf).unwrap();
        let error = opt.step_gated(&found_inf).unwrap_err().to_string();
        assert!(error.contains("settled"), "{error}");
        // Settled oldest first.
        opt.settle_gated_step(false);
        opt.settle_gated_step(true);
        opt.step_gated(&found_inf).unwrap();
        opt.settle_gated_step(true);
        assert_eq!(opt.step_count(), 1);
    }

    #[test]
    fn fused_gradients_move_into_flat_buffers_that_backward_fills() {
        let a = Tensor::from_slice(&[1.0f32, -0.5, 2.0, 0.25])
            .view([2, 2])
            .set_requires_grad(true);
        let b = Tensor::from_slice(&[0.75f32, -3.0]).set_requires_grad(true);
        let h = Tensor::from_slice(&[0.5f32, 1.5])
            .to_kind(Kind::BFloat16)
            .set_requires_grad(true);
        let mut opt = fused(&[("a", &a), ("b", &b), ("h", &h)]);
        let loss = |scale: f64, with_b: bool| {
            let mut loss = (&a * &a).sum(Kind::Float) * scale + h.sum(Kind::Float) * scale;
            if with_b {
                loss = loss + (&b * scale).sum(Kind::Float);
            }
            loss.backward();
        };
        loss(1.0, false);
        assert_eq!(opt.flat_gradient_buffers(), 0, "no buffer before a step");
        opt.step().unwrap();
        // fp32 and bf16 gradients in a buffer each; `b` has had no gradient yet.
        assert_eq!(opt.flat_gradient_buffers(), 2);
        opt.zero_grad();
        assert_eq!(a.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
        loss(2.0, false);
        let grads = opt.gradients().unwrap();
        assert_eq!(grads.len(), 2, "two buffers and `b` without a gradient");
        // Backward wrote into the buffers: d(2·Σa²)/da = 4a, d(2·Σh)/dh = 2.
        let of_kind = |kind| grads.iter().find(|g| g.kind() == kind).unwrap();
        let expected = (&a * 4.0).detach().view([-1]);
        assert!(of_kind(Kind::Float).equal(&expected), "{grads:?}");
        let twos = Tensor::from_slice(&[2.0f32, 2.0]).to_kind(Kind::BFloat16);
        assert!(of_kind(Kind::BFloat16).equal(&twos), "{grads:?}");
        opt.step().unwrap();
        opt.zero_grad();
        // `b`'s first gradient: a buffer of its own after this step, its step count lagging.
        loss(1.0, true);
        assert_eq!(opt.gradients().unwrap().len(), 3);
        opt.step().unwrap();
        assert_eq!(opt.flat_gradient_buffers(), 3);
        let state: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        assert_eq!(state["step.a"].int64_value(&[]), 3);
        assert_eq!(state["step.b"].int64_value(&[]), 1);
    }

    #[test]
    fn a_replaced_flat_gradient_is_copied_back_into_its_buffer() {
        let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
        let mut opt = fused(&[("a", &a)]);
        (&a * 3.0).sum(Kind::Float).backward();
        opt.step().unwrap();
        let replacement = Tensor::from_slice(&[5.0f32, -6.0]);
        crate::aten_ext::set_grad(&a, &replacement).unwrap();
        let grads = opt.gradients().unwrap();
        assert!(grads[0].equal(&replacement), "{:?}", grads[0]);
        assert_eq!(a.grad().data_ptr(), grads[0].data_ptr());
        let err = crate::aten_ext::set_grad(&a, &Tensor::from_slice(&[1.0f32]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("set_grad") && err.contains("[1]"), "{err}");
    }

    #[test]
    fn per_parameter_groups_keep_their_own_gradients() {
        let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
        let groups = vec![group("g", &[], 1e-2)]
            .into_iter()
            .map(|mut g| {
                g.params.push(("a".into(), a.shallow_clone()));
                g
            })
            .collect();
        let mut opt = AdamW::new(groups, AdamWConfig::default()).unwrap();
        (&a * 3.0).sum(Kind::Float).backward();
        opt.step().unwrap();
        assert_eq!(opt.flat_gradient_buffers(), 0);
        assert_eq!(opt.gradients().unwrap().len(), 1);
    }

    #[test]
    fn auto_picks_the_fused_kernel_only_on_a_gpu() {
        let auto = AdamWImplementation::Auto;
        assert_eq!(auto.resolve(false), AdamWImplementation::PerParameter);
        assert_eq!(auto.resolve(true), AdamWImplementation::Fused);
        let per = AdamWImplementation::PerParameter;
        assert_eq!(per.resolve(true), per);
        let config: AdamWConfig = serde_json::from_str(r#"{"implementation": "fused"}"#).unwrap();
        assert_eq!(config.implementation, AdamWImplementation::Fused);
        assert!(serde_json::from_str::<AdamWConfig>(r#"{"implementation": "apex"}"#).is_err());
    }

    #[test]
    fn a_fused_run_resumes_from_its_state() {
        // Steps 1-3, save, load into a fresh optimizer, steps 4-5: the step tensors the
        // fused kernel reads are rebuilt from the loaded counts.
        let (straight, _) = run(AdamWImplementation::Fused, Kind::Float, 5);
        let p = Tensor::from_slice(&[1.0f32, -0.5, 2.0, 0.25]).set_requires_grad(true);
        let config = AdamWConfig {
            implementation: AdamWImplementation::Fused,
            ..AdamWConfig::default()
        };
        let make = |p: &Tensor| {
            let groups = vec![ParamGroup {
                name: "g".into(),
                params: vec![("a".into(), p.shallow_clone())],
                lr: 1e-2,
                weight_decay: Some(0.1),
            }];
            AdamW::new(groups, config.clone()).unwrap()
        };
        let step = |opt: &mut AdamW, p: &Tensor, i: usize| {
            opt.zero_grad();
            ((p * p).sum(Kind::Float) * ((i as f64 + 1.0) * 0.5)).backward();
            opt.step().unwrap();
        };
        let mut first = make(&p);
        for i in 0..3 {
            step(&mut first, &p, i);
        }
        let saved: HashMap<String, Tensor> = first
            .state_tensors()
            .into_iter()
            .map(|(n, t)| (n, t.copy()))
            .collect();
        let q = p.detach().copy().set_requires_grad(true);
        let mut second = make(&q);
        second.load_state(&saved, 3).unwrap();
        for i in 3..5 {
            step(&mut second, &q, i);
        }
        assert!(
            q.allclose(&straight[0], 0.0, 1e-7, false),
            "{q:?} vs {:?}",
            straight[0]
        );
    }
}
