//! The goal-conditioned distributional distance critic of the offline SoRB (paper §3.1, appendix
//! H.2.1, Table 7; reference/diffusion-models.md §8–9), learned from a dataset's transitions with
//! goal relabelling ([`goals`]), trained by the shared [`Trainer`](crate::train::Trainer):
//!
//! - continuous actions: [`d4pg`], a categorical critic over distances 1..N with C51's projection
//!   and a DDPG actor (actor lr 5e-5, critic lr 1e-4);
//! - discrete actions: [`iqn`], implicit quantiles (lr 3e-4).
//!
//! Both are ensembles of 3 (each member with its own target network) aggregated pessimistically:
//! a pair's distance is the largest of the members' (SoRB's `min` over Q). The target networks are
//! the trainer's EMA copy with decay 0.95 every update (Table 7's target update rate).
//!
//! Distances are in strides of `data.stride` env steps (see [`goals`]). Table 7's MaxDist = 5 and
//! SoRB's cap of 20 bins count SoRB's steps, each of which moves its point up to one unit; a Maze2D
//! step moves at most 0.05 units, so counting raw steps would link only states centimetres apart.
//! The Maze2D configs use a stride of 5 steps.

pub mod d4pg;
pub mod goals;
pub mod iqn;
pub mod nets;

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use crate::error::{Result, invalid};
use crate::normalizer::Normalizer;
use crate::optim::AdamConfig;
use crate::train::{LoopConfig, Loss, Place, RunConfig, TrainerConfig};
pub use goals::{GoalBatch, GoalSampling, GoalTransitions};
use nets::EnsembleMlp;

/// Which learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Continuous actions: distributional actor-critic.
    D4pg,
    /// Discrete actions: implicit quantile network.
    Iqn,
}

/// A critic training run (the first stage of `hdmi subgoals extract`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticConfig {
    /// Seed and device.
    #[serde(default)]
    pub run: RunConfig,
    /// The dataset and the goal relabelling.
    pub data: CriticDataConfig,
    /// The networks.
    #[serde(default)]
    pub critic: CriticModelConfig,
    /// The optimization loop.
    #[serde(default)]
    pub train: CriticLoopConfig,
}

/// Where transitions come from and how goals are relabelled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticDataConfig {
    /// Env steps per distance unit.
    #[serde(default = "default_stride")]
    pub stride: usize,
    /// Leading state values that make a goal (Maze2D: 2, the position).
    pub goal_dims: usize,
    /// Probability that a goal is a future state of the same episode (else a random state).
    #[serde(default = "default_future_goal_prob")]
    pub future_goal_prob: f64,
}

fn default_stride() -> usize {
    5
}

fn default_future_goal_prob() -> f64 {
    0.8
}

/// The networks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CriticModelConfig {
    /// `d4pg` (continuous actions) or `iqn` (discrete).
    pub algorithm: Algorithm,
    /// `paper` (3 hidden layers of 1024) or `laptop` (3 of 256).
    pub preset: String,
    /// Overrides the preset's hidden width.
    pub hidden: Option<i64>,
    /// Overrides the preset's number of hidden layers.
    pub layers: Option<usize>,
    /// Ensemble members (3).
    pub ensemble: i64,
    /// Distance cap N in strides: the number of bins (SoRB: 20).
    pub bins: i64,
    /// IQN: number of discrete actions.
    pub actions: Option<i64>,
    /// IQN: cosines in the τ embedding (64).
    pub cosines: i64,
    /// D4PG: weight of the actor's behaviour-cloning term (TD3+BC's regularizer; 0 is plain
    /// DDPG, whose actor, offline, exploits the critic's errors on actions the data never took).
    pub bc_weight: f64,
}

impl Default for CriticModelConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::D4pg,
            preset: "laptop".into(),
            hidden: None,
            layers: None,
            ensemble: 3,
            bins: 20,
            actions: None,
            cosines: 64,
            bc_weight: 2.5,
        }
    }
}

/// The optimization loop of the critic (Table 7's defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CriticLoopConfig {
    /// Updates.
    pub steps: u64,
    /// Transitions per update.
    pub batch_size: i64,
    /// The critic's learning rate (D4PG 1e-4; use 3e-4 for IQN).
    pub critic_lr: f64,
    /// The actor's learning rate (D4PG: 5e-5).
    pub actor_lr: f64,
    /// Target networks: t ← rate · t + (1 − rate) · live (0.95).
    pub target_update_rate: f64,
    /// Target networks are updated every this many updates.
    pub target_update_every: u64,
    /// Metrics go to `metrics.jsonl` every this many updates.
    pub log_every: u64,
    /// A checkpoint is written every this many updates (and at the end).
    pub checkpoint_every: u64,
}

impl Default for CriticLoopConfig {
    fn default() -> Self {
        Self {
            steps: 20_000,
            batch_size: 256,
            critic_lr: 1e-4,
            actor_lr: 5e-5,
            target_update_rate: 0.95,
            target_update_every: 1,
            log_every: 100,
            checkpoint_every: 5000,
        }
    }
}

impl TrainerConfig for CriticConfig {
    fn run(&self) -> &RunConfig {
        &self.run
    }

    fn train(&self) -> LoopConfig {
        let t = &self.train;
        LoopConfig {
            steps: t.steps,
            batch_size: t.batch_size,
            grad_accum: 1,
            adam: AdamConfig { lr: t.critic_lr, ..AdamConfig::default() },
            ema_decay: t.target_update_rate,
            ema_start: 0,
            ema_every: t.target_update_every,
            log_every: t.log_every,
            checkpoint_every: t.checkpoint_every,
        }
    }
}

impl CriticConfig {
    /// Parses a `hdmi critic train` config file into the config and its place; `origin` names
    /// the file in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<(Self, Place)> {
        let (cfg, place): (Self, Place) = Place::split_toml(text, origin)?;
        cfg.validate()?;
        Ok((cfg, place))
    }

    /// Checks every field; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        self.run.validate()?;
        let t = &self.train;
        if !(t.actor_lr > 0.0 && t.actor_lr.is_finite()) {
            return Err(invalid("train.actor_lr", "must be a positive learning rate"));
        }
        if !(0.0..1.0).contains(&t.target_update_rate) {
            return Err(invalid("train.target_update_rate", "must be in [0, 1)"));
        }
        if !(t.critic_lr > 0.0 && t.critic_lr.is_finite()) {
            return Err(invalid("train.critic_lr", "must be a positive learning rate"));
        }
        if t.target_update_every < 1 {
            return Err(invalid("train.target_update_every", "must be at least 1"));
        }
        self.train().validate()?;
        let d = &self.data;
        if d.stride < 1 {
            return Err(invalid("data.stride", "must be at least 1"));
        }
        if d.goal_dims < 1 {
            return Err(invalid("data.goal_dims", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&d.future_goal_prob) {
            return Err(invalid("data.future_goal_prob", "must be in [0, 1]"));
        }
        let c = &self.critic;
        if !["paper", "laptop"].contains(&c.preset.as_str()) {
            return Err(invalid("critic.preset", format!("`{}` is not paper or laptop", c.preset)));
        }
        for (field, v) in [
            ("critic.hidden", c.hidden.unwrap_or(1)),
            ("critic.ensemble", c.ensemble),
            ("critic.cosines", c.cosines),
        ] {
            if v < 1 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if c.layers == Some(0) {
            return Err(invalid("critic.layers", "must be at least 1"));
        }
        if c.bins < 2 {
            return Err(invalid("critic.bins", "must be at least 2"));
        }
        match (c.algorithm, c.actions) {
            (Algorithm::Iqn, None) => {
                return Err(invalid("critic.actions", "IQN needs the number of discrete actions"));
            }
            (Algorithm::Iqn, Some(n)) if n < 2 => {
                return Err(invalid("critic.actions", "must be at least 2"));
            }
            (Algorithm::D4pg, Some(_)) => {
                return Err(invalid("critic.actions", "is for IQN (discrete actions) only"));
            }
            _ => {}
        }
        Ok(())
    }

    /// Hidden width and layers, from the preset and overrides.
    pub fn hidden_layers(&self) -> (i64, usize) {
        let c = &self.critic;
        let width = if c.preset == "paper" { 1024 } else { 256 };
        (c.hidden.unwrap_or(width), c.layers.unwrap_or(3))
    }
}

/// What a critic checkpoint records about its networks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticMeta {
    /// The learner.
    pub algorithm: Algorithm,
    /// State size S.
    pub state_dim: i64,
    /// Goal size G.
    pub goal_dims: i64,
    /// Action size (D4PG) or number of actions (IQN).
    pub actions: i64,
    /// Hidden width.
    pub hidden: i64,
    /// Hidden layers.
    pub layers: usize,
    /// Members.
    pub ensemble: i64,
    /// Distance cap N (strides).
    pub bins: i64,
    /// IQN cosines.
    pub cosines: i64,
    /// Env steps per stride.
    pub stride: usize,
    /// State normalizer (goals use its leading values).
    pub state_normalizer: Normalizer,
    /// Action normalizer.
    pub action_normalizer: Normalizer,
}

/// The networks of either learner.
#[derive(Debug)]
pub enum CriticNets {
    /// Continuous actions.
    D4pg(d4pg::D4pgNets),
    /// Discrete actions.
    Iqn(iqn::IqnNets),
}

impl CriticNets {
    /// Each member's distance (E, B), in strides, from normalized states to normalized goals.
    pub fn member_distances(&self, states: &Tensor, goals: &Tensor) -> Tensor {
        match self {
            Self::D4pg(n) => n.distances(states, goals),
            Self::Iqn(n) => n.distances(states, goals),
        }
    }
}

/// The critic's training: a config and its transitions.
pub struct Critic {
    cfg: CriticConfig,
    data: GoalTransitions,
}

impl Critic {
    /// Validates `cfg` for training on `data`.
    pub fn new(cfg: CriticConfig, data: GoalTransitions) -> Result<Self> {
        cfg.validate()?;
        Ok(Self { cfg, data })
    }
}

impl crate::train::Learner for Critic {
    type Nets = CriticNets;
    type Meta = CriticMeta;
    type Config = CriticConfig;
    const KIND: &'static str = "critic";

    fn config(&self) -> &CriticConfig {
        &self.cfg
    }

    fn meta(&self) -> CriticMeta {
        let (hidden, layers) = self.cfg.hidden_layers();
        let c = &self.cfg.critic;
        CriticMeta {
            algorithm: c.algorithm,
            state_dim: self.data.state_dim() as i64,
            goal_dims: self.cfg.data.goal_dims as i64,
            actions: c.actions.unwrap_or(self.data.action_dim() as i64),
            hidden,
            layers,
            ensemble: c.ensemble,
            bins: c.bins,
            cosines: c.cosines,
            stride: self.cfg.data.stride,
            state_normalizer: self.data.state_normalizer.clone(),
            action_normalizer: self.data.action_normalizer.clone(),
        }
    }

    fn dataset_sha256(&self) -> &str {
        &self.data.sha256
    }

    fn build(m: &CriticMeta, vs: &nn::VarStore) -> Result<CriticNets> {
        let root = vs.root();
        let (sg, h) = (m.state_dim + m.goal_dims, m.hidden);
        let mlp = |name: &str, members: i64, input: i64, hidden: usize, out: i64, last| {
            let mut sizes = vec![input];
            sizes.extend(std::iter::repeat_n(h, hidden));
            sizes.push(out);
            EnsembleMlp::new(&(&root / name), members, &sizes, last)
        };
        Ok(match m.algorithm {
            Algorithm::D4pg => CriticNets::D4pg(d4pg::D4pgNets {
                actor: mlp("actor", 1, sg, m.layers, m.actions, Some(0.003)),
                critic: mlp("critic", m.ensemble, sg + m.actions, m.layers, m.bins, Some(0.003)),
            }),
            Algorithm::Iqn => CriticNets::Iqn(iqn::IqnNets {
                torso: mlp("torso", m.ensemble, sg, m.layers.saturating_sub(1), h, None),
                tau_embed: EnsembleMlp::new(
                    &(&root / "tau_embed"),
                    m.ensemble,
                    &[m.cosines, h],
                    None,
                ),
                head: mlp("head", m.ensemble, h, 1, m.actions, None),
                cosines: m.cosines,
                bins: m.bins,
            }),
        })
    }

    fn learning_rate(&self, name: &str) -> f64 {
        if name.starts_with("actor.") { self.cfg.train.actor_lr } else { self.cfg.train.critic_lr }
    }

    fn loss(
        &self,
        live: &CriticNets,
        ema: &CriticNets,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Loss {
        let batch = self.data.sample(self.cfg.train.batch_size as usize, rng, device);
        match (live, ema) {
            (CriticNets::D4pg(l), CriticNets::D4pg(t)) => {
                d4pg::loss(l, t, &batch, self.cfg.critic.bc_weight)
            }
            (CriticNets::Iqn(l), CriticNets::Iqn(t)) => iqn::loss(l, t, &batch),
            _ => unreachable!("live and target networks are built from one meta"),
        }
    }
}

/// A trained critic for inference: pessimistic (max over members) distances in strides between
/// states and goals given in dataset units.
pub struct DistanceCritic {
    nets: CriticNets,
    meta: CriticMeta,
    device: Device,
    _vs: nn::VarStore,
}

/// Pairs evaluated per forward pass.
const PAIRS_PER_PASS: usize = 16_384;

impl DistanceCritic {
    /// The EMA networks of the checkpoint in `dir`.
    pub fn load(dir: &std::path::Path, device: Option<Device>) -> Result<Self> {
        let loaded = crate::train::load_ema::<Critic>(dir, device)?;
        let device = loaded.model.vs.device();
        Ok(Self { nets: loaded.model.nets, meta: loaded.meta, device, _vs: loaded.model.vs })
    }

    /// The networks' record.
    pub fn meta(&self) -> &CriticMeta {
        &self.meta
    }

    /// Distances d(from_i, to_j) for every pair: `from` holds n states, `to` m states (rows of
    /// `state_dim` values; goals are their leading values). Returns n × m values, row-major.
    pub fn pairwise(&self, from: &[f32], to: &[f32]) -> Vec<f32> {
        let s = self.meta.state_dim as usize;
        let g = self.meta.goal_dims as usize;
        let (n, m) = (from.len() / s, to.len() / s);
        let mut from_n = from.to_vec();
        self.meta.state_normalizer.normalize(&mut from_n);
        let mut to_n = to.to_vec();
        self.meta.state_normalizer.normalize(&mut to_n);
        let goals: Vec<f32> = to_n.chunks(s).flat_map(|r| r[..g].to_vec()).collect();
        let mut out = Vec::with_capacity(n * m);
        let rows_per_pass = (PAIRS_PER_PASS / m.max(1)).max(1);
        tch::no_grad(|| {
            let goals =
                Tensor::from_slice(&goals).view([m as i64, g as i64]).to_device(self.device);
            for chunk in from_n.chunks(rows_per_pass * s) {
                let r = (chunk.len() / s) as i64;
                let states =
                    Tensor::from_slice(chunk).view([r, 1, s as i64]).to_device(self.device);
                let states = states.expand([r, m as i64, s as i64], false).reshape([-1, s as i64]);
                let goals = goals
                    .unsqueeze(0)
                    .expand([r, m as i64, g as i64], false)
                    .reshape([-1, g as i64]);
                let d = self.nets.member_distances(&states, &goals).amax([0].as_slice(), false);
                out.extend(crate::train::flat::to_vec(&d.to_kind(Kind::Float)));
            }
        });
        out
    }
}
