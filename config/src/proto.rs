//! A job of the job API (`sgwam.v1.JobSpec`, feature `proto`) in this crate's terms, for the
//! coordinator that resolves every job at submit and the CLI's `submit --dry-run`, which
//! prints what the coordinator would resolve.

use serde_json::Value;
use sgwam_proto::v1::{JobSpec, TrainingConfig};

use crate::job::{JobConfig, JobConfigError};
use crate::train::TrainConfig;

impl From<&JobSpec> for JobConfig {
    fn from(spec: &JobSpec) -> Self {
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
}

/// The set fields of `training`, by proto field name (serde writes the proto's names).
fn set_fields(training: &TrainingConfig) -> Vec<(String, Value)> {
    let Value::Object(fields) = serde_json::to_value(training).expect("a plain message") else {
        unreachable!("a message serializes to an object")
    };
    fields
        .into_iter()
        .filter(|(_, value)| !value.is_null())
        .collect()
}

/// The checked trainer config of a job.
pub fn resolve_job(spec: &JobSpec) -> Result<TrainConfig, JobConfigError> {
    JobConfig::from(spec).resolve()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::{TRAINING_FIELDS, training_field_path};

    /// Every field of the proto's `TrainingConfig` has a config path and every mapped name is
    /// a proto field: the mapping cannot drift from the API.
    #[test]
    fn every_training_config_field_is_mapped() {
        let Value::Object(fields) = serde_json::to_value(TrainingConfig::default()).unwrap() else {
            panic!("not an object")
        };
        for name in fields.keys() {
            assert!(training_field_path(name).is_some(), "{name} has no path");
        }
        for (name, _) in TRAINING_FIELDS {
            assert!(
                fields.contains_key(*name),
                "{name} is no TrainingConfig field"
            );
        }
    }

    #[test]
    fn a_spec_resolves_with_its_fields_urls_and_overrides() {
        let spec = JobSpec {
            checkpoint_every: Some(0),
            dataset_url: "/data/store".into(),
            training: Some(TrainingConfig {
                geometry_enabled: Some(false),
                total_steps: Some(40),
                ..Default::default()
            }),
            overrides: [("optim.adamw.beta2".to_string(), "0.99".to_string())].into(),
            ..Default::default()
        };
        let config = resolve_job(&spec).unwrap();
        assert_eq!(config.train.checkpoint_every, 0);
        assert_eq!(config.train.total_steps, 40);
        assert_eq!(config.optim.adamw.beta2, 0.99);
        assert!(matches!(
            config.data,
            crate::train::DataConfig::Store { .. }
        ));
    }
}
