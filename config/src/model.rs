//! The SG-WAM model configuration. Defaults are the paper's (Appendix and §Training
//! Objective) where it gives them; where it is silent the choice is documented on the field.
//! Ablations are configuration, never code forks: `geometry.enabled`, `world_model.enabled`,
//! `world_model.null_actions` and `n_dynamics_tokens`.

use serde::{Deserialize, Serialize};

use crate::baseline::{BaselineConfig, PolicyKind};
use crate::error::ConfigError;
use crate::qwen3_5::{Qwen3_5Config, byte_tokenizer};

/// Most dynamics tokens a policy may have (the ablations use at most 16).
pub const MAX_DYNAMICS_TOKENS: i64 = 256;
/// Most flow-matching draws per chunk in training (each multiplies the expert's activations).
pub const MAX_FLOW_SAMPLES: i64 = 64;

/// The whole policy: backbone, dynamics tokens and the three heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SgWamConfig {
    /// What to train: `sgwam` (this model, the default) or one of the positive-control
    /// baselines (`state_mlp`, `pixel_resnet`; [`crate::baseline`]), which read only
    /// `baseline` and the action expert's `horizon` and `action_dim`.
    pub kind: PolicyKind,
    pub backbone: BackboneConfig,
    /// N_q learnable dynamics tokens appended after image and language tokens (paper: 8;
    /// the token-count ablation uses 1, 4, 8, 16).
    pub n_dynamics_tokens: i64,
    pub geometry: GeometryConfig,
    pub world_model: WorldModelConfig,
    pub action_expert: ActionExpertConfig,
    pub baseline: BaselineConfig,
}

impl Default for SgWamConfig {
    fn default() -> Self {
        Self {
            kind: PolicyKind::Sgwam,
            backbone: BackboneConfig::default(),
            n_dynamics_tokens: 8,
            geometry: GeometryConfig::default(),
            world_model: WorldModelConfig::default(),
            action_expert: ActionExpertConfig::default(),
            baseline: BaselineConfig::default(),
        }
    }
}

/// Which Qwen3.5 backbone to build and where its weights come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackboneConfig {
    /// `tiny` (the embedded CPU default) or `qwen3.5-0.8b`. Ignored when `pretrained` is set
    /// (the checkpoint's `config.json` decides).
    pub preset: String,
    /// A Hugging Face Qwen3.5 checkpoint directory to initialise the VLM from.
    pub pretrained: Option<std::path::PathBuf>,
    /// Standard deviation of a random-init backbone's token embeddings; `None` keeps the
    /// preset's (transformers' `initializer_range`, 0.02). At 0.02 the tiny preset's text
    /// enters the decoder about 70 times smaller per element than the merged image tokens of
    /// its random vision tower; this puts the two on one scale for small-scale experiments
    /// (docs/replication.md has what it changed). Only for presets, not `pretrained`.
    pub embedding_init_std: Option<f64>,
    /// The tokenizer of a preset (a pretrained backbone brings its own).
    pub tokenizer: TokenizerConfig,
}

impl Default for BackboneConfig {
    fn default() -> Self {
        Self {
            preset: "tiny".into(),
            pretrained: None,
            embedding_init_std: None,
            tokenizer: TokenizerConfig::Bytes,
        }
    }
}

/// Most ids a trained tokenizer may have: the embedding table is this wide at most.
pub const MAX_TOKENIZER_VOCAB: i64 = 1 << 16;

/// How a preset backbone (random initialisation) turns instructions into tokens. Both keep
/// Qwen3.5's byte-level pipeline and its special tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TokenizerConfig {
    /// The 256 byte tokens and no merges: needs no data, so the demo and tests run anywhere,
    /// but a small model reads each instruction letter by letter.
    Bytes,
    /// Byte-level BPE trained on the training data's instructions when training starts, up to
    /// `vocab_size` ids (special tokens included), and kept in every checkpoint: words the
    /// data uses become single tokens, as in Qwen's own vocabulary.
    Bpe {
        #[serde(default = "default_bpe_vocab_size")]
        vocab_size: i64,
    },
}

fn default_bpe_vocab_size() -> i64 {
    1024
}

impl TokenizerConfig {
    /// The embedding table's width this tokenizer needs; `None` keeps the preset's.
    pub fn vocab_size(&self) -> Option<i64> {
        match self {
            Self::Bytes => None,
            Self::Bpe { vocab_size } => Some(*vocab_size),
        }
    }
}

/// The geometry branch: a token-wise projector G on the main-view image-token states,
/// aligned with frozen teacher features by cosine loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometryConfig {
    pub enabled: bool,
    /// λ_geo (paper: 0.1).
    pub lambda: f64,
    /// D_g, the teacher feature width (VGGT-1B aggregator: 2 × 1024 = 2048).
    pub teacher_dim: i64,
    /// Hidden width of G's two-layer MLP; `None` uses the VLM width. The paper says only
    /// "lightweight token-wise projector".
    pub projector_hidden: Option<i64>,
}

impl Default for GeometryConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            lambda: 0.1,
            teacher_dim: 2048,
            projector_hidden: None,
        }
    }
}

/// The Self-Guided World Predictor and its EMA target pathway.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelConfig {
    pub enabled: bool,
    /// λ_pred (paper: 0.1).
    pub lambda: f64,
    /// d, the width of the latent prediction space (the paper does not give it; 256 keeps P
    /// a compact bottleneck of the 1024-wide VLM states).
    pub latent_dim: i64,
    /// Number of (self-attention, cross-attention, MLP) blocks of the predictor F.
    pub depth: i64,
    pub heads: i64,
    /// Δ, the number of intervening actions and the frame offset of the target (paper: 8).
    pub delta: i64,
    /// μ of the EMA rule Θ̄ ← μΘ̄ + (1−μ)Θ (paper: 0.999).
    pub ema_momentum: f64,
    /// The null-action ablation: an all-zero action sequence through the same encoder.
    pub null_actions: bool,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            lambda: 0.1,
            latent_dim: 256,
            depth: 2,
            heads: 4,
            delta: 8,
            ema_momentum: 0.999,
            null_actions: false,
        }
    }
}

/// How flow-matching times τ are drawn during training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TauSampling {
    /// τ ~ U(0, 1), the paper's choice.
    Uniform,
    /// τ = (s − B)/s with B ~ Beta(α, β), clamped to [0, 1]: the starVLA/GR00T law, which
    /// concentrates τ near 0 (the noisy end) for α = 1.5, β = 1, s = 0.999.
    Beta { alpha: f64, beta: f64, s: f64 },
}

/// The flow-matching action expert: a DiT whose blocks cross-attend to the full VLM context
/// H_t (visual, language and dynamics-token states), conditioned on τ by adaptive norms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionExpertConfig {
    /// H, the action-chunk length (paper: 8).
    pub horizon: i64,
    /// Action dimension: 6-D delta end-effector pose + gripper.
    pub action_dim: i64,
    pub width: i64,
    pub depth: i64,
    pub heads: i64,
    /// Odd blocks self-attend over the action tokens instead of cross-attending (GR00T).
    pub interleave_self_attention: bool,
    pub tau_sampling: TauSampling,
    /// K, the (τ, ε) draws per chunk in training: the expert's loss is the mean over K noisy
    /// copies of each chunk against one VLM context (CogACT's repeated diffusion steps). The
    /// same objective as K = 1 (the paper's) with K times the expert's gradient signal per VLM
    /// forward; the VLM's cost is unchanged.
    pub flow_samples: i64,
    /// Euler steps from τ = 0 (noise) to τ = 1 at inference.
    pub inference_steps: i64,
    /// Scale of the Gaussian the inference integration starts from: 1 samples the learned
    /// chunk distribution (the paper's inference); 0 integrates from its centre, one
    /// deterministic chunk per observation. A small policy whose chunk distribution is still
    /// wide executes a random walk when it samples (docs/replication.md); a
    /// deployment knob like a language model's temperature, not used in training.
    pub inference_noise_scale: f64,
}

impl Default for ActionExpertConfig {
    fn default() -> Self {
        Self {
            horizon: 8,
            action_dim: 7,
            width: 512,
            depth: 8,
            heads: 8,
            interleave_self_attention: true,
            tau_sampling: TauSampling::Uniform,
            flow_samples: 1,
            inference_steps: 10,
            inference_noise_scale: 1.0,
        }
    }
}

impl SgWamConfig {
    /// The small configuration of the embedded demo and CPU tests.
    pub fn tiny() -> Self {
        Self {
            geometry: GeometryConfig {
                teacher_dim: 64,
                ..Default::default()
            },
            world_model: WorldModelConfig {
                latent_dim: 32,
                heads: 2,
                ..Default::default()
            },
            action_expert: ActionExpertConfig {
                width: 64,
                depth: 2,
                heads: 2,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    /// The backbone configuration this policy uses. A preset without pretrained weights
    /// pairs with the embedded byte tokenizer, so it takes that tokenizer's special ids.
    pub fn backbone_config(&self) -> Result<Qwen3_5Config, ConfigError> {
        match &self.backbone.pretrained {
            Some(dir) => Qwen3_5Config::from_file(&dir.join("config.json")),
            None => {
                let mut config =
                    Qwen3_5Config::preset(&self.backbone.preset)?.with_byte_tokenizer_ids();
                if let Some(std) = self.backbone.embedding_init_std {
                    config.text_config.initializer_range = std;
                }
                if let Some(vocab_size) = self.backbone.tokenizer.vocab_size() {
                    config.text_config.vocab_size = vocab_size;
                }
                Ok(config)
            }
        }
    }

    /// Checks values that types cannot; errors name the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = ConfigError::invalid;
        if self.kind.is_baseline() {
            self.baseline.validate()?;
        }
        if self.backbone.pretrained.is_none() {
            Qwen3_5Config::preset(&self.backbone.preset)
                .map_err(|err| invalid("model.backbone.preset", err.message()))?;
        }
        if !(1..=MAX_DYNAMICS_TOKENS).contains(&self.n_dynamics_tokens) {
            return Err(invalid(
                "model.n_dynamics_tokens",
                format!(
                    "must be in [1, {MAX_DYNAMICS_TOKENS}], got {}",
                    self.n_dynamics_tokens
                ),
            ));
        }
        if let Some(std) = self.backbone.embedding_init_std {
            if self.backbone.pretrained.is_some() {
                return Err(invalid(
                    "model.backbone.embedding_init_std",
                    "sets a random initialisation; a pretrained backbone loads its embeddings"
                        .into(),
                ));
            }
            if !(std.is_finite() && std > 0.0) {
                return Err(invalid(
                    "model.backbone.embedding_init_std",
                    format!("must be a positive number, got {std}"),
                ));
            }
        }
        if let Some(vocab_size) = self.backbone.tokenizer.vocab_size() {
            if self.backbone.pretrained.is_some() {
                return Err(invalid(
                    "model.backbone.tokenizer",
                    "trains a tokenizer for a preset; a pretrained backbone brings its own".into(),
                ));
            }
            let min = byte_tokenizer::VOCAB_SIZE;
            if !(min..=MAX_TOKENIZER_VOCAB).contains(&vocab_size) {
                return Err(invalid(
                    "model.backbone.tokenizer.vocab_size",
                    format!(
                        "must be in [{min}, {MAX_TOKENIZER_VOCAB}] (the byte and special tokens \
                         take {min}), got {vocab_size}"
                    ),
                ));
            }
        }
        let expert = &self.action_expert;
        for (key, value) in [
            ("model.action_expert.horizon", expert.horizon),
            ("model.action_expert.action_dim", expert.action_dim),
            ("model.action_expert.width", expert.width),
            ("model.action_expert.depth", expert.depth),
            ("model.action_expert.heads", expert.heads),
            (
                "model.action_expert.inference_steps",
                expert.inference_steps,
            ),
            ("model.world_model.latent_dim", self.world_model.latent_dim),
            ("model.world_model.depth", self.world_model.depth),
            ("model.world_model.heads", self.world_model.heads),
            ("model.world_model.delta", self.world_model.delta),
            ("model.geometry.teacher_dim", self.geometry.teacher_dim),
        ] {
            if value < 1 {
                return Err(invalid(key, format!("must be at least 1, got {value}")));
            }
        }
        if !(1..=MAX_FLOW_SAMPLES).contains(&expert.flow_samples) {
            return Err(invalid(
                "model.action_expert.flow_samples",
                format!(
                    "must be in [1, {MAX_FLOW_SAMPLES}], got {}",
                    expert.flow_samples
                ),
            ));
        }
        if !(expert.inference_noise_scale.is_finite() && expert.inference_noise_scale >= 0.0) {
            return Err(invalid(
                "model.action_expert.inference_noise_scale",
                format!(
                    "must be a number at least 0, got {}",
                    expert.inference_noise_scale
                ),
            ));
        }
        if expert.width % expert.heads != 0 {
            return Err(invalid(
                "model.action_expert.heads",
                format!(
                    "width {} is not divisible by {} heads",
                    expert.width, expert.heads
                ),
            ));
        }
        let world = &self.world_model;
        if world.latent_dim % world.heads != 0 {
            return Err(invalid(
                "model.world_model.heads",
                format!(
                    "latent_dim {} is not divisible by {} heads",
                    world.latent_dim, world.heads
                ),
            ));
        }
        if !(0.0..=1.0).contains(&world.ema_momentum) {
            return Err(invalid(
                "model.world_model.ema_momentum",
                format!("must be in [0, 1], got {}", world.ema_momentum),
            ));
        }
        for (key, value) in [
            ("model.geometry.lambda", self.geometry.lambda),
            ("model.world_model.lambda", world.lambda),
        ] {
            if !value.is_finite() || value < 0.0 {
                return Err(invalid(
                    key,
                    format!("must be a finite non-negative weight, got {value}"),
                ));
            }
        }
        if let TauSampling::Beta { alpha, beta, s } = expert.tau_sampling
            && (alpha <= 0.0 || beta <= 0.0 || s <= 0.0 || s > 1.0)
        {
            return Err(invalid(
                "model.action_expert.tau_sampling",
                format!("Beta needs alpha, beta > 0 and s in (0, 1], got {alpha}, {beta}, {s}"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let config = SgWamConfig::default();
        assert_eq!(config.n_dynamics_tokens, 8);
        assert_eq!(config.geometry.lambda, 0.1);
        assert_eq!(config.world_model.lambda, 0.1);
        assert_eq!(config.world_model.ema_momentum, 0.999);
        assert_eq!(config.world_model.delta, 8);
        assert_eq!(config.action_expert.horizon, 8);
        assert_eq!(config.action_expert.flow_samples, 1);
        assert_eq!(config.geometry.teacher_dim, 2048);
        config.validate().unwrap();
        SgWamConfig::tiny().validate().unwrap();
    }

    #[test]
    fn unknown_and_invalid_fields_are_named() {
        let err =
            serde_json::from_str::<SgWamConfig>(r#"{"world_model": {"lamda": 0.2}}"#).unwrap_err();
        assert!(err.to_string().contains("lamda"), "{err}");
        let mut config = SgWamConfig::tiny();
        config.n_dynamics_tokens = 0;
        assert!(
            config
                .validate()
                .unwrap_err()
                .to_string()
                .contains("model.n_dynamics_tokens")
        );
        config = SgWamConfig::tiny();
        config.world_model.ema_momentum = 1.5;
        assert!(
            config
                .validate()
                .unwrap_err()
                .to_string()
                .contains("ema_momentum")
        );
        for flow_samples in [0, MAX_FLOW_SAMPLES + 1] {
            config = SgWamConfig::tiny();
            config.action_expert.flow_samples = flow_samples;
            let err = config.validate().unwrap_err().to_string();
            assert!(
                err.contains("model.action_expert.flow_samples")
                    && err.contains(&flow_samples.to_string()),
                "{err}"
            );
        }
    }

    #[test]
    fn a_trained_tokenizer_sets_the_embedding_width_and_is_checked() {
        let bpe: SgWamConfig = serde_json::from_str(
            r#"{"backbone": {"preset": "tiny-2d", "tokenizer": {"kind": "bpe"}}}"#,
        )
        .unwrap();
        assert_eq!(
            bpe.backbone.tokenizer,
            TokenizerConfig::Bpe { vocab_size: 1024 }
        );
        bpe.validate().unwrap();
        assert_eq!(bpe.backbone_config().unwrap().text_config.vocab_size, 1024);
        let bytes = SgWamConfig::default();
        assert_eq!(
            bytes.backbone_config().unwrap().text_config.vocab_size,
            byte_tokenizer::VOCAB_SIZE
        );

        let mut small = bpe.clone();
        small.backbone.tokenizer = TokenizerConfig::Bpe { vocab_size: 300 };
        let err = small.validate().unwrap_err().to_string();
        assert!(
            err.contains("model.backbone.tokenizer.vocab_size") && err.contains("300"),
            "{err}"
        );
        let mut pretrained = bpe;
        pretrained.backbone.pretrained = Some("/models/qwen".into());
        let err = pretrained.validate().unwrap_err().to_string();
        assert!(err.contains("model.backbone.tokenizer"), "{err}");
        let err = serde_json::from_str::<SgWamConfig>(
            r#"{"backbone": {"tokenizer": {"kind": "wordpiece"}}}"#,
        )
        .unwrap_err();
        assert!(err.to_string().contains("wordpiece"), "{err}");
    }
}
