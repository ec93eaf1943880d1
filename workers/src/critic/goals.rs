//! Goal-relabelled transitions for the distance critic, drawn from a D4RL-layout dataset.
//!
//! Distance unit: a **stride** of `stride` env steps. A transition is (s_t, a_t, s_{t+stride})
//! inside one episode. Its goal is, with probability `future_goal_prob`, a future state
//! s_{t+j} of the same episode, j uniform in 1..=min(bins × stride, rest of the episode), else
//! any state of the dataset, uniformly. The episode ends at the goal: the transition is terminal
//! (distance one stride) when j ≤ stride; random goals are never terminal. Goals are the leading
//! `goal_dims` values of a state (a Maze2D position). States and goals are normalized by the
//! state normalizer; actions by the action normalizer (continuous) or kept as indices (discrete).

use hdmi_shared::{D4rlDataset, Segmentation};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};
use crate::normalizer::{Normalizer, NormalizerKind};

/// A batch of relabelled transitions.
pub struct GoalBatch {
    /// (B, S) states s_t.
    pub states: Tensor,
    /// (B, A) actions a_t (continuous), or (B,) action indices (discrete, int64).
    pub actions: Tensor,
    /// (B, S) states s_{t+stride}.
    pub next_states: Tensor,
    /// (B, G) goals.
    pub goals: Tensor,
    /// (B,) 1.0 where the goal is reached within the stride.
    pub terminal: Tensor,
}

/// How transitions and goals are drawn.
#[derive(Clone, Copy, Debug)]
pub struct GoalSampling {
    /// Env steps per distance unit.
    pub stride: usize,
    /// Distance cap, in strides (the critic's number of bins).
    pub bins: usize,
    /// Probability that the goal is a future state of the same episode.
    pub future_goal_prob: f64,
}

/// Every transition of the dataset that spans a whole stride inside one episode.
pub struct GoalTransitions {
    states: Vec<f32>,
    actions: Vec<f32>,
    /// (row, last row of its episode) of every transition start.
    starts: Vec<(usize, usize)>,
    state_dim: usize,
    action_dim: usize,
    goal_dims: usize,
    discrete: bool,
    sampling: GoalSampling,
    /// Fitted on all states.
    pub state_normalizer: Normalizer,
    /// Fitted on all actions (continuous), or the identity (discrete).
    pub action_normalizer: Normalizer,
    /// sha256 of the dataset file.
    pub sha256: String,
}

impl GoalTransitions {
    /// The transitions of `data`'s episodes (by `segmentation`); `discrete` keeps actions as
    /// indices.
    pub fn new(
        data: &D4rlDataset,
        segmentation: Segmentation,
        goal_dims: usize,
        discrete: bool,
        sampling: GoalSampling,
        sha256: String,
    ) -> Result<Self> {
        let (s, a) = (data.observations.width, data.actions.width);
        if goal_dims == 0 || goal_dims > s {
            return Err(crate::error::invalid(
                "data.goal_dims",
                format!("{goal_dims} must be between 1 and the state size {s}"),
            ));
        }
        let stride = sampling.stride;
        let starts: Vec<(usize, usize)> = data
            .episodes(segmentation)
            .iter()
            .filter(|e| e.len() > stride)
            .flat_map(|e| (e.start..e.end - stride).map(move |t| (t, e.end - 1)))
            .collect();
        if starts.is_empty() {
            return Err(Error::Shape(format!(
                "no episode has more than {stride} rows: lower data.stride"
            )));
        }
        let state_normalizer = Normalizer::fit(NormalizerKind::Limits, &data.observations.data, s);
        let mut states = data.observations.data.clone();
        state_normalizer.normalize(&mut states);
        let mut actions = data.actions.data.clone();
        let action_normalizer = if discrete {
            Normalizer::Limits { min: vec![-1.0; a], max: vec![1.0; a] }
        } else {
            let n = Normalizer::fit(NormalizerKind::Limits, &actions, a);
            n.normalize(&mut actions);
            n
        };
        Ok(Self {
            states,
            actions,
            starts,
            state_dim: s,
            action_dim: a,
            goal_dims,
            discrete,
            sampling,
            state_normalizer,
            action_normalizer,
            sha256,
        })
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// True when there are none (never, once built).
    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// State size S.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Action size A (1 for discrete indices).
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Draws `size` relabelled transitions.
    pub fn sample(&self, size: usize, rng: &mut ChaCha8Rng, device: Device) -> GoalBatch {
        let (s, a, g) = (self.state_dim, self.action_dim, self.goal_dims);
        let GoalSampling { stride, bins, future_goal_prob } = self.sampling;
        let rows = self.states.len() / s;
        let mut states = Vec::with_capacity(size * s);
        let mut next = Vec::with_capacity(size * s);
        let mut goals = Vec::with_capacity(size * g);
        let mut actions = Vec::with_capacity(size * a);
        let mut terminal = Vec::with_capacity(size);
        for _ in 0..size {
            let (t, last) = self.starts[rng.random_range(0..self.starts.len())];
            states.extend_from_slice(&self.states[t * s..(t + 1) * s]);
            next.extend_from_slice(&self.states[(t + stride) * s..(t + stride + 1) * s]);
            actions.extend_from_slice(&self.actions[t * a..(t + 1) * a]);
            let (goal_row, done) = if rng.random_bool(future_goal_prob) {
                let j = rng.random_range(1..=(bins * stride).min(last - t));
                (t + j, j <= stride)
            } else {
                (rng.random_range(0..rows), false)
            };
            goals.extend_from_slice(&self.states[goal_row * s..goal_row * s + g]);
            terminal.push(if done { 1.0f32 } else { 0.0 });
        }
        let b = size as i64;
        let tensor = |v: &[f32], w: usize| {
            Tensor::from_slice(v).view([b, w as i64]).to_kind(Kind::Float).to_device(device)
        };
        let actions = if self.discrete {
            tensor(&actions, a).select(1, 0).round().to_kind(Kind::Int64)
        } else {
            tensor(&actions, a)
        };
        GoalBatch {
            states: tensor(&states, s),
            actions,
            next_states: tensor(&next, s),
            goals: tensor(&goals, g),
            terminal: Tensor::from_slice(&terminal).to_device(device),
        }
    }
}
