//! IQN (Dabney et al. 2018) for discrete actions, as a distance critic: Z_τ(s, g, a) is the
//! τ-quantile of the distance (in strides) to g after taking a, as f(ψ(s, g) ⊙ φ(τ)) with the
//! cosine embedding φ(τ)_j = ReLU(Σ_i cos(π i τ) w_ij + b_j), i = 1..n (Dopamine). The target is
//! 1 + Z'_τ'(s', g, a*), a* = argmin_a E_τ' Z'(s', g, a) under the target networks, clipped into
//! [1, N] (discount 1), or one stride when the goal is reached; the loss is the quantile Huber
//! loss (κ = 1), summed over τ and averaged over τ'. The distance is min_a of the mean of the
//! quantiles at K evenly spaced τ.

use std::f64::consts::PI;

use tch::{Kind, Tensor};

use super::goals::GoalBatch;
use super::nets::{EnsembleMlp, cat_last};
use crate::train::Loss;

/// τ draws per sample, online and target (Dopamine: 64 each; fewer on a laptop).
pub const QUANTILES: i64 = 16;
/// Evenly spaced τ for the distance estimate (Dopamine's K = 32).
pub const EVAL_QUANTILES: i64 = 32;
/// Huber threshold κ.
const KAPPA: f64 = 1.0;

/// The state-goal torso, the τ embedding and the head, per ensemble member.
#[derive(Debug)]
pub struct IqnNets {
    /// ψ(s, g): (E, B, H).
    pub torso: EnsembleMlp,
    /// φ(τ): cosines → H.
    pub tau_embed: EnsembleMlp,
    /// f: H → one quantile per action.
    pub head: EnsembleMlp,
    /// Cosines n in φ.
    pub cosines: i64,
    /// The distance cap N.
    pub bins: i64,
}

impl IqnNets {
    /// Quantiles (E, B, T, A) at τ (B, T).
    pub fn quantiles(&self, states: &Tensor, goals: &Tensor, tau: &Tensor) -> Tensor {
        let psi = self.torso.forward(&cat_last(&[states, goals])).relu();
        let (e, b, h) = (psi.size()[0], psi.size()[1], psi.size()[2]);
        let t = tau.size()[1];
        let i = Tensor::arange_start(1, self.cosines + 1, (Kind::Float, tau.device()));
        let cos = (tau.unsqueeze(-1) * i * PI).cos().view([b * t, self.cosines]);
        let phi = self.tau_embed.forward(&cos).relu().view([e, b, t, h]);
        let z = self.head.forward(&(psi.unsqueeze(2) * phi).view([e, b * t, h]));
        z.view([e, b, t, -1])
    }

    /// Each member's distance (E, B): min over actions of the mean quantile.
    pub fn distances(&self, states: &Tensor, goals: &Tensor) -> Tensor {
        let b = states.size()[0];
        let k = EVAL_QUANTILES;
        let tau = ((Tensor::arange(k, (Kind::Float, states.device())) + 0.5) / k as f64)
            .unsqueeze(0)
            .expand([b, k], false);
        let z = self.quantiles(states, goals, &tau).mean_dim(2, false, Kind::Float);
        z.min_dim(-1, false).0.clamp(1.0, self.bins as f64)
    }
}

/// The quantile Huber loss of the online quantiles against the target's.
pub fn loss(live: &IqnNets, target: &IqnNets, b: &GoalBatch) -> Loss {
    let batch = b.states.size()[0];
    let device = b.states.device();
    let tau = Tensor::rand([batch, QUANTILES], (Kind::Float, device));
    let tau_next = Tensor::rand([batch, QUANTILES], (Kind::Float, device));
    let targets = tch::no_grad(|| {
        let z = target.quantiles(&b.next_states, &b.goals, &tau_next); // (E, B, T', A)
        let best = z.mean_dim(2, false, Kind::Float).argmin(-1, true); // (E, B, 1)
        let idx = best.unsqueeze(2).expand([-1, -1, QUANTILES, 1], false);
        let z_best = z.gather(3, &idx, false).squeeze_dim(3); // (E, B, T')
        (z_best * (-&b.terminal + 1.0).view([1, batch, 1]) + 1.0).clamp(1.0, live.bins as f64)
    });
    let z = live.quantiles(&b.states, &b.goals, &tau); // (E, B, T, A)
    let e = z.size()[0];
    let idx = b.actions.view([1, batch, 1, 1]).expand([e, batch, QUANTILES, 1], false);
    let z_taken = z.gather(3, &idx, false).squeeze_dim(3); // (E, B, T)
    let delta = targets.unsqueeze(2) - z_taken.unsqueeze(3); // (E, B, T, T')
    let abs = delta.abs();
    let huber = abs.le(KAPPA).to_kind(Kind::Float) * delta.square() * 0.5
        + abs.gt(KAPPA).to_kind(Kind::Float) * (&abs - 0.5 * KAPPA) * KAPPA;
    let weight = (tau.view([1, batch, QUANTILES, 1]) - delta.lt(0.0).to_kind(Kind::Float)).abs();
    let rho = weight * huber / KAPPA;
    let critic =
        rho.sum_dim_intlist(2, false, None).mean_dim(-1, false, Kind::Float).mean(Kind::Float);
    Loss { total: critic.shallow_clone(), parts: vec![("critic", critic)] }
}
