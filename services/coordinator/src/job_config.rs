//! A job's complete trainer config, resolved from its spec by `sgwam-config` (the model the
//! trainer itself uses), and the job's output location.
//!
//! The coordinator resolves every job at submit, so a bad field or override is refused with
//! its path before the job is queued, and again when it schedules a run: the workers receive
//! the resolved config and parse nothing else.

use sgwam_config::{JobConfigError, TrainConfig};
use sgwam_proto::v1::JobSpec;

use crate::ids::JobId;

/// The job's checked trainer config.
pub fn resolve(spec: &JobSpec) -> Result<TrainConfig, JobConfigError> {
    sgwam_config::proto::resolve_job(spec)
}

/// Where the job's checkpoints go: its `output_url`, else `<output_root>/job-<id>`.
pub fn output_url(spec: &JobSpec, output_root: &str, job_id: JobId) -> String {
    if !spec.output_url.is_empty() {
        return spec.output_url.clone();
    }
    format!("{}/job-{job_id}", output_root.trim_end_matches('/'))
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use sgwam_proto::v1::TrainingConfig;

    use super::*;

    #[test]
    fn set_fields_and_overrides_resolve_into_the_trainer_config() {
        let spec = JobSpec {
            checkpoint_every: Some(50),
            training: Some(TrainingConfig {
                n_dynamics_tokens: Some(4),
                geometry_enabled: Some(false),
                total_steps: Some(40),
                ..Default::default()
            }),
            overrides: HashMap::from([
                ("optim.adamw.beta2".to_string(), "0.99".to_string()),
                ("lambda_pred".to_string(), "0".to_string()),
            ]),
            ..Default::default()
        };
        let config = resolve(&spec).unwrap();
        assert_eq!(config.model.n_dynamics_tokens, 4);
        assert!(!config.model.geometry.enabled);
        assert_eq!(config.model.world_model.lambda, 0.0);
        assert_eq!(config.optim.adamw.beta2, 0.99);
        assert_eq!(
            (config.train.total_steps, config.train.checkpoint_every),
            (40, 50)
        );
        // What an assignment carries parses back to the same config.
        let sent = serde_json::to_string(&config).unwrap();
        assert_eq!(TrainConfig::from_json_str(&sent).unwrap(), config);
    }

    #[test]
    fn output_url_defaults_under_the_root() {
        let spec = JobSpec::default();
        assert_eq!(output_url(&spec, "runs/", JobId(3)), "runs/job-3");
        let explicit = JobSpec {
            output_url: "s3://b/x".into(),
            ..Default::default()
        };
        assert_eq!(output_url(&explicit, "runs", JobId(3)), "s3://b/x");
    }
}
