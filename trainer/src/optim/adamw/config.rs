//! AdamW's hyperparameters, defined in `sgwam-config` with the rest of the training config.

pub use sgwam_config::adamw::{AdamWConfig, AdamWImplementation};

use crate::optim::OptimError;

/// Rates, decays and factors must be finite and non-negative.
pub(super) fn check_rate(key: &str, value: f64) -> Result<(), OptimError> {
    if value.is_finite() && value >= 0.0 {
        return Ok(());
    }
    let message = format!("must be a finite non-negative number, got {value}");
    Err(OptimError::Config {
        key: key.into(),
        message,
    })
}
