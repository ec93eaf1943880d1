//! Parsing and validating a job config once, into a [`Job`] whose stage configs are typed: the
//! planner reads those and never parses a table again.

use hdmi_coordinator::ConfigError;
use hdmi_shared::task::names;
use hdmi_workers::evaluate::PlannerSpec;
use hdmi_workers::hierarchy::ExtractConfig;
use hdmi_workers::train::{BcConfig, Level, LevelConfig, SegmentationConfig, TrainConfig};

use super::config::{HdmiSection, JobConfig};

/// A config error at field `path`.
pub(super) fn field(path: &str, message: impl Into<String>) -> ConfigError {
    ConfigError { field: path.to_owned(), message: message.into() }
}

/// Deserializes `value` as `T`, naming the failing field path under `prefix`.
fn typed<T: serde::de::DeserializeOwned>(
    value: toml::Value,
    prefix: &str,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let inner = e.path().to_string();
        let path = match (prefix.is_empty(), inner == ".") {
            (true, _) => inner,
            (false, true) => prefix.to_owned(),
            (false, false) => format!("{prefix}.{inner}"),
        };
        field(&path, e.into_inner().to_string())
    })
}

/// A stage section as its typed config, checked by `validate`. It refuses the fields of its
/// place, which the job sets itself (`run.out`, `run.threads`, `data.path`: the task's folder,
/// `runtime.threads`, its input), and sets the top-level `extra` keys.
fn stage_config<T: serde::de::DeserializeOwned>(
    table: &toml::Table,
    section: &str,
    extra: &[(&str, &str)],
    validate: impl FnOnce(&T) -> hdmi_workers::Result<()>,
) -> Result<T, ConfigError> {
    let mut table = table.clone();
    for (key, value) in extra {
        if table.contains_key(*key) {
            return Err(field(&format!("{section}.{key}"), "is set by the job: remove it"));
        }
        table.insert((*key).to_owned(), toml::Value::String((*value).to_owned()));
    }
    for (sub, key) in hdmi_workers::train::config::PLACE_FIELDS {
        if let Some(toml::Value::Table(t)) = table.get(sub)
            && t.contains_key(key)
        {
            return Err(field(
                &format!("{section}.{sub}.{key}"),
                "is set by the job (the task's output folder, runtime.threads, the job's dataset): \
                 remove it",
            ));
        }
    }
    let cfg: T = typed(toml::Value::Table(table), section)?;
    validate(&cfg).map_err(|e| workers_error(section, e))?;
    Ok(cfg)
}

fn workers_error(section: &str, e: hdmi_workers::Error) -> ConfigError {
    match e {
        hdmi_workers::Error::InvalidConfig { field: f, problem } => {
            field(&format!("{section}.{f}"), problem)
        }
        other => field(section, other.to_string()),
    }
}

/// A name that can be part of a folder's or a task's name: letters, digits, `-` or `_`.
fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Makes each `[evaluate.variants.KIND.NAME]` table an overlay: it is merged over a copy of its
/// row's own planner table (`evaluate.planner` for `hdmi`, `evaluate.flat_planner` for `flat`,
/// `evaluate.diffuser_planner` for `diffuser`),
/// nested tables key by key, so that a variant names only the knobs it changes. Anything that is
/// not a table is left for the typed parse to refuse.
fn overlay_variants(table: &mut toml::Table) {
    let Some(toml::Value::Table(evaluate)) = table.get_mut("evaluate") else { return };
    for (kind, planner) in
        [("hdmi", "planner"), ("flat", "flat_planner"), ("diffuser", "diffuser_planner")]
    {
        let base = match evaluate.get(planner) {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => toml::Table::new(),
        };
        let Some(toml::Value::Table(variants)) = evaluate.get_mut("variants") else { return };
        let Some(toml::Value::Table(named)) = variants.get_mut(kind) else { continue };
        for (_, variant) in named.iter_mut() {
            if let toml::Value::Table(over) = variant {
                let mut merged = base.clone();
                hdmi_coordinator::sweep::merge(&mut merged, std::mem::take(over));
                *over = merged;
            }
        }
    }
}

/// A validated job: its config as written, and every stage's config typed.
#[derive(Clone, Debug)]
pub struct Job {
    /// The config, variants overlaid on their rows' planners: the resolved config the run folder
    /// and the report quote.
    pub config: JobConfig,
    /// Subgoal extraction (`[subgoals]`).
    pub extract: Option<ExtractConfig>,
    /// The flat models (`[train]`, then `[diffuser]`).
    pub flat_models: Vec<FlatModel>,
    /// HDMI's three levels (`[hdmi.*]`): goal, trajectory, inverse dynamics.
    pub levels: Vec<(Level, LevelConfig)>,
    /// Behaviour cloning (`[bc]`).
    pub bc: Option<BcConfig>,
}

/// A flat model a job trains.
#[derive(Clone, Debug)]
pub struct FlatModel {
    /// Its config section (`train`, `diffuser`).
    pub section: &'static str,
    /// Its config.
    pub config: TrainConfig,
}

impl FlatModel {
    /// The task that trains it (`train`, `train-diffuser`).
    pub fn task(&self) -> String {
        match self.section {
            "train" => names::TRAIN.to_owned(),
            other => format!("train-{other}"),
        }
    }
}

impl Job {
    /// The map episodes run on: the dataset's.
    pub fn eval_env(&self) -> Option<String> {
        eval_env(&self.config)
    }
}

/// Parses and validates a job config.
pub fn parse(text: &str, origin: &str) -> Result<Job, ConfigError> {
    let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        field("", format!("{origin}: {}", e.to_string().trim_end().replace('\n', " ")))
    })?;
    overlay_variants(&mut table);
    let cfg: JobConfig = typed(toml::Value::Table(table), "")?;
    if !valid_name(&cfg.name) {
        return Err(field("name", "must be letters, digits, `-` or `_` (it names the run folder)"));
    }
    let r = &cfg.runtime;
    for (f, v) in [
        ("runtime.workers", r.workers),
        ("runtime.threads", r.threads),
        ("runtime.worker_slots", r.worker_slots),
        ("runtime.subgoal_shards", r.subgoal_shards),
        ("runtime.max_attempts", r.max_attempts),
    ] {
        if v == 0 {
            return Err(field(f, "must be at least 1"));
        }
    }
    if let Some(d) = &cfg.dataset {
        match (&d.env, d.steps, &d.path) {
            _ if d.d4rl.is_some() => check_d4rl_dataset(&cfg, d)?,
            (Some(env), Some(steps), None) => {
                hdmi_sim::Maze::by_name(env).map_err(|e| field("dataset.env", e.to_string()))?;
                if steps == 0 {
                    return Err(field("dataset.steps", "must be at least 1"));
                }
                if r.sim_actors == 0 {
                    return Err(field(
                        "runtime.sim_actors",
                        "a generated dataset needs a sim actor",
                    ));
                }
            }
            (None, None, Some(_)) => {}
            (Some(_), None, None) => {
                return Err(field("dataset.steps", "is needed with dataset.env"));
            }
            _ => {
                return Err(field(
                    "dataset",
                    "give either env and steps (generate), path (load) or d4rl (a dataset of \
                     [d4rl])",
                ));
            }
        }
    }
    if cfg.hdmi.is_some() && cfg.subgoals.is_none() {
        return Err(field("hdmi", "trains on the hierarchical dataset: add [subgoals]"));
    }
    if let Some(e) = &cfg.evaluate {
        if cfg.hdmi.is_none() && cfg.train.is_none() && cfg.diffuser.is_none() && cfg.bc.is_none() {
            return Err(field(
                "evaluate",
                "has nothing to evaluate: add [hdmi], [train], [diffuser] and/or [bc]",
            ));
        }
        if e.episodes == 0 {
            return Err(field("evaluate.episodes", "must be at least 1"));
        }
        if e.shards == 0 || e.shards > e.episodes {
            return Err(field("evaluate.shards", "must be between 1 and evaluate.episodes"));
        }
        if e.planning_seeds == 0 {
            return Err(field("evaluate.planning_seeds", "must be at least 1"));
        }
        if let Some(v) = &e.validation {
            if v.episodes == 0 {
                return Err(field("evaluate.validation.episodes", "must be at least 1"));
            }
            if v.planning_seeds == 0 {
                return Err(field("evaluate.validation.planning_seeds", "must be at least 1"));
            }
            let shards = v.shards.unwrap_or(e.shards);
            if shards == 0 || shards > v.episodes {
                let why = "must be between 1 and evaluate.validation.episodes";
                return Err(field("evaluate.validation.shards", why));
            }
        }
        // Validation seeds (the seed plus an episode index) stay under the test split's.
        let validation_episodes = [
            e.validation.as_ref().map_or(0, |v| v.episodes * v.planning_seeds),
            e.progress.as_ref().map_or(0, |p| p.episodes),
        ];
        let last = e.seed.saturating_add(validation_episodes.into_iter().max().unwrap_or(0) as u64);
        if last >= hdmi_workers::evaluate::TEST_SEED_OFFSET {
            let why = format!(
                "with its validation episodes it must stay under {} (the test split's seeds)",
                hdmi_workers::evaluate::TEST_SEED_OFFSET
            );
            return Err(field("evaluate.seed", why));
        }
        if e.protocols.is_empty() {
            return Err(field("evaluate.protocols", "name at least one protocol"));
        }
        if r.sim_actors == 0 {
            return Err(field("runtime.sim_actors", "evaluation needs a sim actor"));
        }
        if let Some(p) = &e.progress {
            if p.every == 0 {
                return Err(field("evaluate.progress.every", "must be at least 1 step"));
            }
            if p.episodes == 0 {
                return Err(field("evaluate.progress.episodes", "must be at least 1"));
            }
        }
        e.planner.validate().map_err(|err| workers_error("evaluate.planner", err))?;
        e.flat_planner.validate().map_err(|err| workers_error("evaluate.flat_planner", err))?;
        e.diffuser_planner
            .validate()
            .map_err(|err| workers_error("evaluate.diffuser_planner", err))?;
        for (section, name, planner) in e.variants.all() {
            if !valid_name(name) {
                return Err(field(
                    &section,
                    "a variant's name must be letters, digits, `-` or `_`",
                ));
            }
            let (trained, checked) = match &planner {
                PlannerSpec::Hdmi(p) => (cfg.hdmi.is_some(), p.validate()),
                PlannerSpec::Flat(p) => (cfg.train.is_some(), p.validate()),
                PlannerSpec::Diffuser(p) => (cfg.diffuser.is_some(), p.validate()),
                PlannerSpec::Bc(_) => (cfg.bc.is_some(), Ok(())),
            };
            if !trained {
                let why =
                    "its kind's models are not trained here: add [hdmi], [train] or [diffuser]";
                return Err(field(&section, why));
            }
            checked.map_err(|err| workers_error(&section, err))?;
        }
        let Some(env) = eval_env(&cfg) else {
            return Err(field("dataset.env", "evaluation needs the map: give dataset.env"));
        };
        // Goals on a Maze2D map, return on a locomotion body.
        let locomotion = hdmi_shared::body::Body::by_name(&env).is_some();
        if let Some(p) = e.protocols.iter().find(|p| p.has_goal() == locomotion) {
            let want = if locomotion { "\"reward\"" } else { "\"single_task\" and/or \"multi2d\"" };
            let why = format!("`{}` does not apply to {env}: give {want}", p.name());
            return Err(field("evaluate.protocols", why));
        }
    }
    if cfg.dataset.is_none()
        && (cfg.subgoals.is_some()
            || cfg.train.is_some()
            || cfg.diffuser.is_some()
            || cfg.bc.is_some())
    {
        return Err(field("dataset", "is needed by [subgoals], [train], [diffuser] and [bc]"));
    }
    if let Some(sac) = &cfg.sac {
        sac.validate().map_err(|e| field("sac", e.to_string()))?;
    }
    if let Some(d) = &cfg.d4rl {
        use hdmi_shared::body::Recipe;
        let Some(sac) = &cfg.sac else {
            return Err(field("d4rl", "the datasets are made from a SAC run: add [sac]"));
        };
        if d.recipes.is_empty() {
            return Err(field("d4rl.recipes", "lists no dataset"));
        }
        if d.recipes.contains(&Recipe::MediumExpert)
            && !(d.recipes.contains(&Recipe::Medium) && d.recipes.contains(&Recipe::Expert))
        {
            let why = "medium-expert is medium's rows and expert's: list medium and expert too";
            return Err(field("d4rl.recipes", why));
        }
        if d.recipes.contains(&Recipe::MediumReplay) && sac.transitions > sac.sac.buffer_size as u64
        {
            let why = format!(
                "medium-replay needs every transition of the run in its replay buffer: \
                 sac.transitions {} is more than sac.sac.buffer_size {}",
                sac.transitions, sac.sac.buffer_size
            );
            return Err(field("d4rl.recipes", why));
        }
        for recipe in &d.recipes {
            d4rl_spec(sac, d, *recipe).validate().map_err(|e| field("d4rl", e.to_string()))?;
        }
    }
    if cfg.dataset.is_none() && cfg.sleep.is_none() && cfg.sac.is_none() {
        return Err(field(
            "",
            "the job has nothing to do: add [dataset] (and stages), [sac] or [sleep]",
        ));
    }
    let extract = cfg
        .subgoals
        .as_ref()
        .map(|t| stage_config(t, "subgoals", &[], ExtractConfig::validate))
        .transpose()?;
    let mut flat_models = Vec::new();
    for (section, t) in flat_sections(&cfg) {
        let tc: TrainConfig = stage_config(t, section, &[], TrainConfig::validate)?;
        // Diffuser's cut is at the map's fixed goal: refuse any other point.
        if let (SegmentationConfig::Diffuser { goal, .. }, Some(env)) =
            (tc.data.segmentation, eval_env(&cfg))
        {
            let fixed = hdmi_sim::Maze::by_name(&env)
                .map_err(|e| field("dataset.env", e.to_string()))?
                .goal_xy();
            if goal.iter().zip(fixed).any(|(g, f)| (f64::from(*g) - f).abs() > 1e-6) {
                return Err(field(
                    &format!("{section}.data.segmentation.goal"),
                    format!("must be {env}'s fixed goal, [{}, {}]", fixed[0], fixed[1]),
                ));
            }
        }
        flat_models.push(FlatModel { section, config: tc });
    }
    let levels: Vec<(Level, LevelConfig)> = match &cfg.hdmi {
        Some(h) => h
            .levels()
            .into_iter()
            .map(|(l, t)| {
                let section = format!("hdmi.{}", l.as_str());
                let extra = [("level", l.as_str())];
                Ok((l, stage_config(t, &section, &extra, LevelConfig::validate)?))
            })
            .collect(),
        None => Ok(Vec::new()),
    }?;
    // Reward maximizing gives the planners no goal: their models must not have learned to end at
    // one.
    if cfg.evaluate.is_some()
        && eval_env(&cfg).is_some_and(|e| hdmi_shared::body::Body::by_name(&e).is_some())
    {
        for (level, c) in &levels {
            if *level == Level::Goal && c.condition.goal {
                let why = "a locomotion task has no goal to end the subgoal sequence at: set \
                           it to false";
                return Err(field("hdmi.goal.condition.goal", why));
            }
        }
        for m in &flat_models {
            if m.config.data.inpaint_last {
                let why = "a locomotion task has no goal to inpaint: set it to false";
                return Err(field(&format!("{}.data.inpaint_last", m.section), why));
            }
        }
    }
    let bc = cfg.bc.as_ref().map(|t| stage_config(t, "bc", &[], BcConfig::validate)).transpose()?;
    Ok(Job { config: cfg, extract, flat_models, levels, bc })
}

impl HdmiSection {
    fn levels(&self) -> [(Level, &toml::Table); 3] {
        [
            (Level::Goal, &self.goal),
            (Level::Trajectory, &self.trajectory),
            (Level::InverseDynamics, &self.inverse_dynamics),
        ]
    }
}

/// The env episodes run on: the dataset's map, or the body of a D4RL locomotion dataset.
fn eval_env(cfg: &JobConfig) -> Option<String> {
    let d = cfg.dataset.as_ref()?;
    match (&d.d4rl, &cfg.sac) {
        (Some(_), Some(sac)) => Some(sac.env.name().to_owned()),
        _ => d.env.clone(),
    }
}

/// `[dataset] d4rl = RECIPE`: alone in `[dataset]`, and one of the datasets `[d4rl]` makes.
fn check_d4rl_dataset(
    cfg: &JobConfig,
    d: &super::config::DatasetConfig,
) -> Result<(), ConfigError> {
    if d.env.is_some() || d.steps.is_some() || d.path.is_some() {
        let why = "names one of the job's D4RL datasets: leave out env, steps and path";
        return Err(field("dataset.d4rl", why));
    }
    let Some(recipe) = d.d4rl else { return Ok(()) };
    match &cfg.d4rl {
        Some(made) if made.recipes.contains(&recipe) => Ok(()),
        Some(_) => {
            Err(field("dataset.d4rl", format!("{recipe} is not among d4rl.recipes: add it there")))
        }
        None => Err(field("dataset.d4rl", "is made by the job's [sac] and [d4rl]: add them")),
    }
}

/// The flat models' config sections, as (section, table).
fn flat_sections(cfg: &JobConfig) -> impl Iterator<Item = (&'static str, &toml::Table)> {
    [("train", &cfg.train), ("diffuser", &cfg.diffuser)]
        .into_iter()
        .filter_map(|(section, t)| Some((section, t.as_ref()?)))
}

/// The `d4rl` task spec of `recipe` in a job with `[sac]` and `[d4rl]`.
pub(super) fn d4rl_spec(
    sac: &hdmi_workers::sac::task::SacSpec,
    d: &super::config::D4rlConfig,
    recipe: hdmi_shared::body::Recipe,
) -> hdmi_workers::d4rl::D4rlSpec {
    hdmi_workers::d4rl::D4rlSpec {
        env: sac.env,
        recipe,
        transitions: d.transitions,
        envs: d.envs,
        seed: d.seed,
        medium_fraction: d.medium_fraction,
    }
}
