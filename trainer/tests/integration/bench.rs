//! `sgwam-trainer bench` end to end on the CPU at toy scale: one JSON line per configuration
//! with its phases, FLOPs and the profiler's count of what a step runs, and the search for
//! the largest batch that runs.

use std::path::PathBuf;
use std::process::Command;

/// A fresh folder holding the demo config on two generated episodes with the fused AdamW,
/// which the step gated on the device needs (a CPU defaults to the per-parameter update).
fn toy_config(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("sgwam-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut config = sgwam_trainer::train::TrainConfig::demo();
    config.optim.adamw.implementation = sgwam_trainer::optim::adamw::AdamWImplementation::Fused;
    config.data = sgwam_trainer::train::config::DataConfig::Synthetic {
        episodes: 2,
        image_size: 32,
        seed: 1,
    };
    let config_path = dir.join("config.yaml");
    std::fs::write(&config_path, serde_yaml::to_string(&config).unwrap()).unwrap();
    (dir, config_path)
}

/// `sgwam-trainer bench` on the CPU in fp32 over `config` with `sizes` and `more` flags: its
/// JSON lines and its standard error.
fn bench_lines(
    dir: &std::path::Path,
    config: &std::path::Path,
    sizes: &[&str],
    more: &[&str],
) -> (Vec<serde_json::Value>, String) {
    let json_out = dir.join("bench.jsonl");
    let output = Command::new(env!("CARGO_BIN_EXE_sgwam-trainer"))
        .args(["bench", "--device", "cpu", "--precision", "fp32"])
        .args(sizes)
        .args(more)
        .arg("--config")
        .arg(config)
        .arg("--json-out")
        .arg(&json_out)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{stderr}");
    let text = std::fs::read_to_string(&json_out).unwrap();
    let lines = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (lines, stderr)
}

#[test]
fn the_bench_reports_phases_and_what_a_step_runs() {
    let (dir, config_path) = toy_config("cli");
    let (lines, stderr) = bench_lines(
        &dir,
        &config_path,
        &["--batch", "2", "--warmup", "1", "--steps", "1"],
        &["--largest-batch-up-to", "4", "--capture-model-step"],
    );
    assert_eq!(lines.len(), 2, "{lines:?}");
    let line = &lines[0];
    assert_eq!(line["batch"], 2);
    assert!(line["flops_per_step"].as_f64().unwrap() > 0.0, "{line}");
    // MFU against a rate this machine reached: between 0 and 1.
    assert!(
        line["matmul_ceiling_tflops"].as_f64().unwrap() > 0.0,
        "{line}"
    );
    let of_ceiling = line["mfu_of_matmul_ceiling"].as_f64().unwrap();
    assert!(of_ceiling > 0.0 && of_ceiling < 1.0, "{line}");
    for phase in ["data", "online_forward", "backward", "optimizer"] {
        assert!(
            line["phases_s"][phase].as_f64().unwrap() > 0.0,
            "{phase}: {line}"
        );
    }
    // A step of even the toy model calls thousands of operators; none run on a GPU here.
    let work = &line["work_per_step"];
    assert!(work["aten_ops"].as_i64().unwrap() > 1000, "{work}");
    assert_eq!(work["gpu_kernels"], 0, "{work}");
    assert!(stderr.contains("ATen operators"), "{stderr}");
    // The model-step capture is CUDA's; on the CPU its eager half, which must repeat itself
    // exactly after the same seed for the replay's comparison to hold.
    let captured = &line["model_step_graph"];
    let loss = captured["eager_loss"].as_f64().unwrap();
    assert!(loss.is_finite() && loss > 0.0, "{captured}");
    assert_eq!(
        captured["eager_repeat_loss"].as_f64(),
        Some(loss),
        "{captured}"
    );
    assert!(
        captured["eager_grad_norm"].as_f64().unwrap() > 0.0,
        "{captured}"
    );
    assert!(captured["replay_s"].is_null(), "{captured}");
    assert_eq!(captured["eager_step_skipped"], false, "{captured}");
    // The batch search: 2, then 4, the bound; both run on the CPU.
    let search = &lines[1];
    assert_eq!(search["bench"], "largest_batch", "{search}");
    assert_eq!(search["largest_batch"], 4, "{search}");
    assert!(search["first_failure"].is_null(), "{search}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The bench of a step decided on the device (what the GPU script's graph stage runs with
/// `cuda_graph`): no phases to time inside it, so its model step is the whole step, and its
/// losses are the steps' own.
#[test]
fn the_bench_times_a_step_decided_on_the_device_whole() {
    let (dir, config_path) = toy_config("device");
    let (lines, _) = bench_lines(
        &dir,
        &config_path,
        &["--batch", "2", "--warmup", "1", "--steps", "3"],
        &["--set", "train.step_execution=device"],
    );
    let line = &lines[0];
    assert_eq!(line["step_execution"], "device", "{line}");
    assert_eq!(line["captured_shapes"], 0, "{line}");
    assert_eq!(line["model_step_s"], line["step_s"], "{line}");
    let losses = line["losses"].as_array().unwrap();
    assert_eq!(losses.len(), 3, "{line}");
    assert!(
        losses
            .iter()
            .all(|l| l.as_f64().is_some_and(f64::is_finite)),
        "{line}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
