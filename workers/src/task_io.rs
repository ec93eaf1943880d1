//! How worker tasks write their resolved config, read their inputs and publish their
//! checkpoints: the dataset input (its sha256 checked), checkpoints fetched from the agent that
//! wrote them, checkpoint announcements, and extraction stages as task progress.

use std::path::{Path, PathBuf};

use hdmi_shared::D4rlDataset;
use hdmi_shared::agent::TaskContext;
use hdmi_shared::runtime::Assignment;
use hdmi_shared::task::{DatasetSummary, TaskError, names};

use crate::hierarchy::extract::Progress;
use crate::train::checkpoint;

/// The task's dataset input, read and checked against the sha256 its task recorded.
/// Writes a task's resolved config, `out/config.json`, before it runs (creating `out`).
pub(crate) fn write_resolved_config(
    out: &Path,
    config: &impl serde::Serialize,
) -> Result<(), TaskError> {
    std::fs::create_dir_all(out).map_err(TaskError::io(out))?;
    let resolved = serde_json::to_string_pretty(config).map_err(TaskError::failed)?;
    let file = out.join("config.json");
    hdmi_shared::fs::write_atomic(&file, resolved.as_bytes()).map_err(TaskError::io(&file))
}

pub(crate) fn dataset(task: &Assignment) -> Result<(D4rlDataset, DatasetSummary), TaskError> {
    let d: DatasetSummary = task.input_summary(names::DATASET)?;
    let data = D4rlDataset::read_hdf5(&d.path)?;
    let actual = hdmi_shared::fs::file_sha256(&d.path).map_err(TaskError::io(&d.path))?;
    if actual != d.sha256 {
        return Err(TaskError::Failed(format!(
            "{} has sha256 {actual}, but the dataset task recorded {}: it changed on disk",
            d.path.display(),
            d.sha256
        )));
    }
    Ok((data, d))
}

/// Reports extraction stages as task progress.
pub(crate) struct StageProgress<'a> {
    pub ctx: &'a TaskContext,
    pub stage: String,
    pub total: u64,
}

impl Progress for StageProgress<'_> {
    fn stage(&mut self, name: &str, total: u64) {
        self.stage = name.to_owned();
        self.total = total;
        self.ctx.progress(0.0, total as f64, name);
    }
    fn advance(&mut self, done: u64) {
        self.ctx.progress(done as f64, self.total as f64, &self.stage);
    }
}

/// One checkpoint of a task rather than its latest: its folder (relative to the task's), step
/// and manifest sha256.
#[derive(Clone, Copy)]
pub(crate) struct Pin<'a> {
    pub path: &'a Path,
    pub step: u64,
    pub sha256: &'a str,
}

/// Fetches task `source`'s latest checkpoint, or the `pin`ned one, into `parent` through the
/// checkpoint exchange (every file's sha256 checked). A task served from the artifact cache may
/// have been written by a process that is gone (an earlier run): then its folder `source_out` is
/// read, when this host can see it (the loader still checks every file against the checkpoint's
/// manifest, and a pinned manifest is checked against its sha256).
pub(crate) fn fetch_checkpoint_of(
    ctx: &TaskContext,
    source: u64,
    source_out: &Path,
    pin: Option<Pin<'_>>,
    parent: &Path,
    label: &str,
) -> Result<PathBuf, TaskError> {
    use hdmi_shared::exchange::{fetch_checkpoint, locate_checkpoint};
    use hdmi_shared::transport::Route;
    use std::time::Duration;
    let (bus, rt) = ctx.bus();
    std::fs::create_dir_all(parent).map_err(TaskError::io(parent))?;
    let got = rt.block_on(async {
        // The coordinator names the agent serving the task's checkpoints (with its latest).
        let mut loc =
            locate_checkpoint(bus, &ctx.identity(), source, Duration::from_secs(5)).await?;
        if let Some(p) = pin {
            loc.dir = source_out.join(p.path);
            loc.step = p.step;
            loc.manifest_sha256 = p.sha256.to_owned();
        }
        fetch_checkpoint(bus, &loc, parent, Duration::from_secs(60)).await
    });
    let cached = || match pin {
        None => checkpoint::latest(source_out),
        Some(p) => {
            let dir = source_out.join(p.path);
            let sha = hdmi_shared::fs::file_sha256(&dir.join(checkpoint::MANIFEST_FILE)).ok()?;
            (sha == p.sha256).then_some(dir)
        }
    };
    match got {
        Ok(got) => {
            let route = if got.route == Route::SharedMemory { "iceoryx2" } else { "zenoh" };
            ctx.log(format!(
                "{label}: step {} fetched over {route}, {} files verified",
                got.step,
                got.files.len()
            ));
            Ok(got.dir)
        }
        Err(e) => match cached() {
            Some(dir) => {
                ctx.log(format!("{label}: {e}; reading the cached {}", dir.display()));
                Ok(dir)
            }
            None => Err(TaskError::Failed(format!(
                "fetching the checkpoint of {label} (task {source}): {e}"
            ))),
        },
    }
}

/// Tells the coordinator about a checkpoint: its folder (relative to the task's) and the sha256 of
/// its manifest, which holds the sha256 of every file in it.
pub(crate) fn announce_checkpoint(ctx: &TaskContext, out: &Path, dir: &Path, step: u64) {
    let manifest = dir.join(checkpoint::MANIFEST_FILE);
    if let Ok(sha) = hdmi_shared::fs::file_sha256(&manifest) {
        let rel = dir.strip_prefix(out).unwrap_or(dir);
        ctx.checkpoint(step, &rel.to_string_lossy(), &sha);
    }
}
