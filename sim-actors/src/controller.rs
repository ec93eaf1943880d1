//! D4RL's waypoint controller (reference/maze2d.md §4): Q-iteration over the grid gives a path of
//! cells, jittered waypoints along it, and a PD law (gains 10 and −1) tracks them.
//!
//! Two limits are raised for the long tiled maps, without changing anything on D4RL's maps: the
//! Q-iteration runs max(50, free cells) sweeps (50 sweeps only reach cells ≤ 49 moves from the
//! target; D4RL's largest map has 46 free cells) and the rollout takes at most max(100, 2 × free
//! cells) steps (D4RL: 100).

use rand::Rng;

use crate::maps::{Cell, Grid};

/// Proportional gain on the position error.
pub const P_GAIN: f64 = 10.0;
/// Gain on the velocity (negative: damping).
pub const D_GAIN: f64 = -1.0;
/// Distance under which a waypoint or the target counts as reached.
pub const SOLVE_THRESH: f64 = 0.1;
/// Per-step displacement under which the ball counts as stopped.
pub const VEL_THRESH: f64 = 0.1;

/// Grid moves in D4RL's index order: NOOP, UP, DOWN, LEFT, RIGHT as (Δrow, Δcol).
const MOVES: [(i64, i64); 5] = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)];
/// Q-iteration discount.
const DISCOUNT: f64 = 0.99;

/// Python's `round` (ties to even) to a grid cell.
fn gridify(p: [f64; 2]) -> (i64, i64) {
    (p[0].round_ties_even() as i64, p[1].round_ties_even() as i64)
}

/// Plans over `grid` with Q-iteration and tracks the resulting waypoints.
#[derive(Clone, Debug)]
pub struct WaypointController {
    grid: Grid,
    sweeps: usize,
    max_rollout: usize,
    /// The target cell the current waypoints lead to; `None` before the first plan.
    target: Option<(i64, i64)>,
    waypoints: Vec<[f64; 2]>,
    waypoint_idx: usize,
    prev_location: [f64; 2],
}

impl WaypointController {
    /// A controller for `grid` with no plan yet.
    pub fn new(grid: &Grid) -> Self {
        let free = grid.cells().filter(|c| c.2.is_free()).count();
        Self {
            grid: grid.clone(),
            sweeps: free.max(50),
            max_rollout: (2 * free).max(100),
            target: None,
            waypoints: Vec::new(),
            waypoint_idx: 0,
            prev_location: [0.0; 2],
        }
    }

    /// The waypoints of the current plan.
    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    /// D4RL `get_action`: the action toward the current waypoint and whether the target is solved
    /// (within 0.1 and moving less than 0.1 per step). `rng` draws the waypoint jitter of a re-plan.
    pub fn action(
        &mut self,
        pos: [f64; 2],
        vel: [f64; 2],
        target: [f64; 2],
        rng: &mut impl Rng,
    ) -> ([f64; 2], bool) {
        let target_cell = gridify(target);
        if self.target != Some(target_cell) {
            self.plan(pos, target_cell, rng);
        }
        let stored = self.target.expect("planned above");
        let stored = [stored.0 as f64, stored.1 as f64];
        let dist = norm([pos[0] - stored[0], pos[1] - stored[1]]);
        let disp = norm([self.prev_location[0] - pos[0], self.prev_location[1] - pos[1]]);
        let not_solved = dist >= SOLVE_THRESH || disp >= VEL_THRESH;

        let aim = if not_solved { self.waypoints[self.waypoint_idx] } else { stored };
        let mut action = [
            P_GAIN * (aim[0] - pos[0]) + D_GAIN * vel[0],
            P_GAIN * (aim[1] - pos[1]) + D_GAIN * vel[1],
        ];
        let to_aim = norm([pos[0] - aim[0], pos[1] - aim[1]]);
        // D4RL would index past the end if a rollout stopped short of the target; we stay on the
        // last waypoint instead.
        if not_solved
            && to_aim < SOLVE_THRESH
            && disp < VEL_THRESH
            && self.waypoint_idx + 1 < self.waypoints.len()
        {
            self.waypoint_idx += 1;
        }
        self.prev_location = pos;
        for a in &mut action {
            *a = a.clamp(-1.0, 1.0);
        }
        (action, !not_solved)
    }

    /// D4RL `_new_target`: Q-iteration toward `target`, then a greedy rollout from the start cell.
    fn plan(&mut self, start: [f64; 2], target: (i64, i64), rng: &mut impl Rng) {
        let q = self.q_values(target);
        let (rows, cols) = (self.grid.rows() as i64, self.grid.cols() as i64);
        let index = |(r, c): (i64, i64)| (r * cols + c) as usize;
        let start_cell = gridify(start);
        let in_bounds = |(r, c): (i64, i64)| r >= 0 && c >= 0 && r < rows && c < cols;

        let mut waypoints = Vec::new();
        let mut s = start_cell;
        if in_bounds(s) {
            for _ in 0..self.max_rollout {
                let qs = &q[index(s) * MOVES.len()..(index(s) + 1) * MOVES.len()];
                // numpy argmax: the first maximum wins ties.
                let a = (0..MOVES.len()).fold(0, |best, a| if qs[a] > qs[best] { a } else { best });
                s = self.next_cell(s, a);
                let mut waypoint = [s.0 as f64, s.1 as f64];
                if s != target {
                    // Jitter toward the true cell centre, which lies 0.2 below the nominal one.
                    waypoint[0] -= rng.random::<f64>() * 0.2;
                    waypoint[1] -= rng.random::<f64>() * 0.2;
                }
                waypoints.push(waypoint);
                if s == target {
                    break;
                }
            }
        }
        if waypoints.is_empty() {
            waypoints.push([target.0 as f64, target.1 as f64]);
        }
        self.waypoints = waypoints;
        self.waypoint_idx = 0;
        self.prev_location = [start_cell.0 as f64, start_cell.1 as f64];
        self.target = Some(target);
    }

    /// Deterministic grid step: a move into a wall or off the grid stays put.
    fn next_cell(&self, (r, c): (i64, i64), a: usize) -> (i64, i64) {
        let (dr, dc) = MOVES[a];
        let next = (r + dr, c + dc);
        if self.grid.get(next.0, next.1) == Cell::Wall { (r, c) } else { next }
    }

    /// Q(s, a) for every cell (row-major) and move: `sweeps` rounds of Q ← R + γ·max_a' Q(s', a'),
    /// R(s) = 1 at the target cell. Walls are states too (a rounded position can name one).
    fn q_values(&self, target: (i64, i64)) -> Vec<f64> {
        let (rows, cols) = (self.grid.rows() as i64, self.grid.cols() as i64);
        let n = (rows * cols) as usize;
        let mut next = vec![0usize; n * MOVES.len()];
        for r in 0..rows {
            for c in 0..cols {
                for (a, _) in MOVES.iter().enumerate() {
                    let (nr, nc) = self.next_cell((r, c), a);
                    next[(r * cols + c) as usize * MOVES.len() + a] = (nr * cols + nc) as usize;
                }
            }
        }
        let reward = |s: usize| if s as i64 == target.0 * cols + target.1 { 1.0 } else { 0.0 };
        let mut q = vec![0.0; n * MOVES.len()];
        let mut v = vec![0.0; n];
        for _ in 0..self.sweeps {
            for s in 0..n {
                for a in 0..MOVES.len() {
                    q[s * MOVES.len() + a] = reward(s) + DISCOUNT * v[next[s * MOVES.len() + a]];
                }
            }
            for s in 0..n {
                v[s] = q[s * MOVES.len()..(s + 1) * MOVES.len()]
                    .iter()
                    .copied()
                    .fold(f64::MIN, f64::max);
            }
        }
        q
    }
}

#[inline]
fn norm(v: [f64; 2]) -> f64 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{CompiledMaze, Maze2dEnv};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// BFS distance in grid moves between two free cells.
    fn bfs(grid: &Grid, from: (i64, i64), to: (i64, i64)) -> usize {
        let mut dist = std::collections::HashMap::from([(from, 0usize)]);
        let mut queue = std::collections::VecDeque::from([from]);
        while let Some(s) = queue.pop_front() {
            if s == to {
                return dist[&s];
            }
            for &(dr, dc) in &MOVES[1..] {
                let n = (s.0 + dr, s.1 + dc);
                if grid.get(n.0, n.1).is_free() && !dist.contains_key(&n) {
                    dist.insert(n, dist[&s] + 1);
                    queue.push_back(n);
                }
            }
        }
        usize::MAX
    }

    #[test]
    fn plans_follow_shortest_grid_paths() {
        for name in ["maze2d-umaze", "maze2d-medium", "maze2d-large", "maze2d-large-2"] {
            let maze = crate::maps::Maze::by_name(name).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            // On the tiled map, plans from the start tile to everywhere (all pairs would be slow).
            for &from in if maze.tiles() > 1 { &maze.reset_cells } else { &maze.target_cells } {
                for &to in &maze.target_cells {
                    let mut ctrl = WaypointController::new(&maze.grid);
                    let from_xy = [from.0 as f64, from.1 as f64];
                    ctrl.action(from_xy, [0.0; 2], [to.0 as f64, to.1 as f64], &mut rng);
                    let (from, to) = ((from.0 as i64, from.1 as i64), (to.0 as i64, to.1 as i64));
                    let expected = bfs(&maze.grid, from, to).max(1);
                    assert_eq!(ctrl.waypoints().len(), expected, "{name}: {from:?} -> {to:?}");
                    let last = *ctrl.waypoints().last().unwrap();
                    assert_eq!(last, [to.0 as f64, to.1 as f64]);
                }
            }
        }
    }

    #[test]
    fn waypoints_are_jittered_toward_the_true_cell_centre() {
        let maze = crate::maps::Maze::by_name("maze2d-large").unwrap();
        let mut ctrl = WaypointController::new(&maze.grid);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        ctrl.action([1.0, 1.0], [0.0; 2], [7.0, 9.0], &mut rng);
        let wps = ctrl.waypoints();
        for w in &wps[..wps.len() - 1] {
            let cell = [w[0].ceil(), w[1].ceil()];
            assert!(w[0] <= cell[0] && w[0] >= cell[0] - 0.2, "{w:?}");
            assert!(w[1] <= cell[1] && w[1] >= cell[1] - 0.2, "{w:?}");
        }
    }

    /// The bar: the noise-free controller reaches ≥ 99% of random targets within the time
    /// limit on D4RL's maps.
    #[test]
    fn noise_free_controller_reaches_random_targets() {
        for name in ["maze2d-umaze", "maze2d-medium", "maze2d-large"] {
            let compiled = CompiledMaze::by_name(name).unwrap();
            let mut env = Maze2dEnv::new(&compiled, 11);
            let mut rng = ChaCha8Rng::seed_from_u64(12);
            let trials = 200;
            let mut reached = 0;
            for _ in 0..trials {
                env.reset();
                env.set_target(None);
                let target = env.target();
                let mut ctrl = WaypointController::new(&compiled.maze.grid);
                let mut obs = env.obs();
                for _ in 0..compiled.maze.time_limit {
                    let (a, _) = ctrl.action([obs[0], obs[1]], [obs[2], obs[3]], target, &mut rng);
                    obs = env.step(a).obs;
                    if norm([obs[0] - target[0], obs[1] - target[1]]) <= 0.5 {
                        reached += 1;
                        break;
                    }
                }
            }
            assert!(reached * 100 >= trials * 99, "{name}: reached {reached}/{trials}");
        }
    }
}
