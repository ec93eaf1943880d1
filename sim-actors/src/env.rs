//! One Maze2D environment on MuJoCo, with D4RL's `MazeEnv` semantics (reference/maze2d.md §3).
//!
//! - observation `[x, y, vx, vy]` = `[qpos, qvel]`; action in [−1, 1]², one motor per axis;
//! - `step`: clip the action, clip qvel to ±5, one `mj_step` (frame_skip 1 = 0.01 s), reward on the
//!   *new* observation against the target; the env itself never terminates — [`Maze2dEnv::step`]
//!   reports `truncated` once the map's time limit is reached, as gym's `TimeLimit` would;
//! - `reset`: a cell drawn uniformly from the map's reset cells, position + U(±0.1), velocity
//!   N(0, 0.1²); the target is left alone (D4RL's `reset_target = False`);
//! - target: the map's fixed goal (exact integers) unless [`Maze2dEnv::set_target`] changes it.
//!
//! D4RL's `set_state` runs `mj_forward` after writing qpos/qvel; we do not, because `mj_step` runs
//! the same forward pass from the same state itself (the Python replay check in `tests/` runs D4RL's
//! exact sequence and matches ours to 1e-5). The target marker site is not moved: it is visual only.

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::error::{Error, Result};
use crate::maps::Maze;
use crate::mjcf;

/// Observation size: x, y, vx, vy.
pub const OBS_DIM: usize = hdmi_shared::sim::OBS_DIM;
/// Action size: one motor per axis.
pub const ACT_DIM: usize = hdmi_shared::sim::ACT_DIM;
/// D4RL clips qvel element-wise to this before each step.
pub const MAX_SPEED: f64 = 5.0;

/// A map compiled once, shared by every env of it (MuJoCo models are read-only while stepping).
#[derive(Clone)]
pub struct CompiledMaze {
    /// The map.
    pub maze: Arc<Maze>,
    /// Its MuJoCo model.
    pub model: Arc<MjModel>,
}

impl CompiledMaze {
    /// Generates the MJCF of `maze` and compiles it.
    pub fn new(maze: Maze) -> Result<Self> {
        let xml = mjcf::maze_xml(&maze.name, &maze.grid);
        let model = MjModel::from_xml_string(&xml)
            .map_err(|e| Error::Model { map: maze.name.clone(), message: e.to_string() })?;
        Ok(Self { maze: Arc::new(maze), model: Arc::new(model) })
    }

    /// Looks a map up by name and compiles it.
    pub fn by_name(name: &str) -> Result<Self> {
        Self::new(Maze::by_name(name)?)
    }
}

/// ChaCha8 seeded with `seed` on stream `stream`: one seed feeds several independent generators
/// (env `i` of a vector env, a policy's action noise, the controller's jitter).
pub fn seeded_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// What one step returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The new observation.
    pub obs: [f64; OBS_DIM],
    /// Reward of the new observation against the target.
    pub reward: f64,
    /// The episode reached the map's time limit with this step.
    pub truncated: bool,
}

/// One environment: MuJoCo state, target, episode clock and its own seeded RNG.
pub struct Maze2dEnv {
    maze: Arc<Maze>,
    data: MjData<Arc<MjModel>>,
    target: [f64; 2],
    elapsed: usize,
    rng: ChaCha8Rng,
    velocity_noise: Normal<f64>,
}

impl Maze2dEnv {
    /// A fresh env seeded with `seed`, already reset.
    pub fn new(compiled: &CompiledMaze, seed: u64) -> Self {
        Self::with_rng(compiled, ChaCha8Rng::seed_from_u64(seed))
    }

    /// A fresh env drawing from `rng`, already reset.
    pub fn with_rng(compiled: &CompiledMaze, rng: ChaCha8Rng) -> Self {
        let mut env = Self {
            maze: compiled.maze.clone(),
            data: MjData::new(compiled.model.clone()),
            target: compiled.maze.goal_xy(),
            elapsed: 0,
            rng,
            velocity_noise: Normal::new(0.0, 0.1).expect("a positive standard deviation"),
        };
        env.reset();
        env
    }

    /// The map.
    pub fn maze(&self) -> &Maze {
        &self.maze
    }

    /// The current target.
    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    /// Steps taken since the last reset.
    pub fn elapsed(&self) -> usize {
        self.elapsed
    }

    /// The env's RNG (the dataset generator draws its action noise from it).
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// D4RL `reset_model`: random reset cell + U(±0.1) position, N(0, 0.1²) velocity.
    pub fn reset(&mut self) -> [f64; OBS_DIM] {
        let cells = &self.maze.reset_cells;
        let (r, c) = cells[self.rng.random_range(0..cells.len())];
        let qpos = [
            r as f64 + self.rng.random_range(-0.1..0.1),
            c as f64 + self.rng.random_range(-0.1..0.1),
        ];
        let qvel =
            [self.velocity_noise.sample(&mut self.rng), self.velocity_noise.sample(&mut self.rng)];
        self.data.reset();
        self.set_state(qpos, qvel);
        self.elapsed = 0;
        self.obs()
    }

    /// Puts the ball at `qpos` with velocity `qvel`.
    pub fn set_state(&mut self, qpos: [f64; 2], qvel: [f64; 2]) {
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
    }

    /// Sets the target; `None` draws D4RL's random target (a free cell + U(±0.1)).
    pub fn set_target(&mut self, target: Option<[f64; 2]>) {
        self.target = match target {
            Some(t) => t,
            None => {
                let cells = &self.maze.target_cells;
                let cell = cells[self.rng.random_range(0..cells.len())];
                self.jittered(cell)
            }
        };
    }

    /// `cell` + U(±0.1) per axis, drawn from the env's RNG (D4RL's random-target rule).
    pub fn jittered(&mut self, (r, c): (usize, usize)) -> [f64; 2] {
        [r as f64 + self.rng.random_range(-0.1..0.1), c as f64 + self.rng.random_range(-0.1..0.1)]
    }

    /// The current observation `[x, y, vx, vy]`.
    #[inline]
    pub fn obs(&self) -> [f64; OBS_DIM] {
        let (q, v) = (self.data.qpos(), self.data.qvel());
        [q[0], q[1], v[0], v[1]]
    }

    /// The ball's position.
    #[inline]
    pub fn position(&self) -> [f64; 2] {
        let q = self.data.qpos();
        [q[0], q[1]]
    }

    /// D4RL `MazeEnv.step`: clip action, clip velocity, one `mj_step`, reward on the new observation.
    #[inline]
    pub fn step(&mut self, action: [f64; ACT_DIM]) -> Step {
        let ctrl = [action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0)];
        for v in self.data.qvel_mut() {
            *v = v.clamp(-MAX_SPEED, MAX_SPEED);
        }
        self.data.ctrl_mut().copy_from_slice(&ctrl);
        self.data.step();
        self.elapsed += 1;
        let obs = self.obs();
        let reward = self.maze.reward.reward([obs[0], obs[1]], self.target);
        Step { obs, reward, truncated: self.elapsed >= self.maze.time_limit }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_map_compiles_with_two_slide_joints() {
        for maze in Maze::all() {
            let compiled = CompiledMaze::new(maze).unwrap();
            let m = compiled.model.ffi();
            assert_eq!((m.nq, m.nv, m.nu), (2, 2, 2));
            assert_eq!(m.opt.timestep, 0.01);
        }
    }

    #[test]
    fn particle_mass_comes_from_density() {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        // body 1 is the particle: 1000 · 4/3 · π · 0.1³.
        let mass = unsafe { *compiled.model.ffi().body_mass.add(1) };
        assert!((mass - 4.0 / 3.0 * std::f64::consts::PI).abs() < 1e-9, "{mass}");
    }

    #[test]
    fn velocity_is_clipped_before_the_step() {
        let compiled = CompiledMaze::by_name("maze2d-open").unwrap();
        let mut env = Maze2dEnv::new(&compiled, 0);
        env.set_state([2.0, 3.0], [50.0, -50.0]);
        let s = env.step([0.0, 0.0]);
        // Free motion with damping 1 over 0.01 s from |v| = 5 changes v by well under 1%.
        assert!(s.obs[2] <= MAX_SPEED && s.obs[2] > 4.9, "{:?}", s.obs);
        assert!(s.obs[3] >= -MAX_SPEED && s.obs[3] < -4.9, "{:?}", s.obs);
        let moved = [s.obs[0] - 2.0, s.obs[1] - 3.0];
        assert!((moved[0] - 0.05).abs() < 1e-3 && (moved[1] + 0.05).abs() < 1e-3, "{moved:?}");
    }

    #[test]
    fn reward_is_paid_on_the_new_observation() {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        let mut env = Maze2dEnv::new(&compiled, 0);
        // Start 0.52 from the goal (1, 1) in the free cell (1, 2), moving toward it at 5 units/s:
        // after one step it is inside the 0.5 disc, so the new observation earns the reward.
        env.set_state([1.0, 1.52], [0.0, -5.0]);
        assert_eq!(env.step([0.0, 0.0]).reward, 1.0);
        env.set_state([1.0, 1.48], [0.0, 5.0]);
        assert_eq!(env.step([0.0, 0.0]).reward, 0.0);
    }

    #[test]
    fn time_limit_truncates_and_reset_restarts_the_clock() {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        let mut env = Maze2dEnv::new(&compiled, 1);
        for t in 1..=300 {
            let s = env.step([0.3, -0.2]);
            assert_eq!(s.truncated, t == 300, "step {t}");
        }
        env.reset();
        assert_eq!(env.elapsed(), 0);
        assert!(!env.step([0.0, 0.0]).truncated);
    }

    #[test]
    fn reset_distribution_matches_d4rl() {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        let mut env = Maze2dEnv::new(&compiled, 7);
        let n = 20_000;
        let cells = &compiled.maze.reset_cells;
        let mut counts = vec![0usize; cells.len()];
        let (mut sum_v, mut sum_v2) = (0.0, 0.0);
        for _ in 0..n {
            let o = env.reset();
            let cell = (o[0].round() as usize, o[1].round() as usize);
            let i = cells.iter().position(|&c| c == cell).expect("reset lands in a reset cell");
            counts[i] += 1;
            assert!((o[0] - cell.0 as f64).abs() < 0.1 && (o[1] - cell.1 as f64).abs() < 0.1);
            sum_v += o[2] + o[3];
            sum_v2 += o[2] * o[2] + o[3] * o[3];
        }
        // Uniform over the 7 cells (goal cell included): each within 5 standard errors of n/7.
        let p = 1.0 / cells.len() as f64;
        let se = (n as f64 * p * (1.0 - p)).sqrt();
        for c in &counts {
            assert!((*c as f64 - n as f64 * p).abs() < 5.0 * se, "{counts:?}");
        }
        let mean = sum_v / (2 * n) as f64;
        let std = (sum_v2 / (2 * n) as f64 - mean * mean).sqrt();
        assert!(mean.abs() < 0.005 && (std - 0.1).abs() < 0.005, "velocity mean {mean}, std {std}");
    }

    #[test]
    fn same_seed_same_trajectory() {
        let compiled = CompiledMaze::by_name("maze2d-medium").unwrap();
        let run = |seed| {
            let mut env = Maze2dEnv::new(&compiled, seed);
            (0..50).map(|i| env.step([(i as f64 * 0.1).sin(), 0.5]).obs).collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }
}
