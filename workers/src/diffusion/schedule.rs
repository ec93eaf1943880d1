//! The discrete diffusion schedule (reference/diffusion-models.md §2): cosine betas with s = 0.008,
//! computed in f64 and kept both as f64 (for per-step scalars) and as f32 tensors (for batched
//! gathers), with every derived buffer DDPM and DDIM need.

use tch::{Kind, Tensor};

/// Cosine-schedule offset (Nichol & Dhariwal).
const COSINE_S: f64 = 0.008;
/// Upper clip of every beta.
const MAX_BETA: f64 = 0.999;

/// Buffers of a K-step schedule, indexed by the step k = 0..K−1.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// β_k.
    pub betas: Vec<f64>,
    /// ᾱ_k = Π_{i≤k} (1 − β_i).
    pub alphas_cumprod: Vec<f64>,
    /// ᾱ_{k−1}, with ᾱ_{−1} = 1.
    pub alphas_cumprod_prev: Vec<f64>,
    /// β̃_k = β_k (1 − ᾱ_{k−1}) / (1 − ᾱ_k), the posterior variance (0 at k = 0).
    pub posterior_variance: Vec<f64>,
    /// log β̃_k with k = 0 replaced by k = 1 (Improved DDPM / DiT), so it stays finite.
    pub posterior_log_variance_clipped: Vec<f64>,
    /// Coefficient of x₀ in the posterior mean.
    pub posterior_mean_coef1: Vec<f64>,
    /// Coefficient of x_k in the posterior mean.
    pub posterior_mean_coef2: Vec<f64>,
}

impl Schedule {
    /// The cosine schedule with `steps` steps.
    pub fn cosine(steps: usize) -> Self {
        let t = steps as f64;
        let f = |k: usize| {
            ((k as f64 / t + COSINE_S) / (1.0 + COSINE_S) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let abar_raw: Vec<f64> = (0..=steps).map(|k| f(k) / f(0)).collect();
        let betas: Vec<f64> = (0..steps)
            .map(|k| (1.0 - abar_raw[k + 1] / abar_raw[k]).clamp(0.0, MAX_BETA))
            .collect();
        Self::from_betas(betas)
    }

    /// Every derived buffer of a beta sequence.
    pub fn from_betas(betas: Vec<f64>) -> Self {
        let mut alphas_cumprod = Vec::with_capacity(betas.len());
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        let alphas_cumprod_prev: Vec<f64> =
            std::iter::once(1.0).chain(alphas_cumprod.iter().copied()).take(betas.len()).collect();
        let n = betas.len();
        let posterior_variance: Vec<f64> = (0..n)
            .map(|k| betas[k] * (1.0 - alphas_cumprod_prev[k]) / (1.0 - alphas_cumprod[k]))
            .collect();
        let posterior_log_variance_clipped: Vec<f64> = (0..n)
            .map(|k| {
                let v = if k == 0 && n > 1 { posterior_variance[1] } else { posterior_variance[k] };
                v.max(1e-20).ln()
            })
            .collect();
        let posterior_mean_coef1 = (0..n)
            .map(|k| betas[k] * alphas_cumprod_prev[k].sqrt() / (1.0 - alphas_cumprod[k]))
            .collect();
        let posterior_mean_coef2 = (0..n)
            .map(|k| {
                (1.0 - alphas_cumprod_prev[k]) * (1.0 - betas[k]).sqrt() / (1.0 - alphas_cumprod[k])
            })
            .collect();
        Self {
            betas,
            alphas_cumprod,
            alphas_cumprod_prev,
            posterior_variance,
            posterior_log_variance_clipped,
            posterior_mean_coef1,
            posterior_mean_coef2,
        }
    }

    /// Number of steps K.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// Forward noising q(x_k | x₀): √ᾱ_k x₀ + √(1 − ᾱ_k) ε, with `k` a (B,) int64 tensor.
    pub fn q_sample(&self, x0: &Tensor, k: &Tensor, noise: &Tensor) -> Tensor {
        let abar = gather(&self.alphas_cumprod, k, x0);
        x0 * abar.sqrt() + noise * (abar.neg() + 1.0).sqrt()
    }

    /// x₀ from ε at step `k` (a scalar step shared by the batch).
    pub fn x0_from_eps(&self, x: &Tensor, k: usize, eps: &Tensor) -> Tensor {
        let abar = self.alphas_cumprod[k];
        x * (1.0 / abar).sqrt() - eps * (1.0 / abar - 1.0).sqrt()
    }

    /// ε from x₀ at step `k`.
    pub fn eps_from_x0(&self, x: &Tensor, k: usize, x0: &Tensor) -> Tensor {
        let abar = self.alphas_cumprod[k];
        (x * (1.0 / abar).sqrt() - x0) / (1.0 / abar - 1.0).sqrt()
    }

    /// Mean of the posterior q(x_{k−1} | x_k, x₀).
    pub fn posterior_mean(&self, x0: &Tensor, x: &Tensor, k: usize) -> Tensor {
        x0 * self.posterior_mean_coef1[k] + x * self.posterior_mean_coef2[k]
    }
}

/// `buf[k]` per sample, as a (B, 1, …, 1) tensor broadcastable against `like`.
pub fn gather(buf: &[f64], k: &Tensor, like: &Tensor) -> Tensor {
    let table = Tensor::from_slice(buf).to_kind(Kind::Float).to_device(like.device());
    let mut shape = vec![-1i64];
    shape.extend(std::iter::repeat_n(1, like.dim() - 1));
    table.index_select(0, k).view(shape.as_slice())
}

/// The respaced step subset of DDIM: `count` steps of 0..K−1, evenly strided, ascending, always
/// ending at K−1 and starting at 0.
pub fn respaced_steps(steps: usize, count: usize) -> Vec<usize> {
    let count = count.clamp(1, steps);
    if count == 1 {
        return vec![steps - 1];
    }
    (0..count).map(|i| ((i * (steps - 1)) as f64 / (count - 1) as f64).round() as usize).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn cosine_schedule_invariants() {
        let s = Schedule::cosine(100);
        assert_eq!(s.steps(), 100);
        assert!(s.betas.iter().all(|&b| b > 0.0 && b <= MAX_BETA));
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]), "ᾱ decreases");
        assert!((s.alphas_cumprod[0] - (1.0 - s.betas[0])).abs() < 1e-15);
        assert!(s.alphas_cumprod[99] < 1e-3, "almost pure noise at K: {}", s.alphas_cumprod[99]);
        assert_eq!(s.posterior_variance[0], 0.0);
        assert!(s.posterior_log_variance_clipped.iter().all(|v| v.is_finite()));
        // β̃ ≤ β, and the posterior mean coefficients of step 0 give back x₀ exactly.
        assert!((1..100).all(|k| s.posterior_variance[k] <= s.betas[k] + 1e-15));
        assert!(
            (s.posterior_mean_coef1[0] - 1.0).abs() < 1e-12
                && s.posterior_mean_coef2[0].abs() < 1e-12
        );
    }

    #[test]
    fn q_sample_statistics() {
        tch::manual_seed(0);
        let s = Schedule::cosine(100);
        let n = 200_000;
        let x0 = Tensor::full([n, 1], 0.7, (Kind::Float, Device::Cpu));
        for k in [0usize, 30, 70, 99] {
            let ks = Tensor::full([n], k as i64, (Kind::Int64, Device::Cpu));
            let xk = s.q_sample(&x0, &ks, &Tensor::randn([n, 1], (Kind::Float, Device::Cpu)));
            let mean = xk.mean(Kind::Double).double_value(&[]);
            let var = xk.var(true).double_value(&[]);
            let (em, ev) = (0.7 * s.alphas_cumprod[k].sqrt(), 1.0 - s.alphas_cumprod[k]);
            assert!(
                (mean - em).abs() < 5.0 * (ev / n as f64).sqrt() + 1e-6,
                "k {k}: mean {mean} vs {em}"
            );
            assert!((var - ev).abs() < 0.02 * ev + 1e-6, "k {k}: var {var} vs {ev}");
        }
    }

    #[test]
    fn respacing() {
        assert_eq!(respaced_steps(100, 10), vec![0, 11, 22, 33, 44, 55, 66, 77, 88, 99]);
        assert_eq!(respaced_steps(100, 100), (0..100).collect::<Vec<_>>());
        assert_eq!(respaced_steps(100, 1), vec![99]);
        assert_eq!(respaced_steps(5, 50).len(), 5);
    }
}
