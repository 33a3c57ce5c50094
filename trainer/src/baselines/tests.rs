//! Behaviour of the baselines at toy scale: the loss is the masked mean it claims, each kind
//! fits a fixed batch, and the pixel policy's chunk depends on its views and instruction.

use super::*;
use crate::optim::{AdamW, AdamWConfig, ParamGroup};

fn sample(seed: u64, state_dim: usize) -> TrainingSample {
    let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 1000) as f32 / 500.0 - 1.0
    };
    let image = |next: &mut dyn FnMut() -> f32| RgbImage {
        height: 16,
        width: 16,
        pixels: (0..16 * 16 * 3)
            .map(|_| ((next() + 1.0) * 127.0) as u8)
            .collect(),
    };
    let state: Vec<f32> = (0..state_dim).map(|_| next()).collect();
    // The chunk is a fixed function of the state, so a state policy can fit it.
    let actions: Vec<Vec<f32>> = (0..4)
        .map(|h| {
            (0..7)
                .map(|a| (state[(h + a) % state_dim] * 0.8).tanh())
                .collect()
        })
        .collect();
    TrainingSample {
        main_image: image(&mut next),
        wrist_image: image(&mut next),
        future_main_image: image(&mut next),
        future_wrist_image: image(&mut next),
        instruction: format!("pick object {}", seed % 3),
        actions,
        action_mask: vec![true, true, true, seed.is_multiple_of(2)],
        intervening_actions: vec![vec![0.0; 7]; 2],
        teacher_features: None,
        state,
        noise_seed: seed,
    }
}

fn model(kind: PolicyKind) -> SgWamConfig {
    let mut model = SgWamConfig::tiny();
    model.kind = kind;
    model.action_expert.horizon = 4;
    model.baseline = BaselineConfig {
        hidden: 64,
        depth: 2,
        state_dim: 10,
        random_shift: 2,
        channels: vec![8, 16],
        groups: 4,
        keypoints: 4,
        proprio_dim: 0,
        text_dim: 8,
        text_buckets: 64,
    };
    model
}

#[test]
fn the_loss_is_the_masked_mean_squared_error() {
    let predicted = Tensor::from_slice(&[1f32, 2.0, 3.0, 4.0]).view([1, 2, 2]);
    let actions = Tensor::zeros([1, 2, 2], (Kind::Float, Device::Cpu));
    let mask = Tensor::from_slice(&[1f32, 0.0]).view([1, 2]);
    // Only step 0 counts: (1 + 4) / (1 step x 2 dims).
    let loss = masked_mse(&predicted, &actions, &mask).double_value(&[]);
    assert!((loss - 2.5).abs() < 1e-9, "{loss}");
}

fn fit(kind: PolicyKind, steps: usize) -> (f64, f64) {
    tch::manual_seed(0);
    let model = model(kind);
    let policy = BaselinePolicy::new(&model, Device::Cpu).unwrap();
    let builder = BaselineBatchBuilder::new(&model);
    let samples: Vec<TrainingSample> = (0..8).map(|i| sample(i, 10)).collect();
    let batch = builder.build(&samples).unwrap();
    let params: Vec<(String, Tensor)> = policy.variables().into_iter().collect();
    let mut optimizer = AdamW::new(
        vec![ParamGroup {
            name: "baseline".into(),
            lr: 3e-3,
            weight_decay: Some(0.0),
            params,
        }],
        AdamWConfig::default(),
    )
    .unwrap();
    let first = policy.loss(&batch).unwrap().double_value(&[]);
    let mut last = first;
    for _ in 0..steps {
        optimizer.zero_grad();
        let loss = policy.loss(&batch).unwrap();
        loss.backward();
        optimizer.step().unwrap();
        last = loss.double_value(&[]);
    }
    (first, last)
}

#[test]
fn the_state_policy_fits_a_batch() {
    let (first, last) = fit(PolicyKind::StateMlp, 150);
    assert!(last < 0.05 * first, "loss {first} -> {last}");
}

#[test]
fn the_pixel_policy_fits_a_batch() {
    let (first, last) = fit(PolicyKind::PixelResnet, 150);
    assert!(last < 0.3 * first, "loss {first} -> {last}");
}

#[test]
fn the_pixel_chunk_reads_the_views_and_the_instruction() {
    tch::manual_seed(1);
    let model = model(PolicyKind::PixelResnet);
    let policy = BaselinePolicy::new(&model, Device::Cpu).unwrap();
    let builder = BaselineBatchBuilder::new(&model);
    let (a, b) = (sample(1, 10), sample(2, 10));
    let chunk = |main: &RgbImage, text: &str| {
        let inputs = builder
            .inputs(&[&a.state], &[[main, &a.wrist_image]], &[text])
            .unwrap();
        policy.forward(&inputs, false).unwrap()
    };
    let base = chunk(&a.main_image, &a.instruction);
    assert_eq!(base.size(), [1, 4, 7]);
    // Deterministic at inference (no random shift) ...
    assert!(base.equal(&chunk(&a.main_image, &a.instruction)));
    // ... and a function of both inputs.
    assert!(!base.allclose(&chunk(&b.main_image, &a.instruction), 1e-6, 1e-6, false));
    assert!(!base.allclose(
        &chunk(&a.main_image, "place it in the basket"),
        1e-6,
        1e-6,
        false
    ));
}

#[test]
fn the_pixel_policy_with_proprio_reads_the_leading_state_values() {
    tch::manual_seed(2);
    let mut model = model(PolicyKind::PixelResnet);
    model.baseline.proprio_dim = 3;
    let policy = BaselinePolicy::new(&model, Device::Cpu).unwrap();
    let builder = BaselineBatchBuilder::new(&model);
    let a = sample(1, 10);
    let chunk = |state: &[f32]| {
        let inputs = builder
            .inputs(
                &[state],
                &[[&a.main_image, &a.wrist_image]],
                &[&a.instruction],
            )
            .unwrap();
        assert_eq!(inputs.states.as_ref().unwrap().size(), [1, 3]);
        policy.forward(&inputs, false).unwrap()
    };
    let base = chunk(&a.state);
    let mut tail = a.state.clone();
    tail[9] += 1.0;
    let mut head = a.state.clone();
    head[0] += 1.0;
    // Values past proprio_dim are not read; the leading ones are.
    assert!(base.equal(&chunk(&tail)));
    assert!(!base.allclose(&chunk(&head), 1e-6, 1e-6, false));
}

#[test]
fn a_state_of_the_wrong_width_is_named() {
    let model = model(PolicyKind::StateMlp);
    let builder = BaselineBatchBuilder::new(&model);
    let err = builder.build(&[sample(0, 9)]).unwrap_err().to_string();
    assert!(err.contains("model.baseline.state_dim"), "{err}");
}
