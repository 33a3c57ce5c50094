//! Validation of a submitted `JobSpec`: every bad field of the job itself is reported, each
//! by its path (`spec.world_size: must be >= 1`), so a user fixes a job file in one go; then
//! the job's complete trainer config is resolved and checked by `sgwam-config` (the model
//! the trainer uses), and its first bad key is reported by what in the spec set it
//! (`spec.training.n_dynamics_tokens`, `spec.overrides["optim.adamw.beta2"]`) with the key's
//! dotted config path.

use std::fmt;

use sgwam_config::JobConfigError;
use sgwam_config::overrides::parse_path;
use sgwam_config::store_url::store_url_problem;
use sgwam_proto::v1::{DeviceKind, JobSpec};

use crate::job_config;

/// Largest step count or step value we accept (steps are stored as signed 64-bit integers).
pub const MAX_STEP: u64 = i64::MAX as u64;

/// One bad field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldViolation {
    /// Dotted path from the request, e.g. `spec.training.lambda_geo`.
    pub field: String,
    /// What is wrong, lower case.
    pub message: String,
}

impl fmt::Display for FieldViolation {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(formatter, "{}: {}", self.field, self.message)
    }
}

/// Collects violations under a path prefix.
struct Checker {
    prefix: &'static str,
    violations: Vec<FieldViolation>,
}

impl Checker {
    fn fail(&mut self, field: &str, message: impl Into<String>) {
        self.violations.push(FieldViolation {
            field: format!("{}.{field}", self.prefix),
            message: message.into(),
        });
    }

    fn range_u64(&mut self, field: &str, value: Option<u64>, min: u64, max: u64) {
        match value {
            Some(value) if value < min => self.fail(field, format!("must be >= {min}")),
            Some(value) if value > max => self.fail(field, format!("must be <= {max}")),
            _ => {}
        }
    }

    fn range_u32(&mut self, field: &str, value: Option<u32>, min: u32, max: u32) {
        self.range_u64(field, value.map(u64::from), u64::from(min), u64::from(max));
    }

    fn location(&mut self, field: &str, value: &str) {
        if let Some(message) = location_problem(value) {
            self.fail(field, message);
        }
    }
}

/// Checks every field of `spec`. `Ok` means the coordinator can schedule and resolve it.
pub fn validate_job_spec(spec: Option<&JobSpec>) -> Result<(), Vec<FieldViolation>> {
    let mut checker = Checker {
        prefix: "spec",
        violations: Vec::new(),
    };
    let Some(spec) = spec else {
        return Err(vec![FieldViolation {
            field: "spec".into(),
            message: "is required".into(),
        }]);
    };
    let name = spec.name.trim();
    if name.is_empty() {
        checker.fail("name", "must not be empty");
    } else if spec.name.chars().count() > 128 {
        checker.fail("name", "must be at most 128 characters");
    } else if spec.name.chars().any(char::is_control) {
        checker.fail("name", "must not contain control characters");
    }
    checker.range_u32("world_size", spec.world_size, 1, 1024);
    if DeviceKind::try_from(spec.device).is_err() {
        checker.fail(
            "device",
            format!("unknown device kind {}, expected cpu or cuda", spec.device),
        );
    }
    checker.range_u32("max_restarts", spec.max_restarts, 0, 100);
    checker.range_u64("checkpoint_every", spec.checkpoint_every, 0, MAX_STEP);
    checker.location("dataset_url", &spec.dataset_url);
    checker.location("teacher_cache_url", &spec.teacher_cache_url);
    checker.location("output_url", &spec.output_url);
    if let Some(path) = spec
        .training
        .as_ref()
        .and_then(|t| t.backbone_path.as_ref())
    {
        if path.is_empty() {
            checker.fail("training.backbone_path", "must not be empty when set");
        } else {
            checker.location("training.backbone_path", path);
        }
    }
    // The config is resolved from fields checked above; a bad one would only be reported
    // again through the config.
    if check_overrides(&mut checker, spec)
        && checker.violations.is_empty()
        && let Err(error) = job_config::resolve(spec)
    {
        let (field, message) = config_violation(&error);
        checker.fail(&field, message);
    }
    if let Some(evaluation) = &spec.evaluation {
        let prefix = format!("{}.evaluation", checker.prefix);
        checker
            .violations
            .extend(crate::evaluation::check_spec(&prefix, evaluation));
    }
    if checker.violations.is_empty() {
        Ok(())
    } else {
        Err(checker.violations)
    }
}

/// Checks the overrides' count, paths and sizes; true when they can be resolved.
fn check_overrides(checker: &mut Checker, spec: &JobSpec) -> bool {
    if spec.overrides.len() > 256 {
        checker.fail("overrides", "must have at most 256 entries");
        return false;
    }
    let mut paths: Vec<&String> = spec.overrides.keys().collect();
    paths.sort();
    let mut fine = true;
    for path in paths {
        let field = override_field(path);
        if let Err(message) = parse_path(path) {
            checker.fail(&field, message);
            fine = false;
        } else if spec.overrides[path].len() > 4096 {
            checker.fail(&field, "value must be at most 4096 bytes");
            fine = false;
        }
    }
    fine
}

/// `overrides["PATH"]`, the field a violation of one override names (relative to `spec`).
fn override_field(path: &str) -> String {
    format!("overrides[{:?}]", shown(path))
}

/// The spec field (relative to `spec`) that set the config key at fault, and the message
/// naming the key's config path.
fn config_violation(error: &JobConfigError) -> (String, String) {
    let message = if error.key.is_empty() {
        shown_message(&error.message)
    } else {
        format!(
            "invalid config key `{}`: {}",
            shown(&error.key),
            shown_message(&error.message)
        )
    };
    (error.spec_field(), message)
}

/// A config error's message as the answer carries it: at most 512 characters (it quotes
/// user values and, for an unknown key, the keys the table has).
fn shown_message(message: &str) -> String {
    const MAX_CHARS: usize = 512;
    if message.chars().count() <= MAX_CHARS {
        return message.to_string();
    }
    let mut cut: String = message.chars().take(MAX_CHARS).collect();
    cut.push('…');
    cut
}

/// User text as an error message quotes it: at most 64 characters, so a hostile value cannot
/// blow up the answer (gRPC carries the message in a header).
pub fn shown(text: &str) -> String {
    const MAX_CHARS: usize = 64;
    if text.chars().count() <= MAX_CHARS {
        return text.to_string();
    }
    let mut cut: String = text.chars().take(MAX_CHARS).collect();
    cut.push('…');
    cut
}

/// What is wrong with a dataset/teacher/output location, if anything. Empty is fine (the
/// field's default applies); otherwise it is a file path or a URL of a scheme the workers'
/// stores open (`sgwam_config::store_url`, the check `sgwam-dataset` makes too).
fn location_problem(value: &str) -> Option<String> {
    if value.is_empty() {
        return None;
    }
    if value.len() > 2048 {
        return Some("must be at most 2048 bytes".into());
    }
    if value.chars().any(|c| c.is_control() || c.is_whitespace()) {
        return Some("must not contain whitespace or control characters".into());
    }
    store_url_problem(value)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use sgwam_proto::v1::TrainingConfig;

    use super::*;

    fn minimal() -> JobSpec {
        JobSpec {
            name: "demo".into(),
            ..Default::default()
        }
    }

    fn fields(spec: &JobSpec) -> Vec<String> {
        validate_job_spec(Some(spec))
            .unwrap_err()
            .into_iter()
            .map(|violation| violation.to_string())
            .collect()
    }

    #[test]
    fn minimal_spec_is_valid() {
        assert_eq!(validate_job_spec(Some(&minimal())), Ok(()));
    }

    #[test]
    fn missing_spec_is_named() {
        let violations = validate_job_spec(None).unwrap_err();
        assert_eq!(violations[0].to_string(), "spec: is required");
    }

    #[test]
    fn each_bad_field_is_named() {
        let spec = JobSpec {
            name: " ".into(),
            world_size: Some(0),
            device: 9,
            max_restarts: Some(1000),
            dataset_url: "ftp://x".into(),
            training: Some(TrainingConfig {
                backbone_path: Some(String::new()),
                ..Default::default()
            }),
            ..Default::default()
        };
        let messages = fields(&spec);
        let expected = [
            "spec.name: must not be empty",
            "spec.world_size: must be >= 1",
            "spec.device: unknown device kind 9, expected cpu or cuda",
            "spec.max_restarts: must be <= 100",
            "spec.dataset_url: unknown URL scheme `ftp`",
            "spec.training.backbone_path: must not be empty when set",
        ];
        for want in expected {
            assert!(
                messages.iter().any(|m| m.starts_with(want)),
                "missing {want:?} in {messages:#?}"
            );
        }
        assert_eq!(messages.len(), expected.len(), "{messages:#?}");
    }

    #[test]
    fn paper_defaults_are_valid() {
        let spec = JobSpec {
            training: Some(TrainingConfig {
                backbone_preset: Some("qwen3.5-0.8b".into()),
                n_dynamics_tokens: Some(8),
                lambda_geo: Some(0.1),
                lambda_pred: Some(0.1),
                ema_momentum: Some(0.999),
                delta: Some(8),
                horizon: Some(8),
                lr_vlm: Some(1e-5),
                lr_modules: Some(2.5e-5),
                lr_action_expert: Some(1e-4),
                grad_clip_norm: Some(1.0),
                warmup_steps: Some(5000),
                total_steps: Some(30_000),
                ..Default::default()
            }),
            output_url: "s3://bucket/runs".into(),
            dataset_url: "/data/libero".into(),
            teacher_cache_url: "/data/libero/teacher-cache/vggt".into(),
            ..minimal()
        };
        assert_eq!(validate_job_spec(Some(&spec)), Ok(()));
    }

    /// The first bad key of the resolved trainer config, named by the spec field that set it
    /// and by its config path.
    fn config_violation_of(spec: JobSpec) -> String {
        let messages = fields(&spec);
        assert_eq!(messages.len(), 1, "{messages:#?}");
        messages[0].clone()
    }

    #[test]
    fn a_bad_trainer_config_is_named_by_its_field_and_config_path() {
        let training = |training: TrainingConfig| JobSpec {
            training: Some(training),
            ..minimal()
        };
        let overrides = |pairs: &[(&str, &str)]| JobSpec {
            overrides: pairs
                .iter()
                .map(|(path, value)| (path.to_string(), value.to_string()))
                .collect(),
            ..minimal()
        };
        // The tiny preset's warm-up (20 steps) is longer than a 10-step run.
        assert_eq!(
            config_violation_of(training(TrainingConfig {
                total_steps: Some(10),
                ..Default::default()
            })),
            "spec.training.warmup_steps: invalid config key `optim.warmup_steps`: 20 warm-up \
             steps must be fewer than train.total_steps (10)"
        );
        let message = config_violation_of(training(TrainingConfig {
            backbone_preset: Some("huge".into()),
            ..Default::default()
        }));
        assert!(
            message.starts_with(
                "spec.training.backbone_preset: invalid config key `model.backbone.preset`: \
                 unknown preset `huge`"
            ),
            "{message}"
        );
        let message = config_violation_of(training(TrainingConfig {
            n_dynamics_tokens: Some(0),
            ..Default::default()
        }));
        assert!(
            message.starts_with(
                "spec.training.n_dynamics_tokens: invalid config key `model.n_dynamics_tokens`"
            ),
            "{message}"
        );
        let message = config_violation_of(overrides(&[("model.geometry.lamda", "0.3")]));
        assert!(
            message.starts_with(
                "spec.overrides[\"model.geometry.lamda\"]: invalid config key \
                 `model.geometry.lamda`: "
            ) && message.contains("unknown field `lamda`"),
            "{message}"
        );
        let message = config_violation_of(overrides(&[("train.batch_size", "many")]));
        assert!(
            message.starts_with(
                "spec.overrides[\"train.batch_size\"]: invalid config key `train.batch_size`"
            ),
            "{message}"
        );
        let message = config_violation_of(overrides(&[("optim.adamw.beta2", "1.5")]));
        assert!(
            message.starts_with("spec.overrides[\"optim.adamw.beta2\"]: "),
            "{message}"
        );
        // A store whose geometry targets are missing names the job's teacher_cache_url.
        let message = config_violation_of(JobSpec {
            dataset_url: "/data/store".into(),
            ..minimal()
        });
        assert!(
            message.starts_with("spec.teacher_cache_url: invalid config key `data.teacher_cache`"),
            "{message}"
        );
    }

    #[test]
    fn a_bad_evaluation_is_named_at_submit() {
        let spec = JobSpec {
            evaluation: Some(sgwam_proto::v1::EvaluationSpec {
                suites: vec!["libero_90".into()],
                episodes_per_task: 0,
                ..Default::default()
            }),
            ..minimal()
        };
        let messages = fields(&spec);
        assert_eq!(
            messages,
            [
                "spec.evaluation.suites[0]: unknown suite `libero_90`, expected one of spatial, \
                 object, goal, long",
                "spec.evaluation.episodes_per_task: must be >= 1",
            ]
        );
        let too_many = JobSpec {
            evaluation: Some(sgwam_proto::v1::EvaluationSpec {
                episodes_per_task: 1001,
                ..Default::default()
            }),
            ..minimal()
        };
        assert_eq!(
            fields(&too_many),
            ["spec.evaluation.episodes_per_task: must be <= 1000"]
        );
    }

    #[test]
    fn bad_override_paths_are_named() {
        let spec = JobSpec {
            overrides: HashMap::from([
                ("optim..lr".to_string(), "1".to_string()),
                ("ok.path".to_string(), "2".to_string()),
            ]),
            ..minimal()
        };
        let messages = fields(&spec);
        assert_eq!(messages.len(), 1, "{messages:?}");
        assert!(
            messages[0].starts_with("spec.overrides[\"optim..lr\"]: "),
            "{messages:?}"
        );
    }

    #[test]
    fn quoted_user_text_is_bounded() {
        let long = "k".repeat(300);
        let spec = JobSpec {
            overrides: HashMap::from([(long.clone(), "1".to_string())]),
            dataset_url: format!("{}://x", "s".repeat(500)),
            ..minimal()
        };
        for message in fields(&spec) {
            assert!(message.len() < 300, "{message}");
        }
        assert_eq!(shown("short"), "short");
        assert_eq!(shown(&long).chars().count(), 65);
    }

    #[test]
    fn conflicting_overrides_are_named() {
        let spec = JobSpec {
            training: Some(TrainingConfig {
                lambda_geo: Some(0.1),
                ..Default::default()
            }),
            overrides: HashMap::from([("lambda_geo.scale".to_string(), "2".to_string())]),
            ..minimal()
        };
        let messages = fields(&spec);
        assert!(messages[0].contains("lambda_geo.scale"), "{messages:?}");
    }
}
