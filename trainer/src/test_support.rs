//! What the unit tests of several modules share.

use tch::{Kind, Tensor};

/// The largest absolute difference of two tensors of one shape, of any dtype, in float64.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double))
        .abs()
        .max()
        .double_value(&[])
}
