//! The text decoder: token embedding, the hybrid stack of Gated DeltaNet and gated-attention
//! layers, and the final norm.

use tch::{Device, Kind, Tensor, nn, nn::Module};

use super::attention::{AttentionMask, GatedAttention};
use super::checkpointing::Recompute;
use super::config::{LayerType, Qwen3_5Config};
use super::gated_delta_net::GatedDeltaNet;
use super::mlp::SwiGluMlp;
use super::norm::ZeroCenteredRmsNorm;
use super::rotary::TextRotaryEmbedding;

/// The token mixer of one layer.
#[derive(Debug)]
enum Mixer {
    Linear(GatedDeltaNet),
    Full(GatedAttention),
}

/// `h = x + mixer(norm(x)); out = h + mlp(norm(h))`.
#[derive(Debug)]
pub struct DecoderLayer {
    mixer: Mixer,
    mlp: SwiGluMlp,
    input_layernorm: ZeroCenteredRmsNorm,
    post_attention_layernorm: ZeroCenteredRmsNorm,
}

impl DecoderLayer {
    fn new(path: nn::Path, config: &Qwen3_5Config, layer_type: LayerType) -> Self {
        let text = &config.text_config;
        let mixer = match layer_type {
            LayerType::LinearAttention => {
                Mixer::Linear(GatedDeltaNet::new(&path / "linear_attn", config))
            }
            LayerType::FullAttention => {
                Mixer::Full(GatedAttention::new(&path / "self_attn", config))
            }
        };
        Self {
            mixer,
            mlp: SwiGluMlp::new(&path / "mlp", text.hidden_size, text.intermediate_size),
            input_layernorm: ZeroCenteredRmsNorm::new(
                &path / "input_layernorm",
                text.hidden_size,
                text.rms_norm_eps,
            ),
            post_attention_layernorm: ZeroCenteredRmsNorm::new(
                &path / "post_attention_layernorm",
                text.hidden_size,
                text.rms_norm_eps,
            ),
        }
    }

    fn forward(&self, xs: &Tensor, context: &LayerContext) -> Tensor {
        let normed = self.input_layernorm.forward(xs);
        let mixed = match &self.mixer {
            Mixer::Linear(mixer) => mixer.forward(&normed, context.padding_mask.as_ref()),
            Mixer::Full(mixer) => mixer.forward(
                &normed,
                &context.cos,
                &context.sin,
                &context.attention_mask(),
            ),
        };
        let hidden = xs + mixed;
        let out = self
            .mlp
            .forward(&self.post_attention_layernorm.forward(&hidden));
        hidden + out
    }
}

/// What every layer of one forward pass shares.
/// What every layer reads besides the hidden states (owned, so a checkpointed run can keep
/// it for its recomputation).
struct LayerContext {
    cos: Tensor,
    sin: Tensor,
    padding_mask: Option<Tensor>,
    explicit_mask: Option<Tensor>,
}

impl LayerContext {
    fn attention_mask(&self) -> AttentionMask<'_> {
        match &self.explicit_mask {
            Some(mask) => AttentionMask::Explicit(mask),
            None => AttentionMask::Causal,
        }
    }
}

/// The Qwen3.5 text model (`model.language_model.*`).
#[derive(Debug)]
pub struct TextModel {
    pub embed_tokens: nn::Embedding,
    layers: Vec<DecoderLayer>,
    norm: ZeroCenteredRmsNorm,
    rotary: TextRotaryEmbedding,
}

impl TextModel {
    pub fn new(path: nn::Path, config: &Qwen3_5Config) -> Self {
        let text = &config.text_config;
        let embed_tokens = nn::embedding(
            &path / "embed_tokens",
            text.vocab_size,
            text.hidden_size,
            nn::EmbeddingConfig {
                ws_init: nn::Init::Randn {
                    mean: 0.0,
                    stdev: text.initializer_range,
                },
                ..Default::default()
            },
        );
        let layers = config
            .layer_types()
            .into_iter()
            .enumerate()
            .map(|(i, layer_type)| DecoderLayer::new(&path / "layers" / i, config, layer_type))
            .collect();
        Self {
            embed_tokens,
            layers,
            norm: ZeroCenteredRmsNorm::new(&path / "norm", text.hidden_size, text.rms_norm_eps),
            rotary: TextRotaryEmbedding::new(config),
        }
    }

    /// Token ids `[B, T]` -> embeddings `[B, T, D]`.
    pub fn embed(&self, input_ids: &Tensor) -> Tensor {
        self.embed_tokens.forward(input_ids)
    }

    /// Runs the decoder on embeddings `[B, T, D]` with M-RoPE positions `[3, B, T]`.
    ///
    /// `padding_mask` (`[B, T]`, 1 = token) is `None` when no sequence is padded, which lets
    /// SDPA use its fused causal kernels. Returns the post-norm last hidden state `[B, T, D]`.
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        position_ids: &Tensor,
        padding_mask: Option<&Tensor>,
    ) -> Tensor {
        self.forward_embeds_with(embeds, position_ids, padding_mask, None)
    }

    /// [`Self::forward_embeds`], recomputing the layers in the backward pass when
    /// `recompute` is given (activation checkpointing, one layer per block).
    pub fn forward_embeds_with<'a>(
        &'a self,
        embeds: &Tensor,
        position_ids: &Tensor,
        padding_mask: Option<&Tensor>,
        recompute: Option<&mut Recompute<'a>>,
    ) -> Tensor {
        let (cos, sin) = self.rotary.cos_sin(position_ids, embeds.kind());
        let context = LayerContext {
            cos,
            sin,
            padding_mask: padding_mask.map(Tensor::shallow_clone),
            explicit_mask: padding_mask.map(causal_padding_mask),
        };
        let hidden = match recompute {
            Some(recompute) => {
                let layers = &self.layers;
                recompute.blocks(embeds, layers.len(), move |i, hidden| {
                    layers[i].forward(hidden, &context)
                })
            }
            None => {
                let mut hidden = embeds.shallow_clone();
                for layer in &self.layers {
                    hidden = layer.forward(&hidden, &context);
                }
                hidden
            }
        };
        self.norm.forward(&hidden)
    }
}

/// `[B, 1, T, T]` boolean: query i may attend key j when j ≤ i and j is a token. Each position
/// may always attend itself, so a padding query (all of whose keys are padding under left
/// padding) gets a finite output instead of NaN, which would otherwise leak through the next
/// Gated DeltaNet layer's zeroing (NaN · 0 = NaN).
pub fn causal_padding_mask(padding_mask: &Tensor) -> Tensor {
    let seq_len = padding_mask.size()[1];
    let device: Device = padding_mask.device();
    let causal = Tensor::ones([seq_len, seq_len], (Kind::Bool, device)).tril(0);
    let keys = padding_mask.to_kind(Kind::Bool).unsqueeze(1).unsqueeze(1);
    let diagonal = Tensor::eye(seq_len, (Kind::Bool, device));
    causal.logical_and(&keys).logical_or(&diagonal)
}
