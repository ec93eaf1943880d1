//! The oracle planner of the reference rows (issue 23 §3) on the real MuJoCo Maze2D: fed to the
//! controller rules, its shortest path over the free cells reaches the goal from every start cell
//! of D4RL's maps.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

use hdmi_sim::{CompiledMaze, Maze2dEnv};
use hdmi_workers::oracle::{MazeCells, OraclePlanner};
use hdmi_workers::planner::{ActionRule, HdmiPlannerConfig, Levels, Policy};

/// The first env step at which the oracle under `rule` has the ball on the goal (reward paid),
/// from cell `start` at rest, or `None` within the map's time limit.
fn steps_to_goal(
    compiled: &CompiledMaze,
    rule: ActionRule,
    start: (usize, usize),
) -> Option<usize> {
    let maze = &compiled.maze;
    let rows: Vec<String> = maze.grid.to_text().lines().map(str::to_owned).collect();
    let lookahead = if rule == ActionRule::Waypoint { 0.6 } else { 0.0 };
    let cfg =
        HdmiPlannerConfig { action: rule, levels: Levels::Oracle, lookahead, ..Default::default() };
    let mut oracle = OraclePlanner::new(cfg, MazeCells::parse(&rows).unwrap(), None).unwrap();
    let mut env = Maze2dEnv::new(compiled, 0);
    env.set_state([start.0 as f64, start.1 as f64], [0.0, 0.0]);
    let goal = env.target();
    let as_f32 = |o: [f64; 4]| o.map(|x| x as f32).to_vec();
    let mut obs = as_f32(env.obs());
    oracle.reset(&obs, &[goal[0] as f32, goal[1] as f32]).unwrap();
    for t in 1..=maze.time_limit {
        let a = oracle.act(&obs).unwrap();
        let step = env.step([f64::from(a[0]), f64::from(a[1])]);
        if step.reward > 0.0 {
            return Some(t);
        }
        obs = as_f32(step.obs);
    }
    None
}

#[test]
fn the_oracle_reaches_the_goal_from_every_start_cell_under_each_controller_rule() {
    for map in ["maze2d-umaze", "maze2d-medium", "maze2d-large"] {
        let compiled = CompiledMaze::by_name(map).unwrap();
        for rule in [ActionRule::Track, ActionRule::Waypoint] {
            let mut slowest = 0;
            for &cell in &compiled.maze.reset_cells {
                let steps = steps_to_goal(&compiled, rule, cell);
                let steps = steps.unwrap_or_else(|| panic!("{map}, {rule:?}: not from {cell:?}"));
                slowest = slowest.max(steps);
            }
            eprintln!(
                "{map}, {rule:?}: every start cell reaches the goal, the last in {slowest} steps"
            );
        }
    }
}
