//! `hdmi dataset …`: D4RL-layout datasets.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Subcommand, ValueEnum};

use hdmi_shared::body::{Body, D4rlName, Published};
use hdmi_shared::d4rl::{ReturnSpread, Summary};
use hdmi_shared::{D4rlDataset, Segmentation};
use hdmi_sim::{CompiledMaze, GeneratorConfig, Maze};
use serde::Serialize;

/// `hdmi dataset` subcommands.
#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Generate a Maze2D dataset with D4RL's noisy waypoint-controller recipe; or, given a D4RL
    /// locomotion name (hopper-medium-v2, …), one made by D4RL's recipe: a SAC run on the body
    /// and the dataset from it, as the job `[sac]` + `[d4rl]` through an embedded coordinator and
    /// local agents (as `hdmi run`), over the run root `--root`, whose cache a later name of the
    /// same body and seed reuses (one SAC run makes all five).
    Generate {
        /// Map name (maze2d-umaze), or D4RL dataset name (hopper-medium-v2).
        #[arg(long)]
        env: String,
        /// Rows to generate (D4RL: 1000000; for a locomotion name: the rows of random, medium
        /// and expert).
        #[arg(long, default_value_t = 1_000_000, value_parser = super::at_least_one)]
        steps: u64,
        /// Seed of the env and the noise (Maze2D: the action noise and the controller's waypoint
        /// jitter; locomotion: the SAC run's and the collecting envs').
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Standard deviation of the Gaussian action noise (Maze2D; D4RL v1: 0.5).
        #[arg(long, allow_negative_numbers = true)]
        noise: Option<f64>,
        /// Reproduce D4RL's stale observation after each target switch (Maze2D).
        #[arg(long)]
        d4rl_stale_obs: bool,
        /// The SAC run's transitions (locomotion; D4RL's expert runs: 1000000).
        #[arg(long, default_value_t = 1_000_000, value_parser = super::at_least_one)]
        sac_transitions: u64,
        /// Run root of the SAC run and the dataset tasks (locomotion; as `hdmi run --root`).
        #[arg(long, default_value = "runs")]
        root: PathBuf,
        /// Output file (.hdf5). Its resolved settings go to FILE.json first (Maze2D; a
        /// locomotion run writes its resolved job config in the run folder).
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
        /// (hopper, halfcheetah, walker2d) or D4RL dataset name (hopper-medium-v2): the file is
        /// checked against the body, as D4RL's v2 files are laid out, and its episode returns are
        /// shown on D4RL's normalized scale; with a dataset name (or one in the file's
        /// `metadata/env`), beside the published statistics of D4RL's own file of that name and
        /// against hdmi's quality bar for its recipe.
        #[arg(long)]
        env: Option<String>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// `hdmi dataset info --json`: the summary, and with a locomotion body its episode returns; with
/// a D4RL name, the published statistics of D4RL's file and the quality bar.
#[derive(Serialize)]
struct Info {
    #[serde(flatten)]
    summary: hdmi_shared::d4rl::Summary,
    #[serde(skip_serializing_if = "Option::is_none")]
    body: Option<Body>,
    #[serde(skip_serializing_if = "Option::is_none")]
    returns: Option<ReturnSpread>,
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    metadata: BTreeMap<String, String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    published: Option<Published>,
    #[serde(skip_serializing_if = "Option::is_none")]
    quality: Option<Quality>,
}

/// A recipe's quality bar and whether the file meets it.
#[derive(Serialize)]
struct Quality {
    bar: String,
    met: bool,
}

impl Info {
    /// The summary of `data`, with its returns where it is of a locomotion `body`, and the
    /// published statistics and quality bar of its D4RL `name`.
    fn of(
        data: &D4rlDataset,
        summary: Summary,
        body: Option<Body>,
        name: Option<D4rlName>,
    ) -> Self {
        let returns = body.and_then(|b| data.episode_returns(b.ref_scores()));
        let quality =
            name.and_then(|n| n.recipe.quality_bar()).zip(returns.as_ref()).map(|(bar, r)| {
                let n = &r.normalized;
                Quality { bar: bar.to_string(), met: bar.met(n.mean, n.min, n.max) }
            });
        Self {
            summary,
            body,
            returns,
            metadata: data.metadata.clone(),
            name: name.map(|n| n.to_string()),
            published: name.map(D4rlName::published),
            quality,
        }
    }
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
        DatasetCommand::Generate {
            env,
            steps,
            seed,
            noise,
            d4rl_stale_obs,
            sac_transitions,
            root,
            out,
        } => {
            if let Some(name) = D4rlName::parse(&env) {
                if noise.is_some() || d4rl_stale_obs {
                    anyhow::bail!(
                        "--noise and --d4rl-stale-obs are Maze2D's; {name} is collected by SAC policies"
                    );
                }
                return generate_locomotion(name, steps, seed, sac_transitions, &root, &out);
            }
            let noise = noise.unwrap_or(0.5);
            let compiled = CompiledMaze::by_name(&env).with_context(|| {
                format!("{env} is neither a Maze2D map nor a D4RL locomotion name (BODY-RECIPE-v2)")
            })?;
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
            let info = Info::of(&data, data.summary(Segmentation::Flags, 0.5), None, None);
            print_summary(&out, &info)
        }
        DatasetCommand::Replay { file, env, rows, out } => {
            replay(&file, &env, rows as usize, out.as_deref())
        }
        DatasetCommand::Info { file, segmentation, env, json } => {
            let named = env.as_deref().and_then(D4rlName::parse);
            let body = env.as_deref().and_then(Body::by_name).or(named.map(|n| n.body));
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
            let name = named.or_else(|| data.metadata.get("env").and_then(|e| D4rlName::parse(e)));
            let body = body.or(name.map(|n| n.body));
            if let Some(body) = body {
                data.check_body(body, &file)?;
            }
            let info = Info::of(&data, data.summary(segmentation, 0.5), body, name);
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
                Ok(())
            } else {
                print_summary(&file, &info)
            }
        }
    }
}

/// The job that makes `name`: `[sac]` on its body (D4RL's learner settings), `[d4rl]` with its
/// recipe (and medium's and expert's for medium-expert).
fn locomotion_job(name: D4rlName, rows: u64, seed: u64, sac_transitions: u64) -> String {
    use hdmi_shared::body::Recipe;
    let recipes: &[Recipe] = match name.recipe {
        Recipe::MediumExpert => &[Recipe::Medium, Recipe::Expert, Recipe::MediumExpert],
        r => &[r][..],
    };
    let recipes: Vec<String> = recipes.iter().map(|r| format!("\"{r}\"")).collect();
    // One evaluation (and policy kept) per 1 % of the run, at least every 1000 transitions.
    let every = (sac_transitions / 100).max(1000);
    format!(
        "name = \"d4rl-{body}-s{seed}\"\n\
         [runtime]\nworkers = 1\nsim_actors = 1\nthreads = 2\n\
         [sac]\nenv = \"{body}\"\ntransitions = {sac_transitions}\nseed = {seed}\n\
         eval_every = {every}\neval_episodes = 10\ncheckpoint_every = {every}\n\
         [d4rl]\nrecipes = [{}]\ntransitions = {rows}\nseed = {seed}\n",
        recipes.join(", "),
        body = name.body,
    )
}

/// `hdmi dataset generate --env BODY-RECIPE-v2`: runs [`locomotion_job`] and copies its file to
/// `out`.
fn generate_locomotion(
    name: D4rlName,
    rows: u64,
    seed: u64,
    sac_transitions: u64,
    root: &Path,
    out: &Path,
) -> Result<()> {
    let text = locomotion_job(name, rows, seed, sac_transitions);
    let origin = format!("hdmi dataset generate --env {name}");
    eprintln!("{origin}: a SAC run of {sac_transitions} transitions on {}, then {name}", name.body);
    let job = super::run::run_job(&text, &origin, root, None)?;
    let task = hdmi_shared::task::names::d4rl(name.recipe);
    let made = Path::new(&job.out).join("tasks").join(task).join(format!("{name}.hdf5"));
    let tmp = sidecar(out).with_extension("tmp");
    std::fs::copy(&made, &tmp)
        .with_context(|| format!("cannot copy {} to {}", made.display(), tmp.display()))?;
    std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))?;
    let data = D4rlDataset::read_hdf5(out)?;
    let info = Info::of(&data, data.summary(Segmentation::Flags, 0.5), Some(name.body), Some(name));
    print_summary(out, &info)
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
    println!(
        "  episode ends: {} at a terminal state, {} at a timeout, {} cut by the end of the data",
        s.ends.terminal, s.ends.timeout, s.ends.end_of_data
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
    if !info.metadata.is_empty() {
        println!("  metadata:");
        for (key, value) in &info.metadata {
            println!("    {key:<24} {value}");
        }
    }
    if let (Some(name), Some(p)) = (&info.name, &info.published) {
        println!("  D4RL's own {name} (published; sources in `hdmi_shared::body::Published`):");
        println!("    episodes {} (a trailing unfinished one counted)", p.episodes);
        if let (Some(f), Some(body)) = (&p.finished, info.body) {
            let n = |v: f64| body.ref_scores().normalize(v);
            println!(
                "    finished episodes: {} rows, return mean {:.1} ± {:.1} (std)  min {:.1}  max {:.1}",
                f.rows, f.mean, f.std, f.min, f.max
            );
            println!(
                "    normalized         mean {:.1}  min {:.1}  max {:.1}",
                n(f.mean),
                n(f.min),
                n(f.max)
            );
        } else {
            println!("    (no return statistics published for this file)");
        }
    }
    if let Some(q) = &info.quality {
        let verdict = if q.met { "met" } else { "NOT met" };
        println!("  quality bar ({}): {verdict}", q.bar);
    }
    Ok(())
}
