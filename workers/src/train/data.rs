//! Training data for the flat model: fixed-length state windows (and their actions) drawn from a
//! D4RL-layout dataset, normalized, behind the [`Dataset`] trait that the hierarchical dataset of
//! issue 4 implements too.

use hdmi_shared::{D4rlDataset, Segmentation};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};
use crate::normalizer::{Normalizer, NormalizerKind};

/// One batch of windows.
pub struct Batch {
    /// (B, H, S) normalized states.
    pub states: Tensor,
    /// (B, H, A) normalized actions.
    pub actions: Tensor,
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
            horizon,
            state_dim: s,
            action_dim: a,
            state_normalizer,
            action_normalizer,
            sha256,
        })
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
        for _ in 0..size {
            let start = self.starts[rng.random_range(0..self.starts.len())];
            states.extend_from_slice(&self.states[start * s..(start + h) * s]);
            actions.extend_from_slice(&self.actions[start * a..(start + h) * a]);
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
        }
    }

    fn state_dim(&self) -> i64 {
        self.state_dim as i64
    }

    fn action_dim(&self) -> i64 {
        self.action_dim as i64
    }
}
