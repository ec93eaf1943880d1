//! DiT training and sampling speed on CPU (`cargo bench -p hdmi-workers --bench dit`;
//! `ops/bench/workers.sh` runs it beside the same model in PyTorch eager Python).
//!
//! Training: ε-prediction loss on (32, 20, 4) windows (22 tokens with the step and condition
//! tokens), backward, Adam; steps/s as the median of 5 runs of 40 steps. Sampling: one plan
//! (batch 1) and 64 plans (batch 64), DDPM-100 and DDIM-10; milliseconds, median of 5.

use std::time::Instant;

use hdmi_workers::diffusion::{Method, SamplerConfig, Schedule, sample, training_loss};
use hdmi_workers::models::{Dit, DitConfig};
use hdmi_workers::optim::{Adam, AdamConfig};
use tch::{Device, Kind, Tensor, nn};

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() {
    let threads =
        std::env::var("HDMI_BENCH_THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(2);
    hdmi_workers::set_threads(threads);
    tch::manual_seed(0);
    let schedule = Schedule::cosine(100);
    let mut json = Vec::new();
    for (name, cfg) in
        [("paper", DitConfig::paper(4, 0, 20)), ("laptop", DitConfig::laptop(4, 0, 20))]
    {
        let vs = nn::VarStore::new(Device::Cpu);
        let dit = Dit::new(&vs.root(), &cfg).expect("valid config");
        let mut opt = Adam::new(&vs, AdamConfig::default(), |_| AdamConfig::default().lr);
        let x0 = Tensor::rand([32, 20, 4], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let mut step = || {
            opt.zero_grad();
            let loss = training_loss(&dit, &schedule, &x0, None, 1.0, None, None).total;
            loss.backward();
            opt.step();
        };
        for _ in 0..10 {
            step();
        }
        let rate = median(
            (0..5)
                .map(|_| {
                    let t = Instant::now();
                    for _ in 0..40 {
                        step();
                    }
                    40.0 / t.elapsed().as_secs_f64()
                })
                .collect(),
        );
        println!(
            "{name:<7} DiT ({} params): {rate:7.1} training steps/s (batch 32, 20 states, {threads} threads)",
            vs.trainable_variables().iter().map(|t| t.numel()).sum::<usize>()
        );
        json.push(format!("\"train_{name}\":{rate:.2}"));

        for (label, method) in
            [("ddpm100", Method::Ddpm), ("ddim10", Method::Ddim { steps: 10, eta: 0.0 })]
        {
            for batch in [1i64, 64] {
                let cfg = SamplerConfig { method, ..Default::default() };
                let _ = sample(&dit, &schedule, [batch, 20, 4], None, None, &cfg, Device::Cpu);
                let ms = median(
                    (0..5)
                        .map(|_| {
                            let t = Instant::now();
                            let _ = sample(
                                &dit,
                                &schedule,
                                [batch, 20, 4],
                                None,
                                None,
                                &cfg,
                                Device::Cpu,
                            );
                            t.elapsed().as_secs_f64() * 1e3
                        })
                        .collect(),
                );
                println!("{name:<7} {label:<8} batch {batch:>2}: {ms:8.2} ms per call");
                json.push(format!("\"{name}_{label}_b{batch}_ms\":{ms:.3}"));
            }
        }
    }
    println!("BENCH_JSON {{{}}}", json.join(","));
}
