//! HDMI's three learners, each its own training shard on the hierarchical dataset of issue 4
//! (`hierarchy.safetensors`; paper §3.2–3.3, Alg. 2 and 4):
//!
//! - the **goal diffuser**: a DiT over subgoal sequences τ_g (N, S). Goal reaching (Alg. 4) trains
//!   it unconditionally, with the first and last positions inpainted; reward maximizing (Alg. 2)
//!   conditions it on the return label y, dropped with probability p_u for classifier-free
//!   guidance (`condition.returns`, `condition.drop_prob`);
//! - the **trajectory diffuser**: a DiT over the segments τ_s (M, S + 1) that lead from one subgoal
//!   to the next, first and last state inpainted (Alg. 2 with p_u = 1: no condition). Each state
//!   carries one more value, the segment's **stride**: ln of the env steps between its consecutive
//!   states (see below);
//! - the **inverse dynamics** F(s_t, s_{t+1}) → a_t.
//!
//! Two choices the paper leaves open:
//!
//! - The goal diffuser's training examples. The extraction gives one shared subgoal sequence per
//!   cluster (11 on umaze), too few to learn a distribution from; each begins at its cluster's
//!   initial state and ends at its terminal one, while a planner starts wherever the agent is and
//!   is sent to any goal. So every trajectory of a cluster contributes its own sequence: its first
//!   state, the subgoals its segments end at, and its own last state (paper §3.1: "each subgoal
//!   sequence corresponds to a set of diverse trajectories"). A sub-path of a shortest path is a
//!   shortest path, so every window of such a sequence that keeps the trajectory's first or last
//!   state is an example too, as is every window of the shared sequences (where the inner windows
//!   of a cluster's trajectories would all repeat). A window of j states is padded to N with its
//!   last one, as the shared sequences are. With `data.goal_window = n` the examples are instead
//!   the runs of n consecutive entries from every entry of each sequence, padded only where a
//!   sequence ends ([`GoalExamples::Sliding`]): a held goal means something in a maze, while a
//!   body cannot hold a state it passes in motion.
//! - How a plan's states relate to env steps. The paper writes a segment as M consecutive states
//!   ending at its subgoal (g_i ≡ s_{i·M}, §3.1), so that Alg. 5 can read the next env state
//!   ŝ_{t+1} off the plan and F(s_t, ŝ_{t+1}) can be the one-step inverse dynamics. The extracted
//!   subgoals are not M env steps apart: a segment resamples a stretch of 1 to 150 env steps to M
//!   states, and F applied to two consecutive plan states (0.05 to 8 env steps apart) asked for
//!   the wrong action (maze2d-umaze single-task 2.4, against 73.2 for a rule that ignores the
//!   spacing). So the trajectory diffuser also generates the stride: the ends are inpainted in
//!   their state values only, the stride is left to the model (a long way to the subgoal plans a
//!   long stride), and the planner reads the plan back in env time (state k at plan index
//!   k / stride, interpolated), whose second state is ŝ_{t+1}, one env step ahead, which is what
//!   F learned from the dataset's one-step transitions (`data.inverse_pairs = "transitions"`, as
//!   Decision Diffuser trains it). `"segments"` trains F on the segments' consecutive states
//!   instead, the pairs Alg. 5 feeds it when plans are read as they are sampled; on
//!   maze2d-umaze the same state pair stands for 0.05 to 8 env steps, and the final loss is
//!   0.18 against 0.002 (normalized actions).
//!
//! All three normalize states and actions with normalizers fitted on the dataset's transitions,
//! so their checkpoints agree on units.

use hdmi_shared::serde_defaults::{is_one, one};
use std::path::Path;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use super::config::{DiffusionConfig, LoopConfig, ModelConfig, RunConfig, TrainerConfig};
use super::learner::{Learner, Loss};
use crate::diffusion::{Inpaint, Schedule, training_loss};
use crate::error::{Error, Result, invalid};
use crate::hierarchy::store;
use crate::models::{Dit, DitConfig, InverseDynamics, InverseDynamicsConfig};
use crate::normalizer::{Normalizer, NormalizerKind};

/// Which of HDMI's learners a run trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// The goal diffuser over subgoal sequences.
    Goal,
    /// The trajectory diffuser over segments between subgoals.
    Trajectory,
    /// The inverse dynamics.
    InverseDynamics,
}

impl Level {
    /// The name in configs and task names.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Goal => "goal",
            Self::Trajectory => "trajectory",
            Self::InverseDynamics => "inverse_dynamics",
        }
    }
}

/// The hierarchical dataset a level trains on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelDataConfig {
    /// How states and actions are normalized.
    #[serde(default)]
    pub normalizer: NormalizerKind,
    /// The inverse dynamics' (s, s′) → a pairs (the other levels ignore it).
    #[serde(default)]
    pub inverse_pairs: InversePairs,
    /// The inverse dynamics' reach: F(s_t, s_{t+gap}) → a_t over the dataset's transitions
    /// (1: the next env step, as Alg. 5 writes it; the other levels ignore it).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub inverse_gap: usize,
    /// The goal diffuser's horizon N and examples (the other levels ignore it): absent, N is the
    /// longest subgoal sequence and the examples are the windows of [`goal_examples`]; `n`, every
    /// run of n consecutive entries of each sequence, one from each entry, shorter (padded) only
    /// where it meets the sequence's real end (see [`GoalExamples::Sliding`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_window: Option<usize>,
}

impl Default for LevelDataConfig {
    fn default() -> Self {
        Self {
            normalizer: NormalizerKind::default(),
            inverse_pairs: InversePairs::default(),
            inverse_gap: 1,
            goal_window: None,
        }
    }
}

/// Which state pairs the inverse dynamics learns its actions from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InversePairs {
    /// The dataset's one-step transitions (s_t, s_{t+1}), as Decision Diffuser trains it.
    #[default]
    Transitions,
    /// Consecutive states of the segments τ_s, the trajectory diffuser's own resolution (Alg. 5
    /// applies F to consecutive states of τ_{s,0}), with the action at the raw state each was
    /// interpolated from.
    Segments,
}

/// The goal diffuser's condition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConditionConfig {
    /// Condition on the return label y (reward maximizing, Alg. 2); false = goal reaching (Alg. 4).
    pub returns: bool,
    /// p_u: the probability of dropping y in training (classifier-free guidance).
    pub drop_prob: f64,
    /// Whether a subgoal sequence ends at a goal the planner is given: its last state is inpainted
    /// in training as in planning (goal reaching, Alg. 4/5). Reward maximizing (Alg. 2/3) has no
    /// goal: false inpaints only the first state, and the sequence's end is the diffuser's.
    #[serde(skip_serializing_if = "is_true")]
    pub goal: bool,
}

impl Default for ConditionConfig {
    fn default() -> Self {
        Self { returns: false, drop_prob: 0.25, goal: true }
    }
}

fn is_true(b: &bool) -> bool {
    *b
}

/// One level's training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelConfig {
    /// Seed and device.
    #[serde(default)]
    pub run: RunConfig,
    /// How the hierarchical dataset is read.
    #[serde(default)]
    pub data: LevelDataConfig,
    /// Which learner.
    pub level: Level,
    /// The DiT (diffusers) and the inverse dynamics' width.
    #[serde(default)]
    pub model: ModelConfig,
    /// The diffusion process (diffusers).
    #[serde(default)]
    pub diffusion: DiffusionConfig,
    /// The goal diffuser's condition.
    #[serde(default)]
    pub condition: ConditionConfig,
    /// The optimization loop.
    #[serde(default)]
    pub train: LoopConfig,
}

impl TrainerConfig for LevelConfig {
    fn run(&self) -> &RunConfig {
        &self.run
    }

    fn train(&self) -> LoopConfig {
        self.train.clone()
    }
}

impl LevelConfig {
    /// Checks every field; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        self.run.validate()?;
        self.model.validate()?;
        self.diffusion.validate()?;
        if !(0.0..=1.0).contains(&self.condition.drop_prob) {
            return Err(invalid("condition.drop_prob", "must be in [0, 1]"));
        }
        if self.data.inverse_gap == 0 {
            return Err(invalid("data.inverse_gap", "must be at least 1 env step"));
        }
        if self.data.inverse_gap > 1 && self.data.inverse_pairs == InversePairs::Segments {
            let why = "reaches over transitions only (data.inverse_pairs = \"transitions\")";
            return Err(invalid("data.inverse_gap", why));
        }
        if let Some(n) = self.data.goal_window {
            if self.level != Level::Goal {
                return Err(invalid("data.goal_window", "only the goal diffuser has one"));
            }
            if n < 2 {
                return Err(invalid(
                    "data.goal_window",
                    "must be at least 2 (a start and a subgoal)",
                ));
            }
        }
        if self.condition.returns && self.level != Level::Goal {
            return Err(invalid("condition.returns", "only the goal diffuser is conditioned"));
        }
        if !self.condition.goal && self.level != Level::Goal {
            let why = "only the goal diffuser's sequences may end free (a trajectory segment \
                       ends at its subgoal)";
            return Err(invalid("condition.goal", why));
        }
        self.train.validate()
    }

    fn dit(&self, state_dim: i64, horizon: i64) -> DitConfig {
        let m = &self.model;
        let cond = i64::from(self.condition.returns);
        let base = if m.preset == "paper" {
            DitConfig::paper(state_dim, cond, horizon)
        } else {
            DitConfig::laptop(state_dim, cond, horizon)
        };
        DitConfig {
            width: m.width.unwrap_or(base.width),
            depth: m.depth.unwrap_or(base.depth),
            heads: m.heads.unwrap_or(base.heads),
            mlp_dim: m.mlp_dim.unwrap_or(base.mlp_dim),
            dropout: m.dropout.unwrap_or(base.dropout),
            learn_sigma: self.diffusion.learn_sigma,
            ..base
        }
    }
}

/// A level's training examples, normalized.
pub struct LevelData {
    /// (count, L, width) sequences (diffusers), or (count, S) states (inverse dynamics).
    values: Vec<f32>,
    /// (count,) return labels (goal diffuser).
    returns: Vec<f32>,
    /// (count, S) next states and (count, A) actions (inverse dynamics).
    next_states: Vec<f32>,
    actions: Vec<f32>,
    count: usize,
    length: usize,
    state_dim: usize,
    /// Values per position of `values`: S, or S + 1 with the stride channel.
    width: usize,
    action_dim: usize,
    state_normalizer: Normalizer,
    action_normalizer: Normalizer,
    /// The trajectory diffuser's stride channel (ln env steps per plan state), normalized by this.
    stride_normalizer: Option<Normalizer>,
    sha256: String,
}

/// Normalized segments (P × M × S) with each state's stride appended (P × M × (S + 1)): ln of the
/// env steps between the segment's consecutive states, normalized by the returned normalizer.
fn with_stride_channel(
    a: &store::Arrays,
    segments: &[f32],
    kind: NormalizerKind,
) -> (Vec<f32>, Normalizer) {
    let (s, m) = (a.state_dim, a.segment_len);
    let mut strides: Vec<f32> = (0..a.segment_count()).map(|p| a.segment_stride(p).ln()).collect();
    let normalizer = Normalizer::fit(kind, &strides, 1);
    normalizer.normalize(&mut strides);
    let mut out = Vec::with_capacity(segments.len() + strides.len() * m);
    for (seg, stride) in segments.chunks_exact(m * s).zip(&strides) {
        for state in seg.chunks_exact(s) {
            out.extend_from_slice(state);
            out.push(*stride);
        }
    }
    (out, normalizer)
}

/// Which windows of the subgoal sequences the goal diffuser learns from. The sequences are the
/// shared ones and each trajectory's own (its first state, the subgoals its segments end at, its
/// last state; see the module docs), each example labelled with its sequence's return label.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GoalExamples {
    /// Goal reaching's: every window of a shared sequence, and every window of a trajectory's
    /// that keeps its first or last state, each padded to the longest sequence's length by
    /// repeating its last state (a goal held).
    Windows,
    /// Every run of `n` consecutive entries, starting at each entry but the last, shorter only
    /// where it meets the sequence's end (then padded with that end, which is real). A plan
    /// from any state then reads the next n − 1 subgoals the data went through from such a state,
    /// and its repeated entries stand only for an end the data reached: with no goal to hold
    /// (reward maximizing), a padded window's repeats otherwise teach a body to stop at a state it
    /// passed in motion.
    Sliding {
        /// The goal diffuser's horizon N.
        n: usize,
    },
}

impl GoalExamples {
    /// The examples' length N, given the longest subgoal sequence's.
    pub fn length(self, longest: usize) -> usize {
        match self {
            Self::Windows => longest,
            Self::Sliding { n } => n,
        }
    }
}

/// The goal diffuser's examples from the arrays: (values, returns, count), each of
/// `which.length(a.goal_len)` states.
pub fn goal_examples(a: &store::Arrays, which: GoalExamples) -> (Vec<f32>, Vec<f32>, usize) {
    let (n, s) = (which.length(a.goal_len), a.state_dim);
    let mut values = Vec::new();
    let mut returns = Vec::new();
    let mut push = |states: &[&[f32]], label: f32| {
        for k in 0..n {
            values.extend_from_slice(states[k.min(states.len() - 1)]);
        }
        returns.push(label);
    };
    // Each sequence's (i, j) windows, given its last index.
    let windows = |last: usize, is_trajectory: bool| -> Vec<(usize, usize)> {
        match which {
            GoalExamples::Windows => (0..last)
                .flat_map(|i| (i + 1..=last).map(move |j| (i, j)))
                .filter(|&(i, j)| !is_trajectory || i == 0 || j == last)
                .collect(),
            GoalExamples::Sliding { n } => (0..last).map(|i| (i, (i + n - 1).min(last))).collect(),
        }
    };
    for g in 0..a.goals() {
        let len = (a.goal_lengths[g] as usize).clamp(1, a.goal_len);
        let seq: Vec<&[f32]> = a.goal_sequence(g).chunks_exact(s).take(len).collect();
        for (i, j) in windows(len - 1, false) {
            push(&seq[i..=j], a.goal_returns[g]);
        }
    }
    for run in trajectory_runs(a) {
        let g = a.segment_goal[run.start] as usize;
        let mut seq: Vec<&[f32]> = vec![&a.segment(run.start)[..s]];
        seq.extend(run.clone().map(|p| &a.segment(p)[(a.segment_len - 1) * s..]));
        for (i, j) in windows(seq.len() - 1, true) {
            push(&seq[i..=j], a.goal_returns[g]);
        }
    }
    let count = returns.len();
    (values, returns, count)
}

/// The segments of each trajectory, as index ranges: a trajectory's segments are stored one after
/// the other with rising subgoal positions.
fn trajectory_runs(a: &store::Arrays) -> Vec<std::ops::Range<usize>> {
    let mut runs = Vec::new();
    let mut start = 0;
    for p in 1..=a.segment_count() {
        let ends = p == a.segment_count()
            || a.segment_goal[p] != a.segment_goal[p - 1]
            || a.segment_index[p] <= a.segment_index[p - 1];
        if ends {
            runs.push(start..p);
            start = p;
        }
    }
    runs
}

/// The inverse dynamics' examples: (states, next states, actions, count). With transitions and
/// a `gap` over 1, each example is (s_t, s_{t+gap}, a_t) within one run of consecutive
/// transitions (a run ends where a transition's next state is not the next one's state).
fn inverse_examples(
    a: &store::Arrays,
    pairs: InversePairs,
    gap: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, usize) {
    let (s, act, m) = (a.state_dim, a.action_dim, a.segment_len);
    match pairs {
        InversePairs::Transitions if gap > 1 => {
            let rows = a.transitions_actions.len() / act.max(1);
            let state = |i: usize| &a.transitions_states[i * s..(i + 1) * s];
            let next = |i: usize| &a.transitions_next_states[i * s..(i + 1) * s];
            // run_end[i]: the last row of the run that row i belongs to.
            let mut run_end = vec![0; rows];
            for i in (0..rows).rev() {
                let continues = i + 1 < rows && next(i) == state(i + 1);
                run_end[i] = if continues { run_end[i + 1] } else { i };
            }
            let (mut states, mut far, mut actions) = (Vec::new(), Vec::new(), Vec::new());
            for i in (0..rows).filter(|&i| i + gap - 1 <= run_end[i]) {
                states.extend_from_slice(state(i));
                far.extend_from_slice(next(i + gap - 1));
                actions.extend_from_slice(&a.transitions_actions[i * act..(i + 1) * act]);
            }
            let count = actions.len() / act.max(1);
            (states, far, actions, count)
        }
        InversePairs::Transitions => (
            a.transitions_states.clone(),
            a.transitions_next_states.clone(),
            a.transitions_actions.clone(),
            a.transitions_actions.len() / act.max(1),
        ),
        InversePairs::Segments => {
            let (mut states, mut next) = (Vec::new(), Vec::new());
            for p in 0..a.segment_count() {
                let seg = a.segment(p);
                states.extend_from_slice(&seg[..(m - 1) * s]);
                next.extend_from_slice(&seg[s..]);
            }
            let count = a.segment_count() * (m - 1);
            (states, next, a.segment_actions.clone(), count)
        }
    }
}

impl LevelData {
    /// Reads the hierarchical dataset in folder `path` and builds the examples of `cfg`'s level.
    pub fn load(cfg: &LevelConfig, path: &Path) -> Result<Self> {
        let (a, manifest) = store::read(path, None)?;
        let (s, act) = (a.state_dim, a.action_dim);
        let kind = cfg.data.normalizer;
        let state_normalizer = Normalizer::fit(kind, &a.transitions_states, s);
        let action_normalizer = Normalizer::fit(kind, &a.transitions_actions, act);
        let (mut next_states, mut actions) = (Vec::new(), Vec::new());
        let (mut values, returns, count, length) = match cfg.level {
            Level::Goal => {
                let which = match cfg.data.goal_window {
                    Some(n) => GoalExamples::Sliding { n },
                    None => GoalExamples::Windows,
                };
                let (v, r, c) = goal_examples(&a, which);
                (v, r, c, which.length(a.goal_len))
            }
            Level::Trajectory => (a.segments.clone(), Vec::new(), a.segment_count(), a.segment_len),
            Level::InverseDynamics => {
                let gap = cfg.data.inverse_gap;
                let (v, n, acts, c) = inverse_examples(&a, cfg.data.inverse_pairs, gap);
                (next_states, actions) = (n, acts);
                (v, Vec::new(), c, 1)
            }
        };
        if count == 0 {
            return Err(Error::Shape(format!(
                "{}: the hierarchical dataset has no examples for the {} level",
                path.display(),
                cfg.level.as_str()
            )));
        }
        state_normalizer.normalize(&mut values);
        state_normalizer.normalize(&mut next_states);
        action_normalizer.normalize(&mut actions);
        let mut stride_normalizer = None;
        if cfg.level == Level::Trajectory {
            let (with_strides, normalizer) = with_stride_channel(&a, &values, kind);
            (values, stride_normalizer) = (with_strides, Some(normalizer));
        }
        Ok(Self {
            values,
            returns,
            next_states,
            actions,
            count,
            length,
            state_dim: s,
            width: s + usize::from(stride_normalizer.is_some()),
            action_dim: act,
            state_normalizer,
            action_normalizer,
            stride_normalizer,
            sha256: manifest.arrays_sha256,
        })
    }

    /// Examples.
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether there are none (never, once loaded).
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    fn rows(&self, rows: &[usize], values: &[f32], width: usize, device: Device) -> Tensor {
        let mut out = Vec::with_capacity(rows.len() * width);
        for &r in rows {
            out.extend_from_slice(&values[r * width..(r + 1) * width]);
        }
        Tensor::from_slice(&out).to_device(device)
    }
}

/// The networks of a diffuser level.
pub struct DiffuserNets {
    /// The noise model.
    pub diffuser: Dit,
}

/// What a diffuser-level checkpoint records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffuserMeta {
    /// Goal or trajectory.
    pub level: Level,
    /// The noise model's sizes (its horizon is the sequence length).
    pub dit: DitConfig,
    /// State normalizer fitted on the dataset's transitions.
    pub state_normalizer: Normalizer,
    /// The trajectory diffuser's stride channel: each state's last value is ln of the env steps
    /// between consecutive plan states, normalized by this (absent: no stride channel, the
    /// trajectory diffusers trained before it existed, and the goal diffuser).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stride_normalizer: Option<Normalizer>,
}

/// The goal or trajectory diffuser's training.
pub struct LevelDiffuser {
    cfg: LevelConfig,
    data: LevelData,
    schedule: Schedule,
}

impl LevelDiffuser {
    /// Validates `cfg` (a goal or trajectory level) and loads its data from the hierarchical
    /// dataset in folder `data`.
    pub fn new(cfg: LevelConfig, data: &Path) -> Result<Self> {
        cfg.validate()?;
        if cfg.level == Level::InverseDynamics {
            return Err(invalid("level", "the inverse dynamics is not a diffuser"));
        }
        let data = LevelData::load(&cfg, data)?;
        Ok(Self { schedule: Schedule::cosine(cfg.diffusion.steps), cfg, data })
    }
}

impl Learner for LevelDiffuser {
    type Nets = DiffuserNets;
    type Meta = DiffuserMeta;
    type Config = LevelConfig;
    const KIND: &'static str = "level_diffuser";

    fn config(&self) -> &LevelConfig {
        &self.cfg
    }

    fn meta(&self) -> DiffuserMeta {
        DiffuserMeta {
            level: self.cfg.level,
            dit: self.cfg.dit(self.data.width as i64, self.data.length as i64),
            state_normalizer: self.data.state_normalizer.clone(),
            stride_normalizer: self.data.stride_normalizer.clone(),
        }
    }

    fn dataset_sha256(&self) -> &str {
        &self.data.sha256
    }

    fn build(meta: &DiffuserMeta, vs: &nn::VarStore) -> Result<DiffuserNets> {
        Ok(DiffuserNets { diffuser: Dit::new(&(vs.root() / "diffuser"), &meta.dit)? })
    }

    fn loss(
        &self,
        live: &DiffuserNets,
        _: &DiffuserNets,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Loss {
        let d = &self.data;
        let b = self.cfg.train.batch_size;
        let picks: Vec<usize> = (0..b).map(|_| rng.random_range(0..d.count)).collect();
        let (l, w, s) = (d.length as i64, d.width as i64, d.state_dim as i64);
        let x0 = d.rows(&picks, &d.values, d.length * d.width, device).view([b, l, w]);
        // The ends' state values (the last one's only where the plan ends at a goal); the stride
        // channel is left to the model, as in planning.
        let mut inpaint = Inpaint::none([b, l, w])
            .to_device(device)
            .fix_leading(0, &x0.select(1, 0).narrow(1, 0, s));
        if self.cfg.condition.goal {
            inpaint = inpaint.fix_leading(l - 1, &x0.select(1, l - 1).narrow(1, 0, s));
        }
        let y =
            self.cfg.condition.returns.then(|| d.rows(&picks, &d.returns, 1, device).view([b, 1]));
        let parts = training_loss(
            &live.diffuser,
            &self.schedule,
            &x0,
            y.as_ref(),
            self.cfg.condition.drop_prob,
            None,
            Some(&inpaint),
        );
        let vb = parts.vb.unwrap_or_else(|| Tensor::zeros([], (Kind::Float, device)));
        Loss { total: parts.total, parts: vec![("diffusion_mse", parts.mse), ("diffusion_vb", vb)] }
    }
}

/// The inverse dynamics' networks.
pub struct InverseNets {
    /// The MLP.
    pub inverse_dynamics: InverseDynamics,
}

/// What an inverse-dynamics checkpoint records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InverseMeta {
    /// The MLP's sizes.
    pub inverse_dynamics: InverseDynamicsConfig,
    /// State normalizer (the diffusers' too).
    pub state_normalizer: Normalizer,
    /// Action normalizer.
    pub action_normalizer: Normalizer,
    /// F's reach in env steps: it maps (s_t, s_{t+gap}) to a_t.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub gap: usize,
}

/// The inverse dynamics' training.
pub struct InverseLearner {
    cfg: LevelConfig,
    data: LevelData,
}

impl InverseLearner {
    /// Validates `cfg` (the inverse-dynamics level) and loads its data from the hierarchical
    /// dataset in folder `data`.
    pub fn new(cfg: LevelConfig, data: &Path) -> Result<Self> {
        cfg.validate()?;
        if cfg.level != Level::InverseDynamics {
            return Err(invalid("level", "must be inverse_dynamics"));
        }
        let data = LevelData::load(&cfg, data)?;
        Ok(Self { cfg, data })
    }
}

impl Learner for InverseLearner {
    type Nets = InverseNets;
    type Meta = InverseMeta;
    type Config = LevelConfig;
    const KIND: &'static str = "inverse_dynamics";

    fn config(&self) -> &LevelConfig {
        &self.cfg
    }

    fn meta(&self) -> InverseMeta {
        InverseMeta {
            inverse_dynamics: InverseDynamicsConfig {
                state_dim: self.data.state_dim as i64,
                action_dim: self.data.action_dim as i64,
                hidden: self.cfg.model.inverse_dynamics_hidden,
                discrete: false,
            },
            state_normalizer: self.data.state_normalizer.clone(),
            action_normalizer: self.data.action_normalizer.clone(),
            gap: self.cfg.data.inverse_gap,
        }
    }

    fn dataset_sha256(&self) -> &str {
        &self.data.sha256
    }

    fn build(meta: &InverseMeta, vs: &nn::VarStore) -> Result<InverseNets> {
        Ok(InverseNets {
            inverse_dynamics: InverseDynamics::new(
                &(vs.root() / "inverse_dynamics"),
                &meta.inverse_dynamics,
            )?,
        })
    }

    fn loss(
        &self,
        live: &InverseNets,
        _: &InverseNets,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Loss {
        let d = &self.data;
        let b = self.cfg.train.batch_size;
        let picks: Vec<usize> = (0..b).map(|_| rng.random_range(0..d.count)).collect();
        let (s, a) = (d.state_dim as i64, d.action_dim as i64);
        let states = d.rows(&picks, &d.values, d.state_dim, device).view([b, s]);
        let next = d.rows(&picks, &d.next_states, d.state_dim, device).view([b, s]);
        let actions = d.rows(&picks, &d.actions, d.action_dim, device).view([b, a]);
        let loss = live.inverse_dynamics.loss(&states, &next, &actions);
        Loss { total: loss.shallow_clone(), parts: vec![("inverse_dynamics", loss)] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One shared sequence A → B → C (padded to 4) and two trajectories: one from S1 through B to
    /// its own end E1 (two segments), one whose first segment was left out, from S2 straight to E2.
    /// States are 1-D, actions 1-D, segments of 3 states.
    fn arrays() -> store::Arrays {
        let (a, b, c) = (1.0, 2.0, 3.0);
        store::Arrays {
            state_dim: 1,
            action_dim: 1,
            goal_len: 4,
            segment_len: 3,
            goal_sequences: vec![a, b, c, c],
            goal_lengths: vec![3],
            goal_returns: vec![0.5],
            goal_sources: vec![0],
            segments: vec![10.0, 11.0, b, b, 2.5, 13.0, 20.0, 21.0, 23.0],
            segment_actions: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
            segment_goal: vec![0, 0, 0],
            segment_index: vec![1, 2, 2],
            segment_steps: vec![4, 1, 8],
            ..store::Arrays::default()
        }
    }

    fn examples(values: &[f32]) -> Vec<Vec<f32>> {
        values.chunks_exact(4).map(<[f32]>::to_vec).collect()
    }

    #[test]
    fn goal_examples_are_windows_keeping_a_real_start_or_end() {
        let (values, returns, count) = goal_examples(&arrays(), GoalExamples::Windows);
        let expected = [
            // Every window of the shared sequence.
            [1.0, 2.0, 2.0, 2.0],
            [1.0, 2.0, 3.0, 3.0],
            [2.0, 3.0, 3.0, 3.0],
            // Trajectory 1, S1 = 10 → B → E1 = 13: its windows from S1 or to E1.
            [10.0, 2.0, 2.0, 2.0],
            [10.0, 2.0, 13.0, 13.0],
            [2.0, 13.0, 13.0, 13.0],
            // Trajectory 2, S2 = 20 → E2 = 23.
            [20.0, 23.0, 23.0, 23.0],
        ];
        assert_eq!(count, expected.len());
        assert_eq!(examples(&values), expected.map(|e| e.to_vec()));
        assert_eq!(returns, vec![0.5; expected.len()], "every window keeps its cluster's label");
    }

    #[test]
    fn sliding_goal_examples_start_at_every_entry_and_pad_only_at_a_real_end() {
        let (values, returns, count) = goal_examples(&arrays(), GoalExamples::Sliding { n: 2 });
        // Runs of two: A → B → C gives (A, B) and (B, C); S1 → B → E1 gives (S1, B) and (B, E1).
        let expected = [[1.0, 2.0], [2.0, 3.0], [10.0, 2.0], [2.0, 13.0], [20.0, 23.0]];
        assert_eq!(count, expected.len());
        assert_eq!(values.chunks_exact(2).collect::<Vec<_>>(), expected.map(|e| e.to_vec()));
        assert_eq!(returns, vec![0.5; expected.len()]);
        // Runs of three: a run meeting a sequence's end is padded with that end, and no run
        // stops short of n where the sequence goes on.
        let (values, _, count) = goal_examples(&arrays(), GoalExamples::Sliding { n: 3 });
        let expected = [
            [1.0, 2.0, 3.0],
            [2.0, 3.0, 3.0],
            [10.0, 2.0, 13.0],
            [2.0, 13.0, 13.0],
            [20.0, 23.0, 23.0],
        ];
        assert_eq!(count, expected.len());
        assert_eq!(values.chunks_exact(3).collect::<Vec<_>>(), expected.map(|e| e.to_vec()));
    }

    #[test]
    fn a_goal_window_is_the_goal_levels_and_at_least_two() {
        let cfg = |level, n| LevelConfig {
            run: RunConfig::default(),
            data: LevelDataConfig { goal_window: Some(n), ..LevelDataConfig::default() },
            level,
            model: ModelConfig::default(),
            diffusion: DiffusionConfig::default(),
            condition: ConditionConfig::default(),
            train: LoopConfig::default(),
        };
        assert!(cfg(Level::Goal, 2).validate().is_ok());
        for bad in [cfg(Level::Goal, 1), cfg(Level::Trajectory, 4)] {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains("data.goal_window"), "{e}");
        }
    }

    #[test]
    fn inverse_pairs_are_consecutive_segment_states_or_transitions() {
        let mut a = arrays();
        let (s, n, acts, count) = inverse_examples(&a, InversePairs::Segments, 1);
        assert_eq!(count, 6);
        assert_eq!(s, [10.0, 11.0, 2.0, 2.5, 20.0, 21.0]);
        assert_eq!(n, [11.0, 2.0, 2.5, 13.0, 21.0, 23.0]);
        assert_eq!(acts, a.segment_actions);
        a.transitions_states = vec![1.0, 2.0];
        a.transitions_next_states = vec![2.0, 3.0];
        a.transitions_actions = vec![-1.0, -2.0];
        let (s, n, acts, count) = inverse_examples(&a, InversePairs::Transitions, 1);
        assert_eq!((s, n, acts, count), (vec![1.0, 2.0], vec![2.0, 3.0], vec![-1.0, -2.0], 2));
        // Two runs, 1 → 2 → 3 → 4 and 10 → 11 → 12: over 2 steps, (1, 3), (2, 4) and (10, 12).
        a.transitions_states = vec![1.0, 2.0, 3.0, 10.0, 11.0];
        a.transitions_next_states = vec![2.0, 3.0, 4.0, 11.0, 12.0];
        a.transitions_actions = vec![-1.0, -2.0, -3.0, -10.0, -11.0];
        let (s, n, acts, count) = inverse_examples(&a, InversePairs::Transitions, 2);
        assert_eq!(
            (s, n, acts, count),
            (vec![1.0, 2.0, 10.0], vec![3.0, 4.0, 12.0], vec![-1.0, -2.0, -10.0], 3)
        );
    }

    #[test]
    fn trajectory_examples_carry_each_segments_stride_in_env_steps() {
        let a = arrays();
        let (values, normalizer) = with_stride_channel(&a, &a.segments, NormalizerKind::Limits);
        // Segments of M = 3 states spanning 4, 1 and 8 env steps: 2, 0.5 and 4 env steps per
        // plan interval.
        let mut channel: Vec<f32> = values.chunks_exact(2).map(|x| x[1]).collect();
        normalizer.unnormalize(&mut channel);
        for (got, want) in channel.chunks_exact(3).zip([2.0f32, 0.5, 4.0]) {
            for g in got {
                assert!((g.exp() - want).abs() < 1e-5, "{} against {want}", g.exp());
            }
        }
        let states: Vec<f32> = values.chunks_exact(2).map(|x| x[0]).collect();
        assert_eq!(states, a.segments, "the states themselves are untouched");
    }
}
