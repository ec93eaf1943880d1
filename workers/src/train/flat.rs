//! The flat (Decision-Diffuser-style) model as a [`Learner`]: a DiT over state windows with the
//! first and last states inpainted, and the inverse dynamics on the same windows (reaching
//! `data.inverse_gap` env steps), optimized together; and sampling plans from its checkpoints.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use super::config::TrainConfig;
use super::data::{Dataset, WindowDataset};
use super::learner::{Learner, Loss};
use super::trainer::{Loaded, step_seed};
use crate::diffusion::{Inpaint, Schedule, training_loss};
use crate::error::Result;
use crate::models::{Dit, DitConfig, InverseDynamics, InverseDynamicsConfig};
use crate::normalizer::Normalizer;

/// The flat model's networks (`diffuser.*`, `inverse_dynamics.*`).
pub struct FlatNets {
    /// The noise model.
    pub diffuser: Dit,
    /// The inverse dynamics.
    pub inverse_dynamics: InverseDynamics,
}

/// What a flat checkpoint records about its networks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlatMeta {
    /// The noise model's sizes.
    pub dit: DitConfig,
    /// The inverse dynamics' sizes.
    pub inverse_dynamics: InverseDynamicsConfig,
    /// State normalizer fitted on the dataset.
    pub state_normalizer: Normalizer,
    /// Action normalizer fitted on the dataset.
    pub action_normalizer: Normalizer,
}

/// The flat model's training: a config and its windows.
pub struct Flat {
    cfg: TrainConfig,
    data: WindowDataset,
    schedule: Schedule,
}

impl Flat {
    /// Validates `cfg` for training on `data`.
    pub fn new(cfg: TrainConfig, data: WindowDataset) -> Result<Self> {
        cfg.validate()?;
        Ok(Self { schedule: Schedule::cosine(cfg.diffusion.steps), cfg, data })
    }

    /// The first and/or last state of each window, as configured.
    fn inpaint(&self, states: &Tensor, device: Device) -> Inpaint {
        let size = states.size();
        let mut c = Inpaint::none([size[0], size[1], size[2]]).to_device(device);
        if self.cfg.data.inpaint_first {
            c = c.fix_position(0, &states.select(1, 0));
        }
        if self.cfg.data.inpaint_last {
            c = c.fix_position(size[1] - 1, &states.select(1, size[1] - 1));
        }
        c
    }
}

/// The model sizes a config implies for a dataset.
pub fn model_configs(
    cfg: &TrainConfig,
    state_dim: i64,
    action_dim: i64,
) -> (DitConfig, InverseDynamicsConfig) {
    let m = &cfg.model;
    let cond = i64::from(cfg.condition.is_some());
    let base = if m.preset == "paper" {
        DitConfig::paper(state_dim, cond, cfg.data.horizon)
    } else {
        DitConfig::laptop(state_dim, cond, cfg.data.horizon)
    };
    let dit = DitConfig {
        width: m.width.unwrap_or(base.width),
        depth: m.depth.unwrap_or(base.depth),
        heads: m.heads.unwrap_or(base.heads),
        mlp_dim: m.mlp_dim.unwrap_or(base.mlp_dim),
        dropout: m.dropout.unwrap_or(base.dropout),
        learn_sigma: cfg.diffusion.learn_sigma,
        ..base
    };
    let inv = InverseDynamicsConfig {
        state_dim,
        action_dim,
        hidden: m.inverse_dynamics_hidden,
        discrete: false,
    };
    (dit, inv)
}

impl Learner for Flat {
    type Nets = FlatNets;
    type Meta = FlatMeta;
    type Config = TrainConfig;
    const KIND: &'static str = "flat";

    fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    fn meta(&self) -> FlatMeta {
        let (dit, inverse_dynamics) =
            model_configs(&self.cfg, self.data.state_dim(), self.data.action_dim());
        FlatMeta {
            dit,
            inverse_dynamics,
            state_normalizer: self.data.state_normalizer.clone(),
            action_normalizer: self.data.action_normalizer.clone(),
        }
    }

    fn dataset_sha256(&self) -> &str {
        &self.data.sha256
    }

    fn build(meta: &FlatMeta, vs: &nn::VarStore) -> Result<FlatNets> {
        Ok(FlatNets {
            diffuser: Dit::new(&(vs.root() / "diffuser"), &meta.dit)?,
            inverse_dynamics: InverseDynamics::new(
                &(vs.root() / "inverse_dynamics"),
                &meta.inverse_dynamics,
            )?,
        })
    }

    fn loss(&self, live: &FlatNets, _ema: &FlatNets, rng: &mut ChaCha8Rng, device: Device) -> Loss {
        let batch = self.data.sample(self.cfg.train.batch_size, rng, device);
        let inpaint = self.inpaint(&batch.states, device);
        let drop_prob = self.cfg.condition.as_ref().map_or(1.0, |c| c.drop_prob);
        let diff = training_loss(
            &live.diffuser,
            &self.schedule,
            &batch.states,
            batch.returns.as_ref(),
            drop_prob,
            None,
            Some(&inpaint),
        );
        let (s, s_on, a) =
            inverse_pairs(&batch.states, &batch.actions, self.cfg.data.inverse_gap as i64);
        let inv = live.inverse_dynamics.loss(&s, &s_on, &a);
        let vb = diff.vb.unwrap_or_else(|| Tensor::zeros([], (Kind::Float, device)));
        Loss {
            total: &diff.total + &inv,
            parts: vec![
                ("diffusion_mse", diff.mse),
                ("diffusion_vb", vb),
                ("inverse_dynamics", inv),
            ],
        }
    }
}

/// The inverse dynamics' examples in (B, H, ·) windows of states and actions: every t with a
/// state `gap` steps on gives (s_t, s_{t+gap}) → a_t, as (B·(H − gap), ·) rows.
fn inverse_pairs(states: &Tensor, actions: &Tensor, gap: i64) -> (Tensor, Tensor, Tensor) {
    let pairs = states.size()[1] - gap;
    let rows = |t: Tensor| t.reshape([-1, t.size()[2]]);
    (
        rows(states.narrow(1, 0, pairs)),
        rows(states.narrow(1, gap, pairs)),
        rows(actions.narrow(1, 0, pairs)),
    )
}

/// A (B, H, S) tensor of f32 values, for callers outside tch.
pub fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.to_kind(Kind::Float).to_device(Device::Cpu).contiguous().view([-1]);
    Vec::<f32>::try_from(&t).unwrap_or_default()
}

/// Samples `count` state sequences from a flat model: the first state inpainted to `start` and
/// the last to `goal` (as the training windows were, per `data.inpaint_first/last`), both in the
/// dataset's units; a goal of fewer values than a state is padded with zeros (a Maze2D goal is a
/// position with zero velocity, as in Diffuser). Returns (count, H, S) values in dataset units.
pub fn sample_plans(
    model: &Loaded<Flat>,
    start: &[f32],
    goal: &[f32],
    count: i64,
    sampler: &crate::diffusion::SamplerConfig,
    seed: u64,
) -> Result<Vec<f32>> {
    let s = model.meta.dit.x_dim as usize;
    let data = &model.config.data;
    let h = data.horizon;
    if start.len() != s || goal.is_empty() || goal.len() > s {
        return Err(crate::error::invalid(
            "start/goal",
            format!(
                "a start needs {s} values and a goal 1 to {s} (got {} and {})",
                start.len(),
                goal.len()
            ),
        ));
    }
    let device = model.model.vs.device();
    let norm = &model.meta.state_normalizer;
    let mut start_n = start.to_vec();
    let mut goal_n: Vec<f32> = goal.iter().copied().chain(std::iter::repeat(0.0)).take(s).collect();
    norm.normalize(&mut start_n);
    norm.normalize(&mut goal_n);
    let row =
        |v: &[f32]| Tensor::from_slice(v).view([1, s as i64]).repeat([count, 1]).to_device(device);
    let mut inpaint = Inpaint::none([count, h, s as i64]).to_device(device);
    if data.inpaint_first {
        inpaint = inpaint.fix_position(0, &row(&start_n));
    }
    if data.inpaint_last {
        inpaint = inpaint.fix_position(h - 1, &row(&goal_n));
    }
    tch::manual_seed(step_seed(seed, u64::MAX));
    let schedule = Schedule::cosine(model.config.diffusion.steps);
    let x = crate::diffusion::sample(
        &model.model.nets.diffuser,
        &schedule,
        [count, h, s as i64],
        None,
        Some(&inpaint),
        sampler,
        device,
    );
    let mut values = to_vec(&x);
    norm.unnormalize(&mut values);
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inverse_dynamics_pairs_each_state_with_the_one_gap_steps_on_and_its_own_action() {
        // Two windows of 5 states: state value 10·b + t, action value −(10·b + t).
        let states =
            Tensor::from_slice(&(0..10).map(|i| (10 * (i / 5) + i % 5) as f32).collect::<Vec<_>>())
                .view([2, 5, 1]);
        let actions = -&states;
        let values =
            |t: &Tensor| Vec::<f32>::try_from(t.contiguous().view([-1])).unwrap_or_default();
        let (s, s_on, a) = inverse_pairs(&states, &actions, 3);
        assert_eq!(values(&s), [0.0, 1.0, 10.0, 11.0]);
        assert_eq!(values(&s_on), [3.0, 4.0, 13.0, 14.0]);
        assert_eq!(values(&a), [-0.0, -1.0, -10.0, -11.0]);
        // A gap of one is Decision Diffuser's (s_t, s_{t+1}).
        let (s, s_on, _) = inverse_pairs(&states, &actions, 1);
        assert_eq!(values(&s).len(), 8);
        assert_eq!(values(&s_on)[..4], [1.0, 2.0, 3.0, 4.0]);
    }
}
