//! Training data for the flat model: fixed-length state windows (and their actions) drawn from a
//! D4RL-layout dataset, normalized, behind the [`Dataset`] trait that the hierarchical dataset of
//! issue 4 implements too.

use hdmi_shared::{D4rlDataset, Segmentation};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::config::TrainConfig;
use crate::error::{Error, Result};
use crate::normalizer::{Normalizer, NormalizerKind};

/// One batch of windows.
pub struct Batch {
    /// (B, H, S) normalized states.
    pub states: Tensor,
    /// (B, H, A) normalized actions.
    pub actions: Tensor,
    /// (B, 1) return labels in [0, 1], where the windows carry them.
    pub returns: Option<Tensor>,
}

/// Something that yields training batches, reproducibly from an RNG.
pub trait Dataset {
    /// Draws `size` windows.
    fn sample(&self, size: i64, rng: &mut ChaCha8Rng, device: Device) -> Batch;
    /// State size S.
    fn state_dim(&self) -> i64;
    /// Action size A.
    fn action_dim(&self) -> i64;
}

/// Every window of `horizon` consecutive rows inside one episode of a D4RL dataset.
pub struct WindowDataset {
    states: Vec<f32>,
    actions: Vec<f32>,
    starts: Vec<usize>,
    /// Each window's return label (see [`WindowDataset::label_returns`]), where conditioned.
    returns: Option<Vec<f32>>,
    horizon: usize,
    state_dim: usize,
    action_dim: usize,
    /// Fitted on all states.
    pub state_normalizer: Normalizer,
    /// Fitted on all actions.
    pub action_normalizer: Normalizer,
    /// sha256 of the dataset file, recorded in checkpoints.
    pub sha256: String,
}

pub use hdmi_shared::fs::{file_sha256, hex};

impl WindowDataset {
    /// Windows of `horizon` rows from the episodes of `data` (cut by `segmentation`), normalized
    /// by `kind`.
    pub fn new(
        data: &D4rlDataset,
        horizon: usize,
        segmentation: Segmentation,
        kind: NormalizerKind,
        sha256: String,
    ) -> Result<Self> {
        let starts: Vec<usize> = data
            .episodes(segmentation)
            .iter()
            .filter(|e| e.len() >= horizon)
            .flat_map(|e| e.start..=e.end - horizon)
            .collect();
        if starts.is_empty() {
            return Err(Error::Shape(format!(
                "no episode has {horizon} rows: lower data.horizon (or cut longer episodes, \
                 data.segmentation)"
            )));
        }
        let (s, a) = (data.observations.width, data.actions.width);
        let state_normalizer = Normalizer::fit(kind, &data.observations.data, s);
        let action_normalizer = Normalizer::fit(kind, &data.actions.data, a);
        let mut states = data.observations.data.clone();
        let mut actions = data.actions.data.clone();
        state_normalizer.normalize(&mut states);
        action_normalizer.normalize(&mut actions);
        Ok(Self {
            states,
            actions,
            starts,
            returns: None,
            horizon,
            state_dim: s,
            action_dim: a,
            state_normalizer,
            action_normalizer,
            sha256,
        })
    }

    /// The windows a flat model's config asks for: its horizon, segmentation and normalizer,
    /// and return labels when it is conditioned on them.
    pub fn for_config(data: &D4rlDataset, cfg: &TrainConfig, sha256: String) -> Result<Self> {
        let d = &cfg.data;
        let cut = d.segmentation.to_shared();
        let windows = Self::new(data, d.horizon as usize, cut, d.normalizer, sha256)?;
        Ok(match &cfg.condition {
            Some(c) => windows.label_returns(data, cut, c.discount),
            None => windows,
        })
    }

    /// Labels each window with its return (Decision Diffuser's condition): the discounted
    /// return-to-go from its first row to its episode's end, Σ_k γ^k r_{t+k}, min-max
    /// normalized over the windows into [0, 1], so that y = 1 asks for the best return in the
    /// data.
    pub fn label_returns(mut self, data: &D4rlDataset, cut: Segmentation, discount: f64) -> Self {
        let mut to_go = vec![0f64; data.len()];
        for e in data.episodes(cut) {
            let mut g = 0.0;
            for t in (e.start..e.end).rev() {
                g = f64::from(data.rewards[t]) + discount * g;
                to_go[t] = g;
            }
        }
        let labels: Vec<f64> = self.starts.iter().map(|&t| to_go[t]).collect();
        let (lo, hi) = labels
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        let span = (hi - lo).max(1e-12);
        self.returns = Some(labels.iter().map(|&x| ((x - lo) / span) as f32).collect());
        self
    }

    /// Number of distinct windows.
    pub fn windows(&self) -> usize {
        self.starts.len()
    }
}

impl Dataset for WindowDataset {
    fn sample(&self, size: i64, rng: &mut ChaCha8Rng, device: Device) -> Batch {
        let (h, s, a) = (self.horizon, self.state_dim, self.action_dim);
        let mut states = Vec::with_capacity(size as usize * h * s);
        let mut actions = Vec::with_capacity(size as usize * h * a);
        let mut returns = Vec::with_capacity(size as usize);
        for _ in 0..size {
            let w = rng.random_range(0..self.starts.len());
            let start = self.starts[w];
            states.extend_from_slice(&self.states[start * s..(start + h) * s]);
            actions.extend_from_slice(&self.actions[start * a..(start + h) * a]);
            if let Some(labels) = &self.returns {
                returns.push(labels[w]);
            }
        }
        let shape = |d: usize| [size, h as i64, d as i64];
        Batch {
            states: Tensor::from_slice(&states)
                .view(shape(s))
                .to_kind(Kind::Float)
                .to_device(device),
            actions: Tensor::from_slice(&actions)
                .view(shape(a))
                .to_kind(Kind::Float)
                .to_device(device),
            returns: self
                .returns
                .is_some()
                .then(|| Tensor::from_slice(&returns).view([size, 1]).to_device(device)),
        }
    }

    fn state_dim(&self) -> i64 {
        self.state_dim as i64
    }

    fn action_dim(&self) -> i64 {
        self.action_dim as i64
    }
}
