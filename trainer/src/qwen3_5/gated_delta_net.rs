//! Gated DeltaNet, the linear-attention token mixer of three of every four decoder layers.

use tch::{Kind, Tensor, nn, nn::Module};

use super::config::Qwen3_5Config;
use super::delta_rule::{DeltaRuleInputs, chunk_size_for, chunked_gated_delta_rule, solve_for};
use super::norm::GatedRmsNorm;

/// One Gated DeltaNet mixer: projections, depthwise causal conv + SiLU, the gated delta rule,
/// a per-head gated RMSNorm and the output projection. Parameter names follow the checkpoint
/// (`linear_attn.in_proj_qkv.weight`, `linear_attn.A_log`, ...).
#[derive(Debug)]
pub struct GatedDeltaNet {
    in_proj_qkv: nn::Linear,
    in_proj_z: nn::Linear,
    in_proj_b: nn::Linear,
    in_proj_a: nn::Linear,
    /// Depthwise causal convolution over q, k and v channels: `[C, 1, kernel]`, no bias.
    conv_weight: Tensor,
    /// Per-head log of the decay rate magnitude A.
    a_log: Tensor,
    /// Per-head bias of the time step before softplus.
    dt_bias: Tensor,
    norm: GatedRmsNorm,
    out_proj: nn::Linear,
    num_k_heads: i64,
    num_v_heads: i64,
    head_k_dim: i64,
    head_v_dim: i64,
}

impl GatedDeltaNet {
    pub fn new(path: nn::Path, config: &Qwen3_5Config) -> Self {
        let text = &config.text_config;
        let key_dim = text.linear_num_key_heads * text.linear_key_head_dim;
        let value_dim = text.linear_num_value_heads * text.linear_value_head_dim;
        let conv_dim = 2 * key_dim + value_dim;
        let hidden = text.hidden_size;
        let no_bias = nn::LinearConfig {
            bias: false,
            ..Default::default()
        };
        let conv_bound = 1.0 / (text.linear_conv_kernel_dim as f64).sqrt();
        let conv_weight = (&path / "conv1d").var(
            "weight",
            &[conv_dim, 1, text.linear_conv_kernel_dim],
            nn::Init::Uniform {
                lo: -conv_bound,
                up: conv_bound,
            },
        );
        // transformers: A ~ U(0.01, 16) stored as log A; dt_bias = 1.
        let a_log = path.var(
            "A_log",
            &[text.linear_num_value_heads],
            nn::Init::Uniform { lo: 0.0, up: 1.0 },
        );
        tch::no_grad(|| {
            a_log
                .shallow_clone()
                .copy_(&(Tensor::rand_like(&a_log) * 15.99 + 0.01).log());
        });
        Self {
            in_proj_qkv: nn::linear(&path / "in_proj_qkv", hidden, conv_dim, no_bias),
            in_proj_z: nn::linear(&path / "in_proj_z", hidden, value_dim, no_bias),
            in_proj_b: nn::linear(
                &path / "in_proj_b",
                hidden,
                text.linear_num_value_heads,
                no_bias,
            ),
            in_proj_a: nn::linear(
                &path / "in_proj_a",
                hidden,
                text.linear_num_value_heads,
                no_bias,
            ),
            conv_weight,
            a_log,
            dt_bias: path.ones("dt_bias", &[text.linear_num_value_heads]),
            norm: GatedRmsNorm::new(
                &path / "norm",
                text.linear_value_head_dim,
                text.rms_norm_eps,
            ),
            out_proj: nn::linear(&path / "out_proj", value_dim, hidden, no_bias),
            num_k_heads: text.linear_num_key_heads,
            num_v_heads: text.linear_num_value_heads,
            head_k_dim: text.linear_key_head_dim,
            head_v_dim: text.linear_value_head_dim,
        }
    }

    /// `xs`: `[B, T, D]`; `padding_mask`: `[B, T]` (1 = token, 0 = padding) or `None`.
    ///
    /// Padding positions are zeroed before the projections, so with left padding the
    /// recurrent state stays exactly zero until the first real token.
    pub fn forward(&self, xs: &Tensor, padding_mask: Option<&Tensor>) -> Tensor {
        let xs = match padding_mask {
            Some(mask) => xs * mask.unsqueeze(-1).to_kind(xs.kind()),
            None => xs.shallow_clone(),
        };
        let (batch, seq_len) = (xs.size()[0], xs.size()[1]);
        let kernel = self.conv_weight.size()[2];
        let conv_dim = self.conv_weight.size()[0];

        let mixed = self.in_proj_qkv.forward(&xs).transpose(1, 2);
        let mixed = mixed
            .conv1d(
                &self.conv_weight,
                None::<Tensor>,
                [1],
                [kernel - 1],
                [1],
                conv_dim,
            )
            .narrow(-1, 0, seq_len)
            .silu()
            .transpose(1, 2);
        let key_dim = self.num_k_heads * self.head_k_dim;
        let parts =
            mixed.split_with_sizes([key_dim, key_dim, self.num_v_heads * self.head_v_dim], -1);
        let mut query = parts[0].reshape([batch, seq_len, self.num_k_heads, self.head_k_dim]);
        let mut key = parts[1].reshape([batch, seq_len, self.num_k_heads, self.head_k_dim]);
        let value = parts[2].reshape([batch, seq_len, self.num_v_heads, self.head_v_dim]);
        let gate = self.in_proj_z.forward(&xs).reshape([
            batch,
            seq_len,
            self.num_v_heads,
            self.head_v_dim,
        ]);

        let beta = self.in_proj_b.forward(&xs).sigmoid();
        let decay_rate = self.a_log.to_kind(Kind::Float).exp().neg();
        let g = decay_rate
            * (self.in_proj_a.forward(&xs).to_kind(Kind::Float) + &self.dt_bias).softplus();
        let repeat = self.num_v_heads / self.num_k_heads;
        if repeat > 1 {
            query = query.repeat_interleave_self_int(repeat, 2, None);
            key = key.repeat_interleave_self_int(repeat, 2, None);
        }
        let core = chunked_gated_delta_rule(
            &DeltaRuleInputs {
                query: &query,
                key: &key,
                value: &value,
                g: &g,
                beta: &beta,
            },
            chunk_size_for(seq_len, query.device()),
            solve_for(query.device()),
        );
        let normed = self.norm.forward(
            &core.reshape([-1, self.head_v_dim]),
            &gate.reshape([-1, self.head_v_dim]),
        );
        self.out_proj.forward(&normed.reshape([batch, seq_len, -1]))
    }
}
