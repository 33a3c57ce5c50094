//! The replication spec (`examples/replication/ablations.yaml`): one base job, the grid sweeps
//! over it with a name for each trial, and which sweeps run by default; and the sweep files a
//! run submits, the spec's base with the run's settings laid over it.

use std::collections::BTreeSet;
use std::path::Path;

use anyhow::{Context, bail};
use serde::Deserialize;
use sgwam_proto::v1::{DeviceKind, JobSpec, SearchMethod, SweepSpec, TrainingConfig};

use crate::sweep_file::sweep_spec_from_value;

/// A trial's name in the tables.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// The trial's index in grid order (the first parameter varies slowest).
    pub trial: u32,
    pub name: String,
}

/// One sweep of the spec: a grid over the base job, every trial named.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecSweep {
    /// The sweep as submitted, without its base.
    pub sweep: SweepSpec,
    /// Every trial's name, in the tables' order.
    pub variants: Vec<Variant>,
}

/// A replication spec file.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplicationSpec {
    /// The job every trial starts from.
    pub base: JobSpec,
    pub sweeps: Vec<SpecSweep>,
    /// The sweeps run when the command names none.
    pub default_sweeps: Vec<String>,
    /// The variant whose architecture the random-weight floor takes.
    pub floor: Option<String>,
}

/// The file's keys, before the sweeps are read as sweep files.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SpecFile {
    base: JobSpec,
    #[serde(default)]
    objective_metric: String,
    #[serde(default, with = "sgwam_proto::serde_enum::metric_goal")]
    objective_goal: i32,
    default_sweeps: Vec<String>,
    #[serde(default)]
    floor: Option<String>,
    sweeps: Vec<serde_yaml::Value>,
}

/// Reads a replication spec; a wrong key is an error naming its path.
pub fn read_spec(path: &Path) -> anyhow::Result<ReplicationSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_spec(&text).with_context(|| format!("invalid replication spec {}", path.display()))
}

/// Parses replication-spec text and checks that every sweep is a grid whose trials are all
/// named once, that names are unique, and that the default sweeps and the floor exist.
pub fn parse_spec(text: &str) -> anyhow::Result<ReplicationSpec> {
    let file: SpecFile = serde_path_to_error::deserialize(serde_yaml::Deserializer::from_str(text))
        .map_err(|error| {
            let path = error.path().to_string();
            anyhow::anyhow!("{path}: {}", error.into_inner())
        })?;
    let mut sweeps = Vec::new();
    for (index, document) in file.sweeps.into_iter().enumerate() {
        let sweep = read_sweep(document, &file.objective_metric, file.objective_goal)
            .with_context(|| format!("sweeps[{index}]"))?;
        sweeps.push(sweep);
    }
    let spec = ReplicationSpec {
        base: file.base,
        sweeps,
        default_sweeps: file.default_sweeps,
        floor: file.floor,
    };
    check(&spec)?;
    Ok(spec)
}

/// One entry of `sweeps`: its `variants`, and the rest read as a sweep file.
fn read_sweep(
    mut document: serde_yaml::Value,
    objective_metric: &str,
    objective_goal: i32,
) -> anyhow::Result<SpecSweep> {
    let mapping = document
        .as_mapping_mut()
        .context("a sweep is a mapping of sweep-file keys and `variants`")?;
    let variants = mapping
        .remove("variants")
        .context("variants: every trial needs a name")?;
    let variants: Vec<Variant> = serde_yaml::from_value(variants).context("variants")?;
    if mapping.contains_key("base") {
        bail!("base: the spec's `base` is every sweep's base");
    }
    let mut sweep = sweep_spec_from_value(document)?;
    if sweep.objective_metric.is_empty() {
        sweep.objective_metric = objective_metric.to_string();
    }
    if sweep.objective_goal == 0 {
        sweep.objective_goal = objective_goal;
    }
    Ok(SpecSweep { sweep, variants })
}

/// The number of trials of a grid: the product of its parameters' value counts.
fn grid_size(sweep: &SweepSpec) -> usize {
    sweep
        .parameters
        .iter()
        .map(|parameter| parameter.values.len())
        .product()
}

fn check(spec: &ReplicationSpec) -> anyhow::Result<()> {
    let mut names = BTreeSet::new();
    let mut sweep_names = BTreeSet::new();
    for (index, entry) in spec.sweeps.iter().enumerate() {
        let sweep = &entry.sweep;
        let at = format!("sweeps[{index}] ({})", sweep.name);
        if sweep.name.is_empty() {
            bail!("sweeps[{index}].name: every sweep needs a name");
        }
        if !sweep_names.insert(sweep.name.clone()) {
            bail!("{at}.name: another sweep has this name");
        }
        if sweep.method != SearchMethod::Grid as i32 {
            bail!("{at}.method: must be grid (trials are named by their grid index)");
        }
        let size = grid_size(sweep);
        let mut trials: Vec<u32> = entry.variants.iter().map(|v| v.trial).collect();
        trials.sort_unstable();
        if trials != (0..size as u32).collect::<Vec<_>>() {
            bail!(
                "{at}.variants: name each of the grid's {size} trials (0..{size}) once, \
                 not {trials:?}"
            );
        }
        for variant in &entry.variants {
            if !names.insert(variant.name.clone()) {
                bail!("{at}.variants: `{}` names two trials", variant.name);
            }
        }
    }
    for name in &spec.default_sweeps {
        if !sweep_names.contains(name) {
            bail!("default_sweeps: no sweep is named `{name}`");
        }
    }
    if let Some(floor) = &spec.floor
        && !names.contains(floor)
    {
        bail!("floor: no trial is named `{floor}`");
    }
    Ok(())
}

/// What a run lays over the spec's base job.
#[derive(Debug, Clone)]
pub struct RunSettings {
    pub device: DeviceKind,
    pub dataset_url: String,
    pub teacher_cache_url: String,
    pub total_steps: u64,
    pub batch_size: u32,
    pub checkpoint_every: u64,
    /// `KEY=VALUE` trainer-config overrides, added to the base's.
    pub overrides: Vec<(String, String)>,
}

/// Warm-up of a run of `steps`: a twentieth, at least one step.
pub fn warmup_steps(steps: u64) -> u64 {
    (steps / 20).max(1)
}

/// The sweep `entry` as submitted: the spec's base with the run's settings, named after the
/// sweep.
pub fn resolve(spec: &ReplicationSpec, entry: &SpecSweep, run: &RunSettings) -> SweepSpec {
    let mut base = spec.base.clone();
    base.name = format!("{}-{}", spec.base.name, entry.sweep.name);
    base.device = run.device as i32;
    base.dataset_url = run.dataset_url.clone();
    base.teacher_cache_url = run.teacher_cache_url.clone();
    base.checkpoint_every = Some(run.checkpoint_every);
    let training = base.training.get_or_insert_with(TrainingConfig::default);
    training.total_steps = Some(run.total_steps);
    training.warmup_steps = Some(warmup_steps(run.total_steps));
    training.batch_size = Some(run.batch_size);
    for (key, value) in &run.overrides {
        base.overrides.insert(key.clone(), value.clone());
    }
    SweepSpec {
        base: Some(base),
        ..entry.sweep.clone()
    }
}

/// The spec's sweeps that `names` asks for (the defaults when empty), in the spec's order.
pub fn selected<'a>(
    spec: &'a ReplicationSpec,
    names: &[String],
) -> anyhow::Result<Vec<&'a SpecSweep>> {
    let wanted = if names.is_empty() {
        &spec.default_sweeps
    } else {
        names
    };
    for name in wanted {
        if !spec.sweeps.iter().any(|entry| &entry.sweep.name == name) {
            let known: Vec<&str> = spec.sweeps.iter().map(|e| e.sweep.name.as_str()).collect();
            bail!(
                "--sweeps: no sweep `{name}` in the spec (it has {})",
                known.join(", ")
            );
        }
    }
    Ok(spec
        .sweeps
        .iter()
        .filter(|entry| wanted.contains(&entry.sweep.name))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: &str = "\
base:
  name: replication
  training: {backbone_preset: tiny, n_dynamics_tokens: 8}
  overrides: {data.image_size: \"128\"}
objective_metric: loss/act
objective_goal: minimize
default_sweeps: [modules]
floor: SG-WAM
sweeps:
  - name: modules
    method: grid
    parameters:
      - {path: geometry_enabled, values: [false, true]}
      - {path: world_model_enabled, values: [false, true]}
    max_concurrent_trials: 4
    variants:
      - {trial: 3, name: SG-WAM}
      - {trial: 1, name: no geo}
      - {trial: 2, name: no WM}
      - {trial: 0, name: neither}
  - name: tokens
    method: grid
    objective_metric: loss/total
    parameters:
      - {path: n_dynamics_tokens, values: [1, 16]}
    variants:
      - {trial: 0, name: N_q=1}
      - {trial: 1, name: N_q=16}
";

    fn run() -> RunSettings {
        RunSettings {
            device: DeviceKind::Cuda,
            dataset_url: "/data/store".into(),
            teacher_cache_url: "/data/store/teacher-cache/ab".into(),
            total_steps: 100,
            batch_size: 16,
            checkpoint_every: 50,
            overrides: vec![("model.backbone.embedding_init_std".into(), "1.0".into())],
        }
    }

    #[test]
    fn the_spec_reads_its_sweeps_as_sweep_files_and_names_every_trial() {
        let spec = parse_spec(SPEC).unwrap();
        assert_eq!(spec.sweeps.len(), 2);
        let modules = &spec.sweeps[0];
        assert_eq!(modules.sweep.parameters[0].values, ["false", "true"]);
        assert_eq!(modules.variants[0].name, "SG-WAM");
        // The spec's objective, unless the sweep names its own.
        assert_eq!(modules.sweep.objective_metric, "loss/act");
        assert_eq!(spec.sweeps[1].sweep.objective_metric, "loss/total");
        assert_eq!(
            spec.sweeps[1].sweep.objective_goal,
            sgwam_proto::v1::MetricGoal::Minimize as i32
        );
    }

    #[test]
    fn a_run_lays_its_settings_over_the_base() {
        let spec = parse_spec(SPEC).unwrap();
        let sweep = resolve(&spec, &spec.sweeps[0], &run());
        let base = sweep.base.unwrap();
        assert_eq!(base.name, "replication-modules");
        assert_eq!(base.device, DeviceKind::Cuda as i32);
        assert_eq!(base.dataset_url, "/data/store");
        assert_eq!(base.checkpoint_every, Some(50));
        let training = base.training.unwrap();
        assert_eq!(training.total_steps, Some(100));
        assert_eq!(training.warmup_steps, Some(5));
        assert_eq!(training.batch_size, Some(16));
        assert_eq!(training.n_dynamics_tokens, Some(8));
        assert_eq!(base.overrides["data.image_size"], "128");
        assert_eq!(base.overrides["model.backbone.embedding_init_std"], "1.0");
        assert_eq!(sweep.max_concurrent_trials, 4);
        assert_eq!(warmup_steps(3), 1);
    }

    #[test]
    fn the_defaults_run_unless_sweeps_are_named() {
        let spec = parse_spec(SPEC).unwrap();
        let names = |list: &[&str]| -> Vec<String> {
            let list: Vec<String> = list.iter().map(|s| s.to_string()).collect();
            selected(&spec, &list)
                .unwrap()
                .iter()
                .map(|e| e.sweep.name.clone())
                .collect()
        };
        assert_eq!(names(&[]), ["modules"]);
        assert_eq!(names(&["tokens", "modules"]), ["modules", "tokens"]);
        let error = selected(&spec, &["token".to_string()]).unwrap_err();
        assert!(error.to_string().contains("no sweep `token`"), "{error}");
    }

    #[test]
    fn bad_specs_are_refused_with_their_path() {
        let error = |text: String| format!("{:#}", parse_spec(&text).unwrap_err());
        let unnamed = SPEC.replace("      - {trial: 0, name: neither}\n", "");
        assert!(error(unnamed).contains("sweeps[0] (modules).variants: name each of the grid's 4"),);
        let twice = SPEC.replace("name: N_q=16", "name: SG-WAM");
        assert!(error(twice).contains("`SG-WAM` names two trials"));
        let typo = SPEC.replace("max_concurrent_trials: 4", "max_concurent_trials: 4");
        let message = error(typo);
        assert!(
            message.contains("sweeps[0]") && message.contains("max_concurent_trials"),
            "{message}"
        );
        let floor = SPEC.replace("floor: SG-WAM", "floor: SGWAM");
        assert!(error(floor).contains("floor: no trial is named `SGWAM`"));
        let base_key = SPEC.replace("base:\n  name", "base:\n  nme");
        assert!(error(base_key).starts_with("base"), "{}", SPEC);
    }

    /// The name of the trial with `values`, as the committed spec's sweeps name them.
    fn expected_name(sweep: &str, values: &serde_json::Value) -> String {
        let flag = |path: &str| values[path].as_bool().unwrap();
        match sweep {
            "modules" => match (flag("geometry_enabled"), flag("world_model_enabled")) {
                (true, true) => "SG-WAM",
                (false, true) => "no geo",
                (true, false) => "no WM",
                (false, false) => "neither",
            }
            .to_string(),
            "tokens" => format!("N_q={}", values["n_dynamics_tokens"]),
            "null_action" => "null-action".to_string(),
            "conditioning" => format!(
                "emb {:?}, depth {}, {}",
                values["model.backbone.embedding_init_std"]
                    .as_f64()
                    .unwrap(),
                values["model.action_expert.depth"],
                if flag("model.action_expert.interleave_self_attention") {
                    "interleaved"
                } else {
                    "all cross"
                }
            ),
            other => panic!("unknown sweep {other}"),
        }
    }

    #[test]
    fn the_committed_spec_names_each_trial_by_what_the_coordinator_expands_it_to() {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/replication/ablations.yaml");
        let spec = read_spec(&path).unwrap();
        let all: Vec<&str> = spec.sweeps.iter().map(|e| e.sweep.name.as_str()).collect();
        assert_eq!(all, ["modules", "tokens", "null_action", "conditioning"]);
        assert_eq!(spec.default_sweeps, ["modules", "tokens", "null_action"]);
        let run = RunSettings {
            device: DeviceKind::Cpu,
            overrides: Vec::new(),
            ..run()
        };
        for entry in &spec.sweeps {
            let sweep = resolve(&spec, entry, &run);
            // The coordinator's own checks and grid expansion, in trial-index order.
            let trials = sgwam_coordinator::sweep::validate_sweep_spec(&sweep)
                .unwrap_or_else(|error| panic!("{}: {error}", entry.sweep.name));
            assert_eq!(trials.len(), entry.variants.len(), "{}", entry.sweep.name);
            for variant in &entry.variants {
                let values = serde_json::to_value(&trials[variant.trial as usize]).unwrap();
                assert_eq!(
                    variant.name,
                    expected_name(&entry.sweep.name, &values),
                    "{values}"
                );
            }
        }
    }
}
