//! Action and state normalization and its inverse for inference.
//!
//! Follows starVLA's LIBERO recipe: the six arm dimensions (xyz, rpy) map to [-1, 1] by their
//! min/max, or by q01/q99 (openvla's BOUNDS_Q99, clipped to [-1, 1]), and the gripper stays
//! raw (LIBERO's -1 open / +1 close). A dimension whose bounds coincide maps to 0, and its
//! inverse returns the bound, so constant dimensions never divide by zero.

use serde::{Deserialize, Serialize};

use crate::sample::{ACTION_DIM, Action};
use crate::stats::FeatureStats;

/// Index of the gripper in a 7-D action; never normalized.
pub const GRIPPER_DIM: usize = 6;

/// How actions (and, if enabled, states) are mapped to the model's range; a training
/// config's `data.normalization`.
pub use sgwam_config::data::Normalization;

/// Bounds per dimension plus the mode: everything inference needs to undo the mapping.
/// Serializable so the trainer can save it beside a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mode: Normalization,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// `None` when state normalization is off.
    pub state_bounds: Option<(Vec<f32>, Vec<f32>)>,
}

impl Normalizer {
    /// A normalizer from the store's statistics.
    pub fn new(
        mode: Normalization,
        action: &FeatureStats,
        state: Option<&FeatureStats>,
    ) -> Normalizer {
        let bounds = |stats: &FeatureStats| match mode {
            Normalization::MinMax => (stats.min.clone(), stats.max.clone()),
            Normalization::Q01Q99 => (stats.q01.clone(), stats.q99.clone()),
        };
        let (action_low, action_high) = bounds(action);
        Normalizer {
            mode,
            action_low,
            action_high,
            state_bounds: state.map(bounds),
        }
    }

    /// Normalizes one action (gripper untouched).
    pub fn normalize_action(&self, action: &Action) -> Action {
        let mut out = *action;
        for d in 0..ACTION_DIM {
            if d != GRIPPER_DIM {
                out[d] = self.forward(action[d], self.action_low[d], self.action_high[d]);
            }
        }
        out
    }

    /// Inverse of [`Normalizer::normalize_action`] (exact inside the bounds).
    pub fn denormalize_action(&self, action: &Action) -> Action {
        let mut out = *action;
        for d in 0..ACTION_DIM {
            if d != GRIPPER_DIM {
                out[d] = inverse(action[d], self.action_low[d], self.action_high[d]);
            }
        }
        out
    }

    /// Denormalizes a predicted chunk for execution on the robot.
    pub fn denormalize_actions(&self, actions: &[Action]) -> Vec<Action> {
        actions.iter().map(|a| self.denormalize_action(a)).collect()
    }

    /// Normalizes a proprio state when state normalization is on; otherwise copies it.
    pub fn normalize_state(&self, state: &[f32]) -> Vec<f32> {
        match &self.state_bounds {
            None => state.to_vec(),
            Some((low, high)) => state
                .iter()
                .zip(low.iter().zip(high))
                .map(|(&x, (&lo, &hi))| self.forward(x, lo, hi))
                .collect(),
        }
    }

    fn forward(&self, x: f32, low: f32, high: f32) -> f32 {
        let range = high - low;
        if range.abs() < 1e-8 {
            return 0.0;
        }
        let y = 2.0 * (x - low) / range - 1.0;
        match self.mode {
            Normalization::MinMax => y,
            Normalization::Q01Q99 => y.clamp(-1.0, 1.0),
        }
    }
}

fn inverse(y: f32, low: f32, high: f32) -> f32 {
    let range = high - low;
    if range.abs() < 1e-8 {
        return low;
    }
    (y + 1.0) / 2.0 * range + low
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::StatsAccumulator;

    fn stats() -> FeatureStats {
        let mut acc = StatsAccumulator::new(ACTION_DIM);
        for i in 0..101 {
            let x = i as f32 / 100.0;
            acc.push(&[
                x,
                -x,
                2.0 * x,
                0.5,
                x - 0.5,
                x * 0.1,
                if i % 2 == 0 { -1.0 } else { 1.0 },
            ]);
        }
        acc.finish()
    }

    #[test]
    fn minmax_round_trips_and_maps_bounds_to_unit_range() {
        let normalizer = Normalizer::new(Normalization::MinMax, &stats(), None);
        let action = [0.25, -0.75, 1.0, 0.5, 0.1, 0.02, 1.0];
        let normalized = normalizer.normalize_action(&action);
        assert!((normalized[0] - -0.5).abs() < 1e-6);
        assert!((normalized[2] - 0.0).abs() < 1e-6);
        assert_eq!(normalized[3], 0.0, "constant dimension maps to 0");
        assert_eq!(normalized[GRIPPER_DIM], 1.0, "gripper stays raw");
        let back = normalizer.denormalize_action(&normalized);
        for d in 0..ACTION_DIM {
            assert!((back[d] - action[d]).abs() < 1e-5, "dim {d}");
        }
    }

    #[test]
    fn q01q99_clips_outside_the_quantiles() {
        let normalizer = Normalizer::new(Normalization::Q01Q99, &stats(), None);
        let normalized = normalizer.normalize_action(&[1.0, 0.0, 0.0, 0.5, 0.0, 0.0, -1.0]);
        assert_eq!(normalized[0], 1.0);
        assert_eq!(normalized[1], 1.0);
        assert_eq!(normalized[GRIPPER_DIM], -1.0);
    }
}
