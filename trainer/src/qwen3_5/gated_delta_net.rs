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
        let projected = self.project(&xs);
        let mixed = self.causal_conv(&projected.mixed, conv_form_for(xs.device()));
        let core = self.delta_rule(&mixed, &projected.beta, &projected.g);
        self.output(&core, &projected.gate)
    }

    /// The input projections of `xs` `[B, T, D]`.
    pub fn project(&self, xs: &Tensor) -> Projected {
        let (batch, seq_len) = (xs.size()[0], xs.size()[1]);
        let gate =
            self.in_proj_z
                .forward(xs)
                .reshape([batch, seq_len, self.num_v_heads, self.head_v_dim]);
        let decay_rate = self.a_log.to_kind(Kind::Float).exp().neg();
        Projected {
            mixed: self.in_proj_qkv.forward(xs),
            gate,
            beta: self.in_proj_b.forward(xs).sigmoid(),
            g: decay_rate
                * (self.in_proj_a.forward(xs).to_kind(Kind::Float) + &self.dt_bias).softplus(),
        }
    }

    /// The depthwise causal convolution of q, k and v channels `[B, T, C]`, then SiLU.
    pub fn causal_conv(&self, mixed: &Tensor, form: ConvForm) -> Tensor {
        let seq_len = mixed.size()[1];
        let [channels, _, kernel] = self.conv_weight.size()[..] else {
            unreachable!("the conv weight is [C, 1, kernel]")
        };
        let convolved = match form {
            ConvForm::Conv1d => mixed
                .transpose(1, 2)
                .conv1d(
                    &self.conv_weight,
                    None::<Tensor>,
                    [1],
                    [kernel - 1],
                    [1],
                    channels,
                )
                .narrow(-1, 0, seq_len)
                .transpose(1, 2),
            ConvForm::ShiftedSums => {
                // y_t = Σ_j w_j · x_{t−K+1+j}: K products of the left-padded input, read
                // along time in the channels-last layout the projection wrote.
                let padded = mixed.constant_pad_nd([0, 0, kernel - 1, 0]);
                let weight = self.conv_weight.squeeze_dim(1).to_kind(mixed.kind());
                (0..kernel)
                    .map(|j| padded.narrow(1, j, seq_len) * weight.select(1, j))
                    .reduce(|sum, term| sum + term)
                    .expect("a kernel of at least one tap")
            }
        };
        convolved.silu()
    }

    /// The gated delta rule over the convolved channels `[B, T, C]`: `[B, T, H_v, d_v]`.
    pub fn delta_rule(&self, mixed: &Tensor, beta: &Tensor, g: &Tensor) -> Tensor {
        let (batch, seq_len) = (mixed.size()[0], mixed.size()[1]);
        let key_dim = self.num_k_heads * self.head_k_dim;
        let parts =
            mixed.split_with_sizes([key_dim, key_dim, self.num_v_heads * self.head_v_dim], -1);
        let mut query = parts[0].reshape([batch, seq_len, self.num_k_heads, self.head_k_dim]);
        let mut key = parts[1].reshape([batch, seq_len, self.num_k_heads, self.head_k_dim]);
        let value = parts[2].reshape([batch, seq_len, self.num_v_heads, self.head_v_dim]);
        let repeat = self.num_v_heads / self.num_k_heads;
        if repeat > 1 {
            query = query.repeat_interleave_self_int(repeat, 2, None);
            key = key.repeat_interleave_self_int(repeat, 2, None);
        }
        chunked_gated_delta_rule(
            &DeltaRuleInputs {
                query: &query,
                key: &key,
                value: &value,
                g,
                beta,
            },
            chunk_size_for(seq_len, query.device()),
            solve_for(query.device()),
        )
    }

    /// The per-head gated RMSNorm of the rule's output `[B, T, H_v, d_v]` and the output
    /// projection: `[B, T, D]`.
    pub fn output(&self, core: &Tensor, gate: &Tensor) -> Tensor {
        let (batch, seq_len) = (core.size()[0], core.size()[1]);
        let normed = self.norm.forward(
            &core.reshape([-1, self.head_v_dim]),
            &gate.reshape([-1, self.head_v_dim]),
        );
        self.out_proj.forward(&normed.reshape([batch, seq_len, -1]))
    }
}

/// What [`GatedDeltaNet::project`] makes of the layer's input.
pub struct Projected {
    /// q, k and v channels before the convolution, `[B, T, 2·key_dim + value_dim]`.
    pub mixed: Tensor,
    /// The output gate `[B, T, H_v, d_v]`.
    pub gate: Tensor,
    /// The write strength β ∈ (0, 1), `[B, T, H_v]`.
    pub beta: Tensor,
    /// The log-decay g ≤ 0, fp32, `[B, T, H_v]`.
    pub g: Tensor,
}

/// How the layer runs its depthwise causal convolution (the same function either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvForm {
    /// `conv1d` with one group per channel, on the channels-first transpose.
    Conv1d,
    /// One product a tap of the left-padded channels-last input, summed.
    ShiftedSums,
}

/// The convolution form the layer runs on `device`.
pub fn conv_form_for(_device: tch::Device) -> ConvForm {
    ConvForm::Conv1d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_convolution_forms_are_the_same_causal_function_with_gradients() {
        let config = Qwen3_5Config::preset("tiny-2d").unwrap();
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let layer = GatedDeltaNet::new(vs.root(), &config);
        tch::manual_seed(3);
        let channels = layer.conv_weight.size()[0];
        let run = |form: ConvForm| {
            let mixed = Tensor::randn([2, 11, channels], (Kind::Float, tch::Device::Cpu))
                .set_requires_grad(true);
            let out = layer.causal_conv(&mixed, form);
            (out.shallow_clone() * out.detach().cos())
                .sum(Kind::Float)
                .backward();
            (out.detach(), mixed.grad(), layer.conv_weight.grad().copy())
        };
        tch::manual_seed(4);
        let (reference, d_input, d_weight) = run(ConvForm::Conv1d);
        let _ = layer.conv_weight.grad().zero_();
        tch::manual_seed(4);
        let (shifted, d_input2, d_weight2) = run(ConvForm::ShiftedSums);
        let diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
        assert!(diff(&reference, &shifted) < 1e-5);
        assert!(diff(&d_input, &d_input2) < 1e-5);
        assert!(diff(&d_weight, &d_weight2) < 1e-4);

        // Causal: the first 6 outputs do not see a change at step 6 and later.
        tch::manual_seed(5);
        let mixed = Tensor::randn([1, 11, channels], (Kind::Float, tch::Device::Cpu));
        let changed = mixed.copy();
        let _ = changed.narrow(1, 6, 5).fill_(2.0);
        for form in [ConvForm::Conv1d, ConvForm::ShiftedSums] {
            let (a, b) = (
                layer.causal_conv(&mixed, form),
                layer.causal_conv(&changed, form),
            );
            assert!(
                diff(&a.narrow(1, 0, 6), &b.narrow(1, 0, 6)) == 0.0,
                "{form:?}"
            );
            assert!(
                diff(&a.narrow(1, 6, 5), &b.narrow(1, 6, 5)) > 1e-3,
                "{form:?}"
            );
        }
    }
}
