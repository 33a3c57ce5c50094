//! Optimization: AdamW with parameter groups, gradient clipping, the learning-rate schedule.
//!
//! We implement AdamW ourselves instead of using `tch::nn::Optimizer` because libtorch's
//! optimizer hides its moment tensors behind the C API: a checkpoint could not hold them, and
//! a resumed run would restart Adam from zero moments. Ours exposes every state tensor by
//! name ([`AdamW::state_tensors`], [`AdamW::load_state`]) and follows torch's
//! `torch.optim.AdamW` operation by operation, so it is interchangeable with a Python run.
//!
//! One training step, in the order torch recipes (and starVLA) use:
//!
//! ```ignore
//! optimizer.zero_grad();
//! loss.backward();
//! let norm = clip_grad_norm(optimizer.params(), max_grad_norm)?;
//! if norm.is_finite() {
//!     optimizer.set_lr_factor(schedule.lr_factor(optimizer.step_count()))?;
//!     optimizer.step()?;
//! }
//! ```
//!
//! - [`schedule`]: cosine decay to a floor after a linear warmup, as transformers'
//!   `cosine_with_min_lr`.
//! - [`adamw`]: AdamW with named parameter groups and exportable state.
//! - [`clip`]: global-norm gradient clipping, as `torch.nn.utils.clip_grad_norm_`.

pub mod adamw;
pub mod clip;
pub mod schedule;

#[cfg(test)]
mod torch_parity;

pub use adamw::{AdamW, AdamWConfig, GatedUpdates, ParamGroup};
pub use clip::{DeviceGradNorm, GradNorm, clip_grad_norm, clip_grad_norm_on_device};
pub use schedule::LrSchedule;

/// An error configuring the optimizer or restoring its state. Each names the setting, group or
/// tensor at fault, so a bad config or a checkpoint from another model is easy to spot.
#[derive(Debug, thiserror::Error)]
pub enum OptimError {
    #[error("invalid optimizer setting `{key}`: {message}")]
    Config { key: String, message: String },
    #[error("parameter `{name}` has kind {kind}; only floating-point parameters can be optimized")]
    ParamKind { name: String, kind: String },
    #[error("two parameter groups are named `{name}`")]
    DuplicateGroup { name: String },
    #[error("parameter `{name}` is in both group `{first}` and group `{second}`")]
    DuplicateParam {
        name: String,
        first: String,
        second: String,
    },
    #[error("no parameter group is named `{name}` (the groups are: {known})")]
    UnknownGroup { name: String, known: String },
    #[error("optimizer state is missing `{name}`{}", if *more > 0 { format!(" (and {more} more)") } else { String::new() })]
    MissingState { name: String, more: usize },
    #[error("optimizer state has `{name}`, which belongs to no parameter of this optimizer")]
    UnexpectedState { name: String },
    #[error("optimizer state `{name}` has shape {found:?}, the optimizer expects {expected:?}")]
    StateShape {
        name: String,
        expected: Vec<i64>,
        found: Vec<i64>,
    },
    #[error("optimizer state `{name}`: {message}")]
    StateValue { name: String, message: String },
    #[error(transparent)]
    InvalidConfig(#[from] sgwam_config::ConfigError),
    #[error(transparent)]
    Aten(#[from] crate::aten_ext::AtenError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}
