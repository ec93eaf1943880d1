//! `hdmi top`: a terminal view of a coordinator's workers, jobs and sweeps that redraws itself.

use std::time::Duration;

use anyhow::Result;
use clap::Args;
use hdmi_shared::api::{self, JobState, SweepState, TaskState};

use super::client::{ApiArgs, Client, status};
use super::runtime;

/// `hdmi top`.
#[derive(Args)]
pub struct TopArgs {
    /// Seconds between redraws.
    #[arg(long, default_value_t = 1.0)]
    interval: f64,
    /// Draw once and exit (no screen clearing).
    #[arg(long)]
    once: bool,
    /// Finished jobs shown under the running ones.
    #[arg(long, default_value_t = 5)]
    recent: usize,
    #[command(flatten)]
    api: ApiArgs,
}

/// One frame of the view.
fn frame(
    workers: &[api::Worker],
    jobs: &[api::Job],
    sweeps: &[api::Sweep],
    recent: usize,
) -> String {
    let mut out = String::new();
    let alive = workers.iter().filter(|w| w.alive).count();
    let running_tasks: usize = jobs
        .iter()
        .map(|j| j.tasks.iter().filter(|t| t.state == TaskState::Running as i32).count())
        .sum();
    let ready: usize = jobs
        .iter()
        .map(|j| j.tasks.iter().filter(|t| t.state == TaskState::Ready as i32).count())
        .sum();
    out += &format!(
        "agents {alive}/{} alive   tasks running {running_tasks}, queued {ready}   jobs {}   sweeps {}\n\n",
        workers.len(),
        jobs.len(),
        sweeps.len()
    );
    out += &format!("{:<28} {:<9} {:<5} {:>5}  running\n", "AGENT", "ROLE", "STATE", "CORES");
    for w in workers {
        out += &format!(
            "{:<28} {:<9} {:<5} {:>5}  {}\n",
            w.id,
            w.role,
            if w.alive { "alive" } else { "gone" },
            w.cores,
            w.running.join(", ")
        );
    }
    out += &format!("\n{:>4}  {:<28} {:<9} {:>7}  running tasks\n", "JOB", "NAME", "STATE", "DONE");
    let running: Vec<&api::Job> =
        jobs.iter().filter(|j| j.state == JobState::Running as i32).collect();
    let finished: Vec<&api::Job> =
        jobs.iter().rev().filter(|j| j.state != JobState::Running as i32).take(recent).collect();
    for j in running.iter().chain(&finished) {
        let done = j.tasks.iter().filter(|t| t.state == TaskState::Done as i32).count();
        let active: Vec<String> = j
            .tasks
            .iter()
            .filter(|t| t.state == TaskState::Running as i32)
            .map(|t| {
                if t.progress_total > 0.0 {
                    format!("{} {:.0}%", t.name, 100.0 * t.progress_done / t.progress_total)
                } else {
                    format!("{} {}", t.name, TaskState::name_of(t.state))
                }
            })
            .collect();
        out += &format!(
            "{:>4}  {:<28} {:<9} {:>3}/{:<3}  {}\n",
            j.id,
            j.name,
            JobState::name_of(j.state),
            done,
            j.tasks.len(),
            active.join(", ")
        );
    }
    if !sweeps.is_empty() {
        out += &format!("\n{:>4}  {:<24} {:<9} {:>7}  best\n", "SWP", "NAME", "STATE", "TRIALS");
        for s in sweeps {
            let sign = if s.mode == "min" { -1.0 } else { 1.0 };
            let best = s
                .trials
                .iter()
                .filter(|t| t.has_value)
                .max_by(|a, b| (sign * a.value).total_cmp(&(sign * b.value)))
                .map(|t| format!("{:.4} (trial {})", t.value, t.index))
                .unwrap_or_else(|| "—".into());
            let state = SweepState::name_of(s.state);
            out += &format!(
                "{:>4}  {:<24} {:<9} {:>3}/{:<3}  {best}\n",
                s.id,
                s.name,
                state,
                s.trials.len(),
                s.num_trials
            );
        }
    }
    out
}

/// `hdmi top`.
pub fn run(args: TopArgs) -> Result<()> {
    runtime()?.block_on(async move {
        let mut c = Client::connect(&args.api, Duration::from_secs(3)).await?;
        loop {
            let r = c.req(api::ListWorkersRequest {});
            let workers = c.inner.list_workers(r).await.map_err(status)?.into_inner().workers;
            let r = c.req(api::ListJobsRequest {});
            let jobs = c.inner.list_jobs(r).await.map_err(status)?.into_inner().jobs;
            let r = c.req(api::ListSweepsRequest {});
            let sweeps = c.inner.list_sweeps(r).await.map_err(status)?.into_inner().sweeps;
            let text = frame(&workers, &jobs, &sweeps, args.recent);
            if args.once {
                print!("{text}");
                return Ok(());
            }
            print!(
                "\x1b[2J\x1b[H{text}\n(refreshing every {:.1} s; Ctrl-C quits)\n",
                args.interval
            );
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs_f64(args.interval.max(0.1))) => {}
                _ = tokio::signal::ctrl_c() => return Ok(()),
            }
        }
    })
}
