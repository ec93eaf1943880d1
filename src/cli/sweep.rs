//! `hdmi sweep ...`: hyperparameter sweeps on a running coordinator (the gRPC API's client).

use std::path::PathBuf;

use anyhow::{Result, anyhow, bail};
use clap::Subcommand;
use hdmi_coordinator::sweep::Sweep;
use hdmi_shared::api::{self, SweepState, TrialState};

use super::client::{ApiArgs, Client, status};
use super::runtime;

/// `hdmi sweep ...`.
#[derive(Subcommand)]
pub enum SweepCommand {
    /// Submit a sweep file (its base job config is read and sent inline); prints the sweep id
    /// (`--watch` follows it to its end).
    Submit {
        /// The sweep file (TOML).
        file: PathBuf,
        /// Follow the sweep until it ends, printing each trial as it settles.
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// List sweeps.
    List {
        #[command(flatten)]
        api: ApiArgs,
    },
    /// A sweep's trials, best first, with their parameters.
    Status {
        /// Sweep id.
        id: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// The best trial: its value, parameters and jobs.
    Best {
        /// Sweep id.
        id: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// Cancel a sweep (its running trials' jobs are cancelled).
    Cancel {
        /// Sweep id.
        id: u64,
        #[command(flatten)]
        api: ApiArgs,
    },
}

/// The trials, best first (those without a value last, by index).
fn ranked(s: &api::Sweep) -> Vec<&api::Trial> {
    let sign = if s.mode == "min" { 1.0 } else { -1.0 };
    let mut t: Vec<&api::Trial> = s.trials.iter().collect();
    t.sort_by(|a, b| match (a.has_value, b.has_value) {
        (true, true) => (sign * a.value).total_cmp(&(sign * b.value)),
        (true, false) => std::cmp::Ordering::Less,
        (false, true) => std::cmp::Ordering::Greater,
        (false, false) => a.index.cmp(&b.index),
    });
    t
}

fn trial_json(t: &api::Trial) -> serde_json::Value {
    serde_json::json!({
        "index": t.index, "state": TrialState::name_of(t.state),
        "params": serde_json::from_str::<serde_json::Value>(&t.params_json).unwrap_or_default(),
        "value": t.has_value.then_some(t.value), "jobs": t.job_ids, "error": t.error,
        "checkpoints": t.checkpoints,
    })
}

fn sweep_json(s: &api::Sweep) -> serde_json::Value {
    serde_json::json!({
        "id": s.id, "name": s.name, "state": SweepState::name_of(s.state), "error": s.error,
        "objective": { "task": s.objective_task, "metric": s.objective_metric, "mode": s.mode },
        "num_trials": s.num_trials, "cached_tasks": s.cached_tasks,
        "executed_tasks": s.executed_tasks,
        "trials": ranked(s).into_iter().map(trial_json).collect::<Vec<_>>(),
    })
}

fn print_sweep(s: &api::Sweep) {
    println!(
        "sweep {} ({}): {}, {}/{} trials, objective {} of {} ({}){}",
        s.id,
        s.name,
        SweepState::name_of(s.state),
        s.trials.len(),
        s.num_trials,
        s.objective_metric,
        s.objective_task,
        s.mode,
        if s.error.is_empty() { String::new() } else { format!(": {}", s.error) }
    );
    println!(
        "tasks: {} run, {} taken from the cache of identical tasks",
        s.executed_tasks, s.cached_tasks
    );
    println!("{:>5}  {:<9} {:>12}  params", "trial", "state", "value");
    for t in ranked(s) {
        let value = if t.has_value { format!("{:.4}", t.value) } else { "—".into() };
        let note = if t.error.is_empty() { String::new() } else { format!("  ({})", t.error) };
        println!(
            "{:>5}  {:<9} {:>12}  {}{note}",
            t.index,
            TrialState::name_of(t.state),
            value,
            t.params_json
        );
    }
}

impl Client {
    async fn sweep(&mut self, id: u64) -> Result<api::Sweep> {
        let r = self.req(api::GetSweepRequest { sweep_id: id });
        Ok(self.inner.get_sweep(r).await.map_err(status)?.into_inner())
    }
}

/// `hdmi sweep ...`.
pub fn run(cmd: SweepCommand) -> Result<()> {
    runtime()?.block_on(async move {
        match cmd {
            SweepCommand::Submit { file, watch, api } => {
                let text = Sweep::inline_file(&file)
                    .map_err(|e| anyhow!("sweep file {}: {e}", file.display()))?;
                let mut c = api.connect().await?;
                let r = c.req(api::SubmitSweepRequest {
                    sweep_toml: text,
                    origin: file.display().to_string(),
                });
                let s = c.inner.submit_sweep(r).await.map_err(status)?.into_inner();
                println!("{}", s.id);
                if watch {
                    let r = c.req(api::WatchSweepRequest { sweep_id: s.id });
                    let mut stream = c.inner.watch_sweep(r).await.map_err(status)?.into_inner();
                    let mut last = None;
                    while let Some(s) = stream.message().await.map_err(status)? {
                        let settled = s
                            .trials
                            .iter()
                            .filter(|t| t.state != TrialState::Running as i32)
                            .count();
                        eprintln!(
                            "sweep {}: {settled}/{} trials settled, {} running",
                            s.id,
                            s.num_trials,
                            s.trials.len() - settled
                        );
                        last = Some(s);
                    }
                    let s = last.ok_or_else(|| anyhow!("the sweep's stream ended at once"))?;
                    print_sweep(&s);
                    if s.state != SweepState::Done as i32 {
                        bail!("sweep {} {}: {}", s.id, SweepState::name_of(s.state), s.error);
                    }
                }
            }
            SweepCommand::List { api } => {
                let mut c = api.connect().await?;
                let r = c.req(api::ListSweepsRequest {});
                let sweeps = c.inner.list_sweeps(r).await.map_err(status)?.into_inner().sweeps;
                println!("{:>4}  {:<24} {:<10} {:>7}  best", "id", "name", "state", "trials");
                for s in &sweeps {
                    let best = ranked(s)
                        .first()
                        .filter(|t| t.has_value)
                        .map(|t| format!("{:.4} (trial {})", t.value, t.index))
                        .unwrap_or_else(|| "—".into());
                    println!(
                        "{:>4}  {:<24} {:<10} {:>3}/{:<3}  {best}",
                        s.id,
                        s.name,
                        SweepState::name_of(s.state),
                        s.trials.len(),
                        s.num_trials
                    );
                }
            }
            SweepCommand::Status { id, json, api } => {
                let s = api.connect().await?.sweep(id).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&sweep_json(&s))?);
                } else {
                    print_sweep(&s);
                }
            }
            SweepCommand::Best { id, json, api } => {
                let s = api.connect().await?.sweep(id).await?;
                let Some(best) = ranked(&s).into_iter().find(|t| t.has_value) else {
                    bail!("sweep {id} has no finished trial yet");
                };
                if json {
                    println!("{}", serde_json::to_string_pretty(&trial_json(best))?);
                } else {
                    println!(
                        "trial {}: {} = {:.6}\nparams: {}\njobs: {:?}",
                        best.index, s.objective_metric, best.value, best.params_json, best.job_ids
                    );
                    for c in &best.checkpoints {
                        println!("checkpoint: {c}");
                    }
                }
            }
            SweepCommand::Cancel { id, api } => {
                let mut c = api.connect().await?;
                let r = c.req(api::CancelSweepRequest { sweep_id: id });
                let s = c.inner.cancel_sweep(r).await.map_err(status)?.into_inner();
                println!("sweep {id} {}", SweepState::name_of(s.state));
            }
        }
        Ok(())
    })
}
