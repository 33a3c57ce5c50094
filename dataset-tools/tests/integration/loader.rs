//! The loader against stores with known content: chunks, masks, future frames, sharding,
//! determinism, resume, normalization, orientation and augmentation rules.

use std::collections::HashSet;

use crate::common::*;
use sgwam_dataset::{
    AugmentationConfig, Cursor, ImageOrientation, ImageSize, Loader, LoaderConfig, Normalization,
    Sample,
};

const SIZE: ImageSize = ImageSize {
    height: 8,
    width: 8,
};
const LENGTHS: [u64; 5] = [12, 3, 20, 7, 10];

fn store(name: &str) -> String {
    let path = temp_path(name);
    let url = path.to_str().unwrap().to_owned();
    write_marked_store(&url, &LENGTHS, SIZE, 2000);
    url
}

fn config() -> LoaderConfig {
    LoaderConfig {
        image_size: None,
        batch_size: 4,
        num_threads: 2,
        seed: 5,
        ..LoaderConfig::default()
    }
}

fn keys(batches: &[Vec<Sample>]) -> Vec<(u64, u64)> {
    batches
        .iter()
        .flatten()
        .map(|s| (s.episode, s.frame))
        .collect()
}

fn take(loader: &mut Loader, n: usize) -> Vec<Vec<Sample>> {
    (0..n)
        .map(|_| loader.next_batch().unwrap().samples)
        .collect()
}

#[test]
fn samples_carry_padded_chunks_masks_and_the_clamped_future_frame() {
    let url = store("contents");
    let mut loader = Loader::new(
        &url,
        LoaderConfig {
            horizon: 5,
            delta: 4,
            ..config()
        },
    )
    .unwrap();
    let normalizer = loader.normalizer().clone();
    let per_epoch = loader.batches_per_epoch() as usize;
    for sample in take(&mut loader, per_epoch).into_iter().flatten() {
        let (e, t) = (sample.episode, sample.frame);
        let last = LENGTHS[e as usize] - 1;
        assert_eq!(sample.instruction, format!("task {}", e % 3));
        assert_eq!(sample.main_image, marked_image(SIZE, e, t, 0));
        assert_eq!(sample.wrist_image, marked_image(SIZE, e, t, 1));
        assert_eq!(sample.state, vec![e as f32, t as f32, 1.0]);
        assert_eq!(sample.action_chunk.len(), 5);
        for (k, (action, &valid)) in sample
            .action_chunk
            .iter()
            .zip(&sample.action_mask)
            .enumerate()
        {
            let source = (t + k as u64).min(last);
            assert_eq!(valid, t + (k as u64) <= last);
            assert_eq!(
                *action,
                normalizer.normalize_action(&marked_action(e, source))
            );
        }
        assert_eq!(sample.intervening_actions.len(), 4);
        assert_eq!(&sample.intervening_actions[..], &sample.action_chunk[..4]);
        assert_eq!(&sample.intervening_mask[..], &sample.action_mask[..4]);
        let future = (t + 4).min(last);
        assert_eq!(sample.future_frame, future);
        assert_eq!(sample.future_clamped, t + 4 > last);
        assert_eq!(sample.future_main_image, marked_image(SIZE, e, future, 0));
        assert_eq!(sample.future_wrist_image, marked_image(SIZE, e, future, 1));
        assert!(sample.teacher_features.is_none());
        // The gripper (dim 6) is raw.
        assert_eq!(sample.action_chunk[0][6], marked_action(e, t)[6]);
        let back = loader.denormalize_actions(&sample.action_chunk[..1]);
        for (got, want) in back[0].iter().zip(marked_action(e, t)) {
            assert!((got - want).abs() < 1e-4);
        }
    }
}

#[test]
fn ranks_see_disjoint_parts_of_every_epoch() {
    let url = store("ranks");
    let total: u64 = LENGTHS.iter().sum();
    for epoch in 0..2u64 {
        let mut seen = HashSet::new();
        for rank in 0..3 {
            let mut loader = Loader::new(
                &url,
                LoaderConfig {
                    rank,
                    world_size: 3,
                    batch_size: 2,
                    ..config()
                },
            )
            .unwrap();
            loader.seek(Cursor { epoch, index: 0 }).unwrap();
            let per_epoch = loader.batches_per_epoch() as usize;
            assert_eq!(per_epoch as u64, total / 6);
            for key in keys(&take(&mut loader, per_epoch)) {
                assert!(seen.insert(key), "{key:?} on two ranks in epoch {epoch}");
            }
            assert_eq!(
                loader.cursor(),
                Cursor {
                    epoch: epoch + 1,
                    index: 0
                }
            );
        }
        assert_eq!(seen.len() as u64, total / 6 * 6);
    }
}

#[test]
fn order_is_deterministic_by_seed_and_epoch_whatever_the_thread_count() {
    let url = store("determinism");
    let reference = keys(&take(
        &mut Loader::new(
            &url,
            LoaderConfig {
                num_threads: 1,
                ..config()
            },
        )
        .unwrap(),
        20,
    ));
    for threads in [2, 4, 7] {
        let mut loader = Loader::new(
            &url,
            LoaderConfig {
                num_threads: threads,
                prefetch_batches: 1,
                ..config()
            },
        )
        .unwrap();
        assert_eq!(keys(&take(&mut loader, 20)), reference, "{threads} threads");
    }
    let other_seed = keys(&take(
        &mut Loader::new(
            &url,
            LoaderConfig {
                seed: 6,
                ..config()
            },
        )
        .unwrap(),
        20,
    ));
    assert_ne!(other_seed, reference);
    // Epoch 1 is a different permutation: same frames kept, different order.
    let per_epoch = (LENGTHS.iter().sum::<u64>() / 4 * 4) as usize;
    let mut loader = Loader::new(&url, config()).unwrap();
    let epoch0 = keys(&take(&mut loader, per_epoch / 4));
    let epoch1 = keys(&take(&mut loader, per_epoch / 4));
    assert_ne!(epoch0, epoch1);
    assert_eq!(
        epoch0.iter().collect::<HashSet<_>>().len(),
        per_epoch,
        "no repeats within an epoch"
    );
}

#[test]
fn resuming_from_a_saved_cursor_continues_exactly() {
    let url = store("resume");
    let augmented = LoaderConfig {
        augmentation: AugmentationConfig {
            photometric: true,
            spatial: true,
            ..AugmentationConfig::default()
        },
        ..config()
    };
    let mut uninterrupted = Loader::new(&url, augmented.clone()).unwrap();
    let all = take(&mut uninterrupted, 30);

    let mut first = Loader::new(&url, augmented.clone()).unwrap();
    let mut saved = Cursor::default();
    for _ in 0..13 {
        saved = first.next_batch().unwrap().next_cursor;
    }
    let saved: Cursor = serde_json::from_str(&serde_json::to_string(&saved).unwrap()).unwrap();
    drop(first);
    let mut resumed = Loader::new(&url, augmented).unwrap();
    resumed.seek(saved).unwrap();
    let rest = take(&mut resumed, 17);
    assert_eq!(keys(&rest), keys(&all[13..]));
    for (a, b) in rest.iter().flatten().zip(all[13..].iter().flatten()) {
        assert_eq!(
            a.main_image, b.main_image,
            "augmentation is part of the resumed state"
        );
        assert_eq!(a.wrist_image, b.wrist_image);
    }
}

#[test]
fn images_are_resized_rotated_and_augmented_as_configured() {
    let url = store("images");
    let mut plain = Loader::new(&url, config()).unwrap();
    let reference = plain.next_batch().unwrap().samples;

    let mut resized = Loader::new(
        &url,
        LoaderConfig {
            image_size: Some(ImageSize::square(5)),
            ..config()
        },
    )
    .unwrap();
    for sample in resized.next_batch().unwrap().samples {
        assert_eq!(sample.main_image.size(), ImageSize::square(5));
        assert_eq!(sample.future_wrist_image.size(), ImageSize::square(5));
    }

    let mut rotated = Loader::new(
        &url,
        LoaderConfig {
            orientation: ImageOrientation::RawHdf5Unrotated,
            ..config()
        },
    )
    .unwrap();
    for (sample, original) in rotated.next_batch().unwrap().samples.iter().zip(&reference) {
        let mut expected = original.main_image.clone();
        expected.rotate_180();
        assert_eq!(sample.main_image, expected);
    }

    // Spatial augmentation crops the wrist view but not the main view unless allowed.
    let spatial = AugmentationConfig {
        spatial: true,
        crop_scale: 0.5,
        ..AugmentationConfig::default()
    };
    let mut cropped = Loader::new(
        &url,
        LoaderConfig {
            augmentation: spatial.clone(),
            ..config()
        },
    )
    .unwrap();
    let samples = cropped.next_batch().unwrap().samples;
    for (sample, original) in samples.iter().zip(&reference) {
        assert_eq!(sample.main_image, original.main_image);
        assert_eq!(sample.wrist_image.size(), SIZE, "cropped then resized back");
    }
    assert!(
        samples
            .iter()
            .zip(&reference)
            .any(|(s, o)| s.wrist_image != o.wrist_image)
    );
    let allowed = AugmentationConfig {
        main_view_spatial_allowed: true,
        ..spatial
    };
    let mut main_cropped = Loader::new(
        &url,
        LoaderConfig {
            augmentation: allowed,
            ..config()
        },
    )
    .unwrap();
    let samples = main_cropped.next_batch().unwrap().samples;
    assert!(
        samples
            .iter()
            .zip(&reference)
            .any(|(s, o)| s.main_image != o.main_image)
    );

    // Photometric jitter uses one draw for V_t and V_{t+Delta}: equal when the frames are.
    let photometric = AugmentationConfig {
        photometric: true,
        brightness: 0.5,
        ..AugmentationConfig::default()
    };
    let mut jittered = Loader::new(
        &url,
        LoaderConfig {
            augmentation: photometric,
            delta: 30,
            ..config()
        },
    )
    .unwrap();
    for _ in 0..5 {
        for sample in jittered.next_batch().unwrap().samples {
            if sample.future_frame == sample.frame {
                assert_eq!(sample.main_image, sample.future_main_image);
            }
        }
    }
}

#[test]
fn normalization_modes_and_config_errors() {
    let url = store("normalization");
    let mut q = Loader::new(
        &url,
        LoaderConfig {
            normalization: Normalization::Q01Q99,
            normalize_state: true,
            ..config()
        },
    )
    .unwrap();
    for sample in q.next_batch().unwrap().samples {
        for action in &sample.action_chunk {
            assert!(action[..6].iter().all(|v| (-1.0..=1.0).contains(v)));
        }
        assert!(sample.state.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
    let err = Loader::new(
        &url,
        LoaderConfig {
            batch_size: 1000,
            ..config()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("batch_size"), "{err}");
    // A configured teacher cache that does not exist is reported, with how to build it.
    let missing = temp_path("loader-no-cache");
    let err = Loader::new(
        &url,
        LoaderConfig {
            teacher_cache: Some(missing.to_str().unwrap().into()),
            ..config()
        },
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("no teacher-feature cache")
            && err.to_string().contains("sgwam-dataset teacher-cache"),
        "{err}"
    );
    let err = Loader::new("/nonexistent/store", config()).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/store"), "{err}");
}

#[test]
fn a_damaged_shard_fails_the_batch_with_a_message() {
    let path = temp_path("loader-damaged");
    let url = path.to_str().unwrap();
    let manifest = write_marked_store(url, &LENGTHS, SIZE, 2000);
    for shard in &manifest.shards {
        let file = path.join(&shard.path);
        let mut bytes = std::fs::read(&file).unwrap();
        // Every record (between the 16-byte header and the index) is damaged.
        for byte in &mut bytes[16..shard.index_offset as usize] {
            *byte ^= 0x55;
        }
        std::fs::write(&file, bytes).unwrap();
    }
    let mut loader = Loader::new(url, config()).unwrap();
    let err = loader.next_batch().unwrap_err();
    assert!(err.to_string().contains("damaged shard"), "{err}");
    assert!(err.to_string().contains("episode"), "{err}");
}

#[test]
fn views_left_out_are_empty_and_everything_else_is_the_same() {
    let url = store("views");
    let full: Vec<Sample> = take(&mut Loader::new(&url, config()).unwrap(), 3)
        .into_iter()
        .flatten()
        .collect();
    for views in [
        sgwam_dataset::LoaderViews::Current,
        sgwam_dataset::LoaderViews::None,
    ] {
        let config = LoaderConfig { views, ..config() };
        let samples: Vec<Sample> = take(&mut Loader::new(&url, config).unwrap(), 3)
            .into_iter()
            .flatten()
            .collect();
        assert_eq!(samples.len(), full.len());
        for (sample, reference) in samples.iter().zip(&full) {
            assert_eq!(
                (sample.episode, sample.frame),
                (reference.episode, reference.frame)
            );
            assert_eq!(sample.action_chunk, reference.action_chunk);
            assert_eq!(sample.state, reference.state);
            assert!(sample.future_main_image.data.is_empty());
            assert!(sample.future_wrist_image.data.is_empty());
            let current = views == sgwam_dataset::LoaderViews::Current;
            assert_eq!(
                sample.main_image == reference.main_image,
                current,
                "{views:?}"
            );
            assert_eq!(
                sample.wrist_image == reference.wrist_image,
                current,
                "{views:?}"
            );
            assert_eq!(sample.main_image.data.is_empty(), !current);
        }
    }
    // Spatial augmentation has nothing to crop in a sample without images.
    let config = LoaderConfig {
        views: sgwam_dataset::LoaderViews::None,
        augmentation: AugmentationConfig {
            spatial: true,
            ..AugmentationConfig::default()
        },
        ..config()
    };
    let samples = take(&mut Loader::new(&url, config).unwrap(), 2);
    assert!(
        samples
            .iter()
            .flatten()
            .all(|s| s.main_image.data.is_empty())
    );
}
