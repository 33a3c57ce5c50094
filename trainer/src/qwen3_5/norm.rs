//! The two RMSNorm variants of Qwen3.5.
//!
//! On a GPU both normalise through `aten::rms_norm`, which libtorch runs as one fused kernel
//! (`_fused_rms_norm`, forward and backward) when input and weight share a dtype: here both
//! are fp32, as the reference computes the norm, so a norm costs a few kernels instead of a
//! dozen elementwise ones. On a CPU, where libtorch's `rms_norm` is a composite and slower
//! than the formula written out, they run the formula ([`RmsForm::for_device`]).

use tch::{Device, Kind, Tensor, nn};

/// How [`rms_norm_fp32`] computes the norm. Both forms are the same function.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RmsForm {
    /// `aten::rms_norm`: one fused kernel each way on CUDA.
    Fused,
    /// The formula op by op: `x · rsqrt(mean(x²) + eps)`.
    Explicit,
}

impl RmsForm {
    /// The fused kernel on CUDA; the formula on a CPU, where `aten::rms_norm` is slower
    /// (docs/measurements.md).
    pub fn for_device(device: Device) -> Self {
        if device.is_cuda() {
            Self::Fused
        } else {
            Self::Explicit
        }
    }
}

/// `x / sqrt(mean(x²) + eps)` over the last dimension, in fp32, times `weight` (fp32) when
/// given, in the form its device runs fastest.
pub fn rms_norm_fp32(xs: &Tensor, weight: Option<&Tensor>, eps: f64) -> Tensor {
    rms_norm_fp32_as(RmsForm::for_device(xs.device()), xs, weight, eps)
}

/// [`rms_norm_fp32`] in the form `form`.
pub fn rms_norm_fp32_as(form: RmsForm, xs: &Tensor, weight: Option<&Tensor>, eps: f64) -> Tensor {
    let x = xs.to_kind(Kind::Float);
    match form {
        RmsForm::Fused => {
            let dim = *xs.size().last().expect("rms_norm of a scalar");
            x.rms_norm([dim], weight, eps)
        }
        RmsForm::Explicit => {
            let variance = x.pow_tensor_scalar(2).mean_dim(-1, true, Kind::Float);
            let normed = &x * (variance + eps).rsqrt();
            match weight {
                Some(weight) => normed * weight,
                None => normed,
            }
        }
    }
}

/// RMSNorm with a zero-centred weight: `x / rms(x) * (1 + w)`, computed in fp32.
///
/// Qwen3.5 initialises `w` to zeros and stores it that way in checkpoints, so a plain
/// RMSNorm would scale by ~0. Used for the decoder's input/post-attention/final norms and for
/// the q/k norms of full attention.
#[derive(Debug)]
pub struct ZeroCenteredRmsNorm {
    pub weight: Tensor,
    eps: f64,
}

impl ZeroCenteredRmsNorm {
    pub fn new(path: nn::Path, dim: i64, eps: f64) -> Self {
        Self {
            weight: path.zeros("weight", &[dim]),
            eps,
        }
    }

    pub fn forward(&self, xs: &Tensor) -> Tensor {
        let scale = self.weight.to_kind(Kind::Float) + 1.0;
        rms_norm_fp32(xs, Some(&scale), self.eps).to_kind(xs.kind())
    }
}

/// The output norm of Gated DeltaNet: `w * (x / rms(x))` gated by `silu(z)`, per head.
///
/// Unlike [`ZeroCenteredRmsNorm`] its weight starts at ones and is used as is.
#[derive(Debug)]
pub struct GatedRmsNorm {
    pub weight: Tensor,
    eps: f64,
}

impl GatedRmsNorm {
    pub fn new(path: nn::Path, dim: i64, eps: f64) -> Self {
        Self {
            weight: path.ones("weight", &[dim]),
            eps,
        }
    }

    /// `xs` and `gate` have the normalised dimension last.
    pub fn forward(&self, xs: &Tensor, gate: &Tensor) -> Tensor {
        let input_kind = xs.kind();
        let normed = rms_norm_fp32(xs, None, self.eps).to_kind(input_kind);
        let scaled = &self.weight * normed;
        (scaled * gate.to_kind(Kind::Float).silu()).to_kind(input_kind)
    }
}

#[cfg(test)]
mod tests {
    use crate::test_support::max_abs_diff;
    use tch::{Device, Kind, Tensor, nn};

    use super::*;

    /// The reference's formula, spelled as it reads: `x / sqrt(mean(x²) + eps)` in fp32.
    fn explicit_rms(x: &Tensor, eps: f64) -> Tensor {
        let x = x.to_kind(Kind::Float);
        &x / ((&x * &x).mean_dim(-1, true, Kind::Float) + eps).sqrt()
    }

    fn norms(dim: i64) -> (nn::VarStore, ZeroCenteredRmsNorm, GatedRmsNorm) {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut zero_centred = ZeroCenteredRmsNorm::new(vs.root() / "a", dim, 1e-6);
        let mut gated = GatedRmsNorm::new(vs.root() / "b", dim, 1e-6);
        tch::no_grad(|| {
            // Trained-looking weights: small offsets around 0 and 1.
            zero_centred
                .weight
                .copy_(&(Tensor::randn([dim], (Kind::Float, Device::Cpu)) * 0.1));
            gated
                .weight
                .copy_(&(Tensor::randn([dim], (Kind::Float, Device::Cpu)) * 0.1 + 1.0));
        });
        (vs, zero_centred, gated)
    }

    #[test]
    fn both_forms_are_the_formula_with_its_gradients() {
        tch::manual_seed(2);
        let dim = 40;
        let x =
            (Tensor::randn([3, 7, dim], (Kind::Float, Device::Cpu)) * 4.0).set_requires_grad(true);
        let w =
            (Tensor::randn([dim], (Kind::Float, Device::Cpu)) * 0.1 + 1.0).set_requires_grad(true);
        let upstream = Tensor::randn([3, 7, dim], (Kind::Float, Device::Cpu));
        let grads = |y: &Tensor| {
            Tensor::run_backward(&[(y * &upstream).sum(Kind::Float)], &[&x, &w], false, false)
        };
        let reference = explicit_rms(&x, 1e-6) * &w;
        let expected = grads(&reference);
        for form in [RmsForm::Fused, RmsForm::Explicit] {
            let weighted = rms_norm_fp32_as(form, &x, Some(&w), 1e-6);
            assert!(max_abs_diff(&weighted, &reference) < 1e-5, "{form:?}");
            for (name, (a, b)) in ["x", "weight"]
                .iter()
                .zip(grads(&weighted).iter().zip(&expected))
            {
                let diff = max_abs_diff(a, b);
                assert!(
                    diff < 1e-4,
                    "{form:?}, gradient of {name}: max |diff| {diff}"
                );
            }
            let plain = rms_norm_fp32_as(form, &x, None, 1e-6);
            assert!(
                max_abs_diff(&plain, &explicit_rms(&x, 1e-6)) < 1e-5,
                "{form:?}"
            );
            // A bf16 input is normalised in fp32 and returned in fp32.
            let from_bf16 = rms_norm_fp32_as(form, &x.to_kind(Kind::BFloat16), None, 1e-6);
            assert_eq!(from_bf16.kind(), Kind::Float, "{form:?}");
        }
        assert_eq!(RmsForm::for_device(Device::Cpu), RmsForm::Explicit);
        assert_eq!(RmsForm::for_device(Device::Cuda(0)), RmsForm::Fused);
    }

    #[test]
    fn the_norms_are_the_reference_formulas_with_their_gradients() {
        tch::manual_seed(0);
        let dim = 48;
        let (_vs, zero_centred, gated) = norms(dim);
        let x =
            (Tensor::randn([2, 5, dim], (Kind::Float, Device::Cpu)) * 3.0).set_requires_grad(true);
        let z = Tensor::randn([2, 5, dim], (Kind::Float, Device::Cpu)).set_requires_grad(true);

        let normed = zero_centred.forward(&x) + gated.forward(&x, &z);
        let reference = explicit_rms(&x, 1e-6) * (zero_centred.weight.shallow_clone() + 1.0)
            + &gated.weight * explicit_rms(&x, 1e-6) * z.silu();
        assert!(max_abs_diff(&normed, &reference) < 1e-5);

        let upstream = Tensor::randn_like(&normed);
        let inputs = [&x, &z, &zero_centred.weight, &gated.weight];
        let grads = |y: &Tensor| {
            Tensor::run_backward(&[(y * &upstream).sum(Kind::Float)], &inputs, true, false)
        };
        for (name, (a, b)) in ["x", "gate", "zero-centred weight", "gated weight"]
            .iter()
            .zip(grads(&normed).iter().zip(&grads(&reference)))
        {
            let diff = max_abs_diff(a, b);
            assert!(diff < 1e-4, "gradient of {name}: max |diff| {diff}");
        }
    }

    #[test]
    fn bf16_inputs_are_normalised_in_fp32_and_returned_in_bf16() {
        tch::manual_seed(1);
        let dim = 64;
        let (_vs, zero_centred, gated) = norms(dim);
        let x = Tensor::randn([3, dim], (Kind::Float, Device::Cpu)) * 20.0;
        let z = Tensor::randn([3, dim], (Kind::Float, Device::Cpu));
        let (xb, zb) = (x.to_kind(Kind::BFloat16), z.to_kind(Kind::BFloat16));
        let out = zero_centred.forward(&xb);
        assert_eq!(out.kind(), Kind::BFloat16);
        // One rounding of the fp32 result: within bf16's relative step of the exact norm.
        let exact = explicit_rms(&xb, 1e-6) * (zero_centred.weight.shallow_clone() + 1.0);
        let relative = max_abs_diff(&out, &exact) / exact.abs().max().double_value(&[]);
        assert!(relative < 1e-2, "relative error {relative}");
        let gated_out = gated.forward(&xb, &zb);
        assert_eq!(gated_out.kind(), Kind::BFloat16);
        let exact = &gated.weight * explicit_rms(&xb, 1e-6) * zb.to_kind(Kind::Float).silu();
        let relative = max_abs_diff(&gated_out, &exact) / exact.abs().max().double_value(&[]);
        assert!(relative < 2e-2, "relative error {relative}");
    }
}
