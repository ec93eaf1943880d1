//! `hdmi train` and `hdmi sample`: the flat diffusion model on a D4RL-layout dataset.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use hdmi_shared::D4rlDataset;
use hdmi_workers::diffusion::{Method, SamplerConfig};
use hdmi_workers::train::data::file_sha256;
use hdmi_workers::train::{Flat, TrainConfig, Trainer, WindowDataset, checkpoint, flat, load_ema};

/// `hdmi train` arguments.
#[derive(Args)]
pub struct TrainArgs {
    /// The training config (TOML; see configs/). Paths in it are relative to the working folder.
    #[arg(long)]
    config: PathBuf,
    /// Continue from a checkpoint folder, or from the newest checkpoint of a run folder.
    #[arg(long)]
    resume: Option<PathBuf>,
}

/// Runs `hdmi train`.
pub fn train(args: TrainArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let (cfg, place) = TrainConfig::from_toml(&text, &args.config.display().to_string())?;
    let out = place.out.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let resolved = out.join("config.json");
    std::fs::write(&resolved, serde_json::to_string_pretty(&place.resolved(&cfg)?)? + "\n")
        .with_context(|| format!("cannot write {}", resolved.display()))?;

    let data = D4rlDataset::read_hdf5(&place.data)?;
    let sha = file_sha256(&place.data)
        .with_context(|| format!("cannot read {}", place.data.display()))?;
    let windows = WindowDataset::for_config(&data, &cfg, sha)?;
    eprintln!(
        "{}: {} rows, {} training windows of {}",
        place.data.display(),
        data.len(),
        windows.windows(),
        cfg.data.horizon
    );
    let mut trainer = match &args.resume {
        Some(dir) => {
            let ckpt = checkpoint_folder(dir)?;
            let t = Trainer::resume(Flat::new(cfg.clone(), windows)?, &place, &ckpt)?;
            eprintln!("resuming {} at step {}", ckpt.display(), t.step());
            t
        }
        None => Trainer::new(Flat::new(cfg.clone(), windows)?, &place)?,
    };
    let mut progress = crate::progress::Progress::new("train", cfg.train.steps, "steps");
    progress.set(trainer.step());
    let last = trainer.run(|l| progress.set(l.step))?;
    progress.finish();
    println!("checkpoint: {}", last.display());
    println!("metrics: {}", out.join("metrics.jsonl").display());
    Ok(())
}

/// A checkpoint folder itself, or the newest one under a run folder.
fn checkpoint_folder(dir: &Path) -> Result<PathBuf> {
    if dir.join(checkpoint::MANIFEST_FILE).exists() {
        return Ok(dir.to_owned());
    }
    match checkpoint::latest(dir) {
        Some(c) => Ok(c),
        None => bail!(
            "{} is neither a checkpoint (no manifest.json) nor a run folder with checkpoints/",
            dir.display()
        ),
    }
}

/// The reverse process, as a command-line choice.
#[derive(Clone, Copy, ValueEnum)]
pub enum MethodArg {
    /// Ancestral sampling over all K steps.
    Ddpm,
    /// DDIM over --ddim-steps respaced steps.
    Ddim,
}

/// `hdmi sample` arguments.
#[derive(Args)]
pub struct SampleArgs {
    /// A checkpoint folder (or a run folder: its newest checkpoint). Sampling uses the EMA weights.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The first state, comma-separated (e.g. 3,1,0,0).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    start: Vec<f32>,
    /// The goal: a whole state, or its leading values (a Maze2D position; the rest are zero).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    goal: Vec<f32>,
    /// Sequences to sample.
    #[arg(long, default_value_t = 1, value_parser = super::at_least_one)]
    samples: u64,
    /// Reverse process.
    #[arg(long, value_enum, default_value_t = MethodArg::Ddim)]
    method: MethodArg,
    /// DDIM steps.
    #[arg(long, default_value_t = 10, value_parser = super::at_least_one)]
    ddim_steps: u64,
    /// Low temperature α.
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    /// Seed of the sampling noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// Runs `hdmi sample`.
pub fn sample(args: SampleArgs) -> Result<()> {
    let ckpt = checkpoint_folder(&args.checkpoint)?;
    let model = load_ema::<Flat>(&ckpt, None)?;
    let method = match args.method {
        MethodArg::Ddpm => Method::Ddpm,
        MethodArg::Ddim => Method::Ddim { steps: args.ddim_steps as usize, eta: 0.0 },
    };
    if !(args.temperature > 0.0 && args.temperature.is_finite()) {
        bail!("--temperature must be a positive number, not {}", args.temperature);
    }
    let cfg = SamplerConfig { method, temperature: args.temperature, ..Default::default() };
    let n = args.samples as i64;
    let values = flat::sample_plans(&model, &args.start, &args.goal, n, &cfg, args.seed)?;
    let (h, s) = (model.config.data.horizon as usize, model.meta.dit.x_dim as usize);
    let plans: Vec<Vec<Vec<f32>>> =
        values.chunks(h * s).map(|p| p.chunks(s).map(<[f32]>::to_vec).collect()).collect();
    if args.json {
        println!(
            "{}",
            serde_json::to_string(
                &serde_json::json!({ "checkpoint": ckpt, "step": model.manifest.step, "plans": plans })
            )?
        );
        return Ok(());
    }
    println!("{} (step {}), {n} sample(s) of {h} states", ckpt.display(), model.manifest.step);
    for (i, plan) in plans.iter().enumerate() {
        println!("sample {i}:");
        for (t, state) in plan.iter().enumerate() {
            let cells: Vec<String> = state.iter().map(|v| format!("{v:8.3}")).collect();
            println!("  {t:>3} {}", cells.join(" "));
        }
    }
    Ok(())
}
