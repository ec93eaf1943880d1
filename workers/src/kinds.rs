//! The worker's task kinds ([`TaskKind`]s): each kind's name, spec and summary, as the job
//! planner writes them and [`crate::role::WorkerExecutor`] reads them.
//!
//! The stage configs inside specs (`ExtractConfig`, `TrainConfig`, `BcConfig`, `LevelConfig`)
//! say what a task computes, never where: the worker gives each its
//! [`Place`](crate::train::Place) from the assignment (its output folder, its input, its threads).

use hdmi_shared::serde_defaults::{is_zero, one};
use std::path::PathBuf;

use hdmi_shared::task::{TaskKind, WarmStart};
use serde::{Deserialize, Serialize};

use crate::evaluate::{EvalSpec, Protocol, Split};
use crate::hierarchy::ExtractConfig;
use crate::planner::{AimCounts, Tracking};
use crate::train::{BcConfig, LevelConfig, TrainConfig};

hdmi_shared::task_kinds! {
    /// `cluster`: the dataset's trajectories clustered by their endpoints (input `dataset`).
    Cluster = "cluster" { version: 0, spec: ExtractSpec, summary: ClusterSummary }
    /// `critic`: the distance critic of SoRB extraction (input `dataset`); resumes.
    Critic = "critic" { version: 0, spec: ExtractSpec, summary: CriticSummary }
    /// `subgoals`: one shard of the clusters' subgoal search (inputs `dataset`, `cluster`, and
    /// `critic` for SoRB).
    /// Version 1: parts record each segment's env steps (`segment_steps`).
    Subgoals = "subgoals" { version: 1, spec: ExtractSpec, summary: SubgoalsSummary }
    /// `assemble`: the hierarchical dataset from the subgoal shards (inputs `dataset`,
    /// `subgoals-*`).
    /// Version 1: the dataset records each segment's env steps (`segment_steps`).
    Assemble = "assemble" { version: 1, spec: ExtractSpec, summary: AssembleSummary }
    /// `train`: a flat model (input `dataset`); resumes.
    Train = "train" { version: 0, spec: TrainSpec, summary: TrainSummary }
    /// `train-bc`: behaviour cloning (input `dataset`); resumes.
    TrainBc = "train-bc" { version: 0, spec: BcSpec, summary: TrainSummary }
    /// `train-level`: one of HDMI's levels (input `assemble`); resumes.
    /// Version 1: the trajectory diffuser plans each segment's stride.
    TrainLevel = "train-level" { version: 1, spec: LevelSpec, summary: TrainSummary }
    /// `evaluate`: episodes of a planner on a sim actor (inputs: the planner's trainers).
    /// Version 1: the summary counts the steps that aimed at the plan's inpainted end (`aims`).
    /// Version 2: and the next observations against the planned states aimed at (`tracking`).
    Evaluate = "evaluate" { version: 2, spec: EvalSpec, summary: EvalSummary }
    /// `sac`: online SAC on a locomotion body, its envs on a sim actor (no inputs); resumes.
    /// Version 1: evaluates the initial policy too and keeps every evaluated policy.
    OnlineSac = "sac" { version: 1, spec: crate::sac::task::SacSpec, summary: crate::sac::task::SacSummary }
    /// `d4rl`: one of D4RL's locomotion datasets by its recipe (input `sac`; medium-expert's:
    /// `d4rl-medium`, `d4rl-expert`).
    D4rl = "d4rl" { version: 0, spec: crate::d4rl::D4rlSpec, summary: crate::d4rl::D4rlSummary }
    /// `sleep`: a trivial task, for scheduler benchmarks and tests.
    Sleep = "sleep" { version: 0, spec: SleepSpec, summary: SleepSummary }
}

/// Task kinds of [`crate::role::WorkerExecutor`].
pub const KINDS: [&str; 11] = [
    Cluster::KIND,
    Critic::KIND,
    Subgoals::KIND,
    Assemble::KIND,
    Train::KIND,
    TrainBc::KIND,
    TrainLevel::KIND,
    Evaluate::KIND,
    OnlineSac::KIND,
    D4rl::KIND,
    Sleep::KIND,
];

/// The spec of the extraction kinds (`cluster`, `critic`, `subgoals`, `assemble`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtractSpec {
    /// The extraction config (the critic's without the clustering and the segments, which it
    /// does not read: changing them keeps its content address).
    pub extract: ExtractConfig,
    /// The clusters a `subgoals` task plans.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardSpec>,
    /// The hierarchical dataset format the job expects (`subgoals`, `assemble`): part of their
    /// content address, so a format change re-extracts instead of reusing old artifacts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format: Option<u32>,
}

/// Shard `index` of `count`: the clusters `c` with `c % count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardSpec {
    /// This shard.
    pub index: usize,
    /// Shards in all.
    pub count: usize,
}

/// A `train` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    /// The flat model's config.
    pub train: TrainConfig,
    /// PBT's exploit step: start from another trial's checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<WarmStart>,
}

/// A `train-bc` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcSpec {
    /// The run's config.
    pub bc: BcConfig,
}

/// A `train-level` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelSpec {
    /// The level's config.
    pub level: LevelConfig,
    /// PBT's exploit step: start from another trial's checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<WarmStart>,
}

/// A `sleep` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SleepSpec {
    /// How long it sleeps, ms.
    pub ms: u64,
    /// Tells otherwise identical sleep tasks apart (so that the cache does not merge them).
    #[serde(default)]
    pub index: u32,
    /// The value it reports as metric `value`: rising linearly to this over `steps` steps (a
    /// known objective for sweep tests and benchmarks).
    #[serde(default)]
    pub value: f64,
    /// Steps of the sleep.
    #[serde(default = "one")]
    pub steps: u64,
    /// A checkpoint of one file this large to write and announce, MiB (0: none; left out of
    /// the spec then, so that older sleep tasks keep their content keys).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub checkpoint_mib: u32,
}

/// A worker task's summary: its kind's, with the seconds it took.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timed<S> {
    /// The kind's summary.
    #[serde(flatten)]
    pub summary: S,
    /// Seconds the task took.
    #[serde(default)]
    pub seconds: f64,
}

/// A `cluster` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClusterSummary {
    /// Clusters.
    pub clusters: usize,
    /// Episodes clustered.
    pub episodes: usize,
}

/// A `critic` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CriticSummary {
    /// Its last checkpoint.
    pub checkpoint: PathBuf,
    /// The step it resumed from (0: from scratch).
    pub resumed_from: u64,
}

/// A `subgoals` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubgoalsSummary {
    /// The clusters it planned.
    pub clusters: Vec<usize>,
    /// Subgoal sequences found.
    pub goal_sequences: usize,
    /// Segments cut.
    pub segments: usize,
}

/// An `assemble` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssembleSummary {
    /// The hierarchical dataset's folder.
    pub path: PathBuf,
    /// Subgoal sequences.
    pub goal_sequences: usize,
    /// Segments.
    pub segments: usize,
    /// Clusters.
    pub clusters: usize,
}

/// A trainer's (`train`, `train-level`) summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Its last checkpoint.
    pub checkpoint: PathBuf,
    /// The step it ended at.
    pub step: u64,
    /// The step it resumed from (0: from scratch or a warm start).
    pub resumed_from: u64,
    /// The warm start it began from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_started_from: Option<WarmStartedFrom>,
}

/// Where a warm-started trainer began.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WarmStartedFrom {
    /// The source task.
    pub task: u64,
    /// Its checkpoint's step.
    pub step: u64,
}

/// An `evaluate` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// The row (`HDMI`).
    pub label: String,
    /// The map.
    pub env: String,
    /// Goal protocol.
    pub protocol: Protocol,
    /// Validation or test episodes.
    #[serde(default)]
    pub split: Split,
    /// The planning seed of its episodes.
    #[serde(default)]
    pub planning_seed: usize,
    /// Episodes.
    pub episodes: usize,
    /// Env steps per episode.
    pub steps: usize,
    /// Mean normalized score.
    pub mean_score: f64,
    /// Its standard error.
    pub stderr: f64,
    /// Every episode's normalized score.
    pub scores: Vec<f64>,
    /// Episodes that reached the goal.
    pub reached_goal: usize,
    /// Over its episodes: the steps whose action followed a plan, and those that aimed at the
    /// plan's inpainted end (unset in summaries written before it was counted).
    #[serde(default)]
    pub aims: AimCounts,
    /// Over its episodes: the next observations against the planned states the actions aimed
    /// at (unset for policies that plan no states, and in summaries written before it was).
    #[serde(default, skip_serializing_if = "is_untracked")]
    pub tracking: Tracking,
    /// The sim actor that stepped them.
    pub sim_actor: String,
    /// `iceoryx2` or `zenoh`.
    pub route: String,
    /// Env steps per second over all envs.
    pub env_steps_per_second: f64,
    /// Planner decisions per second per env.
    pub decisions_per_second_per_env: f64,
    /// `episodes.jsonl`.
    pub episodes_file: PathBuf,
    /// Follow mode: the score at each evaluated training step.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub curve: Vec<CurvePoint>,
    /// Follow mode: the objective sweeps read (`metrics.score`, the last evaluation's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metrics: Option<ScoreMetric>,
}

fn is_untracked(t: &Tracking) -> bool {
    t.steps == 0
}

/// One evaluation of a follower.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// The training step it evaluated at.
    pub step: u64,
    /// Mean normalized score.
    pub score: f64,
    /// Its standard error.
    pub stderr: f64,
    /// The step of each model input's checkpoint, by task name.
    pub checkpoints: std::collections::BTreeMap<String, u64>,
}

/// The objective a follower reports.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScoreMetric {
    /// The last evaluation's mean normalized score.
    pub score: f64,
}

/// A `sleep` task's summary.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SleepSummary {
    /// The objective sweeps read (`metrics.value`).
    pub metrics: SleepMetrics,
}

/// A `sleep` task's objective.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SleepMetrics {
    /// The value of its spec.
    pub value: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn round_trip<T>(value: &T) -> serde_json::Value
    where
        T: Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug,
    {
        let json = serde_json::to_value(value).unwrap();
        assert_eq!(&serde_json::from_value::<T>(json.clone()).unwrap(), value);
        json
    }

    #[test]
    fn extraction_specs_round_trip_and_leave_unset_fields_out_of_their_json() {
        let extract: ExtractConfig =
            serde_json::from_value(json!({ "data": { "goal_dims": 2 } })).unwrap();
        let cluster = ExtractSpec { extract: extract.clone(), shard: None, format: None };
        let json = round_trip(&cluster);
        assert_eq!(json.as_object().unwrap().keys().collect::<Vec<_>>(), ["extract"]);
        let shard = ExtractSpec {
            extract,
            shard: Some(ShardSpec { index: 1, count: 3 }),
            format: Some(crate::hierarchy::store::FORMAT),
        };
        let json = round_trip(&shard);
        assert_eq!(json["shard"], json!({ "index": 1, "count": 3 }));
        assert_eq!(json["format"], json!(crate::hierarchy::store::FORMAT));
    }

    #[test]
    fn trainer_specs_round_trip_with_and_without_a_warm_start() {
        let train: TrainConfig = serde_json::from_value(json!({})).unwrap();
        let spec = TrainSpec { train, warm_start: None };
        let json = round_trip(&spec);
        assert!(json.get("warm_start").is_none());
        // A spec says what the task computes, not where it runs.
        assert_eq!(json["train"]["run"], json!({ "seed": 0, "device": "cpu" }));
        assert!(json["train"]["data"].get("path").is_none());
        let warm = WarmStart {
            task: 4,
            out: "/runs/a".into(),
            path: "checkpoints/step-10".into(),
            step: 10,
            sha256: "ab".into(),
        };
        let spec = TrainSpec { warm_start: Some(warm), ..spec };
        assert_eq!(round_trip(&spec)["warm_start"]["step"], json!(10));
        let level: LevelConfig = serde_json::from_value(json!({ "level": "goal" })).unwrap();
        round_trip(&LevelSpec { level, warm_start: None });
        let bc: BcConfig = serde_json::from_value(json!({})).unwrap();
        round_trip(&BcSpec { bc });
        let old = json!({ "level": "goal", "run": { "out": "" } });
        let e = serde_json::from_value::<LevelConfig>(old).unwrap_err().to_string();
        assert!(e.contains("unknown field `out`"), "{e}");
        let sleep = SleepSpec { ms: 5, index: 2, value: 1.5, steps: 3, checkpoint_mib: 0 };
        // Without a checkpoint the spec is what it was before `checkpoint_mib` (same content key).
        assert_eq!(round_trip(&sleep), json!({ "ms": 5, "index": 2, "value": 1.5, "steps": 3 }));
        let sleep = SleepSpec { checkpoint_mib: 64, ..sleep };
        assert_eq!(round_trip(&sleep)["checkpoint_mib"], json!(64));
    }

    #[test]
    fn summaries_round_trip_and_carry_their_seconds_beside_their_fields() {
        let t = Timed { summary: ClusterSummary { clusters: 3, episodes: 40 }, seconds: 1.5 };
        assert_eq!(round_trip(&t), json!({ "clusters": 3, "episodes": 40, "seconds": 1.5 }));
        round_trip(&CriticSummary { checkpoint: "/c".into(), resumed_from: 2 });
        round_trip(&SubgoalsSummary { clusters: vec![0, 2], goal_sequences: 2, segments: 9 });
        round_trip(&AssembleSummary {
            path: "/a".into(),
            goal_sequences: 2,
            segments: 9,
            clusters: 2,
        });
        let train = TrainSummary {
            checkpoint: "/t".into(),
            step: 10,
            resumed_from: 0,
            warm_started_from: Some(WarmStartedFrom { task: 3, step: 5 }),
        };
        assert_eq!(round_trip(&train)["warm_started_from"], json!({ "task": 3, "step": 5 }));
        let eval = EvalSummary {
            label: "HDMI".into(),
            env: "maze2d-umaze".into(),
            protocol: Protocol::SingleTask,
            split: Split::Test,
            planning_seed: 1,
            episodes: 2,
            steps: 300,
            mean_score: 50.0,
            stderr: 5.0,
            scores: vec![45.0, 55.0],
            reached_goal: 2,
            aims: AimCounts { decisions: 30, at_end: 3 },
            tracking: Tracking { steps: 27, squared_miss: 0.5 },
            sim_actor: "sim-a".into(),
            route: "iceoryx2".into(),
            env_steps_per_second: 1e4,
            decisions_per_second_per_env: 100.0,
            episodes_file: "/e/episodes.jsonl".into(),
            curve: vec![CurvePoint {
                step: 50,
                score: 40.0,
                stderr: 4.0,
                checkpoints: [("train".to_owned(), 50)].into(),
            }],
            metrics: Some(ScoreMetric { score: 50.0 }),
        };
        assert_eq!(round_trip(&eval)["metrics"]["score"], json!(50.0));
        let final_only = EvalSummary { curve: Vec::new(), metrics: None, ..eval };
        let json = round_trip(&final_only);
        assert!(json.get("curve").is_none() && json.get("metrics").is_none(), "{json}");
        round_trip(&SleepSummary { metrics: SleepMetrics { value: 2.0 } });
    }

    #[test]
    fn d4rl_specs_and_summaries_round_trip_and_read_as_a_dataset_tasks() {
        use hdmi_shared::body::{Body, Recipe};
        use hdmi_shared::task::DatasetSummary;
        let spec = crate::d4rl::D4rlSpec {
            env: Body::Walker2d,
            recipe: Recipe::MediumReplay,
            transitions: 1000,
            envs: 4,
            seed: 2,
            medium_fraction: 0.3,
        };
        let json = round_trip(&spec);
        assert_eq!(
            (json["env"].as_str(), json["recipe"].as_str()),
            (Some("walker2d"), Some("medium-replay"))
        );
        assert_eq!(spec.name().to_string(), "walker2d-medium-replay-v2");
        assert_eq!(hdmi_shared::task::names::d4rl(Recipe::MediumExpert), "d4rl-medium-expert");
        let dataset = DatasetSummary {
            path: "/d/walker2d-medium-replay-v2.hdf5".into(),
            sha256: "ab".into(),
            rows: 1000,
            env: Some("walker2d-medium-replay-v2".into()),
            seconds: 2.0,
        };
        let summary = crate::d4rl::D4rlSummary {
            dataset: dataset.clone(),
            returns: None,
            policy_transitions: Some(500),
        };
        let json = round_trip(&summary);
        // A consumer of a `dataset` task's output reads it as one.
        assert_eq!(serde_json::from_value::<DatasetSummary>(json).unwrap(), dataset);
    }
}
