//! `hdmi`: the one binary of the project. A thin command line over the workspace crates; every
//! role and user command lives here (DESIGN.md §5).
//!
//! - `cli::env`: `hdmi env list | xml | ref-scores`;
//! - `cli::dataset`: `hdmi dataset generate | info | replay`;
//! - `cli::train`: `hdmi train` and `hdmi sample` (the flat diffusion model);
//! - `cli::subgoals`: `hdmi subgoals extract | show` (the hierarchical dataset);
//! - `figures`: PNG figures (Maze2D maps with trajectories and subgoals);
//! - `progress`: progress reporting for long commands (a bar on a terminal, periodic lines otherwise).

mod cli;
mod figures;
mod progress;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Hierarchical Diffusion for Offline Decision Making: training, evaluation and sweeps.
#[derive(Parser)]
#[command(name = "hdmi", version, about, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Maze2D environments: list them, print their MJCF, measure reference scores.
    #[command(subcommand)]
    Env(cli::env::EnvCommand),
    /// Offline datasets in the D4RL HDF5 layout: generate and inspect.
    #[command(subcommand)]
    Dataset(cli::dataset::DatasetCommand),
    /// Train the flat diffusion model (DiT + inverse dynamics) on a D4RL-layout dataset.
    Train(cli::train::TrainArgs),
    /// Sample state sequences from a trained checkpoint, for inspection.
    Sample(cli::train::SampleArgs),
    /// Subgoal extraction: the hierarchical dataset, and pictures of it.
    #[command(subcommand)]
    Subgoals(cli::subgoals::SubgoalsCommand),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return cli::report_usage_error(e),
    };
    let result = match cli.command {
        Command::Env(cmd) => cli::env::run(cmd),
        Command::Dataset(cmd) => cli::dataset::run(cmd),
        Command::Train(args) => cli::train::train(args),
        Command::Sample(args) => cli::train::sample(args),
        Command::Subgoals(cmd) => cli::subgoals::run(cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
