//! The flow-matching action expert: a DiT over the H action tokens that cross-attends to the
//! full VLM context H_t (visual, language and dynamics-token states).
//!
//! Convention (the paper's, and starVLA/GR00T's): A_τ = τ·A + (1 − τ)·ε, velocity target
//! A − ε, τ = 0 is pure noise. Inference integrates dA/dτ = v(A_τ, τ, H_t) from τ = 0 to 1 with
//! Euler steps.

use tch::{Kind, Tensor, nn, nn::Module};

use super::config::{ActionExpertConfig, TauSampling};
use super::layers::{AdaptiveLayerNorm, FeedForward, MultiHeadAttention, sinusoidal_embedding};
use crate::qwen3_5::upload::upload;

/// The flow-matching draws of one batch: τ `[B·K]` and ε `[B·K, H, action_dim]`, sample-major
/// (see [`ActionExpert::sample_flow_noise`]). Tensors of their own, so a step can be handed
/// them on the device before it starts (a replayed CUDA graph reads its inputs, it draws
/// nothing on the host).
#[derive(Debug)]
pub struct FlowDraws {
    pub tau: Tensor,
    pub noise: Tensor,
}

impl FlowDraws {
    /// Each tensor through `f` (moving, copying).
    pub fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> Self {
        Self {
            tau: f(&self.tau),
            noise: f(&self.noise),
        }
    }
}

/// How a deployed chunk is integrated, overriding the checkpoint's
/// `model.action_expert.inference_noise_scale` and `inference_steps` where given (the
/// `--noise-scale` and `--inference-steps` flags of the tools that act or probe).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct InferenceSettings {
    /// Scale of the noise each chunk starts from: 1 samples, 0 is one deterministic chunk.
    pub noise_scale: Option<f64>,
    /// Euler steps from noise to actions.
    pub steps: Option<i64>,
}

impl InferenceSettings {
    pub fn is_empty(&self) -> bool {
        self.noise_scale.is_none() && self.steps.is_none()
    }
}

/// Width of the sinusoidal time features before the time MLP.
const TIME_FEATURES: i64 = 256;
/// τ ∈ [0, 1] is scaled to the [0, 1000] range diffusion time embeddings are tuned for.
const TIME_SCALE: f64 = 1000.0;

#[derive(Debug)]
struct DitBlock {
    norm1: AdaptiveLayerNorm,
    attention: MultiHeadAttention,
    norm2: nn::LayerNorm,
    feed_forward: FeedForward,
    self_attention: bool,
}

/// The DiT action expert.
#[derive(Debug)]
pub struct ActionExpert {
    config: ActionExpertConfig,
    context_proj: nn::Linear,
    time_fc1: nn::Linear,
    time_fc2: nn::Linear,
    action_in: nn::Linear,
    action_time_fc: nn::Linear,
    action_mix: nn::Linear,
    position: Tensor,
    blocks: Vec<DitBlock>,
    out_modulation: nn::Linear,
    out_proj: nn::Linear,
}

impl ActionExpert {
    pub fn new(path: nn::Path, config: &ActionExpertConfig, context_width: i64) -> Self {
        let w = config.width;
        let blocks = (0..config.depth)
            .map(|i| {
                let block = &path / "blocks" / i;
                DitBlock {
                    norm1: AdaptiveLayerNorm::new(&block / "norm1", w, w),
                    attention: MultiHeadAttention::new(&block / "attention", w, config.heads),
                    norm2: nn::layer_norm(&block / "norm2", vec![w], Default::default()),
                    feed_forward: FeedForward::new(&block / "feed_forward", w),
                    self_attention: config.interleave_self_attention && i % 2 == 1,
                }
            })
            .collect();
        Self {
            config: config.clone(),
            context_proj: nn::linear(&path / "context_proj", context_width, w, Default::default()),
            time_fc1: nn::linear(
                &path / "time_embedding" / "fc1",
                TIME_FEATURES,
                w,
                Default::default(),
            ),
            time_fc2: nn::linear(&path / "time_embedding" / "fc2", w, w, Default::default()),
            action_in: nn::linear(
                &path / "action_in",
                config.action_dim,
                w,
                Default::default(),
            ),
            action_time_fc: nn::linear(&path / "action_time", 2 * w, w, Default::default()),
            action_mix: nn::linear(&path / "action_mix", w, w, Default::default()),
            position: path.var(
                "position_embedding",
                &[config.horizon, w],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            blocks,
            out_modulation: nn::linear(&path / "out_modulation", w, 2 * w, Default::default()),
            out_proj: nn::linear(&path / "out_proj", w, config.action_dim, Default::default()),
        }
    }

    /// The predicted velocity `[B, H, action_dim]` at noisy actions `[B, H, action_dim]` and
    /// times `tau` `[B]`, given the VLM context `[B, T, D]` and its mask `[B, T]`.
    pub fn velocity(
        &self,
        noisy_actions: &Tensor,
        tau: &Tensor,
        context: &Tensor,
        context_mask: Option<&Tensor>,
    ) -> Tensor {
        let context = self.project_context(context);
        self.velocity_projected(noisy_actions, tau, &context, context_mask)
    }

    /// The VLM context `[B, T, D]` in the expert's width `[B, T, width]`.
    fn project_context(&self, context: &Tensor) -> Tensor {
        self.context_proj
            .forward(&context.to_kind(self.action_in.ws.kind()))
    }

    /// [`Self::velocity`] on a context already through [`Self::project_context`].
    fn velocity_projected(
        &self,
        noisy_actions: &Tensor,
        tau: &Tensor,
        context: &Tensor,
        context_mask: Option<&Tensor>,
    ) -> Tensor {
        // Noise, τ and actions stay fp32; a bf16 expert computes on bf16 copies.
        let kind = self.action_in.ws.kind();
        let time_features = sinusoidal_embedding(&(tau * TIME_SCALE), TIME_FEATURES).to_kind(kind);
        let time = self
            .time_fc2
            .forward(&self.time_fc1.forward(&time_features).silu());
        let horizon = noisy_actions.size()[1];
        let actions = self.action_in.forward(&noisy_actions.to_kind(kind));
        let time_tokens = time.unsqueeze(1).expand_as(&actions);
        let mut tokens = self.action_mix.forward(
            &self
                .action_time_fc
                .forward(&Tensor::cat(&[&actions, &time_tokens], -1))
                .silu(),
        ) + self.position.narrow(0, 0, horizon).unsqueeze(0);
        for block in &self.blocks {
            let normed = block.norm1.forward(&tokens, &time);
            let attended = if block.self_attention {
                block.attention.forward(&normed, &normed, None)
            } else {
                block.attention.forward(&normed, context, context_mask)
            };
            tokens = tokens + attended;
            tokens = &tokens + block.feed_forward.forward(&block.norm2.forward(&tokens));
        }
        let modulation = self
            .out_modulation
            .forward(&time.silu())
            .unsqueeze(1)
            .chunk(2, -1);
        let width = self.config.width;
        let normed = tokens.layer_norm([width], None::<Tensor>, None::<Tensor>, 1e-6, false);
        self.out_proj
            .forward(&(normed * (&modulation[0] + 1.0) + &modulation[1]))
    }

    /// Applies inference settings to [`Self::sample`] (the caller has checked them).
    pub fn set_inference(&mut self, settings: InferenceSettings) {
        if let Some(scale) = settings.noise_scale {
            self.config.inference_noise_scale = scale;
        }
        if let Some(steps) = settings.steps {
            self.config.inference_steps = steps;
        }
    }

    /// Draws flow times `[B]` by the configured law.
    pub fn sample_tau(&self, batch: i64, device: tch::Device) -> Tensor {
        let options = (Kind::Float, device);
        match self.config.tau_sampling {
            TauSampling::Uniform => Tensor::rand([batch], options),
            TauSampling::Beta { alpha, beta, s } => {
                let x = Tensor::full([batch], alpha, options).internal_standard_gamma();
                let y = Tensor::full([batch], beta, options).internal_standard_gamma();
                ((-(&x / (&x + y)) + s) / s).clamp(0.0, 1.0)
            }
        }
    }

    /// τ `[B·K]` and ε `[B·K, H, action_dim]`, K = `flow_samples` draws for each sample
    /// (sample-major), all drawn from that sample's own seed in two calls (its K times, then
    /// its K noises), so the host's work grows with the batch, not with K. A sample's draws
    /// do not depend on the batch or rank it lands in, so a data-parallel run computes what a
    /// single process with the whole batch computes; K = 1 draws what every earlier K = 1 run
    /// drew.
    pub fn sample_flow_noise(&self, seeds: &[i64], device: tch::Device) -> FlowDraws {
        let draws = self.config.flow_samples;
        let shape = [draws, self.config.horizon, self.config.action_dim];
        let (taus, noises): (Vec<Tensor>, Vec<Tensor>) = seeds
            .iter()
            .map(|&seed| {
                tch::manual_seed(seed);
                let tau = self.sample_tau(draws, tch::Device::Cpu);
                (tau, Tensor::randn(shape, (Kind::Float, tch::Device::Cpu)))
            })
            .unzip();
        FlowDraws {
            tau: upload(&Tensor::cat(&taus, 0), device),
            noise: upload(&Tensor::cat(&noises, 0), device),
        }
    }

    /// The conditional flow-matching loss: mean squared error between the predicted velocity
    /// and A − ε over valid chunk steps (`action_mask` `[B, H]`, 0 past the episode end), with
    /// τ and ε from [`Self::sample_flow_noise`]: for each sample the mean over its K draws,
    /// which all read the one projected context.
    pub fn loss(
        &self,
        actions: &Tensor,
        action_mask: &Tensor,
        draws: &FlowDraws,
        context: &Tensor,
        context_mask: Option<&Tensor>,
    ) -> Tensor {
        let k = self.config.flow_samples;
        let repeat = |t: &Tensor| {
            if k == 1 {
                t.shallow_clone()
            } else {
                t.repeat_interleave_self_int(k, Some(0), None)
            }
        };
        let FlowDraws { tau, noise } = draws;
        let actions = repeat(actions);
        let noise = noise.to_kind(actions.kind());
        let tau_b = tau.view([-1, 1, 1]);
        let noisy = &tau_b * &actions + (-&tau_b + 1.0) * &noise;
        let context = repeat(&self.project_context(context));
        let context_mask = context_mask.map(repeat);
        let velocity = self.velocity_projected(&noisy, tau, &context, context_mask.as_ref());
        // Per-draw mean over valid steps, then the mean over all draws (K per sample): unlike
        // one mean over all valid entries, this does not depend on how samples are split
        // between ranks.
        let squared = (velocity.to_kind(Kind::Float) - (&actions - noise))
            .square()
            .mean_dim(-1, false, Kind::Float);
        let mask = repeat(action_mask).to_kind(Kind::Float);
        let per_draw = (squared * &mask).sum_dim_intlist(-1, false, Kind::Float)
            / mask.sum_dim_intlist(-1, false, Kind::Float).clamp_min(1.0);
        per_draw.mean(Kind::Float)
    }

    /// Integrates from noise at τ = 0 (scaled by `inference_noise_scale`) to actions at τ = 1
    /// with `inference_steps` Euler steps.
    pub fn sample(&self, context: &Tensor, context_mask: Option<&Tensor>) -> Tensor {
        let batch = context.size()[0];
        let steps = self.config.inference_steps;
        let dt = 1.0 / steps as f64;
        let mut actions = Tensor::randn(
            [batch, self.config.horizon, self.config.action_dim],
            (Kind::Float, context.device()),
        ) * self.config.inference_noise_scale;
        for k in 0..steps {
            let tau = Tensor::full([batch], k as f64 * dt, (Kind::Float, context.device()));
            actions = &actions + self.velocity(&actions, &tau, context, context_mask) * dt;
        }
        actions
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(flow_samples: i64) -> (nn::VarStore, ActionExpert) {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let config = ActionExpertConfig {
            width: 16,
            depth: 2,
            heads: 2,
            flow_samples,
            ..Default::default()
        };
        let expert = ActionExpert::new(vs.root(), &config, 12);
        (vs, expert)
    }

    #[test]
    fn repeated_draws_average_the_single_draw_loss_over_each_samples_draws() {
        let (_vs, expert) = build(3);
        let (batch, horizon, dim) = (2, 8, 7);
        tch::manual_seed(1);
        let actions = Tensor::randn([batch, horizon, dim], (Kind::Float, tch::Device::Cpu));
        let context = Tensor::randn([batch, 5, 12], (Kind::Float, tch::Device::Cpu));
        let context_mask = Tensor::from_slice2(&[[1i64, 1, 1, 1, 1], [1, 1, 1, 0, 0]]);
        // The second sample's chunk ends after 5 steps.
        let action_mask = Tensor::ones([batch, horizon], (Kind::Float, tch::Device::Cpu));
        let _ = action_mask.get(1).narrow(0, 5, 3).fill_(0.0);
        let seeds = [11, 12];

        let draws = expert.sample_flow_noise(&seeds, tch::Device::Cpu);
        let loss = expert.loss(
            &actions,
            &action_mask,
            &draws,
            &context,
            Some(&context_mask),
        );

        // The same objective written out: each draw of each sample on its own.
        let FlowDraws { tau, noise } = expert.sample_flow_noise(&seeds, tch::Device::Cpu);
        assert_eq!(tau.size(), [6]);
        let mut total = 0.0;
        for sample in 0..batch {
            let valid = action_mask.get(sample).sum(Kind::Float).double_value(&[]);
            for draw in 0..3 {
                let row = sample * 3 + draw;
                let (t, e) = (tau.narrow(0, row, 1), noise.narrow(0, row, 1));
                let a = actions.narrow(0, sample, 1);
                let noisy = &t.view([1, 1, 1]) * &a + (-t.view([1, 1, 1]) + 1.0) * &e;
                let v = expert.velocity(
                    &noisy,
                    &t,
                    &context.narrow(0, sample, 1),
                    Some(&context_mask.narrow(0, sample, 1)),
                );
                let per_step = (v - (&a - &e)).square().mean_dim(-1, false, Kind::Float);
                total += (per_step * action_mask.narrow(0, sample, 1))
                    .sum(Kind::Float)
                    .double_value(&[])
                    / valid;
            }
        }
        let expected = total / 6.0;
        let got = loss.double_value(&[]);
        assert!((got - expected).abs() < 1e-5, "{got} against {expected}");

        // Each sample's draws come from its seed alone: the second sample's are the same
        // whether or not the first is in the batch.
        let FlowDraws {
            tau: tau_alone,
            noise: noise_alone,
        } = expert.sample_flow_noise(&seeds[1..], tch::Device::Cpu);
        assert!(tau_alone.equal(&tau.narrow(0, 3, 3)));
        assert!(noise_alone.equal(&noise.narrow(0, 3, 3)));
        // And the draws of one sample differ from each other.
        assert!(!noise.get(0).equal(&noise.get(1)));
    }
}
