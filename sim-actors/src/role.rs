//! The sim-actor role (`hdmi sim-actor`): the task kinds that need MuJoCo.
//!
//! | kind | spec | output |
//! |---|---|---|
//! | `dataset` | `{"generate": {env, steps, seed, action_noise}}` or `{"load": {path, sha256}}` | `dataset.hdf5` (generated) and the summary `{path, sha256, rows, env}` |
//! | `reference` | `{env, episodes, seed}` | the reference rows of a score table: the random policy, D4RL's controller recipe and the re-planning expert ([`crate::ref_scores::measure`]), with the D4RL reference returns that normalize scores |
//!
//! A loaded dataset is not copied: its summary points at the file, whose sha256 the planner took
//! at submission and the worker checks again before use.

use std::path::PathBuf;

use hdmi_shared::agent::{Executor, TaskContext};
use hdmi_shared::runtime::Assignment;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::{CompiledMaze, GeneratorConfig, generate};

/// Task kinds of [`SimExecutor`].
pub const KINDS: [&str; 2] = ["dataset", "reference"];

/// A `reference` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceSpec {
    /// Map name.
    pub env: String,
    /// Episodes per policy.
    pub episodes: usize,
    /// Seed.
    pub seed: u64,
}

/// A `dataset` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum DatasetSpec {
    /// Generate with the D4RL waypoint-controller recipe.
    Generate {
        /// Map name.
        env: String,
        /// Rows.
        steps: u64,
        /// Seed.
        seed: u64,
        /// Action noise standard deviation.
        action_noise: f64,
    },
    /// Use an existing D4RL-layout file.
    Load {
        /// The file.
        path: PathBuf,
        /// Its sha256 when the job was submitted.
        sha256: String,
    },
}

/// The file name of a generated dataset in its task folder.
pub const DATASET_FILE: &str = "dataset.hdf5";

/// Runs sim-actor tasks.
pub struct SimExecutor;

impl Executor for SimExecutor {
    fn kinds(&self) -> Vec<String> {
        KINDS.iter().map(|k| (*k).to_owned()).collect()
    }

    fn run(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
        if task.kind == "reference" {
            return reference(task, ctx);
        }
        if task.kind != "dataset" {
            return Err(format!("a sim actor does not run `{}` tasks", task.kind));
        }
        let spec: DatasetSpec = serde_json::from_value(task.spec.clone())
            .map_err(|e| format!("task `{}`: bad dataset spec: {e}", task.name))?;
        let started = std::time::Instant::now();
        match spec {
            DatasetSpec::Generate { env, steps, seed, action_noise } => {
                let compiled = CompiledMaze::by_name(&env).map_err(|e| e.to_string())?;
                let cfg = GeneratorConfig {
                    steps: steps as usize,
                    seed,
                    action_noise,
                    stale_obs_quirk: false,
                };
                let data = generate(&compiled, &cfg, |done| {
                    ctx.progress(done as f64, steps as f64, &format!("generate {env}"));
                })
                .map_err(|e| e.to_string())?;
                std::fs::create_dir_all(&task.out)
                    .map_err(|e| format!("{}: {e}", task.out.display()))?;
                let path = task.out.join(DATASET_FILE);
                data.write_hdf5(&path).map_err(|e| e.to_string())?;
                let sha256 = hdmi_shared::fs::file_sha256(&path).map_err(|e| e.to_string())?;
                Ok(json!({
                    "path": path, "sha256": sha256, "rows": data.len(), "env": env,
                    "seconds": started.elapsed().as_secs_f64(),
                }))
            }
            DatasetSpec::Load { path, sha256 } => {
                let actual = hdmi_shared::fs::file_sha256(&path)
                    .map_err(|e| format!("{}: {e}", path.display()))?;
                if actual != sha256 {
                    return Err(format!(
                        "{} changed since the job was submitted (sha256 {actual}, was {sha256})",
                        path.display()
                    ));
                }
                let data = hdmi_shared::D4rlDataset::read_hdf5(&path).map_err(|e| e.to_string())?;
                Ok(json!({
                    "path": path, "sha256": sha256, "rows": data.len(),
                    "seconds": started.elapsed().as_secs_f64(),
                }))
            }
        }
    }
}

fn reference(task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
    let spec: ReferenceSpec = serde_json::from_value(task.spec.clone())
        .map_err(|e| format!("task `{}`: bad reference spec: {e}", task.name))?;
    if spec.episodes == 0 {
        return Err("reference.episodes must be at least 1".into());
    }
    let compiled = CompiledMaze::by_name(&spec.env).map_err(|e| e.to_string())?;
    let refs = crate::ref_scores::normalizing(&spec.env)
        .ok_or_else(|| format!("{} has no reference scores to normalize with", spec.env))?;
    ctx.progress(0.0, 1.0, "reference policies");
    let started = std::time::Instant::now();
    let m = crate::ref_scores::measure(&compiled, spec.episodes, spec.seed);
    ctx.progress(1.0, 1.0, "reference policies");
    Ok(json!({
        "env": spec.env,
        "ref_min": refs.min,
        "ref_max": refs.max,
        "random": m.random,
        "controller_recipe": m.controller_recipe,
        "replanning_expert": m.replanning_expert,
        "seconds": started.elapsed().as_secs_f64(),
    }))
}
