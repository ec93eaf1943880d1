//! Checkpoints: a folder `step-NNNNNNNNN/` holding `model.safetensors`, `ema.safetensors`,
//! `optimizer.safetensors` (Adam's moments) and `manifest.json` (configs, step, normalizers, dataset
//! hash, and the sha256 of every tensor file). A checkpoint is written into a temporary folder and
//! renamed into place, so a crash never leaves a half-written one under its final name.
//!
//! Loading verifies every file's sha256 against the manifest, every tensor's name and shape against
//! the model, and the manifest's configs and dataset hash against the run's, and says which failed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Tensor, nn};

use super::config::TrainConfig;
use super::data::file_sha256;
use crate::error::{Error, Result};
use crate::models::{DitConfig, InverseDynamicsConfig};
use crate::normalizer::Normalizer;

/// The live weights.
pub const MODEL_FILE: &str = "model.safetensors";
/// The EMA weights.
pub const EMA_FILE: &str = "ema.safetensors";
/// Adam's moments.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The manifest format this code writes and reads.
pub const FORMAT: u32 = 1;

/// What `manifest.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: u32,
    /// Updates done.
    pub step: u64,
    /// The run's resolved config.
    pub config: TrainConfig,
    /// The noise model's sizes.
    pub dit: DitConfig,
    /// The inverse dynamics' sizes.
    pub inverse_dynamics: InverseDynamicsConfig,
    /// State normalizer fitted on the dataset.
    pub state_normalizer: Normalizer,
    /// Action normalizer fitted on the dataset.
    pub action_normalizer: Normalizer,
    /// sha256 of the dataset file.
    pub dataset_sha256: String,
    /// Adam's step count.
    pub optimizer_steps: i64,
    /// sha256 of each tensor file, by file name.
    pub files: BTreeMap<String, String>,
}

/// Everything a checkpoint is made of.
pub struct Contents<'a> {
    /// Updates done.
    pub step: u64,
    /// The run's config.
    pub config: &'a TrainConfig,
    /// The noise model's sizes.
    pub dit: &'a DitConfig,
    /// The inverse dynamics' sizes.
    pub inverse_dynamics: &'a InverseDynamicsConfig,
    /// State normalizer.
    pub state_normalizer: &'a Normalizer,
    /// Action normalizer.
    pub action_normalizer: &'a Normalizer,
    /// sha256 of the dataset file.
    pub dataset_sha256: &'a str,
    /// Live weights.
    pub model: &'a nn::VarStore,
    /// EMA weights.
    pub ema: &'a nn::VarStore,
    /// Adam's moments.
    pub optimizer: &'a [(String, Tensor)],
    /// Adam's step count.
    pub optimizer_steps: i64,
}

/// An [`Error::Checkpoint`] for `dir`.
pub fn corrupt(dir: &Path, problem: &str) -> Error {
    Error::Checkpoint { dir: dir.to_owned(), problem: problem.to_owned() }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io { path: path.to_owned(), reason: e.to_string() }
}

/// Writes `c` as `root/step-NNNNNNNNN/` and returns that folder.
pub fn write(root: &Path, c: Contents) -> Result<PathBuf> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let name = format!("step-{:09}", c.step);
    let dir = root.join(&name);
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    c.model.save(tmp.join(MODEL_FILE))?;
    c.ema.save(tmp.join(EMA_FILE))?;
    Tensor::write_safetensors(c.optimizer, tmp.join(OPTIMIZER_FILE))?;
    let mut files = BTreeMap::new();
    for f in [MODEL_FILE, EMA_FILE, OPTIMIZER_FILE] {
        let path = tmp.join(f);
        files.insert(f.to_owned(), file_sha256(&path).map_err(io(&path))?);
    }
    let manifest = Manifest {
        format: FORMAT,
        step: c.step,
        config: c.config.clone(),
        dit: c.dit.clone(),
        inverse_dynamics: c.inverse_dynamics.clone(),
        state_normalizer: c.state_normalizer.clone(),
        action_normalizer: c.action_normalizer.clone(),
        dataset_sha256: c.dataset_sha256.to_owned(),
        optimizer_steps: c.optimizer_steps,
        files,
    };
    let text =
        serde_json::to_string_pretty(&manifest).map_err(|e| corrupt(&tmp, &e.to_string()))?;
    std::fs::write(tmp.join(MANIFEST_FILE), text + "\n").map_err(io(&tmp))?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    std::fs::rename(&tmp, &dir).map_err(io(&dir))?;
    Ok(dir)
}

/// The newest checkpoint under a run folder (`run/checkpoints/step-*`), if any.
pub fn latest(run: &Path) -> Option<PathBuf> {
    let entries = std::fs::read_dir(run.join("checkpoints")).ok()?;
    entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step-")))
        .max()
}

/// Reads and parses `dir/manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| corrupt(dir, &format!("cannot read {MANIFEST_FILE}: {e}")))?;
    let m: Manifest =
        serde_json::from_str(&text).map_err(|e| corrupt(dir, &format!("{MANIFEST_FILE}: {e}")))?;
    if m.format != FORMAT {
        return Err(corrupt(
            dir,
            &format!("manifest format {} (this hdmi reads {FORMAT})", m.format),
        ));
    }
    Ok(m)
}

/// Fails unless the checkpoint was made by this config (the loop's length and logging may change),
/// these model sizes and this dataset.
pub fn check_compatible(
    m: &Manifest,
    cfg: &TrainConfig,
    dit: &DitConfig,
    inv: &InverseDynamicsConfig,
    dataset_sha256: &str,
    dir: &Path,
) -> Result<()> {
    let differs = |what: &str| {
        Err(corrupt(dir, &format!("it was made with a different {what} than this run's config")))
    };
    if &m.dit != dit {
        return differs(&format!("model ({:?} vs {:?})", m.dit, dit));
    }
    if &m.inverse_dynamics != inv {
        return differs("inverse dynamics");
    }
    if m.config.run.seed != cfg.run.seed {
        return differs("run.seed");
    }
    if m.config.data != cfg.data {
        return differs("[data] section");
    }
    if m.config.diffusion != cfg.diffusion {
        return differs("[diffusion] section");
    }
    let (a, b) = (&m.config.train, &cfg.train);
    if (a.batch_size, a.grad_accum, a.adam, a.ema_decay, a.ema_start, a.ema_every)
        != (b.batch_size, b.grad_accum, b.adam, b.ema_decay, b.ema_start, b.ema_every)
    {
        return differs("[train] optimization setting");
    }
    if m.dataset_sha256 != dataset_sha256 {
        return Err(corrupt(
            dir,
            &format!(
                "dataset sha256 {} does not match the run's dataset ({dataset_sha256})",
                m.dataset_sha256
            ),
        ));
    }
    Ok(())
}

/// Reads a tensor file after checking its sha256 against the manifest.
pub fn read_verified(path: &Path, m: &Manifest, dir: &Path) -> Result<Vec<(String, Tensor)>> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let expected =
        m.files.get(name).ok_or_else(|| corrupt(dir, &format!("the manifest lists no {name}")))?;
    let actual =
        file_sha256(path).map_err(|e| corrupt(dir, &format!("cannot read {name}: {e}")))?;
    if &actual != expected {
        return Err(corrupt(
            dir,
            &format!("{name} has sha256 {actual}, the manifest says {expected}"),
        ));
    }
    Tensor::read_safetensors(path).map_err(|e| corrupt(dir, &format!("{name}: {e}")))
}

/// Copies a verified tensor file into `vs`, checking that every variable is there with its shape
/// and that the file holds nothing else.
pub fn load_into(vs: &nn::VarStore, path: &Path, m: &Manifest, dir: &Path) -> Result<()> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
    let tensors: BTreeMap<String, Tensor> = read_verified(path, m, dir)?.into_iter().collect();
    let mut vars = vs.variables();
    for (key, t) in &tensors {
        let Some(var) = vars.get_mut(key) else {
            return Err(corrupt(
                dir,
                &format!("{name} holds `{key}`, which the model does not have"),
            ));
        };
        if var.size() != t.size() {
            return Err(corrupt(
                dir,
                &format!(
                    "{name}: `{key}` has shape {:?}, the model's is {:?}",
                    t.size(),
                    var.size()
                ),
            ));
        }
        tch::no_grad(|| var.copy_(t));
    }
    if let Some(missing) = vars.keys().find(|k| !tensors.contains_key(*k)) {
        return Err(corrupt(dir, &format!("{name} has no `{missing}`")));
    }
    Ok(())
}
