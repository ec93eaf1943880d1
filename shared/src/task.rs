//! Task contracts: what crosses from the job planner (the `hdmi` binary) to the executors (the
//! workers, the sim actors, the report), as types rather than JSON read back by field name.
//!
//! Every task kind is a [`TaskKind`]: its name and the types of its spec and of its summary,
//! declared beside the executor that runs it. The planner serializes a `K::Spec` into the task's
//! spec; the executor reads it back with [`Assignment::spec_of`], and a consumer reads an input's
//! summary with [`Assignment::input_summary`]. The names by which tasks find each other's outputs
//! are the constants of [`names`]; what both the sim actors and the workers read (a dataset's
//! summary, PBT's warm start) is defined here.
//!
//! A spec's JSON is part of its task's content address (`hdmi_coordinator::dag::content_key`):
//! a field added to a spec type must be skipped when unset, or every cached artifact of that kind
//! is recomputed. So is the kind's [`TaskKind::VERSION`]: bump it when a change to the kind's code
//! changes what it computes from the same spec and inputs, and the cache re-runs that kind's tasks
//! and their dependents, and nothing else.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::runtime::{Assignment, InputArtifact};

/// A task kind's contract.
pub trait TaskKind {
    /// The kind's name: agents register for it, the coordinator routes on it.
    const KIND: &'static str;
    /// The version of the kind's code: bumped whenever the kind's results change for the same
    /// spec and inputs (a fixed bug, a new formulation). Part of the content address; 0 leaves
    /// the address as it was before kinds had versions.
    const VERSION: u32;
    /// The task's config as the planner writes it.
    type Spec: Serialize + DeserializeOwned;
    /// What the task reports when it is done (its consumers' input).
    type Summary: Serialize + DeserializeOwned;
}

/// Declares task kinds: for each, a unit struct (with its doc) and its [`TaskKind`] impl.
///
/// ```ignore
/// hdmi_shared::task_kinds! {
///     /// `dataset`: an offline dataset, generated or loaded.
///     Dataset = "dataset" { version: 0, spec: DatasetSpec, summary: DatasetSummary }
/// }
/// ```
#[macro_export]
macro_rules! task_kinds {
    ($($(#[$doc:meta])* $kind:ident = $name:literal {
        version: $version:literal, spec: $spec:ty, summary: $summary:ty $(,)?
    })*) => {$(
        $(#[$doc])*
        pub struct $kind;

        impl $crate::task::TaskKind for $kind {
            const KIND: &'static str = $name;
            const VERSION: u32 = $version;
            type Spec = $spec;
            type Summary = $summary;
        }
    )*};
}

/// The names tasks of a job find each other by: a task reads input `names::DATASET` from the
/// task of that name. The job planner names its tasks with these, the executors look their
/// inputs up with them.
pub mod names {
    /// The dataset (generated or loaded).
    pub const DATASET: &str = "dataset";
    /// Online SAC on a locomotion body.
    pub const SAC: &str = "sac";
    /// Prefix of the D4RL datasets made from the SAC run (`d4rl-medium`, …).
    pub const D4RL_PREFIX: &str = "d4rl";
    /// Trajectory clustering.
    pub const CLUSTER: &str = "cluster";
    /// The distance critic (SoRB extraction only).
    pub const CRITIC: &str = "critic";
    /// Prefix of the subgoal-search shards (`subgoals-0`, …).
    pub const SUBGOALS_PREFIX: &str = "subgoals-";
    /// The hierarchical dataset.
    pub const ASSEMBLE: &str = "assemble";
    /// The flat baseline's trainer.
    pub const TRAIN: &str = "train";
    /// The Diffuser-style baseline's trainer.
    pub const TRAIN_DIFFUSER: &str = "train-diffuser";
    /// Behaviour cloning (the locomotion table's reference policy).
    pub const TRAIN_BC: &str = "train-bc";
    /// HDMI's goal diffuser.
    pub const TRAIN_GOAL: &str = "train-goal";
    /// HDMI's trajectory diffuser.
    pub const TRAIN_TRAJECTORY: &str = "train-trajectory";
    /// HDMI's inverse dynamics.
    pub const TRAIN_INVERSE: &str = "train-inverse";
    /// HDMI's three trainers, in the order the planner loads them (goal, trajectory, inverse).
    pub const HDMI_TRAINERS: [&str; 3] = [TRAIN_GOAL, TRAIN_TRAJECTORY, TRAIN_INVERSE];
    /// The reference policies' scores.
    pub const REFERENCE: &str = "reference";
    /// The job's report.
    pub const REPORT: &str = "report";
    /// Prefix of the test split's evaluation tasks (`evaluate-hdmi-single-0`, …).
    pub const EVALUATE_PREFIX: &str = "evaluate-";
    /// Prefix of the validation split's evaluation tasks (`validate-hdmi-single-0`, …).
    pub const VALIDATE_PREFIX: &str = "validate-";
    /// Prefix of the evaluations that follow training (`progress-hdmi`, …).
    pub const PROGRESS_PREFIX: &str = "progress-";

    /// Subgoal-search shard `i`.
    pub fn subgoals(i: u32) -> String {
        format!("{SUBGOALS_PREFIX}{i}")
    }

    /// The task that makes `recipe`'s D4RL dataset (`d4rl-medium`, …).
    pub fn d4rl(recipe: crate::body::Recipe) -> String {
        format!("{D4RL_PREFIX}-{recipe}")
    }
}

/// Why a task failed. Messages name the task, the input or the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The spec is not its kind's.
    #[error("task `{task}`: bad {kind} spec: {message}")]
    BadSpec {
        /// The task.
        task: String,
        /// Its kind.
        kind: String,
        /// What is wrong.
        message: String,
    },
    /// An input the task needs is not among its inputs.
    #[error("task `{task}` needs the output of `{input}`")]
    MissingInput {
        /// The task.
        task: String,
        /// The input's task name.
        input: String,
    },
    /// An input's summary is not what its kind reports.
    #[error("task `{task}`: the summary of `{input}`: {message}")]
    BadInput {
        /// The task.
        task: String,
        /// The input's task name.
        input: String,
        /// What is wrong.
        message: String,
    },
    /// This executor does not run the kind.
    #[error("a {executor} does not run `{kind}` tasks")]
    UnknownKind {
        /// Who was asked (`worker`, `sim actor`).
        executor: &'static str,
        /// The kind.
        kind: String,
    },
    /// The task was cancelled.
    #[error("cancelled")]
    Cancelled,
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The failure.
        source: std::io::Error,
    },
    /// The work itself failed (a library's error, already naming what is wrong).
    #[error("{0}")]
    Failed(String),
}

impl TaskError {
    /// [`TaskError::Io`] for `path`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        move |source| Self::Io { path: path.to_owned(), source }
    }

    /// [`TaskError::Failed`] from anything that displays.
    pub fn failed(e: impl std::fmt::Display) -> Self {
        Self::Failed(e.to_string())
    }
}

impl From<crate::Error> for TaskError {
    fn from(e: crate::Error) -> Self {
        Self::Failed(e.to_string())
    }
}

impl Assignment {
    /// The task's spec, as its kind `K` defines it.
    pub fn spec_of<K: TaskKind>(&self) -> Result<K::Spec, TaskError> {
        let bad = |message: String| TaskError::BadSpec {
            task: self.name.clone(),
            kind: self.kind.clone(),
            message,
        };
        if self.kind != K::KIND {
            return Err(bad(format!("it is a `{}` task, read as `{}`", self.kind, K::KIND)));
        }
        serde_json::from_value(self.spec.clone()).map_err(|e| bad(e.to_string()))
    }

    /// Input `name` (the output of the task of that name).
    pub fn input(&self, name: &str) -> Result<&InputArtifact, TaskError> {
        self.inputs.get(name).ok_or_else(|| TaskError::MissingInput {
            task: self.name.clone(),
            input: name.to_owned(),
        })
    }

    /// Input `name`'s summary, as type `S` (its kind's [`TaskKind::Summary`]).
    pub fn input_summary<S: DeserializeOwned>(&self, name: &str) -> Result<S, TaskError> {
        serde_json::from_value(self.input(name)?.summary.clone()).map_err(|e| TaskError::BadInput {
            task: self.name.clone(),
            input: name.to_owned(),
            message: e.to_string(),
        })
    }
}

/// The summary of a `dataset` task (the sim actors write it; the workers and the report read it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// The D4RL-layout file.
    pub path: PathBuf,
    /// Its sha256 when the task ended (consumers check it again before use).
    pub sha256: String,
    /// Rows (transitions).
    pub rows: usize,
    /// The env it was generated on (unset for a loaded file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<String>,
    /// Seconds the task took.
    #[serde(default)]
    pub seconds: f64,
}

/// PBT's exploit step, as the coordinator writes it into a trainer's spec (field
/// [`WarmStart::SPEC_FIELD`]): start from one checkpoint of another trial's task instead of from
/// scratch. The checkpoint is pinned (step and manifest sha256), so the spec, and with it the
/// content address, says exactly what the run starts from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WarmStart {
    /// The source task.
    pub task: u64,
    /// Its output folder.
    pub out: PathBuf,
    /// The checkpoint's folder, relative to `out`.
    pub path: PathBuf,
    /// Its step.
    pub step: u64,
    /// The sha256 of its manifest.
    pub sha256: String,
}

impl WarmStart {
    /// The field of a trainer's spec that holds it.
    pub const SPEC_FIELD: &str = "warm_start";
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    struct Probe;
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct ProbeSpec {
        n: u32,
    }
    impl TaskKind for Probe {
        const KIND: &'static str = "probe";
        const VERSION: u32 = 0;
        type Spec = ProbeSpec;
        type Summary = DatasetSummary;
    }

    fn assignment(kind: &str, spec: serde_json::Value) -> Assignment {
        Assignment {
            task_id: 1,
            attempt: 1,
            job_id: 1,
            name: "p".into(),
            kind: kind.into(),
            spec,
            inputs: BTreeMap::new(),
            out: PathBuf::from("/tmp/p"),
        }
    }

    #[test]
    fn a_spec_is_read_as_its_kind_and_errors_name_the_task_and_the_field() {
        let a = assignment("probe", serde_json::json!({ "n": 3 }));
        assert_eq!(a.spec_of::<Probe>().unwrap(), ProbeSpec { n: 3 });
        let e = assignment("probe", serde_json::json!({ "n": 3, "m": 1 }))
            .spec_of::<Probe>()
            .unwrap_err();
        assert!(e.to_string().contains("task `p`: bad probe spec: unknown field `m`"), "{e}");
        let e = assignment("other", serde_json::json!({ "n": 3 })).spec_of::<Probe>().unwrap_err();
        assert!(e.to_string().contains("it is a `other` task, read as `probe`"), "{e}");
    }

    #[test]
    fn inputs_are_found_by_task_name_and_their_summaries_typed() {
        let mut a = assignment("probe", serde_json::json!({ "n": 3 }));
        let e = a.input(names::DATASET).unwrap_err();
        assert_eq!(e.to_string(), "task `p` needs the output of `dataset`");
        let summary = DatasetSummary {
            path: "/d.hdf5".into(),
            sha256: "ab".into(),
            rows: 7,
            env: None,
            seconds: 1.5,
        };
        a.inputs.insert(
            names::DATASET.into(),
            InputArtifact {
                task_id: 2,
                out: "/o".into(),
                key: "k".into(),
                summary: serde_json::to_value(&summary).unwrap(),
            },
        );
        assert_eq!(a.input_summary::<DatasetSummary>(names::DATASET).unwrap(), summary);
        a.inputs.get_mut(names::DATASET).unwrap().summary = serde_json::json!({ "path": 1 });
        let e = a.input_summary::<DatasetSummary>(names::DATASET).unwrap_err();
        assert!(e.to_string().starts_with("task `p`: the summary of `dataset`:"), "{e}");
    }
}
