//! Synthetic demonstrations: the scripted expert in the tabletop simulator, written as a
//! store. This is the demo's embedded default dataset.
//!
//! Episode `i` runs task `(i / n_suites) % 10` of suite `i % n_suites` (or, with
//! [`SynthConfig::tasks`], the `i % n`-th listed task), with a layout and expert noise seeded
//! by `(seed, i, attempt)`; an attempt the expert does not finish within
//! `max_steps` is discarded and retried, as LIBERO keeps only successful demonstrations.
//!
//! With [`SynthConfig::perturbation`] the gripper sometimes drifts: for a few steps it
//! executes a random translation instead of the expert's command, while the store records
//! the command at every state (DART, Laskey et al. 2017). The demonstrations then visit the
//! states a slightly wrong policy drifts into and show the expert correcting from there,
//! which plain demonstrations never do. (Noise added to each command would not: the expert
//! cancels the whole position error every step, so such noise never accumulates.)
//! Episodes are simulated and encoded on several threads but written in order, so the store
//! is the same for any thread count.
//!
//! A frame's state is the 8-D proprio state ([`STATE_DIM`]) followed by the simulator's
//! privileged state ([`PRIVILEGED_STATE_DIM`]: object positions and the task), as LIBERO's
//! files record the simulator state beside the proprio; camera policies never read it.

use crate::codec::ImageCodec;
use crate::error::{DatasetError, Result};
use crate::image::ImageSize;
use crate::rng::{Rng, derive_seed};
use crate::sample::Action;
use crate::sim::geometry_teacher::CELL_STATISTICS;
use crate::sim::render::render_main_points;
use crate::sim::{
    PRIVILEGED_STATE_DIM, STATE_DIM, ScriptedExpert, SimConfig, SimGeometryTeacher, Suite,
    TASKS_PER_SUITE, TabletopSim,
};
use crate::store::{EncodedFrame, ImageOrientation, Manifest, StoreWriter, WriterConfig};

/// Attempts per episode before giving up (the expert solves >95% on the first).
const MAX_ATTEMPTS: u64 = 20;

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub episodes: u64,
    pub suites: Vec<Suite>,
    /// Only these tasks, in turn (a single-task store separates learning where to go from
    /// learning which task is asked); `None` cycles every task of `suites`.
    pub tasks: Option<Vec<(Suite, u32)>>,
    pub seed: u64,
    pub image_size: u32,
    pub max_steps: u32,
    pub codec: ImageCodec,
    pub max_shard_bytes: u64,
    pub overwrite: bool,
    /// Threads simulating and encoding episodes.
    pub threads: usize,
    /// Also compute the simulator's geometry teacher (features of this width, the policy's
    /// `teacher_dim`) for every main-view frame; [`write_geometry_teacher_cache`] writes them.
    pub geometry_teacher_dim: Option<u32>,
    /// Probability that a step starts a drift of [`DRIFT_STEPS`] steps in which the gripper
    /// translates in a random direction at [`DRIFT_SPEED`] instead of as commanded (the
    /// commands are still recorded); 0 executes what is recorded.
    pub perturbation: f32,
    /// Every episode starts from the layout of this seed ([`SimConfig::shared_layout`]);
    /// `None` draws one per episode.
    pub shared_layout: Option<u64>,
}

/// Steps one drift of [`SynthConfig::perturbation`] lasts.
pub const DRIFT_STEPS: u32 = 5;

/// Speed of a drift, as a fraction of the full-scale translation: five steps take the
/// gripper about 6 cm off its path, the size of a policy's miss.
pub const DRIFT_SPEED: f32 = 0.5;

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            episodes: 40,
            suites: Suite::ALL.to_vec(),
            tasks: None,
            seed: 0,
            image_size: 128,
            max_steps: 400,
            codec: ImageCodec::default(),
            max_shard_bytes: crate::store::DEFAULT_MAX_SHARD_BYTES,
            overwrite: false,
            threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            geometry_teacher_dim: None,
            perturbation: 0.0,
            shared_layout: None,
        }
    }
}

/// One generated episode, images already encoded.
#[derive(Clone, Debug)]
pub struct SyntheticEpisode {
    pub suite: Suite,
    pub task_id: u32,
    pub seed: u64,
    pub instruction: String,
    pub frames: Vec<EncodedFrame>,
    /// Per frame, the geometry teacher's cell statistics of the main view (empty unless
    /// [`SynthConfig::geometry_teacher_dim`] is set).
    pub geometry: EpisodeGeometry,
}

/// Simulates episode `index` of a run (retrying failed attempts).
pub fn generate_episode(config: &SynthConfig, index: u64) -> Result<SyntheticEpisode> {
    let (suite, task_id) = episode_task(config, index)?;
    let sim_config = SimConfig {
        image_size: config.image_size,
        max_steps: config.max_steps,
        shared_layout: config.shared_layout,
    };
    let size = ImageSize::square(config.image_size);
    let teacher = config
        .geometry_teacher_dim
        .map(|dim| SimGeometryTeacher::new(GEOMETRY_GRID, dim));
    for attempt in 0..MAX_ATTEMPTS {
        let seed = derive_seed(&[config.seed, index, attempt]);
        let mut sim = TabletopSim::new(sim_config, suite.task(task_id), seed);
        let mut expert = ScriptedExpert::new(seed);
        let mut noise = ExecutionNoise::new(config.perturbation, derive_seed(&[seed, 1]));
        let mut frames = Vec::new();
        let mut geometry = Vec::new();
        loop {
            let observation = sim.observe();
            if let Some(teacher) = &teacher {
                let points = render_main_points(sim.world(), size);
                geometry.push(teacher.cell_statistics(&points, size));
            }
            let action: Action = expert.act(&sim);
            let mut state = observation.state;
            state.extend(sim.privileged_state());
            frames.push(EncodedFrame {
                main: config.codec.encode(&observation.main)?,
                wrist: config.codec.encode(&observation.wrist)?,
                action,
                state,
            });
            let outcome = sim.step(&noise.perturb(action));
            if outcome.success && expert.is_done() {
                return Ok(SyntheticEpisode {
                    suite,
                    task_id,
                    seed,
                    instruction: sim.instruction().to_owned(),
                    frames,
                    geometry,
                });
            }
            if outcome.steps >= config.max_steps {
                break;
            }
        }
    }
    Err(DatasetError::config(
        "synth",
        format!(
            "episode {index} ({} task {task_id}) failed {MAX_ATTEMPTS} attempts",
            suite.name()
        ),
    ))
}

/// The drifts of [`SynthConfig::perturbation`].
struct ExecutionNoise {
    probability: f32,
    /// Steps left in the current drift, and its translation.
    left: u32,
    direction: [f32; 3],
    rng: Rng,
}

impl ExecutionNoise {
    fn new(probability: f32, seed: u64) -> Self {
        ExecutionNoise {
            probability,
            left: 0,
            direction: [0.0; 3],
            rng: Rng::new(seed),
        }
    }

    /// What the gripper executes when the expert commands `action`.
    fn perturb(&mut self, mut action: Action) -> Action {
        if self.probability == 0.0 {
            return action;
        }
        if self.left == 0 && self.rng.next_f32() < self.probability {
            self.left = DRIFT_STEPS;
            self.direction = self.random_direction();
        }
        if self.left > 0 {
            self.left -= 1;
            for (command, direction) in action.iter_mut().zip(self.direction) {
                *command = DRIFT_SPEED * direction;
            }
        }
        action
    }

    /// A unit vector, mostly horizontal: a drift down would only press on the table.
    fn random_direction(&mut self) -> [f32; 3] {
        let angle = self.rng.uniform(0.0, std::f32::consts::TAU);
        let z = self.rng.uniform(-0.3, 0.5);
        let horizontal = (1.0 - z * z).sqrt();
        [horizontal * angle.cos(), horizontal * angle.sin(), z]
    }
}

/// The task of episode `index`.
fn episode_task(config: &SynthConfig, index: u64) -> Result<(Suite, u32)> {
    if let Some(tasks) = &config.tasks {
        if tasks.is_empty() {
            return Err(DatasetError::config("tasks", "at least one task"));
        }
        if let Some((suite, id)) = tasks.iter().find(|(_, id)| *id >= TASKS_PER_SUITE) {
            return Err(DatasetError::config(
                "tasks",
                format!(
                    "{}:{id}: task ids run from 0 to {}",
                    suite.name(),
                    TASKS_PER_SUITE - 1
                ),
            ));
        }
        return Ok(tasks[(index % tasks.len() as u64) as usize]);
    }
    if config.suites.is_empty() {
        return Err(DatasetError::config("suites", "at least one suite"));
    }
    let n_suites = config.suites.len() as u64;
    let suite = config.suites[(index % n_suites) as usize];
    Ok((suite, ((index / n_suites) % TASKS_PER_SUITE as u64) as u32))
}

/// Generates `config.episodes` episodes into a new store at `url`; `progress` is called with
/// the number of episodes written so far.
pub fn write_synthetic_store(
    url: &str,
    config: &SynthConfig,
    progress: impl FnMut(u64),
) -> Result<Manifest> {
    Ok(write_synthetic_store_with_geometry(url, config, progress)?.0)
}

/// One episode's geometry-teacher statistics: per frame, per grid cell.
pub type EpisodeGeometry = Vec<Vec<[f32; CELL_STATISTICS]>>;

/// The pooled grid of the geometry teacher: 8 × 8, one cell per VLM main-view token.
pub const GEOMETRY_GRID: u32 = 8;

/// [`write_synthetic_store`], also returning each episode's geometry statistics (empty
/// unless `config.geometry_teacher_dim` is set), in episode order.
pub fn write_synthetic_store_with_geometry(
    url: &str,
    config: &SynthConfig,
    mut progress: impl FnMut(u64),
) -> Result<(Manifest, Vec<EpisodeGeometry>)> {
    let mut geometry = Vec::new();
    if config.episodes == 0 {
        return Err(DatasetError::config("episodes", "must be at least 1"));
    }
    // A bad task list or noise level fails before anything is written.
    episode_task(config, 0)?;
    if !(0.0..=1.0).contains(&config.perturbation) {
        return Err(DatasetError::config(
            "perturbation",
            format!("{} is not a probability in [0, 1]", config.perturbation),
        ));
    }
    let selection = match &config.tasks {
        Some(tasks) => {
            let tasks: Vec<String> = tasks
                .iter()
                .map(|(suite, id)| format!("{}:{id}", suite.name()))
                .collect();
            format!("--tasks {}", tasks.join(","))
        }
        None => {
            let suites: Vec<&str> = config.suites.iter().map(|s| s.name()).collect();
            format!("--suite {}", suites.join(","))
        }
    };
    let layout = config
        .shared_layout
        .map(|seed| format!(" --shared-layout {seed}"))
        .unwrap_or_default();
    let mut writer = StoreWriter::create(
        url,
        WriterConfig {
            codec: config.codec,
            max_shard_bytes: config.max_shard_bytes,
            orientation: ImageOrientation::Rotated180,
            fps: 20.0,
            main_camera: ImageSize::square(config.image_size),
            wrist_camera: ImageSize::square(config.image_size),
            state_dim: STATE_DIM + PRIVILEGED_STATE_DIM,
            created_by: format!(
                "sgwam-dataset {} synth {selection} --episodes {} --seed {} --image-size {} \
                 --perturbation {}{layout}",
                env!("CARGO_PKG_VERSION"),
                config.episodes,
                config.seed,
                config.image_size,
                config.perturbation
            ),
            overwrite: config.overwrite,
        },
    )?;
    let threads = config.threads.max(1) as u64;
    let mut next = 0u64;
    while next < config.episodes {
        let wave: Vec<u64> = (next..(next + threads).min(config.episodes)).collect();
        let episodes: Vec<Result<SyntheticEpisode>> = std::thread::scope(|scope| {
            let handles: Vec<_> = wave
                .iter()
                .map(|&i| scope.spawn(move || generate_episode(config, i)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("episode thread panicked"))
                .collect()
        });
        for episode in episodes {
            let episode = episode?;
            let source = format!(
                "synth:{}:task{}:seed{:016x}",
                episode.suite.name(),
                episode.task_id,
                episode.seed
            );
            writer.begin_episode(&episode.instruction, Some(source))?;
            for frame in episode.frames {
                writer.push_encoded(frame)?;
            }
            writer.end_episode()?;
            geometry.push(episode.geometry);
            next += 1;
            progress(next);
        }
    }
    Ok((writer.finish()?, geometry))
}

/// Writes the simulator geometry teacher's features of a store just written by
/// [`write_synthetic_store_with_geometry`] as its teacher cache (default location beside the
/// store, keyed by the store, the teacher and the loader's orientation); returns the
/// cache's URL, what a job's `teacher_cache_url` takes.
pub fn write_geometry_teacher_cache(
    store_url: &str,
    manifest: &Manifest,
    geometry: &[EpisodeGeometry],
    dim: u32,
) -> Result<String> {
    use crate::teacher_cache::{
        CacheKey, CacheWriter, FeatureLayout, TEACHER_PREPROCESSING_VERSION, TeacherPreprocessing,
        default_cache_url,
    };
    if geometry.len() != manifest.episodes.len() {
        return Err(DatasetError::config(
            "geometry",
            format!(
                "{} episodes of statistics for a store of {}",
                geometry.len(),
                manifest.episodes.len()
            ),
        ));
    }
    let teacher = SimGeometryTeacher::new(GEOMETRY_GRID, dim);
    let key = CacheKey {
        store_content_hash: manifest.content_hash.clone(),
        teacher_weights_sha256: teacher.sha256(),
        preprocessing: TeacherPreprocessing {
            version: TEACHER_PREPROCESSING_VERSION,
            image_size: manifest.main_camera.width,
            pooled_grid: GEOMETRY_GRID,
            // The frames as stored are what the loader hands the policy (upright).
            orientation: manifest.orientation,
        },
    };
    let url = default_cache_url(store_url, &key);
    let layout = FeatureLayout {
        tokens: GEOMETRY_GRID * GEOMETRY_GRID,
        dim,
    };
    let created_by = format!(
        "sgwam-dataset {} synth --geometry-teacher",
        env!("CARGO_PKG_VERSION")
    );
    let (mut writer, _) = CacheWriter::open(
        &url,
        manifest,
        key,
        layout,
        &teacher.description(),
        &created_by,
    )?;
    for episode in writer.pending_episodes() {
        let features: Vec<half::f16> = geometry[episode as usize]
            .iter()
            .flat_map(|cells| teacher.features(cells))
            .map(half::f16::from_f32)
            .collect();
        writer.write_episode(episode, &features)?;
    }
    writer.finish()?;
    Ok(url)
}
