//! Data parallelism is right: two `sgwam-trainer train` processes with batch b over the TCP
//! collective end with the parameters of one process with batch 2b (fp32 tolerance), with the
//! skip of a non-finite step decided on the host and on the device.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use sgwam_trainer::checkpoint::latest_valid;
use sgwam_trainer::train::StepExecution;
use tch::Tensor;

const STEPS: u64 = 3;

fn write_config(dir: &Path, batch_size: usize, execution: StepExecution) -> PathBuf {
    let mut config = sgwam_trainer::train::TrainConfig::demo();
    config.train.step_execution = execution;
    if execution != StepExecution::Host {
        // What a step decided on the device needs on a CPU.
        config.optim.adamw.implementation = sgwam_config::adamw::AdamWImplementation::Fused;
    }
    config.train.total_steps = STEPS;
    config.train.batch_size = batch_size;
    config.train.checkpoint_every = 0;
    config.optim.warmup_steps = 0;
    // Adam divides by |g|: gradients that are zero in exact arithmetic (attention key biases:
    // softmax ignores a shift shared by all logits) are ~1e-9 noise in floats, and Adam turns
    // that noise into full ±lr steps whatever the batch split. With eps = 1 the update is
    // ~lr·m, linear in the gradient, so parameters compare the averaged gradients themselves
    // (a sum instead of a mean, or a missing rank, would show as a 2x update).
    config.optim.adamw.eps = 1.0;
    config.optim.lr_vlm = 0.1;
    config.optim.lr_modules = 0.1;
    config.optim.lr_action_expert = 0.1;
    // One episode: every instruction is the same, so no batch is padded. Padding is exact in
    // arithmetic but changes the float summation order (explicit-mask attention kernels,
    // chunk alignment of the delta rule), which moves the parameters by ~4e-4 relative here
    // and would hide what this test measures: the collective. Padding has its own test.
    config.data = sgwam_trainer::train::config::DataConfig::Synthetic {
        episodes: 1,
        image_size: 32,
        seed: 2,
    };
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("config.yaml");
    std::fs::write(&path, serde_yaml::to_string(&config).unwrap()).unwrap();
    path
}

fn train(
    out: &Path,
    config: &Path,
    rank: usize,
    world_size: usize,
    port: u16,
) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_sgwam-trainer"))
        .args(["train", "--device", "cpu", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out)
        .args([
            "--rank",
            &rank.to_string(),
            "--world-size",
            &world_size.to_string(),
        ])
        .args(["--master-addr", &format!("127.0.0.1:{port}")])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

fn final_parameters(out: &Path) -> Vec<(String, Tensor)> {
    let checkpoint = latest_valid(&out.join("checkpoints"))
        .unwrap()
        .expect("a final checkpoint");
    assert_eq!(checkpoint.step, STEPS);
    checkpoint.tensors("online.safetensors").unwrap()
}

/// The parameters a run starts from (construction is deterministic by seed).
fn initial_parameters(config: &Path) -> Vec<(String, Tensor)> {
    let config = sgwam_trainer::train::TrainConfig::from_file(config).unwrap();
    let trainer = sgwam_trainer::train::Trainer::new(config, tch::Device::Cpu).unwrap();
    let mut named: Vec<(String, Tensor)> = trainer
        .policy
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.copy()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn two_processes_with_batch_b_match_one_with_batch_2b() {
    pair_matches_single(StepExecution::Host);
}

/// The same where the device decides the skip: the all-reduce sits inside the step that
/// reads nothing back, and each step is read after the next is queued.
#[test]
fn two_processes_deciding_on_the_device_match_one_with_batch_2b() {
    pair_matches_single(StepExecution::Device);
}

fn pair_matches_single(execution: StepExecution) {
    let root = std::env::temp_dir().join(format!("sgwam-dp-{execution:?}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let single_config = write_config(&root.join("single"), 4, execution);
    let pair_config = write_config(&root.join("pair"), 2, execution);

    let port = free_port();
    let mut single = train(&root.join("single"), &single_config, 0, 1, port);
    let rank0 = train(&root.join("pair"), &pair_config, 0, 2, port);
    let rank1 = train(&root.join("pair"), &pair_config, 1, 2, port);
    for mut child in [rank0, rank1] {
        assert!(child.wait().unwrap().success(), "a rank failed");
    }
    assert!(single.wait().unwrap().success());

    let initial = initial_parameters(&single_config);
    let expected = final_parameters(&root.join("single"));
    let actual = final_parameters(&root.join("pair"));
    assert_eq!(expected.len(), actual.len());
    let (mut diff_sq, mut update_sq) = (0f64, 0f64);
    let mut worst = (0f64, String::new());
    for (((name, e), (other, a)), (_, start)) in expected.iter().zip(&actual).zip(&initial) {
        assert_eq!(name, other);
        let update = e - start;
        let norm = update.norm().double_value(&[]);
        let diff = (a - e).norm().double_value(&[]);
        diff_sq += diff * diff;
        update_sq += norm * norm;
        if norm > 0.0 && diff / norm > worst.0 {
            worst = (diff / norm, name.clone());
        }
    }
    let relative = (diff_sq / update_sq).sqrt();
    println!(
        "{execution:?}: after {STEPS} steps: |Δθ(2 x batch 2) − Δθ(1 x batch 4)| / |Δθ| = \
         {relative:.3e} overall, worst tensor {:.3e} ({})",
        worst.0, worst.1
    );
    assert!(
        relative < 1e-4,
        "parameter updates differ by {relative:.3e}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
