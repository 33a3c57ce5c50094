//! Dotted `PATH=VALUE` overrides laid over a config tree: the trainer's `--set`, a job's
//! `overrides` and a sweep's searched paths all go through here, so they mean the same.

use serde_json::{Map, Value};

use crate::error::ConfigError;

/// Longest override path, in bytes.
pub const MAX_PATH_BYTES: usize = 256;

/// Tables whose `kind` picks a variant. An override that sets `kind` to another variant
/// replaces the table, so the keys of the variant it replaces do not leak into the new one
/// (`data.kind=store` over the generated source drops its `episodes`).
const TAGGED_TABLES: &[&str] = &["data", "model.action_expert.tau_sampling"];

/// Splits a dotted path into its segments, each non-empty `[A-Za-z0-9_-]`.
pub fn parse_path(path: &str) -> Result<Vec<&str>, String> {
    if path.is_empty() {
        return Err("path must not be empty".into());
    }
    if path.len() > MAX_PATH_BYTES {
        return Err(format!("path must be at most {MAX_PATH_BYTES} bytes"));
    }
    path.split('.')
        .map(|segment| {
            let valid = !segment.is_empty()
                && segment
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
            if valid {
                Ok(segment)
            } else {
                Err(format!(
                    "path segment `{segment}` must be non-empty [A-Za-z0-9_-]"
                ))
            }
        })
        .collect()
}

/// An override's value: the text as YAML, so numbers, booleans, lists, tables and quoted
/// strings (and therefore any JSON value) mean what they say; text that is not YAML at all
/// is taken as the string it is.
pub fn parse_value(text: &str) -> Value {
    serde_yaml::from_str(text).unwrap_or_else(|_| Value::String(text.to_string()))
}

/// Sets each override's dotted path in `tree` to its parsed value, creating tables on the
/// way; a table value replaces the table. Overrides of a tagged table's `kind` apply first,
/// so the others refine the variant they pick. Errors name the override's path.
pub fn apply_overrides(
    tree: &mut Value,
    overrides: &[(String, String)],
) -> Result<(), ConfigError> {
    let (kinds, others): (Vec<_>, Vec<_>) = overrides
        .iter()
        .partition(|(path, _)| tagged_kind(path).is_some());
    for (path, text) in kinds {
        let value = parse_value(text);
        let table = tagged_kind(path).expect("partitioned");
        let segments = parse_path(table).expect("a valid table path");
        if let Some(current) = lookup(tree, &segments)
            && current.get("kind") != Some(&value)
        {
            set(tree, table, &segments, Value::Object(Map::new()))?;
        }
        set_path(tree, path, value)?;
    }
    for (path, text) in others {
        set_path(tree, path, parse_value(text))?;
    }
    Ok(())
}

/// The tagged table whose `kind` this path is, if it is one.
fn tagged_kind(path: &str) -> Option<&'static str> {
    let table = path.strip_suffix(".kind")?;
    TAGGED_TABLES
        .iter()
        .copied()
        .find(|tagged| *tagged == table)
}

fn lookup<'a>(tree: &'a Value, segments: &[&str]) -> Option<&'a Value> {
    segments
        .iter()
        .try_fold(tree, |node, segment| node.as_object()?.get(*segment))
}

/// Sets the dotted `path` of `tree` to `value`.
pub fn set_path(tree: &mut Value, path: &str, value: Value) -> Result<(), ConfigError> {
    let segments = parse_path(path).map_err(|message| ConfigError::invalid(path, message))?;
    set(tree, path, &segments, value)
}

fn set(tree: &mut Value, path: &str, segments: &[&str], value: Value) -> Result<(), ConfigError> {
    let not_a_table = || ConfigError::invalid(path, "goes through a value that is not a table");
    let (last, parents) = segments.split_last().expect("a path has a segment");
    let mut node = tree;
    for segment in parents {
        node = node
            .as_object_mut()
            .ok_or_else(not_a_table)?
            .entry(segment.to_string())
            .or_insert_with(|| Value::Object(Map::new()));
    }
    node.as_object_mut()
        .ok_or_else(not_a_table)?
        .insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn pairs(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(p, v)| (p.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn paths_are_checked() {
        assert_eq!(parse_path("a.b_c.d-1").unwrap(), ["a", "b_c", "d-1"]);
        assert!(parse_path("").is_err());
        assert!(parse_path("a..b").unwrap_err().contains("``"));
        assert!(parse_path("a.b c").is_err());
        assert!(parse_path(&"a".repeat(MAX_PATH_BYTES + 1)).is_err());
    }

    #[test]
    fn values_are_yaml_and_other_text_is_a_string() {
        assert_eq!(parse_value("8"), json!(8));
        assert_eq!(parse_value("1e-4"), json!(1e-4));
        assert_eq!(parse_value("true"), json!(true));
        assert_eq!(parse_value("[0.9, 0.95]"), json!([0.9, 0.95]));
        assert_eq!(parse_value("\"tiny\""), json!("tiny"));
        assert_eq!(parse_value("tiny"), json!("tiny"));
        assert_eq!(parse_value("s3://bucket/store"), json!("s3://bucket/store"));
        assert_eq!(parse_value("{kind: beta}"), json!({"kind": "beta"}));
        assert_eq!(parse_value("{unclosed"), json!("{unclosed"));
    }

    #[test]
    fn overrides_create_tables_and_name_a_conflicting_path() {
        let mut tree = json!({"optim": {"lr_vlm": 1}});
        apply_overrides(&mut tree, &pairs(&[("optim.adamw.beta2", "0.9")])).unwrap();
        assert_eq!(
            tree,
            json!({"optim": {"lr_vlm": 1, "adamw": {"beta2": 0.9}}})
        );
        let err = apply_overrides(&mut tree, &pairs(&[("optim.lr_vlm.x", "1")])).unwrap_err();
        assert_eq!(err.key(), Some("optim.lr_vlm.x"));
        let err = apply_overrides(&mut tree, &pairs(&[("optim..x", "1")])).unwrap_err();
        assert_eq!(err.key(), Some("optim..x"));
    }

    #[test]
    fn another_kind_replaces_a_tagged_table_and_the_others_refine_it() {
        let mut tree = json!({"data": {"kind": "synthetic", "episodes": 64, "seed": 0}});
        let set = pairs(&[
            ("data.image_size", "96"),
            ("data.kind", "store"),
            ("data.url", "/data/store"),
        ]);
        apply_overrides(&mut tree, &set).unwrap();
        assert_eq!(
            tree,
            json!({"data": {"kind": "store", "url": "/data/store", "image_size": 96}})
        );
        // The same kind keeps the table.
        apply_overrides(&mut tree, &pairs(&[("data.kind", "store")])).unwrap();
        assert_eq!(tree["data"]["url"], json!("/data/store"));
    }
}
