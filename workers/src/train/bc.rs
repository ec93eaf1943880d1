//! Behaviour cloning, the reference row of the locomotion table (the paper's Table 3 quotes BC
//! beside its methods): an MLP policy a = π(s), two hidden ReLU layers and a tanh output, fitted
//! to the dataset's transitions by mean squared error on actions normalized into [−1, 1].

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::config::{LoopConfig, RunConfig, TrainerConfig};
use super::data::{Dataset, WindowDataset};
use super::learner::{Learner, Loss};
use crate::error::{Result, invalid};
use crate::normalizer::{Normalizer, NormalizerKind};

/// A behaviour-cloning run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcConfig {
    /// Seed and device.
    #[serde(default)]
    pub run: RunConfig,
    /// How the dataset is read.
    #[serde(default)]
    pub data: BcDataConfig,
    /// Width of the policy's two hidden layers.
    #[serde(default = "default_hidden")]
    pub hidden: i64,
    /// The optimization loop.
    #[serde(default)]
    pub train: LoopConfig,
}

/// How the dataset a policy is cloned from is read.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcDataConfig {
    /// How states and actions are normalized.
    #[serde(default)]
    pub normalizer: NormalizerKind,
}

fn default_hidden() -> i64 {
    256
}

impl TrainerConfig for BcConfig {
    fn run(&self) -> &RunConfig {
        &self.run
    }

    fn train(&self) -> LoopConfig {
        self.train.clone()
    }
}

impl BcConfig {
    /// Checks every field; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        self.run.validate()?;
        if self.hidden < 1 {
            return Err(invalid("hidden", "must be at least 1"));
        }
        self.train.validate()
    }
}

/// What a BC checkpoint records about its policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcMeta {
    /// State size S.
    pub state_dim: i64,
    /// Action size A.
    pub action_dim: i64,
    /// Hidden width.
    pub hidden: i64,
    /// State normalizer fitted on the dataset.
    pub state_normalizer: Normalizer,
    /// Action normalizer fitted on the dataset.
    pub action_normalizer: Normalizer,
}

/// The policy network.
#[derive(Debug)]
pub struct BcNets {
    fc1: nn::Linear,
    fc2: nn::Linear,
    out: nn::Linear,
}

impl BcNets {
    /// Normalized actions (N, A) for normalized states (N, S).
    pub fn forward(&self, s: &Tensor) -> Tensor {
        self.out.forward(&self.fc2.forward(&self.fc1.forward(s).relu()).relu()).tanh()
    }
}

/// Behaviour cloning's training: a config and the dataset's transitions (windows of one row).
pub struct Bc {
    cfg: BcConfig,
    data: WindowDataset,
}

impl Bc {
    /// Validates `cfg` for training on `data`, whose windows must be single rows.
    pub fn new(cfg: BcConfig, data: WindowDataset) -> Result<Self> {
        cfg.validate()?;
        Ok(Self { cfg, data })
    }
}

impl Learner for Bc {
    type Nets = BcNets;
    type Meta = BcMeta;
    type Config = BcConfig;
    const KIND: &'static str = "bc";

    fn config(&self) -> &BcConfig {
        &self.cfg
    }

    fn meta(&self) -> BcMeta {
        BcMeta {
            state_dim: self.data.state_dim(),
            action_dim: self.data.action_dim(),
            hidden: self.cfg.hidden,
            state_normalizer: self.data.state_normalizer.clone(),
            action_normalizer: self.data.action_normalizer.clone(),
        }
    }

    fn dataset_sha256(&self) -> &str {
        &self.data.sha256
    }

    fn build(meta: &BcMeta, vs: &nn::VarStore) -> Result<BcNets> {
        let p = vs.root() / "policy";
        let lin = |name: &str, i, o| nn::linear(&p / name, i, o, Default::default());
        Ok(BcNets {
            fc1: lin("fc1", meta.state_dim, meta.hidden),
            fc2: lin("fc2", meta.hidden, meta.hidden),
            out: lin("out", meta.hidden, meta.action_dim),
        })
    }

    fn loss(&self, live: &BcNets, _ema: &BcNets, rng: &mut ChaCha8Rng, device: Device) -> Loss {
        let batch = self.data.sample(self.cfg.train.batch_size, rng, device);
        let (s, a) = (batch.states.select(1, 0), batch.actions.select(1, 0));
        let mse = live.forward(&s).mse_loss(&a, tch::Reduction::Mean);
        Loss { total: mse.shallow_clone(), parts: vec![("action_mse", mse)] }
    }
}

/// The cloned policy's actions (B, A) in the dataset's units for observations (B, S).
pub fn act(nets: &BcNets, meta: &BcMeta, observations: &[f32], device: Device) -> Vec<f32> {
    let mut s = observations.to_vec();
    meta.state_normalizer.normalize(&mut s);
    let x = Tensor::from_slice(&s).view([-1, meta.state_dim]).to_device(device);
    let a = tch::no_grad(|| nets.forward(&x)).to_kind(Kind::Float).to_device(Device::Cpu);
    let mut a = Vec::<f32>::try_from(a.contiguous().view([-1])).unwrap_or_default();
    meta.action_normalizer.unnormalize(&mut a);
    a
}
