//! The VGGT aggregator's configuration, read from a teacher directory's `config.json`.
//!
//! Field names and defaults are the official `Aggregator`'s constructor arguments
//! (facebookresearch/vggt, `vggt/models/aggregator.py`), so the defaults are the released
//! VGGT-1B: `VGGT` passes only `img_size`, `patch_size` and `embed_dim`, which is all that
//! checkpoint's hub config can hold. The official code picks the DINOv2 patch embedding by
//! name (`dinov2_vitl14_reg`); here its depth, heads and MLP ratio are fields of
//! [`PatchEmbedConfig`] (the width is always `embed_dim`) so that small presets of the same
//! architecture exist. Unknown keys are tolerated (hub configs carry keys we do not use,
//! e.g. `enable_track`); a wrong type or an inconsistent value names the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// The two attention kinds of the alternating-attention trunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttentionKind {
    /// Attention within each frame: tokens `[B·S, P, C]`.
    Frame,
    /// Attention across all frames of a sequence: tokens `[B, S·P, C]`.
    Global,
}

/// The DINOv2 ViT with registers that embeds patches (`aggregator.patch_embed.*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PatchEmbedConfig {
    /// Transformer blocks (ViT-L/14: 24).
    pub depth: i64,
    pub num_heads: i64,
    pub mlp_ratio: f64,
    /// LayerScale init of the DINOv2 blocks (the aggregator builds them with 1.0).
    pub init_values: f64,
}

impl Default for PatchEmbedConfig {
    fn default() -> Self {
        Self {
            depth: 24,
            num_heads: 16,
            mlp_ratio: 4.0,
            init_values: 1.0,
        }
    }
}

/// The aggregator (`aggregator.*` of a VGGT checkpoint); defaults are VGGT-1B.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VggtConfig {
    /// Side of the square input the position embedding is learned for (518 = 37 × 14).
    pub img_size: i64,
    pub patch_size: i64,
    /// Token width C; the aggregator's outputs are `2C` wide (frame ++ global).
    pub embed_dim: i64,
    /// Frame blocks = global blocks.
    pub depth: i64,
    pub num_heads: i64,
    pub mlp_ratio: f64,
    /// Register tokens of both DINOv2 and the aggregator.
    pub num_register_tokens: i64,
    /// LayerNorm of queries and keys over each head.
    pub qk_norm: bool,
    /// Base frequency of the 2-D rotary embedding; `<= 0` disables it.
    pub rope_freq: f64,
    /// LayerScale init of the aggregator's blocks.
    pub init_values: f64,
    pub aa_order: Vec<AttentionKind>,
    /// Blocks of one kind run before switching to the next kind.
    pub aa_block_size: i64,
    pub patch_embed: PatchEmbedConfig,
    /// Free text, for humans (e.g. "random weights, not VGGT-1B").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl Default for VggtConfig {
    fn default() -> Self {
        Self::vggt_1b()
    }
}

impl VggtConfig {
    /// The released VGGT-1B aggregator (909,112,320 parameters).
    pub fn vggt_1b() -> Self {
        Self {
            img_size: 518,
            patch_size: 14,
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_ratio: 4.0,
            num_register_tokens: 4,
            qk_norm: true,
            rope_freq: 100.0,
            init_values: 0.01,
            aa_order: vec![AttentionKind::Frame, AttentionKind::Global],
            aa_block_size: 1,
            patch_embed: PatchEmbedConfig::default(),
            description: None,
        }
    }

    /// A CPU-sized model of the same architecture at the same 518 × 518 input (37 × 37 grid):
    /// width 64, 4 aggregator and 4 DINOv2 blocks.
    pub fn small() -> Self {
        Self {
            embed_dim: 64,
            depth: 4,
            num_heads: 4,
            patch_embed: PatchEmbedConfig {
                depth: 4,
                num_heads: 4,
                ..Default::default()
            },
            ..Self::vggt_1b()
        }
    }

    /// The smallest model of the architecture (the parity fixture's size and the demo's
    /// teacher): width 32, 2 heads of 16, 2 aggregator and 2 DINOv2 blocks.
    pub fn tiny() -> Self {
        Self {
            embed_dim: 32,
            depth: 2,
            num_heads: 2,
            patch_embed: PatchEmbedConfig {
                depth: 2,
                num_heads: 2,
                ..Default::default()
            },
            ..Self::vggt_1b()
        }
    }

    /// [`VggtConfig::tiny`] at a 224 × 224 input (a 16 × 16 grid, pooled 2 × 2 to 8 × 8):
    /// about 6x cheaper than at 518, for the embedded demo's teacher on two CPU cores.
    pub fn tiny_224() -> Self {
        Self {
            img_size: 224,
            ..Self::tiny()
        }
    }

    /// A preset by name: `vggt-1b`, `small`, `tiny`, `tiny-224`.
    pub fn preset(name: &str) -> Result<Self, ModelError> {
        match name {
            "vggt-1b" | "1b" => Ok(Self::vggt_1b()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            "tiny-224" => Ok(Self::tiny_224()),
            other => Err(ModelError::invalid_config(
                "preset",
                format!("unknown VGGT preset `{other}` (known: vggt-1b, small, tiny, tiny-224)"),
            )),
        }
    }

    /// The configuration of a teacher directory: its `config.json` if there is one, else
    /// VGGT-1B (the released checkpoint's hub config holds only the 1B sizes).
    pub fn from_dir(dir: &Path) -> Result<Self, ModelError> {
        let path = dir.join("config.json");
        if !path.exists() {
            return Ok(Self::vggt_1b());
        }
        let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
            path: path.clone(),
            source,
        })?;
        Self::from_json_str(&text).map_err(|err| err.in_file(&path))
    }

    /// Parses and validates a `config.json` document.
    pub fn from_json_str(text: &str) -> Result<Self, ModelError> {
        let deserializer = &mut serde_json::Deserializer::from_str(text);
        let config: Self = sgwam_config::ConfigError::deserialize_keyed(deserializer, "<root>")?;
        config.validate()?;
        Ok(config)
    }

    /// Patches per side of the input.
    pub fn grid(&self) -> i64 {
        self.img_size / self.patch_size
    }

    /// Tokens before the patches in every frame: the camera token and the registers.
    pub fn patch_start_idx(&self) -> i64 {
        1 + self.num_register_tokens
    }

    /// Width of the aggregator's outputs (frame ++ global).
    pub fn output_dim(&self) -> i64 {
        2 * self.embed_dim
    }

    /// Hidden width of an MLP, as the official `int(dim * mlp_ratio)`.
    pub fn mlp_hidden(dim: i64, ratio: f64) -> i64 {
        (dim as f64 * ratio) as i64
    }

    /// Checks values that types cannot; errors name the key.
    pub fn validate(&self) -> Result<(), ModelError> {
        fn invalid(key: &str, message: impl Into<String>) -> ModelError {
            ModelError::invalid_config(key, message)
        }
        let positive = [
            ("img_size", self.img_size),
            ("patch_size", self.patch_size),
            ("embed_dim", self.embed_dim),
            ("depth", self.depth),
            ("num_heads", self.num_heads),
            ("aa_block_size", self.aa_block_size),
            ("patch_embed.depth", self.patch_embed.depth),
            ("patch_embed.num_heads", self.patch_embed.num_heads),
        ];
        for (key, value) in positive {
            if value < 1 {
                return Err(invalid(key, format!("must be at least 1, got {value}")));
            }
        }
        if self.num_register_tokens < 0 {
            return Err(invalid("num_register_tokens", "must not be negative"));
        }
        if self.img_size % self.patch_size != 0 {
            return Err(invalid(
                "img_size",
                format!(
                    "{} is not a multiple of patch_size {}",
                    self.img_size, self.patch_size
                ),
            ));
        }
        for (key, heads) in [
            ("num_heads", self.num_heads),
            ("patch_embed.num_heads", self.patch_embed.num_heads),
        ] {
            if self.embed_dim % heads != 0 {
                return Err(invalid(
                    key,
                    format!("embed_dim {} is not divisible by {heads}", self.embed_dim),
                ));
            }
        }
        // The 2-D RoPE splits each head in halves (y, x) and rotates pairs within each half.
        if self.rope_freq > 0.0 && (self.embed_dim / self.num_heads) % 4 != 0 {
            return Err(invalid(
                "num_heads",
                format!(
                    "head dim {} must be a multiple of 4 for the 2-D rotary embedding",
                    self.embed_dim / self.num_heads
                ),
            ));
        }
        if self.depth % self.aa_block_size != 0 {
            return Err(invalid(
                "aa_block_size",
                format!(
                    "depth {} is not divisible by {}",
                    self.depth, self.aa_block_size
                ),
            ));
        }
        for kind in [AttentionKind::Frame, AttentionKind::Global] {
            if self.aa_order.iter().filter(|&&k| k == kind).count() != 1 {
                return Err(invalid(
                    "aa_order",
                    "must name `frame` and `global` once each",
                ));
            }
        }
        for (key, ratio) in [
            ("mlp_ratio", self.mlp_ratio),
            ("patch_embed.mlp_ratio", self.patch_embed.mlp_ratio),
        ] {
            if ratio.is_nan() || ratio <= 0.0 {
                return Err(invalid(key, format!("must be positive, got {ratio}")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_the_1b_grid_is_37() {
        for name in ["vggt-1b", "small", "tiny", "tiny-224"] {
            VggtConfig::preset(name).unwrap().validate().unwrap();
        }
        let config = VggtConfig::vggt_1b();
        assert_eq!(config.grid(), 37);
        assert_eq!(config.patch_start_idx(), 5);
        assert_eq!(config.output_dim(), 2048);
        assert!(VggtConfig::preset("huge").is_err());
    }

    #[test]
    fn a_hub_config_of_sizes_only_is_the_1b_and_extra_keys_are_tolerated() {
        let config = VggtConfig::from_json_str(
            r#"{"img_size": 518, "patch_size": 14, "embed_dim": 1024, "enable_track": true}"#,
        )
        .unwrap();
        assert_eq!(config, VggtConfig::vggt_1b());
    }

    #[test]
    fn bad_values_name_the_key() {
        let err = VggtConfig::from_json_str(r#"{"img_size": 500}"#).unwrap_err();
        assert!(err.to_string().contains("img_size"), "{err}");
        let err = VggtConfig::from_json_str(r#"{"aa_order": ["frame"]}"#).unwrap_err();
        assert!(err.to_string().contains("aa_order"), "{err}");
        let err = VggtConfig::from_json_str(r#"{"patch_embed": {"depth": "deep"}}"#).unwrap_err();
        assert!(err.to_string().contains("patch_embed.depth"), "{err}");
        let err = VggtConfig::from_json_str(r#"{"embed_dim": 40, "num_heads": 4}"#).unwrap_err();
        assert!(err.to_string().contains("num_heads"), "{err}");
    }
}
