//! The `evaluate` task: a planner on the worker drives a batch of episodes on a sim actor.
//!
//! 1. Every model input's latest checkpoint is located through the coordinator and fetched from
//!    the agent that wrote it (iceoryx2 on the same host, zenoh otherwise), each file's sha256
//!    checked, into this task's folder; the planner loads the fetched copies.
//! 2. A sim actor is chosen among the live ones (by task id) and a session of `episodes` envs
//!    opened on it (iceoryx2 on the same host): on a Maze2D map single-task (the map's fixed
//!    goal) or Multi2D (a random target per episode), as Diffuser evaluates
//!    (reference/maze2d.md §6.4); on a D4RL locomotion body the reward protocol (no goal).
//! 3. Every env runs one whole episode (the map's time limit; a locomotion episode ends at 1,000
//!    steps or where the body falls), the planner advancing all of them per call. Returns are
//!    normalized with the D4RL reference scores the spec carries.
//!
//! Output: `episodes.jsonl` (start, goal, return, score, steps to goal, subgoals used, the first
//! subgoal plan and, for the first few episodes, the executed positions) and the summary.
//!
//! In follow mode (`every`, see [`follow`]) the task runs beside its model inputs' training
//! and repeats steps 1–3 at their checkpoints as they appear: metric `score` over training
//! steps, the curve in the summary, the last evaluation's episodes in `episodes.jsonl`.

use hdmi_shared::serde_defaults::is_zero;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use hdmi_shared::agent::TaskContext;
use hdmi_shared::runtime::{AGENTS, Assignment, LiveAgent, Role, topic};
use hdmi_shared::sim::{OpenRequest, Opened, SimClient};
use hdmi_shared::task::{TaskError, names};
use hdmi_shared::transport::Route;
use serde::{Deserialize, Serialize};

use crate::hierarchy::store;
use crate::kinds::{CurvePoint, EvalSummary, Evaluate, ScoreMetric, TrainSummary};
use crate::oracle::{MazeCells, OraclePlanner};
use crate::planner::{
    ActionRule, AimCounts, BcPolicy, FlatPlanner, FlatPlannerConfig, HdmiPlanner,
    HdmiPlannerConfig, Levels, Policy, Tracking, Weights,
};
use crate::task_io::Pin;
use crate::train::{
    Bc, Flat, InverseLearner, Learner, LevelDiffuser, Loaded, load_ema, load_initial,
};

/// Goal protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// The map's fixed goal.
    SingleTask,
    /// A random target per episode.
    Multi2d,
    /// Reward maximizing on a D4RL locomotion body (Alg. 3): no goal, the return is the score.
    Reward,
}

impl Protocol {
    /// Whether the protocol sends the agent to a goal (the Maze2D ones) rather than asking for
    /// return.
    pub fn has_goal(self) -> bool {
        self != Self::Reward
    }

    /// The name in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::SingleTask => "single_task",
            Self::Multi2d => "multi2d",
            Self::Reward => "reward",
        }
    }

    /// The name evaluation tasks carry (`evaluate-hdmi-single-0`, …).
    pub fn slug(self) -> &'static str {
        match self {
            Self::SingleTask => "single",
            Self::Multi2d => "multi2d",
            Self::Reward => "reward",
        }
    }
}

/// Which episodes an evaluation draws. **Validation** episodes are what progress evaluations,
/// sweep objectives and any tuning read; **test** episodes report scores, and nothing is tuned on
/// them. The two never share an episode seed: a test evaluation's seeds are offset by
/// [`TEST_SEED_OFFSET`], past every validation seed (the job planner keeps validation seeds
/// under it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// For tuning (the evaluations made before splits existed were these).
    #[default]
    Validation,
    /// For reporting.
    Test,
}

/// Added to every test episode's seed: validation seeds stay below it.
pub const TEST_SEED_OFFSET: u64 = 1 << 32;

impl Split {
    /// The name in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Validation => "validation",
            Self::Test => "test",
        }
    }

    /// The seed an evaluation task's envs and planner draw from: its evaluation seed plus its
    /// first episode's index, past [`TEST_SEED_OFFSET`] for the test split.
    pub fn episode_seed(self, seed: u64, first_episode: usize) -> u64 {
        let base = seed.wrapping_add(first_episode as u64);
        match self {
            Self::Validation => base,
            Self::Test => base.wrapping_add(TEST_SEED_OFFSET),
        }
    }

    fn is_validation(&self) -> bool {
        *self == Self::Validation
    }
}

/// Which planner, with its knobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlannerSpec {
    /// HDMI: inputs `train-goal`, `train-trajectory`, `train-inverse`.
    Hdmi(HdmiPlannerConfig),
    /// The flat baseline (a short horizon, re-planned: Decision-Diffuser style): input `train`.
    Flat(FlatPlannerConfig),
    /// The Diffuser-style baseline (one diffuser over a horizon as long as the task, planned once
    /// by default): input `train-diffuser`, a flat model like `train`'s.
    Diffuser(FlatPlannerConfig),
    /// Behaviour cloning (the reward protocol's reference policy): input `train-bc`.
    Bc(BcPolicyConfig),
}

/// The cloned policy's knobs.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcPolicyConfig {
    /// As [`HdmiPlannerConfig::weights`].
    #[serde(skip_serializing_if = "Weights::is_trained")]
    pub weights: Weights,
}

/// An `evaluate` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// The row this evaluates (e.g. `HDMI`).
    pub label: String,
    /// The map.
    pub env: String,
    /// Goal protocol.
    pub protocol: Protocol,
    /// Validation or test episodes (left out of the spec for validation, as specs were written
    /// before splits existed).
    #[serde(default, skip_serializing_if = "Split::is_validation")]
    pub split: Split,
    /// Episodes in this task.
    pub episodes: usize,
    /// Index of this task's first episode in the evaluation (for records).
    pub first_episode: usize,
    /// Seed of the envs and the planner (the task's envs and planner draw from
    /// [`Split::episode_seed`], one stream per env).
    pub seed: u64,
    /// The planning seed whose episodes these are (the report groups by it; see the job's
    /// `evaluate.planning_seeds`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub planning_seed: usize,
    /// D4RL reference returns (random, expert) that normalize scores.
    pub ref_min: f64,
    /// See `ref_min`.
    pub ref_max: f64,
    /// The map's episode length, the total of the task's progress (the sim actor ends every
    /// episode there); unset in specs written before it was recorded, which then report the
    /// step alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_limit: Option<usize>,
    /// Episodes whose executed positions are recorded (for figures).
    #[serde(default = "default_recorded")]
    pub record_paths: usize,
    /// The planner.
    pub planner: PlannerSpec,
    /// The map's grid, one row of D4RL characters per entry (`#` a wall): what the oracle planner
    /// (`levels = "oracle"`) searches; empty for every other planner.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub maze: Vec<String>,
    /// The revision of the map's definition the task was planned for (`hdmi_sim`'s
    /// `MapSpec::revision`): its content key changes with the map.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub map_revision: u32,
    /// Follow mode: evaluate the models while they train, every `every` training steps (the
    /// job's DAG must let the task follow its model inputs: start while they run); unset,
    /// evaluate their final checkpoints once.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every: Option<u64>,
}

impl EvalSpec {
    /// The reference returns that normalize this evaluation's scores.
    pub fn ref_scores(&self) -> hdmi_shared::score::RefScores {
        hdmi_shared::score::RefScores { min: self.ref_min, max: self.ref_max }
    }
}

fn default_recorded() -> usize {
    4
}

/// One episode's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Index in the evaluation.
    pub episode: usize,
    /// Start observation.
    pub start: Vec<f32>,
    /// Goal position (none in the reward protocol).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<[f32; 2]>,
    /// Env steps the episode ran (the time limit, or fewer where a locomotion body fell).
    #[serde(default)]
    pub steps: usize,
    /// Sum of rewards.
    pub episode_return: f64,
    /// 100 × normalized return.
    pub score: f64,
    /// The first step with a reward (at the goal), if any.
    pub steps_to_goal: Option<usize>,
    /// Subgoals reached.
    pub subgoals_used: usize,
    /// The first subgoal (or state) plan, positions.
    pub first_plan: Vec<[f32; 2]>,
    /// Executed positions (only for the first `record_paths` episodes).
    pub path: Vec<[f32; 2]>,
}

fn err(e: impl std::fmt::Display) -> TaskError {
    TaskError::failed(e)
}

/// The inputs whose checkpoints make up the planner's models.
pub fn model_inputs(planner: &PlannerSpec) -> &'static [&'static str] {
    match planner {
        PlannerSpec::Hdmi(p) if p.levels == Levels::Oracle => match p.action {
            ActionRule::InverseDynamics => &[names::TRAIN_INVERSE],
            _ => &[],
        },
        PlannerSpec::Hdmi(_) => &names::HDMI_TRAINERS,
        PlannerSpec::Flat(_) => &[names::TRAIN],
        PlannerSpec::Diffuser(_) => &[names::TRAIN_DIFFUSER],
        PlannerSpec::Bc(_) => &[names::TRAIN_BC],
    }
}

/// Fetches a checkpoint of input `name` (its latest, or the `pin`ned one) into
/// `out/checkpoints/name`, replacing what an earlier fetch left there.
fn fetch(
    task: &Assignment,
    ctx: &TaskContext,
    name: &str,
    pin: Option<Pin<'_>>,
) -> Result<PathBuf, TaskError> {
    let art = task.input(name)?;
    let parent = task.out.join("checkpoints").join(name);
    if parent.exists() {
        std::fs::remove_dir_all(&parent).map_err(TaskError::io(&parent))?;
    }
    crate::task_io::fetch_checkpoint_of(ctx, art.task_id, &art.out, pin, &parent, name)
}

/// The planner over the models in `dirs` (one checkpoint folder per [`model_inputs`] entry).
fn load_policy(
    task: &Assignment,
    spec: &EvalSpec,
    dirs: &[PathBuf],
    seed: u64,
) -> Result<Box<dyn Policy>, TaskError> {
    Ok(match (&spec.planner, dirs) {
        (PlannerSpec::Hdmi(cfg), inverse) if cfg.levels == Levels::Oracle => {
            let maze = MazeCells::parse(&spec.maze).map_err(err)?;
            let inverse = match inverse {
                [dir] => Some(load::<InverseLearner>(dir, cfg.weights)?),
                _ => None,
            };
            Box::new(OraclePlanner::new(cfg.clone(), maze, inverse).map_err(err)?)
        }
        (PlannerSpec::Hdmi(cfg), [goal, traj, inv]) => {
            let goal = load::<LevelDiffuser>(goal, cfg.weights)?;
            let traj = load::<LevelDiffuser>(traj, cfg.weights)?;
            let inv = load::<InverseLearner>(inv, cfg.weights)?;
            let mut planner = HdmiPlanner::new(cfg.clone(), goal, traj, inv, seed).map_err(err)?;
            if cfg.levels == Levels::DataGoals {
                planner.follow_data_goals(&best_goal_sequence(task)?).map_err(err)?;
            }
            Box::new(planner)
        }
        (PlannerSpec::Flat(cfg) | PlannerSpec::Diffuser(cfg), [model]) => {
            let model = load::<Flat>(model, cfg.weights)?;
            Box::new(FlatPlanner::new(cfg.clone(), model, seed).map_err(err)?)
        }
        (PlannerSpec::Bc(cfg), [model]) => Box::new(BcPolicy::new(load::<Bc>(model, cfg.weights)?)),
        _ => {
            let n = dirs.len();
            return Err(TaskError::Failed(format!(
                "{n} checkpoints for the {} planner",
                spec.label
            )));
        }
    })
}

/// The goal sequence with the highest return label in the task's hierarchical dataset (its
/// `assemble` input), its real length (`levels = "data_goals"`).
fn best_goal_sequence(task: &Assignment) -> Result<Vec<f32>, TaskError> {
    let dir = &task.input(names::ASSEMBLE)?.out;
    let (arrays, _) = store::read(dir, None).map_err(err)?;
    let best = arrays.best_goal_sequence().ok_or_else(|| {
        err(format!("{}: the hierarchical dataset has no goal sequence", dir.display()))
    })?;
    Ok(best.to_vec())
}

/// The inputs besides the models that a planner reads: the hierarchical dataset, for the row
/// that takes its subgoals from the data.
pub fn data_inputs(planner: &PlannerSpec) -> &'static [&'static str] {
    match planner {
        PlannerSpec::Hdmi(p) if p.levels == Levels::DataGoals => &[names::ASSEMBLE],
        _ => &[],
    }
}

/// A checkpoint's networks with the `weights` asked for.
fn load<L: Learner>(dir: &Path, weights: Weights) -> Result<Loaded<L>, TaskError> {
    match weights {
        Weights::Trained => load_ema::<L>(dir, None),
        Weights::Initial => load_initial::<L>(dir, None),
    }
    .map_err(err)
}

/// A live sim actor for `task` (its id picks one of several), waiting up to 30 s for one.
pub(crate) fn sim_actor(task: &Assignment, ctx: &TaskContext) -> Result<LiveAgent, TaskError> {
    let (bus, rt) = ctx.bus();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let agents: Vec<LiveAgent> = rt
            .block_on(ctx.identity().request(bus, &topic(AGENTS), &(), Duration::from_secs(5)))
            .map_err(|e| {
                TaskError::Failed(format!("asking the coordinator for sim actors: {e}"))
            })?;
        let mut sims: Vec<LiveAgent> =
            agents.into_iter().filter(|a| a.info.role == Role::SimActor).collect();
        sims.sort_by(|a, b| a.info.id.cmp(&b.info.id));
        if !sims.is_empty() {
            let i = (task.task_id as usize) % sims.len();
            return Ok(sims.swap_remove(i));
        }
        if Instant::now() >= deadline {
            return Err(TaskError::Failed("no sim actor is alive to run the episodes".into()));
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// A session on a sim actor: its name, envs and seed.
pub(crate) struct OpenAt {
    pub session: u64,
    pub batch: usize,
    pub seed: u64,
}

/// Opens a session of `at.batch` envs of `env` on `sim`'s step service (iceoryx2 when it runs on
/// this host, zenoh otherwise), with this agent's ticket for its sessions there.
pub(crate) fn open_session(
    ctx: &TaskContext,
    sim: &LiveAgent,
    env: &str,
    at: OpenAt,
    random_targets: bool,
) -> Result<(SimClient, Opened), TaskError> {
    let (bus, rt) = ctx.bus();
    let request = OpenRequest {
        session: at.session,
        client: ctx.agent().to_owned(),
        env: env.to_owned(),
        batch: at.batch,
        seed: at.seed,
        threads: 1,
        random_targets,
    };
    let route = Route::for_peer(&sim.info.host);
    SimClient::open(route, &sim.info.id, Some((bus.clone(), rt.clone())), &request, &sim.ticket)
        .map_err(|e| {
            TaskError::Failed(format!("opening a session on sim actor {}: {e}", sim.info.id))
        })
}

/// One batch of whole episodes and how it ran.
struct Episodes {
    records: Vec<EpisodeRecord>,
    steps: usize,
    seconds: f64,
    reached_goal: usize,
    aims: AimCounts,
    tracking: Tracking,
    sim_actor: String,
    route: Route,
}

/// Runs `spec.episodes` whole episodes of `policy` on a sim actor, all advanced per call.
fn run_episodes(
    task: &Assignment,
    ctx: &TaskContext,
    spec: &EvalSpec,
    policy: &mut dyn Policy,
    seed: u64,
    stage: &str,
) -> Result<Episodes, TaskError> {
    let live = sim_actor(task, ctx)?;
    let at = OpenAt {
        session: hdmi_shared::sim::task_session(task.task_id, task.attempt, 0),
        batch: spec.episodes,
        seed,
    };
    let random_targets = spec.protocol == Protocol::Multi2d;
    let (mut client, opened) = open_session(ctx, &live, &spec.env, at, random_targets)?;
    let sim = &live.info;
    let route = Route::for_peer(&sim.host);
    let b = spec.episodes;
    let obs_dim = client.dims().obs;
    policy.reset(&opened.observations, &opened.targets).map_err(err)?;
    let mut obs = opened.observations.clone();
    let mut returns = vec![0f64; b];
    let mut first_reward: Vec<Option<usize>> = vec![None; b];
    // Each env's episode length, once it has ended: the sim actor resets an env whose episode
    // ends, and the steps after that belong to no episode of this evaluation.
    let mut ended: Vec<Option<usize>> = vec![None; b];
    let mut paths: Vec<Vec<[f32; 2]>> = vec![Vec::new(); b.min(spec.record_paths)];
    let mut tracking = Tracking::default();
    let started = Instant::now();
    let mut t = 0usize;
    loop {
        for (i, p) in paths.iter_mut().enumerate().filter(|(i, _)| ended[*i].is_none()) {
            p.push([obs[i * obs_dim], obs[i * obs_dim + 1]]);
        }
        let actions = policy.act(&obs).map_err(err)?;
        let step =
            client.step(&actions).map_err(|e| err(format!("stepping on {}: {e}", sim.id)))?;
        t += 1;
        for i in 0..b {
            if ended[i].is_some() {
                continue;
            }
            if let Some(aimed) = policy.aimed(i).filter(|_| !step.dones[i]) {
                tracking.add(&step.observations[i * obs_dim..(i + 1) * obs_dim], aimed);
            }
            returns[i] += f64::from(step.rewards[i]);
            if spec.protocol.has_goal() && step.rewards[i] > 0.0 && first_reward[i].is_none() {
                first_reward[i] = Some(t);
            }
            if step.dones[i] {
                ended[i] = Some(t);
            }
        }
        let running = ended.iter().filter(|e| e.is_none()).count();
        match spec.time_limit {
            Some(limit) => {
                let what =
                    format!("{stage}{} steps, {running} of {b} episodes running", spec.label);
                ctx.progress(t as f64, limit as f64, &what);
            }
            None => {
                ctx.progress(t as f64, t as f64 + 1.0, &format!("{stage}{} step {t}", spec.label));
            }
        }
        if running == 0 {
            break;
        }
        // Maze2D episodes all end at the map's time limit; only a locomotion body ends early.
        if running < b && spec.protocol.has_goal() {
            return Err(err(format!("envs of one session ended at different steps (step {t})")));
        }
        if ctx.cancelled() {
            return Err(TaskError::Cancelled);
        }
        obs = step.observations;
    }
    let seconds = started.elapsed().as_secs_f64();
    let refs = spec.ref_scores();
    let score = |r: f64| refs.normalize(r);
    let mut aims = AimCounts::default();
    let records: Vec<EpisodeRecord> = (0..b)
        .map(|i| {
            let trace = policy.trace(i);
            aims.decisions += trace.aims.decisions;
            aims.at_end += trace.aims.at_end;
            EpisodeRecord {
                episode: spec.first_episode + i,
                start: opened.observations[i * obs_dim..(i + 1) * obs_dim].to_vec(),
                goal: opened.targets.get(2 * i..2 * i + 2).map(|g| [g[0], g[1]]),
                steps: ended[i].unwrap_or(t),
                episode_return: returns[i],
                score: score(returns[i]),
                steps_to_goal: first_reward[i],
                subgoals_used: trace.reached.len(),
                first_plan: trace.first_plan,
                path: paths.get(i).cloned().unwrap_or_default(),
            }
        })
        .collect();
    let reached_goal = first_reward.iter().filter(|r| r.is_some()).count();
    Ok(Episodes {
        records,
        steps: t,
        seconds,
        reached_goal,
        aims,
        tracking,
        sim_actor: sim.id.clone(),
        route,
    })
}

/// Writes `episodes.jsonl` and returns the task's summary of `run`.
fn summarize(task: &Assignment, spec: &EvalSpec, run: &Episodes) -> Result<EvalSummary, TaskError> {
    let file = task.out.join("episodes.jsonl");
    write_records(&file, &run.records)?;
    let scores: Vec<f64> = run.records.iter().map(|r| r.score).collect();
    let (mean, stderr) = mean_stderr(&scores);
    let (t, seconds) = (run.steps, run.seconds.max(1e-9));
    Ok(EvalSummary {
        label: spec.label.clone(),
        env: spec.env.clone(),
        protocol: spec.protocol,
        split: spec.split,
        planning_seed: spec.planning_seed,
        episodes: spec.episodes,
        steps: t,
        mean_score: mean,
        stderr,
        scores,
        reached_goal: run.reached_goal,
        aims: run.aims,
        tracking: run.tracking,
        sim_actor: run.sim_actor.clone(),
        route: if run.route == Route::SharedMemory { "iceoryx2" } else { "zenoh" }.to_owned(),
        env_steps_per_second: (t * spec.episodes) as f64 / seconds,
        decisions_per_second_per_env: t as f64 / seconds,
        episodes_file: file,
        curve: Vec::new(),
        metrics: None,
    })
}

/// Runs an `evaluate` task.
pub fn run(task: &Assignment, ctx: &TaskContext) -> Result<EvalSummary, TaskError> {
    let spec = task.spec_of::<Evaluate>()?;
    if spec.episodes == 0 {
        return Err(err("evaluate.episodes must be at least 1"));
    }
    std::fs::create_dir_all(&task.out).map_err(TaskError::io(&task.out))?;
    let seed = spec.split.episode_seed(spec.seed, spec.first_episode);
    if let Some(every) = spec.every {
        return follow(task, ctx, &spec, every, seed);
    }
    let dirs = model_inputs(&spec.planner)
        .iter()
        .map(|name| fetch(task, ctx, name, None))
        .collect::<Result<Vec<_>, _>>()?;
    let mut policy = load_policy(task, &spec, &dirs, seed)?;
    let run = run_episodes(task, ctx, &spec, policy.as_mut(), seed, "")?;
    summarize(task, &spec, &run)
}

/// A checkpoint pinned: its folder (relative to its task's) and manifest sha256.
#[derive(Clone, PartialEq)]
struct Pinned {
    path: PathBuf,
    sha256: String,
}

/// Where one model input stands, as a follower sees it.
struct InputState {
    /// Its latest checkpoint's step, when it has one.
    step: Option<u64>,
    /// That checkpoint pinned; `None` for an input that was done before this task started: its
    /// latest checkpoint is final.
    pin: Option<Pinned>,
    /// Done: that checkpoint is its last.
    finished: bool,
}

/// Asks the coordinator where input `name`'s latest checkpoint is. An input that was done when
/// this task started (perhaps served from the cache, with no checkpoint in this job) is known
/// from its summary.
fn input_state(task: &Assignment, ctx: &TaskContext, name: &str) -> Result<InputState, TaskError> {
    use hdmi_shared::exchange::locate_checkpoint;
    let art = task.input(name)?;
    if !art.summary.is_null() {
        let step = task.input_summary::<TrainSummary>(name)?.step;
        return Ok(InputState { step: Some(step), pin: None, finished: true });
    }
    let (bus, rt) = ctx.bus();
    Ok(match rt.block_on(locate_checkpoint(bus, &ctx.identity(), art.task_id, Duration::ZERO)) {
        Ok(loc) => {
            let rel = loc.dir.strip_prefix(&art.out).unwrap_or(&loc.dir).to_owned();
            let pin = Some(Pinned { path: rel, sha256: loc.manifest_sha256 });
            InputState { step: Some(loc.step), pin, finished: loc.finished }
        }
        // None yet (or the coordinator is briefly away): ask again on the next round.
        Err(_) => InputState { step: None, pin: None, finished: false },
    })
}

/// The follow mode (`every`): evaluates the models while they train, whenever every unfinished
/// input has a checkpoint `every` steps past the last evaluation's, and once more at their last
/// checkpoints when all are done. Each evaluation is reported as metrics `score` and
/// `score_stderr` at the slowest unfinished input's step (at the end: the last step of the
/// longest input followed while it trained), so that sweep schedulers act on scores during
/// training. Every evaluation uses the same seed, hence the same starts and goals.
fn follow(
    task: &Assignment,
    ctx: &TaskContext,
    spec: &EvalSpec,
    every: u64,
    seed: u64,
) -> Result<EvalSummary, TaskError> {
    if every == 0 {
        return Err(err("evaluate.every must be at least 1"));
    }
    let names = model_inputs(&spec.planner);
    // Inputs done before this task started are fetched once.
    let mut done_dirs: BTreeMap<&str, PathBuf> = BTreeMap::new();
    let mut due = every;
    let mut curve: Vec<CurvePoint> = Vec::new();
    let mut last: Option<(Episodes, Vec<Option<Pinned>>)> = None;
    loop {
        if ctx.cancelled() {
            return Err(TaskError::Cancelled);
        }
        let states =
            names.iter().map(|n| input_state(task, ctx, n)).collect::<Result<Vec<_>, _>>()?;
        let all_finished = states.iter().all(|s| s.finished);
        let pins: Vec<Option<Pinned>> = states.iter().map(|s| s.pin.clone()).collect();
        let steps: Option<Vec<u64>> = states.iter().map(|s| s.step).collect();
        let clock = steps.as_ref().map(|steps| {
            let with = || steps.iter().copied().zip(&states);
            // The slowest input still training; at the end, the longest one followed (an input
            // done before this task started, such as one from the cache, sets no step).
            let slowest = with().filter(|(_, s)| !s.finished).map(|(step, _)| step).min();
            let followed = with().filter(|(_, s)| s.pin.is_some()).map(|(step, _)| step).max();
            slowest.or(followed).unwrap_or_else(|| steps.iter().copied().max().unwrap_or(0))
        });
        let already = last.as_ref().is_some_and(|(_, evaluated)| *evaluated == pins);
        let now = match clock {
            Some(_) if all_finished => !already,
            Some(c) => c >= due,
            None => false,
        };
        if let (true, Some(clock), Some(steps)) = (now, clock, &steps) {
            let mut dirs = Vec::new();
            for (name, state) in names.iter().zip(&states) {
                let dir = match &state.pin {
                    Some(p) => {
                        let step = state.step.unwrap_or(0);
                        let pin = Pin { path: &p.path, step, sha256: &p.sha256 };
                        fetch(task, ctx, name, Some(pin))?
                    }
                    None => match done_dirs.get(name) {
                        Some(dir) => dir.clone(),
                        None => {
                            let dir = fetch(task, ctx, name, None)?;
                            done_dirs.insert(name, dir.clone());
                            dir
                        }
                    },
                };
                dirs.push(dir);
            }
            let mut policy = load_policy(task, spec, &dirs, seed)?;
            let stage = format!("step {clock}: ");
            let run = run_episodes(task, ctx, spec, policy.as_mut(), seed, &stage)?;
            let scores: Vec<f64> = run.records.iter().map(|r| r.score).collect();
            let (mean, stderr) = mean_stderr(&scores);
            ctx.metric(clock, "score", mean);
            ctx.metric(clock, "score_stderr", stderr);
            ctx.log(format!("step {clock}: score {mean:.1} ± {stderr:.1}"));
            let checkpoints = names.iter().zip(steps).map(|(n, s)| ((*n).to_owned(), *s)).collect();
            curve.push(CurvePoint { step: clock, score: mean, stderr, checkpoints });
            last = Some((run, pins));
            due = (clock / every + 1) * every;
            if !all_finished {
                continue;
            }
        }
        if all_finished {
            // The last checkpoints are evaluated (now or on an earlier round, when they were
            // already the inputs' latest).
            let (run, _) =
                last.ok_or_else(|| err("the inputs finished with no checkpoint to evaluate"))?;
            let summary = summarize(task, spec, &run)?;
            let metrics = Some(ScoreMetric { score: summary.mean_score });
            return Ok(EvalSummary { curve, metrics, ..summary });
        }
        let waiting = match clock {
            Some(c) => format!("at step {c}, next evaluation at {due}"),
            None => "waiting for the first checkpoints".to_owned(),
        };
        ctx.progress(clock.unwrap_or(0) as f64, due as f64, &waiting);
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn write_records(path: &Path, records: &[EpisodeRecord]) -> Result<(), TaskError> {
    let mut text = Vec::new();
    for r in records {
        serde_json::to_writer(&mut text, r).map_err(err)?;
        text.write_all(b"\n").map_err(err)?;
    }
    hdmi_shared::fs::write_atomic(path, &text).map_err(err)
}

/// Mean and standard error (std / √n, sample std) of `xs`.
pub fn mean_stderr(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}
