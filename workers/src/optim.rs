//! Adam whose state is ours to save and restore (tch's optimizers keep theirs inside libtorch), so a
//! resumed run continues bit for bit. The update is PyTorch's `torch.optim.Adam` without weight decay:
//! m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε).

use serde::{Deserialize, Serialize};
use tch::{Tensor, nn::VarStore};

use crate::error::{Error, Result};

/// Adam's settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate (paper: 2e-4).
    pub lr: f64,
    /// First-moment decay β₁.
    pub beta1: f64,
    /// Second-moment decay β₂.
    pub beta2: f64,
    /// ε in the denominator.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 2e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// Adam over the trainable variables of a [`VarStore`], in name order, each with its own learning
/// rate (an actor and its critic learn at different rates).
pub struct Adam {
    cfg: AdamConfig,
    params: Vec<(String, Tensor)>,
    lrs: Vec<f64>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: i64,
}

impl Adam {
    /// An optimizer with zero moments for every trainable variable of `vs`; `learning_rate` gives
    /// each variable's rate by name (`|_| cfg.lr` for one rate).
    pub fn new(vs: &VarStore, cfg: AdamConfig, learning_rate: impl Fn(&str) -> f64) -> Self {
        let mut params: Vec<(String, Tensor)> =
            vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let lrs = params.iter().map(|(name, _)| learning_rate(name)).collect();
        Self { cfg, params, lrs, m, v, step: 0 }
    }

    /// The settings.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// Clears every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// One update from the accumulated gradients (parameters without a gradient are left alone).
    pub fn step(&mut self) {
        self.step += 1;
        let AdamConfig { beta1, beta2, eps, .. } = self.cfg;
        let bc1 = 1.0 - beta1.powi(self.step as i32);
        let bc2 = 1.0 - beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (((_, p), &lr), (m, v)) in
                self.params.iter_mut().zip(&self.lrs).zip(self.m.iter_mut().zip(self.v.iter_mut()))
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                // m ← β₁m + (1−β₁)g and v ← β₂v + (1−β₂)g², as lerps (one kernel each).
                let _ = m.lerp_(&g, 1.0 - beta1);
                let _ = v.lerp_(&g.square(), 1.0 - beta2);
                let mut denom = v.sqrt();
                let _ = denom.g_div_scalar_(bc2.sqrt()).g_add_scalar_(eps);
                let _ = p.addcdiv_(&(&*m * (-lr / bc1)), &denom);
            }
        });
    }

    /// The state to checkpoint: `m.NAME` and `v.NAME` per parameter, and the step count.
    pub fn state(&self) -> (Vec<(String, Tensor)>, i64) {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((format!("m.{name}"), m.shallow_clone()));
            out.push((format!("v.{name}"), v.shallow_clone()));
        }
        (out, self.step)
    }

    /// Restores a state from [`Adam::state`]; fails naming the first missing or mis-shaped tensor.
    pub fn load_state(&mut self, tensors: &[(String, Tensor)], step: i64) -> Result<()> {
        let find = |key: &str| tensors.iter().find(|(n, _)| n == key).map(|(_, t)| t);
        for ((name, p), (m, v)) in self.params.iter().zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            for (prefix, slot) in [("m", &mut *m), ("v", &mut *v)] {
                let key = format!("{prefix}.{name}");
                let t = find(&key)
                    .ok_or_else(|| Error::Shape(format!("optimizer state has no `{key}`")))?;
                if t.size() != p.size() {
                    return Err(Error::Shape(format!(
                        "optimizer state `{key}` has shape {:?}, the parameter {:?}",
                        t.size(),
                        p.size()
                    )));
                }
                tch::no_grad(|| slot.copy_(t));
            }
        }
        self.step = step;
        Ok(())
    }
}
