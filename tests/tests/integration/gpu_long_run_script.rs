//! The one-call GPU scripts at toy scale on CPU, so each works the first time a machine
//! starts: `scripts/gpu-long-run.sh` writes both stores, calibrates, trains the small SG-WAM,
//! probes the final checkpoint at noise scales 0 and 1, evaluates it and its random-weight
//! floor, and packs everything; `scripts/gpu-ladder.sh` writes the ladder's store, trains a
//! rung from its committed config, evaluates it on every suite and packs the results.

use std::path::Path;
use std::process::Command;

use sgwam_tests::cluster::binary;

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|err| panic!("reading {}: {err}", path.display()));
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_long_run_script_trains_probes_evaluates_and_packs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let scratch = std::env::temp_dir().join(format!("sgwam-long-run-{}", std::process::id()));
    let (work, pack_to) = (scratch.join("work"), scratch.join("out"));
    std::fs::create_dir_all(&pack_to).unwrap();
    let bin = binary("sgwam-trainer").parent().unwrap().to_path_buf();
    // The script sizes its training to the time left, so the limit is generous: 180 s kept for
    // the probe, the evaluations and packing (at 110 s they were cut off while other tests
    // shared the 2 cores), and 30-40 s of training, of which a loaded VM's start-up and
    // calibration can take 20 (at 200 s in all, such a run had no time left to train).
    let status = Command::new(root.join("scripts/gpu-long-run.sh"))
        .args([bin.to_str().unwrap(), work.to_str().unwrap(), "230"])
        .envs([
            ("DEVICE", "cpu"),
            ("BATCH", "2"),
            ("EPISODES", "6"),
            ("HELD_EPISODES", "4"),
            ("CAL_STEPS", "2"),
            ("RESERVE_S", "180"),
            ("ROUND", "1"),
            ("MIN_STEPS", "2"),
            ("PROBE_BATCHES", "1"),
            ("EVAL_EPISODES", "1"),
            ("EVAL_MAX_STEPS", "2"),
            ("PACK_TO", pack_to.to_str().unwrap()),
        ])
        .status()
        .expect("running scripts/gpu-long-run.sh");
    assert!(
        status.success(),
        "the script failed; see {}",
        work.display()
    );

    // The final checkpoint, with the run's own config: the small SG-WAM on the store the
    // script wrote, for the calibrated number of steps.
    let checkpoints: Vec<_> = std::fs::read_dir(work.join("run/checkpoints"))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .collect();
    assert_eq!(checkpoints.len(), 1, "{checkpoints:?}");
    let checkpoint = &checkpoints[0];
    assert!(checkpoint.join("online.safetensors").exists());
    let config = json(&checkpoint.join("config.json"));
    assert_eq!(config["model"]["action_expert"]["width"], 128);
    assert_eq!(
        config["model"]["action_expert"]["tau_sampling"]["kind"],
        "beta"
    );
    assert_eq!(config["model"]["backbone"]["embedding_init_std"], 1.0);
    assert_eq!(config["data"]["url"], work.join("store").to_str().unwrap());
    let steps = config["train"]["total_steps"].as_u64().unwrap();
    assert!(steps >= 2, "{steps} steps");
    assert!(
        checkpoint.ends_with(format!("step-{steps:08}")),
        "{checkpoint:?}"
    );
    for scale in ["0", "1"] {
        let probe = json(&work.join(format!("probe-noise-{scale}.json")));
        assert_eq!(probe["chunk_error_by_dim"].as_array().unwrap().len(), 7);
    }
    for name in ["trained-noise-0", "random-noise-0"] {
        let eval = json(&work.join("eval").join(name).join("eval.json"));
        assert_eq!(eval["noise_scale"], 0.0, "{name}");
        assert_eq!(eval["random_weights"], name.starts_with("random"), "{name}");
        // 4 suites x 10 tasks x 1 episode.
        assert_eq!(eval["episodes"].as_array().unwrap().len(), 40, "{name}");
    }
    // The final pack replaces the one written after training.
    assert!(pack_to.join("long.tar.gz").exists());
    assert!(!pack_to.join("trained.tar.gz").exists());
    std::fs::remove_dir_all(&scratch).ok();
}

/// A scratch checkout for `scripts/gpu-ladder.sh`: it runs from a checkout's root, where the
/// rungs' configs are examples/ladder/, and packs into `pack_to`.
struct Ladder {
    root: &'static Path,
    scratch: std::path::PathBuf,
    pack_to: std::path::PathBuf,
    bin: std::path::PathBuf,
}

impl Ladder {
    fn new(name: &str) -> Self {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
        let scratch = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
        let pack_to = scratch.join("out");
        std::fs::create_dir_all(&pack_to).unwrap();
        std::os::unix::fs::symlink(root.join("examples"), scratch.join("examples")).unwrap();
        let bin = binary("sgwam-trainer").parent().unwrap().to_path_buf();
        Self {
            root,
            scratch,
            pack_to,
            bin,
        }
    }

    /// Runs the script at toy scale on the CPU (4 episodes, batch 4, one evaluation episode
    /// of 5 steps a suite) with `envs` on top; asserts it succeeds.
    fn run(&self, envs: &[(&str, &str)]) {
        self.run_within(600, envs);
    }

    /// [`Self::run`] with the script's time limit `limit_s`.
    fn run_within(&self, limit_s: u64, envs: &[(&str, &str)]) {
        let status = Command::new(self.root.join("scripts/gpu-ladder.sh"))
            .args([self.bin.to_str().unwrap(), &limit_s.to_string()])
            .current_dir(&self.scratch)
            .envs([
                ("DEVICE", "cpu"),
                ("EPISODES", "4"),
                ("SYNTH_THREADS", "2"),
                ("DATA_THREADS", "1"),
                ("SETS", "optim.warmup_steps=1 train.batch_size=4"),
                ("EVAL_EPISODES", "1"),
                ("EVAL_TASKS", "1"),
                ("EVAL_MAX_STEPS", "5"),
                ("PACK_TO", self.pack_to.to_str().unwrap()),
            ])
            .envs(envs.iter().copied())
            .status()
            .expect("running scripts/gpu-ladder.sh");
        assert!(
            status.success(),
            "the script failed; see {}",
            self.scratch.display()
        );
    }
}

/// The parts of `rung`'s packed weights in `pack_to`, in order.
fn weight_parts(pack_to: &Path, rung: &str) -> Vec<std::path::PathBuf> {
    let prefix = format!("weights-{rung}.tar.gz.part-");
    let mut parts: Vec<_> = std::fs::read_dir(pack_to)
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.to_str().unwrap().contains(&prefix))
        .collect();
    parts.sort();
    parts
}

#[test]
fn the_ladder_script_writes_the_store_trains_rungs_side_by_side_evaluates_every_suite_and_packs() {
    let ladder = Ladder::new("sgwam-ladder");
    let (scratch, pack_to) = (&ladder.scratch, &ladder.pack_to);
    ladder.run(&[
        // Each rung's steps from its entry, both trained and evaluated at once.
        ("RUNGS", "state_mlp:3 pixel_resnet:2"),
        ("SIDE_BY_SIDE", "1"),
        ("SYNTH_ARGS", "--perturbation 0.05"),
    ]);
    let work = scratch.join("runs/ladder");

    let manifest = std::fs::read_to_string(work.join("store/manifest.json")).unwrap();
    assert!(
        manifest.contains("--perturbation 0.05"),
        "SYNTH_ARGS reach synth"
    );
    for (kind, steps) in [("state_mlp", 3), ("pixel_resnet", 2)] {
        let runs: Vec<_> = std::fs::read_dir(&work)
            .unwrap()
            .map(|entry| entry.unwrap().path())
            .filter(|path| {
                let name = path.file_name().unwrap().to_str().unwrap();
                name.starts_with(kind) && path.join(format!("checkpoints/step-{steps:08}")).is_dir()
            })
            .collect();
        assert_eq!(runs.len(), 1, "one {kind} run of {steps} steps: {runs:?}");
        let run = runs[0].to_str().unwrap().to_owned();
        for suite in ["spatial", "object", "goal", "long"] {
            let path = format!("{run}-eval-{suite}/eval.json");
            let text = std::fs::read_to_string(&path).unwrap_or_else(|err| panic!("{path}: {err}"));
            let eval: serde_json::Value = serde_json::from_str(&text).unwrap();
            assert_eq!(eval["kind"], kind, "{path}");
            assert_eq!(eval["step"], steps, "{path}");
            assert_eq!(eval["episodes"].as_array().unwrap().len(), 1, "{path}");
            assert_eq!(eval["episodes"][0]["suite"], suite, "{path}");
        }
    }
    let packed = pack_to.join("ladder.tar.gz");
    assert!(packed.metadata().unwrap().len() > 0, "{}", packed.display());
    let _ = std::fs::remove_dir_all(scratch);
}

/// Two variants of one config side by side, each with its own overrides, evaluated on the
/// suites EVAL_SUITES names.
#[test]
fn the_ladder_script_compares_variants_of_one_rung_with_their_own_overrides() {
    let ladder = Ladder::new("sgwam-ladder-variants");
    let scratch = &ladder.scratch;
    ladder.run(&[
        (
            "RUNGS",
            "state_mlp:2:model.baseline.hidden=32 state_mlp:2:model.baseline.hidden=48,model.baseline.depth=2",
        ),
        ("SIDE_BY_SIDE", "1"),
        ("EVAL_SUITES", "spatial"),
    ]);
    let work = scratch.join("runs/ladder");
    let names: Vec<String> = std::fs::read_dir(&work)
        .unwrap()
        .map(|entry| entry.unwrap().file_name().into_string().unwrap())
        .collect();
    for (variant, hidden, depth) in [("state_mlp-v0-", 32, 3), ("state_mlp-v1-", 48, 2)] {
        let run = names
            .iter()
            .find(|name| name.starts_with(variant) && !name.contains('.') && !name.contains("eval"))
            .unwrap_or_else(|| panic!("no {variant} run in {names:?}"));
        let config: serde_json::Value = serde_yaml::from_str(
            &std::fs::read_to_string(work.join(run).join("config.yaml")).unwrap(),
        )
        .unwrap();
        assert_eq!(config["model"]["baseline"]["hidden"], hidden, "{run}");
        assert_eq!(config["model"]["baseline"]["depth"], depth, "{run}");
        assert!(
            work.join(format!("{run}-eval-spatial/eval.json")).is_file(),
            "{run}"
        );
        assert!(
            !work.join(format!("{run}-eval-goal")).exists(),
            "only EVAL_SUITES run"
        );
    }
    let _ = std::fs::remove_dir_all(scratch);
}

/// A rung trained over two calls, as a training longer than one machine call is: the first
/// trains two steps and packs the checkpoint in parts, the second continues in the same run
/// folder to four steps and evaluates.
#[test]
fn the_ladder_script_resumes_a_rung_in_a_later_call() {
    let ladder = Ladder::new("sgwam-ladder-resume");
    let (scratch, pack_to) = (&ladder.scratch, &ladder.pack_to);
    let call = |rungs: &str, extra: &[(&str, &str)]| {
        ladder.run(&[[("RUNGS", rungs), ("RESUME", "1")].as_slice(), extra].concat());
    };
    let run = scratch.join("runs/ladder/state_mlp");

    call("state_mlp:2", &[("NO_EVAL", "1"), ("PACK_WEIGHTS", "1")]);
    assert!(run.join("checkpoints/step-00000002").is_dir());
    assert!(
        !scratch.join("runs/ladder/state_mlp-eval-spatial").exists(),
        "NO_EVAL skips evaluation"
    );
    let parts = weight_parts(pack_to, "state_mlp");
    assert!(!parts.is_empty(), "the checkpoint is packed in parts");
    let joined = parts
        .iter()
        .flat_map(|part| std::fs::read(part).unwrap())
        .collect::<Vec<u8>>();
    let listing = Command::new("tar")
        .args(["-tz"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .and_then(|mut tar| {
            use std::io::Write;
            tar.stdin.take().unwrap().write_all(&joined)?;
            tar.wait_with_output()
        })
        .unwrap();
    let listing = String::from_utf8(listing.stdout).unwrap();
    assert!(
        listing.contains("state_mlp/checkpoints/step-00000002/"),
        "the parts hold the checkpoint: {listing}"
    );

    // The second call on a fresh machine: the run folder is gone, the packed parts are
    // carried back (the store here is kept; a fresh machine writes it again, the same).
    let carried = scratch.join("runs/carried");
    std::fs::create_dir_all(&carried).unwrap();
    for part in &parts {
        std::fs::copy(part, carried.join(part.file_name().unwrap())).unwrap();
    }
    std::fs::remove_dir_all(&run).unwrap();
    call("state_mlp:4", &[]);
    let log = std::fs::read_to_string(scratch.join("runs/ladder/state_mlp.txt")).unwrap();
    assert!(log.contains("(step 2)"), "the second call resumes: {log}");
    let script_log = std::fs::read_to_string(scratch.join("runs/ladder/log.txt")).unwrap();
    assert!(
        script_log.contains("unpacked the carried checkpoint step-00000002"),
        "{script_log}"
    );
    assert!(run.join("checkpoints/step-00000004").is_dir());
    let eval = std::fs::read_to_string(run.with_file_name("state_mlp-eval-goal").join("eval.json"))
        .unwrap();
    let eval: serde_json::Value = serde_json::from_str(&eval).unwrap();
    assert_eq!(eval["step"], 4);
    let _ = std::fs::remove_dir_all(scratch);
}

/// A rung with more steps than the call has time for stops training while the call can still
/// pack it: the script ends inside its limit with the last checkpoint's weights packed.
#[test]
fn the_ladder_script_stops_training_in_time_to_pack_the_weights() {
    let ladder = Ladder::new("sgwam-ladder-limit");
    let (scratch, pack_to) = (&ladder.scratch, &ladder.pack_to);
    let limit_s = 60;
    let started = std::time::Instant::now();
    ladder.run_within(
        limit_s,
        &[
            ("RUNGS", "state_mlp:10000000"),
            ("NO_EVAL", "1"),
            ("PACK_WEIGHTS", "1"),
            ("PACK_RESERVE_S", "20"),
            (
                "SETS",
                "optim.warmup_steps=1 train.batch_size=4 train.checkpoint_every=20",
            ),
        ],
    );
    let took = started.elapsed().as_secs();
    assert!(took < limit_s, "the script took {took} s of its {limit_s}");
    let log = std::fs::read_to_string(scratch.join("runs/ladder/log.txt")).unwrap();
    assert!(log.contains("training stopped"), "{log}");
    let parts = weight_parts(pack_to, "state_mlp");
    assert!(!parts.is_empty(), "the weights are packed: {log}");
    let _ = std::fs::remove_dir_all(scratch);
}
