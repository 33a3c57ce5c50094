//! Search spaces: from a `SweepSpec`'s parameters to the values of every trial.
//!
//! Grid search is the product of the parameters' value lists, the first parameter varying
//! slowest (the order of nested loops written in the file's order), so trial 0 is the first
//! value of every parameter. Random search draws `num_trials` independent points from a
//! seeded SplitMix64 stream owned by this file: the trials of a (spec, seed) pair are the same
//! on every machine and every version that keeps this generator, which a sweep's
//! reproducibility needs and a general-purpose RNG crate does not promise.

use std::collections::{BTreeMap, BTreeSet};

use serde_json::Value;
use sgwam_proto::v1::{SearchMethod, SearchParameter, SweepSpec};

use crate::validate::FieldViolation;
use sgwam_config::overrides::{parse_path, parse_value};

/// Most trials one sweep may have (grid combinations or random draws).
pub const MAX_TRIALS: usize = 1000;
/// Most searched parameters.
pub const MAX_PARAMETERS: usize = 32;
/// Most discrete values of one parameter.
pub const MAX_VALUES: usize = 256;
/// Longest value text.
const MAX_VALUE_BYTES: usize = 4096;

/// One trial's values by config path, in path order.
pub type TrialValues = BTreeMap<String, Value>;

/// How one parameter is drawn, after validation.
#[derive(Debug, Clone, PartialEq)]
enum Domain {
    /// One of these values.
    Choice(Vec<Value>),
    /// A number in `[min, max]`, uniform in linear or log space, optionally an integer.
    Range {
        min: f64,
        max: f64,
        log_scale: bool,
        integer: bool,
    },
}

/// Validates the parameters and expands them into every trial's values. Violations name the
/// field (`spec.parameters[1].values[0]: ...`).
pub fn expand(spec: &SweepSpec) -> Result<Vec<TrialValues>, Vec<FieldViolation>> {
    let mut violations = Vec::new();
    let method = SearchMethod::try_from(spec.method).unwrap_or(SearchMethod::Unspecified);
    if method == SearchMethod::Unspecified {
        violations.push(violation("spec.method", "must be grid or random"));
    }
    if spec.parameters.is_empty() {
        violations.push(violation(
            "spec.parameters",
            "must list at least one parameter",
        ));
    } else if spec.parameters.len() > MAX_PARAMETERS {
        violations.push(violation(
            "spec.parameters",
            format!("must list at most {MAX_PARAMETERS} parameters"),
        ));
    }
    let mut seen = BTreeSet::new();
    let mut domains = Vec::with_capacity(spec.parameters.len());
    for (index, parameter) in spec.parameters.iter().enumerate() {
        let field = format!("spec.parameters[{index}]");
        if !seen.insert(parameter.path.as_str()) {
            violations.push(violation(
                &format!("{field}.path"),
                format!("`{}` is listed twice", parameter.path),
            ));
        }
        match domain_of(&field, parameter, method) {
            Ok(domain) => domains.push(domain),
            Err(mut found) => violations.append(&mut found),
        }
    }
    if method == SearchMethod::Random && !(1..=MAX_TRIALS as u32).contains(&spec.num_trials) {
        violations.push(violation(
            "spec.num_trials",
            format!("must be 1 to {MAX_TRIALS} for random search"),
        ));
    }
    if !violations.is_empty() {
        return Err(violations);
    }
    let paths: Vec<&str> = spec.parameters.iter().map(|p| p.path.as_str()).collect();
    match method {
        SearchMethod::Grid => grid(&paths, &domains),
        SearchMethod::Random => Ok(random(&paths, &domains, spec.num_trials, spec.seed)),
        SearchMethod::Unspecified => unreachable!("rejected above"),
    }
}

fn violation(field: &str, message: impl Into<String>) -> FieldViolation {
    FieldViolation {
        field: field.to_string(),
        message: message.into(),
    }
}

/// Checks one parameter and returns how it is drawn.
fn domain_of(
    field: &str,
    parameter: &SearchParameter,
    method: SearchMethod,
) -> Result<Domain, Vec<FieldViolation>> {
    let mut violations = Vec::new();
    if let Err(message) = parse_path(&parameter.path) {
        violations.push(violation(&format!("{field}.path"), message));
    }
    let has_range = parameter.min.is_some() || parameter.max.is_some();
    let has_values = !parameter.values.is_empty();
    if has_values && has_range {
        violations.push(violation(
            field,
            "set either values or min and max, not both",
        ));
        return Err(violations);
    }
    if has_values {
        if parameter.log_scale || parameter.integer {
            violations.push(violation(
                field,
                "log_scale and integer apply to a min/max range, not to values",
            ));
        }
        if parameter.values.len() > MAX_VALUES {
            violations.push(violation(
                &format!("{field}.values"),
                format!("must have at most {MAX_VALUES} values"),
            ));
        }
        for (index, text) in parameter.values.iter().enumerate() {
            if text.trim().is_empty() {
                violations.push(violation(
                    &format!("{field}.values[{index}]"),
                    "must not be empty",
                ));
            } else if text.len() > MAX_VALUE_BYTES {
                violations.push(violation(
                    &format!("{field}.values[{index}]"),
                    format!("must be at most {MAX_VALUE_BYTES} bytes"),
                ));
            }
        }
        if !violations.is_empty() {
            return Err(violations);
        }
        return Ok(Domain::Choice(
            parameter
                .values
                .iter()
                .map(|text| parse_value(text))
                .collect(),
        ));
    }
    if method == SearchMethod::Grid {
        violations.push(violation(
            &format!("{field}.values"),
            "grid search needs a list of values",
        ));
        return Err(violations);
    }
    let (Some(min), Some(max)) = (parameter.min, parameter.max) else {
        violations.push(violation(
            field,
            "needs values, or both min and max (random search)",
        ));
        return Err(violations);
    };
    if !min.is_finite() || !max.is_finite() {
        violations.push(violation(field, "min and max must be finite"));
    } else if min > max {
        violations.push(violation(
            &format!("{field}.min"),
            format!("must be <= max ({max})"),
        ));
    } else if parameter.log_scale && min <= 0.0 {
        violations.push(violation(
            &format!("{field}.min"),
            "must be > 0 with log_scale",
        ));
    } else if parameter.integer && min.ceil() > max.floor() {
        violations.push(violation(
            field,
            format!("there is no integer in [{min}, {max}]"),
        ));
    } else if parameter.integer && (min.abs() > 2f64.powi(53) || max.abs() > 2f64.powi(53)) {
        violations.push(violation(field, "integer ranges must be within +-2^53"));
    }
    if !violations.is_empty() {
        return Err(violations);
    }
    Ok(Domain::Range {
        min,
        max,
        log_scale: parameter.log_scale,
        integer: parameter.integer,
    })
}

/// Every combination of the value lists, the first parameter varying slowest.
fn grid(paths: &[&str], domains: &[Domain]) -> Result<Vec<TrialValues>, Vec<FieldViolation>> {
    let lists: Vec<&Vec<Value>> = domains
        .iter()
        .map(|domain| match domain {
            Domain::Choice(values) => values,
            Domain::Range { .. } => unreachable!("grid parameters have values"),
        })
        .collect();
    let count = lists
        .iter()
        .try_fold(1usize, |count, list| count.checked_mul(list.len()))
        .filter(|count| *count <= MAX_TRIALS);
    let Some(count) = count else {
        return Err(vec![violation(
            "spec.parameters",
            format!("the grid has more than {MAX_TRIALS} combinations"),
        )]);
    };
    let mut trials = Vec::with_capacity(count);
    for number in 0..count {
        let mut values = TrialValues::new();
        let mut rest = number;
        // Mixed-radix digits of the trial number, the last parameter the fastest digit.
        for (path, list) in paths.iter().zip(&lists).rev() {
            values.insert(path.to_string(), list[rest % list.len()].clone());
            rest /= list.len();
        }
        trials.push(values);
    }
    Ok(trials)
}

/// `num_trials` independent draws; parameters are drawn in the order they are listed.
fn random(paths: &[&str], domains: &[Domain], num_trials: u32, seed: u64) -> Vec<TrialValues> {
    let mut generator = SplitMix64::new(seed);
    (0..num_trials)
        .map(|_| {
            paths
                .iter()
                .zip(domains)
                .map(|(path, domain)| (path.to_string(), draw(&mut generator, domain)))
                .collect()
        })
        .collect()
}

fn draw(generator: &mut SplitMix64, domain: &Domain) -> Value {
    match domain {
        Domain::Choice(values) => values[generator.below(values.len() as u64) as usize].clone(),
        Domain::Range {
            min,
            max,
            log_scale: false,
            integer: true,
        } => {
            let (low, high) = (min.ceil() as i64, max.floor() as i64);
            let span = (high - low) as u64 + 1;
            Value::from(low + generator.below(span) as i64)
        }
        Domain::Range {
            min,
            max,
            log_scale,
            integer,
        } => {
            let unit = generator.unit();
            let value = if *log_scale {
                (min.ln() + unit * (max.ln() - min.ln())).exp()
            } else {
                min + unit * (max - min)
            };
            let value = value.clamp(*min, *max);
            if *integer {
                // Log-uniform integers: round the draw, staying inside the range.
                let rounded = value.round().clamp(min.ceil(), max.floor());
                Value::from(rounded as i64)
            } else {
                Value::from(value)
            }
        }
    }
}

/// SplitMix64 (Steele, Lea and Flood 2014): tiny, fast, and fully specified here.
#[derive(Debug, Clone)]
struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    fn new(seed: u64) -> SplitMix64 {
        SplitMix64 { state: seed }
    }

    fn next(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[0, bound)` (`bound` >= 1), by Lemire's multiply-shift (bias < 2^-64 per
    /// unit of bound, far below anything a sweep could notice).
    fn below(&mut self, bound: u64) -> u64 {
        ((u128::from(self.next()) * u128::from(bound)) >> 64) as u64
    }
}

/// The canonical JSON text of a trial value, as stored and as the API shows it.
pub fn value_text(value: &Value) -> String {
    serde_json::to_string(value).expect("a JSON value serializes")
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn choice(path: &str, values: &[&str]) -> SearchParameter {
        SearchParameter {
            path: path.into(),
            values: values.iter().map(|v| v.to_string()).collect(),
            ..Default::default()
        }
    }

    fn grid_spec(parameters: Vec<SearchParameter>) -> SweepSpec {
        SweepSpec {
            method: SearchMethod::Grid as i32,
            parameters,
            ..Default::default()
        }
    }

    fn messages(spec: &SweepSpec) -> Vec<String> {
        expand(spec)
            .unwrap_err()
            .iter()
            .map(ToString::to_string)
            .collect()
    }

    #[test]
    fn grid_is_the_product_with_the_first_parameter_slowest() {
        let spec = grid_spec(vec![
            choice("n_dynamics_tokens", &["1", "4", "8", "16"]),
            choice("lambda_pred", &["0", "0.1"]),
        ]);
        let trials = expand(&spec).unwrap();
        let pairs: Vec<(Value, Value)> = trials
            .iter()
            .map(|t| (t["n_dynamics_tokens"].clone(), t["lambda_pred"].clone()))
            .collect();
        let expected: Vec<(Value, Value)> = [1, 4, 8, 16]
            .iter()
            .flat_map(|n| [(json!(n), json!(0)), (json!(n), json!(0.1))])
            .collect();
        assert_eq!(pairs, expected);
    }

    #[test]
    fn values_are_json_or_strings() {
        let spec = grid_spec(vec![
            choice("model.world_model.null_actions", &["true", "false"]),
            choice("backbone_preset", &["tiny", "\"qwen3.5-0.8b\""]),
        ]);
        let trials = expand(&spec).unwrap();
        assert_eq!(trials.len(), 4);
        assert_eq!(trials[0]["model.world_model.null_actions"], json!(true));
        assert_eq!(trials[0]["backbone_preset"], json!("tiny"));
        assert_eq!(trials[1]["backbone_preset"], json!("qwen3.5-0.8b"));
        assert_eq!(
            value_text(&trials[1]["backbone_preset"]),
            "\"qwen3.5-0.8b\""
        );
    }

    #[test]
    fn random_search_is_seeded_and_stays_in_range() {
        let spec = SweepSpec {
            method: SearchMethod::Random as i32,
            num_trials: 200,
            seed: 7,
            parameters: vec![
                SearchParameter {
                    path: "lr_vlm".into(),
                    min: Some(1e-6),
                    max: Some(1e-3),
                    log_scale: true,
                    ..Default::default()
                },
                SearchParameter {
                    path: "n_dynamics_tokens".into(),
                    min: Some(1.0),
                    max: Some(16.0),
                    integer: true,
                    ..Default::default()
                },
                choice("geometry_enabled", &["true", "false"]),
            ],
            ..Default::default()
        };
        let trials = expand(&spec).unwrap();
        assert_eq!(trials.len(), 200);
        assert_eq!(trials, expand(&spec).unwrap(), "same seed, same trials");
        let other = expand(&SweepSpec {
            seed: 8,
            ..spec.clone()
        })
        .unwrap();
        assert_ne!(trials, other, "another seed draws other trials");
        let mut below_1e4 = 0;
        let mut tokens_seen = BTreeSet::new();
        let mut geometry_on = 0;
        for trial in &trials {
            let lr = trial["lr_vlm"].as_f64().unwrap();
            assert!((1e-6..=1e-3).contains(&lr), "{lr}");
            below_1e4 += usize::from(lr < 1e-4);
            let tokens = trial["n_dynamics_tokens"].as_i64().unwrap();
            assert!((1..=16).contains(&tokens), "{tokens}");
            tokens_seen.insert(tokens);
            geometry_on += usize::from(trial["geometry_enabled"] == json!(true));
        }
        // Log-uniform over three decades: two thirds of the draws fall below 1e-4.
        assert!(
            (110..160).contains(&below_1e4),
            "{below_1e4} of 200 below 1e-4"
        );
        assert_eq!(tokens_seen.len(), 16, "every integer in [1, 16] is drawn");
        assert!((70..130).contains(&geometry_on), "{geometry_on} of 200");
    }

    #[test]
    fn the_generator_is_splitmix64() {
        // Reference outputs of SplitMix64 seeded with 0 (Vigna's splitmix64.c).
        let mut generator = SplitMix64::new(0);
        assert_eq!(generator.next(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(generator.next(), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn bad_parameters_are_named() {
        let spec = SweepSpec {
            method: SearchMethod::Grid as i32,
            parameters: vec![
                choice("a..b", &["1"]),
                SearchParameter {
                    path: "lr_vlm".into(),
                    min: Some(0.1),
                    max: Some(0.2),
                    ..Default::default()
                },
                choice("lambda_geo", &["1", " "]),
                choice("lambda_geo", &["2"]),
            ],
            ..Default::default()
        };
        let found = messages(&spec);
        let expected = [
            "spec.parameters[0].path: path segment",
            "spec.parameters[1].values: grid search needs a list of values",
            "spec.parameters[2].values[1]: must not be empty",
            "spec.parameters[3].path: `lambda_geo` is listed twice",
        ];
        for want in expected {
            assert!(
                found.iter().any(|m| m.starts_with(want)),
                "{want:?} not in {found:#?}"
            );
        }
        assert_eq!(found.len(), expected.len(), "{found:#?}");
    }

    #[test]
    fn bad_ranges_and_counts_are_named() {
        let range = |min: f64, max: f64, log_scale: bool, integer: bool| SearchParameter {
            path: "x".into(),
            min: Some(min),
            max: Some(max),
            log_scale,
            integer,
            ..Default::default()
        };
        let spec = |parameter: SearchParameter, num_trials: u32| SweepSpec {
            method: SearchMethod::Random as i32,
            num_trials,
            parameters: vec![parameter],
            ..Default::default()
        };
        let cases = [
            (
                spec(range(2.0, 1.0, false, false), 4),
                "spec.parameters[0].min: must be <= max",
            ),
            (
                spec(range(0.0, 1.0, true, false), 4),
                "spec.parameters[0].min: must be > 0",
            ),
            (
                spec(range(0.2, 0.8, false, true), 4),
                "spec.parameters[0]: there is no integer",
            ),
            (
                spec(range(0.0, f64::INFINITY, false, false), 4),
                "spec.parameters[0]: min and max",
            ),
            (
                spec(range(0.0, 1.0, false, false), 0),
                "spec.num_trials: must be 1 to 1000",
            ),
            (
                spec(
                    SearchParameter {
                        path: "x".into(),
                        ..Default::default()
                    },
                    4,
                ),
                "spec.parameters[0]: needs values",
            ),
        ];
        for (spec, want) in cases {
            let found = messages(&spec);
            assert!(
                found.iter().any(|m| m.starts_with(want)),
                "{want:?} not in {found:#?}"
            );
        }
        let unspecified = SweepSpec {
            parameters: vec![choice("x", &["1"])],
            ..Default::default()
        };
        assert_eq!(
            messages(&unspecified),
            ["spec.method: must be grid or random"]
        );
    }

    #[test]
    fn a_grid_too_large_is_refused() {
        let values: Vec<String> = (0..11).map(|v| v.to_string()).collect();
        let values: Vec<&str> = values.iter().map(String::as_str).collect();
        let spec = grid_spec(vec![
            choice("a", &values),
            choice("b", &values),
            choice("c", &values),
        ]);
        assert_eq!(
            messages(&spec),
            ["spec.parameters: the grid has more than 1000 combinations"]
        );
    }
}
