//! Invariants of the SG-WAM model from the paper (DESIGN.md, "Model invariants").

use std::collections::HashSet;

use tch::{Device, Kind, Tensor};

use super::action_expert::InferenceSettings;
use super::batch::{BatchBuilder, TrainingSample};
use super::config::SgWamConfig;
use super::policy::{SgWamPolicy, TrainingBatch, encode_with_dynamics_tokens};
use crate::preprocess::{ImageProcessorConfig, QwenTokenizer};
use crate::train::generated::{GeneratedSource, GeneratedSourceConfig};

fn samples(config: &SgWamConfig, n: u64) -> Vec<TrainingSample> {
    let source = GeneratedSource::new(GeneratedSourceConfig {
        episodes: 8,
        image_size: 32,
        seed: 1,
        horizon: config.action_expert.horizon as usize,
        delta: config.world_model.delta as usize,
        teacher_tokens: 64,
        teacher_dim: config.geometry.teacher_dim as usize,
        rank: 0,
        world_size: 1,
    });
    // Two instructions of different lengths, so the batch is padded.
    (0..n).map(|i| source.sample(i * 7 + 3)).collect()
}

fn batch_for(policy: &SgWamPolicy, samples: &[TrainingSample]) -> TrainingBatch {
    let builder = BatchBuilder {
        tokenizer: QwenTokenizer::byte_level(),
        image_config: ImageProcessorConfig::default(),
        image_token_id: policy.backbone.image_token_id,
        layout: crate::qwen3_5::layout::LayoutSpec::of(&policy.backbone),
        teacher_dim: policy.config.geometry.teacher_dim,
        pixel_stage: crate::preprocess::PixelStage::Host,
        pad_tokens_to_multiple: 1,
    };
    builder.build(samples, Device::Cpu).unwrap()
}

fn policy(config: &SgWamConfig) -> SgWamPolicy {
    tch::manual_seed(0);
    SgWamPolicy::new(config, Device::Cpu).unwrap()
}

/// Names of online parameters with a non-zero gradient.
fn parameters_with_gradient(policy: &SgWamPolicy) -> HashSet<String> {
    policy
        .vs
        .variables()
        .into_iter()
        .filter(|(_, t)| {
            let grad = t.grad();
            grad.defined() && grad.abs().sum(Kind::Float).double_value(&[]) > 0.0
        })
        .map(|(name, _)| name)
        .collect()
}

fn module_of(name: &str) -> &str {
    name.split('.').next().unwrap()
}

fn zero_grads(policy: &SgWamPolicy) {
    for (_, t) in policy.vs.variables() {
        let mut grad = t.grad();
        if grad.defined() {
            let _ = grad.zero_();
        }
    }
}

#[test]
fn each_loss_reaches_exactly_its_modules() {
    let config = SgWamConfig::tiny();
    let policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 2));
    let expect = |loss: &str, modules: &[&str]| {
        zero_grads(&policy);
        let losses = policy.losses(&batch).unwrap();
        let chosen = match loss {
            "act" => losses.act,
            "geo" => losses.geo.unwrap(),
            _ => losses.pred.unwrap(),
        };
        chosen.backward();
        let reached: HashSet<&str> = parameters_with_gradient(&policy)
            .iter()
            .map(|n| module_of(n))
            .collect::<HashSet<_>>()
            .into_iter()
            .map(|m| -> &str { Box::leak(m.to_string().into_boxed_str()) })
            .collect();
        let expected: HashSet<&str> = modules.iter().copied().collect();
        assert_eq!(reached, expected, "modules reached by L_{loss}");
        // The EMA copies never require or receive gradient.
        for (name, t) in policy.ema.as_ref().unwrap().named_tensors() {
            assert!(!t.requires_grad(), "EMA {name} requires grad");
            assert!(!t.grad().defined(), "EMA {name} got a gradient");
        }
    };
    expect("act", &["vlm", "dynamics_tokens", "action_expert"]);
    // Image tokens precede Q under causal attention, so L_geo cannot reach Q.
    expect("geo", &["vlm", "geometry_projector"]);
    expect(
        "pred",
        &[
            "vlm",
            "dynamics_tokens",
            "predictor_projector",
            "action_encoder",
            "world_predictor",
        ],
    );
}

#[test]
fn ema_starts_equal_and_follows_the_closed_form() {
    let mut config = SgWamConfig::tiny();
    config.world_model.ema_momentum = 0.9;
    let policy = policy(&config);
    let name = "vlm.model.language_model.layers.0.mlp.up_proj.weight";
    let online = policy.vs.variables()[name].shallow_clone();
    let ema = policy.ema.as_ref().unwrap().named_tensors()[name].shallow_clone();
    assert!(ema.equal(&online));
    let initial = online.copy();
    let mu = 0.9f64;
    let mut expected = initial.copy() * mu.powi(3);
    for k in 1..=3 {
        tch::no_grad(|| {
            let _ = online
                .shallow_clone()
                .g_add_(&(online.ones_like() * (0.01 * k as f64)));
        });
        policy.update_ema().unwrap();
        expected = expected + online.copy() * ((1.0 - mu) * mu.powi(3 - k));
    }
    let diff = (&ema - &expected).abs().max().double_value(&[]);
    assert!(diff < 1e-6, "EMA differs from the closed form by {diff}");
    // The other EMA parameters moved only by the rule: they still equal their online copies.
    let other = "vlm.model.visual.blocks.0.mlp.linear_fc1.weight";
    assert!(
        policy.ema.as_ref().unwrap().named_tensors()[other].allclose(
            &policy.vs.variables()[other],
            1e-6,
            1e-7,
            false
        )
    );
}

/// The device-gated EMA rule: with found_inf 0 it is the rule itself, with 1 it leaves
/// every EMA tensor as it was, although the online weights moved.
#[test]
fn a_gated_ema_update_moves_as_the_rule_or_not_at_all() {
    let mut config = SgWamConfig::tiny();
    config.world_model.ema_momentum = 0.9;
    let gated = policy(&config);
    let plain = policy(&config);
    let snapshot = |p: &SgWamPolicy| -> Vec<(String, Tensor)> {
        let mut named: Vec<_> = p
            .ema
            .as_ref()
            .unwrap()
            .named_tensors()
            .into_iter()
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named.into_iter().map(|(n, t)| (n, t.copy())).collect()
    };
    let nudge = |p: &SgWamPolicy| {
        tch::no_grad(|| {
            for (_, online) in p.vs.variables() {
                let _ = online.shallow_clone().g_add_(&(online.ones_like() * 0.01));
            }
        });
    };
    // Both policies start from the same seed, so their weights agree.
    assert!(
        snapshot(&gated)
            .iter()
            .zip(snapshot(&plain))
            .all(|(a, b)| a.1.equal(&b.1))
    );
    nudge(&gated);
    nudge(&plain);
    let before = snapshot(&gated);
    gated.update_ema_gated(&Tensor::from(1.0f32)).unwrap();
    for ((name, was), (_, now)) in before.iter().zip(snapshot(&gated)) {
        assert!(was.equal(&now), "{name} moved on a skipped step");
    }
    gated.update_ema_gated(&Tensor::from(0.0f32)).unwrap();
    plain.update_ema().unwrap();
    let mut moved = 0;
    for ((name, a), (_, b)) in snapshot(&gated).iter().zip(snapshot(&plain)) {
        let diff = (a - &b).abs().max().double_value(&[]);
        assert!(diff < 1e-7, "{name}: max |diff| {diff} from the rule");
        moved += usize::from(!a.equal(&before.iter().find(|(n, _)| n == name).unwrap().1));
    }
    assert!(moved > 0, "the counted step moved the EMA");
}

#[test]
fn dynamics_tokens_follow_the_prompt_with_continuing_positions() {
    let config = SgWamConfig::tiny();
    let policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 2));
    let sequence = policy.vlm.embed(&batch.current).unwrap();
    let context =
        encode_with_dynamics_tokens(&policy.vlm, &policy.dynamics_tokens, &batch.current).unwrap();
    let t = sequence.embeds.size()[1];
    assert_eq!(
        context.hidden.size(),
        vec![2, t + config.n_dynamics_tokens, 128]
    );
    assert_eq!(context.prompt_len, t);
    // The batch is padded (instructions differ), so the mask is extended with ones.
    let mask = context.mask.as_ref().expect("padded batch");
    assert_eq!(
        mask.narrow(1, t, config.n_dynamics_tokens)
            .sum(Kind::Int64)
            .int64_value(&[]),
        2 * config.n_dynamics_tokens
    );
    // Q's states depend on the images: change the wrist view and they change.
    let mut other = samples(&config, 2);
    other[0]
        .wrist_image
        .pixels
        .iter_mut()
        .for_each(|p| *p = 255 - *p);
    let changed = encode_with_dynamics_tokens(
        &policy.vlm,
        &policy.dynamics_tokens,
        &batch_for(&policy, &other).current,
    )
    .unwrap();
    let delta = (changed.dynamics_states() - context.dynamics_states())
        .abs()
        .max()
        .double_value(&[]);
    assert!(delta > 1e-4, "dynamics tokens ignore the images");
    let next = Vec::<i64>::try_from(&sequence.next_position).unwrap();
    assert!(next.iter().all(|&p| p > 0));
}

#[test]
fn ablations_change_only_what_they_say() {
    let base = SgWamConfig::tiny();
    let data = samples(&base, 2);

    // Geometry off / world model off remove exactly their terms.
    let mut no_geo = base.clone();
    no_geo.geometry.enabled = false;
    let p = policy(&no_geo);
    let losses = p.losses(&batch_for(&p, &data)).unwrap();
    assert!(losses.geo.is_none() && losses.pred.is_some());
    assert!(
        !p.vs
            .variables()
            .keys()
            .any(|n| n.starts_with("geometry_projector"))
    );
    let expected = &losses.act + losses.pred.as_ref().unwrap() * base.world_model.lambda;
    assert!(losses.total.allclose(&expected, 1e-6, 1e-7, false));

    let mut no_wm = base.clone();
    no_wm.world_model.enabled = false;
    let p = policy(&no_wm);
    let losses = p.losses(&batch_for(&p, &data)).unwrap();
    assert!(losses.pred.is_none() && losses.geo.is_some() && p.ema.is_none());
    let expected = &losses.act + losses.geo.as_ref().unwrap() * base.geometry.lambda;
    assert!(losses.total.allclose(&expected, 1e-6, 1e-7, false));

    // Token counts change only shapes: the parameter difference is exactly the extra Q rows.
    let count = |c: &SgWamConfig| -> i64 {
        policy(c)
            .vs
            .variables()
            .values()
            .map(|t| t.numel() as i64)
            .sum()
    };
    let mut four = base.clone();
    four.n_dynamics_tokens = 4;
    let mut sixteen = base.clone();
    sixteen.n_dynamics_tokens = 16;
    assert_eq!(count(&sixteen) - count(&four), 12 * 128);

    // Null actions: the same encoder (same parameters) sees zeros, so the prediction no
    // longer depends on the batch's actions.
    let mut null = base.clone();
    null.world_model.null_actions = true;
    assert_eq!(count(&null), count(&base));
    let p = policy(&null);
    let mut altered = data.clone();
    for sample in &mut altered {
        sample
            .intervening_actions
            .iter_mut()
            .flatten()
            .for_each(|v| *v += 0.5);
    }
    tch::manual_seed(5);
    let a = p.losses(&batch_for(&p, &data)).unwrap().pred.unwrap();
    tch::manual_seed(5);
    let b = p.losses(&batch_for(&p, &altered)).unwrap().pred.unwrap();
    assert_eq!(a.double_value(&[]), b.double_value(&[]));
    let p = policy(&base);
    tch::manual_seed(5);
    let a = p.losses(&batch_for(&p, &data)).unwrap().pred.unwrap();
    tch::manual_seed(5);
    let b = p.losses(&batch_for(&p, &altered)).unwrap().pred.unwrap();
    assert_ne!(a.double_value(&[]), b.double_value(&[]));
}

#[test]
fn the_deployed_policy_predicts_a_chunk_without_auxiliary_branches() {
    let config = SgWamConfig::tiny();
    let policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 2));
    let actions = policy.predict_actions(&batch.current).unwrap();
    assert_eq!(actions.size(), vec![2, 8, 7]);
    assert!(actions.isfinite().all().int64_value(&[]) == 1);
    let deployed: Vec<String> = policy
        .vs
        .variables()
        .into_keys()
        .filter(|n| SgWamPolicy::is_deployed_parameter(n))
        .collect();
    assert!(deployed.iter().any(|n| n == "dynamics_tokens"));
    assert!(
        !deployed
            .iter()
            .any(|n| n.starts_with("geometry_projector") || n.starts_with("world_predictor"))
    );
    let _ = Tensor::zeros([1], (Kind::Float, Device::Cpu));
}

#[test]
fn an_exported_policy_predicts_what_the_training_policy_predicts() {
    let config = SgWamConfig::tiny();
    let policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 1));
    let dir = std::env::temp_dir().join(format!("sgwam-export-{}", std::process::id()));
    policy.export_deployed(&dir, None).unwrap();
    let deployed = SgWamPolicy::load_deployed(&dir, Device::Cpu).unwrap();
    assert!(
        deployed.geometry.is_none() && deployed.world_model.is_none() && deployed.ema.is_none()
    );
    tch::manual_seed(9);
    let expected = policy.predict_actions(&batch.current).unwrap();
    tch::manual_seed(9);
    let actual = deployed.predict_actions(&batch.current).unwrap();
    assert!(actual.equal(&expected));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every online parameter's gradient of the total loss, by name (zeros where none arrived).
fn gradients_of_total(
    policy: &SgWamPolicy,
    batch: &TrainingBatch,
    mode: crate::qwen3_5::checkpointing::ActivationCheckpointing,
) -> Vec<(String, Tensor)> {
    use crate::qwen3_5::checkpointing::Recompute;
    zero_grads(policy);
    let targets = policy.ema_targets(batch).unwrap();
    // The same flow-matching noise and timesteps in every mode.
    tch::manual_seed(11);
    let mut recompute = Recompute::new();
    let losses = policy
        .losses_checkpointed(batch, targets.as_ref(), mode, Some(&mut recompute))
        .unwrap();
    recompute.backward(&losses.total);
    let mut named = Vec::new();
    let mut variables: Vec<(String, Tensor)> = policy.vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in variables {
        if !t.requires_grad() {
            continue;
        }
        let grad = t.grad();
        let grad = if grad.defined() {
            grad.copy()
        } else {
            t.zeros_like()
        };
        named.push((name, grad));
    }
    named
}

#[test]
fn activation_checkpointing_gives_the_gradients_of_the_plain_backward() {
    use crate::qwen3_5::checkpointing::ActivationCheckpointing as Mode;
    let config = SgWamConfig::tiny();
    let policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 2));
    let plain = gradients_of_total(&policy, &batch, Mode::Off);
    let reached = plain
        .iter()
        .filter(|(_, g)| g.abs().sum(Kind::Float).double_value(&[]) > 0.0)
        .count();
    assert!(
        reached > plain.len() / 2,
        "only {reached} of {} got gradient",
        plain.len()
    );
    for mode in [Mode::Decoder, Mode::DecoderAndVision] {
        let checkpointed = gradients_of_total(&policy, &batch, mode);
        assert_eq!(checkpointed.len(), plain.len());
        for ((name, a), (_, b)) in plain.iter().zip(&checkpointed) {
            let scale = a.abs().max().double_value(&[]).max(1e-12);
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "{mode:?}: `{name}` differs by {diff}"
            );
        }
    }
}

/// How much the dynamics-token states change, relative to their size, when only the
/// instruction's last letter changes and when only the images change.
fn dynamics_state_sensitivity(config: &SgWamConfig) -> (f64, f64) {
    let policy = policy(config);
    let base = samples(config, 2);
    // The last letter replaced, so every token keeps its position.
    let mut reworded = base[0].clone();
    let mut text = base[0].instruction.clone();
    let last = text.pop().unwrap();
    text.push(if last == 'x' { 'y' } else { 'x' });
    reworded.instruction = text;
    let mut other_images = base[1].clone();
    other_images.instruction = base[0].instruction.clone();
    let states = |sample: &TrainingSample| {
        let batch = batch_for(&policy, std::slice::from_ref(sample));
        tch::no_grad(|| {
            encode_with_dynamics_tokens(&policy.vlm, &policy.dynamics_tokens, &batch.current)
                .unwrap()
                .dynamics_states()
        })
    };
    let reference = states(&base[0]);
    let relative = |other: &Tensor| {
        (other - &reference).norm().double_value(&[]) / reference.norm().double_value(&[])
    };
    (
        relative(&states(&reworded)),
        relative(&states(&other_images)),
    )
}

/// Root-mean-square size per element of the decoder's input embeddings at image-token and at
/// text-token positions (padding excluded).
fn image_and_text_embedding_rms(config: &SgWamConfig) -> (f64, f64) {
    let policy = policy(config);
    let batch = batch_for(&policy, &samples(config, 2));
    let embeds = tch::no_grad(|| policy.vlm.embed(&batch.current).unwrap().embeds);
    let ids = &batch.current.input_ids;
    let image = ids.eq(policy.backbone.image_token_id);
    let valid = batch.current.attention_mask.to_kind(Kind::Bool);
    let text = valid.logical_and(&image.logical_not());
    let rms = |positions: &Tensor| {
        embeds
            .masked_select(&positions.unsqueeze(-1).expand_as(&embeds))
            .square()
            .mean(Kind::Double)
            .sqrt()
            .double_value(&[])
    };
    (rms(&image), rms(&text))
}

#[test]
fn the_embedding_scale_sets_the_token_table_and_the_preset_keeps_transformers_scale() {
    let mut unit = SgWamConfig::tiny();
    unit.backbone.embedding_init_std = Some(1.0);
    let table = policy(&unit).vlm.language_model.embed_tokens.ws.std(true);
    assert!((table.double_value(&[]) - 1.0).abs() < 0.05, "{table:?}");
    let small = SgWamConfig::tiny();
    let table = policy(&small).vlm.language_model.embed_tokens.ws.std(true);
    assert!((table.double_value(&[]) - 0.02).abs() < 0.002, "{table:?}");
    // What the option is for: at 0.02 the text enters the decoder far below the merged image
    // tokens of the random vision tower (1.40 against 0.0198 per element when measured).
    let (image_rms, text_rms) = image_and_text_embedding_rms(&small);
    assert!(image_rms > 10.0 * text_rms, "{image_rms} vs {text_rms}");
    let (_, unit_text_rms) = image_and_text_embedding_rms(&unit);
    assert!(
        unit_text_rms > 0.5 * image_rms,
        "{unit_text_rms} vs {image_rms}"
    );
}

#[test]
fn dynamics_tokens_see_one_changed_letter_of_the_instruction_from_initialisation() {
    // The dynamics tokens follow the instruction, and every decoder sublayer reads a
    // normalised input, so even 0.02-scale token embeddings move their states at once (0.80
    // of their size for one letter, 0.37 for other images, when measured).
    for std in [0.02, 1.0] {
        let mut config = SgWamConfig::tiny();
        config.backbone.embedding_init_std = Some(std);
        let (letter, images) = dynamics_state_sensitivity(&config);
        assert!(letter > 0.1 && images > 0.1, "std {std}: {letter} {images}");
    }
}

#[test]
fn an_embedding_scale_for_a_pretrained_backbone_is_rejected_by_name() {
    let mut config = SgWamConfig::tiny();
    config.backbone.embedding_init_std = Some(1.0);
    config.backbone.pretrained = Some("/models/qwen".into());
    let err = config.validate().unwrap_err().to_string();
    assert!(err.contains("model.backbone.embedding_init_std"), "{err}");
    config.backbone.pretrained = None;
    config.backbone.embedding_init_std = Some(0.0);
    let err = config.validate().unwrap_err().to_string();
    assert!(err.contains("model.backbone.embedding_init_std"), "{err}");
}

#[test]
fn the_inference_settings_pick_the_noise_and_the_euler_steps_of_the_chunk() {
    let config = SgWamConfig::tiny();
    let mut policy = policy(&config);
    let batch = batch_for(&policy, &samples(&config, 2));
    let chunk = |policy: &SgWamPolicy, seed: i64| {
        tch::manual_seed(seed);
        policy.predict_actions(&batch.current).unwrap()
    };
    // Scale 1 (the default): two seeds sample two chunks.
    assert_eq!(policy.config.action_expert.inference_noise_scale, 1.0);
    assert!(
        chunk(&policy, 1)
            .not_equal_tensor(&chunk(&policy, 2))
            .any()
            .int64_value(&[])
            == 1
    );

    policy
        .set_inference(InferenceSettings {
            noise_scale: Some(0.0),
            steps: None,
        })
        .unwrap();
    let deterministic = chunk(&policy, 1);
    assert!(
        deterministic.equal(&chunk(&policy, 2)),
        "the seed no longer matters"
    );
    // It is the Euler integration from all-zero actions.
    let context = tch::no_grad(|| {
        encode_with_dynamics_tokens(&policy.vlm, &policy.dynamics_tokens, &batch.current)
    })
    .unwrap();
    let euler = |policy: &SgWamPolicy, steps: i64| {
        let mut actions = Tensor::zeros([2, 8, 7], (Kind::Float, Device::Cpu));
        tch::no_grad(|| {
            for k in 0..steps {
                let tau = Tensor::full([2], k as f64 / steps as f64, (Kind::Float, Device::Cpu));
                actions = &actions
                    + policy.action_expert.velocity(
                        &actions,
                        &tau,
                        &context.hidden,
                        context.mask.as_ref(),
                    ) / steps as f64;
            }
        });
        actions
    };
    let steps = config.action_expert.inference_steps;
    let gap = (euler(&policy, steps) - &deterministic)
        .abs()
        .max()
        .double_value(&[]);
    assert!(gap < 1e-5, "{gap}");
    // Fewer Euler steps are another integration of the same flow.
    policy
        .set_inference(InferenceSettings {
            noise_scale: None,
            steps: Some(3),
        })
        .unwrap();
    let three = chunk(&policy, 1);
    let gap = (euler(&policy, 3) - &three).abs().max().double_value(&[]);
    assert!(gap < 1e-5, "{gap}");
    assert!(!three.allclose(&deterministic, 1e-6, 1e-6, false));

    let err = policy
        .set_inference(InferenceSettings {
            noise_scale: Some(-0.5),
            steps: None,
        })
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.action_expert.inference_noise_scale"),
        "{err}"
    );
    assert_eq!(
        policy.config.action_expert.inference_noise_scale, 0.0,
        "a rejected scale changes nothing"
    );
}
