//! SAC's replay buffer: the newest `capacity` transitions, row-major `f32`, overwritten oldest
//! first once full (rlkit's `EnvReplayBuffer`).

use std::path::Path;

use tch::{Device, Kind, Tensor};

use super::Batch;
use crate::error::{Error, Result};

/// Transitions (s, a, r, s', terminal) in a ring of fixed capacity.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    terminals: Vec<f32>,
    /// Where the next transition goes once the buffer is full.
    next: usize,
    /// Transitions pushed since the start (more than `capacity` once it wrapped).
    pushed: u64,
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` transitions of `obs_dim` observations and `act_dim` actions.
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            capacity,
            obs_dim,
            act_dim,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            terminals: Vec::new(),
            next: 0,
            pushed: 0,
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True when nothing was pushed.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Transitions pushed since the start.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Adds one transition; once full, it replaces the oldest.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminal: bool,
    ) -> Result<()> {
        if obs.len() != self.obs_dim
            || next_obs.len() != self.obs_dim
            || action.len() != self.act_dim
        {
            return Err(Error::Shape(format!(
                "a transition of {} / {} / {} values, the buffer holds {} observations and {} actions",
                obs.len(),
                action.len(),
                next_obs.len(),
                self.obs_dim,
                self.act_dim
            )));
        }
        let terminal = f32::from(u8::from(terminal));
        if self.len() < self.capacity {
            self.obs.extend_from_slice(obs);
            self.actions.extend_from_slice(action);
            self.rewards.push(reward);
            self.next_obs.extend_from_slice(next_obs);
            self.terminals.push(terminal);
        } else {
            let i = self.next;
            let (o, a) = (self.obs_dim, self.act_dim);
            self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
            self.actions[i * a..(i + 1) * a].copy_from_slice(action);
            self.rewards[i] = reward;
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
            self.terminals[i] = terminal;
        }
        self.next = (self.next + 1) % self.capacity.max(1);
        self.pushed += 1;
        Ok(())
    }

    /// The rows `indices` (each below [`ReplayBuffer::len`]) as a batch on `device`.
    pub fn batch(&self, indices: &[usize], device: Device) -> Batch {
        let (o, a, n) = (self.obs_dim, self.act_dim, indices.len() as i64);
        let gather = |data: &[f32], width: usize| {
            let mut out = Vec::with_capacity(indices.len() * width);
            for &i in indices {
                out.extend_from_slice(&data[i * width..(i + 1) * width]);
            }
            Tensor::from_slice(&out).view([n, width as i64]).to_device(device)
        };
        Batch {
            obs: gather(&self.obs, o),
            actions: gather(&self.actions, a),
            rewards: gather(&self.rewards, 1).view([n]),
            next_obs: gather(&self.next_obs, o),
            terminals: gather(&self.terminals, 1).view([n]),
        }
    }

    /// Row indices from the oldest transition held to the newest.
    pub fn in_order(&self) -> impl Iterator<Item = usize> + '_ {
        let start = if self.len() < self.capacity { 0 } else { self.next };
        (0..self.len()).map(move |k| (start + k) % self.len())
    }

    /// Row `i`'s (observation, action, reward, next observation, terminal).
    pub fn row(&self, i: usize) -> (&[f32], &[f32], f32, &[f32], bool) {
        let (o, a) = (self.obs_dim, self.act_dim);
        (
            &self.obs[i * o..(i + 1) * o],
            &self.actions[i * a..(i + 1) * a],
            self.rewards[i],
            &self.next_obs[i * o..(i + 1) * o],
            self.terminals[i] == 1.0,
        )
    }
}

impl ReplayBuffer {
    /// Writes the buffer to `path` (safetensors: its arrays, and its sizes and positions).
    pub fn save(&self, path: &Path) -> Result<()> {
        let floats = |v: &[f32]| Tensor::from_slice(v);
        let counters = Tensor::from_slice(&[
            self.capacity as i64,
            self.obs_dim as i64,
            self.act_dim as i64,
            self.next as i64,
            self.pushed as i64,
        ]);
        let tensors = [
            ("obs", floats(&self.obs)),
            ("actions", floats(&self.actions)),
            ("rewards", floats(&self.rewards)),
            ("next_obs", floats(&self.next_obs)),
            ("terminals", floats(&self.terminals)),
            ("counters", counters),
        ];
        Ok(Tensor::write_safetensors(&tensors, path)?)
    }

    /// The buffer [`ReplayBuffer::save`] wrote to `path`; fails naming what does not fit.
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |problem: String| Error::Checkpoint { dir: path.to_owned(), problem };
        let tensors = Tensor::read_safetensors(path).map_err(|e| bad(e.to_string()))?;
        let get = |name: &str| {
            tensors
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| t.shallow_clone())
                .ok_or_else(|| bad(format!("no `{name}`")))
        };
        let floats = |name: &str| -> Result<Vec<f32>> {
            Ok(Vec::<f32>::try_from(get(name)?.to_kind(Kind::Float))?)
        };
        let c = Vec::<i64>::try_from(get("counters")?)?;
        let [capacity, obs_dim, act_dim, next, pushed] = c[..] else {
            return Err(bad(format!("`counters` holds {} values, not 5", c.len())));
        };
        let b = Self {
            capacity: capacity as usize,
            obs_dim: obs_dim as usize,
            act_dim: act_dim as usize,
            obs: floats("obs")?,
            actions: floats("actions")?,
            rewards: floats("rewards")?,
            next_obs: floats("next_obs")?,
            terminals: floats("terminals")?,
            next: next as usize,
            pushed: pushed as u64,
        };
        let n = b.rewards.len();
        let fits = b.obs.len() == n * b.obs_dim
            && b.next_obs.len() == n * b.obs_dim
            && b.actions.len() == n * b.act_dim
            && b.terminals.len() == n
            && n <= b.capacity
            && (b.next < b.capacity.max(1));
        if !fits {
            return Err(bad(format!(
                "its arrays do not hold {n} transitions of {} / {}",
                b.obs_dim, b.act_dim
            )));
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_buffer_overwrites_its_oldest_and_keeps_order() {
        let mut b = ReplayBuffer::new(3, 2, 1);
        for t in 0..5 {
            let x = t as f32;
            b.push(&[x, x], &[-x], x * 10.0, &[x + 1.0, x + 1.0], t == 4).unwrap();
        }
        assert_eq!((b.len(), b.pushed()), (3, 5));
        let rewards: Vec<f32> = b.in_order().map(|i| b.row(i).2).collect();
        assert_eq!(rewards, [20.0, 30.0, 40.0], "transitions 2, 3, 4 remain, oldest first");
        let newest = b.in_order().last().unwrap();
        assert!(b.row(newest).4 && !b.row(b.in_order().next().unwrap()).4);
        let batch = b.batch(&[newest, newest], Device::Cpu);
        assert_eq!(batch.obs.size(), [2, 2]);
        assert_eq!(Vec::<f32>::try_from(batch.next_obs.flatten(0, -1)).unwrap(), [5.0; 4]);
        assert_eq!(Vec::<f32>::try_from(batch.terminals).unwrap(), [1.0, 1.0]);
        assert!(b.push(&[0.0], &[0.0], 0.0, &[0.0, 0.0], false).is_err());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        b.save(&path).unwrap();
        assert_eq!(ReplayBuffer::load(&path).unwrap(), b);
        std::fs::write(&path, b"not a buffer").unwrap();
        assert!(ReplayBuffer::load(&path).is_err());
    }
}
