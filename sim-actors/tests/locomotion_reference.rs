//! Independent reference for the locomotion envs: gymnasium's own `Hopper-v4`, `Walker2d-v4` and
//! `HalfCheetah-v4` (on the same MuJoCo 3.17 bindings) play episodes from many states with mixed
//! action streams (`tests/reference/replay_locomotion.py`), and hdmi's envs, reset to each
//! episode's start state and given the same actions, must produce the same observations, rewards,
//! terminations and truncations.
//!
//! Tolerance: 1e-9 × max(1, |value|) on every observation and reward. Both sides run the same
//! MuJoCo calls in the same order (reset, set state, forward, frame-skip steps), so they agree to the
//! last bit in practice; the tolerance leaves room only for the summation order of the control cost.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test
use std::path::{Path, PathBuf};
use std::process::Command;

use hdmi_sim::locomotion::{Body, CompiledBody, LocomotionEnv};

const TOLERANCE: f64 = 1e-9;

fn python() -> PathBuf {
    let py = std::env::var_os("HDMI_PYTHON")
        .expect("HDMI_PYTHON is set (run ops/setup.sh; .cargo/config.toml points at its venv)");
    let py = PathBuf::from(py);
    assert!(py.exists(), "{} does not exist: run ops/setup.sh", py.display());
    py
}

/// Records `episodes` gymnasium episodes of `body` and returns the file's values.
fn record(dir: &Path, body: Body, episodes: usize, max_steps: usize) -> Vec<f64> {
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/replay_locomotion.py");
    let out = dir.join(format!("{body}.f64"));
    let run = Command::new(python())
        .arg(script)
        .args(["--env", body.name(), "--seed", "3", "--out"])
        .arg(&out)
        .args(["--episodes", &episodes.to_string(), "--max-steps", &max_steps.to_string()])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{body}: {}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let bytes = std::fs::read(&out).unwrap();
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

fn close(ours: f64, theirs: f64) -> bool {
    (ours - theirs).abs() <= TOLERANCE * theirs.abs().max(1.0)
}

/// Replays every recorded episode through hdmi's env; returns (episodes, steps, terminations,
/// truncations, largest difference seen).
fn replay(body: Body, values: &[f64]) -> (usize, usize, usize, usize, f64) {
    let compiled = CompiledBody::load(body).unwrap();
    let mut env = LocomotionEnv::new(&compiled, 0);
    let (nq, nv, nu) = body.model_dims();
    let obs_dim = body.obs_dim();
    let mut obs = vec![0.0; obs_dim];
    let (mut at, mut episodes, mut steps, mut ends, mut truncations) = (0, 0, 0, 0, 0);
    let mut largest = 0.0f64;
    while at < values.len() {
        let n = values[at] as usize;
        let start = &values[at + 1..at + 1 + nq + nv];
        env.reset_to(&start[..nq], &start[nq..]).unwrap();
        at += 1 + nq + nv;
        for t in 0..n {
            let row = &values[at..at + nu + obs_dim + 3];
            let (action, rest) = row.split_at(nu);
            let (theirs, flags) = rest.split_at(obs_dim);
            let step = env.step(action);
            env.observe(&mut obs);
            let place = format!("{body} episode {episodes} step {t}");
            for (i, (o, g)) in obs.iter().zip(theirs).enumerate() {
                assert!(close(*o, *g), "{place}: observation {i} is {o}, gymnasium's {g}");
                largest = largest.max((o - g).abs());
            }
            assert!(
                close(step.reward, flags[0]),
                "{place}: reward {} vs {}",
                step.reward,
                flags[0]
            );
            largest = largest.max((step.reward - flags[0]).abs());
            assert_eq!(step.terminated, flags[1] > 0.5, "{place}: terminated");
            assert_eq!(step.truncated, flags[2] > 0.5, "{place}: truncated");
            ends += step.terminated as usize;
            truncations += step.truncated as usize;
            at += row.len();
        }
        episodes += 1;
        steps += n;
    }
    (episodes, steps, ends, truncations, largest)
}

#[test]
fn hdmi_locomotion_envs_step_as_gymnasiums_v4_envs() {
    let dir = tempfile::tempdir().unwrap();
    for (body, episodes, max_steps) in
        [(Body::Hopper, 160, 400), (Body::Walker2d, 160, 400), (Body::HalfCheetah, 24, 200)]
    {
        let values = record(dir.path(), body, episodes, max_steps);
        let (replayed, steps, ends, truncations, largest) = replay(body, &values);
        println!(
            "{body}: {replayed} episodes, {steps} steps, {ends} terminations, {truncations} \
             truncations; largest difference {largest:e}"
        );
        assert_eq!(replayed, episodes);
        assert!(steps >= 4000, "{body}: only {steps} steps compared");
        if body == Body::HalfCheetah {
            assert_eq!((ends, truncations), (0, 1), "one HalfCheetah episode runs to the limit");
        } else {
            assert!(ends > episodes / 2, "{body}: most random episodes end by falling ({ends})");
        }
    }
}
