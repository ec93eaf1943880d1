//! What a trainable component is to the [`Trainer`](super::Trainer) and to checkpoints: a
//! [`Learner`] (its config, its networks and the loss of a micro-batch) and its [`Loss`].

use std::fmt::Debug;

use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde::de::DeserializeOwned;
use tch::{Device, Tensor, nn};

use super::config::TrainerConfig;
use crate::error::Result;

/// One micro-batch's loss: what is back-propagated, and the named parts that go to the metrics.
pub struct Loss {
    /// The scalar to back-propagate.
    pub total: Tensor,
    /// Named scalar parts (for metrics), e.g. `diffusion_mse`.
    pub parts: Vec<(&'static str, Tensor)>,
}

/// A trainable component: its config, its networks, and its loss.
pub trait Learner {
    /// The networks of one copy (live or EMA), built under a [`nn::VarStore`].
    type Nets;
    /// What a checkpoint must record to rebuild and use the networks (sizes, normalizers).
    type Meta: Clone + Debug + PartialEq + Serialize + DeserializeOwned;
    /// The whole config of a run, as written to `config.json` and the manifest.
    type Config: TrainerConfig + Clone + Debug + Serialize + DeserializeOwned;

    /// The checkpoint kind (`flat`, `critic`), so one kind is never loaded as another.
    const KIND: &'static str;

    /// The run's config.
    fn config(&self) -> &Self::Config;
    /// The networks' record.
    fn meta(&self) -> Self::Meta;
    /// sha256 of the training data.
    fn dataset_sha256(&self) -> &str;
    /// The networks described by `meta`, under `vs`.
    fn build(meta: &Self::Meta, vs: &nn::VarStore) -> Result<Self::Nets>;
    /// The learning rate of the parameter `name` (default: `train.adam.lr` for all).
    fn learning_rate(&self, _name: &str) -> f64 {
        self.config().train().adam.lr
    }
    /// The loss of one micro-batch drawn with `rng`; `ema` is the EMA (target) copy.
    fn loss(
        &self,
        live: &Self::Nets,
        ema: &Self::Nets,
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Loss;
}
