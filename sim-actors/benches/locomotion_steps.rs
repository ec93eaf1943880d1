//! Locomotion env speed against raw `mj_step` on the same model, in one process.
//!
//! `cargo bench -p hdmi-sim --bench locomotion_steps` (ops/bench/locomotion.sh runs it beside
//! gymnasium's v4 envs in Python). Each figure is the median of 7 runs; ratios are of medians.
//!
//! The raw loop does the physics the env does and nothing else: `ctrl`, `frame_skip` × `mj_step`,
//! and a reset (`mj_resetData`, the initial state, `mj_forward`) wherever the env would end the
//! episode, so both step the same kind of states (upright bodies; a fallen one is reset).

use std::hint::black_box;
use std::time::Instant;

use hdmi_sim::VecEnv;
use hdmi_sim::locomotion::{Body, CompiledBody, LocomotionEnv, TIME_LIMIT};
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

/// Actions that change every step, without an RNG in the loop.
#[inline]
fn action(t: usize, out: &mut [f64]) {
    for (i, a) in out.iter_mut().enumerate() {
        *a = (t as f64 * 0.013 * (1.0 + i as f64) + i as f64).sin();
    }
}

struct Rates {
    raw: f64,
    env: f64,
    vec1: f64,
    vec2: f64,
    two_alone: f64,
}

fn measure(body: Body, steps: usize) -> Rates {
    let compiled = CompiledBody::load(body).expect("ops/setup.sh installs the model files");
    let mut a = vec![0.0; body.act_dim()];

    let raw = {
        let mut data = MjData::new(compiled.model.clone());
        let mut elapsed = 0;
        rate(steps, |n| {
            for t in 0..n {
                action(t, &mut a);
                data.ctrl_mut().copy_from_slice(&a);
                for _ in 0..body.frame_skip() {
                    data.step();
                }
                elapsed += 1;
                if !body.is_healthy(data.qpos(), data.qvel()) || elapsed >= TIME_LIMIT {
                    data.reset();
                    data.qpos_mut().copy_from_slice(compiled.init_qpos());
                    data.qvel_mut().copy_from_slice(compiled.init_qvel());
                    data.forward();
                    elapsed = 0;
                }
            }
            black_box(data.qpos()[0]);
        })
    };
    let lone_env = |seed: u64, n: usize| {
        let mut env = LocomotionEnv::new(&compiled, seed);
        let mut a = vec![0.0; body.act_dim()];
        let mut obs = vec![0.0; body.obs_dim()];
        for t in 0..n {
            action(t, &mut a);
            let s = env.step(&a);
            env.observe(&mut obs);
            if s.terminated || s.truncated {
                env.reset();
            }
            black_box((s.reward, obs[0]));
        }
    };
    let env = rate(steps, |n| lone_env(0, n));
    let vec_rate = |threads: usize, n_envs: usize| {
        let mut v = VecEnv::locomotion(&compiled, n_envs, 0, threads);
        let mut a = vec![0.0; body.act_dim()];
        rate(steps * threads, |n| {
            for t in 0..n / n_envs {
                for (i, row) in v.actions.chunks_exact_mut(body.act_dim()).enumerate() {
                    action(t + i, &mut a);
                    row.iter_mut().zip(&a).for_each(|(r, x)| *r = *x as f32);
                }
                v.step();
            }
            black_box(v.rewards[0]);
        })
    };
    // The machine's two-core ceiling: two threads each stepping their own env, no coordination.
    let two_alone = {
        let t = Instant::now();
        std::thread::scope(|scope| {
            for k in 0..2 {
                let lone_env = &lone_env;
                scope.spawn(move || lone_env(k, steps));
            }
        });
        2.0 * steps as f64 / t.elapsed().as_secs_f64()
    };
    Rates { raw, env, vec1: vec_rate(1, 64), vec2: vec_rate(2, 64), two_alone }
}

fn main() {
    let steps = 30_000;
    let mut json = Vec::new();
    println!("median of {REPEATS} runs, env steps/s (one env step = frame_skip MuJoCo steps)");
    for body in Body::ALL {
        let r = measure(body, steps);
        println!("{body}");
        println!("  raw mj_step × {}, 1 thread      {:>10.0}", body.frame_skip(), r.raw);
        println!(
            "  LocomotionEnv::step, 1 thread  {:>10.0}   ratio to raw mj_step {:.2}",
            r.env,
            r.env / r.raw
        );
        println!(
            "  2 threads, own env each        {:>10.0}   ratio to raw mj_step {:.2} (the 2-core ceiling)",
            r.two_alone,
            r.two_alone / r.raw
        );
        println!(
            "  VecEnv 64 envs, 1 thread       {:>10.0}   ratio to raw mj_step {:.2}",
            r.vec1,
            r.vec1 / r.raw
        );
        println!(
            "  VecEnv 64 envs, 2 threads      {:>10.0}   ratio to raw mj_step {:.2}",
            r.vec2,
            r.vec2 / r.raw
        );
        json.push(format!(
            "\"{body}\":{{\"raw\":{:.0},\"env\":{:.0},\"vec1\":{:.0},\"vec2\":{:.0},\"two_alone\":{:.0}}}",
            r.raw, r.env, r.vec1, r.vec2, r.two_alone
        ));
    }
    println!("BENCH_JSON {{{}}}", json.join(","));
}
