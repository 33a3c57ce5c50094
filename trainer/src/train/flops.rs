//! An analytic count of the FLOPs of one SG-WAM training step, for MFU.
//!
//! Only matmul-class work is counted; embedding lookups, norms, activations, rotary and
//! other elementwise work are not (they are memory-bound and a few percent of the total).
//!
//! - A linear layer `y = x Wᵀ` with `W: [out, in]` on `n` tokens: `2·n·in·out` forward.
//! - Attention, per head of width `d`, over `P` (query, key) pairs: `4·P·d` (QKᵀ and AV).
//!   `P = T²` for bidirectional attention, `T(T+1)/2` for causal (what a causal kernel does).
//! - Gated DeltaNet's chunked delta rule, per (sample, value head, chunk of `C = 64` over the
//!   padded length): `4C²d_k + 2C²d_v + 6C·d_k·d_v` in matmuls plus `C²(d_k + d_v)` for the
//!   two triangular solves; its depthwise causal conv1d `2·n·channels·kernel`.
//! - The step: `3 × forward(trained pathway) + 1 × forward(EMA pathway)`. Backward costs twice
//!   the forward (the usual `6·params·tokens`); the EMA pathway (vision on the future views,
//!   text decoder, prediction projector) runs forward only.
//!
//! The same formula is in `bench/pytorch_reference/sgwam_step.py`, where it agrees with
//! torch's `FlopCounterMode` on the full-size model to 1e-5; both benchmarks divide the same
//! count by their own step time.

use crate::qwen3_5::config::LayerType;
use crate::sgwam::SgWamConfig;

/// The shape of one training batch as the model sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    pub batch: i64,
    /// Decoder tokens of the prompt (images, instruction, padding), before dynamics tokens.
    pub sequence: i64,
    /// Vision patches of one image (t·h·w of its grid), before the 2×2 merge.
    pub patches_per_image: i64,
    /// Images per sample (2: main and wrist view).
    pub images_per_sample: i64,
}

/// FLOPs of one step, split as the benchmark reports them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepFlops {
    pub online_forward: f64,
    pub ema_forward: f64,
    /// Of `online_forward`: Gated DeltaNet's chunked rule and conv (for its share).
    pub gated_delta_net_forward: f64,
}

impl StepFlops {
    pub fn step(&self) -> f64 {
        3.0 * self.online_forward + self.ema_forward
    }
}

fn linear(tokens: i64, input: i64, output: i64) -> f64 {
    2.0 * tokens as f64 * input as f64 * output as f64
}

/// Counts one step of `config` on batches of `shape`.
pub fn step_flops(config: &SgWamConfig, shape: BatchShape) -> anyhow::Result<StepFlops> {
    let backbone = config.backbone_config()?;
    let text = &backbone.text_config;
    let vision = &backbone.vision_config;
    let b = shape.batch;
    let d = text.hidden_size;
    let nq = config.n_dynamics_tokens;
    let tq = shape.sequence + nq;
    let tokens = b * tq;

    // Vision tower.
    let e = vision.hidden_size;
    let images = shape.images_per_sample * b;
    let patches = images * shape.patches_per_image;
    let merge = vision.spatial_merge_size * vision.spatial_merge_size;
    let patch_dim = vision.in_channels * vision.temporal_patch_size * vision.patch_size.pow(2);
    let merged = patches / merge;
    let vision_linear = linear(patches, patch_dim, e)
        + vision.depth as f64
            * (linear(patches, e, 3 * e)
                + linear(patches, e, e)
                + linear(patches, e, vision.intermediate_size)
                + linear(patches, vision.intermediate_size, e))
        + linear(merged, e * merge, e * merge)
        + linear(merged, e * merge, vision.out_hidden_size);
    let per_image = shape.patches_per_image as f64;
    let vision_attention =
        vision.depth as f64 * images as f64 * 4.0 * per_image * per_image * e as f64;

    // Text decoder.
    let layer_types = backbone.layer_types();
    let linear_layers = layer_types
        .iter()
        .filter(|t| **t == LayerType::LinearAttention)
        .count() as f64;
    let full_layers = layer_types.len() as f64 - linear_layers;
    let key_dim = text.linear_num_key_heads * text.linear_key_head_dim;
    let value_dim = text.linear_num_value_heads * text.linear_value_head_dim;
    let conv_dim = 2 * key_dim + value_dim;
    let heads_v = text.linear_num_value_heads;
    let (dk, dv) = (
        text.linear_key_head_dim as f64,
        text.linear_value_head_dim as f64,
    );
    let gdn_linear = linear(tokens, d, conv_dim)
        + linear(tokens, d, value_dim)
        + 2.0 * linear(tokens, d, heads_v)
        + linear(tokens, value_dim, d);
    let gdn_conv = 2.0 * tokens as f64 * conv_dim as f64 * text.linear_conv_kernel_dim as f64;
    let chunk = 64.0;
    let chunks = (tq as f64 / chunk).ceil();
    let per_chunk = 4.0 * chunk * chunk * dk
        + 2.0 * chunk * chunk * dv
        + 6.0 * chunk * dk * dv
        + chunk * chunk * (dk + dv);
    let gdn_core = b as f64 * heads_v as f64 * chunks * per_chunk;
    let q = text.num_attention_heads * text.head_dim;
    let kv = text.num_key_value_heads * text.head_dim;
    // Qwen3.5's gated attention projects queries and gates together (2·q outputs).
    let attention_linear =
        linear(tokens, d, 2 * q) + 2.0 * linear(tokens, d, kv) + linear(tokens, q, d);
    let causal_pairs = (tq * (tq + 1) / 2) as f64;
    let attention_scores =
        b as f64 * text.num_attention_heads as f64 * 4.0 * text.head_dim as f64 * causal_pairs;
    let mlp = 3.0 * linear(tokens, d, text.intermediate_size);
    let gated_delta_net = linear_layers * (gdn_core + gdn_conv);
    let text_total = linear_layers * (gdn_linear + mlp)
        + full_layers * (attention_linear + mlp + attention_scores)
        + gated_delta_net;
    let vlm = vision_linear + vision_attention + text_total;

    // Heads.
    let main_tokens = b * shape.patches_per_image / merge;
    let geometry = if config.geometry.enabled {
        let hidden = config.geometry.projector_hidden.unwrap_or(d);
        linear(main_tokens, d, hidden) + linear(main_tokens, hidden, config.geometry.teacher_dim)
    } else {
        0.0
    };
    let wm = &config.world_model;
    let (projector, world) = if wm.enabled {
        let (ld, delta) = (wm.latent_dim, wm.delta);
        let projector = linear(b * nq, d, d) + linear(b * nq, d, ld);
        let encoder =
            linear(b * delta, config.action_expert.action_dim, ld) + linear(b * delta, ld, ld);
        let block = 4.0 * linear(b * nq, ld, ld)
            + (b * 4 * nq * nq * ld) as f64
            + 2.0 * linear(b * nq, ld, ld)
            + 2.0 * linear(b * delta, ld, ld)
            + (b * 4 * nq * delta * ld) as f64
            + linear(b * nq, ld, 4 * ld)
            + linear(b * nq, 4 * ld, ld);
        let predictor = wm.depth as f64 * block + linear(b * nq, ld, ld);
        (projector, encoder + predictor)
    } else {
        (0.0, 0.0)
    };
    let ae = &config.action_expert;
    let (w, h) = (ae.width, ae.horizon);
    // The context is projected once; each of the K flow draws runs the rest.
    let draws = b * ae.flow_samples;
    let mut expert = linear(tokens, d, w)
        + linear(draws, 256, w)
        + linear(draws, w, w)
        + linear(draws * h, ae.action_dim, w)
        + linear(draws * h, 2 * w, w)
        + linear(draws * h, w, w)
        + linear(draws, w, 2 * w)
        + linear(draws * h, w, ae.action_dim);
    for block in 0..ae.depth {
        let self_attention = ae.interleave_self_attention && block % 2 == 1;
        let (kv_tokens, kv_len) = if self_attention {
            (draws * h, h)
        } else {
            (tokens * ae.flow_samples, tq)
        };
        expert += linear(draws, w, 2 * w)
            + 2.0 * linear(draws * h, w, w)
            + 2.0 * linear(kv_tokens, w, w)
            + (draws * 4 * h * kv_len * w) as f64
            + linear(draws * h, w, 4 * w)
            + linear(draws * h, 4 * w, w);
    }
    let online_forward = vlm + geometry + projector + world + expert;
    let ema_forward = if wm.enabled { vlm + projector } else { 0.0 };
    Ok(StepFlops {
        online_forward,
        ema_forward,
        gated_delta_net_forward: gated_delta_net,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_flow_draw_adds_the_same_expert_work_and_nothing_else() {
        let shape = BatchShape {
            batch: 4,
            sequence: 120,
            patches_per_image: 64,
            images_per_sample: 2,
        };
        let with_draws = |draws: i64| {
            let mut config = SgWamConfig::tiny();
            config.action_expert.flow_samples = draws;
            step_flops(&config, shape).unwrap()
        };
        let (one, two, four) = (with_draws(1), with_draws(2), with_draws(4));
        let per_draw = two.online_forward - one.online_forward;
        assert!(per_draw > 0.0);
        let extra = four.online_forward - one.online_forward;
        assert!(
            (extra - 3.0 * per_draw).abs() <= 1e-9 * extra,
            "{extra} against {per_draw}"
        );
        // The VLM and its EMA copy run once whatever K is.
        assert_eq!(four.ema_forward, one.ema_forward);
        assert_eq!(four.gated_delta_net_forward, one.gated_delta_net_forward);
    }
}
