//! The `evaluate` task: a planner on the worker drives a batch of episodes on a sim actor.
//!
//! 1. Every model input's latest checkpoint is located through the coordinator and fetched from
//!    the agent that wrote it (iceoryx2 on the same host, zenoh otherwise), each file's sha256
//!    checked, into this task's folder; the planner loads the fetched copies.
//! 2. A sim actor is chosen among the live ones (by task id) and a session of `episodes` envs
//!    opened on it (iceoryx2 on the same host): single-task (the map's fixed goal) or Multi2D
//!    (a random target per episode), as Diffuser evaluates (reference/maze2d.md §6.4).
//! 3. Every env runs one whole episode (the map's time limit), the planner advancing all of them
//!    per call. Returns are normalized with the D4RL reference scores the spec carries.
//!
//! Output: `episodes.jsonl` (start, goal, return, score, steps to goal, subgoals used, the first
//! subgoal plan and, for the first few episodes, the executed positions) and the summary.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use hdmi_shared::agent::TaskContext;
use hdmi_shared::runtime::{AGENTS, AgentInfo, Assignment, Role, topic};
use hdmi_shared::sim::{OBS_DIM, OpenRequest, SimClient};
use hdmi_shared::transport::Route;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::planner::{FlatPlanner, FlatPlannerConfig, HdmiPlanner, HdmiPlannerConfig, Policy};
use crate::train::{Flat, InverseLearner, LevelDiffuser, load_ema};

/// Goal protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// The map's fixed goal.
    SingleTask,
    /// A random target per episode.
    Multi2d,
}

/// Which planner, with its knobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlannerSpec {
    /// HDMI: inputs `train-goal`, `train-trajectory`, `train-inverse`.
    Hdmi(HdmiPlannerConfig),
    /// The flat baseline: input `train`.
    Flat(FlatPlannerConfig),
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
    /// Episodes in this task.
    pub episodes: usize,
    /// Index of this task's first episode in the evaluation (for records).
    pub first_episode: usize,
    /// Seed of the envs and the planner.
    pub seed: u64,
    /// D4RL reference returns (random, expert) that normalize scores.
    pub ref_min: f64,
    /// See `ref_min`.
    pub ref_max: f64,
    /// Episodes whose executed positions are recorded (for figures).
    #[serde(default = "default_recorded")]
    pub record_paths: usize,
    /// The planner.
    pub planner: PlannerSpec,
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
    /// Goal position.
    pub goal: [f32; 2],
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

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Fetches the latest checkpoint of input `name` into `out/checkpoints/name`.
fn fetch(task: &Assignment, ctx: &TaskContext, name: &str) -> Result<std::path::PathBuf, String> {
    let art = task
        .inputs
        .get(name)
        .ok_or_else(|| format!("task `{}` needs the output of `{name}`", task.name))?;
    let parent = task.out.join("checkpoints").join(name);
    crate::role::fetch_checkpoint_of(ctx, art.task_id, &art.out, None, &parent, name)
}

fn sim_actor(task: &Assignment, ctx: &TaskContext) -> Result<AgentInfo, String> {
    let (bus, rt) = ctx.bus();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let agents: Vec<AgentInfo> = rt
            .block_on(bus.request(&topic(AGENTS), &(), Duration::from_secs(5)))
            .map_err(|e| format!("asking the coordinator for sim actors: {e}"))?;
        let mut sims: Vec<AgentInfo> =
            agents.into_iter().filter(|a| a.role == Role::SimActor).collect();
        sims.sort_by(|a, b| a.id.cmp(&b.id));
        if !sims.is_empty() {
            let i = (task.task_id as usize) % sims.len();
            return Ok(sims.swap_remove(i));
        }
        if Instant::now() >= deadline {
            return Err("no sim actor is alive to run the episodes".into());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// Runs an `evaluate` task.
pub fn run(task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
    let spec: EvalSpec = serde_json::from_value(task.spec.clone())
        .map_err(|e| format!("task `{}`: bad evaluate spec: {e}", task.name))?;
    if spec.episodes == 0 {
        return Err("evaluate.episodes must be at least 1".into());
    }
    std::fs::create_dir_all(&task.out).map_err(|e| format!("{}: {e}", task.out.display()))?;
    let seed = spec.seed.wrapping_add(spec.first_episode as u64);
    let mut policy: Box<dyn Policy> = match &spec.planner {
        PlannerSpec::Hdmi(cfg) => {
            let goal =
                load_ema::<LevelDiffuser>(&fetch(task, ctx, "train-goal")?, None).map_err(err)?;
            let traj = load_ema::<LevelDiffuser>(&fetch(task, ctx, "train-trajectory")?, None)
                .map_err(err)?;
            let inv = load_ema::<InverseLearner>(&fetch(task, ctx, "train-inverse")?, None)
                .map_err(err)?;
            Box::new(HdmiPlanner::new(cfg.clone(), goal, traj, inv, seed).map_err(err)?)
        }
        PlannerSpec::Flat(cfg) => {
            let model = load_ema::<Flat>(&fetch(task, ctx, "train")?, None).map_err(err)?;
            Box::new(FlatPlanner::new(cfg.clone(), model, seed).map_err(err)?)
        }
    };
    let sim = sim_actor(task, ctx)?;
    let route = Route::for_peer(&sim.host);
    let (bus, rt) = ctx.bus();
    let open = OpenRequest {
        session: task.task_id,
        env: spec.env.clone(),
        batch: spec.episodes,
        seed,
        threads: 1,
        random_targets: spec.protocol == Protocol::Multi2d,
    };
    let (mut client, opened) =
        SimClient::open(route, &sim.id, Some((bus.clone(), rt.clone())), &open)
            .map_err(|e| format!("opening a session on sim actor {}: {e}", sim.id))?;
    let b = spec.episodes;
    policy.reset(&opened.observations, &opened.targets).map_err(err)?;
    let mut obs = opened.observations.clone();
    let mut returns = vec![0f64; b];
    let mut first_reward: Vec<Option<usize>> = vec![None; b];
    let mut paths: Vec<Vec<[f32; 2]>> = vec![Vec::new(); b.min(spec.record_paths)];
    let started = Instant::now();
    let mut t = 0usize;
    loop {
        for (i, p) in paths.iter_mut().enumerate() {
            p.push([obs[i * OBS_DIM], obs[i * OBS_DIM + 1]]);
        }
        let actions = policy.act(&obs).map_err(err)?;
        let step = client.step(&actions).map_err(|e| format!("stepping on {}: {e}", sim.id))?;
        for i in 0..b {
            returns[i] += f64::from(step.rewards[i]);
            if step.rewards[i] > 0.0 && first_reward[i].is_none() {
                first_reward[i] = Some(t + 1);
            }
        }
        t += 1;
        ctx.progress(t as f64, t as f64 + 1.0, &format!("{} step {t}", spec.label));
        // Every env started together and the maps' time limits are fixed: they end together.
        if step.dones.iter().all(|&d| d) {
            break;
        }
        if step.dones.iter().any(|&d| d) {
            return Err(format!("envs of one session ended at different steps (step {t})"));
        }
        if ctx.cancelled() {
            return Err("cancelled".into());
        }
        obs = step.observations;
    }
    let seconds = started.elapsed().as_secs_f64();
    let score = |r: f64| 100.0 * (r - spec.ref_min) / (spec.ref_max - spec.ref_min);
    let records: Vec<EpisodeRecord> = (0..b)
        .map(|i| {
            let trace = policy.trace(i);
            EpisodeRecord {
                episode: spec.first_episode + i,
                start: opened.observations[i * OBS_DIM..(i + 1) * OBS_DIM].to_vec(),
                goal: [opened.targets[2 * i], opened.targets[2 * i + 1]],
                episode_return: returns[i],
                score: score(returns[i]),
                steps_to_goal: first_reward[i],
                subgoals_used: trace.reached.len(),
                first_plan: trace.first_plan,
                path: paths.get(i).cloned().unwrap_or_default(),
            }
        })
        .collect();
    write_records(&task.out.join("episodes.jsonl"), &records)?;
    let scores: Vec<f64> = records.iter().map(|r| r.score).collect();
    let (mean, stderr) = mean_stderr(&scores);
    Ok(json!({
        "label": spec.label,
        "env": spec.env,
        "protocol": spec.protocol,
        "episodes": b,
        "steps": t,
        "mean_score": mean,
        "stderr": stderr,
        "scores": scores,
        "reached_goal": first_reward.iter().filter(|r| r.is_some()).count(),
        "sim_actor": sim.id,
        "route": if route == Route::SharedMemory { "iceoryx2" } else { "zenoh" },
        "env_steps_per_second": (t * b) as f64 / seconds.max(1e-9),
        "decisions_per_second_per_env": t as f64 / seconds.max(1e-9),
        "episodes_file": task.out.join("episodes.jsonl"),
    }))
}

fn write_records(path: &Path, records: &[EpisodeRecord]) -> Result<(), String> {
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
