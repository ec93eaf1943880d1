//! The training objective: ε-prediction ‖ε − ε̂‖² over the unmasked entries, plus Improved DDPM's
//! variational term when the model learns σ (the hybrid loss; reference §5.8).
//!
//! The variational term at k = 0 is, for continuous RL data, the Gaussian negative log-likelihood
//! of x₀ under p(x₀ | x₁) (the image decoder's 1/255 bins make no sense here; reference §5.8 calls
//! this a choice). Both terms are in bits per element.

use tch::{Kind, Tensor};

use super::schedule::{Schedule, gather};
use super::{Inpaint, NoiseModel};

/// The parts of one training loss.
pub struct LossParts {
    /// What to back-propagate: `mse` (+ `vb`).
    pub total: Tensor,
    /// The ε-prediction term.
    pub mse: Tensor,
    /// The variational term, when σ is learned.
    pub vb: Option<Tensor>,
}

/// The loss on a batch `x0` (B, L, S). `cond` (B, Y) is dropped per sample with probability
/// `p_uncond` (classifier-free guidance training; 1 = always unconditional). `loss_mask`
/// (broadcastable to (B, L, S)) weights entries; inpainted entries get the clean values in x_k and
/// no loss.
pub fn training_loss(
    model: &dyn NoiseModel,
    schedule: &Schedule,
    x0: &Tensor,
    cond: Option<&Tensor>,
    p_uncond: f64,
    loss_mask: Option<&Tensor>,
    inpaint: Option<&Inpaint>,
) -> LossParts {
    let device = x0.device();
    let b = x0.size()[0];
    let s = model.x_dim();
    let k = Tensor::randint(schedule.steps() as i64, [b], (Kind::Int64, device));
    let noise = x0.randn_like();
    let mut xk = schedule.q_sample(x0, &k, &noise);
    let mut weight = Tensor::ones_like(x0);
    if let Some(m) = loss_mask {
        weight *= m;
    }
    if let Some(c) = inpaint {
        xk = c.apply(&xk);
        weight *= 1.0 - &c.mask;
    }
    let keep = cond.map(|_| Tensor::rand([b], (Kind::Float, device)).ge(p_uncond));
    let out = model.forward(&xk, &k, cond, keep.as_ref(), true);
    let (eps_hat, v) = if model.learns_sigma() {
        let parts = out.split(s, -1);
        (parts[0].shallow_clone(), Some(parts[1].shallow_clone()))
    } else {
        (out, None)
    };
    let denom = weight.sum(Kind::Float).clamp_min(1.0);
    let mse = if loss_mask.is_none() && inpaint.is_none() {
        (&noise - &eps_hat).square().mean(Kind::Float)
    } else {
        ((&noise - &eps_hat).square() * &weight).sum(Kind::Float) / &denom
    };
    let vb = v.map(|v| {
        let per_elem = variational_bits(schedule, x0, &xk, &k, &eps_hat.detach(), &v);
        (per_elem * &weight).sum(Kind::Float) / &denom
    });
    let total = match &vb {
        Some(vb) => &mse + vb,
        None => mse.shallow_clone(),
    };
    LossParts { total, mse, vb }
}

/// Per element: KL(q(x_{k−1} | x_k, x₀) ‖ p(x_{k−1} | x_k)) in bits for k > 0, and the Gaussian
/// NLL of x₀ in bits for k = 0. `eps_hat` is detached, so only the variance learns from this.
fn variational_bits(
    schedule: &Schedule,
    x0: &Tensor,
    xk: &Tensor,
    k: &Tensor,
    eps_hat: &Tensor,
    v: &Tensor,
) -> Tensor {
    let g = |buf: &[f64]| gather(buf, k, x0);
    let abar = g(&schedule.alphas_cumprod);
    let (c1, c2) = (g(&schedule.posterior_mean_coef1), g(&schedule.posterior_mean_coef2));
    let true_mean = &c1 * x0 + &c2 * xk;
    let true_logvar = g(&schedule.posterior_log_variance_clipped);
    let x0_hat = xk * abar.reciprocal().sqrt() - eps_hat * (abar.reciprocal() - 1.0).sqrt();
    let model_mean = &c1 * &x0_hat + &c2 * xk;
    let max_log = g(&schedule.betas.iter().map(|b| b.ln()).collect::<Vec<_>>());
    let frac = (v + 1.0) / 2.0;
    let model_logvar = &frac * &max_log + (1.0 - &frac) * &true_logvar;

    let ln2 = std::f64::consts::LN_2;
    let kl = ((&model_logvar - &true_logvar)
        + (&true_logvar - &model_logvar).exp()
        + (&true_mean - &model_mean).square() * (-&model_logvar).exp()
        - 1.0)
        * (0.5 / ln2);
    let nll = ((&model_logvar + (2.0 * std::f64::consts::PI).ln())
        + (x0 - &model_mean).square() * (-&model_logvar).exp())
        * (0.5 / ln2);
    let at_zero = k.eq(0).view([-1, 1, 1]).to_kind(Kind::Float);
    &at_zero * nll + (1.0 - &at_zero) * kl
}
