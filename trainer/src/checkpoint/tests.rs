//! Tests of the checkpoint store on real files, each under its own directory of the system
//! temporary directory.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::json;
use tch::{Device, Kind, Tensor};

use super::*;

/// A directory unique to one test and process, removed when the test ends.
struct TempRoot(PathBuf);

impl TempRoot {
    fn new(test: &str) -> Self {
        let path =
            std::env::temp_dir().join(format!("sgwam-checkpoint-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        Self(path)
    }

    /// The names in the root, sorted, hidden ones included.
    fn entries(&self) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(&self.0)
            .unwrap()
            .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }
}

impl Drop for TempRoot {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// fp32, bf16 and int64 tensors with HF-style names, including a scalar and a transposed
/// (non-contiguous) view, which the writer must make contiguous.
fn sample_tensors(seed: i64) -> Vec<(String, Tensor)> {
    tch::manual_seed(seed);
    let cpu = Device::Cpu;
    vec![
        (
            "vlm.model.language_model.layers.0.mlp.up_proj.weight".to_string(),
            Tensor::randn([4, 3], (Kind::Float, cpu)),
        ),
        (
            "vlm.model.language_model.embed_tokens.weight".to_string(),
            Tensor::randn([5, 2], (Kind::Float, cpu)).to_kind(Kind::BFloat16),
        ),
        (
            "action_head.bucket_ids".to_string(),
            Tensor::arange(6, (Kind::Int64, cpu)).reshape([2, 3]) - 3,
        ),
        (
            "action_head.scale".to_string(),
            Tensor::scalar_tensor(1.5, (Kind::Float, cpu)),
        ),
        (
            "action_head.proj.weight".to_string(),
            Tensor::randn([3, 2], (Kind::Float, cpu)).transpose(0, 1),
        ),
    ]
}

fn raw_bytes(tensor: &Tensor) -> Vec<u8> {
    let tensor = tensor.contiguous();
    let mut bytes = vec![0u8; tensor.numel() * tensor.kind().elt_size_in_bytes()];
    tensor.copy_data_u8(&mut bytes, tensor.numel());
    bytes
}

fn write_step(root: &Path, step: u64, tensors: &[(String, Tensor)]) -> PathBuf {
    write_checkpoint(
        root,
        step,
        &[("online.safetensors", tensors)],
        &[("trainer_state.json", json!({ "step": step, "seed": 7 }))],
    )
    .unwrap()
}

fn read_error(dir: &Path) -> String {
    let err = read_checkpoint(dir).unwrap_err().to_string();
    println!("{err}");
    err
}

#[test]
fn round_trip_is_bit_exact() {
    let root = TempRoot::new("round-trip");
    let online = sample_tensors(0);
    let ema = sample_tensors(1);
    let state = json!({ "step": 12, "scheduler_step": 12, "seed": 7, "cursor": [3, 4],
        "metrics": { "loss": 0.25 } });
    let config = json!({ "model": { "hidden_size": 64 }, "lr": 1e-4 });
    let dir = write_checkpoint(
        &root.0,
        12,
        &[("online.safetensors", &online), ("ema.safetensors", &ema)],
        &[
            ("trainer_state.json", state.clone()),
            ("config.json", config.clone()),
        ],
    )
    .unwrap();
    assert_eq!(dir, root.0.join("step-00000012"));
    assert_eq!(root.entries(), ["step-00000012"]);

    let checkpoint = read_checkpoint(&dir).unwrap();
    assert_eq!(checkpoint.step, 12);
    assert_eq!(
        checkpoint.manifest.format_version,
        CHECKPOINT_FORMAT_VERSION
    );
    let files: Vec<&String> = checkpoint.manifest.files.keys().collect();
    assert_eq!(
        files,
        [
            "config.json",
            "ema.safetensors",
            "online.safetensors",
            "trainer_state.json"
        ]
    );
    for (file, written) in [("online.safetensors", &online), ("ema.safetensors", &ema)] {
        let read = checkpoint.tensor_map(file).unwrap();
        assert_eq!(read.len(), written.len());
        for (name, tensor) in written {
            let loaded = &read[name];
            assert_eq!(loaded.kind(), tensor.kind(), "{name}");
            assert_eq!(loaded.size(), tensor.size(), "{name}");
            assert_eq!(raw_bytes(loaded), raw_bytes(tensor), "{name}");
        }
    }
    assert_eq!(checkpoint.json("trainer_state.json").unwrap(), state);
    assert_eq!(checkpoint.json("config.json").unwrap(), config);
    let err = checkpoint.json("notes.json").unwrap_err().to_string();
    assert!(
        err.contains("notes.json") && err.contains("not listed"),
        "{err}"
    );
}

#[test]
fn truncated_tensor_file_is_refused() {
    let root = TempRoot::new("truncated");
    let dir = write_step(&root.0, 1, &sample_tensors(0));
    let path = dir.join("online.safetensors");
    let len = std::fs::metadata(&path).unwrap().len();
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(len - 10).unwrap();
    let err = read_error(&dir);
    assert!(
        err.contains("online.safetensors") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn flipped_byte_is_refused_and_latest_valid_falls_back() {
    let root = TempRoot::new("corrupted");
    write_step(&root.0, 1, &sample_tensors(0));
    let dir = write_step(&root.0, 2, &sample_tensors(1));
    let path = dir.join("online.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    *bytes.last_mut().unwrap() ^= 0x01;
    std::fs::write(&path, bytes).unwrap();
    let err = read_error(&dir);
    assert!(
        err.contains("online.safetensors") && err.contains("corrupted"),
        "{err}"
    );
    assert_eq!(latest_valid(&root.0).unwrap().unwrap().step, 1);
}

#[test]
fn missing_manifest_makes_latest_valid_fall_back() {
    let root = TempRoot::new("no-manifest");
    write_step(&root.0, 1, &sample_tensors(0));
    // A crash before the manifest: all data files present, no commit record.
    let dir = write_step(&root.0, 2, &sample_tensors(1));
    std::fs::remove_file(dir.join(MANIFEST_FILE)).unwrap();
    let err = read_error(&dir);
    assert!(
        err.contains("incomplete") && err.contains(MANIFEST_FILE),
        "{err}"
    );
    let steps: Vec<u64> = list_checkpoints(&root.0)
        .unwrap()
        .into_iter()
        .map(|(step, _)| step)
        .collect();
    assert_eq!(steps, [1, 2]);
    let latest = latest_valid(&root.0).unwrap().unwrap();
    assert_eq!(latest.step, 1);
    assert_eq!(latest.json("trainer_state.json").unwrap()["step"], 1);
}

#[test]
fn leftover_temp_dirs_are_ignored_and_removable() {
    let root = TempRoot::new("leftovers");
    write_step(&root.0, 1, &sample_tensors(0));
    // A writer that never commits or cleans up: what a crash mid-write leaves.
    let mut crashed = CheckpointWriter::begin(&root.0, 2).unwrap();
    crashed
        .tensors("online.safetensors", &sample_tensors(1))
        .unwrap();
    std::mem::forget(crashed);
    std::fs::create_dir(root.0.join(".old-step-00000001-1-0")).unwrap();
    std::fs::create_dir(root.0.join("step-3")).unwrap();
    assert_eq!(root.entries().len(), 4);
    let listed: Vec<u64> = list_checkpoints(&root.0)
        .unwrap()
        .into_iter()
        .map(|(step, _)| step)
        .collect();
    assert_eq!(listed, [1]);
    assert_eq!(latest_valid(&root.0).unwrap().unwrap().step, 1);
    assert_eq!(remove_stale_temp_dirs(&root.0).unwrap().len(), 2);
    assert_eq!(root.entries(), ["step-00000001", "step-3"]);
}

#[test]
fn failed_write_leaves_nothing_behind() {
    let root = TempRoot::new("failed-write");
    let mut writer = CheckpointWriter::begin(&root.0, 5).unwrap();
    writer.json("config.json", &json!({})).unwrap();
    let duplicate = vec![
        (
            "a".to_string(),
            Tensor::zeros([1], (Kind::Float, Device::Cpu)),
        ),
        (
            "a".to_string(),
            Tensor::ones([1], (Kind::Float, Device::Cpu)),
        ),
    ];
    let err = writer
        .tensors("online.safetensors", &duplicate)
        .unwrap_err();
    assert!(err.to_string().contains("listed twice"), "{err}");
    for bad in ["../online.safetensors", "online.bin", MANIFEST_FILE] {
        assert!(writer.tensors(bad, &sample_tensors(0)).is_err(), "{bad}");
    }
    assert!(writer.json("config.json", &json!({})).is_err());
    drop(writer);
    assert!(root.entries().is_empty());
    assert_eq!(latest_valid(&root.0).unwrap().map(|c| c.step), None);
}

#[test]
fn rewriting_a_step_replaces_it() {
    let root = TempRoot::new("rewrite");
    write_step(&root.0, 3, &sample_tensors(0));
    let second = sample_tensors(1);
    let dir = write_step(&root.0, 3, &second);
    assert_eq!(root.entries(), ["step-00000003"]);
    let read = read_checkpoint(&dir)
        .unwrap()
        .tensor_map("online.safetensors")
        .unwrap();
    for (name, tensor) in &second {
        assert_eq!(raw_bytes(&read[name]), raw_bytes(tensor), "{name}");
    }
}

#[test]
fn unsupported_format_version_is_refused() {
    let root = TempRoot::new("version");
    let dir = write_step(&root.0, 4, &sample_tensors(0));
    let path = dir.join(MANIFEST_FILE);
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    manifest["format_version"] = json!(2);
    std::fs::write(&path, serde_json::to_vec(&manifest).unwrap()).unwrap();
    let err = read_error(&dir);
    assert!(
        err.contains("format_version 2") && err.contains("only format_version 1"),
        "{err}"
    );
}

#[test]
fn a_renamed_directory_is_refused() {
    let root = TempRoot::new("renamed");
    let dir = write_step(&root.0, 4, &sample_tensors(0));
    let renamed = root.0.join("step-00000005");
    std::fs::rename(&dir, &renamed).unwrap();
    let err = read_error(&renamed);
    assert!(
        err.contains("says step 4") && err.contains("step 5"),
        "{err}"
    );
}

/// The trainer's checkpoints are also for people: PyTorch must read them as written.
#[test]
fn pytorch_loads_our_safetensors() {
    let root = TempRoot::new("pytorch");
    let tensors = sample_tensors(0);
    let dir = write_step(&root.0, 1, &tensors);
    // Values travel as the hex of their f64 bytes: exact, whatever JSON does to floats.
    let script = "import json, struct, sys\n\
        from safetensors.torch import load_file\n\
        t = load_file(sys.argv[1])\n\
        f64 = lambda v: [struct.pack('<d', x).hex() for x in v.double().flatten().tolist()]\n\
        print(json.dumps({k: [list(v.shape), str(v.dtype), f64(v)] for k, v in t.items()}))";
    let python = concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv/bin/python");
    let output = Command::new(python)
        .args(["-c", script])
        .arg(dir.join("online.safetensors"))
        .output()
        .unwrap_or_else(|err| panic!("cannot run {python}: {err}"));
    assert!(
        output.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let loaded: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(loaded.len(), tensors.len());
    for (name, tensor) in &tensors {
        let expected_dtype = match tensor.kind() {
            Kind::Float => "torch.float32",
            Kind::BFloat16 => "torch.bfloat16",
            Kind::Int64 => "torch.int64",
            kind => panic!("unexpected kind {kind:?}"),
        };
        let values: Vec<String> = Vec::<f64>::try_from(tensor.to_kind(Kind::Double).flatten(0, -1))
            .unwrap()
            .iter()
            .map(|value| hex(&value.to_le_bytes()))
            .collect();
        assert_eq!(
            loaded[name],
            json!([tensor.size(), expected_dtype, values]),
            "{name}"
        );
    }
}

/// A root on a fresh in-memory object store, and the store's top for direct inspection.
fn remote_root() -> (CheckpointRoot, sgwam_dataset::StoreLocation) {
    let store = sgwam_dataset::StoreLocation::in_memory("memory://checkpoints");
    (CheckpointRoot::Remote(store.child("run")), store)
}

fn write_remote(
    root: &CheckpointRoot,
    step: u64,
    tensors: &[(String, Tensor)],
    loss: f64,
) -> String {
    let mut pending = root.begin(step).unwrap();
    pending.tensors("online.safetensors", tensors).unwrap();
    pending
        .json("trainer_state.json", &json!({ "step": step, "loss": loss }))
        .unwrap();
    pending.bytes("tokenizer.json", b"{\"model\": {}}").unwrap();
    pending.commit().unwrap()
}

#[test]
fn a_remote_round_trip_is_bit_exact_through_a_temporary_copy() {
    let (root, store) = remote_root();
    let online = sample_tensors(3);
    let url = write_remote(&root, 3, &online, 0.5);
    assert_eq!(url, "memory://checkpoints/run/step-00000003");
    assert_eq!(
        store.list("run").unwrap(),
        [
            "run/step-00000003/manifest.json",
            "run/step-00000003/online.safetensors",
            "run/step-00000003/tokenizer.json",
            "run/step-00000003/trainer_state.json",
        ]
    );
    assert_eq!(root.steps().unwrap(), [3]);
    // (`open_checkpoint` by URL needs a store a URL reaches: the S3 tests of tests/ use it.)
    let checkpoint = root.read(3).unwrap();
    assert_eq!(
        (checkpoint.step, checkpoint.location.as_str()),
        (3, url.as_str())
    );
    let read = checkpoint.tensor_map("online.safetensors").unwrap();
    for (name, tensor) in &online {
        assert_eq!(raw_bytes(&read[name]), raw_bytes(tensor), "{name}");
    }
    let tokenizer = checkpoint.file_path("tokenizer.json").unwrap();
    assert_eq!(std::fs::read(&tokenizer).unwrap(), b"{\"model\": {}}");
    let copy = checkpoint.dir.clone();
    let clone = checkpoint.clone();
    drop(checkpoint);
    assert!(copy.is_dir(), "a clone keeps the copy");
    drop(clone);
    assert!(
        !copy.exists(),
        "the temporary copy is removed with the checkpoint"
    );
}

#[test]
fn a_remote_step_without_its_manifest_is_absent_until_removed_as_stale() {
    let (root, store) = remote_root();
    write_remote(&root, 1, &sample_tensors(1), 1.0);
    write_remote(&root, 2, &sample_tensors(2), 1.0);
    // An upload that stopped before its manifest.
    store.delete("run/step-00000002/manifest.json").unwrap();
    assert_eq!(root.steps().unwrap(), [1]);
    assert_eq!(root.latest_valid().unwrap().unwrap().step, 1);
    let err = root.read(2).unwrap_err().to_string();
    assert!(
        err.contains("memory://checkpoints/run/step-00000002") && err.contains("no manifest.json"),
        "{err}"
    );
    assert_eq!(root.remove_stale().unwrap(), ["step-00000002"]);
    assert!(store.list("run/step-00000002").unwrap().is_empty());
    assert_eq!(root.steps().unwrap(), [1]);
}

#[test]
fn a_damaged_remote_checkpoint_is_refused_by_its_url_and_skipped() {
    let (root, store) = remote_root();
    write_remote(&root, 1, &sample_tensors(1), 1.0);
    write_remote(&root, 2, &sample_tensors(2), 1.0);
    let file = "run/step-00000002/online.safetensors";
    let mut bytes = store.get(file).unwrap().unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    store.put(file, bytes).unwrap();
    let err = root.read(2).unwrap_err().to_string();
    assert!(
        err.contains("memory://checkpoints/run/step-00000002")
            && err.contains("online.safetensors is corrupted"),
        "{err}"
    );
    assert_eq!(root.latest_valid().unwrap().unwrap().step, 1);
    store.delete(file).unwrap();
    let err = root.read(2).unwrap_err().to_string();
    assert!(
        err.contains("listed in the manifest but does not exist"),
        "{err}"
    );
}

#[test]
fn remote_retention_removes_whole_checkpoints_and_a_rewrite_replaces_one() {
    let (root, store) = remote_root();
    let policy = RetentionPolicy {
        keep_last: 2,
        keep_best: Some(KeepBest {
            metric: "loss".into(),
            goal: MetricGoal::Minimize,
            count: 1,
        }),
    };
    let loss_of = |step: u64| {
        let bytes = root.read_file(step, "trainer_state.json")?;
        serde_json::from_slice::<serde_json::Value>(&bytes).ok()?["loss"].as_f64()
    };
    let mut removed = Vec::new();
    for (step, loss) in [(1, 3.0), (2, 0.5), (3, 2.0), (4, 4.0), (5, 5.0)] {
        write_remote(&root, step, &sample_tensors(step as i64), loss);
        removed.extend(root.apply_retention(&policy, loss_of).unwrap());
    }
    assert_eq!(removed, [1, 3]);
    assert_eq!(root.steps().unwrap(), [2, 4, 5]);
    assert!(store.list("run/step-00000001").unwrap().is_empty());
    assert!(store.list("run/step-00000003").unwrap().is_empty());

    // A rewrite of step 5 with other contents and fewer files replaces it whole.
    let mut pending = root.begin(5).unwrap();
    let other = sample_tensors(50);
    pending.tensors("online.safetensors", &other).unwrap();
    pending.commit().unwrap();
    assert_eq!(
        store.list("run/step-00000005").unwrap(),
        [
            "run/step-00000005/manifest.json",
            "run/step-00000005/online.safetensors"
        ]
    );
    let read = root
        .read(5)
        .unwrap()
        .tensor_map("online.safetensors")
        .unwrap();
    for (name, tensor) in &other {
        assert_eq!(raw_bytes(&read[name]), raw_bytes(tensor), "{name}");
    }
}

#[test]
fn local_roots_and_urls_name_the_same_checkpoints() {
    let dir = TempRoot::new("local-root");
    let root = CheckpointRoot::open(&format!("file://{}", dir.0.display())).unwrap();
    let url = write_remote(&root, 7, &sample_tensors(7), 1.0);
    assert_eq!(url, format!("file://{}/step-00000007", dir.0.display()));
    assert_eq!(root.steps().unwrap(), [7]);
    assert_eq!(
        open_checkpoint(&url).unwrap().dir,
        dir.0.join("step-00000007")
    );
    let plain = CheckpointRoot::open(dir.0.to_str().unwrap()).unwrap();
    assert_eq!(plain.latest_valid().unwrap().unwrap().step, 7);
    assert_eq!(
        std::fs::read(plain.read(7).unwrap().file_path("tokenizer.json").unwrap()).unwrap(),
        b"{\"model\": {}}"
    );
}
