//! The distance critic: C51's projection against SoRB's shift rule, and D4PG (continuous) and IQN
//! (discrete) critics trained on a small grid maze whose distances must rank like BFS distances on
//! start-target pairs the data never contains.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::collections::VecDeque;
use std::path::Path;

use hdmi_shared::{D4rlDataset, Rows, Segmentation};
use hdmi_workers::critic::d4pg::project;
use hdmi_workers::critic::{Critic, CriticConfig, DistanceCritic, GoalSampling, GoalTransitions};
use hdmi_workers::train::{Place, Trainer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn projection_of_one_plus_d_is_sorbs_shift_by_one_bin() {
    let _rng = exclusive(); // draws from libtorch's global generator, which training reseeds
    let p = Tensor::rand([3, 7, 10], (Kind::Float, Device::Cpu)).softmax(-1, Kind::Float);
    let done = Tensor::from_slice(&[0.0f32, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
    let got = project(&p, 1.0, &(-&done + 1.0), 1.0, 10.0);
    // SoRB: terminal → one-hot on distance 1; else [0, p_1, …, p_{N−2}, p_{N−1} + p_N].
    let shifted = Tensor::cat(
        &[
            p.narrow(2, 0, 1).zeros_like(),
            p.narrow(2, 0, 8),
            p.narrow(2, 8, 2).sum_dim_intlist(-1, true, None),
        ],
        2,
    );
    let one_hot = Tensor::zeros([3, 7, 10], (Kind::Float, Device::Cpu));
    let _ = one_hot.narrow(2, 0, 1).fill_(1.0);
    let d = done.view([1, 7, 1]);
    let expected = &one_hot * &d + shifted * (-&d + 1.0);
    assert!(got.allclose(&expected, 1e-6, 1e-6, false));
}

#[test]
fn projection_splits_mass_between_atoms() {
    // Support 0, 1, 2, 3; cost 0.5, discount 0.5: atom z goes to 0.5 + z/2 = 0.5, 1, 1.5, 2.
    let p = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4]).view([1, 4]);
    let got = project(&p, 0.5, &Tensor::from_slice(&[0.5f32]), 0.0, 3.0);
    let expected = Tensor::from_slice(&[0.05f32, 0.05 + 0.2 + 0.15, 0.15 + 0.4, 0.0]).view([1, 4]);
    assert!(got.allclose(&expected, 1e-6, 1e-6, false), "{got}");
}

/// The test maze: free cells '.', walls '#'. A snake, so BFS and straight-line distances disagree.
const MAZE: [&str; 5] = ["....", "###.", "....", ".###", "...."];

fn free(r: i64, c: i64) -> bool {
    (0..5).contains(&r) && (0..4).contains(&c) && MAZE[r as usize].as_bytes()[c as usize] == b'.'
}

fn cells() -> Vec<(i64, i64)> {
    (0..5).flat_map(|r| (0..4).map(move |c| (r, c))).filter(|&(r, c)| free(r, c)).collect()
}

/// A (start cell, target cell) pair.
type Trip = ((i64, i64), (i64, i64));

const MOVES: [(i64, i64); 4] = [(-1, 0), (1, 0), (0, -1), (0, 1)];

/// BFS distances (in cells) from `from` to every cell, 4-connected.
fn bfs(from: (i64, i64)) -> std::collections::HashMap<(i64, i64), u32> {
    let mut dist = std::collections::HashMap::from([(from, 0)]);
    let mut queue = VecDeque::from([from]);
    while let Some((r, c)) = queue.pop_front() {
        for (dr, dc) in MOVES {
            let n = (r + dr, c + dc);
            if free(n.0, n.1) && !dist.contains_key(&n) {
                dist.insert(n, dist[&(r, c)] + 1);
                queue.push_back(n);
            }
        }
    }
    dist
}

/// The first move of a shortest path from `at` to `to`.
fn greedy_move(at: (i64, i64), to: (i64, i64)) -> usize {
    let d = bfs(to);
    (0..4)
        .filter(|&m| free(at.0 + MOVES[m].0, at.1 + MOVES[m].1))
        .min_by_key(|&m| d[&(at.0 + MOVES[m].0, at.1 + MOVES[m].1)])
        .unwrap()
}

/// Ordered (start, target) cell pairs that no training episode travels.
fn held_out(rng: &mut ChaCha8Rng) -> Vec<Trip> {
    let cells = cells();
    let mut pairs = Vec::new();
    for &a in &cells {
        for &b in &cells {
            if a != b && rng.random_bool(0.25) {
                pairs.push((a, b));
            }
        }
    }
    pairs
}

fn new_dataset(action_dim: usize) -> D4rlDataset {
    D4rlDataset {
        observations: Rows::new(2),
        actions: Rows::new(action_dim),
        timeouts: Some(Vec::new()),
        ..Default::default()
    }
}

fn push(d: &mut D4rlDataset, obs: [f32; 2], action: &[f32], last: bool) {
    d.observations.push(&obs);
    d.actions.push(action);
    d.rewards.push(0.0);
    d.terminals.push(false);
    d.timeouts.as_mut().unwrap().push(last);
}

/// Draws a (start, target) pair that is not held out.
fn trip(rng: &mut ChaCha8Rng, held: &[Trip]) -> Trip {
    let cells = cells();
    loop {
        let a = cells[rng.random_range(0..cells.len())];
        let b = cells[rng.random_range(0..cells.len())];
        if a != b && !held.contains(&(a, b)) {
            return (a, b);
        }
    }
}

/// Discrete grid world: ε-greedy (0.2) trips to random targets, actions as indices 0..4.
fn discrete_data(rng: &mut ChaCha8Rng, held: &[Trip]) -> D4rlDataset {
    let mut d = new_dataset(1);
    for _ in 0..600 {
        let (mut at, target) = trip(rng, held);
        for t in 0..40 {
            let m =
                if rng.random_bool(0.2) { rng.random_range(0..4) } else { greedy_move(at, target) };
            let next = (at.0 + MOVES[m].0, at.1 + MOVES[m].1);
            let done = next == target || t == 39;
            push(&mut d, [at.0 as f32, at.1 as f32], &[m as f32], false);
            if free(next.0, next.1) {
                at = next;
            }
            if done {
                push(&mut d, [at.0 as f32, at.1 as f32], &[0.0], true);
                break;
            }
        }
    }
    d
}

/// Continuous point maze: a noisy controller drives toward the next cell of a shortest path;
/// each step moves up to 0.5 per axis, and a move into a wall or out of the grid is refused.
fn continuous_data(rng: &mut ChaCha8Rng, held: &[Trip]) -> D4rlDataset {
    let mut d = new_dataset(2);
    let cell_of = |p: [f32; 2]| (p[0].round() as i64, p[1].round() as i64);
    for _ in 0..1500 {
        let (start, target) = trip(rng, held);
        let mut p = [
            start.0 as f32 + rng.random_range(-0.3..0.3),
            start.1 as f32 + rng.random_range(-0.3..0.3),
        ];
        for t in 0..60 {
            let at = cell_of(p);
            let way = if at == target {
                target
            } else {
                let m = greedy_move(at, target);
                (at.0 + MOVES[m].0, at.1 + MOVES[m].1)
            };
            let a = [0, 1].map(|i| {
                let w = if i == 0 { way.0 } else { way.1 } as f32;
                ((w - p[i]) * 2.0 + rng.random_range(-0.6..0.6)).clamp(-1.0, 1.0)
            });
            let mut next = p;
            for i in 0..2 {
                let mut q = next;
                q[i] += 0.5 * a[i];
                let c = cell_of(q);
                if free(c.0, c.1) {
                    next = q;
                }
            }
            let reached = (next[0] - target.0 as f32).hypot(next[1] - target.1 as f32) < 0.3;
            push(&mut d, p, &a, false);
            p = next;
            if reached || t == 59 {
                push(&mut d, p, &[0.0, 0.0], true);
                break;
            }
        }
    }
    d
}

/// Spearman's rank correlation (average ranks for ties).
fn spearman(a: &[f64], b: &[f64]) -> f64 {
    fn ranks(x: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..x.len()).collect();
        idx.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
                j += 1;
            }
            for k in i..=j {
                r[idx[k]] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(&ra), mean(&rb));
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    cov / (var(&ra, ma) * var(&rb, mb)).sqrt()
}

fn config(out: &Path, extra: &str) -> (CriticConfig, Place) {
    let text = format!(
        r#"
[run]
out = "{}"
seed = 1
threads = 2

[data]
path = "synthetic"
goal_dims = 2
stride = 1
future_goal_prob = 0.8

[critic]
hidden = 128
layers = 2
bins = 32
{extra}

[train]
steps = 3000
batch_size = 256
log_every = 500
checkpoint_every = 3000
"#,
        out.display()
    );
    CriticConfig::from_toml(&text, "test.toml").unwrap()
}

/// Trains a critic on `data` and returns Spearman's ρ between its distances and BFS's over the
/// held-out pairs (positions jittered within their cells for continuous data).
fn trained_rank_correlation(
    (cfg, place): (CriticConfig, Place),
    data: &D4rlDataset,
    discrete: bool,
    held: &[Trip],
    rng: &mut ChaCha8Rng,
) -> f64 {
    let sampling = GoalSampling {
        stride: cfg.data.stride,
        bins: cfg.critic.bins as usize,
        future_goal_prob: cfg.data.future_goal_prob,
    };
    let transitions =
        GoalTransitions::new(data, Segmentation::Flags, 2, discrete, sampling, "synthetic".into())
            .unwrap();
    let mut trainer = Trainer::new(Critic::new(cfg, transitions).unwrap(), &place).unwrap();
    let ckpt = trainer.run(|_| {}).unwrap();
    let critic = DistanceCritic::load(&ckpt, None).unwrap();
    let jitter = |rng: &mut ChaCha8Rng| if discrete { 0.0 } else { rng.random_range(-0.25..0.25) };
    let (mut predicted, mut truth) = (Vec::new(), Vec::new());
    for &(a, b) in held {
        let from = [a.0 as f32 + jitter(rng), a.1 as f32 + jitter(rng)];
        let to = [b.0 as f32 + jitter(rng), b.1 as f32 + jitter(rng)];
        predicted.push(f64::from(critic.pairwise(&from, &to)[0]));
        truth.push(f64::from(bfs(a)[&b]));
    }
    let rho = spearman(&predicted, &truth);
    eprintln!("Spearman ρ = {rho:.3} over {} held-out pairs", held.len());
    rho
}

#[test]
fn d4pg_distances_rank_like_bfs_on_held_out_pairs() {
    let _rng = exclusive();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let held = held_out(&mut rng);
    let data = continuous_data(&mut rng, &held);
    let dir = tempfile::tempdir().unwrap();
    // Table 7's learning rates are for 1e5+ updates; this short run learns faster.
    let (mut cfg, place) = config(dir.path(), "");
    cfg.train.critic_lr = 1e-3;
    cfg.train.actor_lr = 1e-3;
    let rho = trained_rank_correlation((cfg, place), &data, false, &held, &mut rng);
    assert!(rho >= 0.9, "Spearman {rho} over {} held-out pairs", held.len());
}

#[test]
fn iqn_distances_rank_like_bfs_on_held_out_pairs() {
    let _rng = exclusive();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let held = held_out(&mut rng);
    let data = discrete_data(&mut rng, &held);
    let dir = tempfile::tempdir().unwrap();
    let (mut cfg, place) = config(dir.path(), "algorithm = \"iqn\"\nactions = 4");
    cfg.train.critic_lr = 1e-3; // Table 7's 3e-4 is for long runs, as above
    cfg.train.batch_size = 128;
    cfg.train.steps = 2000;
    cfg.train.checkpoint_every = 2000;
    let rho = trained_rank_correlation((cfg, place), &data, true, &held, &mut rng);
    assert!(rho >= 0.9, "Spearman {rho} over {} held-out pairs", held.len());
}

#[test]
fn critic_config_errors_name_the_field() {
    let base = "[run]\nout = \"x\"\n[data]\npath = \"d.hdf5\"\ngoal_dims = 2\n";
    let err = |extra: &str| {
        CriticConfig::from_toml(&format!("{base}{extra}"), "c.toml").unwrap_err().to_string()
    };
    assert!(err("[critic]\nalgorithm = \"iqn\"\n").contains("critic.actions"));
    assert!(err("[critic]\nactions = 4\n").contains("critic.actions"));
    assert!(err("[critic]\nbins = 1\n").contains("critic.bins"));
    assert!(err("[train]\ntarget_update_rate = 1.5\n").contains("train.target_update_rate"));
    assert!(err("[critic]\nalgorithm = \"sac\"\n").contains("c.toml"));
}
