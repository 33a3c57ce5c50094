//! The teacher-feature cache end to end: a random-weight VGGT teacher of the real
//! architecture fills a store's cache, the loader serves its features by (episode, frame),
//! the trainer's geometry loss uses them, and a missing, stale or mismatched cache is refused
//! with a message that says why.

use std::path::{Path, PathBuf};

use sgwam_dataset::store::{Frame, StoreWriter, WriterConfig};
use sgwam_dataset::teacher_cache::{CacheState, episode_file::episode_path};
use sgwam_dataset::{
    ImageCodec, ImageOrientation, ImageSize, Loader, LoaderConfig, RgbImage, StoreReader,
};
use sgwam_trainer::train::{MemorySink, NoHooks, TrainConfig, Trainer};
use sgwam_trainer::vggt::cache_builder::{
    CacheBuildOptions, CacheBuildReport, TeacherIdentity, build_teacher_cache,
};
use sgwam_trainer::vggt::{VggtConfig, VggtTeacher};
use tch::{Device, Kind, Tensor};

fn temp_root(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("sgwam-teacher-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    root
}

/// A store of 3 short episodes of 48x48 frames whose pixels depend on (episode, frame),
/// stored upside down (raw HDF5 orientation) so the builder must rotate them; `seed` changes
/// the content.
fn write_store(url: &str, seed: u8, overwrite: bool) {
    let size = ImageSize::square(48);
    let config = WriterConfig {
        codec: ImageCodec::Png,
        max_shard_bytes: 1 << 20,
        orientation: ImageOrientation::RawHdf5Unrotated,
        fps: 10.0,
        main_camera: size,
        wrist_camera: size,
        state_dim: 2,
        created_by: "teacher cache test".into(),
        overwrite,
    };
    let mut writer = StoreWriter::create(url, config).unwrap();
    for (episode, frames) in [5u32, 3, 4].into_iter().enumerate() {
        writer
            .begin_episode(&format!("push block {episode}"), None)
            .unwrap();
        for frame in 0..frames {
            let mut image = RgbImage::new(size);
            for y in 0..48 {
                for x in 0..48 {
                    let v = (x * 5 + y * (3 + episode as u32) + frame * 17) as u8;
                    image.set_pixel(x, y, [v, v.wrapping_add(seed), (y * 5) as u8]);
                }
            }
            let action = [0.1 * frame as f32, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0];
            writer
                .push_frame(Frame {
                    main: &image,
                    wrist: &image,
                    action,
                    state: &[0.0, frame as f32],
                })
                .unwrap();
        }
        writer.end_episode().unwrap();
    }
    writer.finish().unwrap();
}

/// The tiny preset's architecture at a 112 × 112 input (an 8 × 8 patch grid) to keep the CPU
/// test fast; random weights, seeded.
fn teacher(seed: i64) -> VggtTeacher {
    tch::manual_seed(seed);
    let config = VggtConfig {
        img_size: 112,
        ..VggtConfig::tiny()
    };
    VggtTeacher::new(&config, Device::Cpu, Kind::Float)
}

fn identity(seed: i64) -> TeacherIdentity {
    TeacherIdentity {
        weights_sha256: format!("{seed:064x}"),
        description: format!("random tiny VGGT, seed {seed} (test)"),
    }
}

fn build(store: &str, seed: i64) -> CacheBuildReport {
    build_with(store, &teacher(seed), seed)
}

fn build_with(store: &str, teacher: &VggtTeacher, seed: i64) -> CacheBuildReport {
    let options = CacheBuildOptions {
        batch_size: 4,
        ..Default::default()
    };
    build_teacher_cache(store, teacher, &identity(seed), &options, |_, _| {}).unwrap()
}

fn train_config(store: &str, cache: &str) -> TrainConfig {
    let mut config = TrainConfig::demo();
    config.train.total_steps = 2;
    config.train.batch_size = 2;
    config.optim.warmup_steps = 0;
    config.data = serde_json::from_value(serde_json::json!({
        "kind": "store", "url": store, "image_size": 64, "threads": 1, "teacher_cache": cache
    }))
    .unwrap();
    config
}

fn trainer_error(config: TrainConfig) -> String {
    match Trainer::new(config, Device::Cpu) {
        Ok(_) => panic!("the trainer accepted the cache"),
        Err(err) => format!("{err:#}"),
    }
}

#[test]
fn the_cache_holds_the_teachers_features_of_each_upright_frame() {
    let root = temp_root("contents");
    let store = root.join("store");
    let url = store.to_str().unwrap();
    write_store(url, 0, false);
    // Other tests of this binary draw from libtorch's global generator too: keep one teacher.
    let teacher = teacher(0);
    let report = build_with(url, &teacher, 0);
    assert_eq!(report.state, CacheState::Empty);
    assert_eq!(report.frames_computed, 12);
    assert!(Path::new(&report.url).starts_with(store.join("teacher-cache")));

    let reader = StoreReader::open(url).unwrap();
    let loader_config = LoaderConfig {
        teacher_cache: Some(report.url.clone()),
        batch_size: 2,
        num_threads: 1,
        ..Default::default()
    };
    let mut loader = Loader::new(url, loader_config).unwrap();
    for sample in loader.next_batch().unwrap().samples {
        let mut frame = reader
            .read_main_image(sample.episode, sample.frame)
            .unwrap();
        frame.rotate_180(); // the loader serves upright frames; so does the cache
        let pixels = Tensor::from_slice(&frame.data).view([1, 48, 48, 3]);
        let expected = teacher.features(&pixels).unwrap().get(0);
        let cached = sample
            .teacher_features
            .expect("the loader fills teacher_features");
        assert_eq!(cached.shape, vec![64, 64]);
        let cached = Tensor::from_slice(&cached.data).view([64, 64]);
        // f16 storage: relative precision 2^-11.
        let error = f64::try_from((&cached - &expected).abs().max()).unwrap();
        let scale = f64::try_from(expected.abs().max()).unwrap();
        assert!(
            error <= 1e-3 * scale,
            "episode {} frame {}: {error}",
            sample.episode,
            sample.frame
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn an_interrupted_build_resumes_with_the_missing_episodes_only() {
    let root = temp_root("resume");
    let store = root.join("store");
    let url = store.to_str().unwrap();
    write_store(url, 0, false);
    let first = build(url, 0);
    let cache = PathBuf::from(&first.url);
    // Simulate an interruption after episodes 0 and 2: no cache.json, episode 1 missing.
    std::fs::remove_file(cache.join("cache.json")).unwrap();
    std::fs::remove_file(cache.join(episode_path(1))).unwrap();
    let err = Loader::new(
        url,
        LoaderConfig {
            teacher_cache: Some(first.url.clone()),
            batch_size: 2,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("incomplete (2 of 3 episodes"),
        "{err}"
    );
    let resumed = build(url, 0);
    assert_eq!(resumed.state, CacheState::Resumed { done: 2 });
    assert_eq!(resumed.frames_computed, 3, "only episode 1 is recomputed");
    assert_eq!(build(url, 0).state, CacheState::Complete);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn training_uses_the_cached_features_for_the_geometry_loss() {
    let root = temp_root("train");
    let store = root.join("store");
    let url = store.to_str().unwrap();
    write_store(url, 0, false);
    let report = build(url, 0);
    let mut trainer = Trainer::new(train_config(url, &report.url), Device::Cpu).unwrap();
    let mut sink = MemorySink::default();
    trainer.run(&mut sink, None, &mut NoHooks).unwrap();
    assert_eq!(sink.records.len(), 2);
    for record in &sink.records {
        let geo = record.loss_geo.expect("the geometry loss runs");
        assert!(geo.is_finite() && geo > 0.0 && geo < 2.0, "L_geo {geo}");
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_missing_stale_or_mismatched_cache_is_refused_with_the_reason() {
    let root = temp_root("stale");
    let store = root.join("store");
    let url = store.to_str().unwrap();
    write_store(url, 0, false);

    let missing = root.join("no-cache");
    let err = trainer_error(train_config(url, missing.to_str().unwrap()));
    assert!(err.contains("no teacher-feature cache"), "{err}");

    let report = build(url, 0);
    // The teacher changed: a job that names the new teacher refuses the old cache.
    let mut config = train_config(url, &report.url);
    if let sgwam_trainer::train::config::DataConfig::Store { teacher_sha256, .. } = &mut config.data
    {
        *teacher_sha256 = Some(identity(1).weights_sha256);
    }
    let err = trainer_error(config);
    assert!(err.contains("stale") && err.contains("teacher"), "{err}");

    // The features' width differs from the projector's.
    let mut config = train_config(url, &report.url);
    config.model.geometry.teacher_dim = 32;
    let err = trainer_error(config);
    assert!(
        err.contains("[64, 64]") && err.contains("teacher_dim 32"),
        "{err}"
    );

    // The store changed under the cache.
    write_store(url, 9, true);
    let err = trainer_error(train_config(url, &report.url));
    assert!(err.contains("stale") && err.contains("store"), "{err}");
    // Rebuilding for the new content goes to a new directory (another key).
    let rebuilt = build(url, 0);
    assert_ne!(rebuilt.url, report.url);
    Trainer::new(train_config(url, &rebuilt.url), Device::Cpu).unwrap();
    let _ = std::fs::remove_dir_all(&root);
}
