//! The SG-WAM model configuration, defined in `sgwam-config`.

pub use sgwam_config::model::*;
