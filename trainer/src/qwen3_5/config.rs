//! Qwen3.5 configuration (a Hugging Face `config.json`) and its presets, defined in
//! `sgwam-config`.

pub use sgwam_config::qwen3_5::*;
