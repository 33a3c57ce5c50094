//! Gradient clipping by global L2 norm, as `torch.nn.utils.clip_grad_norm_`.

use tch::{Kind, Tensor};

use super::OptimError;
use crate::aten_ext::{foreach_mul_tensor_, foreach_norm_f32};

/// The gradient norm a clip measured, for metrics and for skipping bad steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradNorm {
    /// The global L2 norm of all defined gradients before clipping.
    pub total_norm: f64,
    /// Whether the gradients were scaled down.
    pub clipped: bool,
}

impl GradNorm {
    /// False when some gradient holds a NaN or an infinity; the caller should skip the step.
    pub fn is_finite(&self) -> bool {
        self.total_norm.is_finite()
    }
}

/// Scales all gradients of `params` in place so that their global L2 norm is at most
/// `max_norm`, and returns the norm they had.
///
/// Follows torch: the norm of the per-tensor norms, a scale `max_norm / (norm + 1e-6)`
/// clamped to 1, and parameters without a gradient are ignored. Unlike torch (which then
/// multiplies every gradient by NaN), a non-finite norm leaves the gradients untouched: the
/// caller skips the step, and a later inspection still sees where the NaN came from.
///
/// fp16/bf16 gradients get fp32 norms; torch would round each norm to the gradient's 8-bit
/// mantissa, which makes the clip threshold coarse. fp32 gradients match torch exactly.
pub fn clip_grad_norm<'a>(
    params: impl IntoIterator<Item = &'a Tensor>,
    max_norm: f64,
) -> Result<GradNorm, OptimError> {
    match clip_grad_norm_on_device(params, max_norm)? {
        Some(clip) => clip.read(),
        None => Ok(GradNorm {
            total_norm: 0.0,
            clipped: false,
        }),
    }
}

/// What [`clip_grad_norm_on_device`] measured, still on the gradients' device: reading it
/// makes the host wait, so a training step reads it with its losses in one transfer.
#[derive(Debug)]
pub struct DeviceGradNorm {
    /// The global norm before clipping, an fp32 scalar.
    pub total: Tensor,
    /// The factor the gradients were multiplied by (1 when not clipped or not finite).
    pub coef: Tensor,
}

impl DeviceGradNorm {
    /// The norm and whether it clipped, read back to the host.
    pub fn read(&self) -> Result<GradNorm, OptimError> {
        Ok(GradNorm {
            total_norm: self.total.f_double_value(&[])?,
            clipped: self.coef.f_double_value(&[])? < 1.0,
        })
    }
}

/// [`clip_grad_norm`] without reading anything back: the scale is applied on the device
/// whatever the norm (exactly 1, a no-op, when it is below `max_norm` or not finite). None
/// when no parameter has a gradient.
pub fn clip_grad_norm_on_device<'a>(
    params: impl IntoIterator<Item = &'a Tensor>,
    max_norm: f64,
) -> Result<Option<DeviceGradNorm>, OptimError> {
    let grads: Vec<Tensor> = params
        .into_iter()
        .map(Tensor::grad)
        .filter(Tensor::defined)
        .collect();
    let Some(first) = grads.first() else {
        return Ok(None);
    };
    scale_to_norm(&grads, max_norm, first.device().is_cuda()).map(Some)
}

/// Measures the global norm of `grads` and scales them in place to at most `max_norm`,
/// per tensor or (`multi_tensor`, the GPU form, as torch's `clip_grad_norm_(foreach=True)`)
/// with one multi-tensor norm kernel and one multi-tensor multiply.
fn scale_to_norm(
    grads: &[Tensor],
    max_norm: f64,
    multi_tensor: bool,
) -> Result<DeviceGradNorm, OptimError> {
    let refs: Vec<&Tensor> = grads.iter().collect();
    let norms = if multi_tensor {
        foreach_norm_f32(&refs)?
    } else {
        let device = grads[0].device();
        grads
            .iter()
            .map(|g| Ok(tensor_norm(g)?.f_to_device(device)?))
            .collect::<Result<Vec<_>, OptimError>>()?
    };
    let total = Tensor::f_stack(&norms, 0)?.f_norm()?;
    // torch evaluates `max_norm / (total + 1e-6)` as `reciprocal(total + 1e-6) * max_norm` in
    // the norm's dtype; doing the same keeps clipped gradients bit-identical to torch's.
    let coef = total
        .f_add_scalar(1e-6)?
        .f_reciprocal()?
        .f_mul_scalar(max_norm)?
        .f_clamp_max(1.0)?;
    // A non-finite norm leaves the gradients as they are (the caller skips the step).
    let coef = coef.f_where_self(&total.f_isfinite()?, &total.f_ones_like()?)?;
    let _guard = tch::no_grad_guard();
    if multi_tensor {
        foreach_mul_tensor_(&refs, &coef)?;
    } else {
        for grad in grads {
            let _ = grad
                .shallow_clone()
                .f_mul_(&coef.f_to_device(grad.device())?)?;
        }
    }
    Ok(DeviceGradNorm { total, coef })
}

fn tensor_norm(grad: &Tensor) -> Result<Tensor, OptimError> {
    Ok(match grad.kind() {
        Kind::Half | Kind::BFloat16 => grad.f_norm_scalaropt_dtype(2.0, Kind::Float)?,
        _ => grad.f_norm()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A parameter whose gradient is `grad`, made by a backward pass as in training.
    fn param_with_grad(grad: &[f32]) -> Tensor {
        let param = Tensor::zeros([grad.len() as i64], (Kind::Float, tch::Device::Cpu))
            .set_requires_grad(true);
        (&param * Tensor::from_slice(grad))
            .sum(Kind::Float)
            .backward();
        param
    }

    fn grad_values(param: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(param.grad()).unwrap()
    }

    #[test]
    fn clips_to_the_global_norm() {
        // Norms 5 and 12: global norm 13.
        let params = [param_with_grad(&[3.0, 4.0]), param_with_grad(&[12.0])];
        let norm = clip_grad_norm(&params, 1.3).unwrap();
        assert_eq!(norm.total_norm, 13.0);
        assert!(norm.clipped && norm.is_finite());
        let coef = 1.3 / (13.0 + 1e-6);
        let a = grad_values(&params[0]);
        assert!((a[0] as f64 - 3.0 * coef).abs() < 1e-6 && (a[1] as f64 - 4.0 * coef).abs() < 1e-6);
        assert!((grad_values(&params[1])[0] as f64 - 12.0 * coef).abs() < 1e-6);
    }

    #[test]
    fn the_multi_tensor_form_clips_as_the_per_tensor_form() {
        // The GPU path, run on the CPU: same norm and same clipped gradients, bf16 included.
        for kind in [Kind::Float, Kind::BFloat16] {
            let make = || {
                [[3.0f32, 4.0].as_slice(), &[12.0]]
                    .iter()
                    .map(|g| {
                        let param = Tensor::zeros([g.len() as i64], (kind, tch::Device::Cpu))
                            .set_requires_grad(true);
                        (&param * Tensor::from_slice(g).to_kind(kind))
                            .sum(Kind::Float)
                            .backward();
                        param
                    })
                    .collect::<Vec<_>>()
            };
            let (per_tensor, multi) = (make(), make());
            let a = clip_grad_norm(&per_tensor, 1.3).unwrap();
            let grads: Vec<Tensor> = multi.iter().map(Tensor::grad).collect();
            let b = scale_to_norm(&grads, 1.3, true).unwrap().read().unwrap();
            assert_eq!(a, b, "{kind:?}");
            for (x, y) in per_tensor.iter().zip(&multi) {
                assert!(x.grad().equal(&y.grad()), "{kind:?}");
            }
        }
        let nan = [param_with_grad(&[f32::NAN, 1.0])];
        let grads: Vec<Tensor> = nan.iter().map(Tensor::grad).collect();
        let norm = scale_to_norm(&grads, 1.0, true).unwrap().read().unwrap();
        assert!(norm.total_norm.is_nan() && !norm.clipped);
        let kept = Vec::<f32>::try_from(nan[0].grad()).unwrap();
        assert!(kept[0].is_nan() && kept[1] == 1.0, "{kept:?}");
    }

    #[test]
    fn leaves_small_gradients_alone() {
        let params = [param_with_grad(&[0.3, -0.4])];
        let norm = clip_grad_norm(&params, 1.0).unwrap();
        assert!((norm.total_norm - 0.5).abs() < 1e-7);
        assert!(!norm.clipped);
        assert_eq!(grad_values(&params[0]), vec![0.3, -0.4]);
    }

    #[test]
    fn non_finite_gradients_are_reported_and_untouched() {
        let params = [param_with_grad(&[f32::NAN, 1.0]), param_with_grad(&[100.0])];
        let norm = clip_grad_norm(&params, 1.0).unwrap();
        assert!(norm.total_norm.is_nan() && !norm.is_finite() && !norm.clipped);
        assert_eq!(grad_values(&params[1]), vec![100.0]);
        let inf = [param_with_grad(&[f32::INFINITY])];
        assert_eq!(clip_grad_norm(&inf, 1.0).unwrap().total_norm, f64::INFINITY);
    }

    #[test]
    fn parameters_without_gradients_are_ignored() {
        let untouched = Tensor::ones([3], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let params = [untouched, param_with_grad(&[2.0])];
        let norm = clip_grad_norm(&params, 1.0).unwrap();
        assert_eq!(norm.total_norm, 2.0);
        assert!(!params[0].grad().defined());
        let none: [Tensor; 0] = [];
        assert_eq!(clip_grad_norm(&none, 1.0).unwrap().total_norm, 0.0);
    }

    #[test]
    fn bf16_gradients_get_an_fp32_norm() {
        let param = Tensor::zeros([2], (Kind::BFloat16, tch::Device::Cpu)).set_requires_grad(true);
        let grad = Tensor::from_slice(&[3.0f32, 4.0]).to_kind(Kind::BFloat16);
        (&param * grad).sum(Kind::BFloat16).backward();
        let norm = clip_grad_norm([&param], 10.0).unwrap();
        assert_eq!(norm.total_norm, 5.0);
    }
}
