//! Sweep files: YAML (or JSON) whose keys are the proto field names of `SweepSpec`, with a
//! `base` job in the job-file format.
//!
//! On the wire a parameter's `values` are JSON texts (`"8"`, `"true"`); in a file people write
//! `values: [1, 4, 8, 16]`. So numbers, booleans and lists in `values` are turned into their
//! JSON text before the spec is read, and strings are passed as they are (the coordinator
//! reads a string that is not JSON as a string, as it does for job overrides).

use std::path::Path;

use anyhow::{Context, bail};
use serde_yaml::Value;
use sgwam_proto::v1::SweepSpec;

/// Reads a sweep file; a wrong key or type is an error naming its path in the file.
pub fn read_sweep_file(path: &Path) -> anyhow::Result<SweepSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_sweep_spec(&text).with_context(|| format!("invalid sweep file {}", path.display()))
}

/// Parses sweep-file text.
pub fn parse_sweep_spec(text: &str) -> anyhow::Result<SweepSpec> {
    sweep_spec_from_value(serde_yaml::from_str(text)?)
}

/// A sweep file's document, already parsed as YAML, as a spec (what [`parse_sweep_spec`] does
/// after parsing; a document that is part of a larger file goes through here).
pub fn sweep_spec_from_value(mut document: Value) -> anyhow::Result<SweepSpec> {
    if let Some(parameters) = document
        .get_mut("parameters")
        .and_then(Value::as_sequence_mut)
    {
        for (index, parameter) in parameters.iter_mut().enumerate() {
            let Some(values) = parameter.get_mut("values").and_then(Value::as_sequence_mut) else {
                continue;
            };
            for (position, value) in values.iter_mut().enumerate() {
                *value = Value::String(
                    value_text(value)
                        .with_context(|| format!("parameters[{index}].values[{position}]"))?,
                );
            }
        }
    }
    let spec = serde_path_to_error::deserialize(document).map_err(|error| {
        let path = error.path().to_string();
        anyhow::anyhow!("{path}: {}", error.into_inner())
    })?;
    Ok(spec)
}

/// The wire text of one value: strings as written, anything else as JSON.
fn value_text(value: &Value) -> anyhow::Result<String> {
    match value {
        Value::String(text) => Ok(text.clone()),
        Value::Null => bail!("a value must not be empty (write \"null\" for a JSON null)"),
        Value::Tagged(_) => bail!("tagged YAML values are not supported"),
        other => {
            let json: serde_json::Value =
                serde_yaml::from_value(other.clone()).context("not representable as JSON")?;
            Ok(serde_json::to_string(&json)?)
        }
    }
}

#[cfg(test)]
mod tests {
    use sgwam_proto::v1::{MetricGoal, SearchMethod};

    use super::*;

    #[test]
    fn values_become_json_texts() {
        let spec = parse_sweep_spec(
            "name: tokens\nmethod: grid\nparameters:\n  - path: n_dynamics_tokens\n    values: [1, 4, 8, 16]\n  - path: lambda_pred\n    values: [0, 0.1]\n  - path: model.world_model.null_actions\n    values: [true, false]\n  - path: optim.betas\n    values: [[0.9, 0.95]]\n  - path: backbone_preset\n    values: [tiny]\nobjective_goal: minimize\nbase:\n  name: b\n  training:\n    total_steps: 10\n",
        )
        .unwrap();
        assert_eq!(spec.method, SearchMethod::Grid as i32);
        assert_eq!(spec.objective_goal, MetricGoal::Minimize as i32);
        assert_eq!(spec.parameters[0].values, ["1", "4", "8", "16"]);
        assert_eq!(spec.parameters[1].values, ["0", "0.1"]);
        assert_eq!(spec.parameters[2].values, ["true", "false"]);
        assert_eq!(spec.parameters[3].values, ["[0.9,0.95]"]);
        assert_eq!(spec.parameters[4].values, ["tiny"]);
        assert_eq!(spec.base.unwrap().training.unwrap().total_steps, Some(10));
    }

    #[test]
    fn a_typo_names_its_path() {
        let error = parse_sweep_spec("name: x\nbase:\n  training:\n    lamda_geo: 0.1\n")
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("base.training.lamda_geo: unknown field `lamda_geo`"),
            "{error}"
        );
        let error = parse_sweep_spec("name: x\nmethod: bayes\n")
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("method: unknown value `bayes`, expected one of grid, random"),
            "{error}"
        );
        let error = parse_sweep_spec("parameters:\n  - path: x\n    values: [~]\n").unwrap_err();
        assert!(
            format!("{error:#}").contains("parameters[0].values[0]"),
            "{error:#}"
        );
    }

    #[test]
    fn the_example_sweeps_are_valid_sweeps_of_the_papers_ablations() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/sweeps");
        let mut trials = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "yaml") {
                let spec = read_sweep_file(&path).unwrap();
                // The coordinator's own checks: settings, search space, base and every trial.
                let expanded = sgwam_coordinator::sweep::validate_sweep_spec(&spec)
                    .unwrap_or_else(|error| panic!("{}: {error}", path.display()));
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                trials.push((name, expanded));
            }
        }
        trials.sort_by(|a, b| a.0.cmp(&b.0));
        let counts: Vec<(&str, usize)> = trials
            .iter()
            .map(|(name, t)| (name.as_str(), t.len()))
            .collect();
        assert_eq!(
            counts,
            [
                ("demo_tokens_x_lambda_pred.yaml", 8),
                ("module_ablation.yaml", 4),
                ("null_action.yaml", 2),
                ("small_module_ablation.yaml", 4),
                ("small_token_count.yaml", 4),
                ("token_count.yaml", 4),
            ]
        );
        for index in [4, 5] {
            let tokens: Vec<&serde_json::Value> = trials[index]
                .1
                .iter()
                .map(|t| &t["n_dynamics_tokens"])
                .collect();
            assert_eq!(tokens, [1, 4, 8, 16], "{}", trials[index].0);
        }
        for index in [1, 3] {
            let module = &trials[index].1;
            assert_eq!(module[3]["geometry_enabled"], true);
            assert_eq!(module[3]["world_model_enabled"], true);
        }
        assert_eq!(trials[2].1[1]["null_actions"], true);
    }

    /// The small-scale ablations train what the ladder's small SG-WAM row trained: their base
    /// job resolves to the committed config's model and optimizer, at 12,000 steps of 64.
    #[test]
    fn the_small_ablations_base_is_the_ladders_small_sg_wam() {
        let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
        // With the teacher cache its command sets.
        let cache = [("data.teacher_cache".to_string(), "/cache".to_string())];
        let ladder = sgwam_config::TrainConfig::from_file_with_overrides(
            &examples.join("ladder/sgwam_small.yaml"),
            &cache,
        )
        .unwrap();
        for name in ["small_module_ablation.yaml", "small_token_count.yaml"] {
            let spec = read_sweep_file(&examples.join("sweeps").join(name)).unwrap();
            let base = spec.base.expect("a base job");
            let resolved = sgwam_config::proto::resolve_job(&base).unwrap();
            assert_eq!(resolved.model, ladder.model, "{name}");
            assert_eq!(resolved.optim, ladder.optim, "{name}");
            assert_eq!(resolved.train.total_steps, 12_000);
            assert_eq!(resolved.train.batch_size, ladder.train.batch_size);
            assert_eq!(
                resolved.train.prefetch_batches,
                ladder.train.prefetch_batches
            );
            let evaluation = base.evaluation.expect("an evaluation");
            assert_eq!(evaluation.episodes_per_task, 10);
        }
    }
}
