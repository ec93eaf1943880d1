//! Integration tests of the Maze2D sim through its public API.

use hdmi_sim::{CompiledMaze, Maze, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// ≥ 100k random steps on every map: the ball's centre never enters a wall cell's square.
/// (Cell (r, c) covers [r − 0.7, r + 0.3] × [c − 0.7, c + 0.3] in state coordinates.)
#[test]
fn the_ball_never_enters_a_wall_cell() {
    for maze in Maze::all().into_iter().filter(|m| m.reward == hdmi_sim::RewardKind::Sparse) {
        let compiled = CompiledMaze::new(maze).unwrap();
        let grid = &compiled.maze.grid;
        let n_envs = 64;
        let mut v = VecEnv::new(&compiled, n_envs, 42);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let steps = 100_000 / n_envs + 1;
        let mut max_speed = 0.0f32;
        for _ in 0..steps {
            // Bang-bang actions that change rarely drive the ball into walls at full speed.
            for a in v.actions.iter_mut() {
                if rng.random::<f32>() < 0.05 {
                    *a = if rng.random::<bool>() { 1.0 } else { -1.0 };
                }
            }
            v.step();
            for o in v.observations.chunks_exact(4) {
                let cell = ((o[0] + 0.7).floor() as i64, (o[1] + 0.7).floor() as i64);
                assert!(
                    grid.get(cell.0, cell.1).is_free(),
                    "{}: ball at ({}, {}) is inside wall cell {cell:?}",
                    compiled.maze.name,
                    o[0],
                    o[1]
                );
                max_speed = max_speed.max(o[2].abs()).max(o[3].abs());
            }
        }
        // The walls were hit at speed: the ball reached the velocity clip.
        assert!(max_speed > 4.0, "{}: max speed {max_speed}", compiled.maze.name);
    }
}
