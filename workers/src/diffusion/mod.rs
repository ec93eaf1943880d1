//! Denoising diffusion over sequences (paper §3.2–3.4, Alg. 2–5): the noise-model interface, the
//! ε-prediction training loss (with Improved DDPM's hybrid loss when σ is learned), inpainting
//! constraints, classifier-free guidance, low-temperature sampling, and the DDPM and DDIM samplers.
//!
//! - [`schedule`]: the cosine schedule and its derived buffers;
//! - [`sampler`]: ancestral DDPM over all K steps and DDIM over a respaced subset;
//! - [`loss`]: the training objective.

pub mod loss;
pub mod sampler;
pub mod schedule;

use tch::{Kind, Tensor};

pub use loss::{LossParts, training_loss};
pub use sampler::{Method, SamplerConfig, WarmStart, sample, sample_with};
pub use schedule::Schedule;

/// A network that predicts the noise in a noised sequence.
pub trait NoiseModel {
    /// Elements per sequence position (S).
    fn x_dim(&self) -> i64;

    /// Size of the condition vector y (0 for an unconditional model).
    fn cond_dim(&self) -> i64;

    /// Whether the output carries a variance interpolation channel per element (Improved DDPM).
    fn learns_sigma(&self) -> bool;

    /// Predicts ε for `x` (B, L, S) at steps `k` (B,) int64. `cond` is (B, Y); `keep_cond` (B,)
    /// bool says per sample whether the condition is used (false = the null condition of
    /// classifier-free guidance); `None` for either means "no condition" for every sample.
    /// Returns (B, L, S), or (B, L, 2S) as [ε̂, v] when [`NoiseModel::learns_sigma`].
    fn forward(
        &self,
        x: &Tensor,
        k: &Tensor,
        cond: Option<&Tensor>,
        keep_cond: Option<&Tensor>,
        train: bool,
    ) -> Tensor;
}

/// Known entries of the sequences being sampled (Alg. 3/5: a history prefix, a last subgoal…):
/// wherever `mask` is 1 the sample is overwritten with `values`, on the initial noise and after
/// every reverse step.
#[derive(Debug)]
pub struct Inpaint {
    /// (B, L, S) 1.0 where the entry is constrained, else 0.0.
    pub mask: Tensor,
    /// (B, L, S) the constrained values (anything where `mask` is 0).
    pub values: Tensor,
}

impl Inpaint {
    /// No constraint yet, for sequences of shape `(b, l, s)`.
    pub fn none(shape: [i64; 3]) -> Self {
        let opts = (Kind::Float, tch::Device::Cpu);
        Self { mask: Tensor::zeros(shape, opts), values: Tensor::zeros(shape, opts) }
    }

    /// Constrains position `pos` of every sequence to the rows of `values` (B, S).
    pub fn fix_position(self, pos: i64, values: &Tensor) -> Self {
        let _ = self.mask.select(1, pos).fill_(1.0);
        self.values.select(1, pos).copy_(values);
        self
    }

    /// Constrains the first `w` values of position `pos` of every sequence to the rows of
    /// `values` (B, w), leaving the rest of the position free.
    pub fn fix_leading(self, pos: i64, values: &Tensor) -> Self {
        let w = values.size()[1];
        let _ = self.mask.select(1, pos).narrow(1, 0, w).fill_(1.0);
        self.values.select(1, pos).narrow(1, 0, w).copy_(values);
        self
    }

    /// Constrains the first `h` positions to `prefix` (B, h, S).
    pub fn fix_prefix(self, prefix: &Tensor) -> Self {
        let h = prefix.size()[1];
        let _ = self.mask.narrow(1, 0, h).fill_(1.0);
        self.values.narrow(1, 0, h).copy_(prefix);
        self
    }

    /// Moves the constraint to `device`.
    pub fn to_device(&self, device: tch::Device) -> Self {
        Self { mask: self.mask.to_device(device), values: self.values.to_device(device) }
    }

    /// `x` with the constrained entries replaced.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        x * (1.0 - &self.mask) + &self.values * &self.mask
    }
}
