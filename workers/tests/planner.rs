//! HDMI's batched planner on tiny trained levels: every returned plan keeps its inpainted
//! constraints (the reached prefix and the goal; the state history and the subgoal), receding-
//! horizon control fixes one more subgoal per replan (Alg. 3: the free horizon shrinks by one),
//! a batch plans for each env what planning it alone does, and a return-conditioned goal level
//! with classifier-free guidance plans the route its return target asks for (Alg. 3).

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::collections::BTreeMap;
use std::path::Path;

use hdmi_workers::diffusion::{Method, SamplerConfig};
use hdmi_workers::hierarchy::store::{self, Arrays, Manifest};
use hdmi_workers::planner::{
    ActionRule, HdmiPlanner, HdmiPlannerConfig, LevelSampling, Levels, Policy, StrideRule,
};
use hdmi_workers::train::config::{LoopConfig, Place, RunConfig};
use hdmi_workers::train::hierarchical::{Level, LevelDataConfig};
use hdmi_workers::train::{
    InverseLearner, LevelConfig, LevelDiffuser, Trainer, checkpoint, load_ema,
};

static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

const S: usize = 4;

/// `k` states evenly spaced along the polyline through `corners`, moving at (0.1, −0.1).
fn route(corners: &[[f32; 2]], k: usize) -> Vec<f32> {
    let legs: Vec<f32> = corners
        .windows(2)
        .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
        .collect();
    let total: f32 = legs.iter().sum();
    (0..k)
        .flat_map(|i| {
            let mut at = total * i as f32 / (k - 1) as f32;
            let mut leg = 0;
            while leg + 1 < legs.len() && at > legs[leg] {
                at -= legs[leg];
                leg += 1;
            }
            let (p, q, t) = (corners[leg], corners[leg + 1], (at / legs[leg]).min(1.0));
            [p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t, 0.1, -0.1]
        })
        .collect()
}

/// A small hierarchical dataset on a 4 × 4 open square: straight goal sequences and segments.
fn dataset(dir: &Path) {
    let ends = [([0.0, 0.0], [3.0, 3.0]), ([3.0, 0.0], [0.0, 3.0]), ([0.0, 3.0], [3.0, 0.0])];
    let routes: Vec<(Vec<[f32; 2]>, f32)> =
        ends.iter().map(|(from, to)| (vec![*from, *to], 1.0)).collect();
    dataset_of(dir, &routes);
}

/// A hierarchical dataset with one goal sequence of N = 6 subgoals along each route, labelled
/// with its return, and segments of M = 8 states between consecutive subgoals (spanning 7 to 21
/// env steps).
fn dataset_of(dir: &Path, routes: &[(Vec<[f32; 2]>, f32)]) {
    let (n, m) = (6, 8);
    let mut a =
        Arrays { state_dim: S, action_dim: 2, goal_len: n, segment_len: m, ..Arrays::default() };
    for (g, (corners, ret)) in routes.iter().enumerate() {
        let seq = route(corners, n);
        a.goal_sequences.extend(&seq);
        a.goal_lengths.push(n as i64);
        a.goal_returns.push(*ret);
        a.goal_sources.push(g as i64);
        for i in 1..n {
            let (p, q) = (&seq[(i - 1) * S..i * S], &seq[i * S..(i + 1) * S]);
            a.segments.extend(route(&[[p[0], p[1]], [q[0], q[1]]], m));
            a.segment_actions.extend((1..m).flat_map(|_| [q[0] - p[0], q[1] - p[1]]));
            a.segment_goal.push(g as i64);
            a.segment_index.push(i as i64);
            // Segments spanning 7, 14 or 21 env steps: strides of 1, 2 or 3.
            a.segment_steps.push(7 * (1 + (g as i64 + i as i64) % 3));
        }
    }
    for i in 0..200 {
        let x = (i % 20) as f32 * 0.15;
        let y = (i / 20) as f32 * 0.3;
        let (vx, vy) = (((i % 7) as f32 - 3.0) * 0.1, ((i % 5) as f32 - 2.0) * 0.1);
        a.transitions_states.extend([x, y, vx, vy]);
        a.transitions_actions.extend([0.3 * (x - 1.5), 0.3 * (y - 1.5)]);
        a.transitions_next_states.extend([x + 0.01 * vx, y + 0.01 * vy, vx, vy]);
    }
    let manifest = Manifest {
        format: store::FORMAT,
        source: dir.join("none.hdf5"),
        source_sha256: "0".repeat(64),
        config: serde_json::json!({}),
        seed: 0,
        clusters: Vec::new(),
        stage_seconds: BTreeMap::new(),
        arrays_sha256: String::new(),
    };
    store::write(dir, &a, manifest).unwrap();
}

/// Where [`level`]'s run lives in `dir`: `dir/LEVEL`, reading `dir/hierarchy`.
fn place(dir: &Path, level: Level) -> Place {
    Place { out: dir.join(level.as_str()), data: dir.join("hierarchy"), threads: 1 }
}

fn level(level: Level) -> LevelConfig {
    LevelConfig {
        run: RunConfig { seed: 1, device: "cpu".into() },
        data: LevelDataConfig {
            normalizer: hdmi_workers::normalizer::NormalizerKind::Limits,
            inverse_pairs: Default::default(),
            inverse_gap: 1,
            goal_window: None,
        },
        level,
        model: Default::default(),
        diffusion: hdmi_workers::train::config::DiffusionConfig { steps: 10, learn_sigma: false },
        condition: Default::default(),
        train: LoopConfig { steps: 3, batch_size: 4, checkpoint_every: 3, ..LoopConfig::default() },
    }
}

fn try_planner(dir: &Path, cfg: HdmiPlannerConfig) -> hdmi_workers::Result<HdmiPlanner> {
    seeded_planner(dir, cfg, 7)
}

fn seeded_planner(
    dir: &Path,
    cfg: HdmiPlannerConfig,
    seed: u64,
) -> hdmi_workers::Result<HdmiPlanner> {
    let load = |l: Level| checkpoint::latest(&dir.join(l.as_str())).unwrap();
    HdmiPlanner::new(
        cfg,
        load_ema::<LevelDiffuser>(&load(Level::Goal), None).unwrap(),
        load_ema::<LevelDiffuser>(&load(Level::Trajectory), None).unwrap(),
        load_ema::<InverseLearner>(&load(Level::InverseDynamics), None).unwrap(),
        seed,
    )
}

fn planner(dir: &Path, cfg: HdmiPlannerConfig) -> HdmiPlanner {
    try_planner(dir, cfg).unwrap()
}

fn trained() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    dataset(&dir.path().join("hierarchy"));
    train_levels(dir.path(), level(Level::Goal));
    dir
}

/// Trains the goal level as `goal` says, and the trajectory level and the inverse dynamics for
/// the few steps of [`level`].
fn train_levels(dir: &Path, goal: LevelConfig) {
    for config in [goal, level(Level::Trajectory)] {
        let place = place(dir, config.level);
        let learner = LevelDiffuser::new(config, &place.data).unwrap();
        Trainer::new(learner, &place).unwrap().run(|_| {}).unwrap();
    }
    let place = place(dir, Level::InverseDynamics);
    let inv = InverseLearner::new(level(Level::InverseDynamics), &place.data).unwrap();
    Trainer::new(inv, &place).unwrap().run(|_| {}).unwrap();
}

fn ddim() -> LevelSampling {
    LevelSampling {
        sampler: SamplerConfig {
            method: Method::Ddim { steps: 4, eta: 0.5 },
            ..Default::default()
        },
        replan_every: 1,
        warm_start: 0.0,
    }
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// Three envs inside the data's range, and their goals.
const OBS: [f32; 12] = [0.5, 0.5, 0.1, -0.1, 2.5, 0.4, 0.1, -0.1, 1.0, 2.0, 0.1, -0.1];
const GOALS: [f32; 6] = [2.5, 2.5, 0.5, 2.5, 2.0, 0.5];

#[test]
fn plans_keep_their_inpainted_prefix_goal_history_and_subgoal() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), ..Default::default() };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS, &GOALS).unwrap();
    let mut obs = OBS.to_vec();
    for step in 0..3 {
        let actions = p.act(&obs).unwrap();
        assert_eq!(actions.len(), 6);
        for i in 0..3 {
            let (goal_plan, traj_plan, fixed) = p.plans(i);
            let n = goal_plan.len() / S;
            // h_g: the start is the plan's first entry, the goal (at rest) its last.
            assert!(close(&goal_plan[..S], &OBS[i * S..(i + 1) * S], 1e-4), "step {step} env {i}");
            let goal = [GOALS[2 * i], GOALS[2 * i + 1], 0.0, 0.0];
            assert!(close(&goal_plan[(n - 1) * S..], &goal, 1e-4), "env {i}: {goal_plan:?}");
            assert!(fixed >= 1);
            // The state plan starts at the current state and ends at the next subgoal.
            let m = traj_plan.len() / S;
            assert!(close(&traj_plan[..S], &obs[i * S..(i + 1) * S], 1e-4), "env {i}");
            let sub = &goal_plan[fixed * S..(fixed + 1) * S];
            assert!(close(&traj_plan[(m - 1) * S..], sub, 1e-4), "env {i}");
        }
        // Move the envs a little (the planner only sees observations).
        for (o, a) in obs.chunks_exact_mut(S).zip(actions.chunks_exact(2)) {
            o[0] += 0.05 * a[0].clamp(-1.0, 1.0);
            o[1] += 0.05 * a[1].clamp(-1.0, 1.0);
        }
    }
}

#[test]
fn receding_horizon_fixes_one_more_subgoal_per_replan() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    // A radius that every subgoal meets: each step reaches the next one (and the goal too, so the
    // planner must not stop there to hold it).
    let cfg = HdmiPlannerConfig {
        goal: ddim(),
        trajectory: ddim(),
        subgoal_radius: 100.0,
        hold_goal: false,
        ..Default::default()
    };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS[..S], &GOALS[..2]).unwrap();
    let mut previous: Option<Vec<f32>> = None;
    let mut fixed_seen = Vec::new();
    for _ in 0..8 {
        p.act(&OBS[..S]).unwrap();
        let (plan, _, fixed) = p.plans(0);
        let n = plan.len() / S;
        fixed_seen.push(fixed);
        if let Some(prev) = &previous {
            // The entries fixed before this replan are kept exactly (up to normalization).
            let keep = fixed.min(n - 1);
            assert!(close(&plan[..keep * S], &prev[..keep * S], 1e-4), "{fixed}");
        }
        previous = Some(plan);
    }
    // h_g grows by one per step until only the goal is left: the free horizon N − 1 − |h_g|
    // shrinks by one each replan (Alg. 3), then the goal itself is the subgoal.
    assert_eq!(fixed_seen, [1, 2, 3, 4, 5, 5, 5, 5]);
    assert_eq!(p.trace(0).plans[0], 4, "one goal-level sampling per free horizon: 4, 3, 2, 1");
}

#[test]
fn a_batch_plans_for_each_env_what_it_plans_alone() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), ..Default::default() };
    let mut batch = planner(dir.path(), cfg.clone());
    batch.reset(&OBS, &GOALS).unwrap();
    let together = batch.act(&OBS).unwrap();
    for i in 0..3 {
        let mut alone = planner(dir.path(), cfg.clone());
        alone.reset(&OBS[i * S..(i + 1) * S], &GOALS[2 * i..2 * i + 2]).unwrap();
        let a = alone.act(&OBS[i * S..(i + 1) * S]).unwrap();
        assert!(close(&a, &together[2 * i..2 * i + 2], 1e-4), "env {i}: {a:?} vs {together:?}");
        let (g1, t1, _) = alone.plans(0);
        let (g2, t2, _) = batch.plans(i);
        assert!(close(&g1, &g2, 1e-4) && close(&t1, &t2, 1e-4), "env {i}");
    }
    // Different envs got different noise: their free plan entries differ.
    let (g0, _, _) = batch.plans(0);
    let (g1, _, _) = batch.plans(1);
    assert!(!close(&g0[S..2 * S], &g1[S..2 * S], 1e-3));
}

#[test]
fn an_env_at_its_goal_holds_it_at_rest_without_planning() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig {
        goal: ddim(),
        trajectory: ddim(),
        action: hdmi_workers::planner::ActionRule::Track,
        ..Default::default()
    };
    let mut p = planner(dir.path(), cfg);
    // Env 0 starts 0.1 from its goal (inside the 0.5 radius), env 1 far from its own.
    let obs = [2.4, 2.5, 0.1, -0.1, 0.5, 0.5, 0.1, -0.1];
    let goals = [2.5, 2.5, 2.5, 0.5];
    p.reset(&obs, &goals).unwrap();
    for _ in 0..3 {
        let a = p.act(&obs).unwrap();
        // Diffuser's rule toward (goal, zero velocity): (2.5 − 2.4) + (0 − 0.1), (2.5 − 2.5) + (0 + 0.1).
        assert!(close(&a[..2], &[0.0, 0.1], 1e-4), "{a:?}");
    }
    assert_eq!(p.trace(0).plans, [0, 0], "the holding env never planned");
    assert!(p.trace(1).plans[0] >= 1 && p.trace(1).plans[1] >= 3, "{:?}", p.trace(1).plans);
    // Every env holding: nothing left to plan, still an action each.
    let mut q = planner(
        dir.path(),
        HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), ..Default::default() },
    );
    q.reset(&obs[..4], &goals[..2]).unwrap();
    assert_eq!(q.act(&obs[..4]).unwrap().len(), 2);
}

#[test]
fn with_goal_dims_plans_end_at_the_goals_and_subgoals_positions_only() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg =
        HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), goal_dims: 2, ..Default::default() };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS, &GOALS).unwrap();
    p.act(&OBS).unwrap();
    let mut free_velocities = 0;
    for i in 0..3 {
        let (goal_plan, traj_plan, fixed) = p.plans(i);
        // The goal plan ends at the goal's position, arriving at whatever speed it samples.
        let n = goal_plan.len() / S;
        assert!(close(&goal_plan[(n - 1) * S..(n - 1) * S + 2], &GOALS[2 * i..2 * i + 2], 1e-4));
        free_velocities += usize::from(!close(&goal_plan[(n - 1) * S + 2..], &[0.0, 0.0], 1e-3));
        let m = traj_plan.len() / S;
        let (end, sub) = (&traj_plan[(m - 1) * S..], &goal_plan[fixed * S..(fixed + 1) * S]);
        assert!(close(&end[..2], &sub[..2], 1e-4), "env {i}: {end:?} vs {sub:?}");
        // The current state is still the whole first state.
        assert!(close(&traj_plan[..S], &OBS[i * S..(i + 1) * S], 1e-4), "env {i}");
        free_velocities += usize::from(!close(&end[2..], &sub[2..], 1e-3));
    }
    assert!(free_velocities > 0, "the velocities of arrival were held to the (sub)goals'");
    // More dims than the state has is refused, naming the field.
    let cfg = HdmiPlannerConfig { goal_dims: 5, ..Default::default() };
    let e = try_planner(dir.path(), cfg).err().unwrap();
    assert!(e.to_string().contains("goal_dims"), "{e}");
}

#[test]
fn the_waypoint_rule_is_d4rls_controller_toward_the_planned_position() {
    // D4RL's waypoint controller (reference/maze2d.md §4): 10 (aim − pos) − vel, unclipped here.
    let obs = [1.0, 2.0, 0.5, -0.25, 3.0, 1.0, 0.0, 0.0];
    let targets = [1.1, 1.9, 9.0, 9.0, 3.0, 1.05, -9.0, 9.0];
    let a = hdmi_workers::planner::waypoint(&obs, &targets, S);
    let expected = [10.0 * 0.1 - 0.5, 10.0 * -0.1 + 0.25, 0.0, 10.0 * 0.05];
    assert!(close(&a, &expected, 1e-5), "{a:?}");
}

#[test]
fn with_a_lookahead_the_waypoint_rule_aims_at_the_first_planned_state_that_far_away() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = |lookahead| HdmiPlannerConfig {
        goal: ddim(),
        trajectory: ddim(),
        action: ActionRule::Waypoint,
        lookahead,
        ..Default::default()
    };
    // The plans do not depend on the lookahead (same seed, same states): take them from a
    // planner without one, then aim at each env's plan about halfway along.
    let mut p = planner(dir.path(), cfg(0.0));
    p.reset(&OBS, &GOALS).unwrap();
    let next = p.act(&OBS).unwrap();
    let plans: Vec<Vec<f32>> = (0..3).map(|i| p.plans(i).1).collect();
    let distance = |i: usize, k: usize| {
        let (o, q) = (&OBS[i * S..], &plans[i][k * S..]);
        (q[0] - o[0]).hypot(q[1] - o[1])
    };
    let m = plans[0].len() / S;
    let lookahead = distance(0, m / 2);
    let mut q = planner(dir.path(), cfg(lookahead));
    q.reset(&OBS, &GOALS).unwrap();
    let aimed = q.act(&OBS).unwrap();
    let mut beyond_next = 0;
    for i in 0..3 {
        assert!(close(&q.plans(i).1, &plans[i], 1e-5), "env {i}: the lookahead changed the plan");
        // The state plan's entry 0 is the current state; the next planned state is entry 1.
        let k = (1..m).find(|&k| distance(i, k) >= lookahead).unwrap_or(m - 1);
        beyond_next += usize::from(k > 1);
        let (o, t) = (&OBS[i * S..(i + 1) * S], &plans[i][k * S..(k + 1) * S]);
        let want = [10.0 * (t[0] - o[0]) - o[2], 10.0 * (t[1] - o[1]) - o[3]];
        assert!(close(&aimed[2 * i..2 * i + 2], &want, 1e-4), "env {i}: {aimed:?} vs {want:?}");
        let t1 = &plans[i][S..2 * S];
        let want = [10.0 * (t1[0] - o[0]) - o[2], 10.0 * (t1[1] - o[1]) - o[3]];
        assert!(close(&next[2 * i..2 * i + 2], &want, 1e-4), "env {i}: without a lookahead");
    }
    assert!(beyond_next > 0, "no env aimed past its next planned state");
    // A lookahead is a distance, and only the waypoint rule reads it.
    for (bad, why) in [(-1.0, "0 or more"), (f32::NAN, "0 or more")] {
        let e = try_planner(dir.path(), cfg(bad)).err().unwrap();
        assert!(e.to_string().contains("lookahead") && e.to_string().contains(why), "{e}");
    }
    let track = HdmiPlannerConfig { action: ActionRule::Track, ..cfg(0.5) };
    let e = try_planner(dir.path(), track).err().unwrap();
    assert!(e.to_string().contains("lookahead"), "{e}");
}

#[test]
fn a_return_conditioned_goal_level_plans_the_route_its_return_target_asks_for() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Two routes between the same corners (Alg. 2's labels): along the bottom, then up, with
    // return 1; up, then along the top, with return 0. Start and goal are inpainted alike, so
    // only the return condition tells the goal diffuser which way to go.
    let dir = tempfile::tempdir().unwrap();
    let routes = [
        (vec![[0.0, 0.0], [2.7, 0.0], [2.7, 2.7]], 1.0),
        (vec![[0.0, 0.0], [0.0, 2.7], [2.7, 2.7]], 0.0),
    ];
    dataset_of(&dir.path().join("hierarchy"), &routes);
    let mut goal_level = level(Level::Goal);
    goal_level.condition.returns = true;
    goal_level.train.steps = 2000;
    goal_level.train.batch_size = 8;
    goal_level.train.adam.lr = 1e-3;
    goal_level.train.checkpoint_every = 2000;
    train_levels(dir.path(), goal_level);
    // Alg. 3's sampling: classifier-free guidance toward y = return_target.
    let guided = |return_target: f32| HdmiPlannerConfig {
        goal: LevelSampling {
            sampler: SamplerConfig {
                method: Method::Ddim { steps: 10, eta: 0.0 },
                guidance: 1.5,
                ..Default::default()
            },
            replan_every: 1,
            warm_start: 0.0,
        },
        trajectory: ddim(),
        return_target,
        ..Default::default()
    };
    let start = [0.0, 0.0, 0.1, -0.1];
    let goal = [2.7, 2.7];
    let mut plans = Vec::new();
    for target in [1.0, 0.0] {
        let mut p = planner(dir.path(), guided(target));
        p.reset(&start, &goal).unwrap();
        p.act(&start).unwrap();
        plans.push(p.plans(0).0);
    }
    let positions =
        |plan: &[f32]| -> Vec<[f32; 2]> { plan.chunks_exact(S).map(|x| [x[0], x[1]]).collect() };
    let [asked_high, asked_low] = [&plans[0], &plans[1]].map(|p| positions(p));
    let [high, low] = [&routes[0].0, &routes[1].0].map(|r| positions(&route(r, 6)));
    // x − y, averaged over the free subgoals: 1.62 along the return-1 route, −1.62 along the
    // other.
    let lean = |p: &[[f32; 2]]| p[1..5].iter().map(|q| q[0] - q[1]).sum::<f32>() / 4.0;
    let dist = |a: [f32; 2], b: [f32; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    assert!(lean(&asked_high) > 1.0, "y = 1: {asked_high:?}");
    // (After these 2,000 updates the y = 0 plan keeps to its side of the diagonal but cuts the
    // corner: a lean of about −0.5.)
    assert!(lean(&asked_low) < -0.25, "y = 0: {asked_low:?}");
    // The middle subgoal lies nearer the asked route's than the other route's.
    assert!(dist(asked_high[2], high[2]) < dist(asked_high[2], low[2]), "{asked_high:?}");
    assert!(dist(asked_low[2], low[2]) < dist(asked_low[2], high[2]), "{asked_low:?}");
}

#[test]
fn reward_maximizing_plans_from_the_start_toward_the_return_it_asks_for_with_no_goal() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Alg. 2/3 with no goal: two routes leave the same start, along the bottom with return 1 and
    // up the left side with return 0. Only the start is inpainted (`condition.goal = false`), so
    // where a plan heads is the return condition's to say.
    let dir = tempfile::tempdir().unwrap();
    let routes = [(vec![[0.0, 0.0], [2.7, 0.0]], 1.0), (vec![[0.0, 0.0], [0.0, 2.7]], 0.0)];
    dataset_of(&dir.path().join("hierarchy"), &routes);
    let mut goal_level = level(Level::Goal);
    goal_level.condition.returns = true;
    goal_level.condition.goal = false;
    goal_level.train.steps = 1500;
    goal_level.train.batch_size = 8;
    goal_level.train.adam.lr = 1e-3;
    goal_level.train.checkpoint_every = 1500;
    train_levels(dir.path(), goal_level);
    let guided = |return_target: f32| HdmiPlannerConfig {
        goal: LevelSampling {
            sampler: SamplerConfig {
                method: Method::Ddim { steps: 10, eta: 0.0 },
                guidance: 1.5,
                ..Default::default()
            },
            replan_every: 0,
            warm_start: 0.0,
        },
        trajectory: LevelSampling { replan_every: 0, ..ddim() },
        return_target,
        ..Default::default()
    };
    let start = [0.0, 0.0, 0.1, -0.1];
    let mut ends = Vec::new();
    for target in [1.0, 0.0] {
        let mut p = planner(dir.path(), guided(target));
        // No goals: the reward protocol.
        p.reset(&start, &[]).unwrap();
        p.act(&start).unwrap();
        let (goal_plan, traj_plan, fixed) = p.plans(0);
        assert_eq!(fixed, 1, "only the start is fixed");
        assert!(close(&goal_plan[..S], &start, 1e-4), "the plan starts at the start");
        let n = goal_plan.len() / S;
        ends.push([goal_plan[(n - 1) * S], goal_plan[(n - 1) * S + 1]]);
        // The state plan ends at the first free subgoal.
        let m = traj_plan.len() / S;
        assert!(close(&traj_plan[(m - 1) * S..], &goal_plan[S..2 * S], 1e-4));
        // Receding horizon: once the env has run the steps that state plan spans, the subgoal
        // counts as reached, the state reached joins the prefix and the goal level plans again.
        let mut obs = start.to_vec();
        for _ in 1..m - 1 {
            obs = traj_plan[..S].to_vec();
            p.act(&obs).unwrap();
            assert_eq!(p.plans(0).2, 1, "reached before the plan's span");
        }
        p.act(&obs).unwrap();
        let (replanned, _, fixed) = p.plans(0);
        assert_eq!(fixed, 2, "the state reached joined the prefix");
        assert!(close(&replanned[S..2 * S], &obs, 1e-4), "the prefix holds the state reached");
    }
    // With `stride = "remaining"` the first plan toward a subgoal sets when it is due, and each
    // re-plan toward it spans the env steps left until then.
    let cfg = HdmiPlannerConfig {
        stride: StrideRule::Remaining,
        trajectory: LevelSampling { replan_every: 1, ..ddim() },
        ..guided(1.0)
    };
    let traj = checkpoint::latest(&dir.path().join(Level::Trajectory.as_str())).unwrap();
    let normalizer = load_ema::<LevelDiffuser>(&traj, None).unwrap().meta.stride_normalizer;
    let normalizer = normalizer.expect("the trajectory diffuser plans its stride");
    let m = 8;
    let span_for = |left: usize| {
        let v = hdmi_workers::planner::stride_channel(left, m, &normalizer);
        let sample: Vec<f32> = (0..m).flat_map(|_| [0.0; S].into_iter().chain([v])).collect();
        hdmi_workers::planner::in_env_steps(&sample, S, &normalizer).len() / S - 1
    };
    let mut p = planner(dir.path(), cfg.clone());
    p.reset(&start, &[]).unwrap();
    p.act(&start).unwrap();
    let first = p.plans(0).1.len() / S - 1;
    let mut sampled = planner(dir.path(), HdmiPlannerConfig { stride: StrideRule::Sampled, ..cfg });
    sampled.reset(&start, &[]).unwrap();
    sampled.act(&start).unwrap();
    assert_eq!(sampled.plans(0).1.len() / S - 1, first, "the first plan is the same");
    for j in 1..first.min(4) {
        let obs = p.plans(0).1[S..2 * S].to_vec();
        p.act(&obs).unwrap();
        assert_eq!(p.plans(0).2, 1, "not yet due");
        assert_eq!(p.plans(0).1.len() / S - 1, span_for(first - j), "step {j} of {first}");
    }
    let mut p =
        planner(dir.path(), HdmiPlannerConfig { stride: StrideRule::Remaining, ..guided(1.0) });
    let e = p.reset(&start, &[1.0, 1.0]).unwrap_err().to_string();
    assert!(e.contains("stride = \"remaining\"") && e.contains("reward maximizing"), "{e}");
    // y = 1 heads right along the bottom, y = 0 up the left side.
    let [high, low] = [ends[0], ends[1]];
    assert!(high[0] - high[1] > 1.0, "y = 1: {high:?}");
    assert!(low[1] - low[0] > 1.0, "y = 0: {low:?}");
    // A goal diffuser trained to end at a goal refuses to plan without one, and the other way.
    let trained_for_goals = trained();
    let mut p = planner(trained_for_goals.path(), guided(1.0));
    let e = p.reset(&start, &[]).unwrap_err().to_string();
    assert!(e.contains("condition.goal"), "{e}");
    let mut p = planner(dir.path(), guided(1.0));
    let e = p.reset(&start, &[2.7, 2.7]).unwrap_err().to_string();
    assert!(e.contains("condition.goal"), "{e}");
}

#[test]
fn a_stride_plan_is_read_back_one_env_step_per_state() {
    use hdmi_workers::normalizer::{Normalizer, NormalizerKind};
    // Two state values per plan row plus the stride channel, whose normalizer maps strides of
    // 1/4 to 4 env steps onto [−1, 1].
    let stride = Normalizer::fit(NormalizerKind::Limits, &[0.25f32.ln(), 4f32.ln()], 1);
    let mut ln2 = [2f32.ln()];
    stride.normalize(&mut ln2);
    // M = 3 plan states, 2 env steps apart: 4 env steps in all, 5 states one step apart.
    let sample = [0.0, 10.0, ln2[0], 2.0, 12.0, ln2[0], 6.0, 20.0, ln2[0]];
    let plan = hdmi_workers::planner::in_env_steps(&sample, 2, &stride);
    let expected = [0.0, 10.0, 1.0, 11.0, 2.0, 12.0, 4.0, 16.0, 6.0, 20.0];
    assert!(close(&plan, &expected, 1e-4), "{plan:?}");
    // A stride under one env step: the plan's 2 intervals span 1 env step, the whole plan.
    let mut ln_quarter = [0.25f32.ln()];
    stride.normalize(&mut ln_quarter);
    let short = [0.0, 10.0, ln_quarter[0], 2.0, 12.0, ln_quarter[0], 6.0, 20.0, ln_quarter[0]];
    let plan = hdmi_workers::planner::in_env_steps(&short, 2, &stride);
    assert!(close(&plan, &[0.0, 10.0, 6.0, 20.0], 1e-4), "{plan:?}");
}

#[test]
fn a_stride_channel_for_the_steps_left_spans_them_within_the_data_strides() {
    use hdmi_workers::normalizer::{Normalizer, NormalizerKind};
    use hdmi_workers::planner::{in_env_steps, stride_channel};
    // Strides of 1/4 to 4 env steps in the data; M = 3 plan states (2 intervals) span 1/2 to 8.
    let stride = Normalizer::fit(NormalizerKind::Limits, &[0.25f32.ln(), 4f32.ln()], 1);
    for (steps, span) in [(4, 4), (6, 6), (1, 1), (0, 1), (100, 8)] {
        let v = stride_channel(steps, 3, &stride);
        let sample = [0.0, 10.0, v, 2.0, 12.0, v, 6.0, 20.0, v];
        let plan = in_env_steps(&sample, 2, &stride);
        assert_eq!(plan.len() / 2 - 1, span, "{steps} steps left");
    }
}

#[test]
fn the_trajectory_level_plans_its_stride_and_its_plan_is_in_env_steps() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let load = |l: Level| checkpoint::latest(&dir.path().join(l.as_str())).unwrap();
    let traj = load_ema::<LevelDiffuser>(&load(Level::Trajectory), None).unwrap();
    assert_eq!(traj.meta.dit.x_dim, S as i64 + 1, "the states and the stride channel");
    assert!(traj.meta.stride_normalizer.is_some());
    let cfg = HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), ..Default::default() };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS, &GOALS).unwrap();
    p.act(&OBS).unwrap();
    for i in 0..3 {
        let (_, traj_plan, _) = p.plans(i);
        let k = traj_plan.len() / S;
        // Strides of 1 to 3 over 7 intervals: 7 to 21 env steps (a barely trained model may
        // stray past them, not to another order).
        assert!((3..=60).contains(&k), "env {i}: {k} states");
    }
    // A history longer than the current state is refused with a stride channel.
    let cfg = HdmiPlannerConfig { history: 3, ..Default::default() };
    let e = try_planner(dir.path(), cfg).err().unwrap();
    assert!(e.to_string().contains("history"), "{e}");
}

#[test]
fn actions_depend_on_the_plan_under_every_rule() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    // The same state and goal, planned with two seeds: the plans differ, so must the actions,
    // whichever rule turns plans into actions.
    let (obs, goal) = ([1.5, 1.5, 0.1, -0.1], [2.8, 2.8]);
    for action in [ActionRule::InverseDynamics, ActionRule::Track, ActionRule::Waypoint] {
        let cfg =
            HdmiPlannerConfig { goal: ddim(), trajectory: ddim(), action, ..Default::default() };
        let (mut plans, mut actions) = (Vec::new(), Vec::new());
        for seed in [1, 2] {
            let mut p = seeded_planner(dir.path(), cfg.clone(), seed).unwrap();
            p.reset(&obs, &goal).unwrap();
            actions.push(p.act(&obs).unwrap());
            plans.push(p.plans(0).1);
        }
        assert!(!close(&plans[0], &plans[1], 1e-3), "{action:?}: the plans agree");
        let a = &actions;
        assert!(!close(&a[0], &a[1], 1e-6), "{action:?}: {a:?} do not follow the plans");
    }
}

#[test]
fn without_a_goal_level_the_subgoal_is_the_goal() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig {
        goal: ddim(),
        trajectory: ddim(),
        levels: Levels::NoGoal,
        ..Default::default()
    };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS, &GOALS).unwrap();
    p.act(&OBS).unwrap();
    for i in 0..3 {
        let (goal_plan, traj_plan, _) = p.plans(i);
        assert!(goal_plan.is_empty(), "env {i} planned subgoals");
        let m = traj_plan.len() / S;
        let goal = [GOALS[2 * i], GOALS[2 * i + 1], 0.0, 0.0];
        assert!(close(&traj_plan[(m - 1) * S..], &goal, 1e-4), "env {i}: {traj_plan:?}");
    }
    assert_eq!(p.trace(0).plans[0], 0, "the goal diffuser never ran");
}

#[test]
fn with_data_goals_the_subgoals_are_the_datas_sequence_walked_in_order() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig {
        goal: LevelSampling { replan_every: 0, ..ddim() },
        trajectory: LevelSampling { replan_every: 0, ..ddim() },
        levels: Levels::DataGoals,
        ..Default::default()
    };
    // Eight states, more than the goal level's N = 6: the window moves along the sequence.
    let sequence = route(&[[0.2, 0.2], [2.6, 2.6]], 8);
    let start = [0.5, 0.3, 0.1, -0.1];
    let mut p = planner(dir.path(), cfg.clone());
    let e = p.reset(&start, &[]).unwrap_err().to_string();
    assert!(e.contains("no goal sequence"), "{e}");
    p.follow_data_goals(&sequence).unwrap();
    let e = p.reset(&start, &[2.5, 2.5]).unwrap_err().to_string();
    assert!(e.contains("reward maximizing"), "{e}");
    p.reset(&start, &[]).unwrap();
    let mut obs = start.to_vec();
    p.act(&obs).unwrap();
    // Where the prefix began, after `reached` subgoals: a prefix holds up to 5 of them.
    let fixed_from = |reached: usize| reached - reached % 5;
    for reached in 0..9 {
        let (goal_plan, traj_plan, fixed) = p.plans(0);
        // The plan is the sequence aligned with the reached prefix (the start and the states
        // reached, a new prefix from the state reached once 5 fill the N = 6 entries), its last
        // entry repeated.
        let first = fixed_from(reached);
        let want: Vec<f32> =
            (first..first + 6).flat_map(|i| route_state(&sequence, i.min(7))).collect();
        assert_eq!(fixed, reached - first + 1, "after {reached}");
        assert!(close(&goal_plan[fixed * S..], &want[fixed * S..], 1e-4), "after {reached}");
        // The state plan ends at the data's next subgoal.
        let m = traj_plan.len() / S;
        let next = route_state(&sequence, (reached + 1).min(7));
        assert!(close(&traj_plan[(m - 1) * S..], &next, 1e-4), "after {reached}");
        // Run out the state plan's span: the subgoal counts as reached, and the next planned.
        for _ in 1..m {
            obs = traj_plan[(m - 1) * S..].to_vec();
            p.act(&obs).unwrap();
        }
        assert_eq!(p.trace(0).reached.len(), reached + 1, "subgoals reached");
    }
    assert_eq!(p.trace(0).plans[0], 0, "the goal diffuser never ran");
    // Any other row refuses a sequence.
    let mut both = planner(dir.path(), HdmiPlannerConfig { levels: Levels::Both, ..cfg });
    assert!(both.follow_data_goals(&sequence).is_err());
}

/// State `i` of a sequence of states of `S` values.
fn route_state(sequence: &[f32], i: usize) -> Vec<f32> {
    sequence[i * S..(i + 1) * S].to_vec()
}

#[test]
fn without_a_trajectory_level_the_plan_is_the_straight_line_to_the_subgoal() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let cfg = HdmiPlannerConfig {
        goal: ddim(),
        trajectory: ddim(),
        levels: Levels::NoTrajectory,
        ..Default::default()
    };
    let mut p = planner(dir.path(), cfg);
    p.reset(&OBS, &GOALS).unwrap();
    p.act(&OBS).unwrap();
    for i in 0..3 {
        let (goal_plan, plan, fixed) = p.plans(i);
        let (from, to) = (&OBS[i * S..(i + 1) * S], &goal_plan[fixed * S..(fixed + 1) * S]);
        let k = plan.len() / S - 1;
        assert!(k >= 1);
        for (j, state) in plan.chunks_exact(S).enumerate() {
            let u = j as f32 / k as f32;
            let want: Vec<f32> = from.iter().zip(to).map(|(a, b)| a + u * (b - a)).collect();
            assert!(close(state, &want, 1e-3), "env {i} state {j}: {state:?} against {want:?}");
        }
    }
    assert_eq!(p.trace(0).plans[1], 0, "the trajectory diffuser never ran");
}

#[test]
fn the_trace_counts_the_steps_that_aim_at_the_plans_inpainted_end() {
    let _rng = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = trained();
    let (obs, goal) = ([1.5, 1.5, 0.1, -0.1], [2.8, 2.8]);
    // Re-planned every step, the next planned state is never the plan's end; with a lookahead
    // longer than any plan, every step aims at the end (the subgoal).
    for (lookahead, at_end) in [(0.0, 0), (100.0, 3)] {
        let action = ActionRule::Waypoint;
        let cfg = HdmiPlannerConfig {
            goal: ddim(),
            trajectory: ddim(),
            action,
            lookahead,
            ..Default::default()
        };
        let mut p = planner(dir.path(), cfg);
        p.reset(&obs, &goal).unwrap();
        for _ in 0..3 {
            p.act(&obs).unwrap();
        }
        let aims = p.trace(0).aims;
        assert_eq!((aims.decisions, aims.at_end), (3, at_end), "lookahead {lookahead}");
    }
}
