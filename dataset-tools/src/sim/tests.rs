//! Behavioural tests of the simulator and its expert.

use super::*;
use crate::sample::Action;

fn run_expert(suite: Suite, task_id: u32, seed: u64) -> (bool, u32, TabletopSim) {
    let mut sim = TabletopSim::new(
        SimConfig {
            image_size: 32,
            max_steps: 500,
            ..SimConfig::default()
        },
        suite.task(task_id),
        seed,
    );
    let mut expert = ScriptedExpert::new(seed);
    loop {
        let action = expert.act(&sim);
        let outcome = sim.step(&action);
        if (outcome.success && expert.is_done()) || outcome.steps >= 500 {
            return (outcome.success, outcome.steps, sim);
        }
    }
}

#[test]
fn the_expert_solves_almost_every_task() {
    let mut solved = 0;
    let mut total = 0;
    for suite in Suite::ALL {
        for task_id in 0..TASKS_PER_SUITE {
            for seed in 0..2 {
                let (success, steps, sim) = run_expert(suite, task_id, seed);
                total += 1;
                if success {
                    solved += 1;
                    assert!(steps > 20, "{suite:?} {task_id} solved in {steps} steps");
                } else {
                    eprintln!(
                        "failed: {suite:?} task {task_id} seed {seed}: {}",
                        sim.instruction()
                    );
                }
            }
        }
    }
    assert!(solved * 10 >= total * 9, "expert solved {solved}/{total}");
}

#[test]
fn same_seed_gives_identical_episodes() {
    let (_, steps_a, sim_a) = run_expert(Suite::Goal, 3, 7);
    let (_, steps_b, sim_b) = run_expert(Suite::Goal, 3, 7);
    assert_eq!(steps_a, steps_b);
    assert_eq!(sim_a.world(), sim_b.world());
    assert_eq!(sim_a.observe().main, sim_b.observe().main);
    let other = TabletopSim::new(SimConfig::default(), Suite::Goal.task(3), 8);
    assert_ne!(other.world(), sim_a.world());
}

#[test]
fn actions_determine_the_next_frames() {
    let base = TabletopSim::new(
        SimConfig {
            image_size: 64,
            max_steps: 100,
            ..SimConfig::default()
        },
        Suite::Object.task(0),
        1,
    );
    let mut left = base.clone();
    let mut right = base.clone();
    let mut left_again = base.clone();
    let go_left: Action = [-1.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0];
    let go_right: Action = [1.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0];
    for _ in 0..5 {
        left.step(&go_left);
        right.step(&go_right);
        left_again.step(&go_left);
    }
    let (l, r, l2) = (left.observe(), right.observe(), left_again.observe());
    assert_eq!(l.main, l2.main, "same actions, same frames");
    assert_ne!(l.main, r.main, "main view shows where the gripper went");
    assert_ne!(l.wrist, r.wrist, "wrist view follows the gripper");
    assert!(l.state[0] < r.state[0]);
    assert!(
        l.state[6] > r.state[6],
        "closing command closes the fingers"
    );
}

#[test]
fn grasped_object_moves_with_the_gripper_and_falls_when_released() {
    let (success, _, sim) = run_expert(Suite::Goal, 0, 3);
    assert!(success);
    let goal = sim.goals()[0];
    let world = sim.world();
    assert!(world.is_resting(goal.object));
    let object = &world.objects[goal.object];
    let plate = &world.objects[4];
    assert!(plate.contains(object.x, object.y));
    assert!(
        (object.z - plate.shape.floor()).abs() < 1e-3,
        "rests on the plate at {}",
        object.z
    );
}

#[test]
fn observations_have_the_configured_size_and_are_not_blank() {
    let sim = TabletopSim::new(
        SimConfig {
            image_size: 48,
            max_steps: 10,
            ..SimConfig::default()
        },
        Suite::Spatial.task(4),
        2,
    );
    let observation = sim.observe();
    assert_eq!(observation.main.size(), crate::ImageSize::square(48));
    assert_eq!(observation.wrist.size(), crate::ImageSize::square(48));
    assert_eq!(observation.state.len(), STATE_DIM);
    let distinct: std::collections::HashSet<[u8; 3]> = (0..48)
        .flat_map(|y| (0..48).map(move |x| (x, y)))
        .map(|(x, y)| observation.main.pixel(x, y))
        .collect();
    assert!(
        distinct.len() > 20,
        "main view has only {} colours",
        distinct.len()
    );
}

#[test]
fn perturbed_layouts_and_gripper_starts_change_the_scene_and_stay_solvable() {
    let config = SimConfig {
        image_size: 32,
        max_steps: 500,
        ..SimConfig::default()
    };
    let (mut solved, mut total) = (0, 0);
    for suite in Suite::ALL {
        for task_id in [0, 5] {
            let plain = TabletopSim::new(config, suite.task(task_id), 3);
            let mut sim = plain.clone();
            sim.perturb_layout(7, 0.08);
            sim.perturb_gripper_start(7, 0.1);
            let moved = plain
                .world()
                .objects
                .iter()
                .zip(&sim.world().objects)
                .any(|(a, b)| (a.x - b.x).abs() + (a.y - b.y).abs() > 1e-4);
            assert!(moved, "{suite:?} {task_id}: the layout did not move");
            assert_ne!(plain.state(), sim.state(), "the gripper start did not move");
            assert!(!sim.success(), "a perturbation must not solve the task");
            let mut expert = ScriptedExpert::new(3);
            total += 1;
            for _ in 0..500 {
                let outcome = sim.step(&expert.act(&sim));
                if outcome.success && expert.is_done() {
                    solved += 1;
                    break;
                }
            }
        }
    }
    assert!(
        solved * 10 >= total * 7,
        "expert solved {solved}/{total} perturbed episodes"
    );
}

#[test]
fn the_privileged_state_holds_the_gripper_every_object_and_the_task() {
    let config = SimConfig {
        image_size: 16,
        max_steps: 50,
        ..SimConfig::default()
    };
    for suite in Suite::ALL {
        for task_id in 0..crate::sim::TASKS_PER_SUITE {
            let task = suite.task(task_id);
            assert!(
                task.objects.len() <= crate::sim::MAX_OBJECTS,
                "{} task {task_id} has {} objects",
                suite.name(),
                task.objects.len()
            );
            let mut sim = TabletopSim::new(config, task.clone(), 5);
            let mut expert = ScriptedExpert::new(5);
            for _ in 0..30 {
                let action = expert.act(&sim);
                sim.step(&action);
            }
            let state = sim.privileged_state();
            assert_eq!(state.len(), crate::sim::PRIVILEGED_STATE_DIM);
            let g = &sim.world().gripper;
            assert_eq!(&state[..3], &[g.x, g.y, g.z]);
            assert!((state[3] - g.yaw.sin()).abs() < 1e-6 && (state[4] - g.yaw.cos()).abs() < 1e-6);
            assert_eq!(state[5], g.opening);
            assert_eq!(state[6], f32::from(u8::from(g.holding.is_some())));
            for slot in 0..crate::sim::MAX_OBJECTS {
                let values = &state[7 + 3 * slot..10 + 3 * slot];
                match sim.world().objects.get(slot) {
                    Some(o) => assert_eq!(values, &[o.x, o.y, o.z]),
                    None => assert_eq!(values, &[0.0; 3]),
                }
            }
            let one_hot = &state[7 + 3 * crate::sim::MAX_OBJECTS..];
            assert_eq!(one_hot.len(), 40);
            let hot: Vec<usize> = (0..40).filter(|&i| one_hot[i] == 1.0).collect();
            assert_eq!(hot, vec![suite as usize * 10 + task_id as usize]);
            assert_eq!(one_hot.iter().sum::<f32>(), 1.0);
        }
    }
}

#[test]
fn a_shared_layout_is_the_same_scene_for_every_goal_task() {
    let layout = |task_id: u32, shared_layout: Option<u64>, episode_seed: u64| {
        let config = SimConfig {
            shared_layout,
            ..SimConfig::default()
        };
        let sim = TabletopSim::new(config, Suite::Goal.task(task_id), episode_seed);
        sim.world().objects.clone()
    };
    // Most draws are clear for all ten goals; those seeds give one scene whatever the task.
    let shared: Vec<u64> = (0..8)
        .filter(|&seed| {
            (1..TASKS_PER_SUITE).all(|task| layout(task, Some(seed), 0) == layout(0, Some(seed), 0))
        })
        .collect();
    assert!(shared.len() >= 6, "seeds shared by every task: {shared:?}");
    assert_ne!(layout(0, Some(shared[0]), 0), layout(0, Some(shared[1]), 0));
    // The episode seed no longer matters once the layout is shared; it does otherwise.
    assert_eq!(
        layout(4, Some(shared[0]), 99),
        layout(4, Some(shared[0]), 0)
    );
    assert_ne!(layout(4, None, 99), layout(4, None, 0));
    assert_ne!(layout(4, None, 0), layout(5, None, 0));
}
