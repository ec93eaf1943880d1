//! D4PG-style distributional actor-critic for continuous actions, in SoRB's distance form: the
//! critic outputs logits over distances 1..N strides (N = `bins`, the cap); the TD target is the
//! categorical (C51) projection of 1 + d' under the target networks at (s', g, π'(s', g)), with
//! discount 1 (Table 7), or one stride when the goal is reached; the actor follows the gradient of
//! the ensemble-mean Q = −E[d] (DDPG, as SoRB's UvfAgent does), plus a behaviour-cloning term
//! (TD3+BC). That term is our addition for the offline setting: without it the actor finds actions
//! the data never took (into walls) where the critic underestimates distances, and the distances
//! "tunnel" through walls — on the test maze, Spearman ρ against BFS fell from 0.97 to 0.85.

use tch::{Kind, Tensor};

use super::goals::GoalBatch;
use super::nets::{EnsembleMlp, cat_last};
use crate::train::Loss;

/// The actor and the critic ensemble.
#[derive(Debug)]
pub struct D4pgNets {
    /// π(s, g) → action in [−1, 1] (normalized units).
    pub actor: EnsembleMlp,
    /// (s, g, a) → E × N distance logits.
    pub critic: EnsembleMlp,
}

/// The support: distances 1..=n, as (n,) f32 on the device of `like`.
pub fn support(n: i64, like: &Tensor) -> Tensor {
    Tensor::arange_start(1, n + 1, (Kind::Float, like.device()))
}

/// C51's projection onto the fixed support `dmin + i·dz` (i = 0..N−1) of the distribution of
/// `cost + discount · d'`, where d' has probabilities `next` (…, N) on that support and `discount`
/// broadcasts against `next` without its last axis. Mass that falls between atoms is split
/// between the two by proximity; values are clipped into [dmin, dmax].
pub fn project(next: &Tensor, cost: f64, discount: &Tensor, dmin: f64, dmax: f64) -> Tensor {
    let size = next.size();
    let n = size[size.len() - 1];
    let dz = (dmax - dmin) / (n - 1) as f64;
    let z = Tensor::arange(n, (Kind::Float, next.device())) * dz + dmin;
    let tz = (discount.unsqueeze(-1) * &z + cost).clamp(dmin, dmax).expand(size.as_slice(), false);
    let b = (tz - dmin) / dz;
    let (l, u) = (b.floor(), b.ceil());
    let same = l.eq_tensor(&u).to_kind(Kind::Float);
    let w_lower = &u - &b + same;
    let w_upper = &b - &l;
    let flat = |t: &Tensor| t.reshape([-1, n]);
    let out = Tensor::zeros([size.iter().product::<i64>() / n, n], (Kind::Float, next.device()));
    let out = out
        .scatter_add(1, &flat(&l).to_kind(Kind::Int64), &flat(&(next * w_lower)))
        .scatter_add(1, &flat(&u).to_kind(Kind::Int64), &flat(&(next * w_upper)));
    out.view(size.as_slice())
}

impl D4pgNets {
    /// π(s, g) in [−1, 1]: (B, A).
    pub fn act(&self, states: &Tensor, goals: &Tensor) -> Tensor {
        self.actor.forward(&cat_last(&[states, goals])).squeeze_dim(0).tanh()
    }

    /// Distance logits (E, B, N) at (s, g, a).
    pub fn logits(&self, states: &Tensor, goals: &Tensor, actions: &Tensor) -> Tensor {
        self.critic.forward(&cat_last(&[states, goals, actions]))
    }

    /// Each member's expected distance (E, B) under the actor's action.
    pub fn distances(&self, states: &Tensor, goals: &Tensor) -> Tensor {
        let logits = self.logits(states, goals, &self.act(states, goals));
        let n = logits.size()[2];
        (logits.softmax(-1, Kind::Float) * support(n, &logits)).sum_dim_intlist(-1, false, None)
    }
}

/// The critic's cross-entropy against the projected target, plus the actor's DDPG loss and
/// `bc_weight` times its squared distance to the dataset's action (TD3+BC's regularizer, which
/// keeps the actor where the offline critic has data).
pub fn loss(live: &D4pgNets, target: &D4pgNets, b: &GoalBatch, bc_weight: f64) -> Loss {
    let n = live.critic.out_dim();
    let projected = tch::no_grad(|| {
        let next_action = target.act(&b.next_states, &b.goals);
        let next = target.logits(&b.next_states, &b.goals, &next_action).softmax(-1, Kind::Float);
        let discount = -&b.terminal + 1.0;
        project(&next, 1.0, &discount, 1.0, n as f64)
    });
    let logits = live.logits(&b.states, &b.goals, &b.actions);
    let critic = -(projected * logits.log_softmax(-1, Kind::Float))
        .sum_dim_intlist(-1, false, None)
        .mean(Kind::Float);

    let pi = live.act(&b.states, &b.goals);
    let a = pi.detach().set_requires_grad(true);
    let d = {
        let logits = live.logits(&b.states, &b.goals, &a);
        (logits.softmax(-1, Kind::Float) * support(n, &logits)).sum_dim_intlist(-1, false, None)
    };
    let q = -d.mean_dim(0, false, Kind::Float).sum(Kind::Float);
    let dq_da = Tensor::run_backward(&[q], &[&a], false, false).remove(0);
    let sum_sq = |t: Tensor| t.square().sum_dim_intlist(-1, false, None).mean(Kind::Float);
    let actor = sum_sq(&pi - (pi.detach() + dq_da));
    let bc = sum_sq(&pi - &b.actions);
    Loss {
        total: &critic + &actor + &bc * bc_weight,
        parts: vec![("critic", critic), ("actor", actor), ("behaviour_cloning", bc)],
    }
}
