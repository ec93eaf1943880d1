//! The sim-actor role (`hdmi sim-actor`): the task kinds that need MuJoCo.
//!
//! | kind | spec | output |
//! |---|---|---|
//! | [`Dataset`] | [`DatasetSpec`]: generate (env, steps, seed, action noise) or load (path, sha256) | `dataset.hdf5` (generated) and a [`DatasetSummary`] |
//! | [`Reference`] | [`ReferenceSpec`] | a [`ReferenceSummary`]: the reference rows of a score table: the random policy, D4RL's controller recipe and the re-planning expert ([`crate::ref_scores::measure`]), with the D4RL reference returns that normalize scores |
//!
//! A loaded dataset is not copied: its summary points at the file, whose sha256 the planner took
//! at submission and the worker checks again before use.

use hdmi_shared::serde_defaults::is_zero;
use std::path::PathBuf;

use hdmi_shared::agent::{Executor, TaskContext};
use hdmi_shared::runtime::Assignment;
use hdmi_shared::task::{DatasetSummary, TaskError, TaskKind, names};
use serde::{Deserialize, Serialize};

use crate::ref_scores::ReturnStats;
use crate::{CompiledMaze, GeneratorConfig, Maze, generate};

/// Task kinds of [`SimExecutor`].
pub const KINDS: [&str; 2] = [Dataset::KIND, Reference::KIND];

hdmi_shared::task_kinds! {
    /// The `dataset` task kind: an offline dataset, generated or loaded.
    Dataset = "dataset" { version: 0, spec: DatasetSpec, summary: DatasetSummary }
    /// The `reference` task kind: the reference policies' returns on a map.
    Reference = "reference" { version: 0, spec: ReferenceSpec, summary: ReferenceSummary }
}

/// A `reference` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceSpec {
    /// Map name.
    pub env: String,
    /// The revision of the map's definition the task was planned for ([`crate::maps::MapSpec::revision`]).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub map_revision: u32,
    /// Episodes per policy.
    pub episodes: usize,
    /// Seed.
    pub seed: u64,
}

/// A `reference` task's summary: the reference rows of a score table, and the reference returns
/// that normalize them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReferenceSummary {
    /// Map name.
    pub env: String,
    /// The return that scores 0.
    pub ref_min: f64,
    /// The return that scores 100.
    pub ref_max: f64,
    /// The uniform-random policy.
    pub random: ReturnStats,
    /// D4RL's controller recipe.
    pub controller_recipe: ReturnStats,
    /// The controller that plans afresh each episode.
    pub replanning_expert: ReturnStats,
    /// Seconds the task took.
    #[serde(default)]
    pub seconds: f64,
}

impl ReferenceSummary {
    /// The reference returns that normalize scores on its map.
    pub fn ref_scores(&self) -> crate::ref_scores::RefScores {
        crate::ref_scores::RefScores { min: self.ref_min, max: self.ref_max }
    }
}

/// A `dataset` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum DatasetSpec {
    /// Generate with the D4RL waypoint-controller recipe.
    Generate {
        /// Map name.
        env: String,
        /// The revision of the map's definition the task was planned for ([`crate::maps::MapSpec::revision`]).
        #[serde(default, skip_serializing_if = "is_zero")]
        map_revision: u32,
        /// Rows.
        steps: u64,
        /// Seed.
        seed: u64,
        /// Action noise standard deviation.
        action_noise: f64,
    },
    /// The D4RL locomotion dataset that the job's `d4rl-RECIPE` task made from its SAC run.
    D4rl {
        /// Which of the job's datasets.
        recipe: hdmi_shared::body::Recipe,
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

    fn run(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, TaskError> {
        let summary = match task.kind.as_str() {
            Reference::KIND => serde_json::to_value(reference(task, ctx)?),
            Dataset::KIND => serde_json::to_value(dataset(task, ctx)?),
            other => {
                return Err(TaskError::UnknownKind { executor: "sim actor", kind: other.into() });
            }
        };
        summary.map_err(TaskError::failed)
    }
}

fn dataset(task: &Assignment, ctx: &TaskContext) -> Result<DatasetSummary, TaskError> {
    let started = std::time::Instant::now();
    match task.spec_of::<Dataset>()? {
        DatasetSpec::Generate { env, map_revision, steps, seed, action_noise } => {
            let compiled = compiled_at(&env, map_revision)?;
            let cfg = GeneratorConfig {
                steps: steps as usize,
                seed,
                action_noise,
                stale_obs_quirk: false,
            };
            let data = generate(&compiled, &cfg, |done| {
                ctx.progress(done as f64, steps as f64, &format!("generate {env}"));
            })
            .map_err(TaskError::failed)?;
            std::fs::create_dir_all(&task.out).map_err(TaskError::io(&task.out))?;
            let path = task.out.join(DATASET_FILE);
            data.write_hdf5(&path)?;
            let sha256 = hdmi_shared::fs::file_sha256(&path).map_err(TaskError::io(&path))?;
            Ok(DatasetSummary {
                path,
                sha256,
                rows: data.len(),
                env: Some(env),
                seconds: started.elapsed().as_secs_f64(),
            })
        }
        DatasetSpec::D4rl { recipe } => {
            let made: DatasetSummary = task.input_summary(&names::d4rl(recipe))?;
            let actual =
                hdmi_shared::fs::file_sha256(&made.path).map_err(TaskError::io(&made.path))?;
            if actual != made.sha256 {
                return Err(TaskError::Failed(format!(
                    "{} has sha256 {actual}, but its task recorded {}: it changed on disk",
                    made.path.display(),
                    made.sha256
                )));
            }
            Ok(DatasetSummary { seconds: started.elapsed().as_secs_f64(), ..made })
        }
        DatasetSpec::Load { path, sha256 } => {
            let actual = hdmi_shared::fs::file_sha256(&path).map_err(TaskError::io(&path))?;
            if actual != sha256 {
                return Err(TaskError::Failed(format!(
                    "{} changed since the job was submitted (sha256 {actual}, was {sha256})",
                    path.display()
                )));
            }
            let data = hdmi_shared::D4rlDataset::read_hdf5(&path)?;
            Ok(DatasetSummary {
                path,
                sha256,
                rows: data.len(),
                env: None,
                seconds: started.elapsed().as_secs_f64(),
            })
        }
    }
}

/// Map `env` compiled, if its definition is the `revision` the task was planned for (a task
/// planned by another hdmi version would otherwise run on another map under the same key).
fn compiled_at(env: &str, revision: u32) -> Result<CompiledMaze, TaskError> {
    let maze = Maze::by_name(env).map_err(TaskError::failed)?;
    if maze.spec.revision != revision {
        return Err(TaskError::Failed(format!(
            "the task was planned for revision {revision} of {env}; this sim actor has revision {} \
             (another hdmi version)",
            maze.spec.revision
        )));
    }
    CompiledMaze::new(maze).map_err(TaskError::failed)
}

fn reference(task: &Assignment, ctx: &TaskContext) -> Result<ReferenceSummary, TaskError> {
    let spec = task.spec_of::<Reference>()?;
    if spec.episodes == 0 {
        return Err(TaskError::Failed("reference.episodes must be at least 1".into()));
    }
    let compiled = compiled_at(&spec.env, spec.map_revision)?;
    let refs = crate::ref_scores::normalizing(&spec.env).ok_or_else(|| {
        TaskError::Failed(format!("{} has no reference scores to normalize with", spec.env))
    })?;
    ctx.progress(0.0, 1.0, "reference policies");
    let started = std::time::Instant::now();
    let m = crate::ref_scores::measure(&compiled, spec.episodes, spec.seed);
    ctx.progress(1.0, 1.0, "reference policies");
    Ok(ReferenceSummary {
        env: spec.env,
        ref_min: refs.min,
        ref_max: refs.max,
        random: m.random,
        controller_recipe: m.controller_recipe,
        replanning_expert: m.replanning_expert,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Specs and summaries read back as they were written, and a spec's JSON is the one the
    /// content addresses of existing artifacts were taken over.
    #[test]
    fn sim_task_contracts_round_trip() {
        let spec = DatasetSpec::Generate {
            env: "maze2d-umaze".into(),
            map_revision: 0,
            steps: 10,
            seed: 1,
            action_noise: 0.5,
        };
        let json = serde_json::to_value(&spec).unwrap();
        assert_eq!(
            json,
            serde_json::json!({ "generate": {
                "env": "maze2d-umaze", "steps": 10, "seed": 1, "action_noise": 0.5 } })
        );
        assert_eq!(serde_json::from_value::<DatasetSpec>(json).unwrap(), spec);
        let spec =
            ReferenceSpec { env: "maze2d-umaze".into(), map_revision: 0, episodes: 3, seed: 2 };
        let json = serde_json::to_value(&spec).unwrap();
        assert_eq!(json, serde_json::json!({ "env": "maze2d-umaze", "episodes": 3, "seed": 2 }));
        assert_eq!(serde_json::from_value::<ReferenceSpec>(json).unwrap(), spec);
        let stats = ReturnStats { mean: 1.0, stderr: 0.5, episodes: 3 };
        let summary = ReferenceSummary {
            env: "maze2d-umaze".into(),
            ref_min: 23.85,
            ref_max: 161.86,
            random: stats,
            controller_recipe: stats,
            replanning_expert: stats,
            seconds: 0.25,
        };
        let back: ReferenceSummary =
            serde_json::from_value(serde_json::to_value(&summary).unwrap()).unwrap();
        assert_eq!(back, summary);
    }

    /// A task planned for another definition of its map is refused, naming both revisions.
    #[test]
    fn a_task_for_another_revision_of_its_map_is_refused() {
        assert!(compiled_at("maze2d-umaze-3", 1).is_ok());
        let err = compiled_at("maze2d-umaze-3", 0).err().unwrap().to_string();
        assert!(
            err.contains("revision 0 of maze2d-umaze-3") && err.contains("revision 1"),
            "{err}"
        );
        // A D4RL map is revision 0, which the spec leaves out.
        let spec =
            ReferenceSpec { env: "maze2d-umaze".into(), map_revision: 0, episodes: 3, seed: 2 };
        assert!(serde_json::to_value(&spec).unwrap().get("map_revision").is_none());
        assert!(compiled_at("maze2d-umaze", 0).is_ok());
    }
}
