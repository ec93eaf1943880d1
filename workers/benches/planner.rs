//! HDMI planner speed with trained levels (issue 6's speed table): decisions per second per env
//! at batch 1 and 64, with DDIM-10 and DDPM-100 at both levels, the trajectory level re-planning
//! every step as in the laptop config. Planning only (the observations stay put; env stepping is
//! the sim actor's and is measured in sim-actors' benchmark). 1 libtorch thread, as evaluation
//! tasks run.
//!
//!   HDMI_BENCH_JOB=runs/jobs/NNNN-umaze-laptop cargo bench -p hdmi-workers --bench planner
//!
//! The job folder is a finished `hdmi run configs/umaze-laptop.toml`: its `tasks/train-goal`,
//! `tasks/train-trajectory` and `tasks/train-inverse` hold the checkpoints.

#![allow(clippy::unwrap_used)] // a benchmark: a failed unwrap is a failed run

use std::path::Path;
use std::time::Instant;

use hdmi_workers::diffusion::{Method, SamplerConfig};
use hdmi_workers::planner::{ActionRule, HdmiPlanner, HdmiPlannerConfig, LevelSampling, Policy};
use hdmi_workers::train::checkpoint;
use hdmi_workers::train::{InverseLearner, LevelDiffuser, load_ema};

fn sampling(method: Method) -> LevelSampling {
    LevelSampling {
        sampler: SamplerConfig { method, temperature: 0.5, ..Default::default() },
        replan_every: 1,
        warm_start: 0.0,
    }
}

fn main() {
    let Ok(job) = std::env::var("HDMI_BENCH_JOB") else {
        eprintln!(
            "set HDMI_BENCH_JOB to a finished umaze-laptop job folder (runs/jobs/NNNN-umaze-laptop)"
        );
        return;
    };
    tch::set_num_threads(1);
    let tasks = Path::new(&job).join("tasks");
    let latest = |name: &str| {
        checkpoint::latest(&tasks.join(name))
            .unwrap_or_else(|| panic!("{}: no checkpoint", tasks.join(name).display()))
    };
    for (label, method) in
        [("DDIM-10", Method::Ddim { steps: 10, eta: 0.0 }), ("DDPM-100", Method::Ddpm)]
    {
        for batch in [1usize, 64] {
            let cfg = HdmiPlannerConfig {
                goal: LevelSampling { replan_every: 0, ..sampling(method) },
                trajectory: sampling(method),
                action: ActionRule::Track,
                ..Default::default()
            };
            let mut p = HdmiPlanner::new(
                cfg,
                load_ema::<LevelDiffuser>(&latest("train-goal"), None).unwrap(),
                load_ema::<LevelDiffuser>(&latest("train-trajectory"), None).unwrap(),
                load_ema::<InverseLearner>(&latest("train-inverse"), None).unwrap(),
                0,
            )
            .unwrap();
            // Starts spread along the bottom row of maze2d-umaze, at rest, all sent to (1, 1).
            let obs: Vec<f32> = (0..batch)
                .flat_map(|i| [3.0, 1.0 + 2.0 * i as f32 / batch.max(2) as f32, 0.0, 0.0])
                .collect();
            let goals: Vec<f32> = (0..batch).flat_map(|_| [1.0, 1.0]).collect();
            p.reset(&obs, &goals).unwrap();
            p.act(&obs).unwrap(); // the goal level's first plan, and warm-up
            let calls = if label == "DDPM-100" { 10 } else { 50 };
            let mut times = Vec::new();
            for _ in 0..3 {
                let t = Instant::now();
                for _ in 0..calls {
                    p.act(&obs).unwrap();
                }
                times.push(t.elapsed().as_secs_f64() / calls as f64);
            }
            times.sort_by(f64::total_cmp);
            let per_call = times[1];
            println!(
                "planner {label}, batch {batch}: {:.1} ms per decision, {:.1} decisions/s per env, {:.0} env decisions/s in all",
                1000.0 * per_call,
                1.0 / per_call,
                batch as f64 / per_call
            );
        }
    }
}
