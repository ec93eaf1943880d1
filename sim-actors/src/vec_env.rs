//! N Maze2D envs stepped in one call over rayon, with auto-reset and flat buffers.
//!
//! The buffers are contiguous `f32` (and `u8` for flags), row-major with one row per env, allocated
//! once: a later issue hands them to iceoryx2 as they are. [`VecEnv::step`] reads `actions`, writes
//! `observations`, `rewards` and `dones`, and allocates nothing. An env whose episode hits the time
//! limit is reset in the same call: its `dones` flag is 1, `final_observations` holds the last
//! observation of the finished episode and `observations` the first of the new one.
//!
//! Env `i` draws from ChaCha8 seeded with `seed` on stream `i`, so a run is a function of the seed
//! and the number of envs, not of the thread count.

use rayon::prelude::*;

use crate::env::{ACT_DIM, CompiledMaze, Maze2dEnv, OBS_DIM, seeded_rng};

/// N envs of one map and their step buffers.
pub struct VecEnv {
    envs: Vec<Maze2dEnv>,
    /// (N, 4) observations after the last call.
    pub observations: Vec<f32>,
    /// (N, 4) last observation of each episode that ended in the last step (valid where `dones`).
    pub final_observations: Vec<f32>,
    /// (N, 2) actions for the next step, written by the caller.
    pub actions: Vec<f32>,
    /// (N,) rewards of the last step.
    pub rewards: Vec<f32>,
    /// (N,) 1 where the last step ended the episode (time limit) and the env was reset.
    pub dones: Vec<u8>,
}

impl VecEnv {
    /// `n` envs of `compiled`, seeded from `seed`, reset.
    pub fn new(compiled: &CompiledMaze, n: usize, seed: u64) -> Self {
        let envs: Vec<_> =
            (0..n).map(|i| Maze2dEnv::with_rng(compiled, seeded_rng(seed, i as u64))).collect();
        let mut observations = vec![0.0; n * OBS_DIM];
        for (env, row) in envs.iter().zip(observations.chunks_exact_mut(OBS_DIM)) {
            write_obs(row, env.obs());
        }
        Self {
            envs,
            final_observations: vec![0.0; n * OBS_DIM],
            observations,
            actions: vec![0.0; n * ACT_DIM],
            rewards: vec![0.0; n],
            dones: vec![0; n],
        }
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when there are no envs.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The envs (for targets, tiles, direct inspection).
    pub fn envs_mut(&mut self) -> &mut [Maze2dEnv] {
        &mut self.envs
    }

    /// Steps every env with its row of `actions`, in parallel: one contiguous block of envs per
    /// rayon thread, so a call costs one wake-up per thread rather than one task per env.
    pub fn step(&mut self) {
        let per_thread = self.envs.len().div_ceil(rayon::current_num_threads()).max(1);
        self.envs
            .par_chunks_mut(per_thread)
            .zip(self.observations.par_chunks_mut(per_thread * OBS_DIM))
            .zip(self.final_observations.par_chunks_mut(per_thread * OBS_DIM))
            .zip(self.actions.par_chunks(per_thread * ACT_DIM))
            .zip(self.rewards.par_chunks_mut(per_thread))
            .zip(self.dones.par_chunks_mut(per_thread))
            .for_each(|(((((envs, obs), fin), act), rew), done)| {
                for (i, env) in envs.iter_mut().enumerate() {
                    let a = &act[i * ACT_DIM..(i + 1) * ACT_DIM];
                    let s = env.step([f64::from(a[0]), f64::from(a[1])]);
                    rew[i] = s.reward as f32;
                    done[i] = u8::from(s.truncated);
                    let row = &mut obs[i * OBS_DIM..(i + 1) * OBS_DIM];
                    if s.truncated {
                        write_obs(&mut fin[i * OBS_DIM..(i + 1) * OBS_DIM], s.obs);
                        write_obs(row, env.reset());
                    } else {
                        write_obs(row, s.obs);
                    }
                }
            });
    }
}

#[inline]
fn write_obs(row: &mut [f32], obs: [f64; OBS_DIM]) {
    for (dst, src) in row.iter_mut().zip(obs) {
        *dst = src as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(threads: usize, seed: u64) -> (Vec<f32>, Vec<f32>, usize) {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
            let mut v = VecEnv::new(&compiled, 16, seed);
            let mut rewards = Vec::new();
            let mut resets = 0;
            for t in 0..700 {
                for (i, a) in v.actions.chunks_exact_mut(2).enumerate() {
                    a[0] = ((t + i) as f32 * 0.05).sin();
                    a[1] = ((t * 3 + i) as f32 * 0.02).cos();
                }
                v.step();
                rewards.extend_from_slice(&v.rewards);
                resets += v.dones.iter().filter(|&&d| d == 1).count();
            }
            (v.observations.clone(), rewards, resets)
        })
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let one = rollout(1, 5);
        assert_eq!(one, rollout(2, 5));
        assert_ne!(one.0, rollout(1, 6).0);
    }

    #[test]
    fn auto_reset_at_the_time_limit() {
        // 700 steps with a 300-step limit: every env resets exactly twice.
        let (_, _, resets) = rollout(2, 1);
        assert_eq!(resets, 16 * 2);
    }

    #[test]
    fn matches_single_envs_stepped_alone() {
        let compiled = CompiledMaze::by_name("maze2d-medium").unwrap();
        let mut v = VecEnv::new(&compiled, 3, 9);
        let mut singles: Vec<_> =
            (0..3).map(|i| Maze2dEnv::with_rng(&compiled, seeded_rng(9, i))).collect();
        for t in 0..20 {
            v.actions
                .iter_mut()
                .enumerate()
                .for_each(|(k, a)| *a = ((t * 7 + k) % 5) as f32 * 0.4 - 1.0);
            v.step();
            for (i, env) in singles.iter_mut().enumerate() {
                let a = [f64::from(v.actions[2 * i]), f64::from(v.actions[2 * i + 1])];
                let o = env.step(a).obs;
                let row: Vec<f32> = o.iter().map(|&x| x as f32).collect();
                assert_eq!(&v.observations[4 * i..4 * i + 4], &row[..]);
            }
        }
    }
}
