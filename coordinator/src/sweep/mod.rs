//! Hyperparameter sweeps: a base job config, a search space over any of its fields by dotted
//! path, a searcher that proposes points ([`search`]) and a trial scheduler that stops or
//! clones trials from their intermediate results ([`stopping`]).
//!
//! A sweep file (TOML):
//!
//! ```toml
//! [sweep]
//! name = "goal-lr"
//! base = "smoke-umaze.toml"   # the job config, relative to this file (or an inline [base] table;
//!                             # with both, [base.*] fields are set over the file's)
//! num_trials = 8
//! max_concurrent = 2
//! seeds = 1                   # jobs per trial, the objective is their mean
//! [sweep.objective]
//! task = "report"            # the task whose summary (or metric events) carry the objective
//! metric = "HDMI/single_task" # the report's validation row: the base needs [evaluate.validation]
//! mode = "max"
//! [sweep.search]
//! algorithm = "tpe"           # grid | random | tpe
//! [sweep.scheduler]
//! algorithm = "asha"          # none | asha | median | pbt
//! [params]
//! "hdmi.goal.train.adam.lr" = { log_uniform = [1e-4, 1e-3] }
//! "evaluate.planner.trajectory.sampler.temperature" = { choice = [0.5, 1.0] }
//! ```
//!
//! ASHA and the median rule act on the objective task's metric events as they arrive. For
//! evaluation scores during training, the base job sets `[evaluate.progress]` (`every` steps) and
//! the objective names its follower: `task = "progress-hdmi"`, `metric = "score"` (see
//! `configs/sweep-umaze-asha.toml`): that task runs beside the trainers and scores their
//! checkpoints as they appear.
//!
//! With `algorithm = "pbt"` (`interval`, `quantile`, `resample_prob`, `factors`), the objective
//! task must be a trainer reporting the objective as it trains (e.g. `task = "train"`, `metric =
//! "loss"`, `mode = "min"`): a trial in the bottom quantile at an interval boundary continues as a
//! new job from a top trial's latest checkpoint with a perturbed point ([`driver`]).
//!
//! Searchers and schedulers are pure functions of the sweep's history (the points proposed so far
//! and the results reported), seeded per trial: whoever holds the history (the journal) holds
//! their whole state, so a restarted coordinator continues a sweep exactly where it was.

pub mod driver;
pub mod search;
pub mod stopping;

use hdmi_shared::serde_defaults::one;
use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::dag::{ConfigError, Planner};

/// `field` for sweep errors.
fn field(path: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError { field: path.into(), message: message.into() }
}

/// A point of the search space: a value per parameter path.
pub type Point = BTreeMap<String, toml::Value>;

/// One parameter's range.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Param {
    /// Every value, in order (grid search enumerates their product).
    Grid(Vec<toml::Value>),
    /// One of the values.
    Choice(Vec<toml::Value>),
    /// A float in [low, high].
    Uniform([f64; 2]),
    /// A float in [low, high], uniform in its logarithm.
    LogUniform([f64; 2]),
    /// An integer in [low, high].
    Int([i64; 2]),
}

impl Param {
    /// The values of a discrete parameter (grid or choice).
    pub fn values(&self) -> Option<&[toml::Value]> {
        match self {
            Self::Grid(v) | Self::Choice(v) => Some(v),
            _ => None,
        }
    }

    /// A value inside the range (the first value, or the low end), to check the path with.
    fn example(&self) -> toml::Value {
        match self {
            Self::Grid(v) | Self::Choice(v) => v[0].clone(),
            Self::Uniform([lo, _]) | Self::LogUniform([lo, _]) => toml::Value::Float(*lo),
            Self::Int([lo, _]) => toml::Value::Integer(*lo),
        }
    }

    fn validate(&self) -> Result<(), String> {
        match self {
            Self::Grid(v) | Self::Choice(v) if v.is_empty() => Err("has no values".into()),
            Self::Uniform([lo, hi]) if lo >= hi || !lo.is_finite() || !hi.is_finite() => {
                Err(format!("needs finite low < high, not [{lo}, {hi}]"))
            }
            Self::LogUniform([lo, hi]) if !(*lo > 0.0 && lo < hi && hi.is_finite()) => {
                Err(format!("needs 0 < low < high, not [{lo}, {hi}]"))
            }
            Self::Int([lo, hi]) if lo > hi => Err(format!("needs low ≤ high, not [{lo}, {hi}]")),
            _ => Ok(()),
        }
    }
}

/// Maximize or minimize the objective.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Larger is better (a score).
    #[default]
    Max,
    /// Smaller is better (a loss).
    Min,
}

impl Mode {
    /// `value` as a loss: smaller is better whatever the mode.
    pub fn loss(self, value: f64) -> f64 {
        match self {
            Self::Max => -value,
            Self::Min => value,
        }
    }
}

/// What the sweep optimizes: a value the trial's job reports from one of its tasks, as a
/// `metrics` entry of the task's summary at the end or as metric events on the way (the trial
/// scheduler's intermediate results).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Objective {
    /// The task that reports it (`report`: the job's report, whose metrics are the score
    /// table's rows, e.g. `HDMI/single_task`).
    #[serde(default = "default_objective_task")]
    pub task: String,
    /// The metric's name.
    pub metric: String,
    /// Maximize or minimize.
    #[serde(default)]
    pub mode: Mode,
}

/// The sweep's settings (`[sweep]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSettings {
    /// A name for listings.
    pub name: String,
    /// The base job config file, relative to the sweep file (or give an inline `[base]`; with
    /// both, the `[base]` fields change the file's); the CLI puts it inline before submitting
    /// ([`Sweep::inline_file`]).
    #[serde(default)]
    pub base: Option<String>,
    /// Trials to run (grid search: at most the grid's size; default the whole grid).
    #[serde(default)]
    pub num_trials: Option<i64>,
    /// Trials running at once.
    #[serde(default = "one")]
    pub max_concurrent: i64,
    /// Jobs per trial; with more than one, job k gets seed k in every `seed_paths` field. The
    /// trial's objective is their mean.
    #[serde(default = "one")]
    pub seeds: i64,
    /// The config fields a trial's seed is written to.
    #[serde(default = "default_seed_paths")]
    pub seed_paths: Vec<String>,
    /// What to optimize.
    pub objective: Objective,
    /// How points are proposed.
    #[serde(default)]
    pub search: search::SearchConfig,
    /// How trials are stopped early or cloned.
    #[serde(default)]
    pub scheduler: stopping::SchedulerConfig,
}

fn default_objective_task() -> String {
    hdmi_shared::task::names::REPORT.into()
}

fn default_seed_paths() -> Vec<String> {
    vec!["evaluate.seed".into()]
}

/// A validated sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct Sweep {
    /// Its settings.
    pub settings: SweepSettings,
    /// The base job config.
    pub base: toml::Table,
    /// The search space, by parameter path.
    pub space: BTreeMap<String, Param>,
    /// Trials to run.
    pub num_trials: usize,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    sweep: SweepSettings,
    #[serde(default)]
    base: Option<toml::Table>,
    #[serde(default)]
    params: BTreeMap<String, Param>,
}

/// Sets every field of `changes` in `base`, tables field by field (so that `[base.evaluate.x]`
/// adds `x` and keeps the rest of `[evaluate]`), other values replaced whole. Job configs overlay
/// their variant tables the same way.
pub fn merge(base: &mut toml::Table, changes: toml::Table) {
    for (key, value) in changes {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(c)) => merge(b, c),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

impl Sweep {
    /// Reads the sweep file at `path` and returns it self-contained: a `base` file (relative to
    /// the sweep file) is read and put inline as `[base]`, with the fields of the file's own
    /// `[base]` tables, if any, set over it. This is what is submitted.
    pub fn inline_file(path: &Path) -> Result<String, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| field("", format!("{}: {e}", path.display())))?;
        let mut doc: toml::Table = toml::from_str(&text)
            .map_err(|e| field("", format!("{}: {}", path.display(), e.message())))?;
        let rel =
            doc.get_mut("sweep").and_then(toml::Value::as_table_mut).and_then(|s| s.remove("base"));
        if let Some(rel) = rel {
            let rel = rel.as_str().ok_or_else(|| field("sweep.base", "must be a file path"))?;
            let p = path.parent().unwrap_or(Path::new(".")).join(rel);
            let base = std::fs::read_to_string(&p)
                .map_err(|e| field("sweep.base", format!("{}: {e}", p.display())))?;
            let mut base: toml::Table = toml::from_str(&base)
                .map_err(|e| field("sweep.base", format!("{}: {}", p.display(), e.message())))?;
            match doc.remove("base") {
                Some(toml::Value::Table(changes)) => merge(&mut base, changes),
                Some(_) => {
                    return Err(field("base", "must be a table of changes to the base file"));
                }
                None => {}
            }
            doc.insert("base".into(), toml::Value::Table(base));
        }
        toml::to_string(&doc).map_err(|e| field("", e.to_string()))
    }

    /// Parses a self-contained sweep file (its base inline) and checks everything that does not
    /// need the job planner.
    pub fn from_text(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::parse(text)
            .map_err(|e| field("", format!("{origin}: {}", e.message())))?;
        let file: SweepFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let message = e.inner().message().to_owned();
            field(e.path().to_string(), message)
        })?;
        let base = match (file.base, &file.sweep.base) {
            (Some(t), None) => t,
            (_, Some(_)) => {
                return Err(field("sweep.base", "a submitted sweep carries its base inline"));
            }
            (None, None) => return Err(field("sweep.base", "missing: the job config to sweep")),
        };
        let s = &file.sweep;
        if s.name.trim().is_empty() {
            return Err(field("sweep.name", "must not be empty"));
        }
        if file.params.is_empty() {
            return Err(field("params", "the search space is empty: add at least one parameter"));
        }
        for (name, p) in &file.params {
            p.validate().map_err(|m| field(format!("params.\"{name}\""), m))?;
        }
        if s.max_concurrent < 1 {
            return Err(field("sweep.max_concurrent", "must be at least 1"));
        }
        if s.seeds < 1 {
            return Err(field("sweep.seeds", "must be at least 1"));
        }
        let grid = search::grid_size(&file.params);
        let num_trials = match (s.num_trials, s.search.algorithm) {
            (Some(n), _) if n < 1 => {
                return Err(field("sweep.num_trials", format!("must be at least 1, not {n}")));
            }
            (Some(n), search::Algorithm::Grid) if grid.is_some_and(|g| n as u128 > g) => {
                return Err(field(
                    "sweep.num_trials",
                    format!("{n} is more than the grid's {} points", grid.unwrap_or(0)),
                ));
            }
            (Some(n), _) => n as usize,
            (None, search::Algorithm::Grid) => match grid {
                Some(g) if g <= 1_000_000 => g as usize,
                _ => return Err(field("sweep.num_trials", "the grid is too large: set a budget")),
            },
            (None, _) => return Err(field("sweep.num_trials", "missing: the trial budget")),
        };
        if s.search.algorithm == search::Algorithm::Grid
            && let Some((name, _)) = file.params.iter().find(|(_, p)| p.values().is_none())
        {
            return Err(field(
                format!("params.\"{name}\""),
                "grid search needs grid or choice values",
            ));
        }
        s.search.validate()?;
        s.scheduler.validate()?;
        if s.scheduler.is_pbt() && s.seeds != 1 {
            return Err(field(
                "sweep.seeds",
                "pbt continues each trial from one job's checkpoint: use one seed per trial",
            ));
        }
        Ok(Self { settings: file.sweep, base, space: file.params, num_trials })
    }

    /// Checks the sweep against the job planner: the base must plan, every parameter path must
    /// be a field the job config accepts (tried with a value of its range), and so must the seed
    /// paths when a trial has several jobs.
    pub fn check(&self, planner: &dyn Planner, origin: &str) -> Result<(), ConfigError> {
        let text = toml::to_string(&self.base).map_err(|e| field("base", e.to_string()))?;
        let plan = planner
            .plan(&text, origin)
            .map_err(|e| field("base", format!("the base job config is invalid: {e}")))?;
        let o = &self.settings.objective;
        planner.check_objective(&plan, &o.task, &o.metric)?;
        if self.settings.scheduler.is_pbt() {
            let o = &self.settings.objective;
            match plan.tasks.iter().find(|t| t.name == o.task).map(|t| t.kind.as_str()) {
                Some(k) if PBT_KINDS.contains(&k) => {}
                Some(k) => {
                    return Err(field(
                        "sweep.objective.task",
                        format!(
                            "pbt clones the objective task's checkpoints, and `{}` is a `{k}` \
                             task: name one of kind {}",
                            o.task,
                            PBT_KINDS.join(" or ")
                        ),
                    ));
                }
                None => {
                    return Err(field(
                        "sweep.objective.task",
                        format!("the base job has no task `{}`", o.task),
                    ));
                }
            }
        }
        for (name, p) in &self.space {
            let one: Point = [(name.clone(), p.example())].into();
            planner.plan(&self.trial_config(&one, 0)?, origin).map_err(|e| {
                field(format!("params.\"{name}\""), format!("not a valid job field here: {e}"))
            })?;
        }
        if self.settings.seeds > 1 {
            planner.plan(&self.trial_config(&Point::new(), 1)?, origin).map_err(|e| {
                field("sweep.seed_paths", format!("not valid job fields here: {e}"))
            })?;
        }
        Ok(())
    }

    /// The job config (TOML text) of a trial's job number `seed`: the base with the point's
    /// values and, when a trial has several jobs, `seed` in every seed path.
    pub fn trial_config(&self, point: &Point, seed: i64) -> Result<String, ConfigError> {
        let mut t = self.base.clone();
        for (path, v) in point {
            set_path(&mut t, path, v.clone())
                .map_err(|e| field(format!("params.\"{path}\""), e))?;
        }
        if self.settings.seeds > 1 {
            for path in &self.settings.seed_paths {
                set_path(&mut t, path, toml::Value::Integer(seed))
                    .map_err(|e| field("sweep.seed_paths", e))?;
            }
        }
        toml::to_string(&t).map_err(|e| field("", e.to_string()))
    }
}

/// Task kinds PBT can warm-start: trainers that take a `warm_start` in their spec (the workers'
/// `train` and `train-level`).
pub const PBT_KINDS: &[&str] = &["train", "train-level"];

/// Sets the dotted `path` in `table` to `value`, creating missing tables on the way.
pub fn set_path(table: &mut toml::Table, path: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("`{path}` is not a dotted field path"));
    }
    let (last, tables) = parts.split_last().ok_or_else(|| "an empty path".to_owned())?;
    let mut at = table;
    for (i, part) in tables.iter().enumerate() {
        let entry =
            at.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = entry
            .as_table_mut()
            .ok_or_else(|| format!("`{}` is a value, not a table", parts[..=i].join(".")))?;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_tables_change_the_base_file_field_by_field() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let write = |name: &str, text: &str| {
            std::fs::write(dir.path().join(name), text).unwrap_or_else(|e| panic!("{e}"));
            dir.path().join(name)
        };
        write("job.toml", "name = \"j\"\n[evaluate]\nepisodes = 50\nshards = 2\n");
        let sweep = write(
            "sweep.toml",
            "[sweep]\nname = \"s\"\nbase = \"job.toml\"\n[base]\nname = \"k\"\n\
             [base.evaluate]\nepisodes = 4\n[base.evaluate.progress]\nevery = 100\n",
        );
        let text = Sweep::inline_file(&sweep).unwrap_or_else(|e| panic!("{e}"));
        let doc: toml::Table = toml::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
        let base = doc["base"].as_table().unwrap_or_else(|| panic!("{text}"));
        let expected: toml::Table = toml::from_str(
            "name = \"k\"\n[evaluate]\nepisodes = 4\nshards = 2\n[evaluate.progress]\nevery = 100\n",
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(base, &expected);
        assert!(doc["sweep"].get("base").is_none(), "{text}");
        let bad = write("bad.toml", "base = 3\n[sweep]\nname = \"s\"\nbase = \"job.toml\"\n");
        let e = Sweep::inline_file(&bad).err().unwrap_or_else(|| panic!("accepted"));
        assert_eq!(e.field, "base", "{e}");
    }
}
