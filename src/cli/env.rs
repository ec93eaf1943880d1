//! `hdmi env …`: the Maze2D maps and the locomotion bodies.

use anyhow::Result;
use clap::Subcommand;
use hdmi_sim::locomotion::{self, Body, CompiledBody};
use hdmi_sim::ref_scores::{self, Measurement, RefScores, ReturnStats};
use hdmi_sim::{CompiledMaze, Maze};
use rayon::prelude::*;
use serde::Serialize;

/// `hdmi env` subcommands.
#[derive(Subcommand)]
pub enum EnvCommand {
    /// List the maps and the locomotion bodies with sizes, time limits and reference scores.
    List {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the MJCF document a map loads.
    Xml {
        /// Map name, e.g. maze2d-umaze.
        name: String,
    },
    /// Measure REF_MIN (random policy), REF_MAX (D4RL's controller recipe) and the re-planning
    /// expert of a map, or the random policy of a locomotion body, beside D4RL's published values.
    RefScores {
        /// Map or body name, or `all` for every map and body.
        name: String,
        /// Episodes per policy (D4RL: 100).
        #[arg(long, default_value_t = 100, value_parser = super::at_least_one)]
        episodes: u64,
        /// Env seed (D4RL: 0).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

/// Runs an `hdmi env` subcommand.
pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::List { json } => list(json),
        EnvCommand::Xml { name } => {
            let maze = Maze::by_name(&name)?;
            print!("{}", hdmi_sim::mjcf::maze_xml(&maze.name, &maze.grid));
            Ok(())
        }
        EnvCommand::RefScores { name, episodes, seed, json } => {
            measure(&name, episodes as usize, seed, json)
        }
    }
}

#[derive(Serialize)]
struct MapRow {
    name: String,
    d4rl_id: Option<&'static str>,
    rows: usize,
    cols: usize,
    tiles: usize,
    free_cells: usize,
    time_limit: usize,
    reward: hdmi_sim::RewardKind,
    goal: (usize, usize),
    d4rl: Option<RefScores>,
    ours: Option<RefScores>,
    ours_expert: Option<f64>,
}

/// A locomotion body in `hdmi env list`.
#[derive(Serialize)]
struct BodyRow {
    name: &'static str,
    model_file: &'static str,
    observations: usize,
    actions: usize,
    /// Seconds per env step.
    dt: f64,
    time_limit: usize,
    /// D4RL's published REF_MIN / REF_MAX.
    d4rl: RefScores,
}

/// `hdmi env list --json`.
#[derive(Serialize)]
struct EnvList {
    maps: Vec<MapRow>,
    locomotion: Vec<BodyRow>,
}

fn list(json: bool) -> Result<()> {
    let bodies = Body::ALL
        .into_iter()
        .map(|body| {
            Ok(BodyRow {
                name: body.name(),
                model_file: body.model_file(),
                observations: body.obs_dim(),
                actions: body.act_dim(),
                dt: CompiledBody::load(body)?.dt,
                time_limit: locomotion::TIME_LIMIT,
                d4rl: body.ref_scores(),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let rows: Vec<MapRow> = Maze::all()
        .into_iter()
        .map(|m| MapRow {
            d4rl_id: m.spec.d4rl_id,
            rows: m.grid.rows(),
            cols: m.grid.cols(),
            tiles: m.tiles(),
            free_cells: m.target_cells.len(),
            time_limit: m.time_limit,
            reward: m.reward,
            goal: m.goal,
            d4rl: m.d4rl_scores(),
            ours: m.our_scores(),
            ours_expert: ref_scores::measured_expert(&m.name),
            name: m.name,
        })
        .collect();
    if json {
        println!("{}", serde_json::to_string_pretty(&EnvList { maps: rows, locomotion: bodies })?);
        return Ok(());
    }
    let fmt = |s: Option<RefScores>| {
        s.map_or("—".to_owned(), |s| format!("{:.2} / {:.2}", s.min, s.max))
    };
    println!(
        "{:<26} {:>7} {:>5} {:>5} {:>6} {:>8} {:>17} {:>17} {:>8}",
        "map",
        "size",
        "tiles",
        "free",
        "limit",
        "goal",
        "D4RL min / max",
        "ours min / max",
        "expert"
    );
    for r in rows {
        println!(
            "{:<26} {:>7} {:>5} {:>5} {:>6} {:>8} {:>17} {:>17} {:>8}",
            r.name,
            format!("{}x{}", r.rows, r.cols),
            r.tiles,
            r.free_cells,
            r.time_limit,
            format!("({},{})", r.goal.0, r.goal.1),
            fmt(r.d4rl),
            fmt(r.ours),
            r.ours_expert.map_or("—".to_owned(), |e| format!("{e:.2}")),
        );
    }
    println!(
        "\n{:<26} {:>7} {:>7} {:>6} {:>6} {:>24}",
        "locomotion body", "obs", "actions", "dt", "limit", "D4RL min / max"
    );
    for b in &bodies {
        println!(
            "{:<26} {:>7} {:>7} {:>6} {:>6} {:>24}",
            b.name,
            b.observations,
            b.actions,
            b.dt,
            b.time_limit,
            format!("{} / {}", b.d4rl.min, b.d4rl.max)
        );
    }
    println!(
        "\nScores normalize as 100 × (return − min) / (max − min): D4RL's values where D4RL has the map or body, ours otherwise."
    );
    Ok(())
}

#[derive(Serialize)]
struct MeasuredRow {
    #[serde(flatten)]
    measurement: Measurement,
    d4rl: Option<RefScores>,
    /// The expert's mean return on the map's normalizing scale.
    expert_normalized: Option<f64>,
}

/// A locomotion body's random policy in `hdmi env ref-scores`.
#[derive(Serialize)]
struct BodyMeasurement {
    body: Body,
    random: ReturnStats,
    d4rl: RefScores,
    /// The random policy's mean return on D4RL's scale.
    random_normalized: f64,
}

fn measure_bodies(bodies: &[Body], episodes: usize, seed: u64) -> Result<Vec<BodyMeasurement>> {
    bodies
        .iter()
        .map(|&body| {
            let compiled = CompiledBody::load(body)?;
            let random =
                ReturnStats::of(&locomotion::random_policy_returns(&compiled, episodes, seed));
            let d4rl = body.ref_scores();
            Ok(BodyMeasurement {
                body,
                random,
                d4rl,
                random_normalized: d4rl.normalize(random.mean),
            })
        })
        .collect()
}

fn measure(name: &str, episodes: usize, seed: u64, json: bool) -> Result<()> {
    let (mazes, bodies) = match (name, Body::by_name(name)) {
        ("all", _) => (Maze::all(), Body::ALL.to_vec()),
        (_, Some(body)) => (Vec::new(), vec![body]),
        _ => (vec![Maze::by_name(name)?], Vec::new()),
    };
    let bodies = measure_bodies(&bodies, episodes, seed)?;
    let mut progress = crate::progress::Progress::new("ref-scores", mazes.len() as u64, "maps");
    let done = std::sync::atomic::AtomicU64::new(0);
    let progress_lock = std::sync::Mutex::new(&mut progress);
    let results: Vec<Result<MeasuredRow>> = mazes
        .into_par_iter()
        .map(|maze| {
            let compiled = CompiledMaze::new(maze)?;
            let measurement = ref_scores::measure(&compiled, episodes, seed);
            let maze = &compiled.maze;
            let d4rl = maze.d4rl_scores();
            let scale = maze.normalizing_scores().unwrap_or(RefScores {
                min: measurement.random.mean,
                max: measurement.controller_recipe.mean,
            });
            let expert = measurement.replanning_expert.mean;
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if let Ok(mut p) = progress_lock.lock() {
                p.set(n);
            }
            Ok(MeasuredRow { measurement, d4rl, expert_normalized: Some(scale.normalize(expert)) })
        })
        .collect();
    progress.finish();
    let rows: Vec<MeasuredRow> = results.into_iter().collect::<Result<_>>()?;
    if json {
        // One array: the maps' rows, then the bodies' (told apart by `map` / `body`).
        let mut all: Vec<serde_json::Value> =
            rows.iter().map(serde_json::to_value).collect::<Result<_, _>>()?;
        all.extend(bodies.iter().map(serde_json::to_value).collect::<Result<Vec<_>, _>>()?);
        println!("{}", serde_json::to_string_pretty(&all)?);
        return Ok(());
    }
    println!("{episodes} episodes per policy, env seed {seed}; mean return ± standard error");
    println!(
        "{:<26} {:>15} {:>9} {:>15} {:>9} {:>15} {:>10}",
        "map", "REF_MIN ours", "D4RL", "REF_MAX ours", "D4RL", "expert ours", "expert norm."
    );
    for r in rows {
        let m = &r.measurement;
        let pm = |s: ref_scores::ReturnStats| format!("{:.2} ± {:.2}", s.mean, s.stderr);
        let d = |v: Option<f64>| v.map_or("—".to_owned(), |v| format!("{v:.2}"));
        println!(
            "{:<26} {:>15} {:>9} {:>15} {:>9} {:>15} {:>10}",
            m.map,
            pm(m.random),
            d(r.d4rl.map(|s| s.min)),
            pm(m.controller_recipe),
            d(r.d4rl.map(|s| s.max)),
            pm(m.replanning_expert),
            d(r.expert_normalized),
        );
    }
    if !bodies.is_empty() {
        println!(
            "\n{:<26} {:>20} {:>12} {:>12} {:>12}",
            "body", "random policy ours", "D4RL min", "D4RL max", "normalized"
        );
    }
    for b in &bodies {
        println!(
            "{:<26} {:>20} {:>12} {:>12} {:>12.2}",
            b.body.name(),
            format!("{:.2} ± {:.2}", b.random.mean, b.random.stderr),
            b.d4rl.min,
            b.d4rl.max,
            b.random_normalized
        );
    }
    Ok(())
}
