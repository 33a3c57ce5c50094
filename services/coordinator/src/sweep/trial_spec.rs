//! A trial's job: the sweep's base `JobSpec` with the trial's values applied.
//!
//! A value whose path is a `TrainingConfig` field name goes into `training`, so the job is
//! validated exactly as a submitted job would be (`n_dynamics_tokens: 0` is refused at submit,
//! not by a worker an hour later); any other path goes into `overrides` as JSON text, which
//! the config resolution (`sgwam-config`) parses back to the same value.

use serde_json::{Map, Value};
use sgwam_proto::v1::{JobSpec, TrainingConfig};

use super::search_space::{TrialValues, value_text};

/// The job name of a trial. Unique within the sweep, so a trial's job is found again by name
/// after a coordinator restart between submitting it and linking it.
pub fn trial_job_name(sweep_name: &str, trial_index: u32) -> String {
    format!("{sweep_name} #{trial_index}")
}

/// The job spec of trial `trial_index`. Errors name the path and value that do not fit the
/// `TrainingConfig` field they go to.
pub fn trial_job_spec(
    base: &JobSpec,
    sweep_name: &str,
    trial_index: u32,
    values: &TrialValues,
) -> Result<JobSpec, String> {
    let mut spec = base.clone();
    spec.name = trial_job_name(sweep_name, trial_index);
    let mut training = training_object(base.training.as_ref());
    let mut training_changed = false;
    for (path, value) in values {
        if training.contains_key(path) {
            training.insert(path.clone(), value.clone());
            training_changed = true;
            // An override of the same name would win over the field: the trial's value must.
            spec.overrides.remove(path);
        } else {
            spec.overrides.insert(path.clone(), value_text(value));
        }
    }
    if training_changed {
        let parsed: TrainingConfig =
            serde_json::from_value(Value::Object(training)).map_err(|error| {
                let fields: Vec<String> = values
                    .iter()
                    .map(|(path, value)| format!("{path}={}", value_text(value)))
                    .collect();
                format!(
                    "{} do not fit the training config: {error}",
                    fields.join(", ")
                )
            })?;
        spec.training = Some(parsed);
    }
    Ok(spec)
}

/// `training` as a JSON object with every field name present (unset fields are null).
fn training_object(training: Option<&TrainingConfig>) -> Map<String, Value> {
    let training = training.cloned().unwrap_or_default();
    match serde_json::to_value(training).expect("a plain message serializes") {
        Value::Object(fields) => fields,
        _ => unreachable!("a message serializes to an object"),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use serde_json::json;

    use super::*;
    use sgwam_config::train::DataConfig;

    use crate::job_config::resolve;

    fn values(pairs: &[(&str, Value)]) -> TrialValues {
        pairs
            .iter()
            .map(|(path, value)| (path.to_string(), value.clone()))
            .collect()
    }

    fn base() -> JobSpec {
        JobSpec {
            name: "base".into(),
            world_size: Some(2),
            training: Some(TrainingConfig {
                total_steps: Some(100),
                n_dynamics_tokens: Some(8),
                ..Default::default()
            }),
            overrides: HashMap::from([
                ("lambda_pred".to_string(), "0.5".to_string()),
                ("optim.adamw.beta2".to_string(), "0.99".to_string()),
            ]),
            ..Default::default()
        }
    }

    #[test]
    fn training_fields_go_to_training_and_other_paths_to_overrides() {
        let trial = values(&[
            ("n_dynamics_tokens", json!(16)),
            ("lambda_pred", json!(0)),
            ("model.world_model.null_actions", json!(true)),
            ("data.kind", json!("synthetic")),
        ]);
        let spec = trial_job_spec(&base(), "tokens", 3, &trial).unwrap();
        assert_eq!(spec.name, "tokens #3");
        assert_eq!(spec.world_size, Some(2));
        let training = spec.training.clone().unwrap();
        assert_eq!(training.n_dynamics_tokens, Some(16));
        assert_eq!(training.lambda_pred, Some(0.0));
        assert_eq!(training.total_steps, Some(100), "base fields stay");
        assert!(
            !spec.overrides.contains_key("lambda_pred"),
            "the base's override of a swept field is dropped, else it would win"
        );
        let resolved = resolve(&spec).unwrap();
        assert_eq!(resolved.model.n_dynamics_tokens, 16);
        assert_eq!(resolved.model.world_model.lambda, 0.0);
        assert!(resolved.model.world_model.null_actions);
        assert!(
            matches!(resolved.data, DataConfig::Synthetic { .. }),
            "strings stay strings"
        );
        assert_eq!(resolved.optim.adamw.beta2, 0.99);
        assert_eq!(resolved.train.total_steps, 100);
    }

    #[test]
    fn a_value_of_the_wrong_type_is_named() {
        let trial = values(&[("n_dynamics_tokens", json!("many"))]);
        let error = trial_job_spec(&base(), "x", 0, &trial).unwrap_err();
        assert!(
            error.starts_with("n_dynamics_tokens=\"many\" do not fit"),
            "{error}"
        );
        let trial = values(&[("geometry_enabled", json!(1))]);
        let error = trial_job_spec(&base(), "x", 0, &trial).unwrap_err();
        assert!(error.contains("expected a boolean"), "{error}");
    }
}
