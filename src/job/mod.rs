//! Job configs (`configs/*.toml` given to `hdmi run` and `hdmi job submit`) and the planner that
//! turns one into the task DAG the coordinator schedules.
//!
//! ```toml
//! name = "umaze-smoke"            # the run folder's name
//! [runtime]                       # what `hdmi run` starts locally (ignored by a cluster coordinator)
//! workers = 2
//! sim_actors = 1
//! threads = 1                     # libtorch / rayon threads per agent
//! subgoal_shards = 2              # subgoal tasks, each planning every n-th cluster
//! [dataset]                       # env + steps (generate) or path (load)
//! env = "maze2d-umaze"
//! steps = 20000
//! [subgoals]                      # the sections of `hdmi subgoals extract` configs, less run.out, data.path
//! [train]                         # the sections of `hdmi train` configs, less run.out, data.path
//! [diffuser]                      # the same, for the Diffuser-style baseline (a long horizon)
//! [sac]                           # online SAC on a locomotion body (the `sac` task)
//! [d4rl]                          # D4RL's datasets from that run (the `d4rl-RECIPE` tasks)
//! ```
//!
//! The DAG: `dataset` → `cluster`, `critic` (SoRB) → `subgoals-0..n` → `assemble` →
//! `train-goal`, `train-trajectory`, `train-inverse` (HDMI's three shards, `[hdmi]`); `dataset` →
//! `train` (the flat baseline) and `train-diffuser` (the Diffuser-style one); then per row (HDMI,
//! flat, Diffuser-style), protocol, planning seed (`evaluate.planning_seeds`) and shard an
//! `evaluate-*` task on the row's training tasks, a `reference` task (the reference policies, on a sim actor), and
//! the `report` on everything (`[evaluate]`). With `[evaluate.progress]`, a `progress-*` task
//! per row follows the row's training tasks (it starts once they run) and scores their
//! checkpoints as they appear: the intermediate scores that sweeps' early stopping acts on.
//! `[evaluate.variants.hdmi.NAME]`, `[evaluate.variants.flat.NAME]` and
//! `[evaluate.variants.diffuser.NAME]` add rows over the same trained models with other planner
//! knobs: each lists the knobs it changes from its row's planner.
//!
//! `[sac]` → `d4rl-random`, `d4rl-medium`, `d4rl-medium-replay`, `d4rl-expert` →
//! `d4rl-medium-expert` (medium's rows, then expert's; `hdmi_workers::d4rl`).
//!
//! The two flat baselines share the DiT, the data and the training code and differ in horizon and
//! use: `[train]` is a short-horizon model re-planned every step with the current state and the
//! goal inpainted (Decision-Diffuser style, `[evaluate.flat_planner]`); `[diffuser]` one over a
//! horizon as long as the task (Diffuser: 128 / 256 / 384 on umaze / medium / large), planned once
//! per episode and tracked by Diffuser's rule unless `[evaluate.diffuser_planner]` says otherwise
//! (reference/maze2d.md §6.4).
//! Relative paths are resolved by the process that plans (the coordinator).

//!
//! - [`config`]: the TOML schema, as written;
//! - [`validate`]: parsing and validating it once into a typed [`Job`];
//! - [`plan`](mod@plan): the task DAG of a job, and the coordinator's [`JobPlanner`];
//! - [`migrate`]: the journal migrations of the task specs it writes.

mod config;
mod migrate;
mod plan;
mod validate;

#[cfg(test)]
mod tests;

pub use config::JobConfig;
pub use plan::JobPlanner;
pub use validate::parse;
