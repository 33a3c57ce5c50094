//! Closed-loop evaluation on the synthetic tabletop simulator, in the shape of LIBERO's
//! protocol: suites of 10 tasks, N episodes per task from held-out layout seeds, the
//! policy's chunk executed `replan_steps` actions at a time, success when every goal holds
//! within the step limit. The perturbation suite repeats the four suites under one of seven
//! LIBERO-Plus-style perturbations per episode.
//!
//! Up to `batch_episodes` episodes, across tasks and suites, run in lockstep, so one batched
//! forward pass serves them all; their simulators step and render on every core meanwhile.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;
use sgwam_dataset::rng::{Rng, derive_seed};
use sgwam_dataset::sim::{
    Observation, ScriptedExpert, SimConfig, Suite, TASKS_PER_SUITE, TabletopSim,
};
use sgwam_dataset::{ImageSize, RgbImage};
use sgwam_trainer::serving::PolicyInput;

use crate::perturb::Perturbation;

/// Anything that answers observations with action chunks (a local policy, a server).
pub trait ChunkPolicy {
    fn chunks(&mut self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>>;
}

impl ChunkPolicy for sgwam_trainer::serving::ServedPolicy {
    fn chunks(&mut self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        self.predict(inputs)
    }
}

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalConfig {
    pub suites: Vec<Suite>,
    /// Under each perturbation in turn, every suite again (empty: nominal only).
    pub perturbations: Vec<Perturbation>,
    pub tasks_per_suite: u32,
    pub episodes_per_task: u32,
    /// Actions of each chunk executed before asking again (openpi's LIBERO client: 5).
    pub replan_steps: usize,
    pub max_steps: u32,
    /// Camera image side the simulator renders (the policy resizes as it was trained).
    pub image_size: u32,
    /// Seeds of the evaluation layouts, disjoint from the synthetic store's.
    pub seed: u64,
    /// Main-view image strips of the first episode of each task are written here.
    pub strips: Option<PathBuf>,
    /// Most episodes run in lockstep, one policy call serving all of them.
    pub batch_episodes: usize,
    /// Every episode starts from the layout of this seed ([`SimConfig::shared_layout`], as
    /// `sgwam-dataset synth --shared-layout`); perturbations apply on top of it. `None`
    /// draws a layout per episode.
    pub shared_layout: Option<u64>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            suites: Suite::ALL.to_vec(),
            perturbations: Vec::new(),
            tasks_per_suite: TASKS_PER_SUITE,
            episodes_per_task: 5,
            replan_steps: 5,
            max_steps: 400,
            image_size: 128,
            seed: 1_000_003,
            strips: None,
            batch_episodes: 256,
            shared_layout: None,
        }
    }
}

impl EvalConfig {
    /// The simulator every episode of this evaluation runs in.
    pub fn sim_config(&self) -> SimConfig {
        SimConfig {
            image_size: self.image_size,
            max_steps: self.max_steps,
            shared_layout: self.shared_layout,
        }
    }
}

/// One episode's result.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub suite: String,
    pub perturbation: String,
    pub task_id: u32,
    pub episode: u32,
    pub success: bool,
    pub steps: u32,
    /// Whether the gripper ever held an object a goal names: the first sub-task of every
    /// task, a graded signal where success is rare (a small or young policy).
    pub grasped: bool,
    /// Goals that held when the episode ended, of `goals`.
    pub goals_done: u32,
    pub goals: u32,
}

/// Successes over episodes with the Wilson score interval (95 %).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Rate {
    pub successes: u32,
    pub episodes: u32,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

impl Rate {
    pub fn new(successes: u32, episodes: u32) -> Self {
        let (low, high) = wilson_interval(successes, episodes, 1.959_964);
        Self {
            successes,
            episodes,
            rate: if episodes == 0 {
                0.0
            } else {
                successes as f64 / episodes as f64
            },
            low,
            high,
        }
    }
}

/// The Wilson score interval of `k` successes in `n` trials at `z` standard deviations.
pub fn wilson_interval(k: u32, n: u32, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// `(perturbation, suite, rate)` rows; perturbation "none" is the nominal suites, suite
/// "all" every suite of that perturbation.
pub type RateRows = Vec<(String, String, Rate)>;

/// Every episode, and the rates per (perturbation, suite).
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub config: EvalConfig,
    pub episodes: Vec<EpisodeResult>,
    /// Success rates.
    pub rates: RateRows,
    /// Rates of episodes that grasped a goal object ([`EpisodeResult::grasped`]).
    pub grasp_rates: RateRows,
}

impl EvalReport {
    fn from_episodes(config: EvalConfig, episodes: Vec<EpisodeResult>) -> Self {
        Self {
            rates: rate_rows(&episodes, |e| e.success),
            grasp_rates: rate_rows(&episodes, |e| e.grasped),
            config,
            episodes,
        }
    }

    /// The success rates as a Markdown table, one row per perturbation, one column per suite.
    pub fn table(&self) -> String {
        rate_table(&self.rates)
    }

    /// [`Self::table`] of the grasp rates.
    pub fn grasp_table(&self) -> String {
        rate_table(&self.grasp_rates)
    }
}

/// The rate of episodes where `counts` holds, per (perturbation, suite) in order of first
/// appearance, then per perturbation over all its suites.
fn rate_rows(episodes: &[EpisodeResult], counts: impl Fn(&EpisodeResult) -> bool) -> RateRows {
    let mut keys: Vec<(String, String)> = Vec::new();
    for e in episodes {
        let key = (e.perturbation.clone(), e.suite.clone());
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    let rate_of = |filter: &dyn Fn(&EpisodeResult) -> bool| {
        let chosen: Vec<&EpisodeResult> = episodes.iter().filter(|e| filter(e)).collect();
        Rate::new(
            chosen.iter().filter(|e| counts(e)).count() as u32,
            chosen.len() as u32,
        )
    };
    let mut rates: RateRows = keys
        .iter()
        .map(|(p, s)| {
            let rate = rate_of(&|e| &e.perturbation == p && &e.suite == s);
            (p.clone(), s.clone(), rate)
        })
        .collect();
    let mut perturbations: Vec<String> = keys.iter().map(|(p, _)| p.clone()).collect();
    perturbations.dedup();
    for p in perturbations {
        let rate = rate_of(&|e| e.perturbation == p);
        rates.push((p, "all".into(), rate));
    }
    rates
}

/// Rate rows as a Markdown table, one row per perturbation, one column per suite.
fn rate_table(rates: &RateRows) -> String {
    let mut suites: Vec<&str> = Vec::new();
    let mut rows: Vec<&str> = Vec::new();
    for (p, s, _) in rates {
        if !suites.contains(&s.as_str()) {
            suites.push(s);
        }
        if !rows.contains(&p.as_str()) {
            rows.push(p);
        }
    }
    let mut out = format!("| perturbation | {} |\n", suites.join(" | "));
    out += &format!("|---|{}\n", "---|".repeat(suites.len()));
    for row in rows {
        let cells: Vec<String> = suites
            .iter()
            .map(|suite| {
                rates
                    .iter()
                    .find(|(p, s, _)| p == row && s == suite)
                    .map_or("-".into(), |(_, _, r)| {
                        format!(
                            "{:.1}% [{:.1}, {:.1}] (n={})",
                            100.0 * r.rate,
                            100.0 * r.low,
                            100.0 * r.high,
                            r.episodes
                        )
                    })
            })
            .collect();
        out += &format!("| {row} | {} |\n", cells.join(" | "));
    }
    out
}

/// Who acts in the evaluated episodes.
pub enum Actor<'a> {
    /// A policy answering observations with chunks, `replan_steps` actions of each executed.
    Policy(&'a mut dyn ChunkPolicy),
    /// The scripted expert that wrote the demonstrations, acting on the simulator's state at
    /// every step: the ceiling a learned policy is read against, in the same episodes.
    ScriptedExpert,
}

/// Runs every configured episode against `policy`; `progress` is told after each task.
pub fn evaluate(
    policy: &mut dyn ChunkPolicy,
    config: &EvalConfig,
    progress: impl FnMut(&str),
) -> anyhow::Result<EvalReport> {
    evaluate_actor(Actor::Policy(policy), config, progress)
}

/// [`evaluate`] with the scripted expert acting: the same layouts, step limit, success and
/// grasp criteria.
pub fn evaluate_expert(
    config: &EvalConfig,
    progress: impl FnMut(&str),
) -> anyhow::Result<EvalReport> {
    evaluate_actor(Actor::ScriptedExpert, config, progress)
}

fn evaluate_actor(
    mut actor: Actor<'_>,
    config: &EvalConfig,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<EvalReport> {
    let (tasks, planned) = plan(config);
    let mut left: Vec<u32> = vec![0; tasks.len()];
    for p in &planned {
        left[p.task] += 1;
    }
    let mut episodes = Vec::with_capacity(planned.len());
    for group in planned.chunks(config.batch_episodes.max(1)) {
        let ended = run_lockstep(&mut actor, config, group, &mut |p: &Planned| {
            left[p.task] -= 1;
            if left[p.task] == 0 {
                let (perturbation, suite, task_id) = tasks[p.task];
                progress(&format!(
                    "{} / {} / task {task_id}",
                    perturbation.map_or("none", Perturbation::name),
                    suite.name()
                ));
            }
        })?;
        episodes.extend(ended);
    }
    Ok(EvalReport::from_episodes(config.clone(), episodes))
}

/// A task of the evaluation: its perturbation, suite and id.
type TaskKey = (Option<Perturbation>, Suite, u32);

/// One episode the evaluation will run.
#[derive(Debug, Clone, Copy)]
struct Planned {
    perturbation: Option<Perturbation>,
    suite: Suite,
    task_id: u32,
    episode: u32,
    /// Index of its task in [`plan`]'s task list.
    task: usize,
}

impl Planned {
    fn seed(&self, config: &EvalConfig) -> u64 {
        derive_seed(&[
            config.seed,
            self.suite as u64,
            self.task_id as u64,
            self.episode as u64,
        ])
    }
}

/// Every task and every episode, perturbation by perturbation, suite by suite, task by task.
fn plan(config: &EvalConfig) -> (Vec<TaskKey>, Vec<Planned>) {
    let mut conditions: Vec<Option<Perturbation>> = vec![None];
    conditions.extend(config.perturbations.iter().copied().map(Some));
    let mut tasks = Vec::new();
    let mut planned = Vec::new();
    for perturbation in conditions {
        for &suite in &config.suites {
            for task_id in 0..config.tasks_per_suite.min(TASKS_PER_SUITE) {
                let task = tasks.len();
                tasks.push((perturbation, suite, task_id));
                planned.extend((0..config.episodes_per_task).map(|episode| Planned {
                    perturbation,
                    suite,
                    task_id,
                    episode,
                    task,
                }));
            }
        }
    }
    (tasks, planned)
}

/// Runs `group`'s episodes in lockstep, one policy call a round for every episode still
/// going, and returns their results in `group`'s order. `ended` is told as each one ends.
fn run_lockstep(
    actor: &mut Actor<'_>,
    config: &EvalConfig,
    group: &[Planned],
    ended: &mut dyn FnMut(&Planned),
) -> anyhow::Result<Vec<EpisodeResult>> {
    let sim_config = config.sim_config();
    let mut envs: Vec<Episode> = parallel_map(group.to_vec(), |planned| {
        Episode::new(sim_config, planned, config)
    });
    if matches!(actor, Actor::ScriptedExpert) {
        for env in &mut envs {
            env.expert = Some(ScriptedExpert::new(derive_seed(&[env.seed, 0xE4E4])));
        }
    }
    loop {
        let mut active: Vec<&mut Episode> =
            envs.iter_mut().filter(|e| e.outcome.is_none()).collect();
        if active.is_empty() {
            break;
        }
        let plans: Vec<Vec<[f32; 7]>> = match actor {
            // The expert acts on the simulator's state; only a strip needs the views.
            Actor::ScriptedExpert => {
                for env in active.iter_mut().filter(|e| e.strip.is_some()) {
                    env.input();
                }
                vec![Vec::new(); active.len()]
            }
            Actor::Policy(policy) => {
                let inputs = parallel_map_mut(&mut active, |env| env.input());
                let chunks = policy.chunks(&inputs)?;
                executed_actions(chunks, inputs.len(), config.replan_steps)?
            }
        };
        let replan_steps = config.replan_steps;
        let mut work: Vec<(&mut Episode, Vec<[f32; 7]>)> = active.into_iter().zip(plans).collect();
        parallel_map_mut(&mut work, |(env, actions)| {
            env.execute(actions, replan_steps)
        });
        // Everything in `work` was going before this round.
        for (env, _) in &work {
            if env.outcome.is_some() {
                ended(&env.planned);
            }
        }
    }
    envs.into_iter().map(|env| env.finish(config)).collect()
}

/// The actions of each chunk that will run, checked: one chunk an observation, none empty,
/// 7 values an action, at most `replan_steps` of each.
fn executed_actions(
    chunks: Vec<Vec<Vec<f32>>>,
    observations: usize,
    replan_steps: usize,
) -> anyhow::Result<Vec<Vec<[f32; 7]>>> {
    anyhow::ensure!(
        chunks.len() == observations,
        "the policy answered {} of {observations} observations",
        chunks.len(),
    );
    chunks
        .into_iter()
        .map(|chunk| {
            anyhow::ensure!(
                !chunk.is_empty(),
                "the policy returned an empty action chunk"
            );
            chunk
                .iter()
                .take(replan_steps)
                .map(|action| {
                    action.as_slice().try_into().with_context(|| {
                        format!("the policy's actions have {} values, not 7", action.len())
                    })
                })
                .collect()
        })
        .collect()
}

/// `f` over `items` on up to the machine's cores, results in order. Simulating and
/// rendering an episode is independent of every other, and a policy call waits for all.
fn parallel_map<T: Send, R: Send>(items: Vec<T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    let mut items: Vec<Option<T>> = items.into_iter().map(Some).collect();
    parallel_map_mut(&mut items, |item| f(item.take().expect("taken once")))
}

/// [`parallel_map`] over mutable references.
fn parallel_map_mut<T: Send, R: Send>(items: &mut [T], f: impl Fn(&mut T) -> R + Sync) -> Vec<R> {
    /// Fewer episodes than this a thread cost more to hand out than to run in place.
    const MIN_PER_THREAD: usize = 4;
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(items.len().div_ceil(MIN_PER_THREAD))
        .max(1);
    if threads == 1 {
        return items.iter_mut().map(f).collect();
    }
    let per_thread = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks_mut(per_thread)
            .map(|part| scope.spawn(move || part.iter_mut().map(f).collect::<Vec<R>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("an evaluation thread panicked"))
            .collect()
    })
}

/// One simulated episode and its perturbation.
struct Episode {
    planned: Planned,
    sim: TabletopSim,
    /// The views and state now; rendered when the policy asks, not after every step.
    observation: Option<Observation>,
    instruction: String,
    seed: u64,
    rng: Rng,
    /// Acts instead of a policy when the scripted expert is evaluated.
    expert: Option<ScriptedExpert>,
    outcome: Option<(bool, u32)>,
    /// The gripper has held a goal's object.
    grasped: bool,
    /// What the policy saw, for the first episode of each task when strips are written.
    strip: Option<Vec<RgbImage>>,
    queries: usize,
}

impl Episode {
    fn new(sim_config: SimConfig, planned: Planned, config: &EvalConfig) -> Self {
        let seed = planned.seed(config);
        let mut sim = TabletopSim::new(sim_config, planned.suite.task(planned.task_id), seed);
        let perturbation = planned.perturbation;
        let observation = perturbation.map(|p| p.prepare(&mut sim, seed));
        let instruction = match perturbation {
            Some(p) => p.instruction(sim.instruction(), seed),
            None => sim.instruction().to_string(),
        };
        let strip = (config.strips.is_some() && planned.episode == 0).then(Vec::new);
        Self {
            planned,
            sim,
            observation,
            instruction,
            seed,
            rng: Rng::new(derive_seed(&[seed, 0x5E05])),
            expert: None,
            outcome: None,
            grasped: false,
            strip,
            queries: 0,
        }
    }

    /// What the policy sees now (camera perturbations applied).
    fn input(&mut self) -> PolicyInput {
        let observation = self.observation.get_or_insert_with(|| self.sim.observe());
        let (mut main, mut wrist) = (observation.main.clone(), observation.wrist.clone());
        let mut state = observation.state.clone();
        if let Some(p) = self.planned.perturbation {
            p.apply_to_views(&mut main, &mut wrist, self.seed, &mut self.rng);
        }
        // The strip shows what the policy saw (perturbations included) every few queries.
        if let Some(strip) = self.strip.as_mut()
            && self.queries.is_multiple_of(STRIP_EVERY_QUERIES)
            && strip.len() < STRIP_FRAMES
        {
            strip.push(main.clone());
        }
        self.queries += 1;
        state.extend(self.sim.privileged_state());
        PolicyInput {
            images: vec![main, wrist],
            instruction: self.instruction.clone(),
            state,
        }
    }

    /// Runs `actions` (the expert's own, `replan_steps` of them, when it acts) until the
    /// episode ends.
    fn execute(&mut self, actions: &[[f32; 7]], replan_steps: usize) {
        if let Some(mut expert) = self.expert.take() {
            for _ in 0..replan_steps {
                let action = expert.act(&self.sim);
                if self.step(&action) {
                    break;
                }
            }
            self.expert = Some(expert);
            return;
        }
        for action in actions {
            if self.step(action) {
                break;
            }
        }
    }

    /// One simulator step; whether the episode has ended.
    fn step(&mut self, action: &[f32; 7]) -> bool {
        let outcome = self.sim.step(action);
        self.observation = None;
        let held = self.sim.world().held();
        self.grasped |= self.sim.goals().iter().any(|g| Some(g.object) == held);
        if outcome.done {
            self.outcome = Some((outcome.success, outcome.steps));
        }
        outcome.done
    }

    /// The result, and the strip written where the config says.
    fn finish(self, config: &EvalConfig) -> anyhow::Result<EpisodeResult> {
        let Planned {
            perturbation,
            suite,
            task_id,
            episode,
            ..
        } = self.planned;
        let label = perturbation.map_or("none", Perturbation::name);
        if let (Some(dir), Some(frames)) = (&config.strips, &self.strip) {
            let name = format!("{label}-{}-task{task_id:02}-ep0.png", suite.name());
            write_strip(&dir.join(name), frames)?;
        }
        let (success, steps) = self.outcome.expect("every episode ended");
        let goals = self.sim.goals().len();
        Ok(EpisodeResult {
            suite: suite.name().into(),
            perturbation: label.into(),
            task_id,
            episode,
            success,
            steps,
            grasped: self.grasped,
            goals_done: (0..goals).filter(|&g| self.sim.goal_done(g)).count() as u32,
            goals: goals as u32,
        })
    }
}

/// The strip: the main view the policy was given at every 4th query, at most 12 frames.
const STRIP_FRAMES: usize = 12;
const STRIP_EVERY_QUERIES: usize = 4;

/// Writes frames side by side as one PNG.
fn write_strip(path: &Path, frames: &[RgbImage]) -> anyhow::Result<()> {
    let Some(first) = frames.first() else {
        return Ok(());
    };
    let (w, h) = (first.width, first.height);
    let mut strip = RgbImage::new(ImageSize {
        width: w * frames.len() as u32,
        height: h,
    });
    for (i, frame) in frames.iter().enumerate() {
        for y in 0..h.min(frame.height) {
            for x in 0..w.min(frame.width) {
                strip.set_pixel(i as u32 * w + x, y, frame.pixel(x, y));
            }
        }
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    image::save_buffer(
        path,
        &strip.data,
        strip.width,
        strip.height,
        image::ExtendedColorType::Rgb8,
    )
    .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_known_values() {
        // 8 of 10 at 95 %: [0.490, 0.943] (Wilson 1927; standard tables).
        let (low, high) = wilson_interval(8, 10, 1.959_964);
        assert!(
            (low - 0.4902).abs() < 1e-3 && (high - 0.9433).abs() < 1e-3,
            "{low} {high}"
        );
        let (low, high) = wilson_interval(0, 5, 1.959_964);
        assert!(low.abs() < 1e-12, "{low}");
        assert!((high - 0.4345).abs() < 1e-3, "{high}");
        assert_eq!(wilson_interval(0, 0, 1.96), (0.0, 1.0));
    }

    /// A "policy" that replays the scripted expert on mirror copies of the evaluator's
    /// episodes (same seeds, same executed actions, hence the same states): a competent
    /// policy must be scored as one. It checks that every observation it is given is the
    /// one its mirror's state renders now, and counts the observations of each call.
    struct ExpertMirror {
        config: EvalConfig,
        planned: Vec<Planned>,
        next: usize,
        mirrors: Vec<(TabletopSim, ScriptedExpert, bool)>,
        calls: Vec<usize>,
    }

    impl ExpertMirror {
        fn new(config: &EvalConfig) -> Self {
            Self {
                config: config.clone(),
                planned: plan(config).1,
                next: 0,
                mirrors: Vec::new(),
                calls: Vec::new(),
            }
        }

        /// The evaluator's next lockstep group, in its order.
        fn next_group(&mut self) {
            let sim_config = self.config.sim_config();
            let end = (self.next + self.config.batch_episodes).min(self.planned.len());
            self.mirrors = self.planned[self.next..end]
                .iter()
                .map(|p| {
                    let seed = p.seed(&self.config);
                    let sim = TabletopSim::new(sim_config, p.suite.task(p.task_id), seed);
                    (sim, ScriptedExpert::new(seed), false)
                })
                .collect();
            self.next = end;
        }
    }

    impl ChunkPolicy for ExpertMirror {
        fn chunks(&mut self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
            if self.mirrors.iter().all(|(_, _, done)| *done) {
                self.next_group();
            }
            self.calls.push(inputs.len());
            let live = self.mirrors.iter_mut().filter(|m| !m.2);
            let mut chunks = Vec::new();
            for ((sim, expert, done), input) in live.zip(inputs) {
                let now = sim.observe();
                assert_eq!(input.images[0], now.main, "a stale main view");
                assert_eq!(input.images[1], now.wrist, "a stale wrist view");
                assert_eq!(input.state[..now.state.len()], now.state[..]);
                let mut chunk = Vec::new();
                for _ in 0..self.config.replan_steps {
                    let action = expert.act(sim);
                    chunk.push(action.to_vec());
                    if sim.step(&action).done {
                        *done = true;
                        break;
                    }
                }
                chunks.push(chunk);
            }
            assert_eq!(
                chunks.len(),
                inputs.len(),
                "mirrors out of step with the evaluator"
            );
            Ok(chunks)
        }
    }

    #[test]
    fn the_scripted_expert_is_scored_as_competent() {
        let config = EvalConfig {
            suites: vec![Suite::Spatial, Suite::Long],
            tasks_per_suite: 3,
            episodes_per_task: 3,
            image_size: 16,
            ..EvalConfig::default()
        };
        let mut expert = ExpertMirror::new(&config);
        let report = evaluate(&mut expert, &config, |_| {}).unwrap();
        // All 18 episodes, across tasks and suites, share each policy call.
        assert_eq!(expert.calls[0], 18);
        let all = &report.rates.iter().find(|(_, s, _)| s == "all").unwrap().2;
        assert_eq!(all.episodes, 18);
        assert!(all.rate >= 0.8, "the expert scored {all:?}");
        let grasped = &report
            .grasp_rates
            .iter()
            .find(|(_, s, _)| s == "all")
            .unwrap()
            .2;
        assert!(grasped.rate >= all.rate, "{grasped:?} vs {all:?}");
        for e in &report.episodes {
            assert!(e.goals >= 1 && e.goals_done <= e.goals, "{e:?}");
            assert_eq!(e.success, e.goals_done == e.goals, "{e:?}");
            assert!(!e.success || e.grasped, "{e:?}");
        }
        assert!(
            report
                .episodes
                .iter()
                .filter(|e| e.success)
                .all(|e| e.steps < 400)
        );
    }

    /// The evaluator starts every episode from the shared layout, as the mirror does: were
    /// the two scenes different, the mirror's chunks would fail the evaluator's episodes.
    #[test]
    fn a_shared_layout_is_the_scene_of_every_episode() {
        let config = EvalConfig {
            suites: vec![Suite::Goal],
            tasks_per_suite: 4,
            episodes_per_task: 2,
            image_size: 16,
            shared_layout: Some(3),
            ..EvalConfig::default()
        };
        let mut expert = ExpertMirror::new(&config);
        let report = evaluate(&mut expert, &config, |_| {}).unwrap();
        let all = &report.rates.iter().find(|(_, s, _)| s == "all").unwrap().2;
        assert_eq!(all.episodes, 8);
        assert!(all.rate >= 0.85, "the expert scored {all:?}");
    }

    #[test]
    fn lockstep_groups_of_any_size_give_the_same_episodes_in_the_same_order() {
        let config = EvalConfig {
            suites: vec![Suite::Spatial, Suite::Object],
            tasks_per_suite: 2,
            episodes_per_task: 3,
            image_size: 16,
            ..EvalConfig::default()
        };
        let run = |batch_episodes: usize| {
            let config = EvalConfig {
                batch_episodes,
                ..config.clone()
            };
            let mut expert = ExpertMirror::new(&config);
            let mut tasks_done = Vec::new();
            let report =
                evaluate(&mut expert, &config, |t| tasks_done.push(t.to_string())).unwrap();
            let episodes: Vec<_> = report
                .episodes
                .iter()
                .map(|e| (e.suite.clone(), e.task_id, e.episode, e.success, e.steps))
                .collect();
            tasks_done.sort();
            (
                episodes,
                tasks_done,
                expert.calls.iter().copied().max().unwrap(),
            )
        };
        let (all_at_once, tasks, widest) = run(256);
        assert_eq!(widest, 12);
        // Groups of 5 split tasks between groups; every task is still reported once.
        let (in_fives, tasks_in_fives, widest_in_fives) = run(5);
        assert_eq!(widest_in_fives, 5);
        assert_eq!(in_fives, all_at_once);
        assert_eq!(tasks_in_fives, tasks);
        assert_eq!(tasks.len(), 4, "{tasks:?}");
        let order: Vec<_> = all_at_once
            .iter()
            .map(|e| (e.0.clone(), e.1, e.2))
            .collect();
        let mut sorted = order.clone();
        sorted.sort_by_key(|(suite, task, episode)| (suite != "spatial", *task, *episode));
        assert_eq!(
            order, sorted,
            "episodes are reported suite by suite, task by task"
        );
    }

    #[test]
    fn the_scripted_expert_acts_in_the_same_episodes_and_is_scored_as_competent() {
        let config = EvalConfig {
            suites: vec![Suite::Object, Suite::Goal],
            tasks_per_suite: 3,
            episodes_per_task: 2,
            image_size: 16,
            ..EvalConfig::default()
        };
        let report = evaluate_expert(&config, |_| {}).unwrap();
        assert_eq!(report.episodes.len(), 12);
        let all = &report.rates.iter().find(|(_, s, _)| s == "all").unwrap().2;
        assert!(all.rate >= 0.8, "the expert scored {all:?}");
        // Its episodes are the evaluator's: a still policy in the same config fails them all
        // at the step limit, the expert finishes most well before it.
        assert!(
            report
                .episodes
                .iter()
                .filter(|e| e.success)
                .all(|e| e.steps < config.max_steps && e.grasped)
        );
    }

    #[test]
    fn policies_see_the_proprio_and_privileged_state() {
        struct Records(Vec<usize>);
        impl ChunkPolicy for Records {
            fn chunks(&mut self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
                self.0.extend(inputs.iter().map(|i| i.state.len()));
                Ok(inputs.iter().map(|_| vec![vec![0.0; 7]; 8]).collect())
            }
        }
        let config = EvalConfig {
            suites: vec![Suite::Spatial],
            tasks_per_suite: 1,
            episodes_per_task: 2,
            max_steps: 10,
            image_size: 16,
            ..EvalConfig::default()
        };
        let mut policy = Records(Vec::new());
        evaluate(&mut policy, &config, |_| {}).unwrap();
        let expected = sgwam_dataset::sim::STATE_DIM + sgwam_dataset::sim::PRIVILEGED_STATE_DIM;
        assert!(!policy.0.is_empty() && policy.0.iter().all(|&n| n == expected));
    }

    #[test]
    fn a_still_policy_never_succeeds_and_rates_are_tabulated() {
        struct Still;
        impl ChunkPolicy for Still {
            fn chunks(&mut self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
                Ok(inputs.iter().map(|_| vec![vec![0.0; 7]; 8]).collect())
            }
        }
        let config = EvalConfig {
            suites: vec![Suite::Spatial, Suite::Goal],
            perturbations: vec![Perturbation::Lighting],
            tasks_per_suite: 2,
            episodes_per_task: 2,
            max_steps: 30,
            image_size: 32,
            ..EvalConfig::default()
        };
        let report = evaluate(&mut Still, &config, |_| {}).unwrap();
        assert_eq!(report.episodes.len(), 2 * 2 * 2 * 2);
        assert!(
            report
                .episodes
                .iter()
                .all(|e| !e.success && !e.grasped && e.steps == 30)
        );
        assert!(report.grasp_table().contains("0.0% [0.0, 32.4] (n=8)"));
        let all = report
            .rates
            .iter()
            .find(|(p, s, _)| p == "none" && s == "all")
            .unwrap();
        assert_eq!(all.2, Rate::new(0, 8));
        let table = report.table();
        assert!(table.contains("| lighting |"), "{table}");
        assert!(table.contains("0.0% [0.0, 32.4] (n=8)"), "{table}");
    }
}
