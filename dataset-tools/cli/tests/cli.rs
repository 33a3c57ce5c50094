//! The `sgwam-dataset` binary: synth, inspect, stats and validate on a real store, and the
//! LIBERO import of its default build.

#[path = "../../tests/integration/common/mod.rs"]
mod common;

use std::process::Command;

use common::{python_fixtures, temp_path};

fn cli(args: &[&str]) -> (bool, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_sgwam-dataset"))
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output.status.success(), text)
}

#[test]
fn synth_inspect_stats_validate_and_a_damaged_shard() {
    let path = temp_path("cli");
    let url = path.to_str().unwrap();
    let (ok, text) = cli(&[
        "synth",
        "--out",
        url,
        "--episodes",
        "4",
        "--suite",
        "goal,long",
        "--image-size",
        "32",
        "--seed",
        "3",
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("4 episodes"), "{text}");

    let (ok, text) = cli(&["inspect", url]);
    assert!(ok, "{text}");
    assert!(
        text.contains("format         v1") && text.contains("put the red block on the plate"),
        "{text}"
    );
    let dump = temp_path("cli-dump");
    let (ok, text) = cli(&[
        "inspect",
        url,
        "--episode",
        "1",
        "--frame",
        "2",
        "--dump",
        dump.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(dump.join("episode1-frame2-main.png").exists());

    let (ok, text) = cli(&["stats", url]);
    assert!(ok, "{text}");
    assert!(text.contains("action (") && text.contains("q99"), "{text}");
    let (ok, text) = cli(&["stats", url, "--json"]);
    assert!(ok);
    let stats: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(stats["action"]["mean"].as_array().unwrap().len(), 7);

    let (ok, text) = cli(&["validate", url, "--decode"]);
    assert!(ok, "{text}");
    assert!(text.contains("0 damaged shard(s)"), "{text}");

    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path.join("manifest.json")).unwrap()).unwrap();
    let shard = manifest["shards"][0]["path"].as_str().unwrap().to_owned();
    let mut bytes = std::fs::read(path.join(&shard)).unwrap();
    bytes[100] ^= 0xFF;
    std::fs::write(path.join(&shard), bytes).unwrap();
    let (ok, text) = cli(&["validate", url]);
    assert!(!ok, "validate must fail on a damaged shard");
    assert!(
        text.contains(&format!("damaged: {shard}")) && text.contains("1 damaged shard(s)"),
        "{text}"
    );

    let (ok, text) = cli(&["synth", "--out", url, "--episodes", "1"]);
    assert!(!ok && text.contains("already exists"), "{text}");
}

#[test]
fn synth_json_names_the_store_and_its_geometry_teacher_cache() {
    let path = temp_path("cli-json");
    let url = path.to_str().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_sgwam-dataset"))
        .args(["synth", "--out", url, "--episodes", "2", "--suite", "goal"])
        .args(["--image-size", "32", "--geometry-teacher", "8", "--json"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let document: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(document["store"], url);
    assert_eq!(document["episodes"], 2);
    assert!(document["frames"].as_u64().unwrap() > 0, "{document}");
    let cache = document["teacher_cache"].as_str().unwrap();
    assert!(
        cache.starts_with(&format!("{url}/teacher-cache/")),
        "{cache}"
    );
    assert!(std::path::Path::new(cache).join("cache.json").exists());
}

#[test]
fn teacher_init_and_teacher_cache_build_resume_and_replace_a_cache() {
    let root = temp_path("cli-teacher");
    let store = root.join("store");
    let url = store.to_str().unwrap();
    let (ok, text) = cli(&[
        "synth",
        "--out",
        url,
        "--episodes",
        "1",
        "--image-size",
        "32",
        "--suite",
        "goal",
    ]);
    assert!(ok, "{text}");
    let teacher_a = root.join("teacher-a");
    let teacher_b = root.join("teacher-b");
    for (dir, seed) in [(&teacher_a, "0"), (&teacher_b, "1")] {
        let (ok, text) = cli(&[
            "teacher-init",
            "--out",
            dir.to_str().unwrap(),
            "--preset",
            "tiny-224",
            "--seed",
            seed,
        ]);
        assert!(ok, "{text}");
        assert!(text.contains("random-weight VGGT teacher"), "{text}");
    }
    let config = std::fs::read_to_string(teacher_a.join("config.json")).unwrap();
    assert!(config.contains("RANDOM weights"), "{config}");

    let build = |teacher: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "teacher-cache",
            "--store",
            url,
            "--teacher",
            teacher.to_str().unwrap(),
            "--device",
            "cpu",
            "--batch-size",
            "8",
        ];
        args.extend_from_slice(extra);
        cli(&args)
    };
    let (ok, text) = build(&teacher_a, &[]);
    assert!(ok, "{text}");
    assert!(
        text.contains("RANDOM weights") && text.contains("computed"),
        "{text}"
    );
    let cache_url = text
        .lines()
        .find_map(|l| l.strip_prefix("teacher cache: "))
        .and_then(|rest| rest.split(" (").next())
        .unwrap()
        .to_owned();
    assert!(
        cache_url.starts_with(&format!("{url}/teacher-cache/")),
        "{cache_url}"
    );
    assert!(std::path::Path::new(&cache_url).join("cache.json").exists());

    let (ok, text) = build(&teacher_a, &[]);
    assert!(ok && text.contains("already complete"), "{text}");

    // Another teacher into the same directory replaces the stale features.
    let (ok, text) = build(&teacher_b, &["--out", &cache_url]);
    assert!(ok, "{text}");
    assert!(
        text.contains("replaced a stale cache") && text.contains("teacher"),
        "{text}"
    );

    let (ok, text) = build(&root.join("no-teacher"), &[]);
    assert!(!ok && text.contains("no-teacher"), "{text}");
}

/// The default build imports LIBERO's HDF5 (Debian's libhdf5, installed by the set-up): a
/// file written by h5py in the public layout becomes a store that validates.
#[test]
fn the_default_build_imports_libero_hdf5() {
    let fixtures = python_fixtures("make_libero_hdf5.py", "cli-libero-fixtures");
    let store = temp_path("cli-libero-store");
    let url = store.to_str().unwrap();
    let input = fixtures.join("original");
    let (ok, text) = cli(&["import-libero", input.to_str().unwrap(), "--out", url]);
    assert!(ok, "{text}");
    assert!(text.contains("2 episodes, 10 frames, 1 tasks"), "{text}");
    let (ok, text) = cli(&["validate", url]);
    assert!(ok, "{text}");
    let (ok, text) = cli(&["inspect", url]);
    assert!(ok && text.contains("turn on the stove"), "{text}");
}
