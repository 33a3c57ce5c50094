//! LeRobot import against v2.1 and v3.0 fixtures written by pyarrow in LeRobot's layouts.
#![cfg(feature = "import-lerobot")]

use crate::common::*;
use sgwam_dataset::import::lerobot::{LeRobotImportConfig, import_lerobot};
use sgwam_dataset::{DatasetError, ImageOrientation, ImageSize, Manifest, StoreReader};

const TASKS: [&str; 2] = [
    "pick up the black bowl and place it on the plate",
    "open the top drawer",
];

fn expected_pixel(view: u64, episode: u64, t: u64, y: u64, x: u64, c: u64) -> u8 {
    ((episode * 31 + t * 7 + y * 3 + x * 5 + c * 11 + view * 13) % 256) as u8
}

fn expected_action(episode: u64, t: u64) -> [f32; 7] {
    std::array::from_fn(|d| ((((episode * 7 + t * 3 + d as u64) % 17) as f64 - 8.0) / 8.0) as f32)
}

fn expected_state(t: u64) -> Vec<f32> {
    (0..8)
        .map(|k| ((t * 10 + k) as f64 / 16.0) as f32)
        .collect()
}

fn import(root: &std::path::Path) -> (String, Result<Manifest, DatasetError>) {
    let url = temp_path("lerobot-store").to_str().unwrap().to_owned();
    let config = LeRobotImportConfig {
        root: root.to_owned(),
        ..LeRobotImportConfig::default()
    };
    let result = import_lerobot(&url, &config, |_| {});
    (url, result)
}

fn check_store(url: &str, lengths: &[u64], pixel_exact: bool) {
    let reader = StoreReader::open(url).unwrap();
    let manifest = reader.manifest();
    assert_eq!(manifest.orientation, ImageOrientation::Rotated180);
    assert_eq!(manifest.main_camera, ImageSize::square(32));
    assert_eq!(manifest.state_dim, 8);
    assert_eq!(manifest.fps, 10.0);
    assert_eq!(manifest.episodes.len(), lengths.len());
    for (episode, &length) in lengths.iter().enumerate() {
        let e = episode as u64;
        assert_eq!(reader.episode(e).unwrap().n_frames, length);
        assert_eq!(reader.instruction(e).unwrap(), TASKS[episode % 2]);
        for t in 0..length {
            let record = reader.read_frame(e, t).unwrap();
            assert_eq!(record.action, expected_action(e, t), "episode {e} t {t}");
            assert_eq!(record.state, expected_state(t), "episode {e} t {t}");
            if pixel_exact {
                for (view, image) in [(0, &record.main), (1, &record.wrist)] {
                    for (y, x) in [(0u64, 0u64), (7, 19), (31, 30)] {
                        let pixel = image.pixel(x as u32, y as u32);
                        for (c, &value) in pixel.iter().enumerate() {
                            assert_eq!(
                                value,
                                expected_pixel(view, e, t, y, x, c as u64),
                                "view {view} e {e} t {t}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn v21_and_v30_datasets_import_frame_by_frame_and_bad_input_is_named() {
    let fixtures = python_fixtures("make_lerobot.py", "lerobot-fixtures");
    let (url, result) = import(&fixtures.join("v21_images"));
    result.unwrap();
    check_store(&url, &[4, 6], true);

    let (url, result) = import(&fixtures.join("v30_images"));
    result.unwrap();
    check_store(&url, &[3, 5, 4], true);

    let cases = [
        ("damaged_parquet", "episode_000001.parquet", None, None),
        (
            "nan_action",
            "episode_000001.parquet",
            Some("1"),
            Some("actions"),
        ),
        (
            "length_mismatch",
            "episode_000001.parquet",
            Some("1"),
            Some("length"),
        ),
        ("missing_key", "episode_000000.parquet", None, Some("state")),
    ];
    for (case, file, episode, key) in cases {
        let (url, result) = import(&fixtures.join(case));
        let message = result.unwrap_err().to_string();
        assert!(message.contains(file), "{case}: {message}");
        if let Some(episode) = episode {
            assert!(
                message.contains(&format!("episode {episode}")),
                "{case}: {message}"
            );
        }
        if let Some(key) = key {
            assert!(message.contains(&format!("{key:?}")), "{case}: {message}");
        }
        assert!(
            !std::path::Path::new(&url).exists(),
            "{case}: a failed import left {url}"
        );
    }
}

/// The frames of make_lerobot.py's lossy-video fixture (smooth, so codecs keep them close).
#[cfg(feature = "import-lerobot-video")]
fn smooth_pixel(view: u64, episode: u64, t: u64, y: u64, x: u64, c: u64) -> u8 {
    (30 + 4 * (t + 3 * episode) + x + y / 2 + 30 * c + 20 * view).min(255) as u8
}

#[cfg(feature = "import-lerobot-video")]
#[test]
fn v30_videos_decode_av1_and_h264_frame_by_frame() {
    let fixtures = python_fixtures_with("make_lerobot.py", "lerobot-video-fixtures", &["--video"]);
    let (url, result) = import(&fixtures.join("v30_video"));
    result.unwrap();
    let reader = StoreReader::open(&url).unwrap();
    let lengths = [5u64, 7];
    assert_eq!(reader.manifest().episodes.len(), 2);
    for (e, &length) in lengths.iter().enumerate() {
        let e = e as u64;
        assert_eq!(reader.episode(e).unwrap().n_frames, length);
        for t in 0..length {
            let record = reader.read_frame(e, t).unwrap();
            assert_eq!(record.action, expected_action(e, t));
            // Main view is AV1 (libsvtav1, crf 30), wrist view H.264: lossy, so compare the
            // mean error over the frame; a wrong frame is off by >= 4 levels everywhere.
            for (view, image) in [(0u64, &record.main), (1, &record.wrist)] {
                let mut total = 0u64;
                for y in 0..64u64 {
                    for x in 0..64u64 {
                        let pixel = image.pixel(x as u32, y as u32);
                        for c in 0..3 {
                            total += pixel[c as usize].abs_diff(smooth_pixel(view, e, t, y, x, c))
                                as u64;
                        }
                    }
                }
                let mean = total as f64 / (64.0 * 64.0 * 3.0);
                assert!(
                    mean < 2.5,
                    "episode {e} frame {t} view {view}: mean error {mean:.2}"
                );
            }
        }
    }
}
