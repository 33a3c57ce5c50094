//! `scripts/replicate-ablations.sh` (`sgwam replicate` on examples/replication/ablations.yaml,
//! then the tables) end to end at toy scale: the real coordinator and two CPU workers run its
//! three default sweeps (module ablation, token count, null-action), every trial is probed on a
//! held-out store, evaluated closed loop with a random-weight floor, and `replication.md`
//! tabulates them.
//!
//! Checked against what the trials really did: every trial succeeded at the step budget, the
//! switched-off modules report no loss (no `loss/geo` without geometry, no `loss/pred`
//! without the world model), each final checkpoint exists, every probe scored the requested
//! batches under all three conditions, and every evaluation ran the requested episodes on all
//! four suites.

use std::path::Path;
use std::process::Command;

use sgwam_tests::cluster::binary;

/// The config a trial's worker resolved, as its checkpoint recorded it.
fn trial_config(checkpoint: &str) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(Path::new(checkpoint).join("config.json")).unwrap(),
    )
    .unwrap()
}

/// `variants.tsv` of a run: name, job id and final checkpoint of every trial.
fn variant_rows(out: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(out.join("variants.tsv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split('\t').map(str::to_owned).collect())
        .collect()
}

/// Runs the script at toy scale on 2 CPU workers with `env` added; panics if it fails.
fn replicate(out: &Path, env: &[(&str, &str)]) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let bin = binary("sgwam-coordinator").parent().unwrap().to_path_buf();
    let status = Command::new(root.join("scripts/replicate-ablations.sh"))
        .arg(out)
        .envs([
            ("BIN", bin.to_str().unwrap()),
            ("DEVICE", "cpu"),
            ("STEPS", "3"),
            ("BATCH", "2"),
            ("WORKERS", "2"),
            ("THREADS", "1"),
            ("EPISODES", "8"),
        ])
        .envs(env.iter().copied())
        .status()
        .expect("running scripts/replicate-ablations.sh");
    assert!(status.success(), "the script failed; see {}", out.display());
}

const VARIANTS: [&str; 8] = [
    "SG-WAM",
    "no geo",
    "no WM",
    "neither",
    "N_q=1",
    "N_q=4",
    "N_q=16",
    "null-action",
];

#[test]
fn the_replication_script_trains_evaluates_and_tabulates_every_variant() {
    let out = std::env::temp_dir().join(format!("sgwam-replication-{}", std::process::id()));
    replicate(
        &out,
        &[
            ("EVAL_EPISODES", "2"),
            ("EVAL_TASKS", "1"),
            ("EVAL_MAX_STEPS", "6"),
            ("EVAL_JOBS", "2"),
            ("PROBE_EPISODES", "4"),
            ("PROBE_BATCHES", "2"),
            ("PROBE_JOBS", "2"),
            ("OVERRIDES", "model.backbone.embedding_init_std=1.0"),
        ],
    );

    let rows = variant_rows(&out);
    let names: Vec<&str> = rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(names, VARIANTS);
    // The run's summary: every sweep completed with every trial succeeded, and the variants
    // under their spec names with the checkpoints of variants.tsv.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("replicate.json")).unwrap())
            .unwrap();
    let sweeps: Vec<(&str, &str, &str)> = summary["sweeps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["name"].as_str().unwrap(),
                s["state"].as_str().unwrap(),
                s["outcome"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        sweeps,
        [
            ("modules", "completed", "succeeded"),
            ("tokens", "completed", "succeeded"),
            ("null_action", "completed", "succeeded"),
        ]
    );
    assert!(summary["training_seconds"].as_f64().unwrap() > 0.0);
    for (variant, row) in summary["variants"].as_array().unwrap().iter().zip(&rows) {
        assert_eq!(variant["name"], row[0].as_str());
        assert_eq!(variant["job_id"], row[1].as_str());
        assert_eq!(variant["checkpoint"], row[2].as_str());
        assert_eq!(variant["state"], "succeeded");
    }
    for row in &rows {
        assert!(
            row[2].ends_with("step-00000003")
                && Path::new(&row[2]).join("online.safetensors").exists(),
            "{row:?}"
        );
        let eval: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("eval").join(&row[0]).join("eval.json")).unwrap(),
        )
        .unwrap();
        // 4 suites x 1 task x 2 episodes, chunks sampled as the paper does (scale 1).
        assert_eq!(eval["episodes"].as_array().unwrap().len(), 8, "{}", row[0]);
        assert_eq!(eval["noise_scale"], 1.0, "{}", row[0]);
        let probe: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("probe").join(format!("{}.json", row[0]))).unwrap(),
        )
        .unwrap();
        // 2 batches of BATCH = 2 samples, each scored as recorded and with either swap.
        assert_eq!(
            (probe["batches"].as_u64(), probe["samples"].as_u64()),
            (Some(2), Some(4))
        );
        let swaps: Vec<&str> = probe["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["swap"].as_str().unwrap())
            .collect();
        assert_eq!(swaps, ["none", "images", "instruction"], "{}", row[0]);
        // OVERRIDES reached every trial's resolved config.
        let config = trial_config(&row[2]);
        assert_eq!(
            config["model"]["backbone"]["embedding_init_std"], 1.0,
            "{}",
            row[0]
        );
    }
    assert!(out.join("eval/random/eval.json").exists());

    let table = std::fs::read_to_string(out.join("replication.md")).unwrap();
    // Two rate tables (success, then grasped a goal object), the loss table, the probe table.
    assert!(table.find("Success rate").unwrap() < table.find("Grasped").unwrap());
    assert!(table.find("Grasped").unwrap() < table.find("What the action loss reads").unwrap());
    let rows_of = |name: &str| -> Vec<&str> {
        table
            .lines()
            .filter(|l| l.starts_with(&format!("| {name} | ")))
            .collect()
    };
    for name in VARIANTS {
        let rows = rows_of(name);
        assert_eq!(rows.len(), 4, "{name}:\n{table}");
        for rate_row in &rows[..2] {
            assert_eq!(rate_row.matches("(n=2)").count(), 4, "{rate_row}");
            assert!(rate_row.contains("(n=8)"), "{rate_row}");
        }
    }
    assert_eq!(rows_of("SG-WAM, random weights").len(), 2, "{table}");
    // The loss table: every trial succeeded at 3 steps, with exactly its modules' losses.
    for name in VARIANTS {
        let loss_row: Vec<&str> = rows_of(name)[2].split('|').map(str::trim).collect();
        // ["", name, job, state, steps, act, geo, pred, ""]
        assert_eq!(loss_row[3], "succeeded", "{loss_row:?}");
        assert_eq!(loss_row[4], "3", "{loss_row:?}");
        assert_ne!(loss_row[5], "-", "{loss_row:?}");
        let geo = !matches!(name, "no geo" | "neither");
        let wm = !matches!(name, "no WM" | "neither");
        assert_eq!(loss_row[6] != "-", geo, "{loss_row:?}");
        assert_eq!(loss_row[7] != "-", wm, "{loss_row:?}");
        // The probe row: the held-out loss, both paired changes, the sampled chunk's error and
        // the constant chunk's, all measured.
        let probe_row: Vec<&str> = rows_of(name)[3].split('|').map(str::trim).collect();
        assert_eq!(probe_row.len(), 8, "{probe_row:?}");
        for cell in &probe_row[2..7] {
            let (value, stderr) = cell.split_once(" ± ").expect("mean ± standard error");
            assert!(value.parse::<f64>().unwrap().is_finite(), "{probe_row:?}");
            assert!(stderr.parse::<f64>().unwrap() >= 0.0, "{probe_row:?}");
        }
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn the_conditioning_sweep_reuses_a_store_and_sets_its_grid_in_every_trial() {
    let first =
        std::env::temp_dir().join(format!("sgwam-replication-store-{}", std::process::id()));
    // Without the module sweep the floor takes the first trial's architecture.
    replicate(
        &first,
        &[
            ("SWEEPS", "null_action"),
            ("PROBE", "0"),
            ("EVAL_EPISODES", "1"),
            ("EVAL_TASKS", "1"),
            ("EVAL_MAX_STEPS", "2"),
            ("NOISE_SCALE", "0"),
        ],
    );
    // NOISE_SCALE reaches every evaluation, the floor's too.
    for name in ["null-action", "random"] {
        let path = first.join("eval").join(name).join("eval.json");
        assert!(path.exists(), "no evaluation of {name}");
        let eval: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(eval["noise_scale"], 0.0, "{name}");
        assert_eq!(eval["random_weights"], name == "random", "{name}");
    }
    let store = first.join("store");
    let out = std::env::temp_dir().join(format!("sgwam-conditioning-{}", std::process::id()));
    replicate(
        &out,
        &[
            ("SWEEPS", "conditioning"),
            ("STORE", store.to_str().unwrap()),
            ("PROBE", "0"),
            ("EVAL", "0"),
        ],
    );
    assert!(!out.join("store").exists(), "the store was written again");
    let rows = variant_rows(&out);
    assert_eq!(rows.len(), 8, "{rows:?}");
    let mut seen = Vec::new();
    for row in &rows {
        let config = trial_config(&row[2]);
        assert_eq!(config["data"]["url"], store.to_str().unwrap(), "{}", row[0]);
        let model = &config["model"];
        let std = model["backbone"]["embedding_init_std"].as_f64().unwrap();
        let depth = model["action_expert"]["depth"].as_i64().unwrap();
        let interleaved = model["action_expert"]["interleave_self_attention"]
            .as_bool()
            .unwrap();
        let attention = if interleaved {
            "interleaved"
        } else {
            "all cross"
        };
        // The trial's name says what its config is.
        assert_eq!(row[0], format!("emb {std:?}, depth {depth}, {attention}"));
        seen.push((std.to_string(), depth, interleaved));
    }
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 8, "every grid point once: {seen:?}");
    std::fs::remove_dir_all(&first).ok();
    std::fs::remove_dir_all(&out).ok();
}
