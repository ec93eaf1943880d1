//! Maze2D dataset generation, as D4RL's `generate_maze2d_datasets.py --noisy` (reference/maze2d.md
//! §5.1), written in the D4RL layout.
//!
//! One continuous stream: the env is reset once; the waypoint controller steers to a random target;
//! when it reports the target solved, or the time limit passes, the row is flagged in `timeouts` and
//! a new random target is drawn — the physics is never reset again. Actions get N(0, σ²) noise
//! (σ = 0.5) and are clipped. Rewards are relabelled afterwards against the map's **fixed goal**, on
//! each row's own observation (D4RL's relabel script), so they are shifted one step from the env's
//! reward-on-next-observation. `terminals` are all false.
//!
//! On tiled maps (DESIGN.md §4) random targets are restricted to the tile the ball is in and its
//! neighbours ("the current tile or the next", read as either neighbour so the data covers every
//! tile), so on three or more tiles no episode spans the whole map (on two, the tile and its
//! neighbour are the whole map).
//!
//! D4RL's script has a quirk: after a target switch the next row repeats the previous observation
//! (its `infos/qpos` is right). [`GeneratorConfig::stale_obs_quirk`] reproduces it; it is off by
//! default because it makes one false transition per episode.

use hdmi_shared::{D4rlDataset, Rows};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::controller::WaypointController;
use crate::env::{ACT_DIM, CompiledMaze, Maze2dEnv, OBS_DIM};
use crate::error::{Error, Result};

/// How to generate a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct GeneratorConfig {
    /// Rows to generate (D4RL: 1e6).
    pub steps: usize,
    /// Seed of the env (resets, targets, action noise) and of the controller's waypoint jitter.
    pub seed: u64,
    /// Standard deviation of the Gaussian action noise (D4RL v1: 0.5).
    pub action_noise: f64,
    /// Reproduce D4RL's stale observation after each target switch.
    pub stale_obs_quirk: bool,
}

impl Default for GeneratorConfig {
    fn default() -> Self {
        Self { steps: 1_000_000, seed: 0, action_noise: 0.5, stale_obs_quirk: false }
    }
}

impl GeneratorConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 {
            return Err(Error::InvalidArgument {
                field: "steps",
                problem: "must be at least 1".into(),
            });
        }
        if !(self.action_noise >= 0.0 && self.action_noise.is_finite()) {
            return Err(Error::InvalidArgument {
                field: "action_noise",
                problem: format!("{} is not a finite standard deviation ≥ 0", self.action_noise),
            });
        }
        Ok(())
    }
}

/// How often [`generate`] calls its progress callback, in rows.
pub const PROGRESS_EVERY: usize = 10_000;

/// Draws the next data-collection target: D4RL's random target on single-tile maps; on tiled maps
/// a random free cell of the ball's tile or a neighbouring one, + U(±0.1).
pub fn next_target(env: &mut Maze2dEnv) {
    let maze = env.maze();
    if maze.tiles() == 1 {
        env.set_target(None);
        return;
    }
    let pos = env.position();
    let col = pos[1].round().clamp(0.0, (maze.grid.cols() - 1) as f64) as usize;
    let tile = maze.tile_of_col(col);
    let cells = maze.cells_in_tiles(tile.saturating_sub(1), (tile + 1).min(maze.tiles() - 1));
    let cell = cells[env.rng().random_range(0..cells.len())];
    let target = env.jittered(cell);
    env.set_target(Some(target));
}

/// Generates a dataset on `compiled`, calling `progress(rows_done)` every [`PROGRESS_EVERY`] rows.
pub fn generate(
    compiled: &CompiledMaze,
    cfg: &GeneratorConfig,
    mut progress: impl FnMut(usize),
) -> Result<D4rlDataset> {
    cfg.validate()?;
    let maze = compiled.maze.clone();
    let n = cfg.steps;
    let mut env = Maze2dEnv::new(compiled, cfg.seed);
    let mut jitter_rng = crate::env::seeded_rng(cfg.seed, 1);
    let noise = Normal::new(0.0, cfg.action_noise).expect("checked above");
    let mut controller = WaypointController::new(&maze.grid);

    let mut data = D4rlDataset {
        observations: Rows::with_capacity(OBS_DIM, n),
        actions: Rows::with_capacity(ACT_DIM, n),
        rewards: Vec::with_capacity(n),
        terminals: vec![false; n],
        timeouts: Some(Vec::with_capacity(n)),
        goals: Some(Rows::with_capacity(2, n)),
        qpos: Some(Rows::with_capacity(2, n)),
        qvel: Some(Rows::with_capacity(2, n)),
        ..Default::default()
    };
    let (Some(timeouts), Some(goals), Some(qpos), Some(qvel)) =
        (data.timeouts.as_mut(), data.goals.as_mut(), data.qpos.as_mut(), data.qvel.as_mut())
    else {
        unreachable!("all four are Some above")
    };

    // D4RL: set_target() then reset(), once.
    next_target(&mut env);
    let mut obs = env.reset();
    let mut ts = 0;
    for t in 0..n {
        let target = env.target();
        let (mut action, solved) =
            controller.action([obs[0], obs[1]], [obs[2], obs[3]], target, &mut jitter_rng);
        for a in &mut action {
            *a = (*a + noise.sample(env.rng())).clamp(-1.0, 1.0);
        }
        let done = solved || ts >= maze.time_limit;
        let state = env.obs();
        data.observations.push(&obs.map(|x| x as f32));
        data.actions.push(&action.map(|x| x as f32));
        timeouts.push(done);
        goals.push(&target.map(|x| x as f32));
        qpos.push(&[state[0] as f32, state[1] as f32]);
        qvel.push(&[state[2] as f32, state[3] as f32]);

        let next = env.step(action).obs;
        ts += 1;
        if done {
            next_target(&mut env);
            ts = 0;
            if !cfg.stale_obs_quirk {
                obs = next;
            }
        } else {
            obs = next;
        }
        if (t + 1) % PROGRESS_EVERY == 0 {
            progress(t + 1);
        }
    }
    progress(n);

    // D4RL relabel_maze2d_rewards: reward of each row's own observation against the fixed goal.
    let goal = maze.goal_xy();
    data.rewards = (0..n)
        .map(|t| {
            let o = data.observations.row(t);
            maze.reward.reward([f64::from(o[0]), f64::from(o[1])], goal) as f32
        })
        .collect();
    Ok(data)
}

/// Replays the first `rows` rows of `data`: each row's stored state (`infos/qpos`, `infos/qvel`) and
/// action through one env step. Returns the `rows − 1` next states `[x, y, vx, vy]`, which for a
/// dataset of one continuous stream (ours, D4RL's) should equal the stored states of the next rows.
pub fn replay(
    compiled: &CompiledMaze,
    data: &D4rlDataset,
    rows: usize,
) -> Result<Vec<[f64; OBS_DIM]>> {
    let missing = |key: &str| {
        hdmi_shared::Error::Inconsistent(format!("replay needs `{key}` (N, 2) in the dataset"))
    };
    let qpos = data.qpos.as_ref().filter(|r| r.width == 2).ok_or_else(|| missing("infos/qpos"))?;
    let qvel = data.qvel.as_ref().filter(|r| r.width == 2).ok_or_else(|| missing("infos/qvel"))?;
    if data.actions.width != ACT_DIM {
        return Err(missing("actions").into());
    }
    let rows = rows.min(data.len());
    let mut env = Maze2dEnv::new(compiled, 0);
    let f = |r: &[f32]| [f64::from(r[0]), f64::from(r[1])];
    Ok((0..rows.saturating_sub(1))
        .map(|t| {
            env.set_state(f(qpos.row(t)), f(qvel.row(t)));
            env.step(f(data.actions.row(t))).obs
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maps::RewardKind;
    use hdmi_shared::Segmentation;

    fn umaze(steps: usize) -> (CompiledMaze, D4rlDataset) {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        let cfg = GeneratorConfig { steps, seed: 3, ..Default::default() };
        let data = generate(&compiled, &cfg, |_| {}).unwrap();
        (compiled, data)
    }

    #[test]
    fn shapes_and_flags() {
        let (_, d) = umaze(20_000);
        d.check_consistent().unwrap();
        assert_eq!((d.len(), d.observations.width, d.actions.width), (20_000, 4, 2));
        assert!(d.terminals.iter().all(|&t| !t));
        assert!(d.actions.data.iter().all(|a| (-1.0..=1.0).contains(a)));
        // D4RL umaze-v1 has 12,459 timeouts per 1M rows (≈ 80 rows per episode); ours is close.
        let episodes = d.timeouts.as_ref().unwrap().iter().filter(|&&t| t).count();
        let per_million = episodes * 50;
        assert!((8_000..18_000).contains(&per_million), "{per_million} episodes per 1M rows");
    }

    #[test]
    fn rewards_are_relabelled_against_the_fixed_goal_on_the_current_row() {
        let (compiled, d) = umaze(5_000);
        let goal = compiled.maze.goal_xy();
        for t in 0..d.len() {
            let o = d.observations.row(t);
            let expected = RewardKind::Sparse.reward([f64::from(o[0]), f64::from(o[1])], goal);
            assert_eq!(d.rewards[t], expected as f32, "row {t}");
        }
        assert!(d.rewards.contains(&1.0));
    }

    #[test]
    fn episodes_end_at_the_target_or_the_time_limit() {
        let (compiled, d) = umaze(30_000);
        let goals = d.goals.as_ref().unwrap();
        for ep in d.episodes(Segmentation::Flags) {
            // The goal is constant within an episode…
            let g = goals.row(ep.start);
            assert!((ep.start..ep.end).all(|t| goals.row(t) == g));
            // …and an episode ends by solving it (the controller's rule: within 0.1 of the goal's
            // cell), or after the time limit (limit + 1 rows).
            let last = d.observations.row(ep.end - 1);
            let dist = ((last[0] - g[0].round()).powi(2) + (last[1] - g[1].round()).powi(2)).sqrt();
            if ep.ended_by == hdmi_shared::EpisodeEnd::Timeout
                && ep.len() <= compiled.maze.time_limit
            {
                assert!(dist < 0.1, "episode {ep:?} ended {dist} from its goal cell");
            }
            assert!(ep.len() <= compiled.maze.time_limit + 1);
        }
    }

    #[test]
    fn obs_equal_qpos_qvel_without_the_quirk() {
        let (_, d) = umaze(3_000);
        let (qpos, qvel) = (d.qpos.as_ref().unwrap(), d.qvel.as_ref().unwrap());
        for t in 0..d.len() {
            let o = d.observations.row(t);
            assert_eq!(&o[..2], qpos.row(t));
            assert_eq!(&o[2..], qvel.row(t));
        }
    }

    #[test]
    fn tiled_targets_stay_near_the_ball() {
        let compiled = CompiledMaze::by_name("maze2d-umaze-3").unwrap();
        let cfg = GeneratorConfig { steps: 40_000, seed: 1, ..Default::default() };
        let d = generate(&compiled, &cfg, |_| {}).unwrap();
        let maze = &compiled.maze;
        let goals = d.goals.as_ref().unwrap();
        let mut tiles_seen = std::collections::BTreeSet::new();
        for ep in d.episodes(Segmentation::Flags) {
            let start_tile = maze.tile_of_col(d.observations.row(ep.start)[1].round() as usize);
            let goal_tile = maze.tile_of_col(goals.row(ep.start)[1].round() as usize);
            assert!(
                start_tile.abs_diff(goal_tile) <= 1,
                "{ep:?}: tile {start_tile} -> {goal_tile}"
            );
            tiles_seen.insert(goal_tile);
        }
        assert_eq!(tiles_seen.len(), 3, "the data reaches every tile");
    }

    #[test]
    fn bad_settings_are_refused() {
        let compiled = CompiledMaze::by_name("maze2d-open").unwrap();
        let zero = GeneratorConfig { steps: 0, ..Default::default() };
        assert!(generate(&compiled, &zero, |_| {}).unwrap_err().to_string().contains("steps"));
        let nan = GeneratorConfig { steps: 10, action_noise: f64::NAN, ..Default::default() };
        assert!(
            generate(&compiled, &nan, |_| {}).unwrap_err().to_string().contains("action_noise")
        );
    }
}
