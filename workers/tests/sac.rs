//! SAC (workers/src/sac) against an independent numpy reference of its losses, and the update's
//! own bookkeeping (target critics, α, determinism).

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::path::{Path, PathBuf};
use std::process::Command;

use hdmi_workers::sac::{Batch, ReplayBuffer, Sac, SacConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

const OBS: i64 = 5;
const ACT: i64 = 3;

fn python() -> PathBuf {
    let py = std::env::var_os("HDMI_PYTHON")
        .expect("HDMI_PYTHON is set (run ops/setup.sh; .cargo/config.toml points at its venv)");
    PathBuf::from(py)
}

fn small() -> SacConfig {
    SacConfig { hidden: 32, batch_size: 16, buffer_size: 1000, ..SacConfig::default() }
}

fn learner(seed: u64) -> Sac {
    Sac::new(small(), OBS, ACT, Device::Cpu, seed).unwrap()
}

/// A buffer of random transitions, some terminal.
fn buffer(seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = ReplayBuffer::new(1000, OBS as usize, ACT as usize);
    for _ in 0..200 {
        let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
        let (obs, action, next) = (v(5), v(3), v(5));
        let reward = obs[0] - 0.5 * action[1];
        b.push(&obs, &action, reward, &next, next[4] > 0.7).unwrap();
    }
    b
}

fn tensor_json(t: &Tensor) -> serde_json::Value {
    let values = Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap();
    serde_json::json!({ "shape": t.size(), "values": values })
}

fn rows(t: &Tensor) -> serde_json::Value {
    let values = Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap();
    let size = t.size();
    if size.len() == 1 {
        return serde_json::json!(values);
    }
    serde_json::json!(values.chunks(size[1] as usize).collect::<Vec<_>>())
}

#[test]
fn sac_losses_match_a_numpy_reference() {
    let mut sac = learner(1);
    let data = buffer(2);
    // A few updates first, so that the targets differ from the critics and α from 1.
    for k in 0..5 {
        let idx: Vec<usize> = (0..16).map(|i| (i * 7 + k) % data.len()).collect();
        sac.update(&data.batch(&idx, Device::Cpu)).unwrap();
    }
    let idx: Vec<usize> = (0..16).map(|i| i * 11 % data.len()).collect();
    let batch = data.batch(&idx, Device::Cpu);
    let eps = Tensor::randn([16, ACT], (Kind::Float, Device::Cpu));
    let eps_next = Tensor::randn([16, ACT], (Kind::Float, Device::Cpu));
    let ours = sac.measure(&batch, &eps, &eps_next);

    let variables: serde_json::Map<String, serde_json::Value> =
        sac.variables().iter().map(|(n, t)| (n.clone(), tensor_json(t))).collect();
    let input = serde_json::json!({
        "variables": variables,
        "batch": {
            "obs": rows(&batch.obs), "actions": rows(&batch.actions), "rewards": rows(&batch.rewards),
            "next_obs": rows(&batch.next_obs), "terminals": rows(&batch.terminals),
        },
        "eps": rows(&eps), "eps_next": rows(&eps_next),
        "gamma": sac.config().gamma, "target_entropy": -(ACT as f64),
    });
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sac.json");
    std::fs::write(&path, serde_json::to_vec(&input).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/sac_numpy.py");
    let out = Command::new(python()).arg(script).arg("--input").arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let numpy: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ours = serde_json::to_value(ours).unwrap();
    assert!(numpy["alpha"].as_f64().unwrap() != 1.0, "α moved in the warm-up updates");
    for key in ["critic", "actor", "alpha_loss", "alpha", "log_pi", "q"] {
        let (a, b) = (ours[key].as_f64().unwrap(), numpy[key].as_f64().unwrap());
        assert!((a - b).abs() <= 2e-5 * b.abs().max(1.0), "{key}: ours {a}, numpy {b}");
    }
}

#[test]
fn an_update_moves_the_targets_by_tau_and_is_a_function_of_the_seed() {
    let data = buffer(3);
    let run = |seed: u64| {
        let mut sac = learner(seed);
        let before: Vec<(String, Tensor)> =
            sac.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
        let idx = sac.draw_indices(data.len(), 16);
        let losses = sac.update(&data.batch(&idx, Device::Cpu)).unwrap();
        let after = sac.variables();
        let find = |v: &[(String, Tensor)], name: &str| {
            v.iter().find(|(n, _)| n == name).unwrap().1.shallow_clone()
        };
        // target ← (1 − τ)·target + τ·critic, with the critic as updated.
        for (name, old) in before.iter().filter(|(n, _)| n.starts_with("target.")) {
            let live = find(&after, name.trim_start_matches("target."));
            let expected = old * (1.0 - 0.005) + live * 0.005;
            let diff = (find(&after, name) - expected).abs().max().double_value(&[]);
            assert!(diff < 1e-7, "{name}: {diff}");
        }
        // Only the entropy gap moves α: log π above −|A| means α falls, below means it rises.
        let log_alpha = find(&after, "log_alpha").double_value(&[0]);
        assert_eq!(log_alpha < 0.0, losses.log_pi > -(ACT as f64), "{losses:?}");
        (
            losses.critic,
            Vec::<f32>::try_from(find(&after, "actor.l0.weight").flatten(0, -1)).unwrap(),
        )
    };
    assert_eq!(run(4), run(4));
    assert_ne!(run(4).1, run(5).1);
}

#[test]
fn repeated_updates_fit_the_critics_to_a_fixed_batch() {
    let mut sac = learner(6);
    let data = buffer(7);
    let idx: Vec<usize> = (0..16).collect();
    let batch: Batch = data.batch(&idx, Device::Cpu);
    let first = sac.update(&batch).unwrap().critic;
    let mut last = first;
    for _ in 0..300 {
        last = sac.update(&batch).unwrap().critic;
    }
    assert!(last < 0.2 * first, "critic loss {first} → {last}");
}

#[test]
fn bad_settings_and_shapes_are_named() {
    let bad = SacConfig { gamma: 1.0, ..small() };
    let e = Sac::new(bad, OBS, ACT, Device::Cpu, 0).err().unwrap();
    assert!(e.to_string().contains("sac.gamma"), "{e}");
    let bad = SacConfig { batch_size: 2000, ..small() };
    let e = Sac::new(bad, OBS, ACT, Device::Cpu, 0).err().unwrap();
    assert!(e.to_string().contains("sac.batch_size"), "{e}");
    let mut sac = learner(0);
    assert!(sac.act(&[0.0; 7], false).is_err());
    let a = sac.act(&[0.1; 10], false).unwrap();
    assert_eq!(a.len(), 6);
    assert!(a.iter().all(|x| x.abs() < 1.0), "tanh keeps actions in (−1, 1): {a:?}");
    let mean = sac.act(&[0.1; 10], true).unwrap();
    assert_eq!(mean[..3], mean[3..], "the same state, the same mean action");
}

/// The locomotion vector env in process, as the sim actor's step service answers.
struct InProcess(hdmi_sim::VecEnv<hdmi_sim::LocomotionEnv>);

impl hdmi_workers::sac::online::Envs for InProcess {
    fn batch(&self) -> usize {
        self.0.len()
    }

    fn step(&mut self, actions: &[f32]) -> hdmi_workers::Result<hdmi_shared::sim::StepBatch> {
        let v = &mut self.0;
        v.actions.copy_from_slice(actions);
        v.step();
        let flag = |f: &[u8]| f.iter().map(|&x| x == 1).collect();
        Ok(hdmi_shared::sim::StepBatch {
            observations: v.observations.clone(),
            rewards: v.rewards.clone(),
            dones: flag(&v.dones),
            terminals: flag(&v.terminals),
            final_observations: v.final_observations.clone(),
        })
    }
}

/// SAC learns to hop: after 4000 transitions (from 4 hoppers, one update each) the mean-action
/// policy's return on 8 fresh episodes is far above random play's (about 18) and above what the
/// untrained policy's mean action gets on the same episodes.
#[test]
fn sac_learns_to_hop() {
    use hdmi_sim::locomotion::{Body, CompiledBody};
    use hdmi_workers::sac::online::{Online, evaluate};
    hdmi_workers::set_threads(1);
    let body = CompiledBody::load(Body::Hopper).unwrap();
    let (o, a) = (Body::Hopper.obs_dim(), Body::Hopper.act_dim());
    let cfg =
        SacConfig { hidden: 64, batch_size: 128, buffer_size: 100_000, ..SacConfig::default() };
    let sac = Sac::new(cfg, o as i64, a as i64, Device::Cpu, 0).unwrap();
    let mut envs = InProcess(hdmi_sim::VecEnv::locomotion(&body, 4, 0, 1));
    let mut online = Online::new(sac, envs.0.observations.clone(), o, a);
    let score = |sac: &mut Sac| {
        let mut eval = InProcess(hdmi_sim::VecEnv::locomotion(&body, 8, 99, 1));
        let first = eval.0.observations.clone();
        let r = evaluate(sac, &mut eval, first).unwrap();
        r.iter().sum::<f64>() / r.len() as f64
    };
    let untrained = score(&mut online.sac);
    while online.transitions() < 4000 {
        online.step(&mut envs, 1000).unwrap();
    }
    let trained = score(&mut online.sac);
    // Updates start with the step that fills the buffer to 1000: 4 per step from then on.
    assert_eq!(online.sac.updates(), 4000 - 1000 + 4);
    println!("untrained {untrained:.1}, trained {trained:.1}");
    assert!(online.episodes.iter().all(|e| e.terminal || e.len == 1000));
    assert!(
        trained > 100.0 && trained > untrained + 50.0,
        "untrained {untrained:.1}, trained {trained:.1}"
    );
}

/// A learner saved and loaded mid-run continues exactly as one that never stopped: the same
/// variables after the same updates, the same noise, the same losses.
#[test]
fn a_saved_learner_resumes_bit_for_bit() {
    let data = buffer(8);
    let run = |sac: &mut Sac, updates: usize| {
        let mut losses = Vec::new();
        for _ in 0..updates {
            let idx = sac.draw_indices(data.len(), 16);
            losses.push(sac.update(&data.batch(&idx, Device::Cpu)).unwrap().critic);
        }
        losses
    };
    let flat = |sac: &Sac| -> Vec<(String, Vec<f32>)> {
        sac.variables()
            .into_iter()
            .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
            .collect()
    };
    let mut whole = learner(9);
    let losses = run(&mut whole, 40);

    let mut first = learner(9);
    let mut resumed_losses = run(&mut first, 15);
    let dir = tempfile::tempdir().unwrap();
    first.save(dir.path()).unwrap();
    drop(first);
    let mut resumed = Sac::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(resumed.updates(), 15);
    resumed_losses.extend(run(&mut resumed, 25));
    assert_eq!(resumed_losses, losses);
    assert_eq!(flat(&resumed), flat(&whole));
    assert_eq!(resumed.act(&[0.3; 5], false).unwrap(), whole.act(&[0.3; 5], false).unwrap());

    // A damaged state is refused, naming the file.
    std::fs::write(dir.path().join("sac.safetensors"), b"truncated").unwrap();
    let e = Sac::load(dir.path(), Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("sac.safetensors"), "{e}");
}
