//! Independent reference: a NumPy implementation of the DiT forward pass and of the DDPM and DDIM
//! steps (`tests/reference/dit_numpy.py`), loaded with the same safetensors weights and inputs,
//! gives the same outputs to 1e-5.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::path::Path;
use std::process::Command;

use hdmi_workers::diffusion::sampler::{self, Prediction};
use hdmi_workers::diffusion::{Method, NoiseModel, SamplerConfig, Schedule};
use hdmi_workers::models::{Dit, DitConfig};
use tch::{Device, Kind, Tensor, nn};

#[test]
fn dit_and_samplers_match_numpy() {
    tch::manual_seed(11);
    let dir = tempfile::tempdir().unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = DitConfig {
        x_dim: 3,
        cond_dim: 2,
        horizon: 6,
        width: 16,
        depth: 2,
        heads: 2,
        mlp_dim: 32,
        dropout: 0.1,
        learn_sigma: true,
        freq_dim: 32,
    };
    let dit = Dit::new(&vs.root(), &cfg).unwrap();
    // Random weights everywhere, so the zero-initialized layers are exercised too.
    tch::no_grad(|| {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (_, mut t) in vars {
            t.copy_(&(t.randn_like() * 0.15));
        }
    });
    vs.save(dir.path().join("dit.safetensors")).unwrap();

    let opts = (Kind::Float, Device::Cpu);
    let x = Tensor::randn([2, 5, 3], opts);
    let k = Tensor::from_slice(&[3i64, 77]);
    let y = Tensor::rand([2, 2], opts);
    let keep = Tensor::from_slice(&[true, false]);
    let out = dit.forward(&x, &k, Some(&y), Some(&keep), false);

    let schedule = Schedule::cosine(100);
    let sampler_cfg = SamplerConfig { temperature: 0.7, ..Default::default() };
    let parts = out.split(3, -1);
    let pred = Prediction { eps: parts[0].shallow_clone(), v: Some(parts[1].shallow_clone()) };
    let noise = Tensor::randn([2, 5, 3], opts);
    let ddpm = sampler::ddpm_step(&schedule, &x, 77, &pred, &noise, &sampler_cfg);
    let ddim_cfg = SamplerConfig { method: Method::Ddim { steps: 10, eta: 0.3 }, ..sampler_cfg };
    let ddim = sampler::ddim_step(&schedule, &x, 77, Some(55), &pred.eps, &noise, &ddim_cfg);
    let ddim_last = sampler::ddim_step(&schedule, &x, 11, None, &pred.eps, &noise, &ddim_cfg);
    let guided = sampler::guide(&parts[0], &(&parts[0] * 0.5), 1.6);

    let io: Vec<(&str, Tensor)> = vec![
        ("x", x),
        ("k", k),
        ("y", y),
        ("keep", keep.to_kind(Kind::Float)),
        ("out", out),
        ("noise", noise),
        ("ddpm_77", ddpm),
        ("ddim_77_55", ddim),
        ("ddim_11_end", ddim_last),
        ("guided", guided),
    ];
    Tensor::write_safetensors(&io, dir.path().join("io.safetensors")).unwrap();
    std::fs::write(dir.path().join("config.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    assert!(dit.learns_sigma());

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/dit_numpy.py");
    let python = std::env::var("HDMI_PYTHON").expect("HDMI_PYTHON is set (ops/setup.sh's venv)");
    let run = Command::new(python).arg(script).arg(dir.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}{}", String::from_utf8_lossy(&run.stderr));
    assert!(stdout.contains("all match"), "{stdout}");
    eprint!("{stdout}");
}
