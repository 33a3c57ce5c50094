//! The EMA target pathway: copies of the VLM θ̄, the prediction projector φ̄ and the dynamics
//! tokens Q̄, in a `VarStore` of their own that no optimizer ever sees.
//!
//! The copies start equal to the online weights and change only by the EMA rule
//! Θ̄ ← μΘ̄ + (1 − μ)Θ after each optimizer step. They never require gradient and run under
//! `no_grad` (the pathway has no dropout or other train-only behaviour, so "eval mode" is
//! its only mode).

use std::collections::HashMap;

use tch::{Device, Kind, Tensor, nn};

use super::config::SgWamConfig;
use super::policy::{DYNAMICS_TOKENS, PREDICTOR_PROJECTOR, VLM, encode_with_dynamics_tokens};
use super::world_predictor::PredictionProjector;
use crate::aten_ext::{foreach_copy_, foreach_lerp_scalar_, foreach_lerp_tensor_};
use crate::error::ModelError;
use crate::optim::OptimError;
use crate::qwen3_5::{MultimodalBatch, Qwen3_5Config, Qwen3_5Model};

/// The EMA rule's weight 1 − μ: a host scalar, or a tensor the device reads.
#[derive(Clone, Copy)]
enum Weight<'a> {
    Host(f64),
    Device(&'a Tensor),
}

#[derive(Debug)]
pub struct EmaTarget {
    pub vs: nn::VarStore,
    vlm: Qwen3_5Model,
    projector: PredictionProjector,
    tokens: Tensor,
    momentum: f64,
    /// `(ema, online)` variable pairs, matched by name.
    pairs: Vec<(Tensor, Tensor)>,
    /// The variable name of each pair.
    names: Vec<String>,
    /// fp32 masters of the pairs' EMA side when the pathway computes in bf16 (see
    /// [`Self::convert_to_bf16`]), in `pairs` order.
    masters: Option<Vec<Tensor>>,
    /// The optimizer's fp32 masters of the pairs' online side, in `pairs` order, when the
    /// online parameters are bf16 (see [`Self::follow_masters`]).
    online_masters: Option<Vec<Tensor>>,
}

impl EmaTarget {
    /// Builds the copies and initialises them from `online` (the policy's `VarStore`).
    pub fn new(
        config: &SgWamConfig,
        backbone: &Qwen3_5Config,
        online: &nn::VarStore,
        device: Device,
    ) -> Result<Self, ModelError> {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let vlm = Qwen3_5Model::new(&(&root / VLM), backbone);
        let d = backbone.text_config.hidden_size;
        let projector = PredictionProjector::new(
            &root / PREDICTOR_PROJECTOR,
            d,
            config.world_model.latent_dim,
        );
        let tokens = root.zeros_no_train(DYNAMICS_TOKENS, &[config.n_dynamics_tokens, d]);
        let online_vars = online.variables();
        let mut pairs = Vec::new();
        let mut names = Vec::new();
        for (name, ema) in vs.variables() {
            let source = online_vars.get(&name).ok_or_else(|| ModelError::Input {
                name: name.clone(),
                message: "the EMA pathway has a variable the online policy lacks".into(),
            })?;
            pairs.push((ema, source.shallow_clone()));
            names.push(name);
        }
        let mut target = Self {
            vs,
            vlm,
            projector,
            tokens,
            momentum: config.world_model.ema_momentum,
            pairs,
            names,
            masters: None,
            online_masters: None,
        };
        target.vs.freeze();
        target.copy_from_online();
        Ok(target)
    }

    /// Θ̄ ← Θ: used at initialisation.
    pub fn copy_from_online(&self) {
        tch::no_grad(|| {
            for (ema, online) in &self.pairs {
                ema.shallow_clone().copy_(&online.to_kind(ema.kind()));
            }
        });
    }

    /// Θ̄ ← μΘ̄ + (1 − μ)Θ, once per optimizer step, as multi-tensor kernels (a few launches
    /// on a GPU instead of three per tensor). With fp32 masters the rule runs on them and the
    /// bf16 copies take their rounded values: with μ = 0.999 a bf16 EMA would round nearly
    /// every update away. Θ is then the optimizer's fp32 master of each online parameter
    /// when [`Self::follow_masters`] gave them (the bf16 parameter is its rounding), else
    /// the online parameter itself.
    pub fn update(&self) -> Result<(), OptimError> {
        self.apply_rule(Weight::Host(1.0 - self.momentum))
    }

    /// [`Self::update`] skipped on the device where `found_inf` (one float32 element on the
    /// pathway's device: 1 for a step the optimizer skipped, see
    /// [`crate::optim::AdamW::step_gated`]) is 1: the rule's weight becomes
    /// (1 − μ)(1 − found_inf), so nothing is read back and the update can be replayed from a
    /// CUDA graph.
    pub fn update_gated(&self, found_inf: &Tensor) -> Result<(), OptimError> {
        let weight = found_inf
            .f_neg()?
            .f_add_scalar(1.0)?
            .f_mul_scalar(1.0 - self.momentum)?;
        self.apply_rule(Weight::Device(&weight))
    }

    fn apply_rule(&self, weight: Weight) -> Result<(), OptimError> {
        let _guard = tch::no_grad_guard();
        let online: Vec<Tensor> = match (&self.online_masters, &self.masters) {
            (Some(sources), _) => sources.iter().map(Tensor::shallow_clone).collect(),
            (None, Some(_)) => self
                .pairs
                .iter()
                .map(|(_, online)| online.to_kind(Kind::Float))
                .collect(),
            (None, None) => self.pairs.iter().map(|(_, o)| o.shallow_clone()).collect(),
        };
        let online: Vec<&Tensor> = online.iter().collect();
        let ema: Vec<&Tensor> = self.pairs.iter().map(|(ema, _)| ema).collect();
        let lerp = |targets: &[&Tensor]| match weight {
            Weight::Host(weight) => foreach_lerp_scalar_(targets, &online, weight),
            Weight::Device(weight) => foreach_lerp_tensor_(targets, &online, weight),
        };
        match &self.masters {
            Some(masters) => {
                let masters: Vec<&Tensor> = masters.iter().collect();
                lerp(&masters)?;
                foreach_copy_(&ema, &masters)?;
            }
            None => lerp(&ema)?,
        }
        Ok(())
    }

    /// Makes [`Self::update`] follow the optimizer's fp32 master weights (`master(name)` for
    /// each online parameter the pathway copies) instead of their bf16 roundings. Every pair
    /// must have one, else nothing changes and the names without one are returned.
    pub fn follow_masters<'a>(
        &mut self,
        master: impl Fn(&str) -> Option<&'a Tensor>,
    ) -> Result<(), Vec<String>> {
        let found: Vec<Option<Tensor>> = self
            .names
            .iter()
            .map(|name| master(name).map(Tensor::shallow_clone))
            .collect();
        let missing: Vec<String> = self
            .names
            .iter()
            .zip(&found)
            .filter(|(_, m)| m.is_none())
            .map(|(n, _)| n.clone())
            .collect();
        if !missing.is_empty() {
            return Err(missing);
        }
        self.online_masters = Some(found.into_iter().flatten().collect());
        Ok(())
    }

    /// Makes the pathway compute in bf16 while keeping fp32 masters of every EMA tensor
    /// (the values [`Self::named_tensors`] then returns and checkpoints hold).
    pub fn convert_to_bf16(&mut self) {
        let masters = tch::no_grad(|| {
            self.pairs
                .iter()
                .map(|(ema, _)| ema.to_kind(tch::Kind::Float).detach())
                .collect()
        });
        self.vs.bfloat16();
        self.masters = Some(masters);
    }

    /// After the masters were overwritten (a resume), gives the bf16 copies their values.
    pub fn refresh_from_masters(&self) {
        if let Some(masters) = &self.masters {
            tch::no_grad(|| {
                for ((ema, _), master) in self.pairs.iter().zip(masters) {
                    ema.shallow_clone().copy_(master);
                }
            });
        }
    }

    /// z̄_{t+Δ} = P̄(H̄^Q) for the future observation and the same language: `[B, N_q, d]`.
    pub fn target_latents(&self, future: &MultimodalBatch) -> Result<Tensor, ModelError> {
        tch::no_grad(|| {
            let context = encode_with_dynamics_tokens(&self.vlm, &self.tokens, future)?;
            Ok(self.projector.forward(&context.dynamics_states()))
        })
    }

    /// The EMA parameters by name (`vlm.*`, `predictor_projector.*`, `dynamics_tokens`): the
    /// fp32 masters when the pathway computes in bf16 (call [`Self::refresh_from_masters`]
    /// after writing into them).
    pub fn named_tensors(&self) -> HashMap<String, Tensor> {
        let Some(masters) = &self.masters else {
            return self.vs.variables();
        };
        self.names
            .iter()
            .zip(masters)
            .map(|(name, master)| (name.clone(), master.shallow_clone()))
            .collect()
    }
}
