//! The job config's TOML schema, as written: sections that `hdmi-workers` types (`[subgoals]`,
//! `[train]`, `[diffuser]`, `[hdmi.*]`) are kept as tables here and typed by [`super::validate`].

use hdmi_shared::serde_defaults::{half, is_one, is_zero, one, ten};
use std::collections::BTreeMap;
use std::path::PathBuf;

use hdmi_workers::evaluate::{PlannerSpec, Protocol};
use hdmi_workers::planner::{FlatPlannerConfig, HdmiPlannerConfig};
use serde::{Deserialize, Serialize};

/// A job config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobConfig {
    /// Job name: letters, digits, `-`, `_`.
    pub name: String,
    /// Scheduling priority (default 0): while a job of higher priority has ready tasks, they
    /// start before any of a lower one's; equal priorities share the slots (see the scheduler).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub priority: i32,
    /// Local runtime sizing.
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// The offline dataset.
    #[serde(default)]
    pub dataset: Option<DatasetConfig>,
    /// Subgoal extraction (a `hdmi subgoals extract` config without its place: `run.out`,
    /// `run.threads`, `data.path`).
    #[serde(default)]
    pub subgoals: Option<toml::Table>,
    /// The flat model (a `hdmi train` config without its place).
    #[serde(default)]
    pub train: Option<toml::Table>,
    /// The Diffuser-style baseline's model: a `hdmi train` config as `train`, usually with a
    /// horizon as long as the task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diffuser: Option<toml::Table>,
    /// Behaviour cloning, the reference policy of the locomotion table (a `hdmi_workers::train::bc`
    /// config without its place): task `train-bc`, row `BC`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bc: Option<toml::Table>,
    /// HDMI's three training shards (`[hdmi.goal]`, `[hdmi.trajectory]`, `[hdmi.inverse_dynamics]`:
    /// `hdmi-workers` level configs without their place and `level`).
    #[serde(default)]
    pub hdmi: Option<HdmiSection>,
    /// Evaluation and the report.
    #[serde(default)]
    pub evaluate: Option<EvaluateConfig>,
    /// Online SAC on a locomotion body (the `sac` task: D4RL's data-collection policy).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sac: Option<hdmi_workers::sac::task::SacSpec>,
    /// D4RL's locomotion datasets by its recipe from the `[sac]` run (the `d4rl-*` tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d4rl: Option<D4rlConfig>,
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

/// How the trained policies are evaluated. `[evaluate]`'s own episodes are the **test** split,
/// the scores a report leads with (tasks `evaluate-*`); `[evaluate.validation]` adds the same rows
/// on **validation** episodes (tasks `validate-*`), which progress evaluations and sweep
/// objectives read. The two never share an episode seed (`hdmi_workers::evaluate::Split`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateConfig {
    /// Test episodes per row, protocol and planning seed.
    pub episodes: usize,
    /// Evaluation tasks per row, protocol and planning seed (the episodes split across them and
    /// the sim actors).
    #[serde(default = "one")]
    pub shards: usize,
    /// Seed of the evaluation envs and planners.
    #[serde(default)]
    pub seed: u64,
    /// Planning seeds (the paper's tables: mean and standard error over 5): each row and protocol
    /// runs `episodes` episodes per planning seed, every one with its own env and planner noise
    /// (seed j's are the evaluation's episodes j·`episodes` to (j + 1)·`episodes` − 1). The
    /// report gives the mean ± standard error over all of them and, beside it, over the seeds'
    /// means.
    #[serde(default = "one", skip_serializing_if = "is_one")]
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
    /// The rows again on validation episodes (`[evaluate.validation]`), for tuning and sweeps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<ValidationConfig>,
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
    pub(super) fn is_empty(&self) -> bool {
        self.hdmi.is_empty() && self.flat.is_empty() && self.diffuser.is_empty()
    }

    /// Every variant as (its config section, its name, its planner).
    pub(super) fn all(&self) -> impl Iterator<Item = (String, &str, PlannerSpec)> {
        let hdmi = self.hdmi.iter().map(|(n, p)| ("hdmi", n, PlannerSpec::Hdmi(p.clone())));
        let flat = self.flat.iter().map(|(n, p)| ("flat", n, PlannerSpec::Flat(p.clone())));
        let diffuser =
            self.diffuser.iter().map(|(n, p)| ("diffuser", n, PlannerSpec::Diffuser(p.clone())));
        hdmi.chain(flat)
            .chain(diffuser)
            .map(|(kind, name, p)| (format!("evaluate.variants.{kind}.{name}"), name.as_str(), p))
    }
}

/// `[evaluate.validation]`: every row on validation episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationConfig {
    /// Validation episodes per row, protocol and planning seed.
    pub episodes: usize,
    /// Planning seeds.
    #[serde(default = "one")]
    pub planning_seeds: usize,
    /// Evaluation tasks per row, protocol and planning seed (default: `[evaluate]`'s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shards: Option<usize>,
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

fn single() -> Protocol {
    Protocol::SingleTask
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

/// What `hdmi run` starts on this machine (a field left out keeps its [`Default`] value).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Worker processes.
    pub workers: u32,
    /// Sim-actor processes.
    pub sim_actors: u32,
    /// Threads per agent.
    pub threads: u32,
    /// Tasks per worker at once.
    pub worker_slots: u32,
    /// Subgoal tasks (each plans clusters `c` with `c % n == i`).
    pub subgoal_shards: u32,
    /// Attempts per task before the job fails.
    pub max_attempts: u32,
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
    /// Or one of the D4RL locomotion datasets this job makes from its SAC run (`[d4rl]`):
    /// `"medium"`, `"medium-replay"`, `"medium-expert"`, … (a job that repeats the `[sac]` and
    /// `[d4rl]` sections of an earlier one gets them from the cache).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d4rl: Option<hdmi_shared::body::Recipe>,
}

/// D4RL's datasets from the job's SAC run: one `d4rl-RECIPE` task each (reference/locomotion.md §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct D4rlConfig {
    /// Which datasets (default: all five; medium-expert needs medium and expert listed).
    #[serde(default = "all_recipes")]
    pub recipes: Vec<hdmi_shared::body::Recipe>,
    /// Rows each of random, medium and expert collects (D4RL: 1M).
    #[serde(default = "million")]
    pub transitions: u64,
    /// Envs collecting at once on a sim actor.
    #[serde(default = "ten")]
    pub envs: usize,
    /// Seed of the collecting envs and the policies' action noise.
    #[serde(default)]
    pub seed: u64,
    /// The medium policy: the first evaluated whose normalized return reaches this fraction of
    /// the final policy's (D4RL: about a third).
    #[serde(default = "third")]
    pub medium_fraction: f64,
}

fn all_recipes() -> Vec<hdmi_shared::body::Recipe> {
    hdmi_shared::body::Recipe::ALL.to_vec()
}
fn million() -> u64 {
    1_000_000
}
fn third() -> f64 {
    1.0 / 3.0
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
    #[serde(default = "one")]
    pub steps: u64,
    /// Each writes and announces a checkpoint of one file this large, MiB (0: none): what the
    /// checkpoint-exchange benchmarks fetch.
    #[serde(default)]
    pub checkpoint_mib: u32,
}
