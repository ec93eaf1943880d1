//! `hdmi subgoals extract | show`: the hierarchical dataset from a D4RL-layout dataset, and a PNG of
//! a cluster's subgoals and trajectories on its Maze2D map.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use hdmi_shared::D4rlDataset;
use hdmi_workers::hierarchy::extract::{self, Progress as StageProgress};
use hdmi_workers::hierarchy::{ExtractConfig, store};
use hdmi_workers::train::data::file_sha256;

use crate::figures::MazeFigure;
use crate::progress::Progress;

/// `hdmi subgoals …`.
#[derive(Subcommand)]
pub enum SubgoalsCommand {
    /// Cluster, train the distance critic, search each cluster's graph, and write the dataset.
    Extract(ExtractArgs),
    /// Render a cluster's subgoal sequence and trajectories on the map (PNG).
    Show(ShowArgs),
}

/// `hdmi subgoals extract` arguments.
#[derive(Args)]
pub struct ExtractArgs {
    /// The extraction config (TOML; see configs/).
    #[arg(long)]
    config: PathBuf,
    /// Output folder (overrides `run.out`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `hdmi subgoals show` arguments.
#[derive(Args)]
pub struct ShowArgs {
    /// A folder written by `hdmi subgoals extract`.
    dir: PathBuf,
    /// Which goal sequence (a cluster for the planning-based extractor).
    #[arg(long, default_value_t = 0)]
    sequence: usize,
    /// Trajectories to draw at most.
    #[arg(long, default_value_t = 12)]
    trajectories: usize,
    /// The map (default: the `env` recorded beside the source dataset).
    #[arg(long)]
    map: Option<String>,
    /// The PNG to write (default: DIR/sequence-N.png).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs a `hdmi subgoals` command.
pub fn run(cmd: SubgoalsCommand) -> Result<()> {
    match cmd {
        SubgoalsCommand::Extract(args) => extract_command(args),
        SubgoalsCommand::Show(args) => show(args),
    }
}

/// Stage progress on stderr, one [`Progress`] per stage.
struct Stages(Option<Progress>);

impl StageProgress for Stages {
    fn stage(&mut self, name: &str, total: u64) {
        if let Some(p) = self.0.take() {
            p.finish();
        }
        self.0 = Some(Progress::new(name, total, "units"));
    }

    fn advance(&mut self, done: u64) {
        if let Some(p) = &mut self.0 {
            p.set(done);
        }
    }
}

fn extract_command(args: ExtractArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let (cfg, mut place) = ExtractConfig::from_toml(&text, &args.config.display().to_string())?;
    if let Some(out) = args.out {
        place.out = out;
    }
    let out = place.out.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let resolved = out.join("config.json");
    std::fs::write(&resolved, serde_json::to_string_pretty(&place.resolved(&cfg)?)? + "\n")
        .with_context(|| format!("cannot write {}", resolved.display()))?;
    let data = D4rlDataset::read_hdf5(&place.data)?;
    let sha = file_sha256(&place.data)
        .with_context(|| format!("cannot read {}", place.data.display()))?;
    let mut stages = Stages(None);
    let summary = extract::extract(&cfg, &place, &data, &sha, &mut stages)?;
    if let Some(p) = stages.0.take() {
        p.finish();
    }
    let m = &summary.manifest;
    let subgoals: Vec<f64> = m.clusters.iter().map(|c| c.subgoals).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "{} clusters, {} goal sequences, {} segments of {} states",
        m.clusters.len(),
        summary.goal_sequences,
        summary.segments,
        cfg.segments.states
    );
    println!(
        "subgoals per cluster: mean {:.1}, min {:.0}, max {:.0}",
        mean(&subgoals),
        subgoals.iter().copied().fold(f64::INFINITY, f64::min),
        subgoals.iter().copied().fold(0.0, f64::max)
    );
    let seg_means: Vec<f64> = m.clusters.iter().map(|c| c.segment_steps[1]).collect();
    println!(
        "segment length (env steps): mean {:.1}, min {:.0}, max {:.0}",
        mean(&seg_means),
        m.clusters.iter().map(|c| c.segment_steps[0]).fold(f64::INFINITY, f64::min),
        m.clusters.iter().map(|c| c.segment_steps[2]).fold(0.0, f64::max)
    );
    let mut times: Vec<String> =
        m.stage_seconds.iter().map(|(k, v)| format!("{k} {v:.1} s")).collect();
    times.push(format!("write {:.1} s", summary.write_seconds));
    println!("time per stage: {}", times.join(", "));
    println!("dataset: {}", out.display());
    Ok(())
}

/// The map the source dataset was generated on, from its `FILE.hdf5.json`.
fn recorded_map(source: &Path) -> Result<String> {
    let sidecar = PathBuf::from(format!("{}.json", source.display()));
    let text = std::fs::read_to_string(&sidecar).with_context(|| {
        format!("cannot read {} to find the map (pass --map)", sidecar.display())
    })?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not JSON", sidecar.display()))?;
    match v["env"].as_str() {
        Some(env) => Ok(env.to_owned()),
        None => bail!("{} names no `env` (pass --map)", sidecar.display()),
    }
}

fn show(args: ShowArgs) -> Result<()> {
    let (arrays, manifest) = store::read(&args.dir, None)?;
    if args.sequence >= arrays.goals() {
        bail!(
            "--sequence {} is out of range: {} holds {} goal sequences",
            args.sequence,
            args.dir.display(),
            arrays.goals()
        );
    }
    let map = match args.map {
        Some(m) => m,
        None => recorded_map(&manifest.source)?,
    };
    let maze = hdmi_sim::maps::Maze::by_name(&map)?;
    let s = arrays.state_dim;
    let xy = |rows: &[f32]| rows.chunks(s).map(|r| [r[0], r[1]]).collect::<Vec<_>>();
    let title = format!("{map}: subgoal sequence {}", args.sequence);
    let mut figure =
        MazeFigure::new(&maze.grid, &title, "dataset segments toward it", "the subgoal sequence");
    // Trajectories: runs of this sequence's segments; a run ends where the subgoal index stops
    // increasing.
    let mut drawn = 0;
    let mut current: Vec<[f32; 2]> = Vec::new();
    let mut last_index = i64::MAX;
    for p in 0..arrays.segment_count() {
        if arrays.segment_goal[p] as usize != args.sequence {
            continue;
        }
        let index = arrays.segment_index[p];
        let new_run = index <= last_index;
        last_index = index;
        if new_run && !current.is_empty() {
            figure.trajectory(&current, drawn + 1);
            drawn += 1;
            current.clear();
        }
        if drawn >= args.trajectories {
            break;
        }
        current.extend(xy(arrays.segment(p)));
    }
    if !current.is_empty() && drawn < args.trajectories {
        figure.trajectory(&current, drawn + 1);
    }
    let len = arrays.goal_lengths[args.sequence] as usize;
    figure.subgoals(&xy(&arrays.goal_sequence(args.sequence)[..len * s]), 0);
    let out = args.out.unwrap_or_else(|| args.dir.join(format!("sequence-{}.png", args.sequence)));
    figure.save(&out)?;
    println!("{}", out.display());
    Ok(())
}
