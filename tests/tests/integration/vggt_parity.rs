//! Parity of the Rust VGGT teacher with the official implementation (facebookresearch/vggt,
//! released code) on the committed fixture `tests/fixtures/vggt/` (see its README): a small
//! random-weight aggregator, two frames of different sizes, the official outputs.

use std::collections::BTreeMap;
use std::path::PathBuf;

use sgwam_tests::{read_tensors, relative_error, repo_root};
use sgwam_trainer::vggt::{VggtConfig, VggtTeacher, preprocess_frames};
use tch::{Device, Kind, Tensor};

fn fixture() -> PathBuf {
    repo_root().join("tests/fixtures/vggt")
}

fn teacher(kind: Kind) -> VggtTeacher {
    let (teacher, report) =
        VggtTeacher::from_dir(&fixture().join("model"), Device::Cpu, kind).unwrap();
    assert_eq!(report.loaded, teacher.parameter_shapes().len());
    assert!(
        !report.ignored.is_empty() && report.ignored.iter().all(|n| n.starts_with("camera_head.")),
        "the camera head is ignored: {:?}",
        report.ignored
    );
    teacher
}

/// The fixture's frames, preprocessed, `[2, 3, 518, 518]`.
fn images() -> Tensor {
    let inputs = read_tensors(&fixture().join("inputs.safetensors")).unwrap();
    let frames: Vec<Tensor> = (0..2)
        .map(|i| preprocess_frames(&inputs[&format!("frame{i}")].unsqueeze(0), 518).unwrap())
        .collect();
    Tensor::cat(&frames, 0)
}

#[test]
fn features_match_the_official_aggregator_in_fp32() {
    let reference = read_tensors(&fixture().join("reference.safetensors")).unwrap();
    let images = images();
    let rows = images.narrow(2, 0, 8);
    let error = relative_error(&rows, &reference["preprocessed_rows"]);
    println!("relative error of the bicubic antialiased resize = {error:.3e}");
    assert!(error <= 1e-6, "preprocessing relative error {error}");

    let teacher = teacher(Kind::Float);
    let features = teacher.features_of_images(&images).unwrap();
    assert_eq!(features.size(), [2, 64, 64]);
    let error = relative_error(&features, &reference["features"]);
    println!("relative error of the pooled teacher features (fp32) = {error:.3e}");
    assert!(error <= 1e-4, "features relative error {error}");

    let final_layer = teacher
        .final_layer(&images.narrow(0, 0, 1).unsqueeze(1))
        .unwrap();
    let expected = &reference["final_layer_frame0"];
    let ours = final_layer.get(0).get(0).narrow(0, 0, expected.size()[0]);
    let error = relative_error(&ours, expected);
    println!("relative error of the final layer's special tokens and first row = {error:.3e}");
    assert!(error <= 1e-4, "final layer relative error {error}");
}

#[test]
fn the_whole_pipeline_from_uint8_frames_matches() {
    // `features` resizes each frame itself: the path the cache builder takes.
    let reference = read_tensors(&fixture().join("reference.safetensors")).unwrap();
    let inputs = read_tensors(&fixture().join("inputs.safetensors")).unwrap();
    let teacher = teacher(Kind::Float);
    for i in 0..2 {
        let features = teacher
            .features(&inputs[&format!("frame{i}")].unsqueeze(0))
            .unwrap();
        let error = relative_error(&features.get(0), &reference["features"].get(i));
        assert!(error <= 1e-4, "frame {i}: relative error {error}");
    }
}

#[test]
fn a_two_frame_sequence_matches_the_official_one() {
    // Frame 1 of a 2-frame sequence takes the other-frame camera and register tokens and its
    // global attention spans both frames; its features differ from frame 1 alone by ~3%.
    let reference = read_tensors(&fixture().join("reference.safetensors")).unwrap();
    let teacher = teacher(Kind::Float);
    let final_layer = teacher.final_layer(&images().unsqueeze(0)).unwrap();
    assert_eq!(final_layer.size(), [1, 2, 5 + 37 * 37, 64]);
    let pooled = teacher.pool(&final_layer);
    let error = relative_error(&pooled, &reference["sequence_features"]);
    println!("relative error of the 2-frame sequence's features (fp32) = {error:.3e}");
    assert!(error <= 1e-4, "sequence relative error {error}");
    let alone = relative_error(&reference["sequence_features"], &reference["features"]);
    assert!(
        alone > 1e-2,
        "the fixture must tell sequences from single frames ({alone})"
    );
}

#[test]
fn bf16_stays_close_to_the_official_bf16_drift() {
    let reference = read_tensors(&fixture().join("reference.safetensors")).unwrap();
    let teacher = teacher(Kind::BFloat16);
    let features = teacher.features_of_images(&images()).unwrap();
    assert_eq!(features.kind(), Kind::Float);
    let fp32 = &reference["features"];
    let ours = relative_error(&features, fp32);
    let official = relative_error(&reference["features_bf16_autocast"], fp32);
    println!(
        "bf16 relative error vs fp32: ours (bf16 weights) {ours:.3e}, official autocast {official:.3e}"
    );
    // Ours runs everything in bf16 (weights too); autocast keeps LayerNorm, softmax and the
    // weights in fp32, so ours drifts more, but stays at bf16's scale (2^-8 = 3.9e-3 per
    // rounding, a few percent after the blocks).
    assert!(ours <= 3e-2, "bf16 relative error {ours}");
}

#[test]
fn the_1b_preset_has_the_released_names_and_shapes() {
    let text = std::fs::read_to_string(fixture().join("vggt_1b_parameters.json")).unwrap();
    let expected: BTreeMap<String, Vec<i64>> = serde_json::from_str(&text).unwrap();
    // Built in bf16 to halve the memory of this check (1.8 GB).
    let teacher = VggtTeacher::new(&VggtConfig::vggt_1b(), Device::Cpu, Kind::BFloat16);
    let ours: BTreeMap<String, Vec<i64>> = teacher.parameter_shapes().into_iter().collect();
    let missing: Vec<&String> = expected.keys().filter(|k| !ours.contains_key(*k)).collect();
    let extra: Vec<&String> = ours.keys().filter(|k| !expected.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, extra {extra:?}"
    );
    assert_eq!(ours, expected);
    let count: i64 = ours.values().map(|s| s.iter().product::<i64>()).sum();
    println!("VGGT-1B aggregator parameters: {count}");
    assert_eq!(count, 909_112_320);
}
