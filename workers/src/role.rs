//! The worker role (`hdmi worker`): the task kinds a worker runs, each a thin wrapper over the
//! capability it names, reading its inputs from the output folders of the tasks it depends on.
//!
//! | kind | inputs | output folder |
//! |---|---|---|
//! | `cluster` | `dataset` | `clusters.json` ([`extract::cluster_stage`]) |
//! | `critic` | `dataset` | the distance critic's checkpoints ([`extract::critic_stage`]); resumes |
//! | `subgoals` | `dataset`, `cluster`, `critic` (SoRB) | one shard's part ([`extract::subgoal_stage`]) |
//! | `assemble` | `dataset`, `subgoals-*` | the hierarchical dataset ([`extract::assemble`]) |
//! | `train` | `dataset` | the flat model's run: metrics, checkpoints; resumes |
//! | `train-level` | `assemble` | one HDMI level's run (goal, trajectory, inverse dynamics); resumes |
//! | `evaluate` | the model's training tasks | episodes on a sim actor ([`crate::evaluate`]) |
//! | `sleep` | — | nothing: a trivial task, for scheduler benchmarks and tests |
//!
//! A dataset input's summary is `{"path", "sha256", "rows"}` (the sim actor's `dataset` task).
//! Specs carry the stage's config with `run.out` and `data.path` left empty: the worker fills them
//! in from the assignment, so that a task's content address depends on what it computes, not
//! on where.

use std::collections::BTreeMap;
use std::path::PathBuf;

use hdmi_shared::D4rlDataset;
use hdmi_shared::agent::{Executor, TaskContext};
use hdmi_shared::runtime::Assignment;
use serde::Deserialize;
use serde_json::json;

use crate::critic::DistanceCritic;
use crate::hierarchy::extract::{self, Progress, Shard};
use crate::hierarchy::{ExtractConfig, store};
use crate::train::{
    Flat, InverseLearner, Learner, Level, LevelConfig, LevelDiffuser, TrainConfig, Trainer,
    TrainerConfig, WindowDataset, checkpoint,
};

/// Task kinds of [`WorkerExecutor`].
pub const KINDS: [&str; 8] =
    ["cluster", "critic", "subgoals", "assemble", "train", "train-level", "evaluate", "sleep"];

/// Runs the worker's task kinds with `threads` libtorch threads each.
pub struct WorkerExecutor {
    /// libtorch intra-op threads per task.
    pub threads: i32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExtractSpec {
    extract: ExtractConfig,
    #[serde(default)]
    shard: Option<ShardSpec>,
    /// The hierarchical dataset format the job expects (subgoal and assemble tasks): it is part of
    /// their content address, so a format change re-extracts instead of reusing old artifacts.
    #[serde(default)]
    format: Option<u32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ShardSpec {
    index: usize,
    count: usize,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainSpec {
    train: TrainConfig,
    #[serde(default)]
    warm_start: Option<WarmStart>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LevelSpec {
    level: LevelConfig,
    #[serde(default)]
    warm_start: Option<WarmStart>,
}

/// PBT's exploit step, as the coordinator writes it into a training task's spec: start from one
/// checkpoint of another trial's task instead of from scratch ([`Trainer::warm_start`]). The
/// checkpoint is pinned (step and manifest sha256), so the spec, and with it the content
/// address, says exactly what the run starts from.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct WarmStart {
    /// The source task and its output folder.
    task: u64,
    out: PathBuf,
    /// The checkpoint: its folder (relative to `out`), step and manifest sha256.
    path: PathBuf,
    step: u64,
    sha256: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SleepSpec {
    ms: u64,
    /// The value it reports as metric `value`: rising linearly to this over `steps` steps (a
    /// known objective for sweep tests and benchmarks).
    #[serde(default)]
    value: f64,
    #[serde(default = "one_step")]
    steps: u64,
    /// Tells otherwise identical sleep tasks apart (so that the cache does not merge them).
    #[serde(default)]
    #[allow(dead_code)]
    index: u64,
}

fn one_step() -> u64 {
    1
}

/// A dataset input, as the `dataset` task summarizes it.
#[derive(Deserialize)]
struct DatasetInput {
    path: PathBuf,
    sha256: String,
}

fn spec<T: serde::de::DeserializeOwned>(task: &Assignment) -> Result<T, String> {
    serde_json::from_value(task.spec.clone())
        .map_err(|e| format!("task `{}`: bad {} spec: {e}", task.name, task.kind))
}

fn input<'a>(
    task: &'a Assignment,
    name: &str,
) -> Result<&'a hdmi_shared::runtime::InputArtifact, String> {
    task.inputs
        .get(name)
        .ok_or_else(|| format!("task `{}` needs the output of `{name}`", task.name))
}

fn dataset(task: &Assignment) -> Result<(D4rlDataset, DatasetInput), String> {
    let d: DatasetInput = serde_json::from_value(input(task, "dataset")?.summary.clone())
        .map_err(|e| format!("the dataset task's summary: {e}"))?;
    let data = D4rlDataset::read_hdf5(&d.path).map_err(|e| e.to_string())?;
    let actual =
        hdmi_shared::fs::file_sha256(&d.path).map_err(|e| format!("{}: {e}", d.path.display()))?;
    if actual != d.sha256 {
        return Err(format!(
            "{} has sha256 {actual}, but the dataset task recorded {}: it changed on disk",
            d.path.display(),
            d.sha256
        ));
    }
    Ok((data, d))
}

/// Reports extraction stages as task progress.
struct StageProgress<'a> {
    ctx: &'a TaskContext,
    stage: String,
    total: u64,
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

impl WorkerExecutor {
    fn extract_config(
        &self,
        task: &Assignment,
        data_path: &std::path::Path,
    ) -> Result<(ExtractConfig, Option<Shard>), String> {
        let s: ExtractSpec = spec(task)?;
        if let Some(f) = s.format
            && f != store::FORMAT
        {
            return Err(format!(
                "the job asks for hierarchical dataset format {f}; this worker writes {}",
                store::FORMAT
            ));
        }
        let mut cfg = s.extract;
        cfg.run.out = task.out.clone();
        cfg.run.threads = self.threads;
        cfg.data.path = data_path.to_owned();
        cfg.validate().map_err(|e| e.to_string())?;
        Ok((cfg, s.shard.map(|s| Shard { index: s.index, count: s.count })))
    }

    fn run_task(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
        crate::set_threads(self.threads);
        let started = std::time::Instant::now();
        let mut progress = StageProgress { ctx, stage: task.kind.clone(), total: 1 };
        let mut summary = match task.kind.as_str() {
            "sleep" => {
                let s: SleepSpec = spec(task)?;
                let steps = s.steps.max(1);
                for step in 1..=steps {
                    if ctx.cancelled() {
                        return Err("cancelled".into());
                    }
                    std::thread::sleep(std::time::Duration::from_millis(s.ms / steps));
                    ctx.metric(step, "value", s.value * step as f64 / steps as f64);
                }
                json!({ "metrics": { "value": s.value } })
            }
            "cluster" => {
                let (data, d) = dataset(task)?;
                let (cfg, _) = self.extract_config(task, &d.path)?;
                progress.stage("cluster", 1);
                let clusters = extract::cluster_stage(&cfg, &data).map_err(|e| e.to_string())?;
                extract::save_clusters(&task.out, &clusters).map_err(|e| e.to_string())?;
                progress.advance(1);
                json!({ "clusters": clusters.k(), "episodes": clusters.episodes.len() })
            }
            "critic" => {
                let (data, d) = dataset(task)?;
                let (cfg, _) = self.extract_config(task, &d.path)?;
                let resumed_from = checkpoint::latest(&task.out)
                    .and_then(|c| checkpoint::read_manifest(&c).ok())
                    .map_or(0, |m| m.step);
                extract::critic_stage(&cfg, &data, &d.sha256, &task.out, &mut progress)
                    .map_err(|e| e.to_string())?;
                let last = checkpoint::latest(&task.out).ok_or("the critic wrote no checkpoint")?;
                json!({ "checkpoint": last, "resumed_from": resumed_from })
            }
            "subgoals" => {
                let (data, d) = dataset(task)?;
                let (cfg, shard) = self.extract_config(task, &d.path)?;
                let clusters = extract::load_clusters(&input(task, "cluster")?.out, &data)
                    .map_err(|e| e.to_string())?;
                let critic = match task.inputs.get("critic") {
                    Some(c) => {
                        let last = checkpoint::latest(&c.out)
                            .ok_or_else(|| format!("{}: no critic checkpoint", c.out.display()))?;
                        Some(DistanceCritic::load(&last, None).map_err(|e| e.to_string())?)
                    }
                    None => None,
                };
                let shard = shard.unwrap_or(Shard::ALL);
                let part = extract::subgoal_stage(
                    &cfg,
                    &data,
                    &clusters,
                    critic.as_ref(),
                    shard,
                    &mut progress,
                )
                .map_err(|e| e.to_string())?;
                extract::save_part(&cfg, &d.sha256, &part, &task.out).map_err(|e| e.to_string())?;
                json!({
                    "clusters": part.stats.iter().map(|c| c.cluster).collect::<Vec<_>>(),
                    "goal_sequences": part.arrays.goals(),
                    "segments": part.arrays.segment_count(),
                })
            }
            "assemble" => {
                let (_, d) = dataset(task)?;
                let (cfg, _) = self.extract_config(task, &d.path)?;
                let mut parts = Vec::new();
                let mut times = BTreeMap::new();
                for (name, art) in &task.inputs {
                    let stage = name.split('-').next().unwrap_or(name);
                    if let Some(s) = art.summary.get("seconds").and_then(|v| v.as_f64()) {
                        *times.entry(stage.to_owned()).or_insert(0.0) += s;
                    }
                    if name.starts_with("subgoals") {
                        parts.push(
                            extract::load_part(&art.out, &d.sha256).map_err(|e| e.to_string())?,
                        );
                    }
                }
                let summary =
                    extract::assemble(&cfg, &d.sha256, parts, times, &task.out, &mut progress)
                        .map_err(|e| e.to_string())?;
                json!({
                    "path": task.out,
                    "goal_sequences": summary.goal_sequences,
                    "segments": summary.segments,
                    "clusters": summary.manifest.clusters.len(),
                })
            }
            "train" => self.train(task, ctx)?,
            "train-level" => self.train_level(task, ctx)?,
            "evaluate" => crate::evaluate::run(task, ctx)?,
            other => return Err(format!("a worker does not run `{other}` tasks")),
        };
        if let serde_json::Value::Object(m) = &mut summary {
            m.insert("seconds".into(), json!(started.elapsed().as_secs_f64()));
        }
        Ok(summary)
    }

    fn train(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
        let (data, d) = dataset(task)?;
        let TrainSpec { train: mut cfg, warm_start } = spec::<TrainSpec>(task)?;
        cfg.run.out = task.out.clone();
        cfg.run.threads = self.threads;
        cfg.data.path = d.path.clone();
        cfg.validate().map_err(|e| e.to_string())?;
        let (h, cut) = (cfg.data.horizon as usize, cfg.data.segmentation.to_shared());
        let windows = WindowDataset::new(&data, h, cut, cfg.data.normalizer, d.sha256)
            .map_err(|e| e.to_string())?;
        let learner = Flat::new(cfg, windows).map_err(|e| e.to_string())?;
        run_trainer(task, ctx, learner, warm_start.as_ref())
    }

    fn train_level(
        &self,
        task: &Assignment,
        ctx: &TaskContext,
    ) -> Result<serde_json::Value, String> {
        let LevelSpec { level: mut cfg, warm_start } = spec::<LevelSpec>(task)?;
        let warm = warm_start.as_ref();
        cfg.run.out = task.out.clone();
        cfg.run.threads = self.threads;
        cfg.data.path = input(task, "assemble")?.out.clone();
        cfg.validate().map_err(|e| e.to_string())?;
        match cfg.level {
            Level::InverseDynamics => {
                run_trainer(task, ctx, InverseLearner::new(cfg).map_err(|e| e.to_string())?, warm)
            }
            _ => run_trainer(task, ctx, LevelDiffuser::new(cfg).map_err(|e| e.to_string())?, warm),
        }
    }
}

/// Trains `learner` in the task's folder: writes the resolved config first, resumes from the
/// latest checkpoint there, streams progress and metrics, announces every checkpoint, and stops
/// at a checkpoint when the task is cancelled.
fn run_trainer<L: Learner>(
    task: &Assignment,
    ctx: &TaskContext,
    learner: L,
    warm_start: Option<&WarmStart>,
) -> Result<serde_json::Value, String> {
    std::fs::create_dir_all(&task.out).map_err(|e| format!("{}: {e}", task.out.display()))?;
    let resolved = serde_json::to_string_pretty(learner.config()).map_err(|e| e.to_string())?;
    hdmi_shared::fs::write_atomic(&task.out.join("config.json"), resolved.as_bytes())
        .map_err(|e| e.to_string())?;
    let train = learner.config().train();
    // The task's own checkpoints first (a retry), then the warm start, else from scratch.
    let warm_started_from = warm_start.map(|w| json!({ "task": w.task, "step": w.step }));
    let (mut trainer, resumed_from) = match (checkpoint::latest(&task.out), warm_start) {
        (Some(dir), _) => {
            let t = Trainer::resume(learner, &dir).map_err(|e| e.to_string())?;
            ctx.log(format!("resuming from the checkpoint at step {}", t.step()));
            let step = t.step();
            (t, step)
        }
        (None, Some(w)) => {
            let into = task.out.join("warm-start");
            let pin = Pin { path: &w.path, step: w.step, sha256: &w.sha256 };
            let dir = fetch_checkpoint_of(ctx, w.task, &w.out, Some(pin), &into, "warm start")?;
            let t = Trainer::warm_start(learner, &dir)
                .map_err(|e| format!("warm start from task {}: {e}", w.task))?;
            ctx.log(format!("warm-started from task {} at step {}", w.task, t.step()));
            // The cloned weights' own reading, so that the trial has a value from its start.
            ctx.metric(t.step(), "loss", t.current_loss());
            (t, 0)
        }
        (None, None) => (Trainer::new(learner).map_err(|e| e.to_string())?, 0),
    };
    trainer.stop_when(ctx.cancel_flag());
    let last = trainer
        .run(|l| {
            ctx.progress(l.step as f64, train.steps as f64, "train");
            if l.step.is_multiple_of(train.log_every) || l.step == train.steps {
                ctx.metric(l.step, "loss", l.loss);
                for (name, v) in &l.parts {
                    ctx.metric(l.step, name, *v);
                }
            }
            if (l.step.is_multiple_of(train.checkpoint_every) || l.step == train.steps)
                && let Some(dir) = checkpoint::latest(&task.out)
            {
                announce_checkpoint(ctx, &task.out, &dir, l.step);
            }
        })
        .map_err(|e| e.to_string())?;
    if let Some(dir) = checkpoint::latest(&task.out) {
        announce_checkpoint(ctx, &task.out, &dir, trainer.step());
    }
    let mut summary =
        json!({ "checkpoint": last, "step": trainer.step(), "resumed_from": resumed_from });
    if let Some(w) = warm_started_from {
        summary["warm_started_from"] = w;
    }
    Ok(summary)
}

/// One checkpoint of a task rather than its latest: its folder (relative to the task's), step
/// and manifest sha256.
#[derive(Clone, Copy)]
pub(crate) struct Pin<'a> {
    pub path: &'a std::path::Path,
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
    source_out: &std::path::Path,
    pin: Option<Pin<'_>>,
    parent: &std::path::Path,
    label: &str,
) -> Result<PathBuf, String> {
    use hdmi_shared::exchange::{fetch_checkpoint, locate_checkpoint};
    use hdmi_shared::transport::Route;
    use std::time::Duration;
    let (bus, rt) = ctx.bus();
    std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    let got = rt.block_on(async {
        // The coordinator names the agent serving the task's checkpoints (with its latest).
        let mut loc = locate_checkpoint(bus, source, Duration::from_secs(5)).await?;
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
            None => Err(format!("fetching the checkpoint of {label} (task {source}): {e}")),
        },
    }
}

/// Tells the coordinator about a checkpoint: its folder (relative to the task's) and the sha256 of
/// its manifest, which holds the sha256 of every file in it.
fn announce_checkpoint(ctx: &TaskContext, out: &std::path::Path, dir: &std::path::Path, step: u64) {
    let manifest = dir.join(checkpoint::MANIFEST_FILE);
    if let Ok(sha) = hdmi_shared::fs::file_sha256(&manifest) {
        let rel = dir.strip_prefix(out).unwrap_or(dir);
        ctx.checkpoint(step, &rel.to_string_lossy(), &sha);
    }
}

impl Executor for WorkerExecutor {
    fn kinds(&self) -> Vec<String> {
        KINDS.iter().map(|k| (*k).to_owned()).collect()
    }

    fn run(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, String> {
        self.run_task(task, ctx)
    }
}
