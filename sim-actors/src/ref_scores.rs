//! Reference scores: REF_MIN and REF_MAX with D4RL's recipe (reference/maze2d.md §3.2), the
//! re-planning expert beside them, D4RL's published values, and ours as measured.
//!
//! - REF_MIN: a uniform-random policy, `episodes` episodes of the full time limit, target = goal.
//! - REF_MAX: the noise-free waypoint controller over the same episodes, **one controller reused for
//!   every episode** (D4RL's quirk: it plans only in the first episode, then drives straight at the
//!   goal from wherever the next episode starts).
//! - Re-planning expert: the same controller, fresh for each episode (the practical ceiling).
//!
//! A return is the undiscounted sum of the env's rewards over the full time limit.
//!
//! How ours compare (100 episodes, seed 0; table in [`MEASURED`]): on the v1 maps REF_MIN and
//! REF_MAX land within about two standard errors of D4RL's (REF_MAX is bimodal because of the quirk,
//! so its standard error is large, ±13 on U-maze to ±36 on Large), and the re-planning expert gives
//! 223 / 425 / 541 on U-maze / Medium / Large (an independent Python re-implementation: about
//! 221 / 422 / 557). D4RL's v0 values (150/250/600 steps) are matched too once resets exclude the
//! goal cell, which is what v0 did: U-maze 2.2 / 56.9 (D4RL 0.94 / 62.6), Medium 3.5 / 78.3
//! (5.77 / 85.14), Large 4.6 / 196.6 (4.83 / 191.99). `maze2d-open` (a v0 id) is the exception: its
//! published 0.01 / 20.66 are not reproduced by either semantics (ours: 8.7 / 121.8 on v1, 5.1 / 121.6
//! with v0 resets; an open room lets the controller reach the goal in ~30 of its 150 steps), so its
//! returns are normalized with our values.
//!
//! The long-horizon maps (revision 1: their goal far from the start tile, DESIGN.md §4) are
//! normalized by the random policy and the re-planning expert (see [`normalizing`]): there D4RL's
//! recipe, whose controller plans once, scores about as the random policy does.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::controller::WaypointController;
use crate::env::{CompiledMaze, Maze2dEnv, seeded_rng};
use crate::maps::Maze;

/// The two scores that normalize a return (REF_MIN: the random policy's mean return; REF_MAX:
/// D4RL's controller recipe's).
pub use hdmi_shared::score::RefScores;

/// D4RL's published values (`d4rl/pointmaze/__init__.py`; v1 ids, `maze2d-open` is v0).
pub fn published(name: &str) -> Option<RefScores> {
    let (min, max) = match name {
        "maze2d-open" => (0.01, 20.66),
        "maze2d-umaze" => (23.85, 161.86),
        "maze2d-medium" => (13.13, 277.39),
        "maze2d-large" => (6.7, 273.99),
        "maze2d-eval-umaze" => (36.63, 141.4),
        "maze2d-eval-medium" => (13.07, 204.93),
        "maze2d-eval-large" => (16.4, 302.22),
        "maze2d-open-dense" => (11.17817, 27.166538620695782),
        "maze2d-umaze-dense" => (68.537689, 193.66285642381482),
        "maze2d-medium-dense" => (44.264742, 297.4552547777125),
        "maze2d-large-dense" => (30.569041, 303.4857382709002),
        "maze2d-eval-umaze-dense" => (56.95455, 178.21373133248397),
        "maze2d-eval-medium-dense" => (42.28578, 235.5658957482388),
        "maze2d-eval-large-dense" => (56.95455, 326.09647655082637),
        _ => return None,
    };
    Some(RefScores { min, max })
}

/// Our values, measured on this env by `hdmi env ref-scores all --episodes 100 --seed 0 --json`
/// (REF_MIN, REF_MAX, re-planning expert). They normalize the long-horizon maps.
pub const MEASURED: &[(&str, f64, f64, f64)] = &[
    ("maze2d-open", 8.70, 121.81, 103.59),
    ("maze2d-umaze", 23.20, 167.10, 222.94),
    ("maze2d-medium", 15.68, 258.58, 424.76),
    ("maze2d-large", 8.86, 307.61, 540.53),
    ("maze2d-eval-umaze", 34.33, 153.55, 223.18),
    ("maze2d-eval-medium", 13.02, 230.52, 433.52),
    ("maze2d-eval-large", 8.94, 340.98, 571.36),
    ("maze2d-umaze-3", 6.72, 6.72, 645.66),
    ("maze2d-medium-2", 0.00, 476.07, 809.30),
    ("maze2d-large-2", 0.00, 8.69, 885.21),
    ("maze2d-open-dense", 36.51, 127.42, 115.20),
    ("maze2d-umaze-dense", 67.07, 197.79, 235.08),
    ("maze2d-medium-dense", 37.53, 280.98, 439.75),
    ("maze2d-large-dense", 32.13, 332.73, 561.13),
    ("maze2d-eval-umaze-dense", 73.85, 187.37, 234.21),
    ("maze2d-eval-medium-dense", 34.63, 260.39, 445.32),
    ("maze2d-eval-large-dense", 42.41, 366.40, 592.00),
    ("maze2d-umaze-3-dense", 32.37, 9.46, 664.75),
    ("maze2d-medium-2-dense", 2.12, 488.41, 835.04),
    ("maze2d-large-2-dense", 0.44, 10.03, 909.95),
];

impl Maze {
    /// D4RL's published reference scores, for the maps D4RL has.
    pub fn d4rl_scores(&self) -> Option<RefScores> {
        published(&self.name)
    }

    /// Our measured reference scores (`hdmi env ref-scores`), kept in code.
    pub fn our_scores(&self) -> Option<RefScores> {
        measured(&self.name)
    }

    /// The scores that normalize returns: D4RL's published values for D4RL's v1 maps, ours
    /// otherwise (DESIGN.md §4; `maze2d-open` uses ours, see [`crate::maps::MapSpec::d4rl_normalizes`]).
    pub fn normalizing_scores(&self) -> Option<RefScores> {
        normalizing(&self.name)
    }
}

/// The reference returns that normalize a map's scores: D4RL's published values where they apply
/// to this env (the v1 maps), else ours: on `maze2d-open` D4RL's recipe, and on the long-horizon
/// maps the random policy and the **re-planning expert**. D4RL's recipe reuses one controller that
/// plans only in its first episode; from any other start it drives at the goal through the walls,
/// which on a map whose goal is far round corners scores no better than random (6.72 against
/// 6.72 on `maze2d-umaze-3`, 8.69 against 0 on `maze2d-large-2`): no scale to normalize by.
pub fn normalizing(name: &str) -> Option<RefScores> {
    let base = name.strip_suffix("-dense").unwrap_or(name);
    let spec = crate::maps::MAPS.iter().find(|m| m.name == base)?;
    if spec.d4rl_normalizes {
        published(name)
    } else if spec.tiles > 1 {
        let (min, max) = (measured(name)?.min, measured_expert(name)?);
        Some(RefScores { min, max })
    } else {
        measured(name)
    }
}

/// Our measured REF_MIN / REF_MAX.
pub fn measured(name: &str) -> Option<RefScores> {
    MEASURED.iter().find(|m| m.0 == name).map(|&(_, min, max, _)| RefScores { min, max })
}

/// Our measured mean return of the re-planning expert.
pub fn measured_expert(name: &str) -> Option<f64> {
    MEASURED.iter().find(|m| m.0 == name).map(|m| m.3)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured_now(name: &str) -> Measurement {
        measure(&CompiledMaze::by_name(name).unwrap(), 100, 0)
    }

    /// The faithfulness check of physics and controller: D4RL's recipe on our env lands within three
    /// standard errors of D4RL's published REF_MIN and REF_MAX on every v1 map.
    #[test]
    fn recipe_lands_near_d4rl_published_values() {
        for spec in crate::maps::MAPS.iter().filter(|s| s.d4rl_normalizes) {
            let m = measured_now(spec.name);
            let d4rl = published(spec.name).unwrap();
            for (what, stats, target) in
                [("REF_MIN", m.random, d4rl.min), ("REF_MAX", m.controller_recipe, d4rl.max)]
            {
                let z = (stats.mean - target).abs() / stats.stderr;
                assert!(
                    z < 3.0,
                    "{}: {what} {:.2} ± {:.2} vs D4RL {target}",
                    spec.name,
                    stats.mean,
                    stats.stderr
                );
            }
        }
    }

    /// The table in code is what the measuring command gives (a changed env changes it).
    #[test]
    fn measured_table_is_reproducible() {
        for name in ["maze2d-umaze", "maze2d-large-2", "maze2d-medium-dense"] {
            let m = measured_now(name);
            let row = MEASURED.iter().find(|r| r.0 == name).unwrap();
            let now = [m.random.mean, m.controller_recipe.mean, m.replanning_expert.mean];
            for (a, b) in now.iter().zip([row.1, row.2, row.3]) {
                assert!((a - b).abs() < 0.006, "{name}: measured {now:?}, table {row:?}");
            }
        }
        assert_eq!(MEASURED.len(), Maze::all().len());
    }
}

/// Mean and standard error of a set of episode returns.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReturnStats {
    /// Mean return.
    pub mean: f64,
    /// Standard error of the mean (std / √n).
    pub stderr: f64,
    /// Episodes.
    pub episodes: usize,
}

impl ReturnStats {
    /// Statistics of `returns`.
    pub fn of(returns: &[f64]) -> Self {
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        Self { mean, stderr: (var / n).sqrt(), episodes: returns.len() }
    }
}

/// The three measured policies on one map.
#[derive(Clone, Debug, Serialize)]
pub struct Measurement {
    /// The map.
    pub map: String,
    /// Uniform-random policy (REF_MIN).
    pub random: ReturnStats,
    /// D4RL's controller recipe with the reused controller (REF_MAX).
    pub controller_recipe: ReturnStats,
    /// A controller that plans afresh each episode.
    pub replanning_expert: ReturnStats,
}

/// Measures the three policies over `episodes` episodes each, env seeded with `seed`.
pub fn measure(compiled: &CompiledMaze, episodes: usize, seed: u64) -> Measurement {
    let maze = &compiled.maze;
    let goal = maze.goal_xy();
    let horizon = maze.time_limit;

    let mut env = Maze2dEnv::new(compiled, seed);
    let mut action_rng = seeded_rng(seed, 1);
    let random: Vec<f64> = (0..episodes)
        .map(|_| {
            env.reset();
            (0..horizon)
                .map(|_| {
                    let a =
                        [action_rng.random_range(-1.0..=1.0), action_rng.random_range(-1.0..=1.0)];
                    env.step(a).reward
                })
                .sum()
        })
        .collect();

    let controller_returns = |reuse: bool| -> Vec<f64> {
        let mut env = Maze2dEnv::new(compiled, seed);
        let mut jitter = seeded_rng(seed, 2);
        let mut shared = WaypointController::new(&maze.grid);
        (0..episodes)
            .map(|_| {
                let mut obs = env.reset();
                let mut fresh = WaypointController::new(&maze.grid);
                let ctrl = if reuse { &mut shared } else { &mut fresh };
                (0..horizon)
                    .map(|_| {
                        let (a, _) =
                            ctrl.action([obs[0], obs[1]], [obs[2], obs[3]], goal, &mut jitter);
                        let s = env.step(a);
                        obs = s.obs;
                        s.reward
                    })
                    .sum()
            })
            .collect()
    };
    Measurement {
        map: maze.name.clone(),
        random: ReturnStats::of(&random),
        controller_recipe: ReturnStats::of(&controller_returns(true)),
        replanning_expert: ReturnStats::of(&controller_returns(false)),
    }
}
