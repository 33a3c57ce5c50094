//! From an assignment's resolved config to the trainer's [`TrainConfig`].
//!
//! The coordinator never links the trainer, so it sends only what the job set: the flat
//! `TrainingConfig` fields of the job spec plus `overrides` at dotted `TrainConfig` paths.
//! Here the flat fields are moved to their places in the trainer's config, laid over its
//! defaults, and the result is parsed with the trainer's own validation, so an error names the
//! field as the trainer knows it.

use anyhow::Context;
use serde_json::{Map, Value};
use sgwam_trainer::train::TrainConfig;

/// Where each flat `TrainingConfig` field of the job spec lives in [`TrainConfig`].
const FIELD_PATHS: &[(&str, &str)] = &[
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

/// Where an assignment's data comes from: the job's `dataset_url` and `teacher_cache_url`.
#[derive(Debug, Clone, Copy, Default)]
pub struct JobData<'a> {
    pub dataset_url: &'a str,
    pub teacher_cache_url: &'a str,
}

/// The trainer config of an assignment. The base is the embedded demo config for the tiny
/// backbone (sizes that fit it) and the paper's defaults for real backbones. A job with a
/// `dataset_url` reads that store (with its `teacher_cache_url` as the geometry targets): its
/// `data` starts as that store, so overrides such as `data.image_size` refine it. The result
/// is checked by the trainer's own validation, so an error names the field as the trainer
/// knows it.
pub fn resolve_train_config(
    config_json: &str,
    checkpoint_every: u64,
    data: JobData<'_>,
) -> anyhow::Result<TrainConfig> {
    let resolved: Value = if config_json.trim().is_empty() {
        Value::Object(Map::new())
    } else {
        serde_json::from_str(config_json).context("the assignment's config_json is not JSON")?
    };
    let Value::Object(resolved) = resolved else {
        anyhow::bail!("the assignment's config_json is not a JSON object");
    };
    let preset = resolved
        .get("backbone_preset")
        .and_then(Value::as_str)
        .unwrap_or("tiny");
    let base = if preset == "tiny" && !resolved.contains_key("backbone_path") {
        TrainConfig::demo()
    } else {
        TrainConfig::default()
    };
    let mut config = serde_json::to_value(base)?;
    if !data.dataset_url.is_empty() {
        let mut store = serde_json::json!({"kind": "store", "url": data.dataset_url});
        if !data.teacher_cache_url.is_empty() {
            store["teacher_cache"] = Value::from(data.teacher_cache_url);
        }
        config["data"] = store;
    }
    // Training fields first, then overrides (which win), as the coordinator resolved them.
    let (flat, overrides): (Vec<_>, Vec<_>) = resolved
        .into_iter()
        .partition(|(key, _)| FIELD_PATHS.iter().any(|(field, _)| field == key));
    for (key, value) in flat {
        let path = FIELD_PATHS
            .iter()
            .find(|(field, _)| *field == key)
            .expect("partitioned")
            .1;
        insert_at(&mut config, path, value)?;
    }
    for (key, value) in overrides {
        let slot = config
            .as_object_mut()
            .expect("a config serializes to an object")
            .entry(key.clone())
            .or_insert(Value::Null);
        if key == "data" && names_another_data_kind(slot, &value) {
            // A different source: none of the default's keys apply to it.
            *slot = Value::Null;
        }
        merge(slot, value);
    }
    if checkpoint_every > 0 {
        insert_at(
            &mut config,
            "train.checkpoint_every",
            Value::from(checkpoint_every),
        )?;
    }
    check_generated_data_has_no_urls(&config["data"], data)?;
    let text = serde_json::to_string(&config)?;
    Ok(TrainConfig::from_yaml_str(&text)?)
}

/// Whether a `data` override names a source kind other than the one in `current`.
fn names_another_data_kind(current: &Value, data_override: &Value) -> bool {
    match data_override.get("kind") {
        Some(kind) => current.get("kind") != Some(kind),
        None => false,
    }
}

/// Generated demonstrations have no store and no teacher cache: a job that switched to them
/// while naming either contradicts itself.
fn check_generated_data_has_no_urls(data: &Value, urls: JobData<'_>) -> anyhow::Result<()> {
    if data.get("kind").and_then(Value::as_str) != Some("synthetic") {
        return Ok(());
    }
    if !urls.dataset_url.is_empty() {
        anyhow::bail!(
            "invalid config key `data.kind`: `synthetic` contradicts the job's dataset_url {}",
            urls.dataset_url
        );
    }
    if !urls.teacher_cache_url.is_empty() {
        anyhow::bail!(
            "teacher_cache_url {} is set without a dataset_url: the generated demo data has no \
             teacher cache",
            urls.teacher_cache_url
        );
    }
    Ok(())
}

/// Lays `value` over `target`: objects merge key by key, anything else replaces.
fn merge(target: &mut Value, value: Value) {
    match (target, value) {
        (Value::Object(target), Value::Object(value)) => {
            for (key, value) in value {
                merge(target.entry(key).or_insert(Value::Null), value);
            }
        }
        (target, value) => *target = value,
    }
}

fn insert_at(root: &mut Value, path: &str, value: Value) -> anyhow::Result<()> {
    let segments: Vec<&str> = path.split('.').collect();
    let (last, parents) = segments.split_last().context("an empty config path")?;
    let mut node = root;
    for segment in parents {
        let object = node.as_object_mut().with_context(|| {
            format!("config path `{path}` goes through a value that is not a table")
        })?;
        node = object
            .entry(segment.to_string())
            .or_insert_with(|| Value::Object(Map::new()));
    }
    node.as_object_mut()
        .with_context(|| format!("config path `{path}` goes through a value that is not a table"))?
        .insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use sgwam_trainer::train::config::DataConfig;

    use super::*;

    const NO_DATA: JobData<'static> = JobData {
        dataset_url: "",
        teacher_cache_url: "",
    };
    const STORE: JobData<'static> = JobData {
        dataset_url: "/data/store",
        teacher_cache_url: "/data/store/teacher-cache/abc",
    };

    #[test]
    fn flat_fields_and_overrides_land_in_the_trainer_config() {
        let config = resolve_train_config(
            r#"{"n_dynamics_tokens": 4, "lambda_pred": 0.0, "total_steps": 30,
                "model": {"world_model": {"null_actions": true}}}"#,
            5,
            NO_DATA,
        )
        .unwrap();
        assert_eq!(config.model.n_dynamics_tokens, 4);
        assert_eq!(config.model.world_model.lambda, 0.0);
        assert!(config.model.world_model.null_actions);
        assert_eq!(config.train.total_steps, 30);
        assert_eq!(config.train.checkpoint_every, 5);
        // Unset fields keep the tiny preset's demo defaults.
        assert_eq!(
            config.model.action_expert.width,
            TrainConfig::demo().model.action_expert.width
        );
    }

    #[test]
    fn the_jobs_store_and_teacher_cache_urls_reach_the_data_config() {
        let config = resolve_train_config("{}", 0, STORE).unwrap();
        let DataConfig::Store {
            url, teacher_cache, ..
        } = &config.data
        else {
            panic!("not a store: {:?}", config.data);
        };
        assert_eq!(url, "/data/store");
        assert_eq!(
            teacher_cache.as_deref(),
            Some("/data/store/teacher-cache/abc")
        );
        // The geometry loss (on by default) needs the cache.
        let no_cache = JobData {
            teacher_cache_url: "",
            ..STORE
        };
        let err = resolve_train_config("{}", 0, no_cache).unwrap_err();
        assert!(format!("{err:#}").contains("data.teacher_cache"), "{err:#}");
        let no_store = JobData {
            dataset_url: "",
            ..STORE
        };
        let err = resolve_train_config("{}", 0, no_store).unwrap_err();
        assert!(
            format!("{err:#}").contains("without a dataset_url"),
            "{err:#}"
        );
    }

    #[test]
    fn data_overrides_refine_the_jobs_store() {
        let overrides = r#"{"data": {"image_size": 128, "threads": 2}}"#;
        let config = resolve_train_config(overrides, 0, STORE).unwrap();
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
        // Naming another kind replaces the default source instead of mixing their keys.
        let overrides = r#"{"data": {"kind": "store", "url": "/elsewhere", "image_size": 96},
                            "model": {"geometry": {"enabled": false}}}"#;
        let config = resolve_train_config(overrides, 0, NO_DATA).unwrap();
        let DataConfig::Store {
            url, image_size, ..
        } = &config.data
        else {
            panic!("not a store: {:?}", config.data);
        };
        assert_eq!((url.as_str(), *image_size), ("/elsewhere", 96));
        let overrides =
            r#"{"data": {"kind": "synthetic", "episodes": 8, "image_size": 32, "seed": 1}}"#;
        let err = resolve_train_config(overrides, 0, STORE).unwrap_err();
        assert!(format!("{err:#}").contains("data.kind"), "{err:#}");
    }

    #[test]
    fn a_bad_value_is_named_by_its_trainer_path() {
        let err = resolve_train_config(r#"{"model": {"geometry": {"lamda": 1}}}"#, 0, NO_DATA)
            .unwrap_err();
        assert!(format!("{err:#}").contains("lamda"), "{err:#}");
        let err = resolve_train_config(r#"{"batch_size": 0}"#, 0, NO_DATA).unwrap_err();
        assert!(format!("{err:#}").contains("train.batch_size"), "{err:#}");
    }
}
