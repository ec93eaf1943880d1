//! The inverse-dynamics model F(s_t, s_{t+1}) → a_t (paper §3.3, appendix H.2.3): an MLP with two
//! hidden layers of 512 and ReLU. Continuous actions train with MSE; discrete actions output one
//! logit per action and train with softmax cross-entropy.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::error::{Result, invalid};

/// Sizes of an [`InverseDynamics`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InverseDynamicsConfig {
    /// State size S (the input is 2S).
    pub state_dim: i64,
    /// Action size A (continuous), or the number of actions (discrete).
    pub action_dim: i64,
    /// Hidden layer width (paper: 512).
    #[serde(default = "default_hidden")]
    pub hidden: i64,
    /// Discrete actions: logits and cross-entropy instead of values and MSE.
    #[serde(default)]
    pub discrete: bool,
}

fn default_hidden() -> i64 {
    512
}

/// The inverse-dynamics MLP.
#[derive(Debug)]
pub struct InverseDynamics {
    cfg: InverseDynamicsConfig,
    fc1: nn::Linear,
    fc2: nn::Linear,
    out: nn::Linear,
}

impl InverseDynamics {
    /// A fresh model under `p`.
    pub fn new(p: &nn::Path, cfg: &InverseDynamicsConfig) -> Result<Self> {
        for (field, v) in
            [("state_dim", cfg.state_dim), ("action_dim", cfg.action_dim), ("hidden", cfg.hidden)]
        {
            if v < 1 {
                return Err(invalid(field, format!("{v} must be at least 1")));
            }
        }
        let lin = |name: &str, i, o| nn::linear(p / name, i, o, Default::default());
        Ok(Self {
            fc1: lin("fc1", 2 * cfg.state_dim, cfg.hidden),
            fc2: lin("fc2", cfg.hidden, cfg.hidden),
            out: lin("out", cfg.hidden, cfg.action_dim),
            cfg: cfg.clone(),
        })
    }

    /// The sizes.
    pub fn config(&self) -> &InverseDynamicsConfig {
        &self.cfg
    }

    /// Actions (or logits) for state pairs `s` (N, S) → `s_next` (N, S).
    pub fn forward(&self, s: &Tensor, s_next: &Tensor) -> Tensor {
        let x = Tensor::cat(&[s, s_next], -1);
        self.out.forward(&self.fc2.forward(&self.fc1.forward(&x).relu()).relu())
    }

    /// The training loss: MSE against continuous `actions` (N, A), or cross-entropy against
    /// discrete action indices (N,) int64.
    pub fn loss(&self, s: &Tensor, s_next: &Tensor, actions: &Tensor) -> Tensor {
        let pred = self.forward(s, s_next);
        if self.cfg.discrete {
            pred.cross_entropy_for_logits(actions)
        } else {
            pred.mse_loss(actions, tch::Reduction::Mean)
        }
    }

    /// The action for each pair: the prediction, or the arg-max logit for discrete actions.
    pub fn act(&self, s: &Tensor, s_next: &Tensor) -> Tensor {
        let pred = tch::no_grad(|| self.forward(s, s_next));
        if self.cfg.discrete { pred.argmax(-1, false).to_kind(Kind::Int64) } else { pred }
    }
}
