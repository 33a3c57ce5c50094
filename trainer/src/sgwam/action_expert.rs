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
        let context = self.context_proj.forward(&context.to_kind(kind));
        for block in &self.blocks {
            let normed = block.norm1.forward(&tokens, &time);
            let attended = if block.self_attention {
                block.attention.forward(&normed, &normed, None)
            } else {
                block.attention.forward(&normed, &context, context_mask)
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

    /// τ and ε for each sample, drawn from that sample's own seed. A sample's draw does not
    /// depend on the batch or rank it lands in, so a data-parallel run computes what a
    /// single process with the whole batch computes.
    pub fn sample_flow_noise(&self, seeds: &[i64], device: tch::Device) -> (Tensor, Tensor) {
        let shape = [1, self.config.horizon, self.config.action_dim];
        let (taus, noises): (Vec<Tensor>, Vec<Tensor>) = seeds
            .iter()
            .map(|&seed| {
                tch::manual_seed(seed);
                let tau = self.sample_tau(1, tch::Device::Cpu);
                (tau, Tensor::randn(shape, (Kind::Float, tch::Device::Cpu)))
            })
            .unzip();
        (
            upload(&Tensor::cat(&taus, 0), device),
            upload(&Tensor::cat(&noises, 0), device),
        )
    }

    /// The conditional flow-matching loss: mean squared error between the predicted velocity
    /// and A − ε over valid chunk steps (`action_mask` `[B, H]`, 0 past the episode end), with
    /// τ and ε from [`Self::sample_flow_noise`].
    pub fn loss(
        &self,
        actions: &Tensor,
        action_mask: &Tensor,
        noise_seeds: &[i64],
        context: &Tensor,
        context_mask: Option<&Tensor>,
    ) -> Tensor {
        let batch = actions.size()[0];
        let (tau, noise) = self.sample_flow_noise(noise_seeds, actions.device());
        let noise = noise.to_kind(actions.kind());
        let tau_b = tau.view([batch, 1, 1]);
        let noisy = &tau_b * actions + (-&tau_b + 1.0) * &noise;
        let velocity = self.velocity(&noisy, &tau, context, context_mask);
        // Per-sample mean over valid steps, then the batch mean: unlike one mean over all valid
        // entries, this does not depend on how samples are split between ranks.
        let squared = (velocity.to_kind(Kind::Float) - (actions - noise))
            .square()
            .mean_dim(-1, false, Kind::Float);
        let mask = action_mask.to_kind(Kind::Float);
        let per_sample = (squared * &mask).sum_dim_intlist(-1, false, Kind::Float)
            / mask.sum_dim_intlist(-1, false, Kind::Float).clamp_min(1.0);
        per_sample.mean(Kind::Float)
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
