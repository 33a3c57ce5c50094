//! The procedural tabletop simulator: a 2.5-D table with coloured shapes, a gripper driven by
//! LIBERO-style 7-D delta actions, a fixed main camera and a wrist camera, task suites like
//! LIBERO's, and a scripted expert. Deterministic by seed; the evaluator reuses it for
//! closed-loop success rates.

pub mod env;
pub mod expert;
pub mod geometry_teacher;
pub mod render;
pub mod tasks;
pub mod world;

pub use env::{
    MAX_OBJECTS, Observation, PRIVILEGED_STATE_DIM, ResolvedGoal, STATE_DIM, SimConfig,
    StepOutcome, TabletopSim,
};
pub use expert::ScriptedExpert;
pub use geometry_teacher::SimGeometryTeacher;
pub use tasks::{Suite, TASKS_PER_SUITE, TaskSpec};

#[cfg(test)]
mod tests;
