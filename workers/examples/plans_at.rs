//! The plans a trained HDMI planner makes from one state: the subgoal plan and the state plan
//! (position | velocity per entry) and the action, for looking at where a policy goes wrong.
//!
//!   cargo run --release -p hdmi-workers --example plans_at -- JOB X Y VX VY GOAL_X GOAL_Y
//!
//! JOB is a finished job's run folder (`runs/jobs/NNNN-umaze-laptop`: its `tasks/train-goal`,
//! `train-trajectory` and `train-inverse`). The planner is the laptop config's (DDIM-10 at both
//! levels, temperature 0.5, the tracking rule); `HDMI_ACTION=waypoint`, `HDMI_LOOKAHEAD=0.5` and
//! `HDMI_GOAL_DIMS=2` change the action rule, its lookahead and the goal inpainting.

use std::path::Path;

use hdmi_workers::diffusion::{Method, SamplerConfig};
use hdmi_workers::planner::{ActionRule, HdmiPlanner, HdmiPlannerConfig, LevelSampling, Policy};
use hdmi_workers::train::{InverseLearner, LevelDiffuser, checkpoint, load_ema};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [job, rest @ ..] = args.as_slice() else {
        return Err("usage: plans_at JOB X Y VX VY GOAL_X GOAL_Y".into());
    };
    let v: Vec<f32> = rest.iter().map(|a| a.parse()).collect::<Result<_, _>>()?;
    let [x, y, vx, vy, gx, gy] = v[..] else {
        return Err("give the state (X Y VX VY) and the goal (GOAL_X GOAL_Y)".into());
    };
    tch::set_num_threads(1);
    let tasks = Path::new(job).join("tasks");
    let latest = |name: &str| {
        checkpoint::latest(&tasks.join(name))
            .ok_or_else(|| format!("{}: no checkpoint", tasks.join(name).display()))
    };
    let sampler = SamplerConfig {
        method: Method::Ddim { steps: 10, eta: 0.0 },
        temperature: 0.5,
        ..SamplerConfig::default()
    };
    let action = match std::env::var("HDMI_ACTION").as_deref() {
        Ok("waypoint") => ActionRule::Waypoint,
        Ok("inverse_dynamics") => ActionRule::InverseDynamics,
        _ => ActionRule::Track,
    };
    let cfg = HdmiPlannerConfig {
        goal: LevelSampling { replan_every: 0, sampler, warm_start: 0.0 },
        trajectory: LevelSampling { replan_every: 1, sampler, warm_start: 0.0 },
        action,
        goal_dims: std::env::var("HDMI_GOAL_DIMS").map_or(Ok(0), |d| d.parse())?,
        lookahead: std::env::var("HDMI_LOOKAHEAD").map_or(Ok(0.0), |d| d.parse())?,
        ..Default::default()
    };
    let mut planner = HdmiPlanner::new(
        cfg,
        load_ema::<LevelDiffuser>(&latest("train-goal")?, None)?,
        load_ema::<LevelDiffuser>(&latest("train-trajectory")?, None)?,
        load_ema::<InverseLearner>(&latest("train-inverse")?, None)?,
        0,
    )?;
    let obs = [x, y, vx, vy];
    planner.reset(&obs, &[gx, gy])?;
    let a = planner.act(&obs)?;
    let (goals, states, _) = planner.plans(0);
    let show = |v: &[f32]| {
        v.chunks_exact(4)
            .map(|s| format!("({:.2}, {:.2} | {:.2}, {:.2})", s[0], s[1], s[2], s[3]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    println!("action: ({:.3}, {:.3})", a[0], a[1]);
    println!("subgoal plan: {}", show(&goals));
    println!("state plan: {}", show(&states));
    Ok(())
}
