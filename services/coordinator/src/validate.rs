//! Validation of a submitted `JobSpec`: every bad field is reported, each by its path
//! (`spec.training.n_dynamics_tokens: must be >= 1`), so a user fixes a job file in one go.

use std::fmt;

use sgwam_proto::v1::{DeviceKind, JobSpec, TrainingConfig};

use crate::job_config;

/// Backbone presets the trainer knows.
pub const BACKBONE_PRESETS: &[&str] = &["tiny", "tiny-2d", "qwen3.5-0.8b"];

/// URL schemes an object store (or the local file system) can serve.
const URL_SCHEMES: &[&str] = &[
    "file", "s3", "gs", "az", "abfs", "abfss", "http", "https", "memory",
];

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

    fn non_negative(&mut self, field: &str, value: Option<f64>) {
        match value {
            Some(value) if !value.is_finite() => self.fail(field, "must be finite"),
            Some(value) if value < 0.0 => self.fail(field, "must be >= 0"),
            _ => {}
        }
    }

    fn positive(&mut self, field: &str, value: Option<f64>, max: f64) {
        match value {
            Some(value) if !value.is_finite() => self.fail(field, "must be finite"),
            Some(value) if value <= 0.0 => self.fail(field, "must be > 0"),
            Some(value) if value > max => self.fail(field, format!("must be <= {max}")),
            _ => {}
        }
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
    if let Some(training) = &spec.training {
        check_training(&mut checker, training);
    }
    check_overrides(&mut checker, spec);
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

fn check_training(checker: &mut Checker, training: &TrainingConfig) {
    let field = |name: &str| format!("training.{name}");
    if let Some(preset) = &training.backbone_preset
        && !BACKBONE_PRESETS.contains(&preset.as_str())
    {
        let expected = BACKBONE_PRESETS.join(", ");
        checker.fail(
            &field("backbone_preset"),
            format!(
                "unknown preset `{}`, expected one of {expected}",
                shown(preset)
            ),
        );
    }
    if let Some(path) = &training.backbone_path {
        if path.is_empty() {
            checker.fail(&field("backbone_path"), "must not be empty when set");
        } else {
            checker.location(&field("backbone_path"), path);
        }
    }
    checker.range_u32(
        &field("n_dynamics_tokens"),
        training.n_dynamics_tokens,
        1,
        256,
    );
    checker.non_negative(&field("lambda_geo"), training.lambda_geo);
    checker.non_negative(&field("lambda_pred"), training.lambda_pred);
    match training.ema_momentum {
        Some(mu) if !(0.0..1.0).contains(&mu) => {
            checker.fail(&field("ema_momentum"), "must be in [0, 1)")
        }
        _ => {}
    }
    checker.range_u32(&field("delta"), training.delta, 1, 1024);
    checker.range_u32(&field("horizon"), training.horizon, 1, 1024);
    checker.range_u32(&field("latent_dim"), training.latent_dim, 1, 65_536);
    checker.range_u32(&field("predictor_depth"), training.predictor_depth, 1, 128);
    checker.range_u32(&field("expert_width"), training.expert_width, 1, 65_536);
    checker.range_u32(&field("expert_depth"), training.expert_depth, 1, 128);
    checker.positive(&field("lr_vlm"), training.lr_vlm, 1.0);
    checker.positive(&field("lr_modules"), training.lr_modules, 1.0);
    checker.positive(&field("lr_action_expert"), training.lr_action_expert, 1.0);
    checker.non_negative(&field("weight_decay"), training.weight_decay);
    checker.positive(&field("grad_clip_norm"), training.grad_clip_norm, f64::MAX);
    checker.range_u64(&field("total_steps"), training.total_steps, 1, MAX_STEP);
    checker.range_u64(&field("warmup_steps"), training.warmup_steps, 0, MAX_STEP);
    if let (Some(warmup), Some(total)) = (training.warmup_steps, training.total_steps)
        && warmup > total
    {
        checker.fail(
            &field("warmup_steps"),
            format!("must be <= training.total_steps ({total})"),
        );
    }
    checker.range_u32(&field("batch_size"), training.batch_size, 1, 65_536);
}

fn check_overrides(checker: &mut Checker, spec: &JobSpec) {
    if spec.overrides.len() > 256 {
        checker.fail("overrides", "must have at most 256 entries");
        return;
    }
    let mut paths: Vec<&String> = spec.overrides.keys().collect();
    paths.sort();
    for path in paths {
        let field = format!("overrides[{:?}]", shown(path));
        if let Err(message) = job_config::parse_path(path) {
            checker.fail(&field, message);
        } else if spec.overrides[path].len() > 4096 {
            checker.fail(&field, "value must be at most 4096 bytes");
        }
    }
    if checker.violations.is_empty()
        && let Err((path, message)) = job_config::resolve_config(spec)
    {
        checker.fail(&format!("overrides[{:?}]", shown(&path)), message);
    }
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
/// field's default applies); otherwise it is a URL with a known scheme or a file path.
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
    let (scheme, rest) = value.split_once("://")?;
    if !URL_SCHEMES.contains(&scheme) {
        let expected = URL_SCHEMES.join(", ");
        return Some(format!(
            "unknown URL scheme `{}`, expected a path or one of {expected}",
            shown(scheme)
        ));
    }
    if rest.is_empty() {
        return Some("URL has no location after the scheme".into());
    }
    None
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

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
                backbone_preset: Some("huge".into()),
                n_dynamics_tokens: Some(0),
                lambda_geo: Some(-1.0),
                lambda_pred: Some(f64::NAN),
                ema_momentum: Some(1.0),
                lr_vlm: Some(0.0),
                warmup_steps: Some(10),
                total_steps: Some(5),
                batch_size: Some(0),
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
            "spec.training.backbone_preset: unknown preset `huge`",
            "spec.training.n_dynamics_tokens: must be >= 1",
            "spec.training.lambda_geo: must be >= 0",
            "spec.training.lambda_pred: must be finite",
            "spec.training.ema_momentum: must be in [0, 1)",
            "spec.training.lr_vlm: must be > 0",
            "spec.training.warmup_steps: must be <= training.total_steps (5)",
            "spec.training.batch_size: must be >= 1",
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
            ..minimal()
        };
        assert_eq!(validate_job_spec(Some(&spec)), Ok(()));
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
