//! Jobs as DAGs of tasks. A [`Planner`] turns a job config into a [`JobPlan`] (the pipeline's
//! knowledge lives with the planner; the coordinator only schedules); [`Dag::new`] checks the
//! graph with petgraph (unique names, known dependencies, no cycle) and orders it.
//!
//! A task starts once its inputs are done, except the inputs it *follows*: those need only have
//! started. A follower (an evaluation of a model while it trains) reads what they publish as
//! they go (their checkpoints) and ends after they do.

use hdmi_shared::serde_defaults::is_zero;
use std::collections::BTreeMap;

use petgraph::algo::toposort;
use petgraph::graph::{DiGraph, NodeIndex};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// A config error: the field path at fault (`dataset.steps`) and what is wrong.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    /// Dotted path of the field (empty for the whole document).
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl std::error::Error for ConfigError {}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "`{}`: {}", self.field, self.message)
        }
    }
}

/// Turns a job config (TOML) into a plan; implemented where the pipeline's config types live.
pub trait Planner: Send + Sync + 'static {
    /// Validates `config_toml` (from `origin`, for messages) and plans its tasks.
    fn plan(&self, config_toml: &str, origin: &str) -> Result<JobPlan, ConfigError>;

    /// Refuses a sweep objective (task `task`'s metric `metric` in `plan`) that would tune on
    /// episodes kept for reporting; the error names the objective's field. Nothing is refused
    /// by default.
    fn check_objective(&self, plan: &JobPlan, task: &str, metric: &str) -> Result<(), ConfigError> {
        let _ = (plan, task, metric);
        Ok(())
    }

    /// The one-time rewrites of stored task specs that this planner's spec formats need
    /// ([`crate::journal::SpecMigration`]), oldest first: a coordinator runs each on its journal
    /// when it opens it. None by default.
    fn spec_migrations(&self) -> Vec<crate::journal::SpecMigration> {
        Vec::new()
    }
}

/// One task of a plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// Unique in the job (`subgoals-3`).
    pub name: String,
    /// Which executor runs it.
    pub kind: String,
    /// The version of its kind's code ([`hdmi_shared::task::TaskKind::VERSION`]): part of the
    /// content address, so a bumped kind re-runs instead of reading a cached result.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub version: u32,
    /// The task's config: with its inputs' keys, it is the content address.
    pub spec: serde_json::Value,
    /// Names of the tasks whose outputs it reads.
    pub deps: Vec<String>,
    /// The deps it follows while they run: it may start once these have started (the others
    /// done). Not part of the content address: it says when the task starts, not what it makes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub follows: Vec<String>,
}

impl TaskSpec {
    /// Task `name` of kind `K` with `spec`, reading the outputs of `deps`.
    pub fn new<K: hdmi_shared::task::TaskKind>(
        name: impl Into<String>,
        spec: &K::Spec,
        deps: &[String],
    ) -> Result<Self, ConfigError> {
        let name = name.into();
        let spec = serde_json::to_value(spec).map_err(|e| ConfigError {
            field: String::new(),
            message: format!("task `{name}`: its {} spec does not serialize: {e}", K::KIND),
        })?;
        Ok(Self {
            name,
            kind: K::KIND.to_owned(),
            version: K::VERSION,
            spec,
            deps: deps.to_vec(),
            follows: Vec::new(),
        })
    }
}

/// A planned job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobPlan {
    /// Job name (a folder name).
    pub name: String,
    /// The resolved config, written first into the run folder.
    pub resolved: serde_json::Value,
    /// Its tasks, in any order.
    pub tasks: Vec<TaskSpec>,
    /// Scheduling priority: a higher one's ready tasks start first.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub priority: i32,
}

/// A checked plan: tasks in a topological order, with their content addresses.
#[derive(Clone, Debug)]
pub struct Dag {
    /// Tasks in topological order.
    pub tasks: Vec<TaskSpec>,
    /// Content address of each task, same order.
    pub keys: Vec<String>,
}

impl Dag {
    /// Checks `plan` and orders it.
    pub fn new(plan: &JobPlan) -> Result<Self, ConfigError> {
        let err = |message: String| ConfigError { field: String::new(), message };
        if plan.tasks.is_empty() {
            return Err(err("the job has no task".into()));
        }
        let mut graph = DiGraph::<usize, ()>::new();
        let mut index: BTreeMap<&str, NodeIndex> = BTreeMap::new();
        for (i, t) in plan.tasks.iter().enumerate() {
            if index.insert(t.name.as_str(), graph.add_node(i)).is_some() {
                return Err(err(format!("two tasks are named `{}`", t.name)));
            }
        }
        for t in &plan.tasks {
            for d in &t.deps {
                let Some(&from) = index.get(d.as_str()) else {
                    return Err(err(format!("task `{}` depends on unknown task `{d}`", t.name)));
                };
                graph.add_edge(from, index[t.name.as_str()], ());
            }
            if let Some(f) = t.follows.iter().find(|f| !t.deps.contains(f)) {
                return Err(err(format!(
                    "task `{}` follows `{f}`, which is not one of its dependencies",
                    t.name
                )));
            }
        }
        let order = toposort(&graph, None).map_err(|cycle| {
            err(format!(
                "the tasks form a cycle through `{}`",
                plan.tasks[graph[cycle.node_id()]].name
            ))
        })?;
        let tasks: Vec<TaskSpec> = order.iter().map(|&n| plan.tasks[graph[n]].clone()).collect();
        let mut keys: BTreeMap<String, String> = BTreeMap::new();
        let mut ordered_keys = Vec::with_capacity(tasks.len());
        for t in &tasks {
            let mut inputs: Vec<(&str, &str)> =
                t.deps.iter().map(|d| (d.as_str(), keys[d].as_str())).collect();
            inputs.sort();
            let key = content_key(&t.kind, t.version, &t.spec, &inputs);
            keys.insert(t.name.clone(), key.clone());
            ordered_keys.push(key);
        }
        Ok(Self { tasks, keys: ordered_keys })
    }

    /// Edges as (from, to) task names, for display.
    pub fn edges(&self) -> Vec<(String, String)> {
        self.tasks.iter().flat_map(|t| t.deps.iter().map(|d| (d.clone(), t.name.clone()))).collect()
    }
}

/// The content address of a task: sha256 over its kind, its kind's code version (when not 0), its
/// canonical spec (serde_json sorts object keys) and its inputs' names and addresses. Equal
/// addresses compute equal outputs.
pub fn content_key(
    kind: &str,
    version: u32,
    spec: &serde_json::Value,
    inputs: &[(&str, &str)],
) -> String {
    let mut h = Sha256::new();
    h.update(b"hdmi-task-v1\0");
    h.update(kind.as_bytes());
    if version > 0 {
        h.update(format!("@{version}").as_bytes());
    }
    h.update(b"\0");
    h.update(serde_json::to_string(spec).unwrap_or_default().as_bytes());
    for (name, key) in inputs {
        h.update(b"\0");
        h.update(name.as_bytes());
        h.update(b"=");
        h.update(key.as_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn task(name: &str, deps: &[&str]) -> TaskSpec {
        TaskSpec {
            name: name.into(),
            kind: "noop".into(),
            version: 0,
            spec: json!({"n": name}),
            deps: deps.iter().map(|d| (*d).to_owned()).collect(),
            follows: Vec::new(),
        }
    }

    fn plan(tasks: Vec<TaskSpec>) -> JobPlan {
        JobPlan { name: "j".into(), resolved: json!({}), tasks, priority: 0 }
    }

    #[test]
    fn plans_are_ordered_and_checked() {
        let dag = Dag::new(&plan(vec![task("c", &["a", "b"]), task("a", &[]), task("b", &["a"])]))
            .unwrap();
        let names: Vec<&str> = dag.tasks.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["a", "b", "c"]);
        assert_eq!(dag.edges().len(), 3);

        let e = Dag::new(&plan(vec![task("a", &["b"]), task("b", &["a"])])).unwrap_err();
        assert!(e.message.contains("cycle"), "{e}");
        let e = Dag::new(&plan(vec![task("a", &["zz"])])).unwrap_err();
        assert!(e.message.contains("unknown task `zz`"), "{e}");
        let e = Dag::new(&plan(vec![task("a", &[]), task("a", &[])])).unwrap_err();
        assert!(e.message.contains("two tasks are named `a`"), "{e}");
        assert!(Dag::new(&plan(vec![])).is_err());
        let mut follower = task("b", &["a"]);
        follower.follows = vec!["c".into()];
        let e = Dag::new(&plan(vec![task("a", &[]), task("c", &[]), follower])).unwrap_err();
        assert!(e.message.contains("task `b` follows `c`, which is not one of its dep"), "{e}");
    }

    #[test]
    fn keys_depend_on_spec_and_inputs_only() {
        let a = Dag::new(&plan(vec![task("a", &[]), task("b", &["a"])])).unwrap();
        let again = Dag::new(&plan(vec![task("b", &["a"]), task("a", &[])])).unwrap();
        assert_eq!(a.keys, again.keys);
        let mut changed = vec![task("a", &[]), task("b", &["a"])];
        changed[0].spec = json!({"n": "a", "seed": 1});
        let c = Dag::new(&plan(changed)).unwrap();
        assert_ne!(a.keys[0], c.keys[0]);
        assert_ne!(a.keys[1], c.keys[1], "a changed input changes the dependent's key");
        let mut following = vec![task("a", &[]), task("b", &["a"])];
        following[1].follows = vec!["a".into()];
        assert_eq!(Dag::new(&plan(following)).unwrap().keys, a.keys, "following is not content");
        // Object key order does not matter.
        assert_eq!(
            content_key("k", 0, &json!({"x": 1, "y": 2}), &[]),
            content_key("k", 0, &serde_json::from_str(r#"{"y":2,"x":1}"#).unwrap(), &[])
        );
    }

    #[test]
    fn a_bumped_kind_changes_its_tasks_and_their_dependents_keys_only() {
        // a → b → c, and d beside them; b's kind is bumped.
        let tasks = || vec![task("a", &[]), task("b", &["a"]), task("c", &["b"]), task("d", &[])];
        let before = Dag::new(&plan(tasks())).unwrap();
        let mut bumped = tasks();
        bumped[1].version = 1;
        let after = Dag::new(&plan(bumped)).unwrap();
        let key = |dag: &Dag, name: &str| {
            dag.keys[dag.tasks.iter().position(|t| t.name == name).unwrap()].clone()
        };
        for (name, changes) in [("a", false), ("b", true), ("c", true), ("d", false)] {
            assert_eq!(key(&before, name) != key(&after, name), changes, "{name}");
        }
        assert_ne!(content_key("k", 1, &json!({}), &[]), content_key("k", 2, &json!({}), &[]));
    }
}
