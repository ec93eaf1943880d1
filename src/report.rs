//! The `report` task: `report.md`, `report.json` and PNG figures for a finished pipeline, written
//! into the task's folder from its inputs (every other task of the job):
//!
//! - the config, the dataset, and the time and steps of every stage;
//! - the score table in the layout of the paper's Table 5: our rows (mean ± standard error of
//!   100 × normalized return over episodes) beside the published numbers, quoted with their
//!   source, and the reference rows measured on this env (random policy, D4RL's controller recipe,
//!   the re-planning expert);
//! - the score during training of every `progress-*` task (`[evaluate.progress]`), by step;
//! - `figures/learning_curves.png` (the loss of every training task) and `figures/episodes.png`
//!   (the maze with the first subgoal plan and the executed path of a few of HDMI's episodes,
//!   like Fig. 8).
//!
//! The worker role runs it ([`ReportExecutor`] wraps the worker's executor), because the report
//! needs the maps and the figures, which live in this binary.

use std::cmp::Reverse;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;

use hdmi_shared::agent::{Executor, TaskContext};
use hdmi_shared::runtime::Assignment;
use hdmi_shared::task::{TaskError, TaskKind, names};
use hdmi_workers::evaluate::{EpisodeRecord, Split, mean_stderr};
use hdmi_workers::planner::{AimCounts, Tracking};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::figures::{CurveFigure, MazeFigure};

/// The published numbers the table quotes: (protocol, Maze2D map or D4RL dataset, Diffuser,
/// Decision Diffuser, HDMI), mean ± standard error (NaN where the paper gives none).
type Published = (&'static str, &'static str, [(f64, f64); 3]);

/// See [`Published`]. Table 3's Diffuser column has no standard errors (reference/locomotion.md
/// §1: it is Diffuser's numbers as the Decision Diffuser paper re-quotes them).
const PUBLISHED: [Published; 15] = [
    ("single_task", "maze2d-umaze", [(113.9, 3.1), (116.2, 2.7), (120.1, 2.5)]),
    ("single_task", "maze2d-medium", [(121.5, 2.7), (122.3, 2.1), (121.8, 1.6)]),
    ("single_task", "maze2d-large", [(123.0, 6.4), (125.9, 1.6), (128.6, 2.9)]),
    ("multi2d", "maze2d-umaze", [(128.9, 1.8), (128.2, 2.1), (131.3, 1.8)]),
    ("multi2d", "maze2d-medium", [(127.2, 3.4), (129.7, 2.7), (131.6, 1.9)]),
    ("multi2d", "maze2d-large", [(132.1, 5.8), (130.5, 4.2), (135.4, 2.5)]),
    ("reward", "halfcheetah-medium-expert-v2", [(79.8, NAN), (90.6, 1.3), (92.1, 1.4)]),
    ("reward", "hopper-medium-expert-v2", [(107.2, NAN), (111.8, 1.8), (113.5, 0.9)]),
    ("reward", "walker2d-medium-expert-v2", [(108.4, NAN), (108.8, 1.7), (107.9, 1.2)]),
    ("reward", "halfcheetah-medium-v2", [(44.2, NAN), (49.1, 1.0), (48.0, 0.9)]),
    ("reward", "hopper-medium-v2", [(58.5, NAN), (79.3, 3.6), (76.4, 2.6)]),
    ("reward", "walker2d-medium-v2", [(79.7, NAN), (82.5, 1.4), (79.9, 1.8)]),
    ("reward", "halfcheetah-medium-replay-v2", [(42.2, NAN), (39.3, 4.1), (44.9, 2.0)]),
    ("reward", "hopper-medium-replay-v2", [(96.8, NAN), (100.0, 0.7), (99.6, 1.5)]),
    ("reward", "walker2d-medium-replay-v2", [(61.2, NAN), (75.0, 4.3), (80.7, 2.1)]),
];

const NAN: f64 = f64::NAN;

/// Where [`PUBLISHED`] comes from.
const PUBLISHED_SOURCE: &str = "HDMI paper (ICML 2023), Table 5 (Maze2D) and Table 3 (D4RL \
                                locomotion, on D4RL's own files): Diffuser, DD and HDMI columns";

/// The name of the report in its task folder.
pub const REPORT_MD: &str = "report.md";

hdmi_shared::task_kinds! {
    /// The `report` task kind: its inputs are every other task of the job.
    /// Version 1: action tracking (`next_state_miss`) and episode lengths per row.
    Report = "report" { version: 1, spec: ReportSpec, summary: ReportSummary }
}

/// A `report` task's spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportSpec {
    /// The job's name (the report's title).
    pub name: String,
    /// The job's resolved config, quoted in the report.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<Value>,
    /// The code version of every other task of the job, by task name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub tasks: BTreeMap<String, TaskCode>,
}

/// Which code a task's result comes from: its kind and the kind's version
/// ([`TaskKind::VERSION`], part of its content address).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskCode {
    /// The task's kind.
    pub kind: String,
    /// The kind's code version.
    pub version: u32,
}

/// The code this binary was built from, as `report.json` records it.
fn build_code_version() -> Value {
    json!({
        "commit": env!("HDMI_GIT_COMMIT"),
        "dirty": env!("HDMI_GIT_DIRTY") == "true",
    })
}

/// A `report` task's summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReportSummary {
    /// `report.md`.
    pub report: std::path::PathBuf,
    /// The score table's rows, as `report.json` has them.
    pub scores: Vec<Value>,
    /// Each row's mean score by `ROW/PROTOCOL` (validation and reference rows; the test rows'
    /// by `test/ROW/PROTOCOL`): what a sweep's objective names (`HDMI/single_task`).
    pub metrics: BTreeMap<String, f64>,
}

/// The worker's executor plus the `report` kind.
pub struct ReportExecutor {
    /// The worker's own kinds.
    pub inner: Arc<dyn Executor>,
}

impl Executor for ReportExecutor {
    fn kinds(&self) -> Vec<String> {
        let mut k = self.inner.kinds();
        k.push(Report::KIND.into());
        k
    }

    fn run(&self, task: &Assignment, ctx: &TaskContext) -> Result<Value, TaskError> {
        if task.kind == Report::KIND {
            ctx.progress(0.0, 1.0, "report");
            let summary = write(task).map_err(|e| TaskError::Failed(format!("{e:#}")))?;
            ctx.progress(1.0, 1.0, "report");
            serde_json::to_value(summary).map_err(TaskError::failed)
        } else {
            self.inner.run(task, ctx)
        }
    }
}

/// One row of the score table.
#[derive(Default)]
struct Row {
    label: String,
    protocol: String,
    /// Test or validation episodes; none for the reference rows (the reference policies' own
    /// episodes).
    split: Option<Split>,
    /// Over all its episodes, every planning seed's.
    mean: f64,
    stderr: f64,
    episodes: usize,
    /// The mean score of each planning seed, in seed order (none for the reference rows).
    seed_means: Vec<f64>,
    /// Episodes that reached the goal (none counted for the reference rows).
    reached: Option<u64>,
    /// Over its episodes, the steps whose action followed a plan and those that aimed at the
    /// plan's inpainted end (its subgoal or goal) rather than a planned state.
    aims: AimCounts,
    /// Over its episodes, the next observations against the planned states aimed at.
    tracking: Tracking,
    /// Its episodes' lengths and subgoals reached (from their records).
    lengths: Lengths,
}

/// One row's evaluation shards, summed.
#[derive(Default)]
struct Tally {
    /// Episode scores by planning seed.
    by_seed: BTreeMap<u64, Vec<f64>>,
    reached: u64,
    aims: AimCounts,
    tracking: Tracking,
    lengths: Lengths,
}

/// Over a row's recorded episodes: how many, their env steps and the subgoals reached.
#[derive(Clone, Copy, Debug, Default)]
struct Lengths {
    episodes: u64,
    steps: u64,
    subgoals: u64,
}

/// A summary's field `key` as `T`, or `T`'s default where the summary (one written by older
/// code) has none.
fn field_or_default<T: serde::de::DeserializeOwned + Default>(summary: &Value, key: &str) -> T {
    summary.get(key).and_then(|v| serde_json::from_value(v.clone()).ok()).unwrap_or_default()
}

fn read_jsonl(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .map(|t| t.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
        .unwrap_or_default()
}

fn fmt_score(mean: f64, stderr: f64) -> String {
    if stderr.is_nan() && !mean.is_nan() {
        return format!("{mean:.1}");
    }
    format!("{mean:.1} ± {stderr:.1}")
}

/// Writes the report for `task` and returns its summary.
pub fn write(task: &Assignment) -> anyhow::Result<ReportSummary> {
    let out = &task.out;
    std::fs::create_dir_all(out.join("figures"))?;
    let spec = task.spec_of::<Report>()?;
    let spec_name = spec.name;
    // Stage times and steps.
    let mut stages = Vec::new();
    for (name, art) in &task.inputs {
        let s = &art.summary;
        stages.push(json!({
            "task": name,
            "seconds": s.get("seconds").and_then(Value::as_f64),
            "step": s.get("step").and_then(Value::as_u64),
            "cached_output": art.out,
        }));
    }
    // Scores: evaluation shards grouped by (split, label, protocol), then by planning seed; the
    // test split first.
    let mut groups: BTreeMap<(Reverse<Split>, String, String), Tally> = BTreeMap::new();
    let mut speed = Vec::new();
    let mut env = String::new();
    let evaluations = task.inputs.iter().filter(|(n, _)| {
        n.starts_with(names::EVALUATE_PREFIX) || n.starts_with(names::VALIDATE_PREFIX)
    });
    for (name, art) in evaluations {
        let s = &art.summary;
        let label = s.get("label").and_then(Value::as_str).unwrap_or(name).to_owned();
        let protocol = s.get("protocol").and_then(Value::as_str).unwrap_or("?").to_owned();
        // Summaries written before splits existed are validation episodes.
        let split: Split = field_or_default(s, "split");
        env = s.get("env").and_then(Value::as_str).unwrap_or_default().to_owned();
        let scores: Vec<f64> = s
            .get("scores")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        let seed = s.get("planning_seed").and_then(Value::as_u64).unwrap_or(0);
        let group = groups.entry((Reverse(split), label, protocol)).or_default();
        group.by_seed.entry(seed).or_default().extend(scores);
        group.reached += s.get("reached_goal").and_then(Value::as_u64).unwrap_or(0);
        // Summaries written before aims were counted have none.
        let aims: AimCounts = field_or_default(s, "aims");
        group.aims.decisions += aims.decisions;
        group.aims.at_end += aims.at_end;
        let tracking: Tracking = field_or_default(s, "tracking");
        group.tracking.merge(tracking);
        if let Some(file) = s.get("episodes_file").and_then(Value::as_str) {
            for e in read_jsonl(Path::new(file)) {
                group.lengths.episodes += 1;
                group.lengths.steps += e["steps"].as_u64().unwrap_or(0);
                group.lengths.subgoals += e["subgoals_used"].as_u64().unwrap_or(0);
            }
        }
        speed.push(json!({
            "task": name,
            "env_steps_per_second": s.get("env_steps_per_second"),
            "decisions_per_second_per_env": s.get("decisions_per_second_per_env"),
            "episodes": s.get("episodes"),
            "route": s.get("route"),
        }));
    }
    let mut rows: Vec<Row> = groups
        .into_iter()
        .map(|((Reverse(split), label, protocol), tally)| {
            let Tally { by_seed, reached, aims, tracking, lengths } = tally;
            let scores: Vec<f64> = by_seed.values().flatten().copied().collect();
            let seed_means = by_seed.values().map(|s| mean_stderr(s).0).collect();
            let (mean, stderr) = mean_stderr(&scores);
            // The reward protocol has no goal to reach.
            let reached = (protocol != "reward").then_some(reached);
            let (split, episodes) = (Some(split), scores.len());
            Row {
                label,
                protocol,
                split,
                mean,
                stderr,
                episodes,
                seed_means,
                reached,
                aims,
                tracking,
                lengths,
            }
        })
        .collect();
    let mut reference = Value::Null;
    if let Some(r) = task.inputs.get(names::REFERENCE) {
        let s = &r.summary;
        reference = s.clone();
        let refs = hdmi_shared::score::RefScores {
            min: s.get("ref_min").and_then(Value::as_f64).unwrap_or(0.0),
            max: s.get("ref_max").and_then(Value::as_f64).unwrap_or(1.0),
        };
        for (key, label) in [
            ("random", "Random policy"),
            ("controller_recipe", "D4RL controller recipe"),
            ("replanning_expert", "Re-planning expert"),
        ] {
            if let Some(st) = s.get(key) {
                let mean = st.get("mean").and_then(Value::as_f64).unwrap_or(f64::NAN);
                let se = st.get("stderr").and_then(Value::as_f64).unwrap_or(f64::NAN);
                rows.push(Row {
                    label: label.into(),
                    protocol: "single_task".into(),
                    split: None,
                    mean: refs.normalize(mean),
                    stderr: refs.normalize_spread(se),
                    episodes: st.get("episodes").and_then(Value::as_u64).unwrap_or(0) as usize,
                    ..Row::default()
                });
            }
        }
        if env.is_empty() {
            env = s.get("env").and_then(Value::as_str).unwrap_or_default().to_owned();
        }
    }
    // A locomotion job's reference row: its dataset's own episodes (the `d4rl-*` task that made
    // it), whose D4RL name the published rows are looked up by.
    let dataset_sha = task.inputs.get(names::DATASET).and_then(|d| d.summary.get("sha256"));
    let made = task.inputs.iter().find(|(n, a)| {
        n.starts_with(names::D4RL_PREFIX)
            && dataset_sha.is_some()
            && a.summary.get("sha256") == dataset_sha
    });
    if let Some((_, art)) = made {
        let s = &art.summary;
        if let Some(name) = s.get("env").and_then(Value::as_str) {
            env = name.to_owned();
        }
        let normalized = &s["returns"]["normalized"];
        let episodes = s["returns"]["episodes"].as_u64().unwrap_or(0) as usize;
        if let (Some(mean), Some(std)) = (normalized["mean"].as_f64(), normalized["std"].as_f64()) {
            rows.push(Row {
                label: "Dataset (its episodes)".into(),
                protocol: "reward".into(),
                split: None,
                mean,
                stderr: std / (episodes.max(1) as f64).sqrt(),
                episodes,
                ..Row::default()
            });
        }
    }
    // Scores during training.
    let progress: Vec<Value> = task
        .inputs
        .iter()
        .filter(|(n, _)| n.starts_with(names::PROGRESS_PREFIX))
        .map(|(name, art)| {
            let s = &art.summary;
            json!({ "task": name, "label": s["label"], "protocol": s["protocol"], "episodes": s["episodes"], "curve": s["curve"] })
        })
        .collect();
    // What the extraction made: per cluster, its trajectories, subgoals, the env steps between
    // them, its return label and the returns of the trajectories that share its sequence.
    let subgoals: Vec<Value> = task
        .inputs
        .get(names::ASSEMBLE)
        .and_then(|a| hdmi_workers::hierarchy::store::read_manifest(&a.out).ok())
        .map(|m| m.clusters.iter().filter_map(|c| serde_json::to_value(c).ok()).collect())
        .unwrap_or_default();
    // Learning curves.
    let mut curves = Vec::new();
    let mut figure = CurveFigure::new(&format!("{spec_name}: training losses"), "loss (log scale)");
    let order = [
        names::TRAIN_GOAL,
        names::TRAIN_TRAJECTORY,
        names::TRAIN_INVERSE,
        names::TRAIN,
        names::TRAIN_DIFFUSER,
        names::TRAIN_BC,
        names::CRITIC,
    ];
    for (colour, name) in order.iter().enumerate() {
        let Some(art) = task.inputs.get(*name) else { continue };
        let points: Vec<(f64, f64)> = read_jsonl(&art.out.join("metrics.jsonl"))
            .iter()
            .filter_map(|m| Some((m.get("step")?.as_f64()?, m.get("loss")?.as_f64()?)))
            .collect();
        if points.is_empty() {
            continue;
        }
        figure.series(name, &points, colour);
        let last = points.last().map_or(f64::NAN, |p| p.1);
        curves.push(
            json!({ "task": name, "colour": colour, "points": points.len(), "final_loss": last }),
        );
    }
    let curves_png = out.join("figures/learning_curves.png");
    let have_curves = !curves.is_empty() && figure.save(&curves_png).is_ok();
    // The maze with plans and paths.
    let episodes_png = out.join("figures/episodes.png");
    let mut drawn = 0;
    let episodes_from = episodes_to_draw(task);
    if let Ok(maze) = hdmi_sim::maps::Maze::by_name(&env) {
        let first = episodes_from.and_then(|n| task.inputs[n].summary["episodes_file"].as_str());
        if let Some(file) = first {
            let from = episodes_from.map(|n| &task.inputs[n].summary);
            let what = |key: &str| from.and_then(|s| s[key].as_str()).unwrap_or("?").to_owned();
            let title =
                format!("{env}: {} ({}), the first test episodes", what("label"), what("protocol"));
            let mut fig =
                MazeFigure::new(&maze.grid, &title, "executed path", "first subgoal plan");
            for (i, rec) in read_jsonl(Path::new(file)).iter().enumerate() {
                let Ok(r) = serde_json::from_value::<EpisodeRecord>(rec.clone()) else { continue };
                if r.path.is_empty() {
                    continue;
                }
                fig.trajectory(&r.path, i);
                if !r.first_plan.is_empty() {
                    fig.subgoals(&r.first_plan, i);
                }
                drawn += 1;
            }
            if drawn > 0 {
                fig.save(&episodes_png)?;
            }
        }
    }
    // report.json and report.md.
    let table: Vec<Value> = rows
        .iter()
        .map(|r| {
            let split = r.split.map_or("reference", Split::name);
            let mut row = json!({ "row": r.label, "protocol": r.protocol, "split": split, "mean": r.mean, "stderr": r.stderr, "episodes": r.episodes });
            if let Some(reached) = r.reached {
                row["reached_goal"] = json!(reached);
            }
            if r.aims.decisions > 0 {
                row["aims"] = json!(r.aims);
            }
            if let Some(miss) = r.tracking.rms_miss() {
                row["next_state_miss"] = json!(miss);
            }
            if r.lengths.episodes > 0 {
                let per = |n: u64| n as f64 / r.lengths.episodes as f64;
                row["mean_episode_steps"] = json!(per(r.lengths.steps));
                row["subgoals_per_episode"] = json!(per(r.lengths.subgoals));
            }
            if r.seed_means.len() > 1 {
                let (mean, stderr) = mean_stderr(&r.seed_means);
                row["planning_seeds"] = json!({ "means": r.seed_means, "mean": mean, "stderr": stderr });
            }
            row
        })
        .collect();
    let published: Vec<Value> = PUBLISHED
        .iter()
        .filter(|p| p.1 == env)
        .map(|(protocol, map, v)| json!({ "protocol": protocol, "map": map, "diffuser": v[0], "decision_diffuser": v[1], "hdmi": v[2] }))
        .collect();
    let dataset = task.inputs.get(names::DATASET).map(|d| d.summary.clone());
    let report = json!({
        "name": spec_name,
        "env": env,
        "dataset": dataset,
        "config": spec.config,
        "code": { "report": build_code_version(), "tasks": spec.tasks },
        "stages": stages,
        "scores": table,
        "published": { "source": PUBLISHED_SOURCE, "rows": published },
        "reference": reference,
        "planner_speed": speed,
        "chosen_on_validation": chosen_on_validation(&rows),
        "progress": progress,
        "learning_curves": curves,
        "subgoals": subgoals,
        "figures": {
            "learning_curves": have_curves.then_some(&curves_png),
            "episodes": (drawn > 0).then_some(&episodes_png),
            "episodes_from": episodes_from.filter(|_| drawn > 0),
        },
    });
    hdmi_shared::fs::write_atomic(
        &out.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    let md = markdown(&spec_name, &env, &report, &rows);
    hdmi_shared::fs::write_atomic(&out.join(REPORT_MD), md.as_bytes())?;
    // The rows' means by `ROW/PROTOCOL` (validation and reference rows) and
    // `test/ROW/PROTOCOL`: what a sweep's objective names (`HDMI/single_task`, never a test row).
    let metrics = rows
        .iter()
        .map(|r| {
            let prefix = if r.split == Some(Split::Test) { TEST_METRIC_PREFIX } else { "" };
            (format!("{prefix}{}/{}", r.label, r.protocol), r.mean)
        })
        .collect();
    Ok(ReportSummary { report: out.join(REPORT_MD), scores: table, metrics })
}

/// Each row family's choice on the validation split: a main row and its guidance variants (those
/// named `w` and digits: `HDMI`, `HDMI (w12)`, `HDMI (w16)`, …) are one family per protocol, and
/// the member with the best validation mean is the one whose test score is quoted (the paper
/// picks its guidance scale per task; we pick on validation episodes only, never on the test
/// ones). Other variants are rows of their own; families with no validation rows choose nothing.
fn chosen_on_validation(rows: &[Row]) -> Vec<Value> {
    let family = |label: &str| -> Option<String> {
        let Some((base, variant)) = label.split_once(" (") else { return Some(label.to_owned()) };
        let name = variant.strip_suffix(')')?;
        let guidance = name.len() > 1
            && name.starts_with('w')
            && name[1..].chars().all(|c| c.is_ascii_digit());
        guidance.then(|| base.to_owned())
    };
    let mut best: BTreeMap<(String, String), &Row> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.split == Some(Split::Validation) && !r.mean.is_nan()) {
        let Some(family) = family(&r.label) else { continue };
        let key = (family, r.protocol.clone());
        match best.get(&key) {
            Some(b) if b.mean >= r.mean => {}
            _ => {
                best.insert(key, r);
            }
        }
    }
    best.into_iter()
        .filter_map(|((family, protocol), v)| {
            // A choice with no test row of its own has no score to quote.
            let test = rows.iter().find(|r| {
                r.split == Some(Split::Test) && r.label == v.label && r.protocol == protocol
            })?;
            let (test_mean, test_stderr) = match test.seed_means.len() {
                0 | 1 => (test.mean, test.stderr),
                _ => mean_stderr(&test.seed_means),
            };
            Some(json!({
                "family": family,
                "protocol": protocol,
                "row": v.label,
                "validation_mean": v.mean,
                "test_mean": test_mean,
                "test_stderr": test_stderr,
            }))
        })
        .collect()
}

/// How a report metric of a test-split row begins (`test/HDMI/single_task`): sweeps refuse to
/// read it.
pub const TEST_METRIC_PREFIX: &str = "test/";

/// The evaluation task whose first episodes the maze figure draws: HDMI's first single-task
/// shard if the job has one, else the first main row's (flat, then Diffuser-style), else any
/// evaluation with recorded episodes.
fn episodes_to_draw(task: &Assignment) -> Option<&str> {
    const PREFERRED: [&str; 6] = [
        "evaluate-hdmi-single-0",
        "evaluate-hdmi-multi2d-0",
        "evaluate-flat-single-0",
        "evaluate-flat-multi2d-0",
        "evaluate-diffuser-single-0",
        "evaluate-diffuser-multi2d-0",
    ];
    let rank = |name: &str| PREFERRED.iter().position(|p| *p == name).unwrap_or(PREFERRED.len());
    task.inputs
        .iter()
        .filter(|(n, a)| {
            n.starts_with(names::EVALUATE_PREFIX) && a.summary["episodes_file"].is_string()
        })
        .min_by_key(|(n, _)| rank(n))
        .map(|(n, _)| n.as_str())
}

/// A score table as Markdown lines: each row over its planning seeds (when it has several) and
/// over its pooled episodes, then (with `published`) the published rows for `env`.
fn score_table(env: &str, rows: &[&Row], published: bool) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| Protocol | Row | Over planning seeds | Seeds' means | Episodes pooled | Episodes | Reached the goal | Aimed at the plan's end | Next-state miss |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let (over_seeds, means) = if r.seed_means.len() > 1 {
            let (mean, stderr) = mean_stderr(&r.seed_means);
            let means: Vec<String> = r.seed_means.iter().map(|m| format!("{m:.1}")).collect();
            (fmt_score(mean, stderr), means.join(", "))
        } else {
            ("—".into(), "—".into())
        };
        let pooled = fmt_score(r.mean, r.stderr);
        let reached = r.reached.map_or("—".to_owned(), |n| n.to_string());
        let aims = match r.aims {
            AimCounts { decisions: 0, .. } => "—".to_owned(),
            AimCounts { decisions, at_end } => {
                format!("{:.0} %", 100.0 * at_end as f64 / decisions as f64)
            }
        };
        let miss = r.tracking.rms_miss().map_or("—".to_owned(), |m| format!("{m:.3}"));
        let _ = writeln!(
            s,
            "| {} | {} | {over_seeds} | {means} | {pooled} | {} | {reached} | {aims} | {miss} |",
            r.protocol, r.label, r.episodes
        );
    }
    if published {
        for (protocol, _, v) in PUBLISHED.iter().filter(|p| p.1 == env) {
            let names = match *protocol {
                "reward" => [
                    "Diffuser (published, as the paper quotes it; D4RL's own file)",
                    "DD (published; inverse dynamics; D4RL's own file)",
                    "HDMI (published; Alg. 3, inverse dynamics; D4RL's own file)",
                ],
                _ => [
                    "Diffuser (published; plans once, tracking rule)",
                    "DD (published; inverse dynamics)",
                    "HDMI (published; Alg. 5, inverse dynamics)",
                ],
            };
            for (name, (m, e)) in names.iter().zip(v) {
                let score = fmt_score(*m, *e);
                let _ = writeln!(s, "| {protocol} | {name} | {score} | — | — | — | — | — | — |");
            }
        }
    }
    s
}

fn markdown(name: &str, env: &str, report: &Value, rows: &[Row]) -> String {
    let mut s = String::new();
    // A job may hold only a baseline (configs/*-diffuser-laptop.toml): the title names the job.
    let _ = writeln!(s, "# {name} on {env}\n");
    let code = &report["code"]["report"];
    let dirty = if code["dirty"] == true { ", with uncommitted changes" } else { "" };
    let _ = writeln!(
        s,
        "Code: commit `{}`{dirty}; each task's kind version is in `report.json` (`code.tasks`).\n",
        code["commit"].as_str().unwrap_or("unknown")
    );
    let published = if PUBLISHED.iter().any(|p| p.1 == env) {
        format!(" Published rows: {PUBLISHED_SOURCE}, each beside the rows made the same way.")
    } else {
        String::new()
    };
    let _ = writeln!(
        s,
        "## Scores: test split\n\n100 × D4RL-normalized return on the test episodes, which \
         nothing is tuned on. Each row's action rule is in its name or in the config. With \
         several planning seeds: the mean ± standard error over the seeds' means (the paper's \
         measure), and beside it over all their episodes pooled.{published} Reference rows \
         (Maze2D: the random policy, D4RL's controller recipe, the re-planning expert; \
         locomotion: the dataset's own episodes) are measured on this env over their own \
         episodes. \"Aimed at the plan's end\": the share of a row's \
         plan-following steps whose aim point was its plan's inpainted end (the subgoal, or for \
         the flat rows the goal) rather than a state its model planned. \"Next-state miss\": \
         action tracking, the root mean square over its steps of the distance from the state \
         reached to the planned state its action aimed at one env step on (raw observation \
         units; rows whose action rule aims elsewhere, and policies that plan no states, \
         have none).\n"
    );
    let test: Vec<&Row> = rows.iter().filter(|r| r.split != Some(Split::Validation)).collect();
    s.push_str(&score_table(env, &test, true));
    let chosen = report["chosen_on_validation"].as_array().map(Vec::as_slice).unwrap_or_default();
    if !chosen.is_empty() {
        let _ = writeln!(
            s,
            "\nChosen on the validation split (the family member with the best validation mean; \
             its test score over planning seeds):\n\n| Protocol | Family | Chosen row | \
             Validation | Test |\n|---|---|---|---|---|"
        );
        for c in chosen {
            let f = |k: &str| c[k].as_f64().unwrap_or(f64::NAN);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.1} | {} |",
                c["protocol"].as_str().unwrap_or("?"),
                c["family"].as_str().unwrap_or("?"),
                c["row"].as_str().unwrap_or("?"),
                f("validation_mean"),
                fmt_score(f("test_mean"), f("test_stderr"))
            );
        }
    }
    // Locomotion episodes end where the body falls: how long each row's last.
    let ending: Vec<&&Row> =
        test.iter().filter(|r| r.protocol == "reward" && r.lengths.episodes > 0).collect();
    if !ending.is_empty() {
        let _ = writeln!(
            s,
            "\nEpisode lengths on the test split (an episode ends at the body's fall or at 1,000 \
             steps):\n\n| Row | Mean env steps | Subgoals reached per episode | Env steps per \
             subgoal |\n|---|---|---|---|"
        );
        for r in ending {
            let l = r.lengths;
            let per_subgoal = match l.subgoals {
                0 => "—".to_owned(),
                n => format!("{:.1}", l.steps as f64 / n as f64),
            };
            let _ = writeln!(
                s,
                "| {} | {:.1} | {:.1} | {per_subgoal} |",
                r.label,
                l.steps as f64 / l.episodes as f64,
                l.subgoals as f64 / l.episodes as f64
            );
        }
    }
    let validation: Vec<&Row> =
        rows.iter().filter(|r| r.split == Some(Split::Validation)).collect();
    if !validation.is_empty() {
        let _ = writeln!(
            s,
            "\n## Scores: validation split\n\nThe same rows on the validation episodes: what \
             tuning and sweeps read (metrics `ROW/PROTOCOL`; the test rows' are \
             `test/ROW/PROTOCOL`).\n"
        );
        s.push_str(&score_table(env, &validation, false));
    }
    for p in report["progress"].as_array().into_iter().flatten() {
        let _ = writeln!(
            s,
            "\n## Score during training: {} ({}, {} episodes per evaluation)\n\n\
             Step: the slowest training task's, while any trains.\n\n\
             | Step | Score | Checkpoints |\n|---|---|---|",
            p["label"].as_str().unwrap_or("?"),
            p["protocol"].as_str().unwrap_or("?"),
            p["episodes"]
        );
        for point in p["curve"].as_array().into_iter().flatten() {
            let checkpoints: Vec<String> = point["checkpoints"]
                .as_object()
                .into_iter()
                .flatten()
                .map(|(task, step)| format!("{task} {step}"))
                .collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                point["step"],
                fmt_score(
                    point["score"].as_f64().unwrap_or(f64::NAN),
                    point["stderr"].as_f64().unwrap_or(f64::NAN)
                ),
                checkpoints.join(", ")
            );
        }
    }
    let clusters = report["subgoals"].as_array().map(Vec::as_slice).unwrap_or_default();
    if !clusters.is_empty() {
        let _ = writeln!(
            s,
            "\n## Subgoals\n\nPer cluster of the extraction: its trajectories, the subgoals of \
             its sequence, the env steps between consecutive subgoals along its trajectories \
             (min / mean / max), its return label y (the best normalized return among them) and \
             the normalized returns of the trajectories that share the sequence (min / mean / \
             max; returns min-max normalized over the dataset's episodes).\n\n\
             | Cluster | Trajectories | Subgoals | Env steps between subgoals | y | Trajectories' returns |\n\
             |---|---|---|---|---|---|"
        );
        for c in clusters {
            let triple = |v: &Value, digits: usize| match v.as_array() {
                Some(a) if a.len() == 3 => {
                    let x: Vec<String> = a
                        .iter()
                        .map(|x| format!("{:.digits$}", x.as_f64().unwrap_or(f64::NAN)))
                        .collect();
                    x.join(" / ")
                }
                _ => "—".to_owned(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {:.1} | {} | {:.2} | {} |",
                c["cluster"],
                c["trajectories"],
                c["subgoals"].as_f64().unwrap_or(f64::NAN),
                triple(&c["segment_steps"], 0),
                c["return_label"].as_f64().unwrap_or(f64::NAN),
                triple(&c["member_returns"], 2)
            );
        }
    }
    let _ = writeln!(s, "\n## Stages\n\n| Task | Seconds | Steps |\n|---|---|---|");
    for st in report["stages"].as_array().into_iter().flatten() {
        let secs = st["seconds"].as_f64().map_or("—".into(), |v| format!("{v:.1}"));
        let step = st["step"].as_u64().map_or("—".into(), |v| v.to_string());
        let _ = writeln!(s, "| {} | {secs} | {step} |", st["task"].as_str().unwrap_or("?"));
    }
    let _ = writeln!(s, "\n## Planner speed\n\n| Task | Env steps/s | Decisions/s per env |");
    let _ = writeln!(s, "|---|---|---|");
    for p in report["planner_speed"].as_array().into_iter().flatten() {
        let f = |k: &str| p[k].as_f64().map_or("—".into(), |v| format!("{v:.1}"));
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            p["task"].as_str().unwrap_or("?"),
            f("env_steps_per_second"),
            f("decisions_per_second_per_env")
        );
    }
    let _ = writeln!(s, "\n## Figures\n");
    for c in report["learning_curves"].as_array().into_iter().flatten() {
        let _ = writeln!(
            s,
            "- learning curve of `{}` (final loss {:.4})",
            c["task"].as_str().unwrap_or("?"),
            c["final_loss"].as_f64().unwrap_or(f64::NAN)
        );
    }
    if report["figures"]["learning_curves"].is_string() {
        let _ = writeln!(s, "\n![learning curves](figures/learning_curves.png)");
    }
    if report["figures"]["episodes"].is_string() {
        let _ = writeln!(
            s,
            "\n![episodes](figures/episodes.png)\n\nThe first evaluation episodes: executed paths \
             (thin lines) and the first plan (dots; square = start, ring = goal), from `{}`.",
            report["figures"]["episodes_from"].as_str().unwrap_or("?")
        );
    }
    let _ = writeln!(s, "\n## Dataset\n\n```json\n{:#}\n```", report["dataset"]);
    let _ = writeln!(s, "\n## Config\n\n```json\n{:#}\n```", report["config"]);
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdmi_shared::runtime::InputArtifact;

    fn evaluation(label: &str, seed: Option<u64>, split: &str, scores: &[f64]) -> InputArtifact {
        let mut summary = json!({ "label": label, "env": "maze2d-umaze", "protocol": "single_task", "scores": scores });
        if let Some(seed) = seed {
            summary["planning_seed"] = json!(seed);
        }
        if !split.is_empty() {
            summary["split"] = json!(split);
        }
        InputArtifact { task_id: 1, out: "/nonexistent".into(), key: String::new(), summary }
    }

    #[test]
    fn rows_pool_the_planning_seeds_give_the_spread_of_their_means_and_keep_splits_apart() {
        let dir = tempfile::tempdir().unwrap();
        let inputs = BTreeMap::from([
            (
                "evaluate-hdmi-single-0".to_owned(),
                evaluation("HDMI", Some(0), "test", &[10.0, 20.0]),
            ),
            ("evaluate-hdmi-single-1".to_owned(), evaluation("HDMI", Some(0), "test", &[30.0])),
            (
                "evaluate-hdmi-single-2".to_owned(),
                evaluation("HDMI", Some(1), "test", &[40.0, 50.0]),
            ),
            // A summary written before planning seeds and splits: one seed, validation episodes.
            (
                "validate-flat-single-0".to_owned(),
                evaluation("Flat diffuser", None, "", &[1.0, 3.0]),
            ),
            (
                "validate-hdmi-single-0".to_owned(),
                evaluation("HDMI", Some(0), "validation", &[7.0]),
            ),
        ]);
        let task = Assignment {
            task_id: 2,
            attempt: 1,
            job_id: 1,
            name: "report".into(),
            kind: "report".into(),
            spec: json!({ "name": "j" }),
            inputs,
            out: dir.path().to_owned(),
        };
        let summary = write(&task).unwrap();
        let row = |label: &str, split: &str| {
            summary
                .scores
                .iter()
                .find(|r| r["row"] == label && r["split"] == split)
                .unwrap()
                .clone()
        };
        let hdmi = row("HDMI", "test");
        assert_eq!((hdmi["episodes"].clone(), hdmi["mean"].clone()), (json!(5), json!(30.0)));
        // Seed means 20 and 45: their mean 32.5, and for two values the standard error is half
        // their difference.
        assert_eq!(
            hdmi["planning_seeds"],
            json!({ "means": [20.0, 45.0], "mean": 32.5, "stderr": 12.5 })
        );
        assert_eq!(row("HDMI", "validation")["mean"], json!(7.0));
        let flat = row("Flat diffuser", "validation");
        assert_eq!(flat["mean"], json!(2.0));
        assert!(flat.get("planning_seeds").is_none(), "{flat}");
        // Sweeps read validation rows by `ROW/PROTOCOL`; test rows are apart.
        assert_eq!(summary.metrics["HDMI/single_task"], 7.0);
        assert_eq!(summary.metrics["test/HDMI/single_task"], 30.0);
        let md = std::fs::read_to_string(dir.path().join(REPORT_MD)).unwrap();
        let (_, test) = md.split_once("## Scores: test split").unwrap();
        let (test, validation) = test.split_once("## Scores: validation split").unwrap();
        assert!(test.contains("| single_task | HDMI | 32.5 ± 12.5 | 20.0, 45.0 | 30.0 ± "), "{md}");
        assert!(!test.contains("Flat diffuser"), "{md}");
        assert!(validation.contains("| single_task | HDMI | — | — | 7.0 ± "), "{md}");
        assert!(validation.contains("| single_task | Flat diffuser |"), "{md}");
    }

    #[test]
    fn a_family_quotes_the_test_score_of_its_member_best_on_validation() {
        let dir = tempfile::tempdir().unwrap();
        let eval = |label: &str, split: &str, seed: u64, scores: &[f64]| {
            let mut a = evaluation(label, Some(seed), split, scores);
            a.summary["protocol"] = json!("reward");
            a
        };
        let inputs = BTreeMap::from([
            // HDMI at w = 1.4 (the row) and w = 1.6: 1.6 wins on validation, though the row wins
            // on test; the y = 0.5 variant is a row of its own, whatever it scores.
            ("validate-hdmi-reward-0".to_owned(), eval("HDMI", "validation", 0, &[40.0])),
            ("validate-hdmi-w16-reward-0".to_owned(), eval("HDMI (w16)", "validation", 0, &[50.0])),
            ("validate-hdmi-y05-reward-0".to_owned(), eval("HDMI (y05)", "validation", 0, &[90.0])),
            ("evaluate-hdmi-reward-0".to_owned(), eval("HDMI", "test", 0, &[80.0])),
            ("evaluate-hdmi-w16-reward-0".to_owned(), eval("HDMI (w16)", "test", 0, &[60.0])),
            ("evaluate-hdmi-w16-reward-1".to_owned(), eval("HDMI (w16)", "test", 1, &[70.0])),
            ("evaluate-hdmi-y05-reward-0".to_owned(), eval("HDMI (y05)", "test", 0, &[99.0])),
            // No validation rows: nothing chosen.
            ("evaluate-bc-reward-0".to_owned(), eval("BC", "test", 0, &[20.0])),
        ]);
        let task = Assignment {
            task_id: 2,
            attempt: 1,
            job_id: 1,
            name: "report".into(),
            kind: "report".into(),
            spec: json!({ "name": "j" }),
            inputs,
            out: dir.path().to_owned(),
        };
        write(&task).unwrap();
        let report: Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("report.json")).unwrap())
                .unwrap();
        // Over its two planning seeds: mean 65, standard error 5.
        assert_eq!(
            report["chosen_on_validation"],
            json!([{ "family": "HDMI", "protocol": "reward", "row": "HDMI (w16)",
                     "validation_mean": 50.0, "test_mean": 65.0, "test_stderr": 5.0 }])
        );
        let md = std::fs::read_to_string(dir.path().join(REPORT_MD)).unwrap();
        assert!(md.contains("| reward | HDMI | HDMI (w16) | 50.0 | 65.0 ± 5.0 |"), "{md}");
    }
}
