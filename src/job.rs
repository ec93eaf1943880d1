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
//! [subgoals]                      # the sections of `hdmi subgoals extract` configs, less run.out / data.path
//! [train]                         # the sections of `hdmi train` configs, less run.out / data.path
//! [diffuser]                      # the same, for the Diffuser-style baseline (a long horizon)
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
//! The two flat baselines share the DiT, the data and the training code and differ in horizon and
//! use: `[train]` is a short-horizon model re-planned every step with the current state and the
//! goal inpainted (Decision-Diffuser style, `[evaluate.flat_planner]`); `[diffuser]` one over a
//! horizon as long as the task (Diffuser: 128 / 256 / 384 on umaze / medium / large), planned once
//! per episode and tracked by Diffuser's rule unless `[evaluate.diffuser_planner]` says otherwise
//! (reference/maze2d.md §6.4).
//! Relative paths are resolved by the process that plans (the coordinator).

use std::collections::BTreeMap;
use std::path::PathBuf;

use hdmi_coordinator::{ConfigError, JobPlan, Planner, TaskSpec};
use hdmi_shared::task::names;
use hdmi_sim::role::{Dataset, DatasetSpec, Reference, ReferenceSpec};
use hdmi_workers::evaluate::{EvalSpec, PlannerSpec, Protocol};
use hdmi_workers::hierarchy::{ExtractConfig, Extractor, store};
use hdmi_workers::kinds::{
    Assemble, Cluster, Critic, Evaluate, ExtractSpec, LevelSpec, ShardSpec, Sleep, SleepSpec,
    Subgoals, Train, TrainLevel, TrainSpec,
};
use hdmi_workers::planner::{FlatPlannerConfig, HdmiPlannerConfig};
use hdmi_workers::train::{Level, LevelConfig, SegmentationConfig, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::report::{Report, ReportSpec};

/// A job config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobConfig {
    /// Job name: letters, digits, `-`, `_`.
    pub name: String,
    /// Local runtime sizing.
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// The offline dataset.
    #[serde(default)]
    pub dataset: Option<DatasetConfig>,
    /// Subgoal extraction (a `hdmi subgoals extract` config without `run.out` and `data.path`).
    #[serde(default)]
    pub subgoals: Option<toml::Table>,
    /// The flat model (a `hdmi train` config without `run.out` and `data.path`).
    #[serde(default)]
    pub train: Option<toml::Table>,
    /// The Diffuser-style baseline's model: a `hdmi train` config as `train`, usually with a
    /// horizon as long as the task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diffuser: Option<toml::Table>,
    /// HDMI's three training shards (`[hdmi.goal]`, `[hdmi.trajectory]`, `[hdmi.inverse_dynamics]`:
    /// `hdmi-workers` level configs without `run.out`, `data.path` and `level`).
    #[serde(default)]
    pub hdmi: Option<HdmiSection>,
    /// Evaluation and the report.
    #[serde(default)]
    pub evaluate: Option<EvaluateConfig>,
    /// Trivial tasks (scheduler benchmarks and tests).
    #[serde(default)]
    pub sleep: Option<SleepConfig>,
}

/// HDMI's three learners.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HdmiSection {
    /// The goal diffuser.
    #[serde(default)]
    pub goal: toml::Table,
    /// The trajectory diffuser.
    #[serde(default)]
    pub trajectory: toml::Table,
    /// The inverse dynamics.
    #[serde(default)]
    pub inverse_dynamics: toml::Table,
}

/// How the trained policies are evaluated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateConfig {
    /// Episodes per row, protocol and planning seed.
    pub episodes: usize,
    /// Evaluation tasks per row, protocol and planning seed (the episodes split across them and
    /// the sim actors).
    #[serde(default = "one_usize")]
    pub shards: usize,
    /// Seed of the evaluation envs and planners.
    #[serde(default)]
    pub seed: u64,
    /// Planning seeds (the paper's tables: mean and standard error over 5): each row and protocol
    /// runs `episodes` episodes per planning seed, every one with its own env and planner noise
    /// (seed j's are the evaluation's episodes j·`episodes` to (j + 1)·`episodes` − 1). The
    /// report gives the mean ± standard error over all of them and, beside it, over the seeds'
    /// means.
    #[serde(default = "one_usize", skip_serializing_if = "is_one")]
    pub planning_seeds: usize,
    /// `single_task` and/or `multi2d`.
    #[serde(default = "single_task")]
    pub protocols: Vec<Protocol>,
    /// Episodes of each reference policy (random, D4RL's controller recipe, re-planning expert).
    #[serde(default = "hundred")]
    pub reference_episodes: usize,
    /// Episodes whose executed paths the report draws.
    #[serde(default = "four")]
    pub record_paths: usize,
    /// HDMI's planner knobs.
    #[serde(default)]
    pub planner: HdmiPlannerConfig,
    /// The flat baseline's planner knobs (evaluated when `[train]` is present).
    #[serde(default)]
    pub flat_planner: FlatPlannerConfig,
    /// The Diffuser-style baseline's planner knobs (evaluated when `[diffuser]` is present; by
    /// default Diffuser's: plan once, track the planned states).
    #[serde(default)]
    pub diffuser_planner: FlatPlannerConfig,
    /// Scores during training (`[evaluate.progress]`): a `progress-*` task per row follows the
    /// row's trainers and evaluates their checkpoints as they appear.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress: Option<ProgressConfig>,
    /// More rows over the same trained models, each with its own planner knobs
    /// (`[evaluate.variants.hdmi.NAME]`, `[evaluate.variants.flat.NAME]`,
    /// `[evaluate.variants.diffuser.NAME]`): rows `HDMI (NAME)`, `Flat diffuser (NAME)` and
    /// `Diffuser-style (NAME)`, tasks `evaluate-hdmi-NAME-…`. For comparing action rules or
    /// samplers in one report without training again. In the config file a variant lists only
    /// what it changes: the rest comes from its row's planner (`[evaluate.planner]`,
    /// `[evaluate.flat_planner]` or `[evaluate.diffuser_planner]`, nested tables merged key by
    /// key); here it is the whole resolved planner.
    #[serde(default, skip_serializing_if = "Variants::is_empty")]
    pub variants: Variants,
}

/// `[evaluate.variants]`: extra rows by planner kind and name.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variants {
    /// HDMI's planner, other knobs.
    #[serde(default)]
    pub hdmi: BTreeMap<String, HdmiPlannerConfig>,
    /// The flat baseline's planner, other knobs.
    #[serde(default)]
    pub flat: BTreeMap<String, FlatPlannerConfig>,
    /// The Diffuser-style baseline's planner, other knobs.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub diffuser: BTreeMap<String, FlatPlannerConfig>,
}

impl Variants {
    fn is_empty(&self) -> bool {
        self.hdmi.is_empty() && self.flat.is_empty() && self.diffuser.is_empty()
    }

    /// Every variant as (its config section, its name, its planner).
    fn all(&self) -> impl Iterator<Item = (String, &str, PlannerSpec)> {
        let hdmi = self.hdmi.iter().map(|(n, p)| ("hdmi", n, PlannerSpec::Hdmi(p.clone())));
        let flat = self.flat.iter().map(|(n, p)| ("flat", n, PlannerSpec::Flat(p.clone())));
        let diffuser =
            self.diffuser.iter().map(|(n, p)| ("diffuser", n, PlannerSpec::Diffuser(p.clone())));
        hdmi.chain(flat)
            .chain(diffuser)
            .map(|(kind, name, p)| (format!("evaluate.variants.{kind}.{name}"), name.as_str(), p))
    }
}

/// Evaluation during training: what sweeps' early stopping acts on (`task = "progress-hdmi"`,
/// `metric = "score"`), and the report's score-over-steps table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressConfig {
    /// Training steps between evaluations (of the slowest of the row's trainers still running).
    pub every: u64,
    /// Episodes per evaluation (every evaluation runs the same starts and goals).
    #[serde(default = "ten")]
    pub episodes: usize,
    /// Goal protocol.
    #[serde(default = "single")]
    pub protocol: Protocol,
}

fn ten() -> usize {
    10
}
fn single() -> Protocol {
    Protocol::SingleTask
}

fn is_one(n: &usize) -> bool {
    *n == 1
}
fn one_usize() -> usize {
    1
}
fn hundred() -> usize {
    100
}
fn four() -> usize {
    4
}
fn single_task() -> Vec<Protocol> {
    vec![Protocol::SingleTask]
}

/// What `hdmi run` starts on this machine.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Worker processes.
    #[serde(default = "two")]
    pub workers: u32,
    /// Sim-actor processes.
    #[serde(default = "one")]
    pub sim_actors: u32,
    /// Threads per agent.
    #[serde(default = "one")]
    pub threads: u32,
    /// Tasks per worker at once.
    #[serde(default = "one")]
    pub worker_slots: u32,
    /// Subgoal tasks (each plans clusters `c` with `c % n == i`).
    #[serde(default = "two")]
    pub subgoal_shards: u32,
    /// Attempts per task before the job fails.
    #[serde(default = "three")]
    pub max_attempts: u32,
}

fn one() -> u32 {
    1
}
fn two() -> u32 {
    2
}
fn three() -> u32 {
    3
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            workers: 2,
            sim_actors: 1,
            threads: 1,
            worker_slots: 1,
            subgoal_shards: 2,
            max_attempts: 3,
        }
    }
}

/// The dataset: generated (`env`, `steps`) or loaded (`path`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// Map to generate on.
    #[serde(default)]
    pub env: Option<String>,
    /// Rows to generate.
    #[serde(default)]
    pub steps: Option<u64>,
    /// Generation seed.
    #[serde(default)]
    pub seed: u64,
    /// Action noise (D4RL: 0.5).
    #[serde(default = "half")]
    pub action_noise: f64,
    /// An existing D4RL-layout file instead.
    #[serde(default)]
    pub path: Option<PathBuf>,
}

fn half() -> f64 {
    0.5
}

/// Trivial tasks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SleepConfig {
    /// How many.
    pub tasks: u32,
    /// Each sleeps this long, ms.
    #[serde(default)]
    pub ms: u64,
    /// Each reports metric `value` rising linearly to this over `steps` steps, and this as its
    /// summary's `metrics.value` (a known objective for sweeps).
    #[serde(default)]
    pub value: f64,
    /// Steps of the sleep (at least 1).
    #[serde(default = "one_step")]
    pub steps: u64,
}

fn one_step() -> u64 {
    1
}

fn field(path: &str, message: impl Into<String>) -> ConfigError {
    ConfigError { field: path.to_owned(), message: message.into() }
}

/// Deserializes `value` as `T`, naming the failing field path under `prefix`.
fn typed<T: serde::de::DeserializeOwned>(
    value: toml::Value,
    prefix: &str,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let inner = e.path().to_string();
        let path = match (prefix.is_empty(), inner == ".") {
            (true, _) => inner,
            (false, true) => prefix.to_owned(),
            (false, false) => format!("{prefix}.{inner}"),
        };
        field(&path, e.into_inner().to_string())
    })
}

/// Fills the fields a job sets itself (`run.out`, `data.path`), refusing them from the user.
fn with_job_fields(table: toml::Table, section: &str) -> Result<toml::Value, ConfigError> {
    with_fields(table, section, &[])
}

/// [`with_job_fields`], plus top-level `extra` keys set by the job.
fn with_fields(
    mut table: toml::Table,
    section: &str,
    extra: &[(&str, &str)],
) -> Result<toml::Value, ConfigError> {
    for (key, value) in extra {
        if table.contains_key(*key) {
            return Err(field(&format!("{section}.{key}"), "is set by the job: remove it"));
        }
        table.insert((*key).to_owned(), toml::Value::String((*value).to_owned()));
    }
    for (sub, key) in [("run", "out"), ("data", "path")] {
        let entry = table.entry(sub).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let toml::Value::Table(t) = entry else {
            return Err(field(&format!("{section}.{sub}"), "must be a table"));
        };
        if t.contains_key(key) {
            return Err(field(
                &format!("{section}.{sub}.{key}"),
                "is set by the job (the task's output folder / the job's dataset): remove it",
            ));
        }
        t.insert(key.to_owned(), toml::Value::String(String::new()));
    }
    Ok(toml::Value::Table(table))
}

fn workers_error(section: &str, e: hdmi_workers::Error) -> ConfigError {
    match e {
        hdmi_workers::Error::InvalidConfig { field: f, problem } => {
            field(&format!("{section}.{f}"), problem)
        }
        other => field(section, other.to_string()),
    }
}

/// A name that can be part of a folder's or a task's name: letters, digits, `-` or `_`.
fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Makes each `[evaluate.variants.KIND.NAME]` table an overlay: it is merged over a copy of its
/// row's own planner table (`evaluate.planner` for `hdmi`, `evaluate.flat_planner` for `flat`,
/// `evaluate.diffuser_planner` for `diffuser`),
/// nested tables key by key, so that a variant names only the knobs it changes. Anything that is
/// not a table is left for the typed parse to refuse.
fn overlay_variants(table: &mut toml::Table) {
    fn merge(base: &mut toml::Table, over: toml::Table) {
        for (key, value) in over {
            match (base.get_mut(&key), value) {
                (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
                (_, value) => {
                    base.insert(key, value);
                }
            }
        }
    }
    let Some(toml::Value::Table(evaluate)) = table.get_mut("evaluate") else { return };
    for (kind, planner) in
        [("hdmi", "planner"), ("flat", "flat_planner"), ("diffuser", "diffuser_planner")]
    {
        let base = match evaluate.get(planner) {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => toml::Table::new(),
        };
        let Some(toml::Value::Table(variants)) = evaluate.get_mut("variants") else { return };
        let Some(toml::Value::Table(named)) = variants.get_mut(kind) else { continue };
        for (_, variant) in named.iter_mut() {
            if let toml::Value::Table(over) = variant {
                let mut merged = base.clone();
                merge(&mut merged, std::mem::take(over));
                *over = merged;
            }
        }
    }
}

/// Parses and validates a job config.
pub fn parse(text: &str, origin: &str) -> Result<JobConfig, ConfigError> {
    let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        field("", format!("{origin}: {}", e.to_string().trim_end().replace('\n', " ")))
    })?;
    overlay_variants(&mut table);
    let cfg: JobConfig = typed(toml::Value::Table(table), "")?;
    if !valid_name(&cfg.name) {
        return Err(field("name", "must be letters, digits, `-` or `_` (it names the run folder)"));
    }
    let r = &cfg.runtime;
    for (f, v) in [
        ("runtime.workers", r.workers),
        ("runtime.threads", r.threads),
        ("runtime.worker_slots", r.worker_slots),
        ("runtime.subgoal_shards", r.subgoal_shards),
        ("runtime.max_attempts", r.max_attempts),
    ] {
        if v == 0 {
            return Err(field(f, "must be at least 1"));
        }
    }
    if let Some(d) = &cfg.dataset {
        match (&d.env, d.steps, &d.path) {
            (Some(env), Some(steps), None) => {
                hdmi_sim::Maze::by_name(env).map_err(|e| field("dataset.env", e.to_string()))?;
                if steps == 0 {
                    return Err(field("dataset.steps", "must be at least 1"));
                }
                if r.sim_actors == 0 {
                    return Err(field(
                        "runtime.sim_actors",
                        "a generated dataset needs a sim actor",
                    ));
                }
            }
            (None, None, Some(_)) => {}
            (Some(_), None, None) => {
                return Err(field("dataset.steps", "is needed with dataset.env"));
            }
            _ => {
                return Err(field(
                    "dataset",
                    "give either env and steps (generate) or path (load)",
                ));
            }
        }
    }
    if cfg.hdmi.is_some() && cfg.subgoals.is_none() {
        return Err(field("hdmi", "trains on the hierarchical dataset: add [subgoals]"));
    }
    if let Some(e) = &cfg.evaluate {
        if cfg.hdmi.is_none() && cfg.train.is_none() && cfg.diffuser.is_none() {
            return Err(field(
                "evaluate",
                "has nothing to evaluate: add [hdmi], [train] and/or [diffuser]",
            ));
        }
        if e.episodes == 0 {
            return Err(field("evaluate.episodes", "must be at least 1"));
        }
        if e.shards == 0 || e.shards > e.episodes {
            return Err(field("evaluate.shards", "must be between 1 and evaluate.episodes"));
        }
        if e.planning_seeds == 0 {
            return Err(field("evaluate.planning_seeds", "must be at least 1"));
        }
        if e.protocols.is_empty() {
            return Err(field("evaluate.protocols", "name at least one protocol"));
        }
        if r.sim_actors == 0 {
            return Err(field("runtime.sim_actors", "evaluation needs a sim actor"));
        }
        if let Some(p) = &e.progress {
            if p.every == 0 {
                return Err(field("evaluate.progress.every", "must be at least 1 step"));
            }
            if p.episodes == 0 {
                return Err(field("evaluate.progress.episodes", "must be at least 1"));
            }
        }
        e.planner.validate().map_err(|err| workers_error("evaluate.planner", err))?;
        e.flat_planner.validate().map_err(|err| workers_error("evaluate.flat_planner", err))?;
        e.diffuser_planner
            .validate()
            .map_err(|err| workers_error("evaluate.diffuser_planner", err))?;
        for (section, name, planner) in e.variants.all() {
            if !valid_name(name) {
                return Err(field(
                    &section,
                    "a variant's name must be letters, digits, `-` or `_`",
                ));
            }
            let (trained, checked) = match &planner {
                PlannerSpec::Hdmi(p) => (cfg.hdmi.is_some(), p.validate()),
                PlannerSpec::Flat(p) => (cfg.train.is_some(), p.validate()),
                PlannerSpec::Diffuser(p) => (cfg.diffuser.is_some(), p.validate()),
            };
            if !trained {
                let why =
                    "its kind's models are not trained here: add [hdmi], [train] or [diffuser]";
                return Err(field(&section, why));
            }
            checked.map_err(|err| workers_error(&section, err))?;
        }
        if eval_env(&cfg).is_none() {
            return Err(field("dataset.env", "evaluation needs the map: give dataset.env"));
        }
    }
    if cfg.dataset.is_none()
        && (cfg.subgoals.is_some() || cfg.train.is_some() || cfg.diffuser.is_some())
    {
        return Err(field("dataset", "is needed by [subgoals], [train] and [diffuser]"));
    }
    if cfg.dataset.is_none() && cfg.sleep.is_none() {
        return Err(field("", "the job has nothing to do: add [dataset] (and stages) or [sleep]"));
    }
    if let Some(t) = &cfg.subgoals {
        extract_config(t)?;
    }
    for (section, t) in flat_models(&cfg) {
        let tc = train_config(t, section)?;
        // Diffuser's cut is at the map's fixed goal: refuse any other point.
        if let (SegmentationConfig::Diffuser { goal, .. }, Some(env)) =
            (tc.data.segmentation, eval_env(&cfg))
        {
            let fixed = hdmi_sim::Maze::by_name(&env)
                .map_err(|e| field("dataset.env", e.to_string()))?
                .goal_xy();
            if goal.iter().zip(fixed).any(|(g, f)| (f64::from(*g) - f).abs() > 1e-6) {
                return Err(field(
                    &format!("{section}.data.segmentation.goal"),
                    format!("must be {env}'s fixed goal, [{}, {}]", fixed[0], fixed[1]),
                ));
            }
        }
    }
    if let Some(h) = &cfg.hdmi {
        for (level, t) in h.levels() {
            level_config(level, t)?;
        }
    }
    Ok(cfg)
}

impl HdmiSection {
    fn levels(&self) -> [(Level, &toml::Table); 3] {
        [
            (Level::Goal, &self.goal),
            (Level::Trajectory, &self.trajectory),
            (Level::InverseDynamics, &self.inverse_dynamics),
        ]
    }
}

fn level_config(level: Level, t: &toml::Table) -> Result<LevelConfig, ConfigError> {
    let section = format!("hdmi.{}", level.as_str());
    let cfg: LevelConfig =
        typed(with_fields(t.clone(), &section, &[("level", level.as_str())])?, &section)?;
    cfg.validate().map_err(|e| workers_error(&section, e))?;
    Ok(cfg)
}

/// The map episodes run on: the dataset's.
fn eval_env(cfg: &JobConfig) -> Option<String> {
    cfg.dataset.as_ref().and_then(|d| d.env.clone())
}

/// The training task of each level.
fn level_task(level: Level) -> &'static str {
    match level {
        Level::Goal => names::TRAIN_GOAL,
        Level::Trajectory => names::TRAIN_TRAJECTORY,
        Level::InverseDynamics => names::TRAIN_INVERSE,
    }
}

fn extract_config(t: &toml::Table) -> Result<ExtractConfig, ConfigError> {
    let cfg: ExtractConfig = typed(with_job_fields(t.clone(), "subgoals")?, "subgoals")?;
    cfg.validate().map_err(|e| workers_error("subgoals", e))?;
    Ok(cfg)
}

/// The flat models a job trains, as (config section, table): the section names the training
/// task too (`train`, `train-diffuser`).
fn flat_models(cfg: &JobConfig) -> impl Iterator<Item = (&'static str, &toml::Table)> {
    [("train", &cfg.train), ("diffuser", &cfg.diffuser)]
        .into_iter()
        .filter_map(|(section, t)| Some((section, t.as_ref()?)))
}

/// The task that trains the flat model of config section `section`.
fn flat_task(section: &str) -> String {
    match section {
        "train" => names::TRAIN.to_owned(),
        other => format!("train-{other}"),
    }
}

fn train_config(t: &toml::Table, section: &str) -> Result<TrainConfig, ConfigError> {
    let cfg: TrainConfig = typed(with_job_fields(t.clone(), section)?, section)?;
    cfg.validate().map_err(|e| workers_error(section, e))?;
    Ok(cfg)
}

/// Plans a parsed job.
pub fn plan(cfg: &JobConfig) -> Result<JobPlan, ConfigError> {
    let mut tasks = Vec::new();
    if let Some(d) = &cfg.dataset {
        let spec = match (&d.env, d.steps, &d.path) {
            (Some(env), Some(steps), _) => DatasetSpec::Generate {
                env: env.clone(),
                steps,
                seed: d.seed,
                action_noise: d.action_noise,
            },
            (_, _, Some(path)) => {
                let path = std::fs::canonicalize(path)
                    .map_err(|e| field("dataset.path", format!("{}: {e}", path.display())))?;
                let sha256 = hdmi_shared::fs::file_sha256(&path)
                    .map_err(|e| field("dataset.path", format!("{}: {e}", path.display())))?;
                DatasetSpec::Load { path, sha256 }
            }
            _ => return Err(field("dataset", "give either env and steps or path")),
        };
        tasks.push(TaskSpec::new::<Dataset>(names::DATASET, &spec, &[])?);
    }
    let dataset = [names::DATASET.to_owned()];
    if let Some(t) = &cfg.subgoals {
        let ex = extract_config(t)?;
        let extract = |extract: &ExtractConfig, shard, format| ExtractSpec {
            extract: extract.clone(),
            shard,
            format,
        };
        let cluster = extract(&ex, None, None);
        tasks.push(TaskSpec::new::<Cluster>(names::CLUSTER, &cluster, &dataset)?);
        let mut shard_deps = vec![names::DATASET.to_owned(), names::CLUSTER.to_owned()];
        if ex.extractor == Extractor::Sorb {
            // The critic reads neither the clustering nor the segments: leaving them out of its
            // spec keeps its content address, and its trained networks, when they change. (The
            // search stays: its MaxDist is checked against the critic's bins.)
            let own = ExtractConfig {
                cluster: Default::default(),
                segments: Default::default(),
                ..ex.clone()
            };
            let critic = extract(&own, None, None);
            tasks.push(TaskSpec::new::<Critic>(names::CRITIC, &critic, &dataset)?);
            shard_deps.push(names::CRITIC.into());
        }
        let n = cfg.runtime.subgoal_shards;
        let mut assemble_deps = vec![names::DATASET.to_owned()];
        for i in 0..n {
            let name = names::subgoals(i);
            let shard = ShardSpec { index: i as usize, count: n as usize };
            let spec = extract(&ex, Some(shard), Some(store::FORMAT));
            tasks.push(TaskSpec::new::<Subgoals>(&name, &spec, &shard_deps)?);
            assemble_deps.push(name);
        }
        let spec = extract(&ex, None, Some(store::FORMAT));
        tasks.push(TaskSpec::new::<Assemble>(names::ASSEMBLE, &spec, &assemble_deps)?);
    }
    for (section, t) in flat_models(cfg) {
        let spec = TrainSpec { train: train_config(t, section)?, warm_start: None };
        tasks.push(TaskSpec::new::<Train>(flat_task(section), &spec, &dataset)?);
    }
    if let Some(h) = &cfg.hdmi {
        for (level, t) in h.levels() {
            let spec = LevelSpec { level: level_config(level, t)?, warm_start: None };
            let deps = [names::ASSEMBLE.to_owned()];
            tasks.push(TaskSpec::new::<TrainLevel>(level_task(level), &spec, &deps)?);
        }
    }
    let resolved = serde_json::to_value(cfg).map_err(|e| field("", e.to_string()))?;
    if let Some(e) = &cfg.evaluate {
        plan_evaluation(cfg, e, &resolved, &mut tasks)?;
    }
    if let Some(s) = &cfg.sleep {
        for index in 0..s.tasks {
            let spec = SleepSpec { ms: s.ms, index, value: s.value, steps: s.steps };
            tasks.push(TaskSpec::new::<Sleep>(format!("sleep-{index}"), &spec, &[])?);
        }
    }
    Ok(JobPlan { name: cfg.name.clone(), resolved, tasks })
}

/// The HDMI pipeline's planner, for the coordinator.
pub struct HdmiPlanner;

impl Planner for HdmiPlanner {
    fn plan(&self, config_toml: &str, origin: &str) -> Result<JobPlan, ConfigError> {
        plan(&parse(config_toml, origin)?)
    }
}

/// The evaluation tasks of every row and protocol, the reference rows, and the report.
fn plan_evaluation(
    cfg: &JobConfig,
    e: &EvaluateConfig,
    resolved: &serde_json::Value,
    tasks: &mut Vec<TaskSpec>,
) -> Result<(), ConfigError> {
    let env = eval_env(cfg).ok_or_else(|| field("dataset.env", "evaluation needs the map"))?;
    let refs = hdmi_sim::ref_scores::normalizing(&env)
        .ok_or_else(|| field("dataset.env", format!("{env} has no reference scores")))?;
    let time_limit =
        hdmi_sim::Maze::by_name(&env).map_err(|e| field("dataset.env", e.to_string()))?.time_limit;
    // (label, task-name slug, planner, deps, is a variant) per row.
    let mut rows: Vec<(String, String, PlannerSpec, Vec<String>, bool)> = Vec::new();
    let row = |planner: &PlannerSpec, variant: Option<&str>| {
        let (label, slug, deps) = match planner {
            PlannerSpec::Hdmi(_) => {
                let deps = [Level::Goal, Level::Trajectory, Level::InverseDynamics]
                    .map(|l| level_task(l).to_owned())
                    .to_vec();
                ("HDMI", "hdmi", deps)
            }
            PlannerSpec::Flat(_) => ("Flat diffuser", "flat", vec![flat_task("train")]),
            PlannerSpec::Diffuser(_) => ("Diffuser-style", "diffuser", vec![flat_task("diffuser")]),
        };
        match variant {
            None => (label.to_owned(), slug.to_owned(), planner.clone(), deps, false),
            Some(v) => {
                (format!("{label} ({v})"), format!("{slug}-{v}"), planner.clone(), deps, true)
            }
        }
    };
    if cfg.hdmi.is_some() {
        rows.push(row(&PlannerSpec::Hdmi(e.planner.clone()), None));
    }
    if cfg.train.is_some() {
        rows.push(row(&PlannerSpec::Flat(e.flat_planner.clone()), None));
    }
    if cfg.diffuser.is_some() {
        rows.push(row(&PlannerSpec::Diffuser(e.diffuser_planner.clone()), None));
    }
    for (_, name, planner) in e.variants.all() {
        rows.push(row(&planner, Some(name)));
    }
    let mut report_deps: Vec<String> = tasks.iter().map(|t| t.name.clone()).collect();
    for (label, slug, planner, deps, variant) in rows {
        if let (Some(p), false) = (&e.progress, variant) {
            let spec = EvalSpec {
                label: label.clone(),
                env: env.clone(),
                protocol: p.protocol,
                episodes: p.episodes,
                first_episode: 0,
                seed: e.seed,
                planning_seed: 0,
                ref_min: refs.min,
                ref_max: refs.max,
                time_limit: Some(time_limit),
                record_paths: 0,
                planner: planner.clone(),
                every: Some(p.every),
            };
            let name = format!("progress-{slug}");
            let mut follower = TaskSpec::new::<Evaluate>(&name, &spec, &deps)?;
            follower.follows = deps.clone();
            tasks.push(follower);
            report_deps.push(name);
        }
        for protocol in &e.protocols {
            let p = match protocol {
                Protocol::SingleTask => "single",
                Protocol::Multi2d => "multi2d",
            };
            // Task `evaluate-{slug}-{p}-{i}` runs shard i % shards of planning seed i / shards;
            // episode indices run on over the seeds, so every episode has its own seed.
            let mut first = 0;
            for seed in 0..e.planning_seeds {
                for shard in 0..e.shards {
                    let i = seed * e.shards + shard;
                    let episodes =
                        e.episodes / e.shards + usize::from(shard < e.episodes % e.shards);
                    let spec = EvalSpec {
                        label: label.clone(),
                        env: env.clone(),
                        protocol: *protocol,
                        episodes,
                        first_episode: first,
                        seed: e.seed,
                        planning_seed: seed,
                        ref_min: refs.min,
                        ref_max: refs.max,
                        time_limit: Some(time_limit),
                        record_paths: if i == 0 { e.record_paths } else { 0 },
                        planner: planner.clone(),
                        every: None,
                    };
                    first += episodes;
                    let name = format!("evaluate-{slug}-{p}-{i}");
                    tasks.push(TaskSpec::new::<Evaluate>(&name, &spec, &deps)?);
                    report_deps.push(name);
                }
            }
        }
    }
    let reference = ReferenceSpec { env, episodes: e.reference_episodes, seed: e.seed };
    tasks.push(TaskSpec::new::<Reference>(names::REFERENCE, &reference, &[])?);
    report_deps.push(names::REFERENCE.into());
    let report = ReportSpec { name: cfg.name.clone(), config: Some(resolved.clone()) };
    tasks.push(TaskSpec::new::<Report>(names::REPORT, &report, &report_deps)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdmi_workers::planner::ActionRule;
    use serde_json::json;

    fn err(text: &str) -> ConfigError {
        parse(text, "test.toml").unwrap_err()
    }

    #[test]
    fn errors_name_the_field_path() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n";
        assert_eq!(err(&format!("{base}bogus = 1\n")).field, "dataset.bogus");
        assert_eq!(err(&format!("{base}[runtime]\nworkers = 0\n")).field, "runtime.workers");
        assert_eq!(
            err("name = \"j\"\n[dataset]\nenv = \"maze2d-nowhere\"\nsteps = 1\n").field,
            "dataset.env"
        );
        assert_eq!(
            err("name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 0\n").field,
            "dataset.steps"
        );
        assert_eq!(
            err(&format!("{base}[train.train]\nsteps = \"many\"\n")).field,
            "train.train.steps"
        );
        assert_eq!(err(&format!("{base}[train.train]\nsteps = 0\n")).field, "train.train.steps");
        let e = err(&format!("{base}[subgoals]\n[subgoals.data]\ngoal_dims = 2\npath = \"x\"\n"));
        assert_eq!(e.field, "subgoals.data.path");
        let e = err(&format!(
            "{base}[subgoals]\n[subgoals.data]\ngoal_dims = 2\n[subgoals.search]\nmax_dist = 99.0\n"
        ));
        assert_eq!(e.field, "subgoals.search.max_dist", "{e}");
        assert_eq!(err("name = \"a b\"\n[sleep]\ntasks = 1\n").field, "name");
        assert!(err("name = \n").message.contains("test.toml"));
    }

    /// Every job config shipped in `configs/` (all but the `flat-*` and `subgoals-*` stage
    /// configs) parses and plans.
    #[test]
    fn shipped_job_configs_plan() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut checked = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if name.ends_with(".toml")
                && !name.starts_with("flat-")
                && !name.starts_with("subgoals-")
                && !name.starts_with("sweep-")
            {
                let text = std::fs::read_to_string(&path).unwrap();
                plan(&parse(&text, &name).unwrap_or_else(|e| panic!("{name}: {e}"))).unwrap();
                checked += 1;
            }
        }
        assert!(checked >= 1, "no job config in {}", dir.display());
    }

    /// The shipped job configs, as (file name, text).
    fn shipped_job_configs() -> Vec<(String, String)> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut configs: Vec<(String, String)> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|entry| entry.unwrap().path())
            .filter_map(|path| {
                let name = path.file_name()?.to_string_lossy().into_owned();
                let job = name.ends_with(".toml")
                    && !["flat-", "subgoals-", "sweep-"].iter().any(|p| name.starts_with(p));
                job.then(|| (name, std::fs::read_to_string(&path).unwrap()))
            })
            .collect();
        configs.sort();
        configs
    }

    /// The content address of every task of every shipped job config, as recorded in
    /// `tests/data/content_keys.json` by the code before task specs were typed (commit
    /// ccee25c): a change to how specs are built or serialized must not change what a task
    /// computes, or every user's cache would silently miss.
    #[test]
    fn shipped_job_configs_keep_their_content_keys() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/content_keys.json");
        let recorded: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let configs = shipped_job_configs();
        assert_eq!(configs.len(), recorded["configs"].as_object().unwrap().len());
        for (name, text) in configs {
            let dag =
                hdmi_coordinator::dag::Dag::new(&plan(&parse(&text, &name).unwrap()).unwrap())
                    .unwrap();
            let keys: BTreeMap<String, String> =
                dag.tasks.iter().map(|t| t.name.clone()).zip(dag.keys).collect();
            let want: BTreeMap<String, String> =
                serde_json::from_value(recorded["configs"][&name].clone())
                    .unwrap_or_else(|e| panic!("{name} is not recorded: {e}"));
            assert_eq!(keys, want, "{name}");
        }
    }

    /// Every sweep file shipped in `configs/` loads, and its parameters are fields of its base.
    #[test]
    fn shipped_sweep_files_check_against_their_base() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut checked = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("sweep-") && name.ends_with(".toml") {
                let text = hdmi_coordinator::sweep::Sweep::inline_file(&path).unwrap();
                let sweep = hdmi_coordinator::sweep::Sweep::from_text(&text, &name).unwrap();
                sweep.check(&HdmiPlanner, &name).unwrap_or_else(|e| panic!("{name}: {e}"));
                checked += 1;
            }
        }
        assert!(checked >= 1, "no sweep file in {}", dir.display());
    }

    #[test]
    fn the_dag_has_one_subgoal_task_per_shard() {
        let text = "name = \"j\"\n[runtime]\nsubgoal_shards = 3\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n\
                    [subgoals]\n[subgoals.data]\ngoal_dims = 2\n[train]\n";
        let p = plan(&parse(text, "t").unwrap()).unwrap();
        let names: Vec<&str> = p.tasks.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "dataset",
                "cluster",
                "critic",
                "subgoals-0",
                "subgoals-1",
                "subgoals-2",
                "assemble",
                "train"
            ]
        );
        let assemble = p.tasks.iter().find(|t| t.name == "assemble").unwrap();
        assert_eq!(assemble.deps, ["dataset", "subgoals-0", "subgoals-1", "subgoals-2"]);
        assert_eq!(p.tasks[3].deps, ["dataset", "cluster", "critic"]);
        hdmi_coordinator::dag::Dag::new(&p).unwrap();
    }

    #[test]
    fn progress_tasks_follow_their_rows_trainers() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [evaluate]\nepisodes = 2\n";
        let p = plan(&parse(&format!("{base}[evaluate.progress]\nevery = 50\n"), "t").unwrap())
            .unwrap();
        let progress = p.tasks.iter().find(|t| t.name == "progress-flat").unwrap();
        assert_eq!(
            (progress.deps.as_slice(), progress.follows.as_slice()),
            (&["train".to_owned()][..], &["train".to_owned()][..])
        );
        let spec: EvalSpec = serde_json::from_value(progress.spec.clone()).unwrap();
        assert_eq!(
            (spec.every, spec.episodes, spec.protocol),
            (Some(50), 10, Protocol::SingleTask)
        );
        let report = p.tasks.iter().find(|t| t.name == "report").unwrap();
        assert!(report.deps.contains(&progress.name));
        // The final evaluation tasks do not follow: they start when training is done.
        let last = p.tasks.iter().find(|t| t.name == "evaluate-flat-single-0").unwrap();
        assert!(last.follows.is_empty() && last.spec.get("every").is_none());
        // Both carry the map's episode length, their progress total (D4RL registers umaze
        // with max_episode_steps = 300).
        let last: EvalSpec = serde_json::from_value(last.spec.clone()).unwrap();
        assert_eq!((spec.time_limit, last.time_limit), (Some(300), Some(300)));
        hdmi_coordinator::dag::Dag::new(&p).unwrap();
        let e = err(&format!("{base}[evaluate.progress]\nevery = 0\n"));
        assert_eq!(e.field, "evaluate.progress.every");
        let e = err(&format!("{base}[evaluate.progress]\nevery = 5\nepisodes = 0\n"));
        assert_eq!(e.field, "evaluate.progress.episodes");
        let e = err(&format!("{base}[evaluate.progress]\nevery = 5\nsteps = 1\n"));
        assert_eq!(e.field, "evaluate.progress.steps", "{e}");
    }

    #[test]
    fn a_lookahead_without_the_waypoint_rule_is_refused_naming_its_planner() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [evaluate]\nepisodes = 2\n";
        let ok = format!("{base}[evaluate.flat_planner]\naction = \"waypoint\"\nlookahead = 0.6\n");
        plan(&parse(&ok, "t").unwrap()).unwrap();
        for section in ["planner", "flat_planner"] {
            let e =
                err(&format!("{base}[evaluate.{section}]\naction = \"track\"\nlookahead = 0.6\n"));
            assert_eq!(e.field, format!("evaluate.{section}.lookahead"), "{e}");
        }
    }

    #[test]
    fn variants_add_rows_over_the_same_trained_models() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [evaluate]\nepisodes = 3\nshards = 2\n";
        let variant = "[evaluate.variants.flat.track]\naction = \"track\"\n";
        let p = plan(&parse(&format!("{base}{variant}"), "t").unwrap()).unwrap();
        let names: Vec<&str> = p.tasks.iter().map(|t| t.name.as_str()).collect();
        for shard in ["0", "1"] {
            let name = format!("evaluate-flat-track-single-{shard}");
            let t = p.tasks.iter().find(|t| t.name == name).unwrap_or_else(|| panic!("{names:?}"));
            assert_eq!(t.deps, ["train"]);
            let spec: EvalSpec = serde_json::from_value(t.spec.clone()).unwrap();
            assert_eq!(spec.label, "Flat diffuser (track)");
            let PlannerSpec::Flat(f) = spec.planner else { panic!("{:?}", spec.planner) };
            assert_eq!(f.action, ActionRule::Track);
            assert!(p.tasks.iter().any(|t| t.name == format!("evaluate-flat-single-{shard}")));
        }
        let report = p.tasks.iter().find(|t| t.name == "report").unwrap();
        assert!(report.deps.iter().any(|d| d == "evaluate-flat-track-single-1"));
        hdmi_coordinator::dag::Dag::new(&p).unwrap();
        // A bad name, a kind whose models the job does not train, and a bad knob are refused.
        let e = err(&format!("{base}[evaluate.variants.flat.\"a b\"]\n"));
        assert_eq!(e.field, "evaluate.variants.flat.a b", "{e}");
        let e = err(&format!("{base}[evaluate.variants.hdmi.paper]\n"));
        assert_eq!(e.field, "evaluate.variants.hdmi.paper", "{e}");
        assert!(e.message.contains("[hdmi]"), "{e}");
        let e = err(&format!("{base}{variant}lookahead = 0.5\n"));
        assert_eq!(e.field, "evaluate.variants.flat.track.lookahead", "{e}");
    }

    #[test]
    fn planning_seeds_give_each_seed_its_own_episodes_and_keep_one_seed_jobs_as_they_were() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [evaluate]\nepisodes = 5\nshards = 2\nprotocols = [\"single_task\"]\n";
        let specs = |text: &str| -> Vec<(String, EvalSpec, serde_json::Value)> {
            let p = plan(&parse(text, "t").unwrap()).unwrap();
            p.tasks
                .iter()
                .filter(|t| t.name.starts_with("evaluate-"))
                .map(|t| {
                    (
                        t.name.clone(),
                        serde_json::from_value(t.spec.clone()).unwrap(),
                        t.spec.clone(),
                    )
                })
                .collect()
        };
        let seeded = specs(&format!("{base}planning_seeds = 3\n"));
        let got: Vec<(&str, usize, usize, usize)> = seeded
            .iter()
            .map(|(n, s, _)| (n.as_str(), s.planning_seed, s.first_episode, s.episodes))
            .collect();
        assert_eq!(
            got,
            [
                ("evaluate-flat-single-0", 0, 0, 3),
                ("evaluate-flat-single-1", 0, 3, 2),
                ("evaluate-flat-single-2", 1, 5, 3),
                ("evaluate-flat-single-3", 1, 8, 2),
                ("evaluate-flat-single-4", 2, 10, 3),
                ("evaluate-flat-single-5", 2, 13, 2),
            ]
        );
        // Planning seed 0's tasks are the one-seed job's, to the JSON: the same cache keys, so
        // giving a job more seeds reuses its evaluations. A one-seed spec has no
        // `planning_seed`: it is the JSON jobs wrote before planning seeds existed.
        let one = specs(base);
        assert_eq!(one.len(), 2);
        for (name, spec, json) in &one {
            let (_, seeded_spec, seeded_json) = seeded.iter().find(|(n, _, _)| n == name).unwrap();
            assert_eq!((spec, json), (seeded_spec, seeded_json));
            assert!(json.get("planning_seed").is_none(), "{json}");
        }
        let e = err(&format!("{base}planning_seeds = 0\n"));
        assert_eq!(e.field, "evaluate.planning_seeds", "{e}");
    }

    #[test]
    fn the_critic_keeps_its_spec_when_the_clustering_or_the_segments_change() {
        let job = |extra: &str| {
            let text = format!(
                "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n\
                 [subgoals]\n[subgoals.data]\nstride = 5\ngoal_dims = 2\n{extra}"
            );
            let p = plan(&parse(&text, "t").unwrap()).unwrap();
            let spec = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap().spec.clone();
            (spec("critic"), spec("cluster"))
        };
        let (critic, cluster) = job("");
        let (spliced_critic, spliced_cluster) = job(
            "[subgoals.cluster]\ntarget_size = 250\nsplice = 2\n[subgoals.segments]\nstates = 8\n",
        );
        assert_eq!(spliced_critic, critic);
        assert_ne!(spliced_cluster, cluster);
        let (trained_longer, _) = job("[subgoals.critic_train]\nsteps = 7\n");
        assert_ne!(trained_longer, critic);
    }

    #[test]
    fn a_variant_changes_only_the_knobs_it_names() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [evaluate]\nepisodes = 2\nshards = 1\nprotocols = [\"single_task\"]\n\
                    [evaluate.flat_planner]\naction = \"waypoint\"\nlookahead = 0.6\n\
                    [evaluate.flat_planner.plan]\nreplan_every = 1\n\
                    [evaluate.flat_planner.plan.sampler]\n\
                    method = { kind = \"ddim\", steps = 10, eta = 0.0 }\n";
        let variant =
            "[evaluate.variants.flat.far]\nlookahead = 1.0\nplan = { replan_every = 4 }\n";
        let cfg = parse(&format!("{base}{variant}"), "t").unwrap();
        let main = &cfg.evaluate.as_ref().unwrap().flat_planner;
        let far = &cfg.evaluate.as_ref().unwrap().variants.flat["far"];
        assert_eq!(far.action, ActionRule::Waypoint);
        assert_eq!(far.lookahead, 1.0);
        assert_eq!(far.plan.replan_every, 4);
        assert_eq!(far.plan.sampler, main.plan.sampler, "the nested sampler is kept");
        assert_ne!(far.plan.sampler, FlatPlannerConfig::default().plan.sampler);
        // Another action rule inherits the lookahead, which only the waypoint rule reads.
        let e = err(&format!("{base}[evaluate.variants.flat.track]\naction = \"track\"\n"));
        assert_eq!(e.field, "evaluate.variants.flat.track.lookahead", "{e}");
        let track = "[evaluate.variants.flat.track]\naction = \"track\"\nlookahead = 0.0\n";
        parse(&format!("{base}{track}"), "t").unwrap();
    }

    #[test]
    fn the_diffuser_style_baseline_trains_its_own_flat_model_and_plans_once() {
        let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                    [train.data]\nhorizon = 20\n[diffuser]\n[diffuser.data]\nhorizon = 128\n\
                    [evaluate]\nepisodes = 2\nshards = 1\nprotocols = [\"single_task\"]\n";
        let variant = "[evaluate.variants.diffuser.inverse]\naction = \"inverse_dynamics\"\n";
        let p = plan(&parse(&format!("{base}{variant}"), "t").unwrap()).unwrap();
        hdmi_coordinator::dag::Dag::new(&p).unwrap();
        let task = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap();
        let horizon = |name: &str| task(name).spec["train"]["data"]["horizon"].clone();
        assert_eq!((horizon("train"), horizon("train-diffuser")), (json!(20), json!(128)));
        assert_eq!(
            (task("train-diffuser").kind.as_str(), &task("train-diffuser").deps[..]),
            ("train", &["dataset".to_owned()][..])
        );
        for (name, action) in [
            ("evaluate-diffuser-single-0", ActionRule::Track),
            ("evaluate-diffuser-inverse-single-0", ActionRule::InverseDynamics),
        ] {
            let t = task(name);
            assert_eq!(t.deps, ["train-diffuser"], "{name}");
            let spec: EvalSpec = serde_json::from_value(t.spec.clone()).unwrap();
            let PlannerSpec::Diffuser(d) = spec.planner else { panic!("{:?}", spec.planner) };
            // Diffuser's protocol unless told otherwise: plan once, DDPM over all K steps.
            assert_eq!((d.action, d.plan.replan_every), (action, 0), "{name}");
            assert_eq!(d.plan.sampler.method, hdmi_workers::diffusion::Method::Ddpm);
            assert!(spec.label.starts_with("Diffuser-style"), "{}", spec.label);
        }
        assert!(task("report").deps.iter().any(|d| d == "evaluate-diffuser-inverse-single-0"));
        // The short-horizon flat row keeps its own planner and model.
        assert_eq!(task("evaluate-flat-single-0").deps, ["train"]);
        // Errors name the diffuser's own sections.
        let e = err(&format!("{base}[diffuser.train]\nsteps = 0\n"));
        assert_eq!(e.field, "diffuser.train.steps", "{e}");
        let e = err(&format!("{base}[diffuser.run]\nout = \"x\"\n"));
        assert_eq!(e.field, "diffuser.run.out", "{e}");
        let cut = |goal: &str| {
            format!("{base}[diffuser.data.segmentation]\nkind = \"diffuser\"\ngoal = {goal}\n")
        };
        let e = err(&cut("[3.0, 1.0]"));
        assert_eq!(e.field, "diffuser.data.segmentation.goal", "{e}");
        let fixed = hdmi_sim::Maze::by_name("maze2d-umaze").unwrap().goal_xy();
        plan(&parse(&cut(&format!("[{:?}, {:?}]", fixed[0], fixed[1])), "t").unwrap()).unwrap();
        let e = err(&format!("{base}[evaluate.diffuser_planner]\nlookahead = 0.5\n"));
        assert_eq!(e.field, "evaluate.diffuser_planner.lookahead", "{e}");
        let no_diffuser = base.replace("[diffuser]\n[diffuser.data]\nhorizon = 128\n", "");
        let e = err(&format!("{no_diffuser}{variant}"));
        assert_eq!(e.field, "evaluate.variants.diffuser.inverse", "{e}");
    }
}
