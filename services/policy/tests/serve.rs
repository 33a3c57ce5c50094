//! PolicyService end to end: a tiny policy trained for two steps, served on a loopback
//! port, answering concurrent clients in shared forward passes with what the local policy
//! predicts, and naming the field of a malformed request; and the evaluation CLI's report.

use std::path::PathBuf;
use std::time::Duration;

use sgwam_policy::batcher::{self, BatchingConfig};
use sgwam_policy::service::{PolicyDescription, PolicyServiceImpl, serve};
use sgwam_proto::v1::policy_service_client::PolicyServiceClient;
use sgwam_proto::v1::{GetPolicyInfoRequest, InferRequest, RgbImage};
use sgwam_trainer::checkpoint::CheckpointRoot;
use sgwam_trainer::serving::{PolicyInput, ServedPolicy};
use sgwam_trainer::train::{MemorySink, NoHooks, TrainConfig, Trainer};
use tch::Device;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The demo's tiny SG-WAM trained for two steps, checkpointed at step 2.
fn tiny_checkpoint(root: &std::path::Path) -> PathBuf {
    let mut config = TrainConfig::default();
    config.train.total_steps = 2;
    config.train.checkpoint_every = 2;
    config.train.batch_size = 2;
    config.optim.warmup_steps = 1;
    let mut trainer = Trainer::new(config, Device::Cpu).unwrap();
    trainer
        .run(
            &mut MemorySink::default(),
            Some(&CheckpointRoot::local(root)),
            &mut NoHooks,
        )
        .unwrap();
    root.join("step-00000002")
}

/// A deterministic 2-view observation, different for each `k`.
fn observation(k: u8) -> (Vec<RgbImage>, String) {
    let image = |side: u32, salt: u8| RgbImage {
        height: side,
        width: side,
        rgb: (0..side * side * 3)
            .map(|i| {
                (i as u8)
                    .wrapping_mul(31)
                    .wrapping_add(k.wrapping_mul(salt))
            })
            .collect(),
    };
    (
        vec![image(40, 7), image(40, 13)],
        format!("put the red block in the bowl {k}"),
    )
}

fn local_input(images: &[RgbImage], instruction: &str) -> PolicyInput {
    PolicyInput {
        images: images
            .iter()
            .map(|i| sgwam_dataset::RgbImage {
                height: i.height,
                width: i.width,
                data: i.rgb.clone(),
            })
            .collect(),
        instruction: instruction.to_string(),
        state: Vec::new(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_share_forward_passes_and_match_the_local_policy() {
    let root = scratch("serve");
    let checkpoint = tiny_checkpoint(&root);
    // A second copy of the same policy gives the expected chunks. The flow-matching noise
    // comes from libtorch's process-wide generator, so values are compared for a lone
    // request with the seed set right before it; batched answers are checked for shape.
    let policy = ServedPolicy::load(checkpoint.to_str().unwrap(), Device::Cpu, None).unwrap();
    let description = PolicyDescription {
        checkpoint: checkpoint.display().to_string(),
        step: policy.info.step,
        horizon: policy.horizon() as u32,
        action_dim: policy.action_dim() as u32,
        integration_steps: policy.integration_steps() as u32,
        device: "cpu".into(),
    };
    assert_eq!(description.step, 2);
    let (handle, _thread) = batcher::spawn(
        policy,
        BatchingConfig {
            max_batch: 8,
            window: Duration::from_millis(300),
        },
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(serve(
        PolicyServiceImpl::new(handle, description),
        listener,
        async {
            let _ = stopped.await;
        },
    ));
    let url = format!("http://{address}");
    let mut client = loop {
        match PolicyServiceClient::connect(url.clone()).await {
            Ok(client) => break client,
            Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    };

    // Four clients at once: the 300 ms window gathers them into one pass.
    let requests: Vec<_> = (0..4u8)
        .map(|k| {
            let mut client = client.clone();
            tokio::spawn(async move {
                let (images, instruction) = observation(k);
                client
                    .infer(InferRequest {
                        images,
                        instruction,
                        state: vec![0.0; 8],
                    })
                    .await
                    .unwrap()
                    .into_inner()
            })
        })
        .collect();
    let mut answers = Vec::new();
    for request in requests {
        answers.push(request.await.unwrap());
    }
    let local = ServedPolicy::load(checkpoint.to_str().unwrap(), Device::Cpu, None).unwrap();
    for answer in &answers {
        assert_eq!((answer.horizon, answer.action_dim), (8, 7));
        assert_eq!(answer.actions.len(), 8 * 7);
        assert!(answer.actions.iter().all(|v| v.is_finite()));
        assert!(answer.compute_ms > 0.0);
    }
    let largest = answers.iter().map(|a| a.batch_size).max().unwrap();
    assert!(
        largest >= 2,
        "no request shared a forward pass: {answers:?}"
    );

    // Served and local answers agree for the same noise: a lone request after seeding.
    let (images, instruction) = observation(9);
    tch::manual_seed(123);
    let expected = local
        .predict(&[local_input(&images, &instruction)])
        .unwrap()
        .remove(0);
    // The server's thread draws from the same process-wide libtorch generator.
    tch::manual_seed(123);
    let served = client
        .infer(InferRequest {
            images: images.clone(),
            instruction: instruction.clone(),
            state: Vec::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(served.batch_size, 1);
    let flat: Vec<f32> = expected.into_iter().flatten().collect();
    let diff = flat
        .iter()
        .zip(&served.actions)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "served and local chunks differ by {diff}");

    // A malformed request names its field.
    let (mut images, instruction) = observation(1);
    images[1].rgb.pop();
    let status = client
        .infer(InferRequest {
            images,
            instruction: instruction.clone(),
            state: Vec::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("images[1].rgb"),
        "{}",
        status.message()
    );
    let status = client
        .infer(InferRequest {
            images: observation(1).0[..1].to_vec(),
            instruction,
            state: Vec::new(),
        })
        .await
        .unwrap_err();
    assert!(
        status.message().starts_with("images:"),
        "{}",
        status.message()
    );

    let info = client
        .get_policy_info(GetPolicyInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!((info.requests, info.views, info.horizon), (5, 2, 8));
    assert!(info.batches < info.requests, "{info:?}");
    assert!(info.latency_p50_ms > 0.0 && info.latency_max_ms >= info.latency_p95_ms);

    let _ = stop.send(());
    server.await.unwrap().unwrap();
    let _ = std::fs::remove_dir_all(&root);
}

/// With one shared layout, the unperturbed episodes of a task start from one state, and the
/// report says what its rows then count; with layouts drawn per episode it says nothing.
#[test]
fn an_evaluation_in_one_shared_layout_says_its_unperturbed_episodes_repeat() {
    let out = scratch("shared-layout-eval");
    let report = |extra: &[&str]| {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_sgwam-policy"))
            .args(["eval-expert", "--suite", "goal", "--tasks-per-suite", "1"])
            .args(["--episodes-per-task", "2", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .expect("running sgwam-policy");
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        std::fs::read_to_string(out.join("eval.md")).unwrap()
    };
    let shared = report(&["--shared-layout", "3"]);
    assert!(
        shared.contains("layout of seed 3") && shared.contains("count tasks"),
        "{shared}"
    );
    let drawn = report(&[]);
    assert!(!drawn.contains("count tasks"), "{drawn}");
    let _ = std::fs::remove_dir_all(&out);
}
