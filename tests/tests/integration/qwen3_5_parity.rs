//! Parity of the Rust Qwen3.5 backbone with transformers on a random small model that
//! `tests/python/qwen3_5_fixture.py` creates: 2 Gated DeltaNet + 2 gated-attention layers,
//! a 2-block vision tower with an 8x8 learned position grid, two images per sample (one
//! non-square) and a padded batch of two instructions of different lengths. The same random
//! model, as a pretrained backbone, shows a checkpoint is served, probed and exported after the
//! backbone's folder is gone.

use std::path::Path;

use sgwam_tests::{cached_fixture, read_tensors, relative_error, valid_rows};
use sgwam_trainer::preprocess::{
    self, ImageProcessorConfig, PaddingSide, PixelStage, Pixels, PromptSample, QwenTokenizer,
    RgbImage,
};
use sgwam_trainer::qwen3_5::{GridThw, MultimodalBatch, Qwen3_5Model};
use tch::{Device, Kind, Tensor};

fn fixture() -> std::path::PathBuf {
    cached_fixture("qwen3_5_fixture.py").expect("the transformers fixture builds")
}

fn fixture_batch(dir: &Path) -> MultimodalBatch {
    let inputs = read_tensors(&dir.join("inputs.safetensors")).unwrap();
    let grid = Vec::<i64>::try_from(inputs["image_grid_thw"].flatten(0, -1)).unwrap();
    MultimodalBatch {
        input_ids: inputs["input_ids"].shallow_clone(),
        attention_mask: inputs["attention_mask"].shallow_clone(),
        pixel_values: Pixels::Patches(inputs["pixel_values"].shallow_clone()),
        image_grid_thw: grid
            .chunks(3)
            .map(|r| [r[0], r[1], r[2]])
            .collect::<Vec<GridThw>>(),
        layout: None,
    }
}

#[test]
fn last_hidden_state_matches_transformers_in_fp32() {
    let dir = fixture();
    let reference = read_tensors(&dir.join("reference.safetensors")).unwrap();
    let batch = fixture_batch(&dir);
    for checkpoint in ["model", "model_sharded"] {
        let (_vs, model, report) =
            Qwen3_5Model::from_pretrained(&dir.join(checkpoint), Device::Cpu).unwrap();
        assert!(report.loaded > 50, "{checkpoint}: loaded {}", report.loaded);
        let hidden = tch::no_grad(|| model.forward(&batch)).unwrap();
        let error = relative_error(
            &valid_rows(&hidden, &batch.attention_mask),
            &valid_rows(&reference["last_hidden_state"], &batch.attention_mask),
        );
        println!("{checkpoint}: relative error of last_hidden_state (fp32) = {error:.3e}");
        assert!(error <= 1e-4, "{checkpoint}: relative error {error}");
    }
}

#[test]
fn image_embeddings_and_positions_match_transformers() {
    let dir = fixture();
    let reference = read_tensors(&dir.join("reference.safetensors")).unwrap();
    let batch = fixture_batch(&dir);
    let (_vs, model, _) = Qwen3_5Model::from_pretrained(&dir.join("model"), Device::Cpu).unwrap();
    let image_embeds = tch::no_grad(|| {
        model
            .visual
            .forward(&patches(&batch), &batch.image_grid_thw)
    });
    let error = relative_error(&image_embeds, &reference["image_embeds"]);
    println!("relative error of the vision tower's merged tokens = {error:.3e}");
    assert!(error <= 1e-5, "vision tower relative error {error}");

    let sequence = tch::no_grad(|| model.embed(&batch)).unwrap();
    let expected_positions = reference["position_ids"].to_kind(Kind::Int64);
    assert_eq!(sequence.position_ids.size(), expected_positions.size());
    let mask = batch
        .attention_mask
        .to_kind(Kind::Bool)
        .unsqueeze(0)
        .expand_as(&expected_positions);
    assert!(
        sequence
            .position_ids
            .masked_select(&mask)
            .equal(&expected_positions.masked_select(&mask)),
        "M-RoPE positions differ"
    );
    let error = relative_error(
        &valid_rows(&sequence.embeds, &batch.attention_mask),
        &valid_rows(&reference["inputs_embeds"], &batch.attention_mask),
    );
    assert!(error <= 1e-6, "inputs_embeds relative error {error}");
}

#[test]
fn bf16_matches_transformers_within_bf16_tolerance() {
    let dir = fixture();
    let reference = read_tensors(&dir.join("reference.safetensors")).unwrap();
    let batch = fixture_batch(&dir);
    let (mut vs, model, _) =
        Qwen3_5Model::from_pretrained(&dir.join("model"), Device::Cpu).unwrap();
    vs.bfloat16();
    let hidden = tch::no_grad(|| model.forward(&batch)).unwrap();
    assert_eq!(hidden.kind(), Kind::BFloat16);
    let mask = &batch.attention_mask;
    let ours = valid_rows(&hidden.to_kind(Kind::Float), mask);
    let fp32 = valid_rows(&reference["last_hidden_state"], mask);
    let theirs = valid_rows(&reference["last_hidden_state_bf16"], mask);
    let ours_vs_fp32 = relative_error(&ours, &fp32);
    let theirs_vs_fp32 = relative_error(&theirs, &fp32);
    let ours_vs_theirs = relative_error(&ours, &theirs);
    println!(
        "bf16 relative errors: ours vs fp32 {ours_vs_fp32:.3e}, transformers-bf16 vs fp32 \
         {theirs_vs_fp32:.3e}, ours vs transformers-bf16 {ours_vs_theirs:.3e}"
    );
    // bf16 has 8 mantissa bits (relative precision 2^-8 ≈ 3.9e-3 per rounding); after a few
    // layers both implementations drift from fp32 by about 1e-2. Ours may not drift more
    // than 1.5x transformers' own bf16 drift, and the two bf16 runs agree to 2e-2.
    assert!(
        ours_vs_fp32 <= 1.5 * theirs_vs_fp32 + 1e-3,
        "ours vs fp32 {ours_vs_fp32}"
    );
    assert!(
        ours_vs_theirs <= 2e-2,
        "ours vs transformers bf16 {ours_vs_theirs}"
    );
}

#[test]
fn rust_preprocessing_and_tokenizer_match_the_hf_processor() {
    let dir = fixture();
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let tokenizer = QwenTokenizer::from_file(&dir.join("model/tokenizer.json")).unwrap();
    let instructions: Vec<String> = meta["instructions"]
        .as_array()
        .expect("meta has instructions")
        .iter()
        .map(|i| i.as_str().unwrap().to_string())
        .collect();
    // The prompt string the processor saw is exactly what our prompt builder makes.
    for (prompt, instruction) in meta["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&instructions)
    {
        assert_eq!(
            prompt.as_str().unwrap(),
            preprocess::prompt_text(2, instruction)
        );
    }
    let images: Vec<Vec<RgbImage>> = meta["images"]
        .as_array()
        .expect("meta has images")
        .iter()
        .map(|files| {
            files
                .as_array()
                .unwrap()
                .iter()
                .map(|f| RgbImage::open(&dir.join("images").join(f.as_str().unwrap())).unwrap())
                .collect()
        })
        .collect();
    let samples: Vec<PromptSample> = images
        .iter()
        .zip(&instructions)
        .map(|(images, instruction)| PromptSample {
            images,
            instruction,
        })
        .collect();
    let ours = preprocess::build_batch(
        &samples,
        &tokenizer,
        &ImageProcessorConfig::default(),
        PaddingSide::Right,
    )
    .unwrap();
    let theirs = fixture_batch(&dir);
    assert!(ours.input_ids.equal(&theirs.input_ids), "input_ids differ");
    assert!(
        ours.attention_mask.equal(&theirs.attention_mask),
        "attention_mask differs"
    );
    assert_eq!(ours.image_grid_thw, theirs.image_grid_thw);
    let max_diff = (patches(&ours) - patches(&theirs))
        .abs()
        .max()
        .double_value(&[]);
    println!("pixel_values max |diff| = {max_diff:.3e}");
    assert!(max_diff <= 1e-6, "pixel_values differ by {max_diff}");
    // Asked to patchify where the model runs, a batch that mixes image sizes (this one has a
    // non-square view) is patchified on the host all the same.
    let deferred = preprocess::build_batch_with(
        &samples,
        &tokenizer,
        &ImageProcessorConfig::default(),
        PaddingSide::Right,
        PixelStage::Device,
    )
    .unwrap();
    assert!(matches!(deferred.pixel_values, Pixels::Patches(_)));
    assert!(deferred.input_ids.equal(&theirs.input_ids));
    assert_eq!(deferred.image_grid_thw, theirs.image_grid_thw);
    let max_diff = (patches(&deferred) - patches(&theirs))
        .abs()
        .max()
        .double_value(&[]);
    assert!(
        max_diff <= 1e-6,
        "deferred pixel_values differ by {max_diff}"
    );
}

fn patches(batch: &MultimodalBatch) -> Tensor {
    batch.pixel_values.patches(Device::Cpu).unwrap()
}

#[test]
fn full_0p8b_config_has_the_parameter_count_of_transformers() {
    let output = sgwam_tests::run_python("qwen3_5_fixture.py", &["--param-count-0p8b"]).unwrap();
    let expected: serde_json::Value = serde_json::from_str(output.trim()).unwrap();
    let expected = expected["params"].as_i64().unwrap();
    let config = sgwam_trainer::qwen3_5::Qwen3_5Config::qwen3_5_0p8b();
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let _model = Qwen3_5Model::new(&vs.root(), &config);
    let ours: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
    println!("Qwen3.5-0.8B parameters: ours {ours}, transformers {expected}");
    assert_eq!(ours, expected);
}

#[test]
fn a_broken_checkpoint_names_the_tensor() {
    let dir = fixture();
    let source = read_tensors(&dir.join("model/model.safetensors")).unwrap();
    let scratch = tempdir("broken-checkpoint");
    std::fs::copy(dir.join("model/config.json"), scratch.join("config.json")).unwrap();
    let write = |tensors: Vec<(String, Tensor)>| {
        let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        Tensor::write_safetensors(&refs, scratch.join("model.safetensors")).unwrap();
    };
    let victim = "model.language_model.layers.0.linear_attn.A_log";

    let mut missing: Vec<(String, Tensor)> = source
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    missing.retain(|(n, _)| n != victim);
    write(missing);
    let err = Qwen3_5Model::from_pretrained(&scratch, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains(victim) && err.contains("missing"), "{err}");

    let mut reshaped: Vec<(String, Tensor)> = source
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    for (name, tensor) in &mut reshaped {
        if name == victim {
            *tensor = Tensor::zeros([3], (Kind::Float, Device::Cpu));
        }
    }
    write(reshaped);
    let err = Qwen3_5Model::from_pretrained(&scratch, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains(victim) && err.contains("shape"), "{err}");

    let mut extra: Vec<(String, Tensor)> = source
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    extra.push((
        "model.language_model.layers.9.mlp.up_proj.weight".into(),
        Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    ));
    extra.push((
        "mtp.layers.0.norm.weight".into(),
        Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    ));
    write(extra);
    let err = Qwen3_5Model::from_pretrained(&scratch, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("layers.9.mlp.up_proj.weight") && err.contains("unexpected"),
        "{err}"
    );

    // A truncated file is refused with its name, not a crash.
    let bytes = std::fs::read(dir.join("model/model.safetensors")).unwrap();
    std::fs::write(scratch.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let err = Qwen3_5Model::from_pretrained(&scratch, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn a_malformed_config_and_a_bad_image_are_named() {
    let dir = fixture();
    let scratch = tempdir("malformed-config");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("model/config.json")).unwrap())
            .unwrap();
    config["text_config"]["linear_num_value_heads"] = serde_json::json!("four");
    std::fs::write(scratch.join("config.json"), config.to_string()).unwrap();
    let err = Qwen3_5Model::from_pretrained(&scratch, Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("text_config.linear_num_value_heads"), "{err}");
    assert!(err.contains("config.json"), "{err}");

    let bad_image = scratch.join("not-an-image.png");
    std::fs::write(&bad_image, b"these bytes are not a PNG").unwrap();
    let err = RgbImage::open(&bad_image).unwrap_err().to_string();
    assert!(err.contains("not-an-image.png"), "{err}");
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sgwam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Two camera views and an instruction the fixture's tokenizer splits into its own merges.
fn observation() -> sgwam_trainer::serving::PolicyInput {
    let view = |salt: u8| sgwam_dataset::RgbImage {
        height: 32,
        width: 32,
        data: (0..32 * 32 * 3)
            .map(|i: u32| (i as u8).wrapping_mul(salt))
            .collect(),
    };
    sgwam_trainer::serving::PolicyInput {
        images: vec![view(7), view(13)],
        instruction: "pick up the red block and place it on the plate".into(),
        state: Vec::new(),
    }
}

#[test]
fn a_checkpoint_serves_probes_and_exports_after_its_backbone_folder_is_deleted() {
    use sgwam_trainer::checkpoint::{CheckpointRoot, open_checkpoint};
    use sgwam_trainer::serving::{ServedPolicy, export_policy, policy_from_checkpoint};
    use sgwam_trainer::train::config::DataConfig;
    use sgwam_trainer::train::probe::ConditioningProbe;
    use sgwam_trainer::train::trainer::checkpoint_tokenizer_file;
    use sgwam_trainer::train::{TrainConfig, Trainer};

    let scratch = tempdir("served-without-backbone");
    let backbone = scratch.join("backbone");
    std::fs::create_dir_all(&backbone).unwrap();
    for entry in std::fs::read_dir(fixture().join("model")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), backbone.join(entry.file_name())).unwrap();
    }
    let tokenizer = std::fs::read(backbone.join("tokenizer.json")).unwrap();
    let mut config = TrainConfig::demo();
    config.model.backbone.pretrained = Some(backbone.clone());
    config.train.batch_size = 2;
    config.optim.warmup_steps = 0;
    config.data = DataConfig::Synthetic {
        episodes: 4,
        image_size: 32,
        seed: 2,
    };
    let mut trainer = Trainer::new(config, Device::Cpu).unwrap();
    trainer.train_step().unwrap();
    let url = trainer
        .save_checkpoint(&CheckpointRoot::local(scratch.join("checkpoints")))
        .unwrap();
    let predict = |policy: &ServedPolicy| {
        tch::manual_seed(3);
        policy.predict(&[observation()]).unwrap()
    };
    let expected = predict(&ServedPolicy::load(&url, Device::Cpu, None).unwrap());

    std::fs::remove_dir_all(&backbone).unwrap();
    let checkpoint = open_checkpoint(&url).unwrap();
    assert_eq!(
        std::fs::read(checkpoint.file_path("tokenizer.json").unwrap()).unwrap(),
        tokenizer,
        "the checkpoint holds the backbone's tokenizer unchanged"
    );
    assert!(checkpoint.has_file("backbone_config.json"));
    let served = ServedPolicy::load(&url, Device::Cpu, None).unwrap();
    let trained = trainer.policy.variables();
    for (name, tensor) in served.policy.variables() {
        assert!(
            tensor.equal(&trained[&name]),
            "{name} is not the trained value"
        );
    }
    assert_eq!(predict(&served), expected);

    let mut probe = ConditioningProbe::with_data(&checkpoint, None, 2, Device::Cpu).unwrap();
    let report = probe.run(1).unwrap();
    assert_eq!(report.samples, 2);

    let (policy, config) = policy_from_checkpoint(&checkpoint, Device::Cpu).unwrap();
    let export = scratch.join("export");
    let tokenizer_file = checkpoint_tokenizer_file(&checkpoint, &config).unwrap();
    export_policy(&policy, tokenizer_file.as_deref(), export.to_str().unwrap()).unwrap();
    let exported = ServedPolicy::load(export.to_str().unwrap(), Device::Cpu, None).unwrap();
    // The export has no store statistics and keeps images at their size: compare it with
    // the checkpoint's policy on inputs already at the training size.
    assert_eq!(predict(&exported), expected);
    let _ = std::fs::remove_dir_all(&scratch);
}
