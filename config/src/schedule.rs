//! The learning-rate schedule: linear warmup, then cosine decay to a floor.
//!
//! This is transformers' `get_cosine_with_min_lr_schedule_with_warmup` (the `cosine_with_min_lr`
//! scheduler starVLA trains with), computed the same way so our learning rates equal a Python
//! run's bit for bit. Like that schedule (a `LambdaLR`), it yields a factor that multiplies each
//! parameter group's own peak rate; SG-WAM's groups have different peaks (VLM 1e-5, modules
//! trained from scratch 2.5e-5, action head 1e-4), so one schedule serves them all.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Warmup and cosine decay, in optimizer steps.
///
/// The factor at step `s` (the number of optimizer steps already taken) is:
///
/// - during warmup (`s < warmup_steps`): `s / max(1, warmup_steps)`, so the very first step
///   runs at lr 0, as in transformers;
/// - after: `r + (1 − r) · ½ (1 + cos(π p))` with `p = (s − warmup) / max(1, total − warmup)`
///   and `r = min_lr_ratio`. Unlike transformers, `p` is clamped to 1 so that steps past
///   `total_steps` stay at the floor instead of climbing the next cosine period.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrSchedule {
    #[serde(default = "default_warmup_steps")]
    pub warmup_steps: u64,
    /// The step at which the cosine reaches the floor (warmup included).
    pub total_steps: u64,
    /// The floor as a fraction of each group's peak.
    ///
    /// The default 0.04 is what starVLA's `min_lr: 1e-6` actually does: transformers turns
    /// `min_lr` into a ratio of the optimizer's *default* lr (its base, 2.5e-5) and applies that
    /// ratio to every group, so the VLM decays to 4e-7 and the action head to 4e-6, not all to
    /// 1e-6. Expressing the floor as a ratio keeps that behaviour explicit.
    #[serde(default = "default_min_lr_ratio")]
    pub min_lr_ratio: f64,
}

fn default_warmup_steps() -> u64 {
    5000
}

fn default_min_lr_ratio() -> f64 {
    1e-6 / 2.5e-5
}

impl LrSchedule {
    /// A schedule with the default warmup and floor.
    pub fn new(total_steps: u64) -> Self {
        Self {
            warmup_steps: default_warmup_steps(),
            total_steps,
            min_lr_ratio: default_min_lr_ratio(),
        }
    }

    /// Rejects a floor outside [0, 1] and a warmup that fills the whole run (no step would
    /// reach the peak rate); transformers accepts both silently, but either is almost surely
    /// a typo in a config. Keys are named at their place in a training config.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return Err(config_error(
                "min_lr_ratio",
                format!("must be in [0, 1], got {}", self.min_lr_ratio),
            ));
        }
        if self.warmup_steps > 0 && self.warmup_steps >= self.total_steps {
            return Err(config_error(
                "warmup_steps",
                format!(
                    "{} warm-up steps must be fewer than train.total_steps ({})",
                    self.warmup_steps, self.total_steps
                ),
            ));
        }
        Ok(())
    }

    /// The multiplier of every group's peak lr at `step`, in [0, 1].
    pub fn lr_factor(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return step as f64 / self.warmup_steps.max(1) as f64;
        }
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        // Same expression and order as transformers (num_cycles = 0.5, so π·0.5·2 = π exactly).
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        let factor = cosine * (1.0 - self.min_lr_ratio) + self.min_lr_ratio;
        factor.max(0.0)
    }

    /// The lr at `step` of a group whose peak is `peak`; `LambdaLR` computes it the same way.
    pub fn lr(&self, peak: f64, step: u64) -> f64 {
        peak * self.lr_factor(step)
    }
}

fn config_error(key: &str, message: String) -> ConfigError {
    ConfigError::invalid(&format!("optim.{key}"), message)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(warmup_steps: u64, total_steps: u64, min_lr_ratio: f64) -> LrSchedule {
        LrSchedule {
            warmup_steps,
            total_steps,
            min_lr_ratio,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * b.abs().max(1.0)
    }

    #[test]
    fn warmup_is_linear_from_zero_and_reaches_the_peak() {
        let s = schedule(100, 1000, 0.04);
        assert_eq!(s.lr_factor(0), 0.0);
        for step in 0..100 {
            assert!(close(s.lr_factor(step), step as f64 / 100.0), "step {step}");
        }
        assert_eq!(s.lr_factor(100), 1.0);
        assert_eq!(s.lr(1e-4, 100), 1e-4);
        assert!(close(s.lr(1e-4, 50), 0.5e-4));
    }

    #[test]
    fn cosine_midpoint_is_halfway_and_the_end_is_the_floor() {
        let s = schedule(100, 1100, 0.04);
        assert!(close(s.lr_factor(600), (1.0 + 0.04) / 2.0));
        assert!(close(s.lr_factor(1100), 0.04));
        assert!(close(s.lr(2.5e-5, 1100), 1e-6));
    }

    #[test]
    fn steps_past_the_end_stay_at_the_floor() {
        let s = schedule(10, 100, 0.1);
        for step in [100, 101, 150, 190, 10_000] {
            assert!(close(s.lr_factor(step), 0.1), "step {step}");
        }
    }

    #[test]
    fn decay_is_monotone_non_increasing() {
        let s = schedule(50, 777, 0.04);
        let factors: Vec<f64> = (50..900).map(|step| s.lr_factor(step)).collect();
        assert!(factors.windows(2).all(|w| w[1] <= w[0]));
        assert!(factors.iter().all(|f| (0.04 - 1e-15..=1.0).contains(f)));
    }

    #[test]
    fn zero_warmup_starts_at_the_peak() {
        let s = schedule(0, 10, 0.0);
        assert_eq!(s.lr_factor(0), 1.0);
        assert!(close(s.lr_factor(5), 0.5));
        assert!(close(s.lr_factor(10), 0.0));
        // A run of zero steps does not divide by zero.
        assert_eq!(schedule(0, 0, 0.2).lr_factor(0), 1.0);
    }

    #[test]
    fn matches_transformers_formula() {
        // transformers' lambda with num_cycles 0.5, written out as in optimization.py.
        let (warmup, total, rate) = (7u64, 40u64, 0.04);
        let s = schedule(warmup, total, rate);
        for step in 0..=total {
            let expected = if step < warmup {
                step as f64 / warmup.max(1) as f64
            } else {
                let progress = (step - warmup) as f64 / (total - warmup).max(1) as f64;
                let f = 0.5 * (1.0 + (std::f64::consts::PI * 0.5 * 2.0 * progress).cos());
                (f * (1.0 - rate) + rate).max(0.0)
            };
            assert_eq!(s.lr_factor(step), expected, "step {step}");
        }
    }

    #[test]
    fn config_defaults_and_validation() {
        let s: LrSchedule = serde_json::from_str(r#"{"total_steps": 30000}"#).unwrap();
        assert_eq!(s, LrSchedule::new(30000));
        assert_eq!(s.warmup_steps, 5000);
        assert!(close(s.min_lr_ratio, 0.04));
        s.validate().unwrap();
        assert!(serde_json::from_str::<LrSchedule>(r#"{"total_steps": 1, "min_lr": 0}"#).is_err());
        let err = schedule(10, 5, 0.0).validate().unwrap_err().to_string();
        assert!(err.contains("optim.warmup_steps"), "{err}");
        // A warm-up as long as the run never reaches the peak; none at all is fine.
        assert!(schedule(5, 5, 0.0).validate().is_err());
        schedule(4, 5, 0.0).validate().unwrap();
        schedule(0, 1, 0.0).validate().unwrap();
        assert!(schedule(0, 5, 1.5).validate().is_err());
        assert!(schedule(0, 5, f64::NAN).validate().is_err());
    }
}
