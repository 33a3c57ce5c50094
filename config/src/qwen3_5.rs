//! Qwen3.5 configuration, read from a Hugging Face `config.json`.
//!
//! Field names and defaults follow transformers' `Qwen3_5Config`, so a checkpoint's own
//! `config.json` deserializes as is. Unknown keys are tolerated (checkpoints carry many keys
//! we do not need); a key with a wrong type or an inconsistent value is an error that names
//! the key by its path, e.g. `text_config.num_key_value_heads`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// The special-token ids of the embedded byte tokenizer (the trainer's
/// `preprocess::byte_tokenizer`), which the small presets' token ids match.
pub mod byte_tokenizer {
    pub const ENDOFTEXT_ID: i64 = 256;
    pub const IM_START_ID: i64 = 257;
    pub const IM_END_ID: i64 = 258;
    pub const VISION_START_ID: i64 = 259;
    pub const VISION_END_ID: i64 = 260;
    pub const IMAGE_PAD_ID: i64 = 261;
    pub const VIDEO_PAD_ID: i64 = 262;
    /// Embedding rows of the tiny presets (the 263 ids rounded up to a multiple of 64).
    pub const VOCAB_SIZE: i64 = 320;
}

/// The kind of token mixer of one decoder layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LayerType {
    /// Gated DeltaNet (linear attention with a recurrent state).
    LinearAttention,
    /// Gated softmax attention with partial M-RoPE.
    FullAttention,
}

/// Rotary embedding parameters of the text decoder (`rope_parameters`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextRopeParameters {
    /// Base of the geometric frequency progression.
    #[serde(default = "default_text_rope_theta")]
    pub rope_theta: f64,
    /// Fraction of each head's dimensions that is rotated (the rest passes through).
    #[serde(default = "default_partial_rotary_factor")]
    pub partial_rotary_factor: f64,
    /// How many of the rotary frequencies follow the temporal, height and width position.
    #[serde(default = "default_mrope_section")]
    pub mrope_section: Vec<i64>,
    /// Qwen3.5 interleaves the three axes over the frequencies (T,H,W,T,H,W,...).
    #[serde(default = "default_true")]
    pub mrope_interleaved: bool,
    /// Only `default` is supported.
    #[serde(default = "default_rope_type")]
    pub rope_type: String,
}

impl Default for TextRopeParameters {
    fn default() -> Self {
        Self {
            rope_theta: default_text_rope_theta(),
            partial_rotary_factor: default_partial_rotary_factor(),
            mrope_section: default_mrope_section(),
            mrope_interleaved: true,
            rope_type: default_rope_type(),
        }
    }
}

/// The text decoder (`text_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    pub vocab_size: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    /// Query heads of the full-attention layers.
    pub num_attention_heads: i64,
    /// Key/value heads of the full-attention layers (grouped-query attention).
    pub num_key_value_heads: i64,
    #[serde(default = "default_head_dim")]
    pub head_dim: i64,
    #[serde(default = "default_rms_norm_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_hidden_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default = "default_conv_kernel")]
    pub linear_conv_kernel_dim: i64,
    #[serde(default = "default_linear_head_dim")]
    pub linear_key_head_dim: i64,
    #[serde(default = "default_linear_head_dim")]
    pub linear_value_head_dim: i64,
    #[serde(default = "default_linear_key_heads")]
    pub linear_num_key_heads: i64,
    #[serde(default = "default_linear_value_heads")]
    pub linear_num_value_heads: i64,
    /// Explicit per-layer mixer kinds; derived from `full_attention_interval` when absent.
    #[serde(default)]
    pub layer_types: Option<Vec<LayerType>>,
    #[serde(default = "default_full_attention_interval")]
    pub full_attention_interval: i64,
    #[serde(default, alias = "rope_scaling")]
    pub rope_parameters: Option<TextRopeParameters>,
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    /// Standard deviation of the token embeddings at random initialisation (transformers'
    /// `initializer_range`). Irrelevant once weights are loaded.
    #[serde(default = "default_initializer_range")]
    pub initializer_range: f64,
}

/// The vision tower (`vision_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub depth: i64,
    pub hidden_size: i64,
    #[serde(default = "default_vision_act")]
    pub hidden_act: String,
    pub intermediate_size: i64,
    #[serde(alias = "num_attention_heads")]
    pub num_heads: i64,
    #[serde(default = "default_in_channels")]
    pub in_channels: i64,
    #[serde(default = "default_patch_size")]
    pub patch_size: i64,
    #[serde(default = "default_merge")]
    pub spatial_merge_size: i64,
    #[serde(default = "default_merge")]
    pub temporal_patch_size: i64,
    pub out_hidden_size: i64,
    #[serde(default = "default_num_position_embeddings")]
    pub num_position_embeddings: i64,
    /// Standard deviation of a random-init tower's learned position embedding
    /// (transformers' `initializer_range`, 0.02). Irrelevant once weights are loaded.
    #[serde(default = "default_initializer_range")]
    pub initializer_range: f64,
    /// Base of the axial 2-D rotary frequencies.
    #[serde(default, alias = "rope_scaling")]
    pub rope_parameters: Option<VisionRopeParameters>,
}

/// Rotary parameters of the vision tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionRopeParameters {
    #[serde(default = "default_vision_rope_theta")]
    pub rope_theta: f64,
}

/// The whole `Qwen3_5ForConditionalGeneration` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Qwen3_5Config {
    pub text_config: TextConfig,
    pub vision_config: VisionConfig,
    #[serde(default = "default_image_token_id")]
    pub image_token_id: i64,
    #[serde(default = "default_video_token_id")]
    pub video_token_id: i64,
    #[serde(default = "default_vision_start_token_id")]
    pub vision_start_token_id: i64,
    #[serde(default = "default_vision_end_token_id")]
    pub vision_end_token_id: i64,
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

impl Qwen3_5Config {
    /// Reads and validates `config.json`.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_str(&text).map_err(|err| err.in_file(path))
    }

    /// Parses and validates a `config.json` document.
    pub fn from_json_str(text: &str) -> Result<Self, ConfigError> {
        let deserializer = &mut serde_json::Deserializer::from_str(text);
        let config: Self = ConfigError::deserialize_keyed(deserializer, "<root>")?;
        config.validate()?;
        Ok(config)
    }

    /// The Qwen3.5-0.8B configuration (the checkpoint's `config.json`).
    pub fn qwen3_5_0p8b() -> Self {
        Self {
            text_config: TextConfig {
                vocab_size: 248_320,
                hidden_size: 1024,
                intermediate_size: 3584,
                num_hidden_layers: 24,
                num_attention_heads: 8,
                num_key_value_heads: 2,
                head_dim: 256,
                rms_norm_eps: 1e-6,
                hidden_act: "silu".into(),
                attention_bias: false,
                linear_conv_kernel_dim: 4,
                linear_key_head_dim: 128,
                linear_value_head_dim: 128,
                linear_num_key_heads: 16,
                linear_num_value_heads: 16,
                layer_types: None,
                full_attention_interval: 4,
                rope_parameters: Some(TextRopeParameters {
                    rope_theta: 10_000_000.0,
                    partial_rotary_factor: 0.25,
                    mrope_section: vec![11, 11, 10],
                    mrope_interleaved: true,
                    rope_type: "default".into(),
                }),
                tie_word_embeddings: Some(true),
                initializer_range: default_initializer_range(),
            },
            vision_config: VisionConfig {
                depth: 12,
                hidden_size: 768,
                hidden_act: "gelu_pytorch_tanh".into(),
                intermediate_size: 3072,
                num_heads: 12,
                in_channels: 3,
                patch_size: 16,
                spatial_merge_size: 2,
                temporal_patch_size: 2,
                out_hidden_size: 1024,
                num_position_embeddings: 2304,
                initializer_range: default_initializer_range(),
                rope_parameters: None,
            },
            image_token_id: default_image_token_id(),
            video_token_id: default_video_token_id(),
            vision_start_token_id: default_vision_start_token_id(),
            vision_end_token_id: default_vision_end_token_id(),
            tie_word_embeddings: true,
        }
    }

    /// A small model of the same architecture: 2 linear + 2 full-attention layers, a 2-block
    /// vision tower. The embedded default of the demo and of CPU tests. Its token ids match
    /// the embedded byte tokenizer's special tokens ([`byte_tokenizer`]).
    pub fn tiny() -> Self {
        use byte_tokenizer as bt;
        Self {
            text_config: TextConfig {
                vocab_size: bt::VOCAB_SIZE,
                hidden_size: 128,
                intermediate_size: 256,
                num_hidden_layers: 4,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                head_dim: 32,
                rms_norm_eps: 1e-6,
                hidden_act: "silu".into(),
                attention_bias: false,
                linear_conv_kernel_dim: 4,
                linear_key_head_dim: 32,
                linear_value_head_dim: 32,
                linear_num_key_heads: 2,
                linear_num_value_heads: 4,
                layer_types: Some(vec![
                    LayerType::LinearAttention,
                    LayerType::FullAttention,
                    LayerType::LinearAttention,
                    LayerType::FullAttention,
                ]),
                full_attention_interval: 2,
                rope_parameters: Some(TextRopeParameters {
                    rope_theta: 10_000_000.0,
                    partial_rotary_factor: 0.25,
                    mrope_section: vec![2, 1, 1],
                    mrope_interleaved: true,
                    rope_type: "default".into(),
                }),
                tie_word_embeddings: Some(true),
                initializer_range: default_initializer_range(),
            },
            vision_config: VisionConfig {
                depth: 2,
                hidden_size: 64,
                hidden_act: "gelu_pytorch_tanh".into(),
                intermediate_size: 128,
                num_heads: 4,
                in_channels: 3,
                patch_size: 16,
                spatial_merge_size: 2,
                temporal_patch_size: 2,
                out_hidden_size: 128,
                num_position_embeddings: 256,
                initializer_range: default_initializer_range(),
                rope_parameters: None,
            },
            image_token_id: bt::IMAGE_PAD_ID,
            video_token_id: bt::VIDEO_PAD_ID,
            vision_start_token_id: bt::VISION_START_ID,
            vision_end_token_id: bt::VISION_END_ID,
            tie_word_embeddings: true,
        }
    }

    /// [`Self::tiny`] with a usable position signal for image tokens, for small policies
    /// that must localise from random initialisation. `tiny` rotates 8 of its 32 head
    /// dimensions at base 1e7, so neighbouring merged image cells differ by 0.018 rad in
    /// height and 3e-4 rad in width (0.8B: about 0.6 and 0.4); here every dimension rotates,
    /// at base 1e4, with the 16 frequencies shared out t/h/w as [6, 5, 5], which separates
    /// any two cells of an 8 x 8 grid about as well as 0.8B does. The vision tower's learned
    /// position embedding starts at 0.3, the scale of its patch features, not 0.02.
    pub fn tiny_2d() -> Self {
        let mut config = Self::tiny();
        config.text_config.rope_parameters = Some(TextRopeParameters {
            rope_theta: 10_000.0,
            partial_rotary_factor: 1.0,
            mrope_section: vec![6, 5, 5],
            mrope_interleaved: true,
            rope_type: "default".into(),
        });
        config.vision_config.initializer_range = 0.3;
        config
    }

    /// The names [`Self::preset`] knows.
    pub const PRESETS: [&'static str; 3] = ["qwen3.5-0.8b", "tiny", "tiny-2d"];

    /// A named preset: `qwen3.5-0.8b`, `tiny` or `tiny-2d`.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "qwen3.5-0.8b" | "0.8b" => Ok(Self::qwen3_5_0p8b()),
            "tiny" => Ok(Self::tiny()),
            "tiny-2d" => Ok(Self::tiny_2d()),
            other => Err(ConfigError::Invalid {
                file: None,
                key: "preset".into(),
                message: format!(
                    "unknown preset `{other}` (known: {})",
                    Self::PRESETS.join(", ")
                ),
            }),
        }
    }

    /// This configuration with the special-token ids of the embedded byte tokenizer, for a
    /// random-weight model of a real preset (e.g. 0.8B) that has no tokenizer file of its own.
    pub fn with_byte_tokenizer_ids(mut self) -> Self {
        use byte_tokenizer as bt;
        self.image_token_id = bt::IMAGE_PAD_ID;
        self.video_token_id = bt::VIDEO_PAD_ID;
        self.vision_start_token_id = bt::VISION_START_ID;
        self.vision_end_token_id = bt::VISION_END_ID;
        self
    }

    /// The mixer kind of every decoder layer.
    pub fn layer_types(&self) -> Vec<LayerType> {
        let text = &self.text_config;
        match &text.layer_types {
            Some(types) => types.clone(),
            None => (0..text.num_hidden_layers)
                .map(|i| {
                    if (i + 1) % text.full_attention_interval == 0 {
                        LayerType::FullAttention
                    } else {
                        LayerType::LinearAttention
                    }
                })
                .collect(),
        }
    }

    /// The text rotary parameters, with transformers' defaults when absent.
    pub fn text_rope(&self) -> TextRopeParameters {
        self.text_config.rope_parameters.clone().unwrap_or_default()
    }

    /// The number of rotated dimensions per full-attention head (64 of 256 for 0.8B).
    pub fn rotary_dim(&self) -> i64 {
        (self.text_config.head_dim as f64 * self.text_rope().partial_rotary_factor) as i64
    }

    /// The base of the vision tower's axial rotary frequencies.
    pub fn vision_rope_theta(&self) -> f64 {
        self.vision_config
            .rope_parameters
            .as_ref()
            .map_or_else(default_vision_rope_theta, |p| p.rope_theta)
    }

    /// Whether the output head shares the token embedding (no separate `lm_head.weight`).
    pub fn tied_embeddings(&self) -> bool {
        self.text_config
            .tie_word_embeddings
            .unwrap_or(self.tie_word_embeddings)
    }

    /// Checks the values that deserialization alone cannot: divisibility, section sums, and
    /// the activation names this implementation supports.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let text = &self.text_config;
        let vision = &self.vision_config;
        let positive = [
            ("text_config.vocab_size", text.vocab_size),
            ("text_config.hidden_size", text.hidden_size),
            ("text_config.intermediate_size", text.intermediate_size),
            ("text_config.num_hidden_layers", text.num_hidden_layers),
            ("text_config.num_attention_heads", text.num_attention_heads),
            ("text_config.num_key_value_heads", text.num_key_value_heads),
            ("text_config.head_dim", text.head_dim),
            (
                "text_config.linear_conv_kernel_dim",
                text.linear_conv_kernel_dim,
            ),
            ("text_config.linear_key_head_dim", text.linear_key_head_dim),
            (
                "text_config.linear_value_head_dim",
                text.linear_value_head_dim,
            ),
            (
                "text_config.linear_num_key_heads",
                text.linear_num_key_heads,
            ),
            (
                "text_config.linear_num_value_heads",
                text.linear_num_value_heads,
            ),
            (
                "text_config.full_attention_interval",
                text.full_attention_interval,
            ),
            ("vision_config.depth", vision.depth),
            ("vision_config.hidden_size", vision.hidden_size),
            ("vision_config.intermediate_size", vision.intermediate_size),
            ("vision_config.num_heads", vision.num_heads),
            ("vision_config.patch_size", vision.patch_size),
            (
                "vision_config.spatial_merge_size",
                vision.spatial_merge_size,
            ),
            (
                "vision_config.temporal_patch_size",
                vision.temporal_patch_size,
            ),
            ("vision_config.out_hidden_size", vision.out_hidden_size),
            (
                "vision_config.num_position_embeddings",
                vision.num_position_embeddings,
            ),
        ];
        for (key, value) in positive {
            if value <= 0 {
                return Err(invalid(key, format!("must be positive, got {value}")));
            }
        }
        if !(text.initializer_range.is_finite() && text.initializer_range > 0.0) {
            return Err(invalid(
                "text_config.initializer_range",
                format!("must be a positive number, got {}", text.initializer_range),
            ));
        }
        if text.num_attention_heads % text.num_key_value_heads != 0 {
            return Err(invalid(
                "text_config.num_key_value_heads",
                format!(
                    "{} query heads are not a multiple of {} key/value heads",
                    text.num_attention_heads, text.num_key_value_heads
                ),
            ));
        }
        if text.linear_num_value_heads % text.linear_num_key_heads != 0 {
            return Err(invalid(
                "text_config.linear_num_key_heads",
                format!(
                    "{} value heads are not a multiple of {} key heads",
                    text.linear_num_value_heads, text.linear_num_key_heads
                ),
            ));
        }
        if let Some(types) = &text.layer_types
            && types.len() as i64 != text.num_hidden_layers
        {
            return Err(invalid(
                "text_config.layer_types",
                format!(
                    "has {} entries for {} layers",
                    types.len(),
                    text.num_hidden_layers
                ),
            ));
        }
        if text.hidden_act != "silu" {
            return Err(invalid(
                "text_config.hidden_act",
                format!("only `silu` is supported, got `{}`", text.hidden_act),
            ));
        }
        if !matches!(vision.hidden_act.as_str(), "gelu_pytorch_tanh" | "gelu") {
            return Err(invalid(
                "vision_config.hidden_act",
                format!(
                    "only gelu/gelu_pytorch_tanh are supported, got `{}`",
                    vision.hidden_act
                ),
            ));
        }
        self.validate_rope()?;
        if vision.hidden_size % vision.num_heads != 0 {
            return Err(invalid(
                "vision_config.num_heads",
                format!(
                    "hidden size {} is not divisible by {}",
                    vision.hidden_size, vision.num_heads
                ),
            ));
        }
        let side = (vision.num_position_embeddings as f64).sqrt() as i64;
        if side * side != vision.num_position_embeddings {
            return Err(invalid(
                "vision_config.num_position_embeddings",
                format!("{} is not a square grid", vision.num_position_embeddings),
            ));
        }
        Ok(())
    }

    fn validate_rope(&self) -> Result<(), ConfigError> {
        let rope = self.text_rope();
        if rope.rope_type != "default" {
            return Err(invalid(
                "text_config.rope_parameters.rope_type",
                format!("only `default` is supported, got `{}`", rope.rope_type),
            ));
        }
        if !rope.mrope_interleaved {
            return Err(invalid(
                "text_config.rope_parameters.mrope_interleaved",
                "only interleaved M-RoPE (Qwen3.5) is supported".into(),
            ));
        }
        let rotary_dim = self.rotary_dim();
        if rotary_dim <= 0 || rotary_dim % 2 != 0 || rotary_dim > self.text_config.head_dim {
            return Err(invalid(
                "text_config.rope_parameters.partial_rotary_factor",
                format!(
                    "gives {rotary_dim} rotary dimensions, which must be even and in (0, head_dim]"
                ),
            ));
        }
        let sections = &rope.mrope_section;
        if sections.len() != 3 || sections.iter().sum::<i64>() != rotary_dim / 2 {
            return Err(invalid(
                "text_config.rope_parameters.mrope_section",
                format!(
                    "{sections:?} must have 3 entries summing to {} (half the rotary dimensions)",
                    rotary_dim / 2
                ),
            ));
        }
        Ok(())
    }
}

fn invalid(key: &str, message: String) -> ConfigError {
    ConfigError::invalid(key, message)
}

fn default_text_rope_theta() -> f64 {
    10_000_000.0
}
fn default_vision_rope_theta() -> f64 {
    10_000.0
}
fn default_partial_rotary_factor() -> f64 {
    0.25
}
fn default_mrope_section() -> Vec<i64> {
    vec![11, 11, 10]
}
fn default_true() -> bool {
    true
}
fn default_rope_type() -> String {
    "default".into()
}
fn default_initializer_range() -> f64 {
    0.02
}

fn default_head_dim() -> i64 {
    256
}
fn default_rms_norm_eps() -> f64 {
    1e-6
}
fn default_hidden_act() -> String {
    "silu".into()
}
fn default_conv_kernel() -> i64 {
    4
}
fn default_linear_head_dim() -> i64 {
    128
}
fn default_linear_key_heads() -> i64 {
    16
}
fn default_linear_value_heads() -> i64 {
    32
}
fn default_full_attention_interval() -> i64 {
    4
}
fn default_vision_act() -> String {
    "gelu_pytorch_tanh".into()
}
fn default_in_channels() -> i64 {
    3
}
fn default_patch_size() -> i64 {
    16
}
fn default_merge() -> i64 {
    2
}
fn default_num_position_embeddings() -> i64 {
    2304
}
fn default_image_token_id() -> i64 {
    248_056
}
fn default_video_token_id() -> i64 {
    248_057
}
fn default_vision_start_token_id() -> i64 {
    248_053
}
fn default_vision_end_token_id() -> i64 {
    248_054
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_0p8b_has_the_3_to_1_layout() {
        Qwen3_5Config::tiny().validate().unwrap();
        let config = Qwen3_5Config::qwen3_5_0p8b();
        config.validate().unwrap();
        let types = config.layer_types();
        assert_eq!(types.len(), 24);
        let full: Vec<usize> = (0..24)
            .filter(|&i| types[i] == LayerType::FullAttention)
            .collect();
        assert_eq!(full, vec![3, 7, 11, 15, 19, 23]);
        assert_eq!(config.rotary_dim(), 64);
    }

    #[test]
    fn round_trips_through_json() {
        let config = Qwen3_5Config::qwen3_5_0p8b();
        let text = serde_json::to_string(&config).unwrap();
        assert_eq!(Qwen3_5Config::from_json_str(&text).unwrap(), config);
    }

    #[test]
    fn a_wrong_type_names_the_key() {
        let mut value = serde_json::to_value(Qwen3_5Config::tiny()).unwrap();
        value["text_config"]["num_key_value_heads"] = serde_json::json!("two");
        let err = Qwen3_5Config::from_json_str(&value.to_string()).unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains("text_config.num_key_value_heads"),
            "{message}"
        );
    }

    #[test]
    fn an_inconsistent_value_names_the_key() {
        let mut value = serde_json::to_value(Qwen3_5Config::tiny()).unwrap();
        value["text_config"]["rope_parameters"]["mrope_section"] = serde_json::json!([3, 3, 3]);
        let err = Qwen3_5Config::from_json_str(&value.to_string()).unwrap_err();
        assert!(err.to_string().contains("mrope_section"), "{err}");

        let mut value = serde_json::to_value(Qwen3_5Config::tiny()).unwrap();
        value["text_config"]["num_key_value_heads"] = serde_json::json!(3);
        let err = Qwen3_5Config::from_json_str(&value.to_string()).unwrap_err();
        assert!(
            err.to_string().contains("text_config.num_key_value_heads"),
            "{err}"
        );
    }

    #[test]
    fn a_missing_key_is_named() {
        let mut value = serde_json::to_value(Qwen3_5Config::tiny()).unwrap();
        value["vision_config"]
            .as_object_mut()
            .unwrap()
            .remove("depth");
        let err = Qwen3_5Config::from_json_str(&value.to_string()).unwrap_err();
        assert!(err.to_string().contains("depth"), "{err}");
    }

    #[test]
    fn unknown_keys_are_tolerated_and_layer_types_default_from_the_interval() {
        let mut value = serde_json::to_value(Qwen3_5Config::qwen3_5_0p8b()).unwrap();
        value["architectures"] = serde_json::json!(["Qwen3_5ForConditionalGeneration"]);
        value["text_config"]["mtp_num_hidden_layers"] = serde_json::json!(1);
        let config = Qwen3_5Config::from_json_str(&value.to_string()).unwrap();
        assert_eq!(config.layer_types()[3], LayerType::FullAttention);
    }
}
