//! Env stepping speed against raw `mj_step` on the same model, in one process.
//!
//! `cargo bench -p hdmi-sim --bench env_steps` (ops/bench/sim.sh runs it beside the Python
//! baseline). Each figure is the median of 7 runs; ratios are of medians.

use std::hint::black_box;
use std::time::Instant;

use hdmi_sim::{CompiledMaze, Maze2dEnv, VecEnv};
use mujoco_rs::prelude::MjData;

const REPEATS: usize = 7;

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Median steps per second of `run(steps)` over [`REPEATS`] runs.
fn rate(steps: usize, mut run: impl FnMut(usize)) -> f64 {
    run(steps / 10); // warm-up
    median(
        (0..REPEATS)
            .map(|_| {
                let t = Instant::now();
                run(steps);
                steps as f64 / t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// Actions that change every step, like a controller's, without an RNG in the loop.
#[inline]
fn action(t: usize) -> [f64; 2] {
    let x = t as f64 * 0.013;
    [x.sin(), (1.7 * x).cos()]
}

fn main() {
    let map = std::env::args()
        .nth(1)
        .filter(|a| !a.starts_with('-'))
        .unwrap_or_else(|| "maze2d-umaze".into());
    let compiled = CompiledMaze::by_name(&map).expect("known map");
    let steps = 400_000;

    let raw = {
        let mut data = MjData::new(compiled.model.clone());
        data.qpos_mut().copy_from_slice(&[3.0, 3.0]);
        rate(steps, |n| {
            for t in 0..n {
                data.ctrl_mut().copy_from_slice(&action(t));
                data.step();
            }
            black_box(data.qpos()[0]);
        })
    };
    let env = {
        let mut env = Maze2dEnv::new(&compiled, 0);
        rate(steps, |n| {
            for t in 0..n {
                let s = env.step(action(t));
                if s.truncated {
                    env.reset();
                }
                black_box(s.reward);
            }
        })
    };
    let vec_rate = |threads: usize, n_envs: usize| {
        let mut v = VecEnv::with_threads(&compiled, n_envs, 0, threads);
        rate(steps * threads, |n| {
            for t in 0..n / n_envs {
                for (i, a) in v.actions.chunks_exact_mut(2).enumerate() {
                    let [x, y] = action(t + i);
                    a[0] = x as f32;
                    a[1] = y as f32;
                }
                v.step();
            }
            black_box(v.rewards[0]);
        })
    };
    // The machine's own two-core ceiling: two threads each stepping their own env, no coordination.
    let two_alone = {
        let t = Instant::now();
        std::thread::scope(|scope| {
            for k in 0..2 {
                let compiled = &compiled;
                scope.spawn(move || {
                    let mut env = Maze2dEnv::new(compiled, k);
                    for t in 0..steps {
                        let s = env.step(action(t));
                        if s.truncated {
                            env.reset();
                        }
                        black_box(s.reward);
                    }
                });
            }
        });
        2.0 * steps as f64 / t.elapsed().as_secs_f64()
    };
    let vec1 = vec_rate(1, 64);
    let vec2 = vec_rate(2, 64);
    let vec2_256 = vec_rate(2, 256);

    println!("map {map}, median of {REPEATS} runs, steps/s");
    println!("raw mj_step, 1 thread          {raw:>12.0}");
    println!("Maze2dEnv::step, 1 thread      {env:>12.0}   ratio to raw mj_step {:.2}", env / raw);
    println!(
        "2 threads, own env each        {two_alone:>12.0}   ratio to raw mj_step {:.2} (the machine's 2-core ceiling)",
        two_alone / raw
    );
    println!(
        "VecEnv 64 envs, 1 thread       {vec1:>12.0}   ratio to raw mj_step {:.2}",
        vec1 / raw
    );
    println!(
        "VecEnv 64 envs, 2 threads      {vec2:>12.0}   ratio to raw mj_step {:.2}",
        vec2 / raw
    );
    println!(
        "VecEnv 256 envs, 2 threads     {vec2_256:>12.0}   ratio to raw mj_step {:.2}",
        vec2_256 / raw
    );
    println!(
        "BENCH_JSON {{\"raw\":{raw:.0},\"env\":{env:.0},\"vec1\":{vec1:.0},\"vec2\":{vec2:.0},\"vec2_256\":{vec2_256:.0},\"two_alone\":{two_alone:.0}}}"
    );
}
