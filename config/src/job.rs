//! A job's training config: what a job of the job API sets (its `TrainingConfig` fields,
//! `dataset_url`, `teacher_cache_url`, `checkpoint_every` and dotted `overrides`) laid over
//! the trainer's base config and checked whole. The coordinator resolves every job and every
//! sweep trial here at submit and sends the result to the workers, which parse nothing else.

use serde_json::Value;

use crate::error::ConfigError;
use crate::overrides::{apply_overrides, parse_path, parse_value, set_path};
use crate::train::TrainConfig;

/// Where each field of the job API's `TrainingConfig` message (`sgwam.v1`) lives in a
/// [`TrainConfig`]. The only mapping between the two: an override whose path is one of these
/// field names goes to the same place.
pub const TRAINING_FIELDS: &[(&str, &str)] = &[
    ("backbone_preset", "model.backbone.preset"),
    ("backbone_path", "model.backbone.pretrained"),
    ("n_dynamics_tokens", "model.n_dynamics_tokens"),
    ("geometry_enabled", "model.geometry.enabled"),
    ("world_model_enabled", "model.world_model.enabled"),
    ("null_actions", "model.world_model.null_actions"),
    ("lambda_geo", "model.geometry.lambda"),
    ("lambda_pred", "model.world_model.lambda"),
    ("ema_momentum", "model.world_model.ema_momentum"),
    ("delta", "model.world_model.delta"),
    ("horizon", "model.action_expert.horizon"),
    ("latent_dim", "model.world_model.latent_dim"),
    ("predictor_depth", "model.world_model.depth"),
    ("expert_width", "model.action_expert.width"),
    ("expert_depth", "model.action_expert.depth"),
    ("lr_vlm", "optim.lr_vlm"),
    ("lr_modules", "optim.lr_modules"),
    ("lr_action_expert", "optim.lr_action_expert"),
    ("weight_decay", "optim.weight_decay"),
    ("grad_clip_norm", "optim.grad_clip_norm"),
    ("warmup_steps", "optim.warmup_steps"),
    ("total_steps", "train.total_steps"),
    ("batch_size", "train.batch_size"),
    ("seed", "train.seed"),
];

/// Checkpoint interval of a job that does not set `checkpoint_every`.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 1000;

/// The config path of a `TrainingConfig` field.
pub fn training_field_path(field: &str) -> Option<&'static str> {
    TRAINING_FIELDS
        .iter()
        .find(|(name, _)| *name == field)
        .map(|(_, path)| *path)
}

/// The `TrainingConfig` field that sets a config path, if one does.
pub fn training_field_of(path: &str) -> Option<&'static str> {
    TRAINING_FIELDS
        .iter()
        .find(|(_, at)| *at == path)
        .map(|(name, _)| *name)
}

/// The config path an override of a job goes to: a `TrainingConfig` field name goes where
/// that field does, any other path is a config path already.
pub fn override_path(path: &str) -> &str {
    training_field_path(path).unwrap_or(path)
}

/// What a job sets of its training config, in the job API's terms.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobConfig {
    /// The `TrainingConfig` fields the job sets, by field name.
    pub training: Vec<(String, Value)>,
    /// The demonstration store; empty for the generated demo data.
    pub dataset_url: String,
    /// The store's teacher-feature cache; empty for none.
    pub teacher_cache_url: String,
    /// Steps between checkpoints (0: only the final one); `None` for the default.
    pub checkpoint_every: Option<u64>,
    /// `overrides` by path, values as the job wrote them.
    pub overrides: Vec<(String, String)>,
}

/// The part of a job that set the value at fault: what the user changes to fix it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// A `TrainingConfig` field, by name.
    Training(&'static str),
    /// An override, by its path as the job wrote it.
    Override(String),
    DatasetUrl,
    TeacherCacheUrl,
    CheckpointEvery,
    /// Nothing the job set: the base config's value.
    Default,
}

/// A job whose training config does not resolve or is invalid.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", describe(.key, .message))]
pub struct JobConfigError {
    /// What the job sets that is at fault.
    pub origin: Origin,
    /// The dotted config path of the key at fault (`optim.warmup_steps`); empty for the
    /// config as a whole.
    pub key: String,
    /// What is wrong.
    pub message: String,
}

impl JobConfigError {
    /// The job-spec field to fix, relative to the spec (`training.warmup_steps`,
    /// `overrides["optim.adamw.beta2"]`, `teacher_cache_url`). A key the job did not set is
    /// named where it can be set: its `TrainingConfig` field if it has one, else an override
    /// of its path.
    pub fn spec_field(&self) -> String {
        let override_field = |path: &str| format!("overrides[{path:?}]");
        match &self.origin {
            Origin::Training(name) => format!("training.{name}"),
            Origin::Override(path) => override_field(path),
            Origin::DatasetUrl => "dataset_url".into(),
            Origin::TeacherCacheUrl => "teacher_cache_url".into(),
            Origin::CheckpointEvery => "checkpoint_every".into(),
            Origin::Default => match training_field_of(&self.key) {
                Some(name) => format!("training.{name}"),
                None if self.key.is_empty() => "training".into(),
                None => override_field(&self.key),
            },
        }
    }
}

fn describe(key: &str, message: &str) -> String {
    if key.is_empty() {
        message.to_string()
    } else {
        format!("invalid config key `{key}`: {message}")
    }
}

impl JobConfig {
    /// The job's complete training config. The base is the embedded demo config when the
    /// backbone is the `tiny` preset without pretrained weights (sizes that fit it) and the
    /// paper's defaults otherwise. A `dataset_url` makes `data` that store, with
    /// `teacher_cache_url` as its teacher cache; then the `TrainingConfig` fields, then the
    /// overrides (which win, in path order) are laid over it, and the result is checked
    /// whole. An error names the config key at fault and what in the job set it.
    pub fn resolve(&self) -> Result<TrainConfig, JobConfigError> {
        let overrides = self.sorted_overrides()?;
        let mut tree = serde_json::to_value(self.base(&overrides)).expect("a config serializes");
        self.lay_data(&mut tree)?;
        let every = self.checkpoint_every.unwrap_or(DEFAULT_CHECKPOINT_EVERY);
        set_path(&mut tree, "train.checkpoint_every", Value::from(every))
            .map_err(|err| self.fault(err))?;
        for (field, value) in &self.training {
            let path = training_field_path(field).ok_or_else(|| JobConfigError {
                origin: Origin::Default,
                key: String::new(),
                message: format!("`{field}` is not a TrainingConfig field"),
            })?;
            set_path(&mut tree, path, value.clone()).map_err(|err| self.fault(err))?;
        }
        apply_overrides(&mut tree, &overrides).map_err(|err| self.fault(err))?;
        self.check_generated_data(&tree)?;
        TrainConfig::from_tree(tree).map_err(|err| self.fault(err))
    }

    /// The overrides at their config paths, in path order; a bad path is named.
    fn sorted_overrides(&self) -> Result<Vec<(String, String)>, JobConfigError> {
        let mut overrides = Vec::with_capacity(self.overrides.len());
        for (path, value) in &self.overrides {
            parse_path(path).map_err(|message| JobConfigError {
                origin: Origin::Override(path.clone()),
                key: path.clone(),
                message,
            })?;
            overrides.push((override_path(path).to_string(), value.clone()));
        }
        overrides.sort();
        Ok(overrides)
    }

    /// The demo config for the tiny preset without weights, else the paper's defaults.
    fn base(&self, overrides: &[(String, String)]) -> TrainConfig {
        let mut preset = None;
        let mut pretrained = false;
        for (field, value) in &self.training {
            match training_field_path(field) {
                Some("model.backbone.preset") => preset = value.as_str().map(str::to_string),
                Some("model.backbone.pretrained") => pretrained = !value.is_null(),
                _ => {}
            }
        }
        for (path, text) in overrides {
            match path.as_str() {
                "model.backbone.preset" => preset = parse_value(text).as_str().map(str::to_string),
                "model.backbone.pretrained" => pretrained = !parse_value(text).is_null(),
                _ => {}
            }
        }
        if preset.as_deref().unwrap_or("tiny") == "tiny" && !pretrained {
            TrainConfig::demo()
        } else {
            TrainConfig::default()
        }
    }

    /// A job's store becomes its data source; a teacher cache needs a store.
    fn lay_data(&self, tree: &mut Value) -> Result<(), JobConfigError> {
        if self.dataset_url.is_empty() {
            if !self.teacher_cache_url.is_empty() {
                return Err(JobConfigError {
                    origin: Origin::TeacherCacheUrl,
                    key: "data.teacher_cache".into(),
                    message: "is set without a dataset_url: the generated demo data has no \
                              teacher cache"
                        .into(),
                });
            }
            return Ok(());
        }
        let mut store = serde_json::json!({"kind": "store", "url": self.dataset_url});
        if !self.teacher_cache_url.is_empty() {
            store["teacher_cache"] = Value::from(self.teacher_cache_url.as_str());
        }
        tree["data"] = store;
        Ok(())
    }

    /// Generated demonstrations have no store: a job that switched to them while naming one
    /// contradicts itself.
    fn check_generated_data(&self, tree: &Value) -> Result<(), JobConfigError> {
        let synthetic = tree["data"]["kind"].as_str() == Some("synthetic");
        if synthetic && !self.dataset_url.is_empty() {
            return Err(self.fault(ConfigError::invalid(
                "data.kind",
                format!(
                    "`synthetic` contradicts the job's dataset_url {}",
                    self.dataset_url
                ),
            )));
        }
        Ok(())
    }

    /// A config error of this job, with what in the job set the key at fault.
    fn fault(&self, error: ConfigError) -> JobConfigError {
        let key = error.key().unwrap_or_default().to_string();
        let message = error.message();
        JobConfigError {
            origin: self.origin_of(&key),
            key,
            message,
        }
    }

    /// What set config path `key`: the last writer of the key itself, else of a table
    /// above it, else of a value below it (an unknown table's keys).
    fn origin_of(&self, key: &str) -> Origin {
        let mut writers: Vec<(&str, Origin)> = Vec::new();
        if !self.dataset_url.is_empty() {
            writers.push(("data.url", Origin::DatasetUrl));
            writers.push(("data.teacher_cache", Origin::TeacherCacheUrl));
        }
        if self.checkpoint_every.is_some() {
            writers.push(("train.checkpoint_every", Origin::CheckpointEvery));
        }
        for (field, _) in &self.training {
            if let Some(path) = training_field_path(field) {
                let field = training_field_of(path).expect("a mapped path");
                writers.push((path, Origin::Training(field)));
            }
        }
        for (path, _) in &self.overrides {
            writers.push((override_path(path), Origin::Override(path.clone())));
        }
        let within = |inner: &str, outer: &str| {
            outer.is_empty()
                || inner
                    .strip_prefix(outer)
                    .is_some_and(|rest| rest.starts_with('.'))
        };
        let rules: [&dyn Fn(&str) -> bool; 3] = [
            &|path| path == key,
            &|path| !key.is_empty() && within(key, path),
            &|path| within(path, key),
        ];
        // Later writers win, as they do when the config is laid.
        rules
            .iter()
            .find_map(|rule| writers.iter().rev().find(|(path, _)| rule(path)))
            .map_or(Origin::Default, |(_, origin)| origin.clone())
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::train::DataConfig;

    fn job(training: &[(&str, Value)], overrides: &[(&str, &str)]) -> JobConfig {
        JobConfig {
            training: training
                .iter()
                .map(|(field, value)| (field.to_string(), value.clone()))
                .collect(),
            overrides: overrides
                .iter()
                .map(|(path, value)| (path.to_string(), value.to_string()))
                .collect(),
            ..JobConfig::default()
        }
    }

    #[test]
    fn every_training_field_has_one_distinct_path_that_exists() {
        let tree = serde_json::to_value(TrainConfig::default()).unwrap();
        for (field, path) in TRAINING_FIELDS {
            let segments: Vec<&str> = path.split('.').collect();
            let found = segments
                .iter()
                .try_fold(&tree, |node, segment| node.get(*segment));
            assert!(found.is_some(), "{field} -> {path} is not a config path");
            assert_eq!(training_field_of(path), Some(*field));
            assert_eq!(override_path(field), *path);
        }
        assert_eq!(override_path("optim.adamw.beta2"), "optim.adamw.beta2");
    }

    #[test]
    fn fields_and_overrides_land_in_the_config_and_overrides_win() {
        let config = job(
            &[
                ("n_dynamics_tokens", json!(4)),
                ("lambda_pred", json!(0.0)),
                ("total_steps", json!(30)),
                ("warmup_steps", json!(5)),
            ],
            &[
                ("model.world_model.null_actions", "true"),
                ("lambda_pred", "0.25"),
                ("optim.adamw.beta2", "0.99"),
            ],
        )
        .resolve()
        .unwrap();
        assert_eq!(config.model.n_dynamics_tokens, 4);
        assert!(config.model.world_model.null_actions);
        assert_eq!(config.model.world_model.lambda, 0.25);
        assert_eq!(config.optim.adamw.beta2, 0.99);
        assert_eq!(config.train.total_steps, 30);
        assert_eq!(config.train.checkpoint_every, DEFAULT_CHECKPOINT_EVERY);
        // Unset fields keep the tiny preset's demo values.
        let demo = TrainConfig::demo();
        assert_eq!(
            config.model.action_expert.width,
            demo.model.action_expert.width
        );
        assert_eq!(config.optim.lr_vlm, demo.optim.lr_vlm);
        // A real preset starts from the paper's defaults.
        let paper = job(&[("backbone_preset", json!("qwen3.5-0.8b"))], &[])
            .resolve()
            .unwrap();
        assert_eq!(paper.model.action_expert.width, 512);
        assert_eq!(paper.model.backbone.preset, "qwen3.5-0.8b");
    }

    #[test]
    fn warmup_longer_than_the_run_is_named_by_the_field_that_set_it() {
        // The demo's warm-up of 20 steps with a run of 10.
        let err = job(&[("total_steps", json!(10))], &[])
            .resolve()
            .unwrap_err();
        assert_eq!(err.key, "optim.warmup_steps");
        assert_eq!(err.origin, Origin::Default);
        assert_eq!(err.spec_field(), "training.warmup_steps");
        assert!(err.to_string().contains("20 warm-up steps"), "{err}");
        let err = job(
            &[("total_steps", json!(10)), ("warmup_steps", json!(10))],
            &[],
        )
        .resolve()
        .unwrap_err();
        assert_eq!(err.origin, Origin::Training("warmup_steps"));
        let err = job(
            &[("total_steps", json!(10))],
            &[("optim.warmup_steps", "50")],
        )
        .resolve()
        .unwrap_err();
        assert_eq!(err.origin, Origin::Override("optim.warmup_steps".into()));
        assert_eq!(err.spec_field(), r#"overrides["optim.warmup_steps"]"#);
    }

    #[test]
    fn a_bad_override_is_named_by_its_path() {
        let unknown = job(&[], &[("model.geometry.lamda", "0.3")])
            .resolve()
            .unwrap_err();
        assert_eq!(
            unknown.origin,
            Origin::Override("model.geometry.lamda".into())
        );
        assert!(unknown.to_string().contains("lamda"), "{unknown}");
        let unknown_table = job(&[], &[("optimizer.lr", "1")]).resolve().unwrap_err();
        assert_eq!(
            unknown_table.origin,
            Origin::Override("optimizer.lr".into())
        );
        let bad_value = job(&[], &[("train.batch_size", "many")])
            .resolve()
            .unwrap_err();
        assert_eq!(
            bad_value.origin,
            Origin::Override("train.batch_size".into())
        );
        assert_eq!(bad_value.key, "train.batch_size");
        let bad_path = job(&[], &[("optim..lr", "1")]).resolve().unwrap_err();
        assert_eq!(bad_path.origin, Origin::Override("optim..lr".into()));
        let through_a_value = job(&[], &[("optim.lr_vlm.scale", "2")])
            .resolve()
            .unwrap_err();
        assert_eq!(
            through_a_value.origin,
            Origin::Override("optim.lr_vlm.scale".into())
        );
        let bad_field = job(&[("batch_size", json!(0))], &[]).resolve().unwrap_err();
        assert_eq!(bad_field.origin, Origin::Training("batch_size"));
        assert_eq!(bad_field.key, "train.batch_size");
        let preset = job(&[("backbone_preset", json!("huge"))], &[])
            .resolve()
            .unwrap_err();
        assert_eq!(preset.origin, Origin::Training("backbone_preset"));
        assert!(preset.message.contains("tiny-2d"), "{preset}");
    }

    #[test]
    fn the_jobs_store_and_teacher_cache_become_its_data() {
        let store = JobConfig {
            dataset_url: "/data/store".into(),
            teacher_cache_url: "/data/store/teacher-cache/abc".into(),
            overrides: vec![
                ("data.image_size".into(), "128".into()),
                ("data.threads".into(), "2".into()),
            ],
            ..JobConfig::default()
        };
        let config = store.resolve().unwrap();
        let DataConfig::Store {
            url,
            image_size,
            threads,
            teacher_cache,
            ..
        } = &config.data
        else {
            panic!("not a store: {:?}", config.data);
        };
        assert_eq!(
            (url.as_str(), *image_size, *threads),
            ("/data/store", 128, 2)
        );
        assert_eq!(
            teacher_cache.as_deref(),
            Some("/data/store/teacher-cache/abc")
        );
        // The geometry loss (on by default) needs the cache: the job's teacher_cache_url.
        let no_cache = JobConfig {
            teacher_cache_url: String::new(),
            ..store.clone()
        };
        let err = no_cache.resolve().unwrap_err();
        assert_eq!(
            (err.key.as_str(), &err.origin),
            ("data.teacher_cache", &Origin::TeacherCacheUrl)
        );
        let no_store = JobConfig {
            dataset_url: String::new(),
            overrides: Vec::new(),
            ..store.clone()
        };
        assert_eq!(
            no_store.resolve().unwrap_err().origin,
            Origin::TeacherCacheUrl
        );
        let synthetic = JobConfig {
            overrides: vec![("data.kind".into(), "synthetic".into())],
            ..store
        };
        let err = synthetic.resolve().unwrap_err();
        assert_eq!(err.origin, Origin::Override("data.kind".into()));
    }

    #[test]
    fn another_data_kind_replaces_the_default_source() {
        let config = job(
            &[],
            &[
                ("data.kind", "store"),
                ("data.url", "/elsewhere"),
                ("data.image_size", "96"),
                ("geometry_enabled", "false"),
            ],
        )
        .resolve()
        .unwrap();
        let DataConfig::Store {
            url, image_size, ..
        } = &config.data
        else {
            panic!("not a store: {:?}", config.data);
        };
        assert_eq!((url.as_str(), *image_size), ("/elsewhere", 96));
        assert!(!config.model.geometry.enabled);
    }

    #[test]
    fn checkpoint_every_zero_keeps_only_the_final_checkpoint() {
        let config = JobConfig {
            checkpoint_every: Some(0),
            ..JobConfig::default()
        };
        assert_eq!(config.resolve().unwrap().train.checkpoint_every, 0);
    }
}
