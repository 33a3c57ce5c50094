//! The learning-rate schedule (warmup, then cosine decay to a floor), defined in
//! `sgwam-config` with the rest of the training config.

pub use sgwam_config::schedule::LrSchedule;
