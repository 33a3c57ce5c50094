//! Synthetic demonstrations round trip: the store holds exactly what the simulator rendered,
//! and replaying the stored actions reproduces the stored frames (the actions determine the
//! future, which is what the world predictor learns).

use crate::common::temp_path;
use sgwam_dataset::sim::{SimConfig, Suite, TabletopSim};
use sgwam_dataset::synth::{
    SynthConfig, SyntheticEpisode, generate_episode, write_synthetic_store,
};
use sgwam_dataset::{ImageSize, StoreReader, validate_store};

fn config(threads: usize) -> SynthConfig {
    SynthConfig {
        episodes: 8,
        seed: 42,
        image_size: 32,
        threads,
        ..SynthConfig::default()
    }
}

/// A simulator in the state `episode` started from, at `config`'s image size.
fn replay(config: &SynthConfig, episode: &SyntheticEpisode) -> TabletopSim {
    TabletopSim::new(
        SimConfig {
            image_size: config.image_size,
            max_steps: config.max_steps,
            ..SimConfig::default()
        },
        episode.suite.task(episode.task_id),
        episode.seed,
    )
}

#[test]
fn synthetic_store_round_trips_and_replays() {
    let path = temp_path("synth");
    let url = path.to_str().unwrap();
    let config = config(2);
    let mut progress = Vec::new();
    let manifest = write_synthetic_store(url, &config, |n| progress.push(n)).unwrap();
    assert_eq!(progress, (1..=8).collect::<Vec<u64>>());
    assert_eq!(manifest.episodes.len(), 8);
    assert_eq!(manifest.main_camera, ImageSize::square(32));
    assert_eq!(
        manifest.state_dim as usize,
        sgwam_dataset::sim::STATE_DIM + sgwam_dataset::sim::PRIVILEGED_STATE_DIM
    );
    assert!(validate_store(url, true, |_, _, _| {}).unwrap().is_ok());

    let reader = StoreReader::open(url).unwrap();
    for index in [0u64, 3, 6] {
        let episode = generate_episode(&config, index).unwrap();
        assert_eq!(reader.instruction(index).unwrap(), episode.instruction);
        assert_eq!(
            reader.episode(index).unwrap().n_frames,
            episode.frames.len() as u64
        );
        // Replay the stored actions from the episode's seed: every frame matches.
        let mut sim = replay(&config, &episode);
        for frame in 0..episode.frames.len() as u64 {
            let record = reader.read_frame(index, frame).unwrap();
            let observation = sim.observe();
            assert_eq!(
                record.main, observation.main,
                "episode {index} frame {frame}"
            );
            assert_eq!(
                record.wrist, observation.wrist,
                "episode {index} frame {frame}"
            );
            // The proprio state, then the simulator's privileged state.
            let mut state = observation.state.clone();
            state.extend(sim.privileged_state());
            assert_eq!(record.state, state);
            sim.step(&record.action);
        }
        assert!(sim.success(), "replayed episode {index} succeeds");
    }
    // Suites alternate and each episode's instruction belongs to its suite's task list.
    let suites: Vec<Suite> = (0..4)
        .map(|i| generate_episode(&config, i).unwrap().suite)
        .collect();
    assert_eq!(suites, Suite::ALL.to_vec());
}

#[test]
fn the_store_does_not_depend_on_the_thread_count() {
    let a = temp_path("synth-threads");
    let b = temp_path("synth-threads");
    let one = write_synthetic_store(a.to_str().unwrap(), &config(1), |_| {}).unwrap();
    let three = write_synthetic_store(b.to_str().unwrap(), &config(3), |_| {}).unwrap();
    assert_ne!(one.generation, three.generation);
    assert_eq!(one.content_hash, three.content_hash);
}

/// The simulator's geometry teacher, written at synth time as the store's teacher cache:
/// the loader hands each sample the features of its own main-view frame.
#[test]
fn the_geometry_teacher_cache_holds_each_frames_scene_geometry() {
    use sgwam_dataset::sim::render::render_main_points;
    use sgwam_dataset::sim::{ScriptedExpert, SimGeometryTeacher};
    use sgwam_dataset::synth::{
        GEOMETRY_GRID, write_geometry_teacher_cache, write_synthetic_store_with_geometry,
    };
    use sgwam_dataset::teacher_cache::CacheExpectation;
    use sgwam_dataset::{ImageOrientation, TeacherCache};

    let path = temp_path("synth-geometry");
    let url = path.to_str().unwrap();
    let dim = 32;
    let config = SynthConfig {
        episodes: 3,
        geometry_teacher_dim: Some(dim),
        ..config(2)
    };
    let (manifest, geometry) = write_synthetic_store_with_geometry(url, &config, |_| {}).unwrap();
    assert_eq!(geometry.len(), 3);
    for (episode, frames) in manifest.episodes.iter().zip(&geometry) {
        assert_eq!(frames.len() as u64, episode.n_frames);
    }
    let cache_url = write_geometry_teacher_cache(url, &manifest, &geometry, dim).unwrap();
    let reader = StoreReader::open(url).unwrap();
    let teacher = SimGeometryTeacher::new(GEOMETRY_GRID, dim);
    let cache = TeacherCache::open(
        &cache_url,
        &reader,
        &CacheExpectation {
            orientation: ImageOrientation::Rotated180,
            teacher_weights_sha256: Some(teacher.sha256()),
        },
    )
    .unwrap();
    assert_eq!(cache.manifest().layout.tokens, 64);
    assert!(cache.manifest().teacher.contains("stand-in for VGGT"));

    // Replay episode 1 (attempt 0 succeeds for this seed) and recompute frame 5's features.
    let episode = generate_episode(&config, 1).unwrap();
    let size = ImageSize::square(config.image_size);
    let mut sim = TabletopSim::new(
        SimConfig {
            image_size: config.image_size,
            max_steps: config.max_steps,
            ..SimConfig::default()
        },
        episode.suite.task(episode.task_id),
        episode.seed,
    );
    let mut expert = ScriptedExpert::new(episode.seed);
    for _ in 0..5 {
        let action = expert.act(&sim);
        sim.step(&action);
    }
    let expected =
        teacher.features(&teacher.cell_statistics(&render_main_points(sim.world(), size), size));
    let cached = cache.features(1, 5).unwrap();
    assert_eq!(cached.shape, vec![64, dim as usize]);
    let diff = cached
        .data
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    // f16 storage: features are at most sqrt(2/dim) = 0.25 in size.
    assert!(
        diff < 1e-3,
        "cached features differ from the recomputed ones by {diff}"
    );
    // By the last frame the expert has moved an object: the geometry changed.
    let last = manifest.episodes[1].n_frames - 1;
    let moved = cache.features(1, last).unwrap().data != cache.features(1, 0).unwrap().data;
    assert!(
        moved,
        "episode 1's first and last frames have the same geometry"
    );
    std::fs::remove_dir_all(&path).ok();
}

#[test]
fn a_task_list_writes_only_those_tasks_and_a_bad_one_writes_nothing() {
    let path = temp_path("synth-tasks");
    let url = path.to_str().unwrap();
    let config = SynthConfig {
        episodes: 4,
        tasks: Some(vec![(Suite::Object, 3), (Suite::Long, 0)]),
        ..config(2)
    };
    let manifest = write_synthetic_store(url, &config, |_| {}).unwrap();
    let expected = [
        Suite::Object.task(3).instruction,
        Suite::Long.task(0).instruction,
    ];
    let reader = StoreReader::open(url).unwrap();
    for episode in 0..4 {
        assert_eq!(
            reader.instruction(episode).unwrap(),
            expected[episode as usize % 2]
        );
    }
    assert_eq!(manifest.tasks.len(), 2);
    assert!(manifest.created_by.contains("--tasks object:3,long:0"));

    let bad = temp_path("synth-bad-task");
    let config = SynthConfig {
        tasks: Some(vec![(Suite::Goal, 10)]),
        ..config
    };
    let err = write_synthetic_store(bad.to_str().unwrap(), &config, |_| {}).unwrap_err();
    assert!(err.to_string().contains("goal:10"), "{err}");
    assert!(!bad.exists(), "a refused task list wrote {}", bad.display());
}

/// DART-style perturbation: the store records the expert's commands, but the gripper
/// sometimes drifted instead, so replaying the commands leaves the recorded path; the expert
/// still completes every episode from the states the drifts pushed it into.
#[test]
fn perturbed_demonstrations_record_commands_that_the_noise_moved_off_their_path() {
    let config = SynthConfig {
        perturbation: 0.05,
        ..config(1)
    };
    for index in 0..4u64 {
        let episode = generate_episode(&config, index).unwrap();
        let mut sim = replay(&config, &episode);
        let mut drift = 0.0f32;
        for frame in &episode.frames {
            let state = &sim.observe().state;
            // The proprio state starts with the gripper's position.
            drift = drift.max(
                (0..3)
                    .map(|d| (state[d] - frame.state[d]).abs())
                    .fold(0.0, f32::max),
            );
            sim.step(&frame.action);
        }
        assert!(
            drift > 0.01,
            "episode {index}: replaying the commands follows the executed path ({drift})"
        );
    }
    // The first command is the one the unperturbed expert gives: the noise acts on
    // execution, never on what is recorded.
    let clean = generate_episode(
        &SynthConfig {
            perturbation: 0.0,
            ..config.clone()
        },
        0,
    )
    .unwrap();
    let noisy = generate_episode(&config, 0).unwrap();
    if clean.seed == noisy.seed {
        assert_eq!(clean.frames[0].action, noisy.frames[0].action);
    }
}

#[test]
fn a_perturbation_outside_zero_to_one_is_refused_by_name() {
    let path = temp_path("synth-perturbation");
    let config = SynthConfig {
        perturbation: 1.5,
        ..config(1)
    };
    let err = write_synthetic_store(path.to_str().unwrap(), &config, |_| {}).unwrap_err();
    assert!(err.to_string().contains("perturbation"), "{err}");
}

/// With a shared layout the goal suite's tasks start from one scene: the first frames of
/// different tasks are the same image, and only the instruction differs.
#[test]
fn a_shared_layout_leaves_only_the_instruction_to_tell_goal_tasks_apart() {
    let config = SynthConfig {
        tasks: Some(vec![(Suite::Goal, 0), (Suite::Goal, 1)]),
        shared_layout: Some(3),
        ..config(1)
    };
    let first = generate_episode(&config, 0).unwrap();
    let second = generate_episode(&config, 1).unwrap();
    assert_eq!((first.task_id, second.task_id), (0, 1));
    assert_ne!(first.instruction, second.instruction);
    assert_eq!(first.frames[0].main, second.frames[0].main);
    assert_ne!(
        first.frames.last().unwrap().main,
        second.frames.last().unwrap().main
    );
    let drawn = SynthConfig {
        shared_layout: None,
        ..config.clone()
    };
    let (a, b) = (
        generate_episode(&drawn, 0).unwrap(),
        generate_episode(&drawn, 2).unwrap(),
    );
    assert_ne!(
        a.frames[0].main, b.frames[0].main,
        "per-episode layouts coincide"
    );

    let path = temp_path("synth-shared-layout");
    let manifest = write_synthetic_store(path.to_str().unwrap(), &config, |_| {}).unwrap();
    assert!(
        manifest.created_by.contains("--shared-layout 3"),
        "{}",
        manifest.created_by
    );
}
