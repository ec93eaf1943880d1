//! The `d4rl` task: one of D4RL's locomotion datasets made by D4RL's recipe
//! (reference/locomotion.md §3) from the job's `sac` run, in D4RL's v2 HDF5 layout.
//!
//! | recipe | rows | from |
//! |---|---|---|
//! | random | `transitions` | the randomly initialised policy (the `sac` run's evaluation at 0) |
//! | medium | `transitions` | the first evaluated policy whose normalized return reaches `medium_fraction` of the final policy's |
//! | medium-replay | the transitions before the medium policy | the `sac` run's replay buffer |
//! | expert | `transitions` | the final policy |
//! | medium-expert | medium's, then expert's | the `d4rl-medium` and `d4rl-expert` tasks' files |
//!
//! Policies act as D4RL's collected: actions sampled from the tanh-Gaussian, not its mean, with
//! their log-densities in `infos/action_log_probs`. `envs` envs step at once on a sim actor; each
//! env's episode goes into the file whole when it ends (`terminals` at a terminal state,
//! `timeouts` at the 1000-step limit), in the order they end, and the episode that crosses
//! `transitions` is cut there with `timeouts` on its last row. `infos/qpos` and `infos/qvel` are
//! each row's simulator state (the sim actor's state op). The replay buffer keeps what rlkit's
//! keeps (s, a, r, s', terminal), so medium-replay has no `infos/*`; its episodes are cut where
//! one row's s' is not the next row's s.
//!
//! `metadata/*` records the dataset's name, its recipe, the policy's SAC step, the sha256 of the
//! policy's weights, its evaluated return and the seeds.

use std::path::{Path, PathBuf};
use std::time::Instant;

use hdmi_shared::D4rlDataset;
use hdmi_shared::agent::TaskContext;
use hdmi_shared::body::{Body, D4rlName, Recipe};
use hdmi_shared::d4rl::ReturnSpread;
use hdmi_shared::d4rl::Rows;
use hdmi_shared::runtime::Assignment;
use hdmi_shared::sim::{SimClient, task_session};
use hdmi_shared::task::{DatasetSummary, TaskError, names};
use serde::{Deserialize, Serialize};

use crate::error::invalid;
use crate::evaluate::{OpenAt, open_session};
use crate::sac::task::{EVALUATIONS_FILE, Evaluation, SacSummary, policy_dir};
use crate::sac::{ReplayBuffer, Sac};

/// The `d4rl` task's spec (a job's `[d4rl]` section, one task per recipe).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct D4rlSpec {
    /// The body (the `sac` run's).
    pub env: Body,
    /// Which dataset.
    pub recipe: Recipe,
    /// Rows collected from a policy (random, medium, expert; D4RL: 1M).
    pub transitions: u64,
    /// Envs collecting at once on the sim actor.
    pub envs: usize,
    /// Seed of the envs and the policy's action noise.
    pub seed: u64,
    /// The medium policy is the first one evaluated (after the start) whose normalized return
    /// reaches this fraction of the final policy's (D4RL: about a third).
    pub medium_fraction: f64,
}

impl D4rlSpec {
    /// Checks every setting, naming the first one out of range.
    pub fn validate(&self) -> crate::Result<()> {
        if self.transitions == 0 {
            return Err(invalid("d4rl.transitions", "must be at least 1"));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("d4rl.envs", format!("{} is not in 1..=256", self.envs)));
        }
        if !(self.medium_fraction > 0.0 && self.medium_fraction < 1.0) {
            let why = format!("{} is not in (0, 1)", self.medium_fraction);
            return Err(invalid("d4rl.medium_fraction", why));
        }
        Ok(())
    }

    /// The dataset's D4RL name (`hopper-medium-v2`).
    pub fn name(&self) -> D4rlName {
        D4rlName { body: self.env, recipe: self.recipe }
    }
}

/// The `d4rl` task's summary: a dataset task's (its file, sha256, rows, name), and what the
/// file holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct D4rlSummary {
    /// The file, as a `dataset` task reports it (`env` is the D4RL name).
    #[serde(flatten)]
    pub dataset: DatasetSummary,
    /// The episode returns (finished episodes), raw and normalized.
    pub returns: Option<ReturnSpread>,
    /// The SAC step (transitions) of the policy that collected it, where one did.
    pub policy_transitions: Option<u64>,
}

fn failed(what: &str) -> impl Fn(crate::Error) -> TaskError + '_ {
    move |e| TaskError::Failed(format!("{what}: {e}"))
}

/// Runs the task: writes `NAME.hdf5` in its folder.
pub fn run(
    task: &Assignment,
    ctx: &TaskContext,
    spec: &D4rlSpec,
) -> Result<D4rlSummary, TaskError> {
    spec.validate()?;
    crate::set_threads(crate::ONLINE_THREADS);
    let started = Instant::now();
    crate::task_io::write_resolved_config(&task.out, spec)?;
    let name = spec.name();
    let (mut data, policy) = match spec.recipe {
        Recipe::MediumExpert => (medium_expert(task, name)?, None),
        recipe => {
            let run = SacRun::of(task, spec.env)?;
            let chosen = run.policy_for(recipe, spec.medium_fraction)?;
            let mut data = if recipe == Recipe::MediumReplay {
                let mut data = replay_prefix(&run, chosen.transitions, ctx)?;
                data.metadata.insert("replay_rows".into(), data.len().to_string());
                data
            } else {
                collect(task, ctx, spec, &run.policy_dir(chosen.transitions))?
            };
            data.metadata.extend(run.metadata(chosen)?);
            (data, Some(chosen.transitions))
        }
    };
    data.metadata.insert("env".into(), name.to_string());
    data.metadata.insert("recipe".into(), spec.recipe.to_string());
    data.metadata.insert("seed".into(), spec.seed.to_string());
    data.metadata.insert("hdmi_version".into(), env!("CARGO_PKG_VERSION").into());
    let path = task.out.join(format!("{name}.hdf5"));
    data.check_body(spec.env, &path)?;
    data.write_hdf5(&path)?;
    let sha256 = hdmi_shared::fs::file_sha256(&path).map_err(TaskError::io(&path))?;
    let returns = data.episode_returns(spec.env.ref_scores());
    if let Some(r) = &returns {
        ctx.log(format!(
            "{name}: {} rows, {} episodes, mean normalized return {:.1}",
            data.len(),
            r.episodes,
            r.normalized.mean
        ));
    }
    Ok(D4rlSummary {
        dataset: DatasetSummary {
            path,
            sha256,
            rows: data.len(),
            env: Some(name.to_string()),
            seconds: started.elapsed().as_secs_f64(),
        },
        returns,
        policy_transitions: policy,
    })
}

/// The job's `sac` run as its folder left it.
struct SacRun {
    out: PathBuf,
    summary: SacSummary,
    evaluations: Vec<Evaluation>,
}

impl SacRun {
    fn of(task: &Assignment, body: Body) -> Result<Self, TaskError> {
        let summary: SacSummary = task.input_summary(names::SAC)?;
        if summary.env != body {
            return Err(TaskError::Failed(format!(
                "the sac run learned {}, not {body}: a dataset's body is its run's",
                summary.env
            )));
        }
        let out = task.input(names::SAC)?.out.clone();
        let path = out.join(EVALUATIONS_FILE);
        let evaluations: Vec<Evaluation> = std::fs::read(&path)
            .map_err(TaskError::io(&path))
            .and_then(|b| serde_json::from_slice(&b).map_err(TaskError::failed))?;
        Ok(Self { out, summary, evaluations })
    }

    /// The evaluated policy a recipe collects with: the first (random), the last (expert), or
    /// medium's (medium, medium-replay).
    fn policy_for(&self, recipe: Recipe, fraction: f64) -> Result<Evaluation, TaskError> {
        let (Some(first), Some(last)) = (self.evaluations.first(), self.evaluations.last()) else {
            return Err(TaskError::Failed("the sac run recorded no evaluation".into()));
        };
        let chosen = match recipe {
            Recipe::Random => Some(*first),
            Recipe::Expert => Some(*last),
            _ => {
                let target = fraction * last.normalized;
                self.evaluations.iter().skip(1).find(|e| e.normalized >= target).copied()
            }
        };
        chosen.ok_or_else(|| {
            TaskError::Failed(format!(
                "no evaluated policy reaches {fraction} of the final policy's normalized return \
                 ({:.1}): the run has not learned enough for a medium dataset",
                last.normalized
            ))
        })
    }

    fn policy_dir(&self, transitions: u64) -> PathBuf {
        policy_dir(&self.out, transitions)
    }

    /// What `metadata/*` says of the policy.
    fn metadata(&self, policy: Evaluation) -> Result<Vec<(String, String)>, TaskError> {
        let weights = self.policy_dir(policy.transitions).join(crate::sac::STATE_TENSORS);
        let sha = hdmi_shared::fs::file_sha256(&weights).map_err(TaskError::io(&weights))?;
        Ok(vec![
            ("policy_transitions".into(), policy.transitions.to_string()),
            ("policy_sha256".into(), sha),
            ("policy_eval_return".into(), format!("{:.3}", policy.mean_return)),
            ("policy_eval_normalized".into(), format!("{:.3}", policy.normalized)),
            ("sac_transitions".into(), self.summary.transitions.to_string()),
        ])
    }
}

/// One env's episode so far.
fn episode_rows(body: Body) -> D4rlDataset {
    let (nq, nv, _) = body.model_dims();
    D4rlDataset {
        observations: Rows::new(body.obs_dim()),
        actions: Rows::new(body.act_dim()),
        next_observations: Some(Rows::new(body.obs_dim())),
        timeouts: Some(Vec::new()),
        qpos: Some(Rows::new(nq)),
        qvel: Some(Rows::new(nv)),
        action_log_probs: Some(Vec::new()),
        ..Default::default()
    }
}

/// `spec.transitions` rows from the policy saved in `policy`, its actions sampled, on a sim
/// actor's envs.
fn collect(
    task: &Assignment,
    ctx: &TaskContext,
    spec: &D4rlSpec,
    policy: &Path,
) -> Result<D4rlDataset, TaskError> {
    let mut sac = Sac::load(policy, tch::Device::Cpu).map_err(failed("loading the policy"))?;
    sac.reseed_noise(spec.seed);
    let sim = crate::evaluate::sim_actor(task, ctx)?;
    let at = OpenAt {
        session: task_session(task.task_id, task.attempt, 0),
        batch: spec.envs,
        seed: spec.seed,
    };
    let (mut envs, opened) = open_session(ctx, &sim, spec.env.name(), at, false)?;
    let (body, n, target) = (spec.env, spec.envs, spec.transitions as usize);
    let (o, a) = (body.obs_dim(), body.act_dim());
    let (nq, _, _) = body.model_dims();
    let mut obs = opened.observations;
    let mut running: Vec<D4rlDataset> = (0..n).map(|_| episode_rows(body)).collect();
    let mut data = episode_rows(body);
    let mut reported = 0;
    while data.len() < target {
        if ctx.cancelled() {
            return Err(TaskError::Cancelled);
        }
        let states = envs_states(&envs)?;
        let (actions, log_probs) = sac.sample(&obs).map_err(failed("acting"))?;
        let step =
            crate::sac::online::Envs::step(&mut envs, &actions).map_err(failed("stepping"))?;
        for (i, ep) in running.iter_mut().enumerate() {
            let done = step.dones[i];
            let next = if done { &step.final_observations } else { &step.observations };
            let state = &states[i * (states.len() / n)..(i + 1) * (states.len() / n)];
            ep.observations.push(&obs[i * o..(i + 1) * o]);
            ep.actions.push(&actions[i * a..(i + 1) * a]);
            ep.rewards.push(step.rewards[i]);
            push_rows(&mut ep.next_observations, &next[i * o..(i + 1) * o]);
            ep.terminals.push(step.terminals[i]);
            push_flag(&mut ep.timeouts, done && !step.terminals[i]);
            push_rows(&mut ep.qpos, &state[..nq]);
            push_rows(&mut ep.qvel, &state[nq..]);
            if let Some(p) = &mut ep.action_log_probs {
                p.push(log_probs[i]);
            }
            if done && data.len() < target {
                data.append(ep).map_err(TaskError::failed)?;
                *ep = episode_rows(body);
            }
        }
        obs = step.observations;
        if data.len() / 10_000 != reported {
            reported = data.len() / 10_000;
            ctx.progress(data.len().min(target) as f64, target as f64, &spec.name().to_string());
        }
    }
    // The episode that crossed the count is cut there, as a timeout unless it ended terminal.
    if data.len() > target {
        data.truncate(target);
        if let Some(t) = &mut data.timeouts {
            t[target - 1] = !data.terminals[target - 1];
        }
    }
    Ok(data)
}

fn envs_states(envs: &SimClient) -> Result<Vec<f32>, TaskError> {
    envs.states().map_err(|e| TaskError::Failed(format!("reading the envs' states: {e}")))
}

fn push_rows(rows: &mut Option<Rows>, row: &[f32]) {
    if let Some(r) = rows {
        r.push(row);
    }
}

fn push_flag(flags: &mut Option<Vec<bool>>, flag: bool) {
    if let Some(f) = flags {
        f.push(flag);
    }
}

/// The `sac` run's first `transitions` transitions, from its final replay buffer: each env's
/// rows in order (the buffer interleaves the run's envs), cut into episodes where a row's s' is
/// not the next row's s.
fn replay_prefix(
    run: &SacRun,
    transitions: u64,
    ctx: &TaskContext,
) -> Result<D4rlDataset, TaskError> {
    let last = crate::sac::task::checkpoint_dir(&run.out, run.summary.transitions);
    let path = last.join(crate::sac::task::REPLAY_FILE);
    let buffer = ReplayBuffer::load(&path).map_err(failed("loading the replay buffer"))?;
    if buffer.pushed() != buffer.len() as u64 {
        return Err(TaskError::Failed(format!(
            "the replay buffer kept {} of the run's {} transitions: medium-replay needs them all \
             (sac.transitions at most sac.sac.buffer_size)",
            buffer.len(),
            buffer.pushed()
        )));
    }
    let envs = run.summary.envs.max(1);
    let k = transitions as usize;
    let order: Vec<usize> = buffer.in_order().take(k).collect();
    let body = run.summary.env;
    let mut data = D4rlDataset {
        observations: Rows::new(body.obs_dim()),
        actions: Rows::new(body.act_dim()),
        next_observations: Some(Rows::new(body.obs_dim())),
        timeouts: Some(Vec::new()),
        ..Default::default()
    };
    for env in 0..envs {
        let rows: Vec<usize> = order.iter().copied().skip(env).step_by(envs).collect();
        for (j, &i) in rows.iter().enumerate() {
            let (s, a, r, next, terminal) = buffer.row(i);
            let continues = rows.get(j + 1).is_some_and(|&i2| buffer.row(i2).0 == next);
            data.observations.push(s);
            data.actions.push(a);
            data.rewards.push(r);
            push_rows(&mut data.next_observations, next);
            data.terminals.push(terminal);
            push_flag(&mut data.timeouts, !terminal && !continues);
        }
    }
    ctx.log(format!("medium-replay: the run's first {k} transitions from {}", path.display()));
    Ok(data)
}

/// Medium's rows, then expert's, from their tasks' files.
fn medium_expert(task: &Assignment, name: D4rlName) -> Result<D4rlDataset, TaskError> {
    let part = |recipe: Recipe| -> Result<D4rlDataset, TaskError> {
        let summary: D4rlSummary = task.input_summary(&names::d4rl(recipe))?;
        let d = &summary.dataset;
        let actual = hdmi_shared::fs::file_sha256(&d.path).map_err(TaskError::io(&d.path))?;
        if actual != d.sha256 {
            return Err(TaskError::Failed(format!(
                "{} has sha256 {actual}, but its task recorded {}: it changed on disk",
                d.path.display(),
                d.sha256
            )));
        }
        Ok(D4rlDataset::read_hdf5(&d.path)?)
    };
    let (medium, expert) = (part(Recipe::Medium)?, part(Recipe::Expert)?);
    let mut data = medium.clone();
    data.append(&expert).map_err(TaskError::failed)?;
    data.metadata.clear();
    for (label, part) in [("medium", &medium), ("expert", &expert)] {
        for (key, value) in &part.metadata {
            if key.starts_with("policy_") || key == "env" {
                data.metadata.insert(format!("{label}_{key}"), value.clone());
            }
        }
    }
    let (m, e) =
        (D4rlName { recipe: Recipe::Medium, ..name }, D4rlName { recipe: Recipe::Expert, ..name });
    data.metadata.insert("parts".into(), format!("{m} + {e}"));
    Ok(data)
}
