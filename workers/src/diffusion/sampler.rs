//! Reverse-process samplers: ancestral DDPM over all K steps, and DDIM over a respaced subset of
//! S ≪ K steps (for fast planning). Both apply classifier-free guidance in one batched forward,
//! scale their noise by the temperature α, and re-apply inpainting constraints on the initial noise
//! and after every step.

use tch::{Device, Kind, Tensor};

use super::schedule::{Schedule, respaced_steps};
use super::{Inpaint, NoiseModel};

/// Which reverse process to run.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Method {
    /// Ancestral sampling over all K steps.
    Ddpm,
    /// DDIM over `steps` respaced steps; `eta` = 0 is deterministic, 1 matches DDPM's variance.
    Ddim {
        /// Number of respaced steps S.
        steps: usize,
        /// Stochasticity η.
        eta: f64,
    },
}

/// How to sample.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerConfig {
    /// The reverse process.
    pub method: Method,
    /// Guidance scale w: ε = ε_∅ + w (ε_y − ε_∅). 1 uses the condition alone, without an
    /// unconditional pass (paper: 1.2–1.8 for the goal diffuser).
    pub guidance: f64,
    /// Low temperature α: scales the initial noise and every step's noise (1 = none).
    pub temperature: f64,
    /// Clamp the predicted x₀ to [−1, 1] (right for data normalized into that range).
    pub clip_denoised: bool,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self { method: Method::Ddpm, guidance: 1.0, temperature: 1.0, clip_denoised: true }
    }
}

/// The model's prediction at one step: ε̂ and, when σ is learned, the interpolation channel v.
pub struct Prediction {
    /// (B, L, S) predicted noise (guided when a condition and w ≠ 1 are given).
    pub eps: Tensor,
    /// (B, L, S) variance interpolation values, when the model learns σ.
    pub v: Option<Tensor>,
}

/// Runs the model at step `k` for the batch `x`, with classifier-free guidance when `cond` is
/// given and `guidance` ≠ 1 (conditional and null halves in one forward pass).
pub fn predict(
    model: &dyn NoiseModel,
    x: &Tensor,
    k: usize,
    cond: Option<&Tensor>,
    guidance: f64,
) -> Prediction {
    let b = x.size()[0];
    let s = model.x_dim();
    let device = x.device();
    let split = |out: Tensor| -> (Tensor, Option<Tensor>) {
        if model.learns_sigma() {
            let parts = out.split(s, -1);
            (parts[0].shallow_clone(), Some(parts[1].shallow_clone()))
        } else {
            (out, None)
        }
    };
    match cond {
        None => {
            let ks = Tensor::full([b], k as i64, (Kind::Int64, device));
            let (eps, v) = split(model.forward(x, &ks, None, None, false));
            Prediction { eps, v }
        }
        Some(y) if guidance == 1.0 => {
            let ks = Tensor::full([b], k as i64, (Kind::Int64, device));
            let keep = Tensor::ones([b], (Kind::Bool, device));
            let (eps, v) = split(model.forward(x, &ks, Some(y), Some(&keep), false));
            Prediction { eps, v }
        }
        Some(y) => {
            let ks = Tensor::full([2 * b], k as i64, (Kind::Int64, device));
            let x2 = Tensor::cat(&[x, x], 0);
            let y2 = Tensor::cat(&[y, y], 0);
            let keep = Tensor::cat(
                &[
                    Tensor::ones([b], (Kind::Bool, device)),
                    Tensor::zeros([b], (Kind::Bool, device)),
                ],
                0,
            );
            let (eps2, v2) = split(model.forward(&x2, &ks, Some(&y2), Some(&keep), false));
            let (eps_c, eps_u) = (eps2.narrow(0, 0, b), eps2.narrow(0, b, b));
            let eps = guide(&eps_c, &eps_u, guidance);
            // The variance channel is never guided: it comes from the conditional half (DiT).
            Prediction { eps, v: v2.map(|v| v.narrow(0, 0, b)) }
        }
    }
}

/// Classifier-free guidance: ε_∅ + w (ε_y − ε_∅).
pub fn guide(eps_cond: &Tensor, eps_uncond: &Tensor, w: f64) -> Tensor {
    eps_uncond + (eps_cond - eps_uncond) * w
}

/// The log variance of step `k`: fixed (clipped posterior variance), or Improved DDPM's
/// interpolation between log β_k and log β̃_k by frac = (v + 1) / 2.
pub fn log_variance(schedule: &Schedule, k: usize, v: Option<&Tensor>, like: &Tensor) -> Tensor {
    let min_log = schedule.posterior_log_variance_clipped[k];
    match v {
        None => Tensor::full_like(like, min_log),
        Some(v) => {
            let max_log = schedule.betas[k].ln();
            let frac = (v + 1.0) / 2.0;
            &frac * max_log + (1.0 - frac) * min_log
        }
    }
}

/// One ancestral step from `x` at step `k`: x_{k−1} = μ + [k > 0] α σ z.
pub fn ddpm_step(
    schedule: &Schedule,
    x: &Tensor,
    k: usize,
    pred: &Prediction,
    noise: &Tensor,
    cfg: &SamplerConfig,
) -> Tensor {
    let mut x0 = schedule.x0_from_eps(x, k, &pred.eps);
    if cfg.clip_denoised {
        x0 = x0.clamp(-1.0, 1.0);
    }
    let mean = schedule.posterior_mean(&x0, x, k);
    if k == 0 {
        return mean;
    }
    let logvar = log_variance(schedule, k, pred.v.as_ref(), x);
    mean + (logvar * 0.5).exp() * noise * cfg.temperature
}

/// One DDIM step from `x` at step `k` to step `k_prev` (`None` = past the last step, ᾱ = 1), with
/// the η of `cfg.method` (0 when the method is DDPM).
pub fn ddim_step(
    schedule: &Schedule,
    x: &Tensor,
    k: usize,
    k_prev: Option<usize>,
    eps: &Tensor,
    noise: &Tensor,
    cfg: &SamplerConfig,
) -> Tensor {
    let eta = match cfg.method {
        Method::Ddim { eta, .. } => eta,
        Method::Ddpm => 0.0,
    };
    let abar = schedule.alphas_cumprod[k];
    let abar_prev = k_prev.map_or(1.0, |p| schedule.alphas_cumprod[p]);
    let mut x0 = schedule.x0_from_eps(x, k, eps);
    if cfg.clip_denoised {
        x0 = x0.clamp(-1.0, 1.0);
    }
    let eps = schedule.eps_from_x0(x, k, &x0);
    let sigma = eta * ((1.0 - abar_prev) / (1.0 - abar)).sqrt() * (1.0 - abar / abar_prev).sqrt();
    let dir = (1.0 - abar_prev - sigma * sigma).max(0.0).sqrt();
    let mut out = x0 * abar_prev.sqrt() + eps * dir;
    if sigma > 0.0 {
        out += noise * (sigma * cfg.temperature);
    }
    out
}

/// Samples `shape` = (B, L, S) sequences from `model`, conditioned on `cond` (B, Y) if given and
/// constrained by `inpaint` if given, drawing noise from libtorch's generator.
pub fn sample(
    model: &dyn NoiseModel,
    schedule: &Schedule,
    shape: [i64; 3],
    cond: Option<&Tensor>,
    inpaint: Option<&Inpaint>,
    cfg: &SamplerConfig,
    device: Device,
) -> Tensor {
    let mut randn = || Tensor::randn(shape, (Kind::Float, device));
    sample_with(model, schedule, shape, cond, inpaint, cfg, None, &mut randn)
}

/// A warm start: begin the reverse process from `plan` (B, L, S), noised to the step a fraction
/// `depth` ∈ (0, 1] of the way up the schedule, instead of from pure noise (1 = from the top).
pub struct WarmStart<'a> {
    /// The previous plan, in model units.
    pub plan: &'a Tensor,
    /// How far up the schedule to re-noise it.
    pub depth: f64,
}

/// [`sample`] with the caller's noise (each call of `noise` gives a fresh (B, L, S) standard
/// normal draw: a planner draws every env's noise from its own generator, so a batch samples what
/// each env would alone) and an optional [`WarmStart`].
#[allow(clippy::too_many_arguments)]
pub fn sample_with(
    model: &dyn NoiseModel,
    schedule: &Schedule,
    shape: [i64; 3],
    cond: Option<&Tensor>,
    inpaint: Option<&Inpaint>,
    cfg: &SamplerConfig,
    warm: Option<WarmStart<'_>>,
    noise: &mut dyn FnMut() -> Tensor,
) -> Tensor {
    tch::no_grad(|| {
        let constrain = |x: Tensor| match inpaint {
            Some(c) => c.apply(&x),
            None => x,
        };
        let top = schedule.steps() - 1;
        let start = warm
            .as_ref()
            .map_or(top, |w| ((w.depth.clamp(0.0, 1.0) * top as f64).round() as usize).min(top));
        // The steps to run, from the highest down (schedule indices).
        let ks: Vec<usize> = match cfg.method {
            Method::Ddpm => (0..=start).collect(),
            Method::Ddim { steps, .. } => {
                let all = respaced_steps(schedule.steps(), steps);
                let below: Vec<usize> = all.iter().copied().filter(|&k| k <= start).collect();
                if below.is_empty() { vec![0] } else { below }
            }
        };
        let first = ks[ks.len() - 1];
        let mut x = match &warm {
            None => constrain(noise() * cfg.temperature),
            Some(w) => {
                let k = Tensor::full([shape[0]], first as i64, (Kind::Int64, w.plan.device()));
                constrain(schedule.q_sample(w.plan, &k, &(noise() * cfg.temperature)))
            }
        };
        for i in (0..ks.len()).rev() {
            let k = ks[i];
            let pred = predict(model, &x, k, cond, cfg.guidance);
            x = match cfg.method {
                Method::Ddpm => ddpm_step(schedule, &x, k, &pred, &noise(), cfg),
                Method::Ddim { .. } => {
                    let k_prev = i.checked_sub(1).map(|j| ks[j]);
                    ddim_step(schedule, &x, k, k_prev, &pred.eps, &noise(), cfg)
                }
            };
            x = constrain(x);
        }
        x
    })
}
