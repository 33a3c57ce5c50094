//! The store format end to end: write, read back frame by frame, bounded shards, atomic
//! publishing, and damage detection.

use crate::common::*;
use sgwam_dataset::store::{Frame, StoreWriter};
use sgwam_dataset::{DatasetError, ImageCodec, ImageSize, StoreReader, validate_store};

#[test]
fn every_frame_reads_back_exactly() {
    let path = temp_path("roundtrip");
    let url = path.to_str().unwrap();
    let size = ImageSize {
        height: 12,
        width: 16,
    };
    let lengths = [5, 1, 9, 3];
    let manifest = write_marked_store(url, &lengths, size, 1 << 20);
    assert_eq!(manifest.total_frames, 18);
    assert_eq!(manifest.tasks.len(), 3);
    let reader = StoreReader::open(url).unwrap();
    for (episode, &length) in lengths.iter().enumerate() {
        let episode = episode as u64;
        assert_eq!(reader.episode(episode).unwrap().n_frames, length);
        assert_eq!(
            reader.instruction(episode).unwrap(),
            format!("task {}", episode % 3)
        );
        for frame in 0..length {
            let record = reader.read_frame(episode, frame).unwrap();
            assert_eq!(record.main, marked_image(size, episode, frame, 0));
            assert_eq!(record.wrist, marked_image(size, episode, frame, 1));
            assert_eq!(record.action, marked_action(episode, frame));
            assert_eq!(record.state, vec![episode as f32, frame as f32, 1.0]);
        }
    }
    let err = reader.read_frame(1, 1).unwrap_err();
    assert!(matches!(err, DatasetError::OutOfRange { .. }), "{err}");
    // Statistics cover every frame.
    assert_eq!(manifest.action_stats.count, 18);
    assert_eq!(manifest.action_stats.max[0], 8.0);
    assert_eq!(manifest.state_stats.min[2], 1.0);
}

#[test]
fn shards_stay_bounded_and_episodes_may_span_them() {
    let path = temp_path("bounded");
    let url = path.to_str().unwrap();
    let size = ImageSize::square(16);
    let manifest = write_marked_store(url, &[30, 30], size, 4096);
    assert!(
        manifest.shards.len() > 4,
        "{} shards",
        manifest.shards.len()
    );
    let largest_record = 2 * 1024;
    for shard in &manifest.shards {
        // Bound plus at most one record, header and index.
        assert!(
            shard.bytes < 4096 + largest_record as u64 + 2048,
            "{} is {} bytes",
            shard.path,
            shard.bytes
        );
    }
    let spanning = manifest.episodes.iter().filter(|e| {
        manifest
            .shards
            .iter()
            .filter(|s| s.segments.iter().any(|g| g.episode == e.episode))
            .count()
            > 1
    });
    assert!(spanning.count() > 0);
    let reader = StoreReader::open(url).unwrap();
    for frame in 0..30 {
        assert_eq!(
            reader.read_frame(1, frame).unwrap().main,
            marked_image(size, 1, frame, 0)
        );
    }
    let report = validate_store(url, true, |_, _, _| {}).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.frames_checked, 60);
}

#[test]
fn raw_and_jpeg_codecs_also_round_trip() {
    let size = ImageSize::square(8);
    for codec in [ImageCodec::Raw, ImageCodec::Jpeg { quality: 95 }] {
        let path = temp_path("codec");
        let url = path.to_str().unwrap();
        let mut writer = StoreWriter::create(url, writer_config(size, codec, 1 << 20)).unwrap();
        writer.begin_episode("t", None).unwrap();
        let image = marked_image(size, 1, 2, 0);
        writer
            .push_frame(Frame {
                main: &image,
                wrist: &image,
                action: [0.0; 7],
                state: &[0.0; 3],
            })
            .unwrap();
        writer.finish().unwrap();
        let record = StoreReader::open(url).unwrap().read_frame(0, 0).unwrap();
        assert_eq!(record.main.size(), size);
        if codec == ImageCodec::Raw {
            assert_eq!(record.main, image);
        }
    }
}

#[test]
fn an_unfinished_write_leaves_no_store() {
    let path = temp_path("unfinished");
    let url = path.to_str().unwrap().to_owned();
    {
        let mut writer = StoreWriter::create(
            &url,
            writer_config(ImageSize::square(8), ImageCodec::Png, 100),
        )
        .unwrap();
        writer.begin_episode("t", None).unwrap();
        let image = marked_image(ImageSize::square(8), 0, 0, 0);
        for _ in 0..10 {
            writer
                .push_frame(Frame {
                    main: &image,
                    wrist: &image,
                    action: [0.0; 7],
                    state: &[0.0; 3],
                })
                .unwrap();
        }
        // Shards were written (the bound is tiny), but the writer is dropped unfinished.
        assert!(path.join("shards").exists());
    }
    assert!(!path.exists(), "the directory the writer created is gone");
    let err = StoreReader::open(&url).unwrap_err();
    assert!(matches!(err, DatasetError::NotFound { .. }), "{err}");
}

#[test]
fn existing_stores_are_kept_unless_overwritten() {
    let path = temp_path("overwrite");
    let url = path.to_str().unwrap();
    let size = ImageSize::square(8);
    let first = write_marked_store(url, &[2], size, 1 << 20);
    let err = StoreWriter::create(url, writer_config(size, ImageCodec::Png, 1 << 20))
        .err()
        .unwrap();
    assert!(matches!(err, DatasetError::AlreadyExists { .. }), "{err}");
    let mut config = writer_config(size, ImageCodec::Png, 1 << 20);
    config.overwrite = true;
    let mut writer = StoreWriter::create(url, config).unwrap();
    writer.begin_episode("new", None).unwrap();
    let image = marked_image(size, 9, 9, 0);
    writer
        .push_frame(Frame {
            main: &image,
            wrist: &image,
            action: [0.0; 7],
            state: &[0.0; 3],
        })
        .unwrap();
    let second = writer.finish().unwrap();
    assert_ne!(first.content_hash, second.content_hash);
    assert!(
        !path.join("shards").join(&first.generation).exists(),
        "old generation deleted"
    );
    assert_eq!(
        StoreReader::open(url).unwrap().instruction(0).unwrap(),
        "new"
    );
}

#[test]
fn a_damaged_record_fails_the_read_and_validate_names_the_shard() {
    let path = temp_path("damaged");
    let url = path.to_str().unwrap();
    let size = ImageSize::square(16);
    let manifest = write_marked_store(url, &[10, 10], size, 6000);
    let victim = &manifest.shards[1];
    let shard_file = path.join(&victim.path);
    let mut bytes = std::fs::read(&shard_file).unwrap();
    bytes[40] ^= 0xFF; // inside the first record
    std::fs::write(&shard_file, &bytes).unwrap();

    let reader = StoreReader::open(url).unwrap(); // the index is intact
    let segment = victim.segments[0];
    let err = reader
        .read_images(segment.episode, segment.first_frame)
        .unwrap_err();
    let message = err.to_string();
    assert!(message.contains(&victim.path), "{message}");
    assert!(
        message.contains(&format!("episode {}", segment.episode)),
        "{message}"
    );

    let report = validate_store(url, false, |_, _, _| {}).unwrap();
    assert!(!report.is_ok());
    assert!(
        report.problems.iter().all(|p| p.shard == victim.path),
        "{:?}",
        report.problems
    );
    assert!(report.problems.iter().any(|p| p.message.contains("sha256")));
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.frame == Some(segment.first_frame))
    );
}

/// Changes the store's fps in its manifest behind the content hash's back; returns the
/// manifest's path and its text as written.
fn tamper_with_the_manifest(store: &std::path::Path) -> (std::path::PathBuf, String) {
    let manifest_file = store.join("manifest.json");
    let text = std::fs::read_to_string(&manifest_file).unwrap();
    std::fs::write(
        &manifest_file,
        text.replace("\"fps\": 20.0", "\"fps\": 10.0"),
    )
    .unwrap();
    (manifest_file, text)
}

/// Serving a policy needs its training store's statistics, not its frames: the manifest
/// reads on its own, still checked, where the shards are gone.
#[test]
fn the_manifest_reads_without_the_shards() {
    let path = temp_path("manifest-only");
    let url = path.to_str().unwrap();
    let written = write_marked_store(url, &[4, 2], ImageSize::square(8), 1 << 20);
    std::fs::remove_dir_all(path.join("shards")).unwrap();
    assert!(
        StoreReader::open(url).is_err(),
        "opening the store reads every shard"
    );
    let manifest = StoreReader::read_manifest(url).unwrap();
    assert_eq!(manifest.action_stats.count, written.action_stats.count);
    assert_eq!(manifest.action_stats.max, written.action_stats.max);
    tamper_with_the_manifest(&path);
    let err = StoreReader::read_manifest(url).unwrap_err();
    assert!(err.to_string().contains("content_hash"), "{err}");
    let err = StoreReader::read_manifest(path.join("missing").to_str().unwrap()).unwrap_err();
    assert!(matches!(err, DatasetError::NotFound { .. }), "{err}");
}

#[test]
fn a_truncated_shard_or_a_tampered_manifest_is_an_error_not_a_panic() {
    let path = temp_path("truncated");
    let url = path.to_str().unwrap();
    let manifest = write_marked_store(url, &[6], ImageSize::square(8), 1 << 20);
    let shard_file = path.join(&manifest.shards[0].path);
    let bytes = std::fs::read(&shard_file).unwrap();
    std::fs::write(&shard_file, &bytes[..bytes.len() / 2]).unwrap();
    let err = StoreReader::open(url).unwrap_err();
    assert!(err.to_string().contains(&manifest.shards[0].path), "{err}");
    let report = validate_store(url, false, |_, _, _| {}).unwrap();
    assert_eq!(report.problems[0].shard, manifest.shards[0].path);

    let (manifest_file, text) = tamper_with_the_manifest(&path);
    let err = StoreReader::open(url).unwrap_err();
    assert!(err.to_string().contains("content_hash"), "{err}");
    std::fs::write(
        &manifest_file,
        text.replace("\"format_version\": 1", "\"format_version\": 99"),
    )
    .unwrap();
    let err = StoreReader::open(url).unwrap_err();
    assert!(
        matches!(err, DatasetError::UnsupportedVersion { found: 99, .. }),
        "{err}"
    );
}

#[test]
fn bad_frames_are_rejected_by_the_writer() {
    let path = temp_path("reject");
    let size = ImageSize::square(8);
    let mut writer = StoreWriter::create(
        path.to_str().unwrap(),
        writer_config(size, ImageCodec::Png, 1 << 20),
    )
    .unwrap();
    let image = marked_image(size, 0, 0, 0);
    let wrong = marked_image(ImageSize::square(4), 0, 0, 0);
    assert!(
        writer
            .push_frame(Frame {
                main: &image,
                wrist: &image,
                action: [0.0; 7],
                state: &[0.0; 3]
            })
            .is_err()
    );
    writer.begin_episode("t", None).unwrap();
    assert!(
        writer
            .push_frame(Frame {
                main: &wrong,
                wrist: &image,
                action: [0.0; 7],
                state: &[0.0; 3]
            })
            .is_err()
    );
    assert!(
        writer
            .push_frame(Frame {
                main: &image,
                wrist: &image,
                action: [f32::NAN; 7],
                state: &[0.0; 3]
            })
            .is_err()
    );
    assert!(
        writer
            .push_frame(Frame {
                main: &image,
                wrist: &image,
                action: [0.0; 7],
                state: &[0.0; 2]
            })
            .is_err()
    );
    assert!(writer.end_episode().is_err(), "an empty episode is refused");
}
