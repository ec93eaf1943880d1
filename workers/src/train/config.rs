//! Training configs: the `[run]` and `[train]` sections every learner shares ([`RunConfig`],
//! [`LoopConfig`], behind [`TrainerConfig`]), the flat model's whole config
//! (`hdmi train --config FILE.toml`), and where a run lives ([`Place`]). Configs are parsed
//! strictly (unknown fields are errors that name them), then validated field by field.
//!
//! A config says what a run computes; its [`Place`] (output folder, input, threads) says where,
//! and is never part of the config. So a task's spec, which carries its config, has a content
//! address that does not depend on the folder it runs in. A command's config file still names
//! its place (`run.out`, `run.threads`, `data.path`); [`Place::split_toml`] takes it out.

use hdmi_shared::serde_defaults::{half, is_one, one};
use std::path::PathBuf;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, invalid};
use crate::normalizer::NormalizerKind;
use crate::optim::AdamConfig;

/// A whole training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// How the run is seeded and where it computes.
    #[serde(default)]
    pub run: RunConfig,
    /// How the dataset is cut into training windows.
    #[serde(default)]
    pub data: DataConfig,
    /// The noise model.
    #[serde(default)]
    pub model: ModelConfig,
    /// The diffusion process.
    #[serde(default)]
    pub diffusion: DiffusionConfig,
    /// The optimization loop.
    #[serde(default)]
    pub train: LoopConfig,
    /// Condition the diffuser on each window's return, dropped for classifier-free guidance
    /// (Decision Diffuser's reward maximizing); unset, the model is unconditional.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<ReturnCondition>,
}

/// A flat model's return condition: each window's label is its discounted return-to-go,
/// min-max normalized into [0, 1] ([`super::data::WindowDataset::label_returns`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReturnCondition {
    /// γ of the return-to-go (Decision Diffuser: 0.99).
    pub discount: f64,
    /// p_u: the probability of dropping the label in training (0.25, as HDMI's goal level).
    pub drop_prob: f64,
}

impl Default for ReturnCondition {
    fn default() -> Self {
        Self { discount: 0.99, drop_prob: 0.25 }
    }
}

/// Seed and device.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Seed of every random draw of the run.
    #[serde(default)]
    pub seed: u64,
    /// `cpu`, `cuda` or `cuda:N`.
    #[serde(default = "default_device")]
    pub device: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { seed: 0, device: default_device() }
    }
}

fn default_device() -> String {
    "cpu".into()
}

/// Where a run lives and what it reads: given by whoever runs it (a command, from its config
/// file's `run.out`, `run.threads` and `data.path`; a worker, from its assignment), never part
/// of the run's config.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Place {
    /// The run folder (resolved config, metrics, checkpoints, outputs).
    pub out: PathBuf,
    /// The input: a D4RL-layout HDF5 file, or a hierarchical dataset's folder.
    pub data: PathBuf,
    /// libtorch intra-op threads.
    pub threads: i32,
}

/// The threads of a place whose file does not name them (the laptop has 2 cores).
pub const DEFAULT_THREADS: i32 = 2;

/// The fields of a command's config file that make its [`Place`], as (section, key).
pub const PLACE_FIELDS: [(&str, &str); 3] = [("run", "out"), ("run", "threads"), ("data", "path")];

impl Place {
    /// Checks the threads; errors name the file's field.
    pub fn validate(&self) -> Result<()> {
        if self.threads < 1 {
            return Err(invalid("run.threads", "must be at least 1"));
        }
        Ok(())
    }

    /// `config` as a run writes it into its folder before it starts: the config with this place
    /// in its fields of a command's file (`run.out`, `run.threads`, `data.path`), so that the
    /// file names everything the run read.
    pub fn resolved<C: Serialize>(&self, config: &C) -> Result<serde_json::Value> {
        let mut json = serde_json::to_value(config)
            .map_err(|e| invalid("config", format!("cannot be written as JSON: {e}")))?;
        let values = [
            serde_json::json!(self.out),
            serde_json::json!(self.threads),
            serde_json::json!(self.data),
        ];
        for ((section, key), value) in PLACE_FIELDS.into_iter().zip(values) {
            if let Some(serde_json::Value::Object(t)) = json.get_mut(section) {
                t.insert(key.to_owned(), value);
            }
        }
        Ok(json)
    }

    /// The same place with its output in `out`.
    pub fn with_out(&self, out: PathBuf) -> Self {
        Self { out, ..self.clone() }
    }

    /// Parses a command's config file: its `run.out` and `data.path` (both required) and
    /// `run.threads` (default [`DEFAULT_THREADS`]) make the place, the rest is parsed strictly
    /// as `T`. `origin` names the file in errors.
    pub fn split_toml<T: DeserializeOwned>(text: &str, origin: &str) -> Result<(T, Self)> {
        let mut table: toml::Table = parse_toml(text, origin)?;
        let mut take = |section: &str, key: &str| -> Result<Option<toml::Value>> {
            match table.get_mut(section) {
                None => Ok(None),
                Some(toml::Value::Table(t)) => Ok(t.remove(key)),
                Some(_) => Err(invalid(section, "must be a table")),
            }
        };
        let path = |field: &str, v: Option<toml::Value>| match v {
            Some(toml::Value::String(s)) if !s.is_empty() => Ok(PathBuf::from(s)),
            Some(_) => Err(invalid(field, "must be a path")),
            None => Err(invalid(field, "is missing")),
        };
        let out = path("run.out", take("run", "out")?)?;
        let data = path("data.path", take("data", "path")?)?;
        let threads = match take("run", "threads")? {
            None => DEFAULT_THREADS,
            Some(toml::Value::Integer(n)) => {
                i32::try_from(n).map_err(|_| invalid("run.threads", "is too large"))?
            }
            Some(_) => return Err(invalid("run.threads", "must be an integer")),
        };
        let place = Self { out, data, threads };
        place.validate()?;
        let config =
            T::deserialize(toml::Value::Table(table)).map_err(|e| Error::InvalidConfig {
                field: origin.to_owned(),
                problem: e.to_string().trim_end().replace('\n', " "),
            })?;
        Ok((config, place))
    }
}

/// The windows drawn from a D4RL-layout dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// States per training window (the planning horizon H; paper: 20 on Maze2D).
    #[serde(default = "default_horizon")]
    pub horizon: i64,
    /// How states and actions are normalized.
    #[serde(default)]
    pub normalizer: NormalizerKind,
    /// Inpaint (and exclude from the loss) each window's first state.
    #[serde(default = "yes")]
    pub inpaint_first: bool,
    /// Inpaint (and exclude from the loss) each window's last state (the goal, in goal reaching).
    #[serde(default = "yes")]
    pub inpaint_last: bool,
    /// How the rows are cut into the episodes that windows lie inside.
    #[serde(default, skip_serializing_if = "SegmentationConfig::is_flags")]
    pub segmentation: SegmentationConfig,
    /// The inverse dynamics' reach: F(s_t, s_{t+gap}) → a_t over each window's states (1: the
    /// next env step, as Decision Diffuser writes it); the planner then aims `gap` states along
    /// its plan, as HDMI's does with its own inverse dynamics' gap.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub inverse_gap: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            horizon: default_horizon(),
            normalizer: NormalizerKind::default(),
            inpaint_first: true,
            inpaint_last: true,
            segmentation: SegmentationConfig::default(),
            inverse_gap: 1,
        }
    }
}

/// How a dataset's rows are cut into episodes, for training windows (`data.segmentation`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SegmentationConfig {
    /// The stored `terminals` and `timeouts` flags. In Maze2D data a timeout marks every target
    /// the controller reached, so episodes are single goal-to-goal runs (median 76 rows on umaze).
    #[default]
    Flags,
    /// Diffuser's `maze2d_set_terminals` (reference/maze2d.md §6.1): an episode ends where the
    /// agent leaves the disc of radius `threshold` around the map's fixed `goal`, each episode
    /// dropping its last row. Its episodes are long (91 to 3,523 rows on our umaze data), which
    /// windows as long as Diffuser's (H = 128 to 384) need.
    Diffuser {
        /// The map's fixed goal (x, y) (a job checks it against its map).
        goal: [f32; 2],
        /// Disc radius (Diffuser: 0.5).
        #[serde(default = "half")]
        threshold: f32,
    },
}

impl SegmentationConfig {
    fn is_flags(&self) -> bool {
        *self == Self::Flags
    }

    /// The dataset's own cut.
    pub fn to_shared(self) -> hdmi_shared::Segmentation {
        match self {
            Self::Flags => hdmi_shared::Segmentation::Flags,
            Self::Diffuser { goal, threshold } => {
                hdmi_shared::Segmentation::Diffuser { goal, threshold }
            }
        }
    }
}

fn default_horizon() -> i64 {
    20
}

fn yes() -> bool {
    true
}

/// Which DiT, by preset with optional overrides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// `paper` (width 128, 3 blocks, 1 head, MLP 512) or `laptop` (64, 2, 1, 256).
    #[serde(default = "default_preset")]
    pub preset: String,
    /// Overrides the preset's width.
    pub width: Option<i64>,
    /// Overrides the preset's depth.
    pub depth: Option<i64>,
    /// Overrides the preset's heads.
    pub heads: Option<i64>,
    /// Overrides the preset's MLP size.
    pub mlp_dim: Option<i64>,
    /// Overrides the preset's dropout.
    pub dropout: Option<f64>,
    /// Hidden width of the inverse-dynamics MLP (paper: 512).
    #[serde(default = "default_inv_hidden")]
    pub inverse_dynamics_hidden: i64,
}

fn default_preset() -> String {
    "laptop".into()
}

fn default_inv_hidden() -> i64 {
    512
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: default_preset(),
            width: None,
            depth: None,
            heads: None,
            mlp_dim: None,
            dropout: None,
            inverse_dynamics_hidden: default_inv_hidden(),
        }
    }
}

impl ModelConfig {
    /// Checks the preset's name.
    pub fn validate(&self) -> Result<()> {
        if !["paper", "laptop"].contains(&self.preset.as_str()) {
            let why = format!("`{}` is not paper or laptop", self.preset);
            return Err(invalid("model.preset", why));
        }
        Ok(())
    }
}

/// The diffusion process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiffusionConfig {
    /// Diffusion steps K (paper: 100).
    pub steps: usize,
    /// Learn the variance (hybrid loss).
    pub learn_sigma: bool,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        Self { steps: 100, learn_sigma: false }
    }
}

impl DiffusionConfig {
    /// Checks the number of steps.
    pub fn validate(&self) -> Result<()> {
        if self.steps < 2 {
            return Err(invalid("diffusion.steps", "must be at least 2"));
        }
        Ok(())
    }
}

/// The optimization loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Optimizer updates (paper: 2e6).
    pub steps: u64,
    /// Windows per micro-batch (paper: 32).
    pub batch_size: i64,
    /// Micro-batches accumulated per update.
    pub grad_accum: u32,
    /// Adam.
    pub adam: AdamConfig,
    /// EMA decay (0.995).
    pub ema_decay: f64,
    /// Before this update the EMA is a copy of the model (2000).
    pub ema_start: u64,
    /// The EMA is updated every this many updates (10).
    pub ema_every: u64,
    /// Metrics go to `metrics.jsonl` every this many updates.
    pub log_every: u64,
    /// A checkpoint is written every this many updates (and at the end).
    pub checkpoint_every: u64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch_size: 32,
            grad_accum: 1,
            adam: AdamConfig::default(),
            ema_decay: 0.995,
            ema_start: 2000,
            ema_every: 10,
            log_every: 100,
            checkpoint_every: 1000,
        }
    }
}

/// The sections the [`Trainer`](super::Trainer) reads from any learner's config.
pub trait TrainerConfig {
    /// Seed and device.
    fn run(&self) -> &RunConfig;
    /// The optimization loop.
    fn train(&self) -> LoopConfig;
}

impl TrainerConfig for TrainConfig {
    fn run(&self) -> &RunConfig {
        &self.run
    }

    fn train(&self) -> LoopConfig {
        self.train.clone()
    }
}

/// Parses a config from TOML text, strictly; `origin` names the file in errors.
pub fn parse_toml<T: DeserializeOwned>(text: &str, origin: &str) -> Result<T> {
    toml::from_str(text).map_err(|e| Error::InvalidConfig {
        field: origin.to_owned(),
        problem: e.to_string().trim_end().replace('\n', " "),
    })
}

impl RunConfig {
    /// Checks the section; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        crate::parse_device(&self.device).map_err(|_| {
            invalid("run.device", format!("`{}` is not cpu, cuda or cuda:N", self.device))
        })?;
        Ok(())
    }
}

impl LoopConfig {
    /// Checks the section; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        for (field, v) in [
            ("train.steps", self.steps),
            ("train.ema_every", self.ema_every),
            ("train.log_every", self.log_every),
            ("train.checkpoint_every", self.checkpoint_every),
        ] {
            if v < 1 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if self.batch_size < 1 {
            return Err(invalid("train.batch_size", "must be at least 1"));
        }
        if self.grad_accum < 1 {
            return Err(invalid("train.grad_accum", "must be at least 1"));
        }
        if !(self.adam.lr > 0.0 && self.adam.lr.is_finite()) {
            return Err(invalid(
                "train.adam.lr",
                format!("{} is not a positive learning rate", self.adam.lr),
            ));
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return Err(invalid("train.ema_decay", format!("{} is not in [0, 1)", self.ema_decay)));
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Parses a `hdmi train` config file into the config and its place; `origin` names the file
    /// in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<(Self, Place)> {
        let (cfg, place): (Self, Place) = Place::split_toml(text, origin)?;
        cfg.validate()?;
        Ok((cfg, place))
    }

    /// Checks every field's range; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        self.run.validate()?;
        if self.data.horizon < 2 {
            return Err(invalid("data.horizon", "must be at least 2"));
        }
        if self.data.inverse_gap == 0 || self.data.inverse_gap as i64 >= self.data.horizon {
            let why = format!(
                "{} is not between 1 env step and the horizon's {} states less one",
                self.data.inverse_gap, self.data.horizon
            );
            return Err(invalid("data.inverse_gap", why));
        }
        if let SegmentationConfig::Diffuser { goal, threshold } = self.data.segmentation {
            if !(threshold > 0.0 && threshold.is_finite()) {
                return Err(invalid(
                    "data.segmentation.threshold",
                    format!("{threshold} is not a positive distance"),
                ));
            }
            if !goal.iter().all(|g| g.is_finite()) {
                return Err(invalid("data.segmentation.goal", "must be finite"));
            }
        }
        self.model.validate()?;
        self.diffusion.validate()?;
        if let Some(c) = &self.condition {
            if !(0.0..=1.0).contains(&c.discount) {
                return Err(invalid("condition.discount", "must be in [0, 1]"));
            }
            if !(0.0..=1.0).contains(&c.drop_prob) {
                return Err(invalid("condition.drop_prob", "must be in [0, 1]"));
            }
        }
        self.train.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_file_is_split_into_its_config_and_its_place() {
        let text = "[run]\nout = \"runs/a\"\nseed = 4\nthreads = 3\n[data]\npath = \"d.hdf5\"\n";
        let (cfg, place) = TrainConfig::from_toml(text, "t.toml").unwrap();
        assert_eq!(place, Place { out: "runs/a".into(), data: "d.hdf5".into(), threads: 3 });
        assert_eq!(cfg.run.seed, 4);
        let json = serde_json::to_value(&cfg).unwrap();
        assert_eq!(json["run"], serde_json::json!({ "seed": 4, "device": "cpu" }));
        assert!(json["data"].get("path").is_none());
        // What the run writes into its folder names its place again.
        let resolved = place.resolved(&cfg).unwrap();
        assert_eq!(resolved["run"]["out"], "runs/a");
        assert_eq!(resolved["run"]["threads"], 3);
        assert_eq!(resolved["data"]["path"], "d.hdf5");
        assert_eq!(resolved["data"]["horizon"], json["data"]["horizon"]);

        let text = "[run]\nout = \"a\"\n[data]\npath = \"d\"\n";
        let threads = Place::split_toml::<TrainConfig>(text, "t.toml");
        assert_eq!(threads.unwrap().1.threads, DEFAULT_THREADS);
        let err = |text: &str| TrainConfig::from_toml(text, "t.toml").unwrap_err().to_string();
        assert!(err("[data]\npath = \"d\"\n").contains("run.out"));
        assert!(err("[run]\nout = \"a\"\n").contains("data.path"));
        assert!(
            err("[run]\nout = \"a\"\nthreads = 0\n[data]\npath = \"d\"\n").contains("run.threads")
        );
        assert!(err("[run]\nout = 3\n[data]\npath = \"d\"\n").contains("run.out"));
        assert!(err("run = 1\n[data]\npath = \"d\"\n").contains("run"));
    }
}
