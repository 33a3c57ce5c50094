//! Which policy the trainer builds, and the baselines' settings, defined in `sgwam-config`.

pub use sgwam_config::baseline::*;
