//! Qwen3.5 in tch: the hybrid Gated DeltaNet / gated-attention text decoder, the vision tower,
//! and the multimodal glue, with Hugging Face parameter names so real checkpoints load as is.

pub mod attention;
pub mod checkpointing;
pub mod config;
pub mod decoder;
pub mod delta_rule;
pub mod delta_rule_bench;
pub mod gated_delta_net;
pub mod gated_delta_net_bench;
pub mod layout;
pub mod mlp;
pub mod model;
pub mod norm;
pub mod rope_index;
pub mod rotary;
pub mod upload;
pub mod vision;

pub use config::{LayerType, Qwen3_5Config};
pub use model::{EmbeddedSequence, MultimodalBatch, Qwen3_5Model, is_ignored_checkpoint_tensor};
pub use vision::GridThw;
