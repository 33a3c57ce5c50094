//! Which policy the trainer builds, and the settings of the positive-control baselines.
//!
//! The baselines exist to show that the benchmark can be learned at all by this trainer's
//! data path, chunking, normalisation and evaluation, before SG-WAM's own results are read:
//! - `state_mlp`: an MLP from the simulator's privileged state (gripper, every object's
//!   position, the task) to the action chunk;
//! - `pixel_resnet`: both camera views through small GroupNorm ResNets with spatial-softmax
//!   keypoints (robomimic's visual encoder, with Diffusion Policy's GroupNorm), plus a learned
//!   instruction embedding, to the same chunk head.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// The policy a training config builds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// SG-WAM: the Qwen3.5 VLM with dynamics tokens, geometry and world-model losses and the
    /// flow-matching action expert.
    #[default]
    Sgwam,
    /// The privileged-state positive control (reads the store's whole state vector).
    StateMlp,
    /// The pixel positive control (reads both views and the instruction).
    PixelResnet,
}

impl PolicyKind {
    /// Whether a policy of this kind with `config` reads the store's state.
    pub fn reads_state(self, config: &BaselineConfig) -> bool {
        match self {
            PolicyKind::StateMlp => true,
            PolicyKind::PixelResnet => config.proprio_dim > 0,
            PolicyKind::Sgwam => false,
        }
    }

    /// Whether this kind is one of the baselines of the trainer's `baselines` module.
    pub fn is_baseline(self) -> bool {
        self != PolicyKind::Sgwam
    }

    /// The name used in configs.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Sgwam => "sgwam",
            PolicyKind::StateMlp => "state_mlp",
            PolicyKind::PixelResnet => "pixel_resnet",
        }
    }
}

/// Settings of the baseline policies (`model.baseline`); SG-WAM ignores them. The chunk's
/// shape is `model.action_expert.horizon` x `model.action_expert.action_dim` for every kind,
/// the views come at the store's `data.image_size` (robomimic's 84 is a good choice), and
/// every parameter learns at `optim.lr_action_expert`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselineConfig {
    /// Width of the chunk head's hidden layers (and of the state MLP's trunk).
    pub hidden: i64,
    /// Hidden layers of the chunk head.
    pub depth: i64,
    /// Values of the store's state vector (`state_mlp`): a synthetic store's 8-D proprio
    /// state and the simulator's 65 privileged values. Every sample's state is checked
    /// against it. The privileged values come from the simulator itself, so the evaluator's
    /// camera and language perturbations do not reach this baseline.
    pub state_dim: i64,
    /// Pixels of the random shift applied to each view during training (DrQ-style
    /// pad-and-crop, the augmentation robomimic and Diffusion Policy depend on); 0 = none.
    pub random_shift: i64,
    /// Output channels of the ResNet's stages; each stage halves the resolution.
    pub channels: Vec<i64>,
    /// GroupNorm groups in the ResNet (every stage's channels must be divisible).
    pub groups: i64,
    /// Spatial-softmax keypoints per view (robomimic: 32).
    pub keypoints: i64,
    /// Leading values of the store's state the pixel baseline also reads, normalised: 8 is
    /// a synthetic or LIBERO store's proprio state (robomimic's image policies read theirs);
    /// 0, the default, keeps it to the views and the instruction as SG-WAM is.
    pub proprio_dim: i64,
    /// Width of the learned instruction embedding (`pixel_resnet`).
    pub text_dim: i64,
    /// Hash buckets of the instruction's words and word pairs.
    pub text_buckets: i64,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self {
            hidden: 512,
            depth: 3,
            state_dim: 73,
            random_shift: 4,
            channels: vec![32, 64, 128],
            groups: 8,
            keypoints: 32,
            proprio_dim: 0,
            text_dim: 64,
            text_buckets: 4096,
        }
    }
}

impl BaselineConfig {
    /// Checks values that types cannot; errors name the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = ConfigError::invalid;
        for (key, value) in [
            ("model.baseline.hidden", self.hidden),
            ("model.baseline.depth", self.depth),
            ("model.baseline.state_dim", self.state_dim),
            ("model.baseline.groups", self.groups),
            ("model.baseline.keypoints", self.keypoints),
            ("model.baseline.text_dim", self.text_dim),
            ("model.baseline.text_buckets", self.text_buckets),
        ] {
            if value < 1 {
                return Err(invalid(key, format!("must be at least 1, got {value}")));
            }
        }
        if self.proprio_dim < 0 || self.proprio_dim > self.state_dim {
            return Err(invalid(
                "model.baseline.proprio_dim",
                format!(
                    "must be in [0, state_dim = {}], got {}",
                    self.state_dim, self.proprio_dim
                ),
            ));
        }
        if !(0..=32).contains(&self.random_shift) {
            return Err(invalid(
                "model.baseline.random_shift",
                format!("must be in [0, 32] pixels, got {}", self.random_shift),
            ));
        }
        if self.channels.is_empty() {
            return Err(invalid(
                "model.baseline.channels",
                "needs at least one stage".into(),
            ));
        }
        if let Some(&c) = self
            .channels
            .iter()
            .find(|&&c| c < 1 || c % self.groups != 0)
        {
            return Err(invalid(
                "model.baseline.channels",
                format!("{c} channels do not split into {} groups", self.groups),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_are_named() {
        BaselineConfig::default().validate().unwrap();
        let config = BaselineConfig {
            channels: vec![32, 60],
            ..Default::default()
        };
        let err = config.validate().unwrap_err().to_string();
        assert!(
            err.contains("model.baseline.channels") && err.contains("60"),
            "{err}"
        );
        let config = BaselineConfig {
            random_shift: 42,
            ..Default::default()
        };
        assert!(
            config
                .validate()
                .unwrap_err()
                .to_string()
                .contains("model.baseline.random_shift")
        );
        let kind: PolicyKind = serde_json::from_str("\"pixel_resnet\"").unwrap();
        assert_eq!(kind, PolicyKind::PixelResnet);
        assert!(kind.is_baseline() && !PolicyKind::Sgwam.is_baseline());
    }
}
