//! The trainer of the flat (Decision-Diffuser-style) model: a DiT over state windows with the first
//! and last states inpainted, and the inverse dynamics on the same windows, optimized together by
//! [`Adam`], with an EMA of the weights (decay 0.995, copied before step 2000, updated every 10
//! steps; sampling uses the EMA), JSONL metrics and checkpoints.
//!
//! Reproducibility: update `n` seeds libtorch with a hash of (seed, n) and draws its batch from
//! ChaCha8 on stream `n`, so a run is a pure function of its config on CPU with a fixed thread count,
//! and a run resumed from a checkpoint computes exactly the losses of the uninterrupted run.
//! libtorch's generator is global to the process: two trainers stepping in one process at once
//! would interleave their draws, so a worker runs one training shard per process.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn};

use super::checkpoint::{self, Manifest};
use super::config::TrainConfig;
use super::data::{Dataset, WindowDataset};
use crate::diffusion::{Inpaint, Schedule, training_loss};
use crate::error::{Error, Result};
use crate::models::{Dit, DitConfig, InverseDynamics, InverseDynamicsConfig};
use crate::optim::Adam;

/// The networks of the flat model, under one [`nn::VarStore`] (`diffuser.*`, `inverse_dynamics.*`).
pub struct FlatModel {
    /// The variables.
    pub vs: nn::VarStore,
    /// The noise model.
    pub diffuser: Dit,
    /// The inverse dynamics.
    pub inverse_dynamics: InverseDynamics,
}

impl FlatModel {
    /// Fresh networks on `device`.
    pub fn new(device: Device, dit: &DitConfig, inv: &InverseDynamicsConfig) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let diffuser = Dit::new(&(vs.root() / "diffuser"), dit)?;
        let inverse_dynamics = InverseDynamics::new(&(vs.root() / "inverse_dynamics"), inv)?;
        Ok(Self { vs, diffuser, inverse_dynamics })
    }
}

/// The losses of one update.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StepLosses {
    /// The update's number (1-based).
    pub step: u64,
    /// Everything back-propagated.
    pub loss: f64,
    /// Diffusion ε-MSE.
    pub diffusion_mse: f64,
    /// Diffusion variational term (0 without learned σ).
    pub diffusion_vb: f64,
    /// Inverse-dynamics MSE.
    pub inverse_dynamics: f64,
}

/// The model sizes a config implies for a dataset.
pub fn model_configs(
    cfg: &TrainConfig,
    state_dim: i64,
    action_dim: i64,
) -> (DitConfig, InverseDynamicsConfig) {
    let m = &cfg.model;
    let base = if m.preset == "paper" {
        DitConfig::paper(state_dim, 0, cfg.data.horizon)
    } else {
        DitConfig::laptop(state_dim, 0, cfg.data.horizon)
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

/// A training run in progress.
pub struct Trainer {
    cfg: TrainConfig,
    device: Device,
    data: WindowDataset,
    schedule: Schedule,
    model: FlatModel,
    ema: FlatModel,
    opt: Adam,
    step: u64,
    dit_cfg: DitConfig,
    inv_cfg: InverseDynamicsConfig,
}

impl Trainer {
    /// A fresh run of `cfg` on `data`.
    pub fn new(cfg: TrainConfig, data: WindowDataset) -> Result<Self> {
        cfg.validate()?;
        let device = crate::open_device(&cfg.run.device)?;
        crate::set_threads(cfg.run.threads);
        tch::manual_seed(step_seed(cfg.run.seed, 0));
        let (dit_cfg, inv_cfg) = model_configs(&cfg, data.state_dim(), data.action_dim());
        let model = FlatModel::new(device, &dit_cfg, &inv_cfg)?;
        let mut ema = FlatModel::new(device, &dit_cfg, &inv_cfg)?;
        ema.vs.copy(&model.vs)?;
        let opt = Adam::new(&model.vs, cfg.train.adam);
        Ok(Self {
            schedule: Schedule::cosine(cfg.diffusion.steps),
            cfg,
            device,
            data,
            model,
            ema,
            opt,
            step: 0,
            dit_cfg,
            inv_cfg,
        })
    }

    /// Continues the run saved in checkpoint `dir`: weights, EMA, optimizer state and step. Fails,
    /// naming what differs, if the checkpoint is corrupt or belongs to another config or dataset.
    pub fn resume(cfg: TrainConfig, data: WindowDataset, dir: &Path) -> Result<Self> {
        let mut t = Self::new(cfg, data)?;
        let manifest = checkpoint::read_manifest(dir)?;
        checkpoint::check_compatible(
            &manifest,
            &t.cfg,
            &t.dit_cfg,
            &t.inv_cfg,
            &t.data.sha256,
            dir,
        )?;
        checkpoint::load_into(&t.model.vs, &dir.join(checkpoint::MODEL_FILE), &manifest, dir)?;
        checkpoint::load_into(&t.ema.vs, &dir.join(checkpoint::EMA_FILE), &manifest, dir)?;
        let opt_state =
            checkpoint::read_verified(&dir.join(checkpoint::OPTIMIZER_FILE), &manifest, dir)?;
        t.opt
            .load_state(&opt_state, manifest.optimizer_steps)
            .map_err(|e| checkpoint::corrupt(dir, &e))?;
        t.step = manifest.step;
        Ok(t)
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The resolved config.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The EMA networks (what sampling uses).
    pub fn ema(&self) -> &FlatModel {
        &self.ema
    }

    /// The live networks.
    pub fn model(&self) -> &FlatModel {
        &self.model
    }

    /// One update: `grad_accum` micro-batches, Adam, EMA.
    pub fn train_step(&mut self) -> StepLosses {
        self.step += 1;
        let n = self.step;
        tch::manual_seed(step_seed(self.cfg.run.seed, n));
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.run.seed);
        rng.set_stream(n);
        let accum = self.cfg.train.grad_accum;
        let mut sums = [0.0f64; 4];
        self.opt.zero_grad();
        for _ in 0..accum {
            let batch = self.data.sample(self.cfg.train.batch_size, &mut rng, self.device);
            let inpaint = self.inpaint(&batch.states);
            let diff = training_loss(
                &self.model.diffuser,
                &self.schedule,
                &batch.states,
                None,
                1.0,
                None,
                Some(&inpaint),
            );
            let (s, s_next) = (
                batch.states.narrow(1, 0, self.cfg.data.horizon - 1),
                batch.states.narrow(1, 1, self.cfg.data.horizon - 1),
            );
            let a = batch.actions.narrow(1, 0, self.cfg.data.horizon - 1);
            let flat = |t: &Tensor| t.reshape([-1, t.size()[2]]);
            let inv = self.model.inverse_dynamics.loss(&flat(&s), &flat(&s_next), &flat(&a));
            let loss = (&diff.total + &inv) / f64::from(accum);
            loss.backward();
            sums[0] += loss.double_value(&[]);
            sums[1] += diff.mse.double_value(&[]) / f64::from(accum);
            sums[2] += diff.vb.as_ref().map_or(0.0, |v| v.double_value(&[])) / f64::from(accum);
            sums[3] += inv.double_value(&[]) / f64::from(accum);
        }
        self.opt.step();
        self.update_ema();
        StepLosses {
            step: n,
            loss: sums[0],
            diffusion_mse: sums[1],
            diffusion_vb: sums[2],
            inverse_dynamics: sums[3],
        }
    }

    /// The first and/or last state of each window, as configured.
    fn inpaint(&self, states: &Tensor) -> Inpaint {
        let size = states.size();
        let mut c = Inpaint::none([size[0], size[1], size[2]]).to_device(self.device);
        if self.cfg.data.inpaint_first {
            c = c.fix_position(0, &states.select(1, 0));
        }
        if self.cfg.data.inpaint_last {
            c = c.fix_position(size[1] - 1, &states.select(1, size[1] - 1));
        }
        c
    }

    /// Diffuser's EMA rule: every `ema_every` updates, a copy before `ema_start`, else a blend.
    fn update_ema(&mut self) {
        let t = &self.cfg.train;
        if !self.step.is_multiple_of(t.ema_every) {
            return;
        }
        if self.step < t.ema_start {
            let _ = self.ema.vs.copy(&self.model.vs);
            return;
        }
        let live = self.model.vs.variables();
        tch::no_grad(|| {
            for (name, mut e) in self.ema.vs.variables() {
                if let Some(p) = live.get(&name) {
                    let _ = e.g_mul_scalar_(t.ema_decay).g_add_(&(p * (1.0 - t.ema_decay)));
                }
            }
        });
    }

    /// Trains to `train.steps`, writing metrics and checkpoints under the run folder and calling
    /// `progress` after every update.
    pub fn run(&mut self, mut progress: impl FnMut(&StepLosses)) -> Result<PathBuf> {
        let out = self.cfg.run.out.clone();
        let io = |e: std::io::Error| Error::Io { path: out.clone(), reason: e.to_string() };
        std::fs::create_dir_all(&out).map_err(io)?;
        let mut metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(out.join("metrics.jsonl"))
            .map_err(io)?;
        let t = self.cfg.train.clone();
        let mut window = Instant::now();
        let mut last = None;
        while self.step < t.steps {
            let losses = self.train_step();
            if self.step.is_multiple_of(t.log_every) || self.step == t.steps {
                let rate = t.log_every.min(self.step) as f64 / window.elapsed().as_secs_f64();
                window = Instant::now();
                let line = serde_json::json!({
                    "step": losses.step, "loss": losses.loss, "diffusion_mse": losses.diffusion_mse,
                    "diffusion_vb": losses.diffusion_vb, "inverse_dynamics": losses.inverse_dynamics,
                    "lr": t.adam.lr, "steps_per_s": rate,
                });
                writeln!(metrics, "{line}").map_err(io)?;
            }
            if self.step.is_multiple_of(t.checkpoint_every) || self.step == t.steps {
                last = Some(self.save_checkpoint()?);
            }
            progress(&losses);
        }
        match last {
            Some(dir) => Ok(dir),
            None => self.save_checkpoint(),
        }
    }

    /// Writes a checkpoint of the current step under `run.out/checkpoints/` and returns its folder.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let (opt_tensors, opt_steps) = self.opt.state();
        checkpoint::write(
            &self.cfg.run.out.join("checkpoints"),
            checkpoint::Contents {
                step: self.step,
                config: &self.cfg,
                dit: &self.dit_cfg,
                inverse_dynamics: &self.inv_cfg,
                state_normalizer: &self.data.state_normalizer,
                action_normalizer: &self.data.action_normalizer,
                dataset_sha256: &self.data.sha256,
                model: &self.model.vs,
                ema: &self.ema.vs,
                optimizer: &opt_tensors,
                optimizer_steps: opt_steps,
            },
        )
    }
}

/// libtorch's seed for update `n` of a run seeded `seed` (SplitMix64 of the pair).
fn step_seed(seed: u64, n: u64) -> i64 {
    let mut z = seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 1) as i64
}

/// Loads the EMA networks of a checkpoint for sampling, with its manifest.
pub fn load_for_sampling(dir: &Path, device: Device) -> Result<(FlatModel, Manifest)> {
    let manifest = checkpoint::read_manifest(dir)?;
    let model = FlatModel::new(device, &manifest.dit, &manifest.inverse_dynamics)?;
    checkpoint::load_into(&model.vs, &dir.join(checkpoint::EMA_FILE), &manifest, dir)?;
    Ok((model, manifest))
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
    model: &FlatModel,
    manifest: &Manifest,
    start: &[f32],
    goal: &[f32],
    count: i64,
    sampler: &crate::diffusion::SamplerConfig,
    seed: u64,
) -> Result<Vec<f32>> {
    let s = manifest.dit.x_dim as usize;
    let h = manifest.config.data.horizon;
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
    let device = model.vs.device();
    let norm = &manifest.state_normalizer;
    let mut start_n = start.to_vec();
    let mut goal_n: Vec<f32> = goal.iter().copied().chain(std::iter::repeat(0.0)).take(s).collect();
    norm.normalize(&mut start_n);
    norm.normalize(&mut goal_n);
    let row =
        |v: &[f32]| Tensor::from_slice(v).view([1, s as i64]).repeat([count, 1]).to_device(device);
    let mut inpaint = Inpaint::none([count, h, s as i64]).to_device(device);
    if manifest.config.data.inpaint_first {
        inpaint = inpaint.fix_position(0, &row(&start_n));
    }
    if manifest.config.data.inpaint_last {
        inpaint = inpaint.fix_position(h - 1, &row(&goal_n));
    }
    tch::manual_seed(step_seed(seed, u64::MAX));
    let schedule = Schedule::cosine(manifest.config.diffusion.steps);
    let x = crate::diffusion::sample(
        &model.diffuser,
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
