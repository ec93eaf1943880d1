//! `hdmi job submit | list | status | watch | cancel`: jobs on a running coordinator, shown as a
//! bar per running task on a terminal and as lines otherwise.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use hdmi_coordinator::Durability;
use hdmi_coordinator::journal::Journal;
use hdmi_shared::api::{self, JobState, TaskState, job_event};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use super::client::{ApiArgs, Client, status};
use super::runtime;
use crate::progress::{LinePacer, percent};

/// `hdmi job ...`.
#[derive(Subcommand)]
pub enum JobCommand {
    /// Submit a job config; prints the job id (`--watch` follows it to its end).
    Submit {
        /// The job config (TOML).
        config: PathBuf,
        /// Follow the job until it ends; exit non-zero if it fails.
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// List jobs.
    List {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// Show a job's DAG: tasks, states, dependencies, attempts.
    Status {
        /// Job id.
        id: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// Follow a job's events until it ends; exit non-zero if it fails.
    Watch {
        /// Job id.
        id: u64,
        /// Print each event as a JSON line instead.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// Cancel a job.
    Cancel {
        /// Job id.
        id: u64,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// List the coordinator's workers and sim actors.
    Workers {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        api: ApiArgs,
    },
    /// Retention: remove the progress events of jobs that ended more than --older-than-days
    /// ago from a run root's journal, keeping each task's last (states, logs, metrics and
    /// checkpoints stay). Safe while the coordinator runs.
    Compact {
        /// The run root (the coordinator's --root).
        #[arg(long)]
        root: PathBuf,
        /// Only jobs that ended at least this many days ago.
        #[arg(long, default_value_t = 7.0)]
        older_than_days: f64,
    },
}

/// Shows a job's tasks: a bar per running task on a terminal, lines otherwise.
struct JobDisplay {
    bars: Option<(MultiProgress, BTreeMap<String, ProgressBar>)>,
    pacers: BTreeMap<String, LinePacer>,
}

impl JobDisplay {
    fn new(job: &api::Job) -> Self {
        eprintln!(
            "job {} ({}): {} tasks, run folder {}",
            job.id,
            job.name,
            job.tasks.len(),
            job.out
        );
        let bars = std::io::stderr().is_terminal().then(|| (MultiProgress::new(), BTreeMap::new()));
        Self { bars, pacers: BTreeMap::new() }
    }

    fn line(&self, text: String) {
        match &self.bars {
            Some((m, _)) => {
                let _ = m.println(text);
            }
            None => eprintln!("{text}"),
        }
    }

    fn event(&mut self, e: &api::JobEvent) {
        match &e.event {
            Some(job_event::Event::State(s)) => {
                let state = TaskState::name_of(*s);
                if let Some((_, bars)) = &mut self.bars
                    && *s != TaskState::Running as i32
                    && let Some(bar) = bars.remove(&e.task)
                {
                    bar.finish_and_clear();
                }
                self.line(format!("  {:<14} {state}", e.task));
            }
            Some(job_event::Event::Progress(p)) => {
                if let Some((m, bars)) = &mut self.bars {
                    let bar = bars.entry(e.task.clone()).or_insert_with(|| {
                        let b = m.add(ProgressBar::new(p.total.max(1.0) as u64));
                        b.set_style(
                            ProgressStyle::with_template(
                                "  {prefix:<14} [{bar:30}] {pos}/{len} {msg} ({eta})",
                            )
                            .unwrap_or_else(|_| ProgressStyle::default_bar())
                            .progress_chars("=> "),
                        );
                        b.set_prefix(e.task.clone());
                        b
                    });
                    bar.set_length(p.total.max(1.0) as u64);
                    bar.set_position(p.done as u64);
                    bar.set_message(p.message.clone());
                } else if p.total > 0.0
                    && self.pacers.entry(e.task.clone()).or_default().due(
                        p.done,
                        p.total,
                        Instant::now(),
                    )
                {
                    eprintln!(
                        "  {:<14} {} {:.0}/{:.0} ({}%)",
                        e.task,
                        p.message,
                        p.done,
                        p.total,
                        percent(p.done, p.total)
                    );
                }
            }
            Some(job_event::Event::Log(l)) => self.line(format!("  {:<14} {l}", e.task)),
            Some(job_event::Event::JobState(s)) => {
                if *s != JobState::Running as i32 {
                    self.line(format!("job {}", JobState::name_of(*s)));
                }
            }
            Some(job_event::Event::Metric(_)) | None => {}
        }
    }

    fn finish(&mut self, job: &api::Job) {
        if let Some((m, bars)) = &mut self.bars {
            for (_, b) in std::mem::take(bars) {
                b.finish_and_clear();
            }
            let _ = m.clear();
        }
        print_job(job);
    }
}

pub(crate) fn print_job(job: &api::Job) {
    println!("job {} {} — {}", job.id, job.name, JobState::name_of(job.state));
    if !job.error.is_empty() {
        println!("  error: {}", job.error);
    }
    println!(
        "  {:<24} {:<10} {:>8} {:<7} {:<24} depends on",
        "task", "state", "attempts", "cached", "worker"
    );
    for t in &job.tasks {
        println!(
            "  {:<24} {:<10} {:>8} {:<7} {:<24} {}",
            t.name,
            TaskState::name_of(t.state),
            t.attempts,
            if t.cached { "yes" } else { "" },
            t.worker,
            t.depends_on.join(", ")
        );
    }
    println!("  run folder: {}", job.out);
}

/// Prints the report's score tables (the test split's, then the validation split's, each with
/// its heading) and its path, when the job made one.
pub(crate) fn print_report(job: &api::Job) {
    let path = std::path::Path::new(&job.out).join("tasks/report").join(crate::report::REPORT_MD);
    let Ok(text) = std::fs::read_to_string(&path) else { return };
    let mut in_table = false;
    for line in text.lines() {
        if line.starts_with("## Scores") {
            println!("\n{}", line.trim_start_matches("## "));
        }
        if line.starts_with("| Protocol") {
            in_table = true;
            println!();
        }
        in_table &= line.starts_with('|');
        if in_table {
            println!("{line}");
        }
    }
    println!("\nreport: {}", path.display());
}

pub(crate) fn event_json(e: &api::JobEvent) -> serde_json::Value {
    let (kind, value) = match &e.event {
        Some(job_event::Event::State(s)) => ("state", serde_json::json!(TaskState::name_of(*s))),
        Some(job_event::Event::JobState(s)) => {
            ("job_state", serde_json::json!(JobState::name_of(*s)))
        }
        Some(job_event::Event::Progress(p)) => (
            "progress",
            serde_json::json!({ "done": p.done, "total": p.total, "message": p.message }),
        ),
        Some(job_event::Event::Metric(m)) => {
            ("metric", serde_json::json!({ "step": m.step, "name": m.name, "value": m.value }))
        }
        Some(job_event::Event::Log(l)) => ("log", serde_json::json!(l)),
        None => ("unknown", serde_json::Value::Null),
    };
    serde_json::json!({ "seq": e.seq, "unix": e.unix, "task": e.task, kind: value })
}

fn job_json(job: &api::Job) -> serde_json::Value {
    serde_json::json!({
        "id": job.id, "name": job.name, "state": JobState::name_of(job.state), "error": job.error,
        "out": job.out, "created_unix": job.created_unix, "finished_unix": job.finished_unix,
        "tasks": job.tasks.iter().map(|t| serde_json::json!({
            "id": t.id, "name": t.name, "kind": t.kind, "state": TaskState::name_of(t.state),
            "depends_on": t.depends_on, "key": t.key, "attempts": t.attempts, "worker": t.worker,
            "cached": t.cached, "error": t.error, "out": t.out,
            "progress": [t.progress_done, t.progress_total],
        })).collect::<Vec<_>>(),
    })
}

/// `hdmi job ...`.
pub fn job(cmd: JobCommand) -> Result<()> {
    runtime()?.block_on(async move {
        match cmd {
            JobCommand::Submit { config, watch, api } => {
                let text = std::fs::read_to_string(&config)
                    .with_context(|| format!("cannot read {}", config.display()))?;
                let mut c = api.connect().await?;
                let job = c.submit(&text, &config.display().to_string()).await?;
                println!("{}", job.id);
                if watch {
                    let job = self::watch(&mut c, job.id, false).await?;
                    if job.state != JobState::Done as i32 {
                        bail!("job {} {}: {}", job.id, JobState::name_of(job.state), job.error);
                    }
                }
            }
            JobCommand::List { json, api } => {
                let mut c = api.connect().await?;
                let r = c.req(api::ListJobsRequest {});
                let jobs = c.inner.list_jobs(r).await.map_err(status)?.into_inner().jobs;
                if json {
                    println!("{}", serde_json::Value::Array(jobs.iter().map(job_json).collect()));
                } else {
                    println!(
                        "{:>4}  {:<24} {:<10} {:>6}  run folder",
                        "id", "name", "state", "tasks"
                    );
                    for j in &jobs {
                        let done =
                            j.tasks.iter().filter(|t| t.state == TaskState::Done as i32).count();
                        println!(
                            "{:>4}  {:<24} {:<10} {:>3}/{:<3} {}",
                            j.id,
                            j.name,
                            JobState::name_of(j.state),
                            done,
                            j.tasks.len(),
                            j.out
                        );
                    }
                }
            }
            JobCommand::Status { id, json, api } => {
                let job = api.connect().await?.job(id).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&job_json(&job))?);
                } else {
                    print_job(&job);
                }
            }
            JobCommand::Watch { id, json, api } => {
                let job = watch(&mut api.connect().await?, id, json).await?;
                if job.state != JobState::Done as i32 {
                    bail!("job {id} {}: {}", JobState::name_of(job.state), job.error);
                }
            }
            JobCommand::Cancel { id, api } => {
                let job = api.connect().await?.cancel(id).await?;
                println!("job {id} {}", JobState::name_of(job.state));
            }
            JobCommand::Workers { json, api } => {
                let mut c = api.connect().await?;
                let r = c.req(api::ListWorkersRequest {});
                let workers = c.inner.list_workers(r).await.map_err(status)?.into_inner().workers;
                if json {
                    let v: Vec<_> = workers
                        .iter()
                        .map(|w| {
                            serde_json::json!({
                                "id": w.id, "role": w.role, "host": w.host, "cores": w.cores,
                                "devices": w.devices, "free_memory_bytes": w.free_memory_bytes,
                                "kinds": w.kinds, "alive": w.alive, "running": w.running,
                            })
                        })
                        .collect();
                    println!("{}", serde_json::Value::Array(v));
                } else {
                    for w in &workers {
                        println!(
                            "{:<28} {:<9} {:<5} {} cores  running: {}",
                            w.id,
                            w.role,
                            if w.alive { "alive" } else { "gone" },
                            w.cores,
                            w.running.join(", ")
                        );
                    }
                }
            }
            JobCommand::Compact { root, older_than_days } => {
                if !older_than_days.is_finite() || older_than_days < 0.0 {
                    bail!("--older-than-days must be a number of days, 0 or more");
                }
                let path = root.join("journal.sqlite");
                if !path.is_file() {
                    bail!("{} has no journal (journal.sqlite): is it a run root?", root.display());
                }
                let mut journal = Journal::open(&path, Durability::Full)?;
                let removed = journal.compact_progress(
                    older_than_days * 86_400.0,
                    hdmi_coordinator::journal::now(),
                )?;
                println!("removed {removed} progress events from {}", path.display());
            }
        }
        Ok(())
    })
}

/// Follows a job until it ends, showing its tasks (or printing JSON lines); returns the
/// final job.
pub(crate) async fn watch(c: &mut Client, id: u64, json: bool) -> Result<api::Job> {
    let job = c.job(id).await?;
    let mut display = (!json).then(|| JobDisplay::new(&job));
    let r = c.req(api::WatchJobRequest { job_id: id, after_seq: 0 });
    let mut stream = c.inner.watch_job(r).await.map_err(status)?.into_inner();
    while let Some(event) = stream.message().await.map_err(status)? {
        match &mut display {
            Some(d) => d.event(&event),
            None => println!("{}", event_json(&event)),
        }
    }
    let job = c.job(id).await?;
    if let Some(d) = &mut display {
        d.finish(&job);
    }
    Ok(job)
}
