//! A job's complete trainer config, resolved from its spec by `sgwam-config` (the model the
//! trainer itself uses), and the job's output location.
//!
//! The coordinator resolves every job at submit, so a bad field or override is refused with
//! its path before the job is queued, and again when it schedules a run: the workers receive
//! the resolved config and parse nothing else.

use serde_json::Value;
use sgwam_config::{JobConfig, JobConfigError, TrainConfig};
use sgwam_proto::v1::{JobSpec, TrainingConfig};

use crate::ids::JobId;

/// What `spec` sets of its training config, in `sgwam-config`'s terms.
pub fn job_config(spec: &JobSpec) -> JobConfig {
    JobConfig {
        training: spec.training.as_ref().map(set_fields).unwrap_or_default(),
        dataset_url: spec.dataset_url.clone(),
        teacher_cache_url: spec.teacher_cache_url.clone(),
        checkpoint_every: spec.checkpoint_every,
        overrides: spec
            .overrides
            .iter()
            .map(|(path, value)| (path.clone(), value.clone()))
            .collect(),
    }
}

/// The set fields of `training`, by proto field name.
fn set_fields(training: &TrainingConfig) -> Vec<(String, Value)> {
    let Value::Object(fields) = serde_json::to_value(training).expect("a plain message") else {
        unreachable!("a message serializes to an object")
    };
    fields
        .into_iter()
        .filter(|(_, value)| !value.is_null())
        .collect()
}

/// The job's checked trainer config.
pub fn resolve(spec: &JobSpec) -> Result<TrainConfig, JobConfigError> {
    job_config(spec).resolve()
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

    use sgwam_config::job::training_field_path;

    use super::*;

    /// Every field of the proto's `TrainingConfig` has a config path and every mapped name
    /// is a proto field: the mapping cannot drift from the API.
    #[test]
    fn every_training_config_field_is_mapped() {
        let Value::Object(fields) = serde_json::to_value(TrainingConfig::default()).unwrap() else {
            panic!("not an object")
        };
        for name in fields.keys() {
            assert!(training_field_path(name).is_some(), "{name} has no path");
        }
        for (name, _) in sgwam_config::job::TRAINING_FIELDS {
            assert!(
                fields.contains_key(*name),
                "{name} is no TrainingConfig field"
            );
        }
    }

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
