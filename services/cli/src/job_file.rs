//! Job files: YAML (or JSON) whose keys are the proto field names of `JobSpec`.

use std::path::Path;

use anyhow::Context;
use sgwam_proto::v1::JobSpec;

/// Reads a job file; an unknown or mistyped key is an error naming its path in the file.
pub fn read_job_file(path: &Path) -> anyhow::Result<JobSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_job_spec(&text).with_context(|| format!("invalid job file {}", path.display()))
}

/// The trainer config the coordinator resolves for `spec` (the same `sgwam-config`
/// resolution), as YAML: what `sgwam submit --dry-run` prints. A bad key is named as SubmitJob
/// names it: the spec field that set it and its dotted config path.
pub fn resolved_config_yaml(spec: &JobSpec) -> anyhow::Result<String> {
    let config = sgwam_config::proto::resolve_job(spec)
        .map_err(|error| anyhow::anyhow!("spec.{}: {error}", error.spec_field()))?;
    Ok(serde_yaml::to_string(&config)?)
}

/// Parses job-file text. serde_yaml's errors name the key path and the line
/// (`training: unknown field `lamda_geo`, expected one of ... at line 3 column 3`).
pub fn parse_job_spec(text: &str) -> anyhow::Result<JobSpec> {
    Ok(serde_yaml::from_str(text)?)
}

#[cfg(test)]
mod tests {
    use sgwam_proto::v1::DeviceKind;

    use super::*;

    #[test]
    fn reads_proto_field_names() {
        let spec = parse_job_spec(
            "name: ablation-nq4\npriority: 2\nworld_size: 2\ndevice: cuda\nmax_restarts: 3\n\
             checkpoint_every: 500\noutput_url: s3://bucket/runs\ntraining:\n  \
             n_dynamics_tokens: 4\n  lambda_geo: 0.1\n  geometry_enabled: false\n  \
             backbone_preset: qwen3.5-0.8b\noverrides:\n  optim.beta2: \"0.95\"\n",
        )
        .unwrap();
        assert_eq!(spec.name, "ablation-nq4");
        assert_eq!(spec.world_size, Some(2));
        assert_eq!(spec.device, DeviceKind::Cuda as i32);
        let training = spec.training.unwrap();
        assert_eq!(training.n_dynamics_tokens, Some(4));
        assert_eq!(training.geometry_enabled, Some(false));
        assert_eq!(spec.overrides["optim.beta2"], "0.95");
    }

    #[test]
    fn a_dry_run_prints_the_resolved_config_or_names_the_bad_key() {
        let spec = parse_job_spec(
            "name: x\ncheckpoint_every: 5\ntraining:\n  total_steps: 40\n  warmup_steps: 4\n\
             overrides:\n  optim.adamw.beta2: \"0.99\"\n",
        )
        .unwrap();
        let yaml = resolved_config_yaml(&spec).unwrap();
        let config = sgwam_config::TrainConfig::from_yaml_str(&yaml).unwrap();
        assert_eq!(config.train.total_steps, 40);
        assert_eq!(config.train.checkpoint_every, 5);
        assert_eq!(config.optim.adamw.beta2, 0.99);
        let short = parse_job_spec("name: x\ntraining:\n  total_steps: 10\n").unwrap();
        let error = resolved_config_yaml(&short).unwrap_err().to_string();
        assert!(
            error.starts_with(
                "spec.training.warmup_steps: invalid config key `optim.warmup_steps`: 20 \
                 warm-up steps"
            ),
            "{error}"
        );
    }

    #[test]
    fn a_typo_names_its_path() {
        let error = parse_job_spec("name: x\ntraining:\n  lamda_geo: 0.1\n").unwrap_err();
        let message = error.to_string();
        assert!(
            message.starts_with("training: unknown field `lamda_geo`"),
            "{message}"
        );
        assert!(message.contains("at line 3"), "{message}");
    }

    #[test]
    fn the_example_job_file_parses() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo-job.yaml");
        let spec = read_job_file(&path).unwrap();
        assert_eq!(spec.name, "demo");
    }
}
