//! Planner speed with trained models (issue 6's speed table, issue 25's): decisions per second
//! per env of HDMI's planner and, where the job trained one, the flat baseline's (Decision-
//! Diffuser style), at batch 1, 10 and 64, with DDIM-10 and DDPM-100 at every level, the
//! trajectory level (and the flat model) re-planning every step as in the laptop configs.
//! Planning only (the observations stay put; env stepping is the sim actor's and is measured in
//! sim-actors' benchmark). 1 libtorch thread, as evaluation tasks run.
//!
//!   HDMI_BENCH_JOB=runs/jobs/NNNN-umaze-laptop cargo bench -p hdmi-workers --bench planner
//!   HDMI_BENCH_JOB=runs/jobs/NNNN-hopper-medium-laptop cargo bench -p hdmi-workers --bench planner
//!
//! The job folder is a finished `hdmi run` of a job with HDMI's levels: its `tasks/train-goal`,
//! `tasks/train-trajectory` and `tasks/train-inverse` hold the checkpoints, and `tasks/train`
//! the flat model's, if any. A goal diffuser trained with no goal (`condition.goal = false`:
//! locomotion) is planned as Alg. 3 (no goals, the states at the data's centre); a Maze2D one as
//! Alg. 5 from the bottom row of maze2d-umaze to (1, 1).

#![allow(clippy::unwrap_used)] // a benchmark: a failed unwrap is a failed run

use std::path::Path;
use std::time::Instant;

use hdmi_workers::diffusion::{Method, SamplerConfig};
use hdmi_workers::planner::{
    ActionRule, FlatPlanner, FlatPlannerConfig, HdmiPlanner, HdmiPlannerConfig, LevelSampling,
    Policy,
};
use hdmi_workers::train::checkpoint;
use hdmi_workers::train::{Flat, InverseLearner, LevelDiffuser, load_ema};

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
    let goal = load_ema::<LevelDiffuser>(&latest("train-goal"), None).unwrap();
    let reward = !goal.config.condition.goal;
    let inverse = load_ema::<InverseLearner>(&latest("train-inverse"), None).unwrap();
    let s = inverse.meta.state_normalizer.clone();
    // The batch's observations and goals: reward maximizing, the data's centre and no goals;
    // goal reaching, starts spread along the bottom row of maze2d-umaze, at rest, sent to (1, 1).
    let inputs = |batch: usize| -> (Vec<f32>, Vec<f32>) {
        if reward {
            let mut obs = vec![0.0; batch * goal.meta.dit.x_dim as usize];
            s.unnormalize(&mut obs);
            return (obs, Vec::new());
        }
        let obs = (0..batch)
            .flat_map(|i| [3.0, 1.0 + 2.0 * i as f32 / batch.max(2) as f32, 0.0, 0.0])
            .collect();
        (obs, (0..batch).flat_map(|_| [1.0, 1.0]).collect())
    };
    let flat = checkpoint::latest(&tasks.join("train"));
    for (label, method) in
        [("DDIM-10", Method::Ddim { steps: 10, eta: 0.0 }), ("DDPM-100", Method::Ddpm)]
    {
        for batch in [1usize, 10, 64] {
            let cfg = HdmiPlannerConfig {
                goal: LevelSampling { replan_every: 0, ..sampling(method) },
                trajectory: sampling(method),
                action: if reward { ActionRule::InverseDynamics } else { ActionRule::Track },
                ..Default::default()
            };
            let mut planners: Vec<(&str, Box<dyn Policy>)> = vec![(
                "HDMI",
                Box::new(
                    HdmiPlanner::new(
                        cfg,
                        load_ema::<LevelDiffuser>(&latest("train-goal"), None).unwrap(),
                        load_ema::<LevelDiffuser>(&latest("train-trajectory"), None).unwrap(),
                        load_ema::<InverseLearner>(&latest("train-inverse"), None).unwrap(),
                        0,
                    )
                    .unwrap(),
                ),
            )];
            if let Some(dir) = &flat {
                let cfg = FlatPlannerConfig {
                    plan: sampling(method),
                    action: ActionRule::InverseDynamics,
                    ..Default::default()
                };
                let model = load_ema::<Flat>(dir, None).unwrap();
                planners.push(("flat", Box::new(FlatPlanner::new(cfg, model, 0).unwrap())));
            }
            for (name, p) in &mut planners {
                let (obs, goals) = inputs(batch);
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
                    "{name} planner {label}, batch {batch}: {:.1} ms per decision, {:.1} decisions/s per env, {:.0} env decisions/s in all",
                    1000.0 * per_call,
                    1.0 / per_call,
                    batch as f64 / per_call
                );
            }
        }
    }
}
