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
use serde_json::Value;
use tch::{Tensor, nn};

use hdmi_shared::fs::Staging;

use super::data::file_sha256;
use super::learner::Learner;
use crate::error::{Error, Result};

/// The live weights.
pub const MODEL_FILE: &str = "model.safetensors";
/// The EMA weights.
pub const EMA_FILE: &str = "ema.safetensors";
/// Adam's moments.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The manifest format this code writes and reads. Format 3 dropped the run's place
/// (`run.out`, `run.threads`, `data.path`) from the config; a format-2 manifest is read with
/// those fields taken out ([`read_manifest`]).
pub const FORMAT: u32 = 3;

/// The oldest manifest format this code reads.
const OLDEST_FORMAT: u32 = 2;

/// Settings a resumed run may change: its device, how long it runs, and how often it reports.
pub const RESUMABLE_CHANGES: &[&str] =
    &["run.device", "train.steps", "train.log_every", "train.checkpoint_every"];

/// What `manifest.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: u32,
    /// The learner's kind ([`Learner::KIND`]).
    pub kind: String,
    /// Updates done.
    pub step: u64,
    /// The run's resolved config.
    pub config: Value,
    /// The networks' record ([`Learner::Meta`]): sizes and normalizers.
    pub model: Value,
    /// sha256 of the training data.
    pub dataset_sha256: String,
    /// Adam's step count.
    pub optimizer_steps: i64,
    /// sha256 of each tensor file, by file name.
    pub files: BTreeMap<String, String>,
}

/// Everything a checkpoint is made of.
pub struct Contents<'a, L: Learner> {
    /// Updates done.
    pub step: u64,
    /// The run's config.
    pub config: &'a L::Config,
    /// The networks' record.
    pub meta: &'a L::Meta,
    /// sha256 of the training data.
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
pub fn write<L: Learner>(root: &Path, c: Contents<L>) -> Result<PathBuf> {
    std::fs::create_dir_all(root).map_err(io(root))?;
    let name = format!("step-{:09}", c.step);
    let dir = root.join(&name);
    let staging = Staging::new(root.join(format!(".tmp-{name}-{}", std::process::id())));
    let tmp = staging.path();
    std::fs::create_dir_all(tmp).map_err(io(tmp))?;
    c.model.save(tmp.join(MODEL_FILE))?;
    c.ema.save(tmp.join(EMA_FILE))?;
    Tensor::write_safetensors(c.optimizer, tmp.join(OPTIMIZER_FILE))?;
    let mut files = BTreeMap::new();
    for f in [MODEL_FILE, EMA_FILE, OPTIMIZER_FILE] {
        let path = tmp.join(f);
        files.insert(f.to_owned(), file_sha256(&path).map_err(io(&path))?);
    }
    let to_json = |e: serde_json::Error| corrupt(tmp, &e.to_string());
    let manifest = Manifest {
        format: FORMAT,
        kind: L::KIND.to_owned(),
        step: c.step,
        config: serde_json::to_value(c.config).map_err(to_json)?,
        model: serde_json::to_value(c.meta).map_err(to_json)?,
        dataset_sha256: c.dataset_sha256.to_owned(),
        optimizer_steps: c.optimizer_steps,
        files,
    };
    let text = serde_json::to_string_pretty(&manifest).map_err(to_json)?;
    std::fs::write(tmp.join(MANIFEST_FILE), text + "\n").map_err(io(tmp))?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    staging.commit(&dir).map_err(io(&dir))?;
    Ok(dir)
}

/// A run folder's checkpoints (`run/checkpoints/step-*`), oldest first.
fn checkpoints(run: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(run.join("checkpoints")) else {
        return Vec::new();
    };
    let mut all: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step-")))
        .collect();
    all.sort();
    all
}

/// The newest checkpoint under a run folder (`run/checkpoints/step-*`), if any.
pub fn latest(run: &Path) -> Option<PathBuf> {
    checkpoints(run).pop()
}

/// The newest checkpoint under a run folder that is whole: its manifest reads and every file it
/// lists matches its sha256. A newer one that is not (a bad disk, a file cut short) is moved aside
/// as `checkpoints/corrupt-step-N`, kept and logged, so that a retry resumes from the previous good
/// checkpoint instead of failing on the same bad one at every attempt.
pub fn latest_intact(run: &Path) -> Option<PathBuf> {
    let mut all = checkpoints(run);
    while let Some(dir) = all.pop() {
        match verify(&dir) {
            Ok(_) => return Some(dir),
            Err(e) => set_aside(&dir, &e),
        }
    }
    None
}

/// Reads `dir`'s manifest and checks every file it lists against its sha256.
pub fn verify(dir: &Path) -> Result<Manifest> {
    let m = read_manifest(dir)?;
    for (name, expected) in &m.files {
        check_sha256(&dir.join(name), expected, dir)?;
    }
    Ok(m)
}

/// Fails unless the file at `path` (in checkpoint `dir`) has sha256 `expected`.
fn check_sha256(path: &Path, expected: &str, dir: &Path) -> Result<()> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let actual =
        file_sha256(path).map_err(|e| corrupt(dir, &format!("cannot read {name}: {e}")))?;
    if actual != expected {
        return Err(corrupt(
            dir,
            &format!("{name} has sha256 {actual}, the manifest says {expected}"),
        ));
    }
    Ok(())
}

/// Renames a corrupt checkpoint out of [`latest`]'s sight, beside the good ones.
fn set_aside(dir: &Path, problem: &Error) {
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("step");
    let parent = dir.parent().unwrap_or(dir);
    let free = (0..)
        .map(|i| match i {
            0 => parent.join(format!("corrupt-{name}")),
            i => parent.join(format!("corrupt-{name}-{i}")),
        })
        .find(|p| !p.exists())
        .unwrap_or_else(|| parent.join(format!("corrupt-{name}")));
    match std::fs::rename(dir, &free) {
        Ok(()) => tracing::warn!(
            "{problem}; moved it to {} and resuming from an older checkpoint",
            free.display()
        ),
        Err(e) => tracing::warn!(
            "{problem}; could not move it aside ({e}), resuming from an older checkpoint"
        ),
    }
}

/// Reads and parses `dir/manifest.json`, upgraded to [`FORMAT`].
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| corrupt(dir, &format!("cannot read {MANIFEST_FILE}: {e}")))?;
    let mut m: Manifest =
        serde_json::from_str(&text).map_err(|e| corrupt(dir, &format!("{MANIFEST_FILE}: {e}")))?;
    if !(OLDEST_FORMAT..=FORMAT).contains(&m.format) {
        return Err(corrupt(
            dir,
            &format!("manifest format {} (this hdmi reads {OLDEST_FORMAT} to {FORMAT})", m.format),
        ));
    }
    if m.format == 2 {
        for (section, key) in crate::train::config::PLACE_FIELDS {
            if let Some(Value::Object(t)) = m.config.get_mut(section) {
                t.remove(key);
            }
        }
        m.format = FORMAT;
    }
    Ok(m)
}

/// The manifest's config and networks' record, typed; fails unless it is a checkpoint of `L`.
pub fn typed<L: Learner>(m: &Manifest, dir: &Path) -> Result<(L::Config, L::Meta)> {
    if m.kind != L::KIND {
        return Err(corrupt(
            dir,
            &format!("it is a `{}` checkpoint, not a `{}` one", m.kind, L::KIND),
        ));
    }
    let config = serde_json::from_value(m.config.clone())
        .map_err(|e| corrupt(dir, &format!("{MANIFEST_FILE}: config: {e}")))?;
    let meta = serde_json::from_value(m.model.clone())
        .map_err(|e| corrupt(dir, &format!("{MANIFEST_FILE}: model: {e}")))?;
    Ok((config, meta))
}

/// Settings a run warm-started from another run's checkpoint may change (PBT's explore step):
/// where it runs and the whole optimization loop (learning rate, batch, EMA, steps).
pub const WARM_START_CHANGES: &[&str] = &["run", "train"];

/// Fails unless the checkpoint was made by this kind of learner, with these networks, this config
/// (except the dotted paths in `may_differ`: [`RESUMABLE_CHANGES`] or [`WARM_START_CHANGES`]) and
/// this dataset; the error names the first difference.
pub fn check_compatible<L: Learner>(
    m: &Manifest,
    config: &L::Config,
    meta: &L::Meta,
    dataset_sha256: &str,
    dir: &Path,
    may_differ: &[&str],
) -> Result<()> {
    let (_, theirs) = typed::<L>(m, dir)?;
    if &theirs != meta {
        return Err(corrupt(
            dir,
            &format!("it was made with a different model ({theirs:?} vs {meta:?})"),
        ));
    }
    let ours = serde_json::to_value(config).map_err(|e| corrupt(dir, &e.to_string()))?;
    if let Some(path) = first_difference(&m.config, &ours, "", may_differ) {
        return Err(corrupt(
            dir,
            &format!("it was made with a different `{path}` than this run's config"),
        ));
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

/// The dotted path of the first field where two configs differ, ignoring `may_differ`.
fn first_difference(a: &Value, b: &Value, path: &str, may_differ: &[&str]) -> Option<String> {
    if may_differ.contains(&path) {
        return None;
    }
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            keys.into_iter().find_map(|k| {
                let sub = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                first_difference(
                    x.get(k).unwrap_or(&Value::Null),
                    y.get(k).unwrap_or(&Value::Null),
                    &sub,
                    may_differ,
                )
            })
        }
        _ if a == b => None,
        _ => Some(path.to_owned()),
    }
}

/// Reads a tensor file after checking its sha256 against the manifest.
pub fn read_verified(path: &Path, m: &Manifest, dir: &Path) -> Result<Vec<(String, Tensor)>> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let expected =
        m.files.get(name).ok_or_else(|| corrupt(dir, &format!("the manifest lists no {name}")))?;
    check_sha256(path, expected, dir)?;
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
