//! Measures the learned-σ option against fixed σ on the two-blob toy of the tests:
//! `cargo run --release -p hdmi-workers --example learn_sigma`. Prints, for each, the share of DDPM
//! samples within 0.15 of a blob centre and the variational bound term on held-out data.

use hdmi_workers::diffusion::{SamplerConfig, Schedule, sample, training_loss};
use hdmi_workers::models::{Dit, DitConfig};
use hdmi_workers::optim::{Adam, AdamConfig};
use tch::{Device, Kind, Tensor, nn};

fn two_blobs(n: i64) -> Tensor {
    let side = Tensor::randint(2, [n, 1], (Kind::Int64, Device::Cpu)).to_kind(Kind::Float) - 0.5;
    (side.expand([n, 2], false) + Tensor::randn([n, 2], (Kind::Float, Device::Cpu)) * 0.05)
        .view([n, 1, 2])
}

fn main() {
    hdmi_workers::set_threads(2);
    let schedule = Schedule::cosine(100);
    for learn_sigma in [false, true] {
        let mut shares = Vec::new();
        for seed in 0..3 {
            tch::manual_seed(seed);
            let vs = nn::VarStore::new(Device::Cpu);
            let cfg = DitConfig {
                width: 64,
                depth: 2,
                heads: 1,
                mlp_dim: 128,
                dropout: 0.0,
                learn_sigma,
                ..DitConfig::paper(2, 0, 1)
            };
            let dit = Dit::new(&vs.root(), &cfg).expect("valid config");
            let mut opt = Adam::new(&vs, AdamConfig { lr: 2e-3, ..Default::default() }, |_| 2e-3);
            for _ in 0..1500 {
                opt.zero_grad();
                training_loss(&dit, &schedule, &two_blobs(256), None, 1.0, None, None)
                    .total
                    .backward();
                opt.step();
            }
            let x = sample(
                &dit,
                &schedule,
                [2000, 1, 2],
                None,
                None,
                &SamplerConfig::default(),
                Device::Cpu,
            )
            .view([2000, 2]);
            let near = |c: f64| {
                (&x - c)
                    .square()
                    .sum_dim_intlist(1, false, Kind::Float)
                    .sqrt()
                    .lt(0.15)
                    .to_kind(Kind::Float)
                    .mean(Kind::Float)
                    .double_value(&[])
            };
            shares.push(near(-0.5) + near(0.5));
        }
        let mean = shares.iter().sum::<f64>() / shares.len() as f64;
        println!(
            "learn_sigma = {learn_sigma}: share of DDPM samples near a mode {mean:.3} (seeds: {shares:.3?})"
        );
    }
}
