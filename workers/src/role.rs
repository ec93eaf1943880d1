//! The worker role (`hdmi worker`): the task kinds a worker runs, each a thin wrapper over the
//! capability it names, reading its inputs from the output folders of the tasks it depends on.
//!
//! The kinds' specs and summaries are the types of [`crate::kinds`].
//!
//! | kind | inputs | output folder |
//! |---|---|---|
//! | `cluster` | `dataset` | `clusters.json` ([`extract::cluster_stage`]) |
//! | `critic` | `dataset` | the distance critic's checkpoints ([`extract::critic_stage`]); resumes |
//! | `subgoals` | `dataset`, `cluster`, `critic` (SoRB) | one shard's part ([`extract::subgoal_stage`]) |
//! | `assemble` | `dataset`, `subgoals-*` | the hierarchical dataset ([`extract::assemble`]) |
//! | `train` | `dataset` | the flat model's run: metrics, checkpoints; resumes |
//! | `train-bc` | `dataset` | behaviour cloning's run ([`crate::train::bc`]); resumes |
//! | `train-level` | `assemble` | one HDMI level's run (goal, trajectory, inverse dynamics); resumes |
//! | `evaluate` | the model's training tasks | episodes on a sim actor ([`crate::evaluate`]) |
//! | `sac` | — | online SAC on a locomotion body, its envs on a sim actor ([`crate::sac`]); resumes |
//! | `d4rl` | `sac` (medium-expert: `d4rl-medium`, `d4rl-expert`) | one D4RL dataset by its recipe ([`crate::d4rl`]) |
//! | `sleep` | — | nothing (or a checkpoint of one file, `checkpoint_mib`): a trivial task, for scheduler benchmarks and tests |
//!
//! A dataset input's summary is a [`hdmi_shared::task::DatasetSummary`] (the sim actor's
//! `dataset` task). Specs carry the stage's config, which says what the task computes; the
//! worker gives it its [`Place`] from the assignment (the task's output folder, its input, its
//! threads), so that a task's content address does not depend on where it runs.

use std::collections::BTreeMap;

use hdmi_shared::agent::{Executor, TaskContext};
use hdmi_shared::runtime::Assignment;
use hdmi_shared::task::{TaskError, TaskKind, WarmStart, names};
use serde::Serialize;

use crate::critic::DistanceCritic;
use crate::hierarchy::extract::{self, Progress, Shard};
use crate::hierarchy::{ExtractConfig, store};
use crate::kinds::{
    Assemble, AssembleSummary, BcSpec, Cluster, ClusterSummary, Critic, CriticSummary, D4rl,
    Evaluate, ExtractSpec, KINDS, LevelSpec, OnlineSac, Sleep, SleepMetrics, SleepSummary,
    Subgoals, SubgoalsSummary, Timed, Train, TrainBc, TrainLevel, TrainSpec, TrainSummary,
    WarmStartedFrom,
};
use crate::task_io::{Pin, StageProgress, announce_checkpoint, dataset, fetch_checkpoint_of};
use crate::train::{
    Bc, Flat, InverseLearner, Learner, Level, LevelDiffuser, Place, Trainer, TrainerConfig,
    WindowDataset, checkpoint,
};

/// Runs the worker's task kinds with `threads` libtorch threads each (`sac` and `d4rl`: with
/// [`crate::ONLINE_THREADS`]).
pub struct WorkerExecutor {
    /// libtorch intra-op threads per task.
    pub threads: i32,
}

impl WorkerExecutor {
    /// Where `task` runs here, reading `data`.
    fn place(&self, task: &Assignment, data: &std::path::Path) -> Place {
        Place { out: task.out.clone(), data: data.to_owned(), threads: self.threads }
    }

    /// The extraction config of an extraction task of kind `K`.
    fn extract_config<K: TaskKind<Spec = ExtractSpec>>(
        task: &Assignment,
    ) -> Result<(ExtractConfig, Option<Shard>), TaskError> {
        let s = task.spec_of::<K>()?;
        if let Some(f) = s.format
            && f != store::FORMAT
        {
            return Err(TaskError::Failed(format!(
                "the job asks for hierarchical dataset format {f}; this worker writes {}",
                store::FORMAT
            )));
        }
        let cfg = s.extract;
        cfg.validate()?;
        Ok((cfg, s.shard.map(|s| Shard { index: s.index, count: s.count })))
    }

    fn run_task(
        &self,
        task: &Assignment,
        ctx: &TaskContext,
    ) -> Result<serde_json::Value, TaskError> {
        crate::set_threads(self.threads);
        let started = std::time::Instant::now();
        let mut progress = StageProgress { ctx, stage: task.kind.clone(), total: 1 };
        match task.kind.as_str() {
            Sleep::KIND => {
                let s = task.spec_of::<Sleep>()?;
                let steps = s.steps.max(1);
                for step in 1..=steps {
                    if ctx.cancelled() {
                        return Err(TaskError::Cancelled);
                    }
                    std::thread::sleep(std::time::Duration::from_millis(s.ms / steps));
                    ctx.metric(step, "value", s.value * step as f64 / steps as f64);
                }
                if s.checkpoint_mib > 0 {
                    let dir = write_blob_checkpoint(&task.out, s.checkpoint_mib)?;
                    announce_checkpoint(ctx, &task.out, &dir, 1);
                }
                timed(started, SleepSummary { metrics: SleepMetrics { value: s.value } })
            }
            Cluster::KIND => {
                let (data, _) = dataset(task)?;
                let (cfg, _) = Self::extract_config::<Cluster>(task)?;
                progress.stage("cluster", 1);
                let clusters = extract::cluster_stage(&cfg, &data)?;
                extract::save_clusters(&task.out, &clusters)?;
                progress.advance(1);
                timed(
                    started,
                    ClusterSummary { clusters: clusters.k(), episodes: clusters.episodes.len() },
                )
            }
            Critic::KIND => {
                let (data, d) = dataset(task)?;
                let (cfg, _) = Self::extract_config::<Critic>(task)?;
                let resumed_from = checkpoint::latest_intact(&task.out)
                    .and_then(|c| checkpoint::read_manifest(&c).ok())
                    .map_or(0, |m| m.step);
                let place = self.place(task, &d.path);
                extract::critic_stage(&cfg, &data, &d.sha256, &place, &mut progress)?;
                let checkpoint = checkpoint::latest(&task.out)
                    .ok_or_else(|| TaskError::failed("the critic wrote no checkpoint"))?;
                timed(started, CriticSummary { checkpoint, resumed_from })
            }
            Subgoals::KIND => {
                let (data, d) = dataset(task)?;
                let (cfg, shard) = Self::extract_config::<Subgoals>(task)?;
                let clusters = extract::load_clusters(&task.input(names::CLUSTER)?.out, &data)?;
                let critic = match task.inputs.get(names::CRITIC) {
                    Some(c) => {
                        let last = checkpoint::latest(&c.out).ok_or_else(|| {
                            TaskError::Failed(format!("{}: no critic checkpoint", c.out.display()))
                        })?;
                        Some(DistanceCritic::load(&last, None)?)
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
                )?;
                extract::save_part(&cfg, &self.place(task, &d.path), &d.sha256, &part)?;
                timed(
                    started,
                    SubgoalsSummary {
                        clusters: part.stats.iter().map(|c| c.cluster).collect(),
                        goal_sequences: part.arrays.goals(),
                        segments: part.arrays.segment_count(),
                    },
                )
            }
            Assemble::KIND => {
                let (_, d) = dataset(task)?;
                let (cfg, _) = Self::extract_config::<Assemble>(task)?;
                let mut parts = Vec::new();
                let mut times = BTreeMap::new();
                for (name, art) in &task.inputs {
                    let stage = name.split('-').next().unwrap_or(name);
                    if let Some(s) = art.summary.get("seconds").and_then(|v| v.as_f64()) {
                        *times.entry(stage.to_owned()).or_insert(0.0) += s;
                    }
                    if name.starts_with(names::SUBGOALS_PREFIX) {
                        parts.push(extract::load_part(&art.out, &d.sha256)?);
                    }
                }
                let place = self.place(task, &d.path);
                let summary =
                    extract::assemble(&cfg, &place, &d.sha256, parts, times, &mut progress)?;
                timed(
                    started,
                    AssembleSummary {
                        path: task.out.clone(),
                        goal_sequences: summary.goal_sequences,
                        segments: summary.segments,
                        clusters: summary.manifest.clusters.len(),
                    },
                )
            }
            Train::KIND => timed(started, self.train(task, ctx)?),
            TrainBc::KIND => timed(started, self.train_bc(task, ctx)?),
            TrainLevel::KIND => timed(started, self.train_level(task, ctx)?),
            Evaluate::KIND => timed(started, crate::evaluate::run(task, ctx)?),
            OnlineSac::KIND => {
                let spec = task.spec_of::<OnlineSac>()?;
                timed(started, crate::sac::task::run(task, ctx, &spec)?)
            }
            D4rl::KIND => {
                let spec = task.spec_of::<D4rl>()?;
                serde_json::to_value(crate::d4rl::run(task, ctx, &spec)?).map_err(TaskError::failed)
            }
            other => Err(TaskError::UnknownKind { executor: "worker", kind: other.into() }),
        }
    }

    fn train(&self, task: &Assignment, ctx: &TaskContext) -> Result<TrainSummary, TaskError> {
        let (data, d) = dataset(task)?;
        let TrainSpec { train: cfg, warm_start } = task.spec_of::<Train>()?;
        cfg.validate()?;
        let place = self.place(task, &d.path);
        let windows = WindowDataset::for_config(&data, &cfg, d.sha256)?;
        run_trainer(ctx, &place, Flat::new(cfg, windows)?, warm_start.as_ref())
    }

    fn train_bc(&self, task: &Assignment, ctx: &TaskContext) -> Result<TrainSummary, TaskError> {
        let (data, d) = dataset(task)?;
        let BcSpec { bc: cfg } = task.spec_of::<TrainBc>()?;
        cfg.validate()?;
        let place = self.place(task, &d.path);
        // One row per window: the transitions.
        let cut = hdmi_shared::Segmentation::Flags;
        let rows = WindowDataset::new(&data, 1, cut, cfg.data.normalizer, d.sha256)?;
        run_trainer(ctx, &place, Bc::new(cfg, rows)?, None)
    }

    fn train_level(&self, task: &Assignment, ctx: &TaskContext) -> Result<TrainSummary, TaskError> {
        let LevelSpec { level: cfg, warm_start } = task.spec_of::<TrainLevel>()?;
        let warm = warm_start.as_ref();
        cfg.validate()?;
        let place = self.place(task, &task.input(names::ASSEMBLE)?.out);
        match cfg.level {
            Level::InverseDynamics => {
                let learner = InverseLearner::new(cfg, &place.data)?;
                run_trainer(ctx, &place, learner, warm)
            }
            _ => run_trainer(ctx, &place, LevelDiffuser::new(cfg, &place.data)?, warm),
        }
    }
}

/// A kind's summary with the seconds its task took since `started`, as the task reports it.
fn timed<S: Serialize>(
    started: std::time::Instant,
    summary: S,
) -> Result<serde_json::Value, TaskError> {
    let seconds = started.elapsed().as_secs_f64();
    serde_json::to_value(Timed { summary, seconds }).map_err(TaskError::failed)
}

/// Trains `learner` in `place` (the task's folder): writes the resolved config first, resumes
/// from the latest checkpoint there, streams progress and metrics, announces every checkpoint,
/// and stops at a checkpoint when the task is cancelled.
fn run_trainer<L: Learner>(
    ctx: &TaskContext,
    place: &Place,
    learner: L,
    warm_start: Option<&WarmStart>,
) -> Result<TrainSummary, TaskError> {
    crate::task_io::write_resolved_config(&place.out, &place.resolved(learner.config())?)?;
    let train = learner.config().train();
    // The task's own newest whole checkpoint first (a retry), then the warm start, else from
    // scratch.
    let warm_started_from = warm_start.map(|w| WarmStartedFrom { task: w.task, step: w.step });
    let (mut trainer, resumed_from) = match (checkpoint::latest_intact(&place.out), warm_start) {
        (Some(dir), _) => {
            let t = Trainer::resume(learner, place, &dir)?;
            ctx.log(format!("resuming from the checkpoint at step {}", t.step()));
            let step = t.step();
            (t, step)
        }
        (None, Some(w)) => {
            let into = place.out.join("warm-start");
            let pin = Pin { path: &w.path, step: w.step, sha256: &w.sha256 };
            let dir = fetch_checkpoint_of(ctx, w.task, &w.out, Some(pin), &into, "warm start")?;
            let t = Trainer::warm_start(learner, place, &dir)
                .map_err(|e| TaskError::Failed(format!("warm start from task {}: {e}", w.task)))?;
            ctx.log(format!("warm-started from task {} at step {}", w.task, t.step()));
            // The cloned weights' own reading, so that the trial has a value from its start.
            ctx.metric(t.step(), "loss", t.current_loss());
            (t, 0)
        }
        (None, None) => (Trainer::new(learner, place)?, 0),
    };
    trainer.stop_when(ctx.cancel_flag());
    let checkpoint = trainer.run(|l| {
        ctx.progress(l.step as f64, train.steps as f64, "train");
        if l.step.is_multiple_of(train.log_every) || l.step == train.steps {
            ctx.metric(l.step, "loss", l.loss);
            for (name, v) in &l.parts {
                ctx.metric(l.step, name, *v);
            }
        }
        if (l.step.is_multiple_of(train.checkpoint_every) || l.step == train.steps)
            && let Some(dir) = checkpoint::latest(&place.out)
        {
            announce_checkpoint(ctx, &place.out, &dir, l.step);
        }
    })?;
    if let Some(dir) = checkpoint::latest(&place.out) {
        announce_checkpoint(ctx, &place.out, &dir, trainer.step());
    }
    Ok(TrainSummary { checkpoint, step: trainer.step(), resumed_from, warm_started_from })
}

impl Executor for WorkerExecutor {
    fn kinds(&self) -> Vec<String> {
        KINDS.iter().map(|k| (*k).to_owned()).collect()
    }

    fn run(&self, task: &Assignment, ctx: &TaskContext) -> Result<serde_json::Value, TaskError> {
        self.run_task(task, ctx)
    }
}

/// A sleep task's checkpoint: `blob.bin` of `mib` MiB of a fixed pattern, and the manifest that
/// lists it, in `OUT/checkpoints/step-000000001`.
fn write_blob_checkpoint(out: &std::path::Path, mib: u32) -> Result<std::path::PathBuf, TaskError> {
    let dir = out.join("checkpoints").join("step-000000001");
    std::fs::create_dir_all(&dir).map_err(TaskError::io(&dir))?;
    let blob: Vec<u8> =
        (0..(mib as usize) << 20).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    let path = dir.join("blob.bin");
    hdmi_shared::fs::write_atomic(&path, &blob).map_err(TaskError::io(&path))?;
    let sha = hdmi_shared::fs::file_sha256(&path).map_err(TaskError::io(&path))?;
    let manifest = dir.join(checkpoint::MANIFEST_FILE);
    let text = serde_json::json!({ "files": { "blob.bin": sha } }).to_string();
    hdmi_shared::fs::write_atomic(&manifest, text.as_bytes()).map_err(TaskError::io(&manifest))?;
    Ok(dir)
}
