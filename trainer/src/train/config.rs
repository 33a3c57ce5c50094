//! The training configuration, defined in `sgwam-config` (libtorch-free, shared with the
//! coordinator, which resolves and checks every job's config at submit).

pub use sgwam_config::train::*;
