//! [`TabletopSim`]: reset / step / observe / success, the interface a closed-loop evaluator
//! drives.

use crate::image::{ImageSize, RgbImage};
use crate::rng::{Rng, derive_seed};
use crate::sample::Action;
use crate::sim::render::{render_main, render_wrist};
use crate::sim::tasks::{Goal, ObjectRef, Placement, Region, Relation, TaskSpec};
use crate::sim::world::{Gripper, Object, World};

/// Proprio state size: eef xyz, axis-angle (0, 0, yaw), two finger positions (LIBERO's 8-D).
pub const STATE_DIM: usize = 8;

/// Object slots of the privileged state: the most objects any task puts on the table (the
/// `goal` suite's scene).
pub const MAX_OBJECTS: usize = 6;

/// Gripper values of the privileged state: x, y, z, sin yaw, cos yaw, opening, holding.
const PRIVILEGED_GRIPPER_DIM: usize = 7;

/// Size of [`TabletopSim::privileged_state`]: the gripper, every object slot's position, and
/// the task as a one-hot over the 40 tasks of the four suites.
pub const PRIVILEGED_STATE_DIM: usize = PRIVILEGED_GRIPPER_DIM
    + 3 * MAX_OBJECTS
    + crate::sim::Suite::ALL.len() * crate::sim::TASKS_PER_SUITE as usize;

/// Simulator settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SimConfig {
    /// Side of both (square) camera images.
    pub image_size: u32,
    /// Steps after which an episode ends unsuccessfully.
    pub max_steps: u32,
    /// Every reset draws the layout of this seed alone, whatever the task and episode seed:
    /// the tasks of one scene (the `goal` suite's ten) then start from the same object
    /// positions, so only the instruction tells them apart. A task whose goals that draw
    /// does not leave clear takes the next clear one. `None` draws a layout per episode.
    pub shared_layout: Option<u64>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            image_size: 128,
            max_steps: 400,
            shared_layout: None,
        }
    }
}

/// What the policy sees.
#[derive(Clone, Debug)]
pub struct Observation {
    pub main: RgbImage,
    pub wrist: RgbImage,
    pub state: Vec<f32>,
}

/// What a step reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepOutcome {
    pub success: bool,
    /// Success, or the step limit reached.
    pub done: bool,
    pub steps: u32,
}

/// A goal with its object resolved against the current layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResolvedGoal {
    pub object: usize,
    pub placement: Placement,
}

/// The procedural tabletop environment for one task.
#[derive(Clone, Debug)]
pub struct TabletopSim {
    config: SimConfig,
    task: TaskSpec,
    world: World,
    goals: Vec<ResolvedGoal>,
    steps: u32,
}

impl TabletopSim {
    /// A simulator for `task`, reset with `episode_seed`.
    pub fn new(config: SimConfig, task: TaskSpec, episode_seed: u64) -> TabletopSim {
        let mut sim = TabletopSim {
            config,
            world: World {
                objects: Vec::new(),
                gripper: start_gripper(),
            },
            goals: Vec::new(),
            task,
            steps: 0,
        };
        sim.reset(episode_seed);
        sim
    }

    /// Samples a new layout for the same task (the shared one, if the config names it) and
    /// returns the first observation.
    pub fn reset(&mut self, episode_seed: u64) -> Observation {
        let mut rng = Rng::new(match self.config.shared_layout {
            Some(layout_seed) => derive_seed(&[layout_seed, 0x5A4E]),
            None => derive_seed(&[episode_seed, self.task.task_id as u64, 0x1A4E]),
        });
        let mut attempt = 0u64;
        loop {
            let objects = sample_layout(&self.task, &mut rng);
            let goals = resolve_goals(&self.task.goals, &objects);
            if layout_is_clear(&self.task, &objects, &goals) || attempt > 2000 {
                self.world = World {
                    objects,
                    gripper: start_gripper(),
                };
                self.goals = goals;
                break;
            }
            attempt += 1;
        }
        self.steps = 0;
        self.observe()
    }

    /// Moves every object by up to `magnitude` (table units) in x and y, keeping the layout
    /// solvable as [`Self::reset`] does: the "object layout" perturbation of the evaluator.
    /// Leaves the layout as it was when no clear one is found.
    pub fn perturb_layout(&mut self, seed: u64, magnitude: f32) -> Observation {
        let mut rng = Rng::new(derive_seed(&[seed, self.task.task_id as u64, 0x1A70]));
        for _ in 0..500 {
            let mut objects = self.world.objects.clone();
            for object in &mut objects {
                object.x = (object.x + rng.uniform(-magnitude, magnitude)).clamp(0.08, 0.92);
                object.y = (object.y + rng.uniform(-magnitude, magnitude)).clamp(0.08, 0.92);
            }
            let goals = resolve_goals(&self.task.goals, &objects);
            if layout_is_clear(&self.task, &objects, &goals) {
                self.world.objects = objects;
                self.goals = goals;
                break;
            }
        }
        self.observe()
    }

    /// Starts the gripper away from its usual pose, by up to `magnitude` in x, y and z and
    /// `magnitude` radians of yaw: the "robot initial state" perturbation.
    pub fn perturb_gripper_start(&mut self, seed: u64, magnitude: f32) -> Observation {
        let mut rng = Rng::new(derive_seed(&[seed, self.task.task_id as u64, 0x6A1F]));
        let gripper = &mut self.world.gripper;
        gripper.x = (gripper.x + rng.uniform(-magnitude, magnitude)).clamp(0.05, 0.95);
        gripper.y = (gripper.y + rng.uniform(-magnitude, magnitude)).clamp(0.05, 0.95);
        gripper.z = (gripper.z + rng.uniform(-0.5 * magnitude, magnitude)).clamp(0.12, 0.4);
        gripper.yaw += rng.uniform(-magnitude, magnitude);
        self.observe()
    }

    /// Applies one 7-D action (each component clipped to [-1, 1]).
    pub fn step(&mut self, action: &Action) -> StepOutcome {
        self.world.step(action);
        self.steps += 1;
        let success = self.success();
        StepOutcome {
            success,
            done: success || self.steps >= self.config.max_steps,
            steps: self.steps,
        }
    }

    /// Renders both cameras and reads the proprio state.
    pub fn observe(&self) -> Observation {
        let size = ImageSize::square(self.config.image_size);
        Observation {
            main: render_main(&self.world, size),
            wrist: render_wrist(&self.world, size),
            state: self.state(),
        }
    }

    /// The proprio state: `[x, y, z, 0, 0, yaw, 0.04 * opening, -0.04 * opening]`.
    pub fn state(&self) -> Vec<f32> {
        let g = &self.world.gripper;
        let yaw =
            (g.yaw + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
        vec![
            g.x,
            g.y,
            g.z,
            0.0,
            0.0,
            yaw,
            0.04 * g.opening,
            -0.04 * g.opening,
        ]
    }

    /// The simulator's ground truth, what no camera policy sees: the gripper
    /// (`x, y, z, sin yaw, cos yaw, opening, holding`), the `x, y, z` of each of the task's
    /// objects in the task's order (zeros for the slots a task leaves empty), and the task as
    /// a one-hot of `suite * 10 + task_id`. Like LIBERO's recorded `states` (the MuJoCo
    /// state), it is for privileged baselines and analysis; the positive control that shows
    /// the suites admit a learned policy reads it ([`PRIVILEGED_STATE_DIM`] values).
    pub fn privileged_state(&self) -> Vec<f32> {
        let g = &self.world.gripper;
        let mut state = Vec::with_capacity(PRIVILEGED_STATE_DIM);
        state.extend([
            g.x,
            g.y,
            g.z,
            g.yaw.sin(),
            g.yaw.cos(),
            g.opening,
            f32::from(u8::from(g.holding.is_some())),
        ]);
        for slot in 0..MAX_OBJECTS {
            match self.world.objects.get(slot) {
                Some(object) => state.extend([object.x, object.y, object.z]),
                None => state.extend([0.0; 3]),
            }
        }
        let task = self.task.suite as usize * TASKS_PER_SUITE_USIZE + self.task.task_id as usize;
        let tasks = PRIVILEGED_STATE_DIM - state.len();
        state.extend((0..tasks).map(|i| f32::from(u8::from(i == task))));
        state
    }

    /// Whether every goal holds now.
    pub fn success(&self) -> bool {
        (0..self.goals.len()).all(|i| self.goal_done(i))
    }

    /// Whether goal `index` holds now.
    pub fn goal_done(&self, index: usize) -> bool {
        let goal = self.goals[index];
        let world = &self.world;
        if !world.is_resting(goal.object) {
            return false;
        }
        let object = &world.objects[goal.object];
        match goal.placement {
            Placement::On(container) => world.objects[container].contains(object.x, object.y),
            Placement::In(region) => in_region(region, object.x, object.y),
        }
    }

    /// The instruction of the task.
    pub fn instruction(&self) -> &str {
        &self.task.instruction
    }

    /// The task.
    pub fn task(&self) -> &TaskSpec {
        &self.task
    }

    /// The current state of the table (for the scripted expert and for tests).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The resolved goals.
    pub fn goals(&self) -> &[ResolvedGoal] {
        &self.goals
    }

    /// Steps since reset.
    pub fn steps(&self) -> u32 {
        self.steps
    }
}

const TASKS_PER_SUITE_USIZE: usize = crate::sim::TASKS_PER_SUITE as usize;

/// Whether (x, y) lies in a region of the table.
pub fn in_region(region: Region, x: f32, y: f32) -> bool {
    match region {
        Region::Left => x < 0.25,
        Region::Right => x > 0.75,
        Region::Front => y < 0.25,
        Region::Back => y > 0.75,
    }
}

fn start_gripper() -> Gripper {
    Gripper {
        x: 0.5,
        y: 0.2,
        z: 0.25,
        yaw: 0.0,
        opening: 1.0,
        holding: None,
    }
}

fn sample_layout(task: &TaskSpec, rng: &mut Rng) -> Vec<Object> {
    let mut objects: Vec<Object> = Vec::with_capacity(task.objects.len());
    for &(shape, color) in &task.objects {
        let mut placed = None;
        for _ in 0..200 {
            let r = shape.dimensions().0;
            let x = rng.uniform(0.1 + r, 0.9 - r);
            let y = rng.uniform(0.12 + r, 0.9 - r);
            let clear = objects
                .iter()
                .all(|o| (o.x - x).hypot(o.y - y) > o.radius + r + 0.05);
            if clear {
                let yaw = rng.uniform(-0.6, 0.6);
                placed = Some(Object::new(
                    shape,
                    color,
                    x,
                    y,
                    if shape.is_container() { 0.0 } else { yaw },
                ));
                break;
            }
        }
        // A crowded draw keeps its last candidate; `layout_is_clear` rejects it.
        objects.push(placed.unwrap_or_else(|| Object::new(shape, color, 0.5, 0.5, 0.0)));
    }
    objects
}

fn resolve_goals(goals: &[Goal], objects: &[Object]) -> Vec<ResolvedGoal> {
    goals
        .iter()
        .map(|goal| {
            let object = match goal.object {
                ObjectRef::Index(i) => i,
                ObjectRef::Relative {
                    candidates: [a, b],
                    relation,
                } => {
                    let (oa, ob) = (&objects[a], &objects[b]);
                    let a_wins = match relation {
                        Relation::Left => oa.x < ob.x,
                        Relation::Right => oa.x > ob.x,
                        Relation::Front => oa.y < ob.y,
                        Relation::Back => oa.y > ob.y,
                        Relation::NearestTo(l) => {
                            let landmark = &objects[l];
                            (oa.x - landmark.x).hypot(oa.y - landmark.y)
                                < (ob.x - landmark.x).hypot(ob.y - landmark.y)
                        }
                    };
                    if a_wins { a } else { b }
                }
            };
            ResolvedGoal {
                object,
                placement: goal.placement,
            }
        })
        .collect()
}

/// Rejects layouts that overlap, that make a spatial reference ambiguous, or whose goal
/// already holds.
fn layout_is_clear(task: &TaskSpec, objects: &[Object], goals: &[ResolvedGoal]) -> bool {
    for (i, a) in objects.iter().enumerate() {
        for b in &objects[i + 1..] {
            if (a.x - b.x).hypot(a.y - b.y) <= a.radius + b.radius + 0.04 {
                return false;
            }
        }
    }
    for goal in &task.goals {
        if let ObjectRef::Relative {
            candidates: [a, b],
            relation,
        } = goal.object
        {
            let (oa, ob) = (&objects[a], &objects[b]);
            let margin = match relation {
                Relation::Left | Relation::Right => (oa.x - ob.x).abs(),
                Relation::Front | Relation::Back => (oa.y - ob.y).abs(),
                Relation::NearestTo(l) => {
                    let landmark = &objects[l];
                    ((oa.x - landmark.x).hypot(oa.y - landmark.y)
                        - (ob.x - landmark.x).hypot(ob.y - landmark.y))
                    .abs()
                }
            };
            if margin < 0.18 {
                return false;
            }
        }
    }
    goals.iter().all(|goal| match goal.placement {
        Placement::In(region) => !in_region(region, objects[goal.object].x, objects[goal.object].y),
        Placement::On(_) => true,
    })
}
