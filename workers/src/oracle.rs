//! The oracle planner of the reference rows (issue 23 §3): instead of HDMI's two learned levels,
//! the shortest path over the maze's free cells, laid out in env time and fed to the same action
//! rule as the row it stands beside: what the rule makes of a route that is always right. It is no
//! ceiling in time: it walks at one speed, and a learned plan that runs faster down a corridor
//! scores more (BENCHMARKS.md, the reference rows).
//!
//! Every step it searches the grid (breadth-first, four neighbours) from the agent's cell to the
//! goal's, runs a polyline from the agent through the geometric centres of the cells on the way to
//! the goal, and walks it at a constant speed, one state per env step: state k is the point
//! `k · speed · dt` along the polyline, its velocity `speed` along it (at rest once the polyline
//! ends). The action rule then reads that plan as it reads the trajectory diffuser's: the
//! inverse dynamics aims at the state `gap` env steps on, the tracking rule at the next one, the
//! waypoint rule at the first one `lookahead` away.

use std::collections::VecDeque;

use tch::Device;

use crate::error::{Result, invalid};
use crate::models::InverseDynamics;
use crate::normalizer::Normalizer;
use crate::planner::{
    ActionRule, HdmiPlannerConfig, MAX_PLAN_STEPS, Policy, Trace, follow, inverse_actions,
    lookahead_index,
};
use crate::train::{InverseLearner, Loaded};

/// Seconds of simulated time per Maze2D env step (frame skip 1 × MuJoCo's 0.01 s timestep;
/// reference/maze2d.md §1.3).
pub const MAZE2D_DT: f32 = 0.01;

/// How far the geometric centre of cell (r, c) lies from its nominal location (r, c), on each
/// axis (a D4RL quirk, reference/maze2d.md §1.1: the centre is at (r − 0.2, c − 0.2)).
const CENTRE_OFFSET: f32 = 0.2;

/// A maze's free cells, from D4RL's character rows (`#` a wall; `O`, space, `0` and `G` free).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MazeCells {
    rows: usize,
    cols: usize,
    free: Vec<bool>,
}

impl MazeCells {
    /// Parses the rows; errors name the offending row or character.
    pub fn parse(lines: &[String]) -> Result<Self> {
        let rows = lines.len();
        let cols = lines.first().map_or(0, |l| l.chars().count());
        if rows == 0 || cols == 0 {
            return Err(invalid("maze", "has no cells"));
        }
        let mut free = Vec::with_capacity(rows * cols);
        for (r, line) in lines.iter().enumerate() {
            if line.chars().count() != cols {
                let why = format!("row {r} has {} cells, row 0 has {cols}", line.chars().count());
                return Err(invalid("maze", why));
            }
            for (c, ch) in line.chars().enumerate() {
                free.push(match ch {
                    '#' => false,
                    'O' | ' ' | '0' | 'G' => true,
                    other => return Err(invalid("maze", format!("cell ({r}, {c}) is '{other}'"))),
                });
            }
        }
        Ok(Self { rows, cols, free })
    }

    fn is_free(&self, (r, c): (i64, i64)) -> bool {
        r >= 0
            && c >= 0
            && (r as usize) < self.rows
            && (c as usize) < self.cols
            && self.free[r as usize * self.cols + c as usize]
    }

    /// The cell a position lies in (its geometric extent), or the free cell whose centre is
    /// nearest when that one is a wall (a ball touching a wall can round into it).
    pub fn cell_of(&self, p: [f32; 2]) -> Option<(i64, i64)> {
        let cell = |x: f32| (x + CENTRE_OFFSET).round() as i64;
        let (r, c) = (cell(p[0]), cell(p[1]));
        if self.is_free((r, c)) {
            return Some((r, c));
        }
        let around = (-1..=1).flat_map(|dr| (-1..=1).map(move |dc| (r + dr, c + dc)));
        around.filter(|&q| self.is_free(q)).min_by(|&a, &b| {
            let d = |q: (i64, i64)| {
                let m = centre(q);
                (m[0] - p[0]).hypot(m[1] - p[1])
            };
            d(a).total_cmp(&d(b))
        })
    }

    /// A shortest path of free cells from `from` to `to`, both included (breadth-first over the
    /// four neighbours); `None` when `to` cannot be reached.
    pub fn shortest_path(&self, from: (i64, i64), to: (i64, i64)) -> Option<Vec<(i64, i64)>> {
        if !self.is_free(from) || !self.is_free(to) {
            return None;
        }
        let index = |(r, c): (i64, i64)| r as usize * self.cols + c as usize;
        let mut parent: Vec<Option<(i64, i64)>> = vec![None; self.free.len()];
        parent[index(from)] = Some(from);
        let mut queue = VecDeque::from([from]);
        while let Some(q) = queue.pop_front() {
            if q == to {
                let mut path = vec![to];
                let mut at = to;
                while at != from {
                    at = parent[index(at)].expect("every queued cell has a parent");
                    path.push(at);
                }
                path.reverse();
                return Some(path);
            }
            for (dr, dc) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                let n = (q.0 + dr, q.1 + dc);
                if self.is_free(n) && parent[index(n)].is_none() {
                    parent[index(n)] = Some(q);
                    queue.push_back(n);
                }
            }
        }
        None
    }

    /// The oracle's route from `from` to `to` as a polyline: `from`, the centres of the cells
    /// between their cells on a shortest path, `to`. The straight segment when either lies off
    /// the free cells or the goal cannot be reached.
    pub fn route(&self, from: [f32; 2], to: [f32; 2]) -> Vec<[f32; 2]> {
        let path = match (self.cell_of(from), self.cell_of(to)) {
            (Some(a), Some(b)) => self.shortest_path(a, b).unwrap_or_default(),
            _ => Vec::new(),
        };
        let between = path.len().saturating_sub(2);
        let mut route = vec![from];
        route.extend(path.into_iter().skip(1).take(between).map(centre));
        route.push(to);
        route
    }
}

/// The geometric centre of cell `(r, c)`.
fn centre((r, c): (i64, i64)) -> [f32; 2] {
    [r as f32 - CENTRE_OFFSET, c as f32 - CENTRE_OFFSET]
}

/// The polyline `route` walked at `speed` (units per second), one Maze2D state (position,
/// velocity) per env step from its start: `steps + 1` states, those past its end at its end at
/// rest.
pub fn walk(route: &[[f32; 2]], speed: f32, steps: usize) -> Vec<f32> {
    let ds = speed * MAZE2D_DT;
    let mut plan = Vec::with_capacity((steps + 1) * 4);
    let (mut leg, mut along) = (0usize, 0f32);
    for k in 0..=steps {
        let mut travel = if k == 0 { 0.0 } else { ds };
        // Move `travel` on from where state k − 1 stood.
        while let Some((a, b)) = route.get(leg).zip(route.get(leg + 1)) {
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if along + travel <= len {
                along += travel;
                break;
            }
            travel -= len - along;
            leg += 1;
            along = 0.0;
        }
        match route.get(leg).zip(route.get(leg + 1)) {
            Some((a, b)) => {
                let len = (b[0] - a[0]).hypot(b[1] - a[1]).max(f32::EPSILON);
                let (ux, uy) = ((b[0] - a[0]) / len, (b[1] - a[1]) / len);
                plan.extend([a[0] + ux * along, a[1] + uy * along, speed * ux, speed * uy]);
            }
            None => {
                let end = route.last().copied().unwrap_or_default();
                plan.extend([end[0], end[1], 0.0, 0.0]);
            }
        }
    }
    plan
}

/// The inverse dynamics of the rule `inverse_dynamics`, with its normalizers and reach.
struct Inverse {
    net: InverseDynamics,
    states: Normalizer,
    actions: Normalizer,
    gap: usize,
    device: Device,
}

/// The oracle planner (see the module docs). It reads from the HDMI planner's knobs the action
/// rule, `lookahead`, `subgoal_radius`, `hold_goal` and `oracle_speed`.
pub struct OraclePlanner {
    cfg: HdmiPlannerConfig,
    maze: MazeCells,
    inverse: Option<Inverse>,
    goals: Vec<[f32; 2]>,
    holding: Vec<bool>,
}

impl OraclePlanner {
    /// The oracle over `maze`; `inverse` is the inverse dynamics checkpoint, needed by (and only
    /// read by) the rule `inverse_dynamics`.
    pub fn new(
        cfg: HdmiPlannerConfig,
        maze: MazeCells,
        inverse: Option<Loaded<InverseLearner>>,
    ) -> Result<Self> {
        cfg.validate()?;
        let inverse = match (cfg.action, inverse) {
            (ActionRule::InverseDynamics, None) => {
                let why = "the rule inverse_dynamics needs an inverse dynamics checkpoint";
                return Err(invalid("oracle planner", why));
            }
            (ActionRule::InverseDynamics, Some(l)) => Some(Inverse {
                device: l.model.vs.device(),
                net: l.model.nets.inverse_dynamics,
                states: l.meta.state_normalizer,
                actions: l.meta.action_normalizer,
                gap: l.meta.gap.max(1),
            }),
            (_, _) => None,
        };
        Ok(Self { cfg, maze, inverse, goals: Vec::new(), holding: Vec::new() })
    }

    /// Env steps ahead of the agent that the rule aims at (before a lookahead).
    fn reach(&self) -> usize {
        self.inverse.as_ref().map_or(1, |i| i.gap)
    }
}

impl Policy for OraclePlanner {
    fn reset(&mut self, observations: &[f32], goals: &[f32]) -> Result<()> {
        let b = observations.len() / 4;
        if goals.len() != 2 * b || observations.len() != 4 * b {
            let why = format!("{} goal values for {} observation values", goals.len(), b * 4);
            return Err(invalid("goals", why));
        }
        self.goals = goals.chunks_exact(2).map(|g| [g[0], g[1]]).collect();
        self.holding = vec![false; b];
        Ok(())
    }

    fn act(&mut self, observations: &[f32]) -> Result<Vec<f32>> {
        let b = self.goals.len();
        if observations.len() != 4 * b {
            let why = format!("{} values for {b} envs of 4", observations.len());
            return Err(invalid("observations", why));
        }
        let reach = self.reach();
        let lookahead = self.cfg.lookahead;
        let mut targets = Vec::with_capacity(4 * b);
        for (i, o) in observations.chunks_exact(4).enumerate() {
            let (p, goal) = ([o[0], o[1]], self.goals[i]);
            let near = (p[0] - goal[0]).hypot(p[1] - goal[1]) < self.cfg.subgoal_radius;
            self.holding[i] |= self.cfg.hold_goal && near;
            if self.holding[i] {
                targets.extend([goal[0], goal[1], 0.0, 0.0]);
                continue;
            }
            // Long enough for the rule's aim (and a lookahead of a few cells).
            let route = self.maze.route(p, goal);
            let length: f32 =
                route.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum();
            let steps = (length / (self.cfg.oracle_speed * MAZE2D_DT)).ceil() as usize;
            let plan = walk(&route, self.cfg.oracle_speed, steps.clamp(reach, MAX_PLAN_STEPS));
            let mut at = reach;
            if lookahead > 0.0 {
                at = lookahead_index(&plan, 4, at, p, lookahead, |x| [x[0], x[1]]);
            }
            targets.extend_from_slice(&plan[at * 4..at * 4 + 4]);
        }
        Ok(match &self.inverse {
            Some(inv) => {
                let (mut now, mut next) = (observations.to_vec(), targets);
                inv.states.normalize(&mut now);
                inv.states.normalize(&mut next);
                inverse_actions(&inv.net, &inv.actions, &now, &next, 4, inv.device)
            }
            None => follow(self.cfg.action, observations, &targets, 4),
        })
    }

    fn trace(&self, _i: usize) -> Trace {
        Trace::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn umaze() -> MazeCells {
        let rows = ["#####", "#GOO#", "###O#", "#OOO#", "#####"];
        MazeCells::parse(&rows.map(String::from)).unwrap()
    }

    #[test]
    fn the_shortest_path_goes_round_the_wall() {
        let path = umaze().shortest_path((3, 1), (1, 1)).unwrap();
        assert_eq!(path, vec![(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]);
        assert_eq!(umaze().shortest_path((3, 1), (0, 0)), None, "a wall is no goal");
    }

    #[test]
    fn a_position_lies_in_the_cell_whose_geometric_extent_holds_it() {
        let m = umaze();
        // Cell (1, 1) spans [0.3, 1.3) on each axis: 1.25 is in it, 1.35 in the next one.
        assert_eq!(m.cell_of([1.25, 1.25]), Some((1, 1)));
        assert_eq!(m.cell_of([1.25, 1.35]), Some((1, 2)));
        // (2.0, 1.0) rounds into the wall (2, 1); the nearest free centre is (3, 1)'s.
        assert_eq!(m.cell_of([2.0, 1.0]), Some((3, 1)));
    }

    #[test]
    fn the_route_runs_through_the_centres_between_start_and_goal() {
        let route = umaze().route([3.0, 1.0], [1.0, 1.0]);
        let centres: Vec<[f32; 2]> =
            [(3, 2), (3, 3), (2, 3), (1, 3), (1, 2)].into_iter().map(centre).collect();
        assert_eq!(route[0], [3.0, 1.0]);
        assert_eq!(&route[1..6], &centres[..]);
        assert_eq!(route[6], [1.0, 1.0]);
    }

    #[test]
    fn a_walk_moves_speed_times_dt_per_step_round_corners_and_rests_at_the_end() {
        // An L of legs 0.05 and 0.05 at 1 unit/s: 0.01 per step, so 10 steps to the end.
        let route = [[0.0, 0.0], [0.05, 0.0], [0.05, 0.05]];
        let plan = walk(&route, 1.0, 12);
        let state = |k: usize| &plan[k * 4..k * 4 + 4];
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(state(0), &[0.0, 0.0, 1.0, 0.0]));
        assert!(close(state(3), &[0.03, 0.0, 1.0, 0.0]));
        assert!(close(state(7), &[0.05, 0.02, 0.0, 1.0]), "{:?}", state(7));
        assert!(close(state(11), &[0.05, 0.05, 0.0, 0.0]), "{:?}", state(11));
        assert_eq!(plan.len(), 13 * 4);
    }

    #[test]
    fn bad_rows_are_refused_naming_the_cell() {
        let err = MazeCells::parse(&["#X#".to_owned()]).unwrap_err().to_string();
        assert!(err.contains("(0, 1)") && err.contains('X'), "{err}");
        let err = MazeCells::parse(&["###".to_owned(), "##".to_owned()]).unwrap_err().to_string();
        assert!(err.contains("row 1"), "{err}");
    }
}
