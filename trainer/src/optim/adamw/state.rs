//! Exporting and restoring AdamW's state, so that a resumed run continues bit for bit.
//!
//! The state is flat named tensors (what a safetensors checkpoint holds) plus the step count:
//! per parameter its two moments and its own step, which torch also keeps per parameter
//! and which the bias correction needs.

use std::collections::{HashMap, HashSet};

use tch::{Device, Kind, Tensor};

use super::AdamW;
use crate::optim::OptimError;

impl AdamW {
    /// Every state tensor by name: `exp_avg.<param>` and `exp_avg_sq.<param>` (aliasing the
    /// live moments: copy them to keep a snapshot while training goes on), `step.<param>`
    /// (a 0-dim int64 on the CPU) and, for bf16/f16 parameters, `master.<param>` (the fp32
    /// master weights; restoring them restores the parameter). With [`Self::step_count`] this is the whole state.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut tensors = Vec::with_capacity(3 * self.param_states().count());
        for s in self.param_states() {
            tensors.push((format!("exp_avg.{}", s.name), s.exp_avg.shallow_clone()));
            tensors.push((
                format!("exp_avg_sq.{}", s.name),
                s.exp_avg_sq.shallow_clone(),
            ));
            let step = Tensor::scalar_tensor(s.step as i64, (Kind::Int64, Device::Cpu));
            tensors.push((format!("step.{}", s.name), step));
            if let Some(master) = &s.master {
                tensors.push((format!("master.{}", s.name), master.shallow_clone()));
            }
        }
        tensors
    }

    /// Restores the state written by [`Self::state_tensors`]. Checks everything before
    /// changing anything, so on error the optimizer is as it was. Moments are copied into our
    /// tensors, taking our device and kind.
    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        step_count: u64,
    ) -> Result<(), OptimError> {
        let steps = self.check_state(tensors, step_count)?;
        let _guard = tch::no_grad_guard();
        let states = self.groups.iter_mut().flat_map(|g| g.params.iter_mut());
        for (state, step) in states.zip(steps) {
            state
                .exp_avg
                .f_copy_(&tensors[&format!("exp_avg.{}", state.name)])?;
            state
                .exp_avg_sq
                .f_copy_(&tensors[&format!("exp_avg_sq.{}", state.name)])?;
            state.step = step;
            state.step_tensor = None;
            if let Some(master) = &mut state.master {
                master.f_copy_(&tensors[&format!("master.{}", state.name)])?;
                state.param.f_copy_(master)?;
            }
        }
        self.step_count = step_count;
        Ok(())
    }

    /// The per-parameter steps of `tensors`, in parameter order, once every entry is known
    /// to be present, of the right shape and in range.
    fn check_state(
        &self,
        tensors: &HashMap<String, Tensor>,
        step_count: u64,
    ) -> Result<Vec<u64>, OptimError> {
        let mut expected = Vec::new();
        for s in self.param_states() {
            expected.push((format!("exp_avg.{}", s.name), s.param.size()));
            expected.push((format!("exp_avg_sq.{}", s.name), s.param.size()));
            expected.push((format!("step.{}", s.name), Vec::new()));
            if s.master.is_some() {
                expected.push((format!("master.{}", s.name), s.param.size()));
            }
        }
        let missing: Vec<&String> = expected
            .iter()
            .map(|(n, _)| n)
            .filter(|n| !tensors.contains_key(*n))
            .collect();
        if let Some(first) = missing.first() {
            let (name, more) = ((*first).clone(), missing.len() - 1);
            return Err(OptimError::MissingState { name, more });
        }
        let known: HashSet<&String> = expected.iter().map(|(n, _)| n).collect();
        let mut unexpected: Vec<&String> = tensors.keys().filter(|n| !known.contains(n)).collect();
        unexpected.sort();
        if let Some(name) = unexpected.first() {
            return Err(OptimError::UnexpectedState {
                name: (*name).clone(),
            });
        }
        let mut steps = Vec::new();
        for (name, shape) in expected {
            let tensor = &tensors[&name];
            if tensor.size() != shape {
                let found = tensor.size();
                return Err(OptimError::StateShape {
                    name,
                    expected: shape,
                    found,
                });
            }
            if name.starts_with("step.") {
                steps.push(checked_step(&name, tensor, step_count)?);
            }
        }
        Ok(steps)
    }
}

fn checked_step(name: &str, tensor: &Tensor, step_count: u64) -> Result<u64, OptimError> {
    let step = tensor.f_int64_value(&[])?;
    match u64::try_from(step) {
        Ok(step) if step <= step_count => Ok(step),
        _ => Err(OptimError::StateValue {
            name: name.to_string(),
            message: format!("step {step} is not in [0, {step_count}] (the optimizer's steps)"),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{AdamWConfig, ParamGroup};

    /// The optimizer of the tests, over `[vlm.w (2), vlm.b (1), head.w (3)]`.
    fn optimizer(params: Vec<Tensor>) -> AdamW {
        let mut params = params.into_iter();
        let mut next = |name: &str| (name.to_string(), params.next().unwrap());
        let vlm = vec![next("vlm.w"), next("vlm.b")];
        let head = vec![next("head.w")];
        let groups = vec![
            ParamGroup {
                name: "vlm".into(),
                params: vlm,
                lr: 1e-3,
                weight_decay: Some(0.1),
            },
            ParamGroup {
                name: "head".into(),
                params: head,
                lr: 1e-2,
                weight_decay: None,
            },
        ];
        AdamW::new(groups, AdamWConfig::default()).unwrap()
    }

    fn two_groups() -> AdamW {
        let make = |values: &[f32]| Tensor::from_slice(values).set_requires_grad(true);
        optimizer(vec![
            make(&[1.0, -2.0]),
            make(&[0.5]),
            make(&[3.0, 4.0, 5.0]),
        ])
    }

    /// Deep copies of `opt`'s parameters, as fresh leaves, for a second optimizer.
    fn copied_params(opt: &AdamW) -> Vec<Tensor> {
        opt.params()
            .map(|p| p.detach().copy().set_requires_grad(true))
            .collect()
    }

    /// A loss whose gradients change as the parameters move.
    fn train_step(opt: &mut AdamW, factor: f64) {
        opt.zero_grad();
        let loss = opt
            .params()
            .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |acc, p| {
                acc + (p - 0.25).pow_tensor_scalar(2).sum(Kind::Float) + p.sin().sum(Kind::Float)
            });
        loss.backward();
        opt.set_lr_factor(factor).unwrap();
        opt.step().unwrap();
    }

    #[test]
    fn resuming_from_saved_state_is_bit_identical() {
        let factors = [0.0, 0.5, 1.0, 0.9, 0.6, 0.3];
        let mut straight = two_groups();
        for &f in &factors[..3] {
            train_step(&mut straight, f);
        }
        // Through a safetensors file, as a checkpoint would, to cover the 0-dim int64 steps.
        let path =
            std::env::temp_dir().join(format!("sgwam-adamw-{}.safetensors", std::process::id()));
        Tensor::write_safetensors(&straight.state_tensors(), &path).unwrap();
        let saved: HashMap<String, Tensor> = Tensor::read_safetensors(&path)
            .unwrap()
            .into_iter()
            .collect();
        std::fs::remove_file(&path).unwrap();

        let mut resumed = optimizer(copied_params(&straight));
        resumed.load_state(&saved, straight.step_count()).unwrap();
        assert_eq!(resumed.step_count(), 3);
        // Without the state, Adam restarts from zero moments and the runs part.
        let mut cold = optimizer(copied_params(&straight));
        for &f in &factors[3..] {
            train_step(&mut straight, f);
            train_step(&mut resumed, f);
            train_step(&mut cold, f);
        }
        assert!(
            !straight
                .params()
                .zip(cold.params())
                .all(|(a, b)| a.equal(b))
        );
        for (a, b) in straight.params().zip(resumed.params()) {
            assert!(a.equal(b), "{a:?} != {b:?}");
        }
        for ((na, a), (nb, b)) in straight
            .state_tensors()
            .iter()
            .zip(resumed.state_tensors().iter())
        {
            assert_eq!(na, nb);
            assert!(a.equal(b), "{na}");
        }
    }

    #[test]
    fn load_state_names_what_is_wrong_and_changes_nothing() {
        let mut opt = two_groups();
        let good: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        let mut missing = good
            .iter()
            .map(|(n, t)| (n.clone(), t.copy()))
            .collect::<HashMap<_, _>>();
        missing.remove("exp_avg_sq.vlm.b");
        missing.remove("step.head.w");
        let err = opt.load_state(&missing, 0).unwrap_err().to_string();
        assert!(
            err.contains("exp_avg_sq.vlm.b") && err.contains("1 more"),
            "{err}"
        );

        let mut shaped = good
            .iter()
            .map(|(n, t)| (n.clone(), t.copy()))
            .collect::<HashMap<_, _>>();
        shaped.insert(
            "exp_avg.head.w".into(),
            Tensor::zeros([2], (Kind::Float, Device::Cpu)),
        );
        let err = opt.load_state(&shaped, 0).unwrap_err().to_string();
        assert!(err.contains("exp_avg.head.w") && err.contains("[2]") && err.contains("[3]"));

        let mut extra = good
            .iter()
            .map(|(n, t)| (n.clone(), t.copy()))
            .collect::<HashMap<_, _>>();
        extra.insert(
            "exp_avg.vlm.gone".into(),
            Tensor::zeros([1], (Kind::Float, Device::Cpu)),
        );
        let err = opt.load_state(&extra, 0).unwrap_err().to_string();
        assert!(err.contains("exp_avg.vlm.gone"), "{err}");

        let mut ahead = good
            .iter()
            .map(|(n, t)| (n.clone(), t.copy()))
            .collect::<HashMap<_, _>>();
        ahead.insert(
            "exp_avg.vlm.w".into(),
            Tensor::ones([2], (Kind::Float, Device::Cpu)),
        );
        ahead.insert(
            "step.vlm.w".into(),
            Tensor::scalar_tensor(3, (Kind::Int64, Device::Cpu)),
        );
        let err = opt.load_state(&ahead, 2).unwrap_err().to_string();
        assert!(
            err.contains("step.vlm.w") && err.contains("step 3"),
            "{err}"
        );
        // Nothing was copied by the failed loads.
        let state: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        assert_eq!(
            state["exp_avg.vlm.w"]
                .abs()
                .sum(Kind::Float)
                .double_value(&[]),
            0.0
        );
        assert_eq!(opt.step_count(), 0);
    }
}
