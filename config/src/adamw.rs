//! AdamW's hyperparameters, as they appear in a training config.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Hyperparameters shared by all groups. Defaults are starVLA's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    /// starVLA's 0.95 rather than torch's 0.999: the second moment forgets faster, which
    /// tolerates the gradient-scale shifts of multi-task robot data.
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// The decay of groups that do not set their own. starVLA's 1e-8 is, in effect, none.
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f64,
    /// How the update runs; the math is the same.
    #[serde(default)]
    pub implementation: AdamWImplementation,
}

/// Which kernels run the AdamW update.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdamWImplementation {
    /// `fused` for parameters on a GPU, `per_parameter` on the CPU.
    #[default]
    Auto,
    /// torch's `_single_tensor_adamw` op by op (`AdamW(foreach=False)`): bit-identical to a
    /// Python run on the same libtorch, about a dozen kernels per parameter.
    PerParameter,
    /// torch's `_fused_adamw_` (`AdamW(fused=True)`): a few multi-tensor kernels for all
    /// parameters of a group. Agrees with the per-parameter form to rounding (it evaluates
    /// the same expression in one kernel, in a different order).
    Fused,
}

impl AdamWImplementation {
    /// Resolves `Auto` for parameters that live on a CUDA device (`on_cuda`) or not.
    pub fn resolve(self, on_cuda: bool) -> Self {
        match self {
            Self::Auto if on_cuda => Self::Fused,
            Self::Auto => Self::PerParameter,
            other => other,
        }
    }
}

fn default_beta1() -> f64 {
    0.9
}

fn default_beta2() -> f64 {
    0.95
}

fn default_eps() -> f64 {
    1e-8
}

fn default_weight_decay() -> f64 {
    1e-8
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: default_beta1(),
            beta2: default_beta2(),
            eps: default_eps(),
            weight_decay: default_weight_decay(),
            implementation: AdamWImplementation::Auto,
        }
    }
}

impl AdamWConfig {
    /// torch's checks: betas in [0, 1), non-negative eps and decay. Keys are named at
    /// their place in a training config (`optim.adamw.beta2`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (key, beta) in [
            ("optim.adamw.beta1", self.beta1),
            ("optim.adamw.beta2", self.beta2),
        ] {
            if !(0.0..1.0).contains(&beta) {
                return Err(ConfigError::invalid(
                    key,
                    format!("must be in [0, 1), got {beta}"),
                ));
            }
        }
        for (key, value) in [
            ("optim.adamw.eps", self.eps),
            ("optim.adamw.weight_decay", self.weight_decay),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ConfigError::invalid(
                    key,
                    format!("must be a finite non-negative number, got {value}"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_are_starvla_and_unknown_keys_are_rejected() {
        let config: AdamWConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(config, AdamWConfig::default());
        assert_eq!((config.beta1, config.beta2, config.eps), (0.9, 0.95, 1e-8));
        assert!(serde_json::from_str::<AdamWConfig>(r#"{"betas": [0.9, 0.9]}"#).is_err());
        let bad = AdamWConfig {
            beta2: 1.0,
            ..Default::default()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("`optim.adamw.beta2`"), "{err}");
        assert_eq!(
            AdamWImplementation::Auto.resolve(false),
            AdamWImplementation::PerParameter
        );
        assert_eq!(
            AdamWImplementation::Auto.resolve(true),
            AdamWImplementation::Fused
        );
        let per = AdamWImplementation::PerParameter;
        assert_eq!(per.resolve(true), per);
    }
}
