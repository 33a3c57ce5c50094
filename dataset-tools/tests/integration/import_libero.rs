//! LIBERO HDF5 import against fixtures written by h5py in the public files' layouts.
#![cfg(feature = "import-libero")]

use crate::common::*;
use sgwam_dataset::import::libero::{LiberoImportConfig, import_libero};
use sgwam_dataset::{DatasetError, ImageOrientation, ImageSize, StoreReader};

fn expected_pixel(view: u64, demo: u64, t: u64, y: u64, x: u64, c: u64) -> u8 {
    ((demo * 31 + t * 7 + y * 3 + x * 5 + c * 11 + view * 13) % 256) as u8
}

fn expected_action(demo: u64, t: u64) -> [f32; 7] {
    std::array::from_fn(|d| ((((demo * 7 + t * 3 + d as u64) % 17) as f64 - 8.0) / 8.0) as f32)
}

fn expected_state(t: u64) -> Vec<f32> {
    let mut state: Vec<f32> = (0..6)
        .map(|k| ((t * 10 + k) as f64 / 16.0) as f32)
        .collect();
    let g = 0.04 * (t % 2) as f64;
    state.extend([g as f32, (-g) as f32]);
    state
}

fn import(dir: &std::path::Path) -> (String, Result<sgwam_dataset::Manifest, DatasetError>) {
    let out = temp_path("libero-store");
    let url = out.to_str().unwrap().to_owned();
    let config = LiberoImportConfig {
        inputs: vec![dir.to_owned()],
        ..LiberoImportConfig::default()
    };
    let result = import_libero(&url, &config, |_| {});
    (url, result)
}

fn check_store(url: &str, demos: &[(u64, u64)], size: u32, instruction: &str) {
    let reader = StoreReader::open(url).unwrap();
    let manifest = reader.manifest();
    assert_eq!(manifest.orientation, ImageOrientation::RawHdf5Unrotated);
    assert_eq!(manifest.main_camera, ImageSize::square(size));
    assert_eq!(manifest.state_dim, 8);
    assert_eq!(manifest.episodes.len(), demos.len());
    for (episode, &(demo, length)) in demos.iter().enumerate() {
        let episode = episode as u64;
        assert_eq!(reader.episode(episode).unwrap().n_frames, length);
        assert_eq!(reader.instruction(episode).unwrap(), instruction);
        assert!(
            reader
                .episode(episode)
                .unwrap()
                .source
                .as_ref()
                .unwrap()
                .ends_with(&format!(":demo_{demo}"))
        );
        for t in 0..length {
            let record = reader.read_frame(episode, t).unwrap();
            assert_eq!(record.action, expected_action(demo, t), "demo {demo} t {t}");
            assert_eq!(record.state, expected_state(t), "demo {demo} t {t}");
            for (view, image) in [(0, &record.main), (1, &record.wrist)] {
                for (y, x) in [(0, 0), (5, 9), (size as u64 - 1, size as u64 - 2)] {
                    let pixel = image.pixel(x as u32, y as u32);
                    for (c, &value) in pixel.iter().enumerate() {
                        assert_eq!(
                            value,
                            expected_pixel(view, demo, t, y, x, c as u64),
                            "view {view} demo {demo} t {t} ({y},{x})"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn original_and_no_noops_files_import_frame_by_frame() {
    let fixtures = python_fixtures("make_libero_hdf5.py", "libero-fixtures");
    let (url, result) = import(&fixtures.join("original"));
    result.unwrap();
    // problem_info wins over the file name, with LIBERO's stray quotes stripped.
    check_store(&url, &[(0, 4), (1, 6)], 128, "turn on the stove");

    let (url, result) = import(&fixtures.join("no_noops"));
    result.unwrap();
    check_store(
        &url,
        &[(0, 3), (2, 5), (5, 4)],
        256,
        "pick up the black bowl",
    );

    // Bad inputs: each error names the file, the demo and the key, and leaves no store.
    let cases = [
        ("truncated", None, None),
        ("missing_key", Some("demo_1"), Some("obs/eye_in_hand_rgb")),
        ("length_mismatch", Some("demo_1"), Some("obs/ee_states")),
        ("nan_action", Some("demo_0"), Some("actions")),
    ];
    for (case, demo, key) in cases {
        let (url, result) = import(&fixtures.join(case));
        let err = result.unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"),
            "{case}: {message}"
        );
        if let Some(demo) = demo {
            assert!(
                message.contains(&format!("episode {demo}")),
                "{case}: {message}"
            );
        }
        if let Some(key) = key {
            assert!(message.contains(key), "{case}: {message}");
        }
        assert!(
            !std::path::Path::new(&url).exists(),
            "{case}: a failed import left {url}"
        );
    }
}
