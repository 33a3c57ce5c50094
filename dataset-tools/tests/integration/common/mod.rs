//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use sgwam_dataset::store::{Frame, StoreWriter, WriterConfig};
use sgwam_dataset::{ImageCodec, ImageOrientation, ImageSize, Manifest, RgbImage};

/// A fresh, empty directory path (not created) under the temp dir.
pub fn temp_path(name: &str) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let dir = std::env::temp_dir()
        .join(format!("sgwam-dataset-it-{}", std::process::id()))
        .join(format!("{name}-{n}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// A frame image whose pixels encode (episode, frame, view), so tests can tell frames apart.
pub fn marked_image(size: ImageSize, episode: u64, frame: u64, view: u8) -> RgbImage {
    let mut image = RgbImage::new(size);
    for y in 0..size.height {
        for x in 0..size.width {
            image.set_pixel(
                x,
                y,
                [
                    episode as u8,
                    frame as u8,
                    view.wrapping_mul(50).wrapping_add((x + y) as u8),
                ],
            );
        }
    }
    image
}

/// The action stored at (episode, frame): distinct and easy to predict.
pub fn marked_action(episode: u64, frame: u64) -> [f32; 7] {
    let e = episode as f32;
    let t = frame as f32;
    [
        t,
        -t,
        e,
        0.1 * t,
        0.0,
        e + t,
        if frame.is_multiple_of(2) { -1.0 } else { 1.0 },
    ]
}

/// Writer settings for the small test stores.
pub fn writer_config(size: ImageSize, codec: ImageCodec, max_shard_bytes: u64) -> WriterConfig {
    WriterConfig {
        codec,
        max_shard_bytes,
        orientation: ImageOrientation::Rotated180,
        fps: 20.0,
        main_camera: size,
        wrist_camera: size,
        state_dim: 3,
        created_by: "integration test".into(),
        overwrite: false,
    }
}

/// Writes a store with the given episode lengths and marked frames.
pub fn write_marked_store(
    url: &str,
    lengths: &[u64],
    size: ImageSize,
    max_shard_bytes: u64,
) -> Manifest {
    let mut writer =
        StoreWriter::create(url, writer_config(size, ImageCodec::Png, max_shard_bytes)).unwrap();
    for (episode, &length) in lengths.iter().enumerate() {
        let episode = episode as u64;
        writer
            .begin_episode(
                &format!("task {}", episode % 3),
                Some(format!("test:{episode}")),
            )
            .unwrap();
        for frame in 0..length {
            let main = marked_image(size, episode, frame, 0);
            let wrist = marked_image(size, episode, frame, 1);
            let state = [episode as f32, frame as f32, 1.0];
            writer
                .push_frame(Frame {
                    main: &main,
                    wrist: &wrist,
                    action: marked_action(episode, frame),
                    state: &state,
                })
                .unwrap();
        }
        writer.end_episode().unwrap();
    }
    writer.finish().unwrap()
}

/// Runs `tests/python/<script>` with the project's Python (`SGWAM_PYTHON`, else the
/// workspace `.venv`, else `python3`) to write fixtures into a fresh directory.
pub fn python_fixtures(script: &str, name: &str) -> PathBuf {
    python_fixtures_with(script, name, &[])
}

/// [`python_fixtures`] with extra arguments after the output directory.
pub fn python_fixtures_with(script: &str, name: &str, extra: &[&str]) -> PathBuf {
    // The workspace root: this module also serves the command's tests, one folder deeper.
    let workspace = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .find(|dir| dir.join("tests/python").is_dir())
        .expect("tests/python above the crate")
        .to_owned();
    let python = std::env::var("SGWAM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|_| {
            let venv = workspace.join(".venv/bin/python");
            if venv.exists() {
                venv
            } else {
                PathBuf::from("python3")
            }
        });
    let out = temp_path(name);
    let status = std::process::Command::new(&python)
        .arg(workspace.join("tests/python").join(script))
        .arg(&out)
        .args(extra)
        .status()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    assert!(
        status.success(),
        "{script} failed; it needs numpy, h5py and pyarrow (scripts/requirements.txt)"
    );
    out
}
