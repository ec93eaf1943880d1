//! A validated job's task DAG, and the [`JobPlanner`] the coordinator plans submissions with.

use hdmi_coordinator::{ConfigError, JobPlan, Planner, TaskSpec};
use hdmi_shared::body::{Body, Recipe, TIME_LIMIT};
use hdmi_shared::task::{TaskKind, names};
use hdmi_sim::role::{Dataset, DatasetSpec, Reference, ReferenceSpec};
use hdmi_workers::evaluate::{EvalSpec, PlannerSpec, Split, data_inputs, model_inputs};
use hdmi_workers::hierarchy::{ExtractConfig, Extractor, store};
use hdmi_workers::kinds::{
    Assemble, BcSpec, Cluster, Critic, D4rl, Evaluate, ExtractSpec, LevelSpec, OnlineSac,
    ShardSpec, Sleep, SleepSpec, Subgoals, Train, TrainBc, TrainLevel, TrainSpec,
};
use hdmi_workers::planner::Levels;
use hdmi_workers::train::Level;

use super::config::EvaluateConfig;
use super::validate::{Job, d4rl_spec, field, parse};
use crate::report::{Report, ReportSpec, TEST_METRIC_PREFIX, TaskCode};

/// The largest dataset file a job may name (D4RL's largest Maze2D file is about 0.5 GiB).
pub const MAX_DATASET_BYTES: u64 = 64 << 30;

/// The sha256 of the dataset file at `path`: only a regular file of at most
/// [`MAX_DATASET_BYTES`] (a device such as `/dev/zero` would never end), and computed once per
/// (path, size, modification time) in this process, since every trial of a sweep plans its job
/// again.
fn dataset_sha256(path: &std::path::Path) -> Result<String, String> {
    use std::collections::HashMap;
    use std::sync::Mutex;
    type Key = (std::path::PathBuf, u64, std::time::SystemTime);
    static HASHES: Mutex<Option<HashMap<Key, String>>> = Mutex::new(None);
    let shown = path.display();
    let meta = std::fs::metadata(path).map_err(|e| format!("{shown}: {e}"))?;
    if !meta.is_file() {
        return Err(format!("{shown} is not a regular file"));
    }
    if meta.len() > MAX_DATASET_BYTES {
        let gib = MAX_DATASET_BYTES >> 30;
        return Err(format!(
            "{shown} holds {} bytes, more than the {gib} GiB a dataset may",
            meta.len()
        ));
    }
    let key = (path.to_owned(), meta.len(), meta.modified().map_err(|e| format!("{shown}: {e}"))?);
    let cached = |m: &mut Option<HashMap<Key, String>>| {
        m.get_or_insert_with(HashMap::new).get(&key).cloned()
    };
    if let Some(hash) = cached(&mut HASHES.lock().unwrap_or_else(|e| e.into_inner())) {
        return Ok(hash);
    }
    let hash = hdmi_shared::fs::file_sha256(path).map_err(|e| format!("{shown}: {e}"))?;
    let mut hashes = HASHES.lock().unwrap_or_else(|e| e.into_inner());
    hashes.get_or_insert_with(HashMap::new).insert(key, hash.clone());
    Ok(hash)
}

/// The revision of map `env`'s definition, which the specs of tasks on it carry.
fn map_revision(env: &str) -> Result<u32, ConfigError> {
    let maze = hdmi_sim::Maze::by_name(env).map_err(|e| field("dataset.env", e.to_string()))?;
    Ok(maze.spec.revision)
}

/// Plans a validated job.
pub fn plan(job: &Job) -> Result<JobPlan, ConfigError> {
    let cfg = &job.config;
    let mut tasks = Vec::new();
    if let Some(d) = &cfg.dataset {
        let spec = match (d.d4rl, &d.env, d.steps, &d.path) {
            (Some(recipe), ..) => DatasetSpec::D4rl { recipe },
            (None, Some(env), Some(steps), _) => DatasetSpec::Generate {
                env: env.clone(),
                map_revision: map_revision(env)?,
                steps,
                seed: d.seed,
                action_noise: d.action_noise,
            },
            (None, _, _, Some(path)) => {
                let path = std::fs::canonicalize(path)
                    .map_err(|e| field("dataset.path", format!("{}: {e}", path.display())))?;
                let sha256 = dataset_sha256(&path).map_err(|e| field("dataset.path", e))?;
                DatasetSpec::Load { path, sha256 }
            }
            _ => return Err(field("dataset", "give either env and steps or path")),
        };
        let deps: Vec<String> = d.d4rl.map(names::d4rl).into_iter().collect();
        tasks.push(TaskSpec::new::<Dataset>(names::DATASET, &spec, &deps)?);
    }
    let dataset = [names::DATASET.to_owned()];
    if let Some(ex) = &job.extract {
        let extract = |extract: &ExtractConfig, shard, format| ExtractSpec {
            extract: extract.clone(),
            shard,
            format,
        };
        let cluster = extract(ex, None, None);
        tasks.push(TaskSpec::new::<Cluster>(names::CLUSTER, &cluster, &dataset)?);
        let mut shard_deps = vec![names::DATASET.to_owned(), names::CLUSTER.to_owned()];
        if ex.extractor == Extractor::Sorb {
            // The critic reads neither the clustering nor the segments: leaving them out of its
            // spec keeps its content address, and its trained networks, when they change. (The
            // search stays: its MaxDist is checked against the critic's bins.)
            let own = ExtractConfig {
                cluster: Default::default(),
                segments: Default::default(),
                ..ex.clone()
            };
            let critic = extract(&own, None, None);
            tasks.push(TaskSpec::new::<Critic>(names::CRITIC, &critic, &dataset)?);
            shard_deps.push(names::CRITIC.into());
        }
        let n = cfg.runtime.subgoal_shards;
        let mut assemble_deps = vec![names::DATASET.to_owned()];
        for i in 0..n {
            let name = names::subgoals(i);
            let shard = ShardSpec { index: i as usize, count: n as usize };
            let spec = extract(ex, Some(shard), Some(store::FORMAT));
            tasks.push(TaskSpec::new::<Subgoals>(&name, &spec, &shard_deps)?);
            assemble_deps.push(name);
        }
        let spec = extract(ex, None, Some(store::FORMAT));
        tasks.push(TaskSpec::new::<Assemble>(names::ASSEMBLE, &spec, &assemble_deps)?);
    }
    for model in &job.flat_models {
        let spec = TrainSpec { train: model.config.clone(), warm_start: None };
        tasks.push(TaskSpec::new::<Train>(model.task(), &spec, &dataset)?);
    }
    if let Some(bc) = &job.bc {
        let spec = BcSpec { bc: bc.clone() };
        tasks.push(TaskSpec::new::<TrainBc>(names::TRAIN_BC, &spec, &dataset)?);
    }
    for (level, config) in &job.levels {
        let spec = LevelSpec { level: config.clone(), warm_start: None };
        let deps = [names::ASSEMBLE.to_owned()];
        tasks.push(TaskSpec::new::<TrainLevel>(level_task(*level), &spec, &deps)?);
    }
    if let Some(sac) = &cfg.sac {
        tasks.push(TaskSpec::new::<OnlineSac>(names::SAC, sac, &[])?);
        for recipe in cfg.d4rl.iter().flat_map(|d| d.recipes.iter().map(move |r| (d, *r))) {
            let (d, recipe) = recipe;
            let deps = match recipe {
                Recipe::MediumExpert => {
                    vec![names::d4rl(Recipe::Medium), names::d4rl(Recipe::Expert)]
                }
                _ => vec![names::SAC.to_owned()],
            };
            let spec = d4rl_spec(sac, d, recipe);
            tasks.push(TaskSpec::new::<D4rl>(names::d4rl(recipe), &spec, &deps)?);
        }
    }
    let resolved = serde_json::to_value(cfg).map_err(|e| field("", e.to_string()))?;
    if let Some(e) = &cfg.evaluate {
        plan_evaluation(job, e, &resolved, &mut tasks)?;
    }
    if let Some(s) = &cfg.sleep {
        for index in 0..s.tasks {
            let spec = SleepSpec {
                ms: s.ms,
                index,
                value: s.value,
                steps: s.steps,
                checkpoint_mib: s.checkpoint_mib,
            };
            tasks.push(TaskSpec::new::<Sleep>(format!("sleep-{index}"), &spec, &[])?);
        }
    }
    Ok(JobPlan { name: cfg.name.clone(), resolved, tasks, priority: cfg.priority })
}

/// The training task of each level.
fn level_task(level: Level) -> &'static str {
    match level {
        Level::Goal => names::TRAIN_GOAL,
        Level::Trajectory => names::TRAIN_TRAJECTORY,
        Level::InverseDynamics => names::TRAIN_INVERSE,
    }
}

/// The HDMI pipeline's job planner, for the coordinator: a job config into its task DAG (not to
/// be confused with the workers' `HdmiPlanner`, which plans actions: Alg. 3/5).
pub struct JobPlanner;

impl Planner for JobPlanner {
    fn plan(&self, config_toml: &str, origin: &str) -> Result<JobPlan, ConfigError> {
        plan(&parse(config_toml, origin)?)
    }

    fn spec_migrations(&self) -> Vec<hdmi_coordinator::journal::SpecMigration> {
        super::migrate::SPEC_MIGRATIONS.to_vec()
    }

    /// A sweep never tunes on the test split: its objective may not be a test evaluation, nor a
    /// report's test row (`test/ROW/PROTOCOL`), and a report's row needs the validation split.
    fn check_objective(&self, plan: &JobPlan, task: &str, metric: &str) -> Result<(), ConfigError> {
        let Some(t) = plan.tasks.iter().find(|t| t.name == task) else { return Ok(()) };
        if t.kind == Evaluate::KIND {
            let spec: EvalSpec = serde_json::from_value(t.spec.clone())
                .map_err(|e| field("sweep.objective.task", format!("`{task}`: {e}")))?;
            if spec.split == Split::Test {
                let why = format!(
                    "`{task}` evaluates the test split, which nothing may be tuned on: name a \
                     validation evaluation (`{}*`, from [evaluate.validation]) or a `{}*` task",
                    names::VALIDATE_PREFIX,
                    names::PROGRESS_PREFIX
                );
                return Err(field("sweep.objective.task", why));
            }
        } else if t.kind == Report::KIND {
            if let Some(row) = metric.strip_prefix(TEST_METRIC_PREFIX) {
                let why = format!(
                    "`{metric}` is a test-split row, which nothing may be tuned on: name its \
                     validation row `{row}`"
                );
                return Err(field("sweep.objective.metric", why));
            }
            if !plan.tasks.iter().any(|t| t.name.starts_with(names::VALIDATE_PREFIX)) {
                let why = format!(
                    "`{metric}` reads the report's validation rows, and the base job evaluates \
                     no validation split: add [evaluate.validation]"
                );
                return Err(field("sweep.objective.metric", why));
            }
        }
        Ok(())
    }
}

/// The evaluation tasks of every row and protocol, the reference rows, and the report.
fn plan_evaluation(
    job: &Job,
    e: &EvaluateConfig,
    resolved: &serde_json::Value,
    tasks: &mut Vec<TaskSpec>,
) -> Result<(), ConfigError> {
    let cfg = &job.config;
    let env = job.eval_env().ok_or_else(|| field("dataset.env", "evaluation needs the map"))?;
    // A D4RL locomotion body (reward maximizing) or a Maze2D map (goal reaching): its reference
    // returns, time limit, grid (what the oracle rows search; no other row reads it) and revision.
    let locomotion = Body::by_name(&env).is_some();
    let (refs, time_limit, grid, map_revision) = match Body::by_name(&env) {
        Some(body) => (body.ref_scores(), TIME_LIMIT, Vec::new(), 0),
        None => {
            let refs = hdmi_sim::ref_scores::normalizing(&env)
                .ok_or_else(|| field("dataset.env", format!("{env} has no reference scores")))?;
            let maze =
                hdmi_sim::Maze::by_name(&env).map_err(|e| field("dataset.env", e.to_string()))?;
            let grid: Vec<String> = maze.grid.to_text().lines().map(str::to_owned).collect();
            (refs, maze.time_limit, grid, maze.spec.revision)
        }
    };
    let maze_of = |planner: &PlannerSpec| match planner {
        PlannerSpec::Hdmi(p) if p.levels == Levels::Oracle => grid.clone(),
        _ => Vec::new(),
    };
    // (label, task-name slug, planner, deps, is a variant) per row.
    let mut rows: Vec<(String, String, PlannerSpec, Vec<String>, bool)> = Vec::new();
    let row = |planner: &PlannerSpec, variant: Option<&str>| {
        let (label, slug) = match planner {
            PlannerSpec::Hdmi(_) => ("HDMI", "hdmi"),
            // On a locomotion body the flat model is the Decision-Diffuser-style baseline.
            PlannerSpec::Flat(_) if locomotion => ("DD-style", "flat"),
            PlannerSpec::Flat(_) => ("Flat diffuser", "flat"),
            PlannerSpec::Diffuser(_) => ("Diffuser-style", "diffuser"),
            PlannerSpec::Bc(_) => ("BC", "bc"),
        };
        // The trainers whose checkpoints the evaluation loads.
        let reads = model_inputs(planner).iter().chain(data_inputs(planner));
        let deps: Vec<String> = reads.map(|&n| n.to_owned()).collect();
        match variant {
            None => (label.to_owned(), slug.to_owned(), planner.clone(), deps, false),
            Some(v) => {
                (format!("{label} ({v})"), format!("{slug}-{v}"), planner.clone(), deps, true)
            }
        }
    };
    if cfg.hdmi.is_some() {
        rows.push(row(&PlannerSpec::Hdmi(e.planner.clone()), None));
    }
    if cfg.train.is_some() {
        rows.push(row(&PlannerSpec::Flat(e.flat_planner.clone()), None));
    }
    if cfg.diffuser.is_some() {
        rows.push(row(&PlannerSpec::Diffuser(e.diffuser_planner.clone()), None));
    }
    if cfg.bc.is_some() {
        rows.push(row(&PlannerSpec::Bc(Default::default()), None));
    }
    for (path, name, planner) in e.variants.all() {
        if let PlannerSpec::Hdmi(p) = &planner
            && p.levels == Levels::DataGoals
            && !locomotion
        {
            let why = "takes the data's subgoals toward the best return: reward maximizing only";
            return Err(field(&format!("{path}.levels"), why));
        }
        rows.push(row(&planner, Some(name)));
    }
    let mut report_deps: Vec<String> = tasks.iter().map(|t| t.name.clone()).collect();
    for (label, slug, planner, deps, variant) in rows {
        if let (Some(p), false) = (&e.progress, variant) {
            let spec = EvalSpec {
                label: label.clone(),
                env: env.clone(),
                protocol: p.protocol,
                split: Split::Validation,
                episodes: p.episodes,
                first_episode: 0,
                seed: e.seed,
                planning_seed: 0,
                ref_min: refs.min,
                ref_max: refs.max,
                time_limit: Some(time_limit),
                record_paths: 0,
                planner: planner.clone(),
                maze: maze_of(&planner),
                map_revision,
                every: Some(p.every),
            };
            let name = format!("{}{slug}", names::PROGRESS_PREFIX);
            let mut follower = TaskSpec::new::<Evaluate>(&name, &spec, &deps)?;
            follower.follows = deps.clone();
            tasks.push(follower);
            report_deps.push(name);
        }
        // The test split (tasks `evaluate-*`) and, when asked for, the validation split
        // (`validate-*`): (split, task-name prefix, episodes per seed, planning seeds, shards).
        let test = (Split::Test, names::EVALUATE_PREFIX, e.episodes, e.planning_seeds, e.shards);
        let mut splits = vec![test];
        if let Some(v) = &e.validation {
            let shards = v.shards.unwrap_or(e.shards);
            let prefix = names::VALIDATE_PREFIX;
            splits.push((Split::Validation, prefix, v.episodes, v.planning_seeds, shards));
        }
        for (split, prefix, per_seed, planning_seeds, shards) in splits {
            for protocol in &e.protocols {
                let p = protocol.slug();
                // Task `{prefix}{slug}-{p}-{i}` runs shard i % shards of planning seed
                // i / shards; episode indices run on over the seeds, so every episode has its
                // own seed.
                let mut first = 0;
                for seed in 0..planning_seeds {
                    for shard in 0..shards {
                        let i = seed * shards + shard;
                        let episodes = per_seed / shards + usize::from(shard < per_seed % shards);
                        let spec = EvalSpec {
                            label: label.clone(),
                            env: env.clone(),
                            protocol: *protocol,
                            split,
                            episodes,
                            first_episode: first,
                            seed: e.seed,
                            planning_seed: seed,
                            ref_min: refs.min,
                            ref_max: refs.max,
                            time_limit: Some(time_limit),
                            // A locomotion body's first two values are no position.
                            record_paths: if i == 0 && !locomotion { e.record_paths } else { 0 },
                            planner: planner.clone(),
                            maze: maze_of(&planner),
                            map_revision,
                            every: None,
                        };
                        first += episodes;
                        let name = format!("{prefix}{slug}-{p}-{i}");
                        tasks.push(TaskSpec::new::<Evaluate>(&name, &spec, &deps)?);
                        report_deps.push(name);
                    }
                }
            }
        }
    }
    // The reference policies are the Maze2D controller's (a locomotion job's reference rows are
    // its datasets' returns, which the report reads from the `d4rl-*` tasks).
    if !locomotion {
        let reference =
            ReferenceSpec { env, map_revision, episodes: e.reference_episodes, seed: e.seed };
        tasks.push(TaskSpec::new::<Reference>(names::REFERENCE, &reference, &[])?);
        report_deps.push(names::REFERENCE.into());
    }
    let report = ReportSpec {
        name: cfg.name.clone(),
        config: Some(resolved.clone()),
        tasks: tasks
            .iter()
            .map(|t| (t.name.clone(), TaskCode { kind: t.kind.clone(), version: t.version }))
            .collect(),
    };
    tasks.push(TaskSpec::new::<Report>(names::REPORT, &report, &report_deps)?);
    Ok(())
}
