//! The one trainer of every learned component (the flat model, the distance critic, HDMI's
//! three levels): a [`Learner`] says what its networks are and what one
//! micro-batch's loss is; the [`Trainer`] owns the live and EMA copies of the networks, [`Adam`],
//! gradient accumulation, the EMA rule, JSONL metrics, checkpoints and exact resume.
//!
//! The EMA copy is what inference uses. For the diffusers it is Diffuser's EMA (decay 0.995, a
//! copy before step 2000, updated every 10 steps); for the critic it is the target network
//! (SoRB's soft update, Table 7's target update rate 0.95), which its TD targets read.
//!
//! Reproducibility: update `n` seeds libtorch with a hash of (seed, n) and draws its batch from
//! ChaCha8 on stream `n`, so a run is a pure function of its config on CPU with a fixed thread count,
//! and a run resumed from a checkpoint computes exactly the losses of the uninterrupted run.
//! libtorch's generator is global to the process: two trainers stepping in one process at once
//! would interleave their draws, so a worker runs one training shard per process.

use std::fmt::Debug;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, nn};

use super::checkpoint::{self, Manifest};
use super::config::{Place, TrainerConfig};
use super::learner::Learner;
use crate::error::{Error, Result};
use crate::optim::Adam;

/// The metrics of one update.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepLosses {
    /// The update's number (1-based).
    pub step: u64,
    /// Everything back-propagated.
    pub loss: f64,
    /// The learner's named parts, averaged over micro-batches.
    pub parts: Vec<(&'static str, f64)>,
}

impl StepLosses {
    /// The part called `name`, if the learner reports it.
    pub fn part(&self, name: &str) -> Option<f64> {
        self.parts.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }
}

/// One copy of the networks with the store holding their variables.
pub struct Copy<N> {
    /// The variables.
    pub vs: nn::VarStore,
    /// The networks.
    pub nets: N,
}

impl<N> Copy<N> {
    fn new<L: Learner<Nets = N>>(meta: &L::Meta, device: Device) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let nets = L::build(meta, &vs)?;
        Ok(Self { vs, nets })
    }
}

/// A training run in progress.
pub struct Trainer<L: Learner> {
    learner: L,
    device: Device,
    meta: L::Meta,
    live: Copy<L::Nets>,
    ema: Copy<L::Nets>,
    opt: Adam,
    step: u64,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// The run folder: metrics and checkpoints.
    out: PathBuf,
}

impl<L: Learner> Trainer<L> {
    /// A fresh run of `learner` in `place` (its folder and threads; the learner has read the
    /// data already).
    pub fn new(learner: L, place: &Place) -> Result<Self> {
        let run = learner.config().run();
        run.validate()?;
        place.validate()?;
        learner.config().train().validate()?;
        let device = crate::open_device(&run.device)?;
        crate::set_threads(place.threads);
        tch::manual_seed(step_seed(run.seed, 0));
        let meta = learner.meta();
        let live = Copy::new::<L>(&meta, device)?;
        let mut ema = Copy::new::<L>(&meta, device)?;
        ema.vs.copy(&live.vs)?;
        let opt =
            Adam::new(&live.vs, learner.config().train().adam, |name| learner.learning_rate(name));
        let out = place.out.clone();
        Ok(Self { learner, device, meta, live, ema, opt, step: 0, stop: None, out })
    }

    /// Continues the run saved in checkpoint `dir`: weights, EMA, optimizer state and step. Fails,
    /// naming what differs, if the checkpoint is corrupt or belongs to another config or dataset.
    pub fn resume(learner: L, place: &Place, dir: &Path) -> Result<Self> {
        Self::load(learner, place, dir, checkpoint::RESUMABLE_CHANGES)
    }

    /// Starts from another run's checkpoint `dir` (PBT's exploit step): its weights, EMA,
    /// optimizer state and step, trained on under this run's own loop settings (learning rate,
    /// batch, EMA, steps). The networks and the dataset must be the same.
    pub fn warm_start(learner: L, place: &Place, dir: &Path) -> Result<Self> {
        Self::load(learner, place, dir, checkpoint::WARM_START_CHANGES)
    }

    fn load(learner: L, place: &Place, dir: &Path, may_differ: &[&str]) -> Result<Self> {
        let mut t = Self::new(learner, place)?;
        let manifest = checkpoint::read_manifest(dir)?;
        checkpoint::check_compatible::<L>(
            &manifest,
            t.learner.config(),
            &t.meta,
            t.learner.dataset_sha256(),
            dir,
            may_differ,
        )?;
        checkpoint::load_into(&t.live.vs, &dir.join(checkpoint::MODEL_FILE), &manifest, dir)?;
        checkpoint::load_into(&t.ema.vs, &dir.join(checkpoint::EMA_FILE), &manifest, dir)?;
        let opt_state =
            checkpoint::read_verified(&dir.join(checkpoint::OPTIMIZER_FILE), &manifest, dir)?;
        t.opt
            .load_state(&opt_state, manifest.optimizer_steps)
            .map_err(|e| checkpoint::corrupt(dir, &e.to_string()))?;
        t.step = manifest.step;
        Ok(t)
    }

    /// Updates done so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The learner (config and data).
    pub fn learner(&self) -> &L {
        &self.learner
    }

    /// The EMA networks (what inference uses).
    pub fn ema(&self) -> &Copy<L::Nets> {
        &self.ema
    }

    /// The live networks.
    pub fn live(&self) -> &Copy<L::Nets> {
        &self.live
    }

    /// One update: `grad_accum` micro-batches, Adam, EMA.
    pub fn train_step(&mut self) -> StepLosses {
        self.step += 1;
        let n = self.step;
        let seed = self.learner.config().run().seed;
        tch::manual_seed(step_seed(seed, n));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(n);
        let accum = f64::from(self.learner.config().train().grad_accum);
        let mut total = 0.0;
        let mut parts: Vec<(&'static str, f64)> = Vec::new();
        self.opt.zero_grad();
        for _ in 0..self.learner.config().train().grad_accum {
            let loss = self.learner.loss(&self.live.nets, &self.ema.nets, &mut rng, self.device);
            (&loss.total / accum).backward();
            total += loss.total.double_value(&[]) / accum;
            for (name, value) in &loss.parts {
                let v = value.double_value(&[]) / accum;
                match parts.iter_mut().find(|(n, _)| n == name) {
                    Some((_, sum)) => *sum += v,
                    None => parts.push((name, v)),
                }
            }
        }
        self.opt.step();
        self.update_ema();
        StepLosses { step: n, loss: total, parts }
    }

    /// The loss of the live networks on `grad_accum` micro-batches, without an update: what a
    /// warm-started run reports at the step it starts from. Training's random streams are not
    /// disturbed (each update reseeds its own).
    pub fn current_loss(&self) -> f64 {
        let seed = self.learner.config().run().seed;
        tch::manual_seed(step_seed(seed, u64::MAX - self.step));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(u64::MAX - self.step);
        let accum = self.learner.config().train().grad_accum;
        tch::no_grad(|| {
            (0..accum)
                .map(|_| {
                    let loss =
                        self.learner.loss(&self.live.nets, &self.ema.nets, &mut rng, self.device);
                    loss.total.double_value(&[])
                })
                .sum::<f64>()
                / f64::from(accum)
        })
    }

    /// Every `ema_every` updates: a copy before `ema_start`, else a blend with `ema_decay`.
    fn update_ema(&mut self) {
        let t = self.learner.config().train();
        if !self.step.is_multiple_of(t.ema_every) {
            return;
        }
        if self.step < t.ema_start {
            let _ = self.ema.vs.copy(&self.live.vs);
            return;
        }
        let live = self.live.vs.variables();
        tch::no_grad(|| {
            for (name, mut e) in self.ema.vs.variables() {
                if let Some(p) = live.get(&name) {
                    let _ = e.lerp_(p, 1.0 - t.ema_decay);
                }
            }
        });
    }

    /// Makes [`Trainer::run`] stop (after writing a checkpoint) once `flag` is set: a cancelled
    /// task ends cleanly and a later attempt resumes from there.
    pub fn stop_when(&mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.stop = Some(flag);
    }

    /// Trains to `train.steps`, writing metrics and checkpoints under the run folder and calling
    /// `progress` after every update. Returns the last checkpoint's folder.
    pub fn run(&mut self, mut progress: impl FnMut(&StepLosses)) -> Result<PathBuf> {
        let out = self.out.clone();
        let io = |e: std::io::Error| Error::Io { path: out.clone(), reason: e.to_string() };
        std::fs::create_dir_all(&out).map_err(io)?;
        let mut metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(out.join("metrics.jsonl"))
            .map_err(io)?;
        let t = self.learner.config().train();
        let mut window = Instant::now();
        let mut last = None;
        while self.step < t.steps {
            if self.stop.as_ref().is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed)) {
                self.save_checkpoint()?;
                return Err(Error::Stopped { step: self.step });
            }
            let losses = self.train_step();
            if self.step.is_multiple_of(t.log_every) || self.step == t.steps {
                let rate = t.log_every.min(self.step) as f64 / window.elapsed().as_secs_f64();
                window = Instant::now();
                let mut line = serde_json::Map::new();
                line.insert("step".into(), losses.step.into());
                line.insert("loss".into(), losses.loss.into());
                for (name, v) in &losses.parts {
                    line.insert((*name).into(), (*v).into());
                }
                line.insert("lr".into(), t.adam.lr.into());
                line.insert("steps_per_s".into(), rate.into());
                writeln!(metrics, "{}", serde_json::Value::Object(line)).map_err(io)?;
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

    /// Writes a checkpoint of the current step under the run folder's `checkpoints/` and returns
    /// its folder.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let (opt_tensors, opt_steps) = self.opt.state();
        checkpoint::write::<L>(
            &self.out.join("checkpoints"),
            checkpoint::Contents {
                step: self.step,
                config: self.learner.config(),
                meta: &self.meta,
                dataset_sha256: self.learner.dataset_sha256(),
                model: &self.live.vs,
                ema: &self.ema.vs,
                optimizer: &opt_tensors,
                optimizer_steps: opt_steps,
            },
        )
    }
}

/// libtorch's seed for update `n` of a run seeded `seed` (SplitMix64 of the pair).
pub fn step_seed(seed: u64, n: u64) -> i64 {
    let mut z = seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 1) as i64
}

/// A checkpoint's EMA networks loaded for inference, with what its manifest says.
pub struct Loaded<L: Learner> {
    /// The EMA networks.
    pub model: Copy<L::Nets>,
    /// The manifest.
    pub manifest: Manifest,
    /// The run's config.
    pub config: L::Config,
    /// The networks' record.
    pub meta: L::Meta,
}

/// Loads the EMA networks of a checkpoint of kind `L::KIND` onto `device` (`None`: the device
/// the checkpoint was trained on).
pub fn load_ema<L: Learner>(dir: &Path, device: Option<Device>) -> Result<Loaded<L>> {
    let (manifest, config, meta, device) = open_checkpoint::<L>(dir, device)?;
    let model = Copy::new::<L>(&meta, device)?;
    checkpoint::load_into(&model.vs, &dir.join(checkpoint::EMA_FILE), &manifest, dir)?;
    Ok(Loaded { model, manifest, config, meta })
}

/// A checkpoint's networks as its trainer started them, untrained: built with libtorch seeded as
/// [`Trainer::new`] seeds it (the networks of step 0), with the checkpoint's manifest, config and
/// meta (its normalizers, from the data). The seed is libtorch's global one: no other network
/// may be built in the process at the same time.
pub fn load_initial<L: Learner>(dir: &Path, device: Option<Device>) -> Result<Loaded<L>> {
    let (manifest, config, meta, device) = open_checkpoint::<L>(dir, device)?;
    tch::manual_seed(step_seed(config.run().seed, 0));
    let model = Copy::new::<L>(&meta, device)?;
    Ok(Loaded { model, manifest, config, meta })
}

/// A checkpoint's manifest, config and meta, and the device to load it on.
fn open_checkpoint<L: Learner>(
    dir: &Path,
    device: Option<Device>,
) -> Result<(Manifest, L::Config, L::Meta, Device)> {
    let manifest = checkpoint::read_manifest(dir)?;
    let (config, meta) = checkpoint::typed::<L>(&manifest, dir)?;
    let device = match device {
        Some(d) => d,
        None => crate::open_device(&config.run().device)?,
    };
    Ok((manifest, config, meta, device))
}
