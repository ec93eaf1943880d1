//! The `sac` task: online SAC with the learner on this worker and the envs on a sim actor (its
//! step service, over iceoryx2 on one host and zenoh across hosts), evaluation episodes on a
//! second session of the same sim actor, return curves as metrics, and checkpoints that a retry
//! resumes from.
//!
//! A checkpoint (`checkpoints/step-N/`, N transitions collected) holds the learner's whole state
//! (networks, optimizers, noise stream: [`super::Sac::save`]), the replay buffer, the finished
//! episodes and the evaluations so far, the collecting envs' snapshots from the sim actor with
//! their running episodes, and a manifest of every file's sha256. A resumed run reopens its
//! session, restores its envs from the snapshots and steps on exactly as the interrupted run
//! would have.
//!
//! The learner is evaluated when it starts (the randomly initialised policy), every `eval_every`
//! transitions and at the end; each evaluated policy is kept (`policies/step-N/`, N transitions),
//! and the list of evaluations is written at the end (`evaluations.json`): the D4RL datasets'
//! policies are chosen from them ([`crate::d4rl`]).
//!
//! The learner runs on [`crate::ONLINE_THREADS`] libtorch threads whatever the worker's count, so
//! that a run is the same bit for bit on any worker (the content key holds no thread count).

use hdmi_shared::serde_defaults::{one, ten};
use std::path::{Path, PathBuf};
use std::time::Instant;

use hdmi_shared::agent::TaskContext;
use hdmi_shared::body::Body;
use hdmi_shared::runtime::Assignment;
use hdmi_shared::sim::{EnvSnapshot, SimClient, task_session};
use hdmi_shared::task::TaskError;
use serde::{Deserialize, Serialize};

use super::online::{EpisodeStat, InFlight, Online, evaluate};
use super::{ReplayBuffer, Sac, SacConfig};
use crate::error::invalid;
use crate::evaluate::{OpenAt, open_session};

/// The checkpoints' folder inside the task's.
const CHECKPOINTS: &str = "checkpoints";
/// The replay buffer in a checkpoint.
pub(crate) const REPLAY_FILE: &str = "replay.safetensors";
/// The finished episodes in a checkpoint.
const EPISODES_FILE: &str = "episodes.json";
/// The collecting envs in a checkpoint ([`EnvsFile`]).
const ENVS_FILE: &str = "envs.json";
/// The evaluations in a checkpoint, and in the task's folder at the end.
pub const EVALUATIONS_FILE: &str = "evaluations.json";
/// The manifest of a checkpoint: its step and every file's sha256.
const MANIFEST_FILE: &str = "manifest.json";
/// The evaluated policies' folder inside the task's.
const POLICIES: &str = "policies";

/// One evaluation of the learner: the mean return of `eval_episodes` episodes under the policy's
/// mean action, after `transitions` transitions; the policy is kept at [`policy_dir`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Transitions collected when it was evaluated.
    pub transitions: u64,
    /// Mean return.
    pub mean_return: f64,
    /// The same on D4RL's normalized scale.
    pub normalized: f64,
}

/// Where a `sac` task's folder `out` keeps the policy evaluated after `transitions` transitions
/// (a [`Sac::save`]).
pub fn policy_dir(out: &Path, transitions: u64) -> PathBuf {
    out.join(POLICIES).join(format!("step-{transitions:09}"))
}

/// The `sac` task's spec (a job's `[sac]` section).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacSpec {
    /// The body to learn.
    pub env: Body,
    /// Transitions to collect (D4RL's expert runs: 1M for Hopper and Walker2d, more for
    /// HalfCheetah).
    pub transitions: u64,
    /// Envs stepped together on the sim actor (D4RL: 1); each collected transition is followed
    /// by one update either way.
    #[serde(default = "one")]
    pub envs: usize,
    /// Transitions collected before the first update (rlkit: 1000).
    #[serde(default = "thousand")]
    pub warmup: usize,
    /// Seed of the networks, the noise and the envs.
    #[serde(default)]
    pub seed: u64,
    /// Transitions between evaluations (0: only at the end).
    #[serde(default)]
    pub eval_every: u64,
    /// Episodes per evaluation, one per env, under the policy's mean action.
    #[serde(default = "ten")]
    pub eval_episodes: usize,
    /// Transitions between checkpoints.
    #[serde(default = "ten_thousand")]
    pub checkpoint_every: u64,
    /// The learner's settings (D4RL's by default).
    #[serde(default)]
    pub sac: SacConfig,
}

fn thousand() -> usize {
    1000
}
fn ten_thousand() -> u64 {
    10_000
}

impl SacSpec {
    /// Checks every setting, naming the first one out of range.
    pub fn validate(&self) -> crate::Result<()> {
        self.sac.validate()?;
        if self.transitions == 0 {
            return Err(invalid("sac.transitions", "must be at least 1"));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("sac.envs", format!("{} is not in 1..=256", self.envs)));
        }
        if self.eval_episodes == 0 || self.eval_episodes > 256 {
            return Err(invalid(
                "sac.eval_episodes",
                format!("{} is not in 1..=256", self.eval_episodes),
            ));
        }
        if self.checkpoint_every == 0 {
            return Err(invalid("sac.checkpoint_every", "must be at least 1"));
        }
        Ok(())
    }
}

/// The `sac` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SacSummary {
    /// The body.
    pub env: Body,
    /// Transitions collected.
    pub transitions: u64,
    /// Envs collecting at once (the replay buffer interleaves their transitions).
    pub envs: usize,
    /// Updates taken.
    pub updates: u64,
    /// Training episodes finished.
    pub episodes: usize,
    /// The final evaluation's mean return (mean action, `eval_episodes` episodes).
    pub eval_return: f64,
    /// The same on D4RL's normalized scale.
    pub eval_normalized: f64,
    /// The checkpoint the run resumed from (transitions), if any.
    pub resumed_from: Option<u64>,
    /// Every evaluation, the first at 0 transitions (also in the task's `evaluations.json`).
    pub evaluations: Vec<Evaluation>,
}

/// What a checkpoint's [`ENVS_FILE`] holds: each collecting env's snapshot on the sim actor, and
/// the learner's view of it.
#[derive(Serialize, Deserialize)]
struct EnvsFile {
    snapshots: Vec<EnvSnapshot>,
    in_flight: InFlight,
}

/// What a checkpoint's [`MANIFEST_FILE`] holds.
#[derive(Serialize, Deserialize)]
struct Manifest {
    transitions: u64,
    files: Vec<(String, String)>,
}

fn failed(what: &str) -> impl Fn(crate::Error) -> TaskError + '_ {
    move |e| TaskError::Failed(format!("{what}: {e}"))
}

/// Runs the task: resumes from its newest whole checkpoint, collects and learns until
/// `transitions`, evaluates every `eval_every`, checkpoints every `checkpoint_every`.
pub fn run(task: &Assignment, ctx: &TaskContext, spec: &SacSpec) -> Result<SacSummary, TaskError> {
    spec.validate()?;
    crate::set_threads(crate::ONLINE_THREADS);
    crate::task_io::write_resolved_config(&task.out, spec)?;
    let (obs_dim, act_dim) = (spec.env.obs_dim(), spec.env.act_dim());
    let sim = crate::evaluate::sim_actor(task, ctx)?;
    let open = |session: u64, batch: usize, seed: u64| {
        open_session(ctx, &sim, spec.env.name(), OpenAt { session, batch, seed }, false)
    };

    let (mut online, mut envs, resumed_from, mut evaluations) = match newest_checkpoint(&task.out) {
        Some((step, dir)) => {
            let sac =
                Sac::load(&dir, tch::Device::Cpu).map_err(failed("loading the checkpoint"))?;
            let buffer = ReplayBuffer::load(&dir.join(REPLAY_FILE))
                .map_err(failed("loading the replay buffer"))?;
            let episodes: Vec<EpisodeStat> = read_json(&dir, EPISODES_FILE)?;
            let evaluations: Vec<Evaluation> = read_json(&dir, EVALUATIONS_FILE)?;
            ctx.log(format!("resuming from {} ({step} transitions)", dir.display()));
            // The envs come back where they were, in a session of this attempt's.
            let session = task_session(task.task_id, task.attempt, 0);
            let (mut client, opened) = open(session, spec.envs, spec.seed)?;
            let in_flight = if dir.join(ENVS_FILE).exists() {
                let envs: EnvsFile = read_json(&dir, ENVS_FILE)?;
                let restored = client.restore(&envs.snapshots).map_err(|e| {
                    TaskError::Failed(format!(
                        "restoring the envs on sim actor {}: {e}",
                        sim.info.id
                    ))
                })?;
                if restored != envs.in_flight.obs {
                    return Err(TaskError::Failed(format!(
                        "{}: the restored envs observe other states than the checkpoint recorded",
                        dir.display()
                    )));
                }
                envs.in_flight
            } else {
                // A checkpoint written before the envs' snapshots were kept in it: the learner
                // and its data continue exactly, the envs start fresh episodes.
                ctx.log(format!(
                    "{} holds no {ENVS_FILE}: the envs start fresh episodes",
                    dir.display()
                ));
                let n = spec.envs;
                InFlight { obs: opened.observations, running: vec![(0.0, 0); n] }
            };
            let online = Online::resume(sac, buffer, episodes, in_flight, obs_dim, act_dim);
            (online, client, Some(step), evaluations)
        }
        None => {
            let sac = Sac::new(
                spec.sac.clone(),
                obs_dim as i64,
                act_dim as i64,
                tch::Device::Cpu,
                spec.seed,
            )
            .map_err(failed("building the learner"))?;
            let (client, opened) =
                open(task_session(task.task_id, task.attempt, 0), spec.envs, spec.seed)?;
            (Online::new(sac, opened.observations, obs_dim, act_dim), client, None, Vec::new())
        }
    };
    let online = &mut online;
    let scores = spec.env.ref_scores();
    let evaluation = |online: &mut Online,
                      evaluations: &mut Vec<Evaluation>,
                      at: u64|
     -> Result<f64, TaskError> {
        let eval_session = task_session(task.task_id, task.attempt, 1);
        let (mut client, opened) = open(eval_session, spec.eval_episodes, spec.seed ^ 0x5eed_e7a1)?;
        let returns = evaluate(&mut online.sac, &mut client, opened.observations)
            .map_err(failed("evaluating"))?;
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        ctx.metric(at, "eval_return", mean);
        ctx.metric(at, "eval_normalized", scores.normalize(mean));
        save_policy(&task.out, online, at).map_err(TaskError::failed)?;
        evaluations.retain(|e| e.transitions < at);
        evaluations.push(Evaluation {
            transitions: at,
            mean_return: mean,
            normalized: scores.normalize(mean),
        });
        Ok(mean)
    };
    if resumed_from.is_none() {
        evaluation(online, &mut evaluations, 0)?;
    }

    let started = Instant::now();
    let mut reported_episodes = online.episodes.len();
    while online.transitions() < spec.transitions {
        if ctx.cancelled() {
            save_checkpoint(&task.out, ctx, online, &envs, &evaluations)
                .map_err(TaskError::failed)?;
            return Err(TaskError::Cancelled);
        }
        let before = online.transitions();
        let losses = online.step(&mut envs, spec.warmup).map_err(failed("collecting"))?;
        let now = online.transitions();
        for e in &online.episodes[reported_episodes..] {
            ctx.metric(now, "train_return", e.ret);
        }
        reported_episodes = online.episodes.len();
        let crossed = |every: u64| every > 0 && before / every != now / every;
        if let Some(l) = losses.filter(|_| crossed(1000)) {
            ctx.metric(now, "critic_loss", l.critic);
            ctx.metric(now, "actor_loss", l.actor);
            ctx.metric(now, "alpha", l.alpha);
            let rate = now as f64 / started.elapsed().as_secs_f64().max(1e-9);
            ctx.progress(
                now as f64,
                spec.transitions as f64,
                &format!("sac {} ({rate:.0} transitions/s)", spec.env),
            );
        }
        if crossed(spec.eval_every) && now < spec.transitions {
            evaluation(online, &mut evaluations, now)?;
        }
        if crossed(spec.checkpoint_every) {
            save_checkpoint(&task.out, ctx, online, &envs, &evaluations)
                .map_err(TaskError::failed)?;
        }
    }
    let at = online.transitions();
    let final_return = evaluation(online, &mut evaluations, at)?;
    save_checkpoint(&task.out, ctx, online, &envs, &evaluations).map_err(TaskError::failed)?;
    let path = task.out.join(EVALUATIONS_FILE);
    let json = serde_json::to_vec_pretty(&evaluations).map_err(TaskError::failed)?;
    hdmi_shared::fs::write_atomic(&path, &json).map_err(TaskError::io(&path))?;
    Ok(SacSummary {
        env: spec.env,
        transitions: online.transitions(),
        envs: spec.envs,
        updates: online.sac.updates(),
        episodes: online.episodes.len(),
        eval_return: final_return,
        eval_normalized: scores.normalize(final_return),
        resumed_from,
        evaluations,
    })
}

/// A JSON file of a checkpoint.
fn read_json<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<T, TaskError> {
    std::fs::read(dir.join(name))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .ok_or_else(|| TaskError::Failed(format!("{}: unreadable {name}", dir.display())))
}

/// Keeps the learner as evaluated after `transitions` transitions (staged, then renamed into
/// place; a re-run of the same step after a resume replaces it).
fn save_policy(out: &Path, online: &Online, transitions: u64) -> std::io::Result<()> {
    write_dir(&policy_dir(out, transitions), |tmp| {
        online.sac.save(tmp).map_err(|e| std::io::Error::other(e.to_string()))
    })
}

/// Writes the folder `dir` whole or not at all: `write` fills a staged folder beside it, which
/// then replaces `dir`.
fn write_dir(dir: &Path, write: impl FnOnce(&Path) -> std::io::Result<()>) -> std::io::Result<()> {
    let staging = hdmi_shared::fs::Staging::new(dir.with_extension("tmp"));
    std::fs::create_dir_all(staging.path())?;
    write(staging.path())?;
    if dir.exists() {
        std::fs::remove_dir_all(dir)?;
    }
    staging.commit(dir)
}

/// The checkpoint of a `sac` task's folder `out` after `transitions` transitions.
pub(crate) fn checkpoint_dir(out: &Path, transitions: u64) -> PathBuf {
    out.join(CHECKPOINTS).join(format!("step-{transitions:09}"))
}

/// Writes a checkpoint of `online`, its `envs` and the `evaluations` so far (staged, then renamed
/// into place) and announces it.
fn save_checkpoint(
    out: &Path,
    ctx: &TaskContext,
    online: &Online,
    envs: &SimClient,
    evaluations: &[Evaluation],
) -> std::io::Result<()> {
    let snapshots = envs.snapshot().map_err(|e| std::io::Error::other(e.to_string()))?;
    let envs = EnvsFile { snapshots, in_flight: online.in_flight() };
    let transitions = online.transitions();
    let dir = checkpoint_dir(out, transitions);
    write_dir(&dir, |tmp| {
        let other = |e: crate::Error| std::io::Error::other(e.to_string());
        online.sac.save(tmp).map_err(other)?;
        online.buffer.save(&tmp.join(REPLAY_FILE)).map_err(other)?;
        std::fs::write(tmp.join(EPISODES_FILE), serde_json::to_vec(&online.episodes)?)?;
        std::fs::write(tmp.join(EVALUATIONS_FILE), serde_json::to_vec(evaluations)?)?;
        std::fs::write(tmp.join(ENVS_FILE), serde_json::to_vec(&envs)?)?;
        let mut files = Vec::new();
        let names = [
            super::STATE_TENSORS,
            super::STATE_MANIFEST,
            REPLAY_FILE,
            EPISODES_FILE,
            EVALUATIONS_FILE,
            ENVS_FILE,
        ];
        for name in names {
            files.push((name.to_owned(), hdmi_shared::fs::file_sha256(&tmp.join(name))?));
        }
        let manifest = serde_json::to_vec_pretty(&Manifest { transitions, files })?;
        std::fs::write(tmp.join(MANIFEST_FILE), manifest)
    })?;
    crate::task_io::announce_checkpoint(ctx, out, &dir, transitions);
    Ok(())
}

/// The newest checkpoint whose files all match its manifest; broken ones are set aside as
/// `corrupt-step-N` so that a retry does not trip on them again.
fn newest_checkpoint(out: &Path) -> Option<(u64, PathBuf)> {
    let mut steps: Vec<(u64, PathBuf)> = std::fs::read_dir(out.join(CHECKPOINTS))
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let step = name.strip_prefix("step-")?.parse().ok()?;
            Some((step, e.path()))
        })
        .collect();
    steps.sort();
    while let Some((step, dir)) = steps.pop() {
        if whole(&dir) {
            return Some((step, dir));
        }
        let _ = std::fs::rename(&dir, dir.with_file_name(format!("corrupt-step-{step}")));
    }
    None
}

/// Whether every file the checkpoint's manifest lists has the sha256 it records.
fn whole(dir: &Path) -> bool {
    let Some(m) = std::fs::read(dir.join(MANIFEST_FILE))
        .ok()
        .and_then(|b| serde_json::from_slice::<Manifest>(&b).ok())
    else {
        return false;
    };
    m.files
        .iter()
        .all(|(name, sha)| hdmi_shared::fs::file_sha256(&dir.join(name)).is_ok_and(|s| &s == sha))
}
