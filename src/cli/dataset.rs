//! `hdmi dataset …`: D4RL-layout datasets.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Subcommand, ValueEnum};
use hdmi_shared::body::Body;
use hdmi_shared::d4rl::ReturnSpread;
use hdmi_shared::{D4rlDataset, Segmentation};
use hdmi_sim::{CompiledMaze, GeneratorConfig, Maze};
use serde::Serialize;

/// `hdmi dataset` subcommands.
#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Generate a Maze2D dataset with D4RL's noisy waypoint-controller recipe.
    Generate {
        /// Map name, e.g. maze2d-umaze.
        #[arg(long)]
        env: String,
        /// Rows to generate (D4RL: 1000000).
        #[arg(long, default_value_t = 1_000_000, value_parser = super::at_least_one)]
        steps: u64,
        /// Seed of the env, the action noise and the controller's waypoint jitter.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Standard deviation of the Gaussian action noise (D4RL v1: 0.5).
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
        noise: f64,
        /// Reproduce D4RL's stale observation after each target switch.
        #[arg(long)]
        d4rl_stale_obs: bool,
        /// Output file (.hdf5). Its resolved settings go to FILE.json first.
        #[arg(long)]
        out: PathBuf,
    },
    /// Replay each row's stored state and action through the env and compare with the next row's
    /// stored state (checks a dataset against this simulator: ours, or a D4RL download).
    Replay {
        /// The HDF5 file (needs infos/qpos and infos/qvel).
        file: PathBuf,
        /// The map the data was collected on.
        #[arg(long)]
        env: String,
        /// Rows to replay from the start.
        #[arg(long, default_value_t = 100_000, value_parser = super::at_least_one)]
        rows: u64,
        /// Also write the replayed next states as little-endian f64, (rows − 1) × 4.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Keys, shapes, episodes, mean episode length and goal-reach rate of a D4RL-layout file.
    Info {
        /// The HDF5 file.
        file: PathBuf,
        /// How to cut episodes: by the stored flags, or by Diffuser's maze2d rule (needs --env).
        #[arg(long, value_enum, default_value_t = SegmentationArg::Flags)]
        segmentation: SegmentationArg,
        /// The map whose fixed goal Diffuser's segmentation uses; or a locomotion body
        /// (hopper, halfcheetah, walker2d): the file is checked against it, as D4RL's v2 files
        /// are laid out, and its episode returns are shown on D4RL's normalized scale.
        #[arg(long)]
        env: Option<String>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// `hdmi dataset info --json`: the summary, and with a locomotion body its episode returns.
#[derive(Serialize)]
struct Info {
    #[serde(flatten)]
    summary: hdmi_shared::d4rl::Summary,
    #[serde(skip_serializing_if = "Option::is_none")]
    body: Option<Body>,
    #[serde(skip_serializing_if = "Option::is_none")]
    returns: Option<ReturnSpread>,
}

/// Episode segmentation, as a command-line choice.
#[derive(Clone, Copy, ValueEnum)]
pub enum SegmentationArg {
    /// terminals | timeouts.
    Flags,
    /// Diffuser's `maze2d_set_terminals`.
    Diffuser,
}

/// The settings a generated dataset was made with, written beside it before generation starts.
#[derive(Serialize)]
struct GenerateRecord<'a> {
    hdmi_version: &'static str,
    env: &'a str,
    steps: usize,
    seed: u64,
    action_noise: f64,
    stale_obs_quirk: bool,
    out: &'a Path,
}

/// Runs an `hdmi dataset` subcommand.
pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Generate { env, steps, seed, noise, d4rl_stale_obs, out } => {
            let compiled = CompiledMaze::by_name(&env)?;
            let cfg = GeneratorConfig {
                steps: steps as usize,
                seed,
                action_noise: noise,
                stale_obs_quirk: d4rl_stale_obs,
            };
            cfg.validate()?;
            let record = GenerateRecord {
                hdmi_version: env!("CARGO_PKG_VERSION"),
                env: &compiled.maze.name,
                steps: cfg.steps,
                seed,
                action_noise: noise,
                stale_obs_quirk: d4rl_stale_obs,
                out: &out,
            };
            let record_path = sidecar(&out);
            std::fs::write(&record_path, serde_json::to_string_pretty(&record)? + "\n")
                .with_context(|| format!("cannot write {}", record_path.display()))?;

            let mut progress = crate::progress::Progress::new(
                &format!("generate {}", compiled.maze.name),
                steps,
                "steps",
            );
            let data = hdmi_sim::generate(&compiled, &cfg, |done| progress.set(done as u64))?;
            progress.finish();
            let started = std::time::Instant::now();
            data.write_hdf5(&out)?;
            eprintln!("wrote {} in {:.2} s", out.display(), started.elapsed().as_secs_f64());
            let info =
                Info { summary: data.summary(Segmentation::Flags, 0.5), body: None, returns: None };
            print_summary(&out, &info)
        }
        DatasetCommand::Replay { file, env, rows, out } => {
            replay(&file, &env, rows as usize, out.as_deref())
        }
        DatasetCommand::Info { file, segmentation, env, json } => {
            let body = env.as_deref().and_then(Body::by_name);
            let segmentation = match (segmentation, env, body) {
                (SegmentationArg::Flags, _, _) => Segmentation::Flags,
                (SegmentationArg::Diffuser, Some(_), Some(body)) => anyhow::bail!(
                    "--segmentation diffuser is Diffuser's Maze2D rule; {body} episodes end by their flags"
                ),
                (SegmentationArg::Diffuser, Some(env), None) => {
                    let goal = Maze::by_name(&env)?.goal_xy();
                    Segmentation::Diffuser {
                        goal: [goal[0] as f32, goal[1] as f32],
                        threshold: 0.5,
                    }
                }
                (SegmentationArg::Diffuser, None, _) => anyhow::bail!(
                    "--segmentation diffuser needs --env NAME (the map whose fixed goal it cuts at)"
                ),
            };
            let data = D4rlDataset::read_hdf5(&file)?;
            if let Some(body) = body {
                data.check_body(body, &file)?;
            }
            let info = Info {
                summary: data.summary(segmentation, 0.5),
                body,
                returns: body.and_then(|b| data.episode_returns(b.ref_scores())),
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
                Ok(())
            } else {
                print_summary(&file, &info)
            }
        }
    }
}

/// `hdmi dataset replay`: prints the largest deviation of the replayed next states from the stored
/// ones, and writes the replayed states when asked.
fn replay(file: &Path, env: &str, rows: usize, out: Option<&Path>) -> Result<()> {
    let compiled = CompiledMaze::by_name(env)?;
    let data = D4rlDataset::read_hdf5(file)?;
    let next = hdmi_sim::dataset::replay(&compiled, &data, rows)?;
    let (qpos, qvel) = (data.qpos.as_ref(), data.qvel.as_ref());
    let (Some(qpos), Some(qvel)) = (qpos, qvel) else { unreachable!("replay checked both keys") };
    let (mut dq, mut dv) = (0.0f64, 0.0f64);
    for (t, s) in next.iter().enumerate() {
        let (q, v) = (qpos.row(t + 1), qvel.row(t + 1));
        dq = dq.max((s[0] - f64::from(q[0])).abs()).max((s[1] - f64::from(q[1])).abs());
        dv = dv.max((s[2] - f64::from(v[0])).abs()).max((s[3] - f64::from(v[1])).abs());
    }
    println!(
        "replayed {} transitions of {}: max deviation from the stored next state {dq:.3e} (qpos), {dv:.3e} (qvel)",
        next.len(),
        file.display()
    );
    if let Some(out) = out {
        let bytes: Vec<u8> = next.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(out, bytes).with_context(|| format!("cannot write {}", out.display()))?;
    }
    Ok(())
}

/// `FILE.json` beside `FILE`.
fn sidecar(out: &Path) -> PathBuf {
    let mut name = out.as_os_str().to_owned();
    name.push(".json");
    PathBuf::from(name)
}

fn print_summary(path: &Path, info: &Info) -> Result<()> {
    let s = &info.summary;
    println!("{}: {} rows", path.display(), s.rows);
    for (key, shape) in &s.keys {
        println!("  {key:<22} {shape:?}");
    }
    println!(
        "  episodes: {}  mean length {:.1} (min {}, max {})",
        s.episodes, s.mean_episode_len, s.min_episode_len, s.max_episode_len
    );
    if let Some(rate) = s.goal_reach_rate {
        println!(
            "  goal-reach rate: {:.1}% of episodes end within {} of their goal",
            100.0 * rate,
            s.reach_radius
        );
    }
    println!(
        "  reward sum: {:.1} (mean {:.4} per row)",
        s.reward_sum,
        s.reward_sum / s.rows.max(1) as f64
    );
    if let (Some(body), Some(r)) = (info.body, &info.returns) {
        let scores = body.ref_scores();
        println!(
            "  {body} episode returns over {} finished episodes (D4RL REF_MIN {} / REF_MAX {}):",
            r.episodes, scores.min, scores.max
        );
        for (scale, q) in [("raw", &r.raw), ("normalized", &r.normalized)] {
            println!(
                "    {scale:<10} mean {:.1} ± {:.1} (std)  min {:.1}  p25 {:.1}  median {:.1}  p75 {:.1}  max {:.1}",
                q.mean, q.std, q.min, q.p25, q.median, q.p75, q.max
            );
        }
    } else if info.body.is_some() {
        println!("  no episode of the file ends: no returns to show");
    }
    Ok(())
}
