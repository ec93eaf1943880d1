//! `hdmi`: the one binary of the project. A thin command line over the workspace crates; every
//! role and user command lives here (DESIGN.md §5).
//!
//! - `cli::env`: `hdmi env list | xml | ref-scores`;
//! - `cli::dataset`: `hdmi dataset generate | info | replay`;
//! - `cli::train`: `hdmi train` and `hdmi sample` (the flat diffusion model);
//! - `cli::subgoals`: `hdmi subgoals extract | show` (the hierarchical dataset);
//! - `cli::roles`: `hdmi coordinator | worker | sim-actor` (the distributed runtime's roles);
//! - `cli::run`: `hdmi run` (an embedded coordinator and local agents, one job);
//! - `cli::job`: `hdmi job submit | list | status | watch | cancel`;
//! - `cli::launch`: `hdmi launch slurm | kubernetes`;
//! - `cli::client`: the coordinator API's client, shared by `job`, `sweep` and `top`;
//! - `cli::certs`: `hdmi certs` (a CA and node certificates for cluster TLS);
//! - `cli::sweep`: `hdmi sweep submit | list | status | best | cancel` (hyperparameter sweeps);
//! - `cli::top`: `hdmi top` (a terminal view of a coordinator);
//! - `cli::checkpoint`: `hdmi checkpoint fetch` (a task's checkpoint, verified);
//! - `cli::table`: `hdmi report table` (Table 3's layout over locomotion jobs' reports);
//! - `job`: job configs (`job::config`), their validation into a typed job (`job::validate`) and
//!   the planner that turns them into task DAGs (`job::plan`);
//! - `report`: the `report` task kind (report.md, report.json, figures), run by workers;
//! - `figures`: PNG figures (Maze2D maps with trajectories and subgoals);
//! - `logging`: where the libraries' log events go (`HDMI_LOG`, `HDMI_LOG_FORMAT=json`);
//! - `progress`: progress reporting for long commands (a bar on a terminal, periodic lines otherwise).

mod cli;
mod figures;
mod job;
mod logging;
mod progress;
mod report;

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
    /// Run a job on this machine: an embedded coordinator, local workers and sim actors.
    Run(cli::run::RunArgs),
    /// Jobs on a running coordinator (the gRPC API's client).
    #[command(subcommand)]
    Job(cli::job::JobCommand),
    /// Hyperparameter sweeps on a running coordinator: submit, status, best trial.
    #[command(subcommand)]
    Sweep(cli::sweep::SweepCommand),
    /// A terminal view of a coordinator's agents, jobs and sweeps, redrawn every second.
    Top(cli::top::TopArgs),
    /// Serve the coordinator: gRPC API, journal, scheduler.
    Coordinator(cli::roles::CoordinatorArgs),
    /// Serve as a worker (models, training, graph search) of a coordinator.
    Worker(cli::roles::AgentArgs),
    /// Serve as a sim actor (MuJoCo datasets and rollouts) of a coordinator.
    SimActor(cli::roles::AgentArgs),
    /// Checkpoints of running jobs: fetch one from the agent that wrote it, verified.
    #[command(subcommand)]
    Checkpoint(CheckpointCommand),
    /// Reports across jobs: the paper's Table 3 layout over the locomotion jobs' reports.
    #[command(subcommand)]
    Report(ReportCommand),
    /// Make a CA and a node certificate for a cluster's TLS (zenoh links, API, dashboard).
    Certs(cli::certs::CertsArgs),
    /// Start workers and sim actors on a cluster (Slurm script, Kubernetes manifests).
    #[command(subcommand)]
    Launch(cli::launch::LaunchCommand),
}

#[derive(Subcommand)]
enum ReportCommand {
    /// Table 3's layout (D4RL locomotion, nine tasks) from report.json files or run roots.
    Table(cli::table::TableArgs),
}

#[derive(Subcommand)]
enum CheckpointCommand {
    /// Fetch a task's latest checkpoint over the checkpoint exchange, checking every sha256.
    Fetch(cli::checkpoint::FetchArgs),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return cli::report_usage_error(e),
    };
    logging::init();
    let result = match cli.command {
        Command::Env(cmd) => cli::env::run(cmd),
        Command::Dataset(cmd) => cli::dataset::run(cmd),
        Command::Train(args) => cli::train::train(args),
        Command::Sample(args) => cli::train::sample(args),
        Command::Subgoals(cmd) => cli::subgoals::run(cmd),
        Command::Run(args) => cli::run::run(args),
        Command::Job(cmd) => cli::job::job(cmd),
        Command::Sweep(cmd) => cli::sweep::run(cmd),
        Command::Top(args) => cli::top::run(args),
        Command::Coordinator(args) => cli::roles::coordinator(args),
        Command::Worker(args) => cli::roles::agent(hdmi_shared::runtime::Role::Worker, args),
        Command::SimActor(args) => cli::roles::agent(hdmi_shared::runtime::Role::SimActor, args),
        Command::Launch(cmd) => cli::launch::launch(cmd),
        Command::Certs(args) => cli::certs::run(args),
        Command::Checkpoint(CheckpointCommand::Fetch(args)) => cli::checkpoint::fetch(args),
        Command::Report(ReportCommand::Table(args)) => cli::table::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
