//! The scheduler: the coordinator's state (jobs, tasks, agents) over the [`Journal`], and every
//! transition of it. Each method journals its change before returning, so whatever a caller
//! acknowledges is on disk.
//!
//! Task life: `waiting` (inputs not done) → `ready` → `running` (an attempt on an agent) →
//! `done` | `failed` | `cancelled`. A ready task whose content address already has an artifact
//! is done at once (`cached`), once this coordinator has checked the artifact's folder against
//! its seal ([`hdmi_shared::artifact`]; off the lock: [`Scheduler::unverified_artifacts`], then
//! [`Scheduler::artifact_checked`]); one whose address is being computed by another task waits
//! for it. A lost or failed attempt is retried up to [`RetryPolicy::max_attempts`] with exponential
//! backoff; the retry reuses the task's output folder, where its last checkpoint is.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

use hdmi_shared::api::{JobState, TaskState};
use hdmi_shared::runtime::{
    AgentInfo, Assignment, InputArtifact, Report, ReportAck, RunningAttempt, TaskEvent,
};
use serde_json::json;
use tokio::sync::broadcast;

use crate::dag::{ConfigError, Dag, JobPlan};
use crate::error::{Error, Result};
use crate::journal::{Durability, JobRecord, Journal, TaskRecord, now};

/// How failed attempts are retried.
#[derive(Clone, Copy, Debug)]
pub struct RetryPolicy {
    /// Attempts per task, the first included.
    pub max_attempts: u32,
    /// Backoff before the second attempt; doubles each time.
    pub backoff: Duration,
    /// Longest backoff.
    pub max_backoff: Duration,
    /// After a coordinator restart, how long a running task waits for its agent to come back
    /// before it is re-queued.
    pub reattach_grace: Duration,
    /// How long an assignment may go unacknowledged by its agent before it counts as lost (its
    /// reply never reached the agent) and the task returns to the queue.
    pub ack_lease: Duration,
    /// How long an agent may go unheard (no heartbeat nor any other sealed request) before it
    /// counts as dead and its tasks are retried. Its liveliness token does not count: anyone on
    /// the bus can declare one under its name.
    pub agent_lease: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            max_attempts: 3,
            backoff: Duration::from_secs(1),
            max_backoff: Duration::from_secs(30),
            reattach_grace: Duration::from_secs(8),
            ack_lease: Duration::from_secs(30),
            agent_lease: Duration::from_secs(30),
        }
    }
}

/// One journaled event, as broadcast to watchers.
#[derive(Clone, Debug)]
pub struct Event {
    /// Sequence number (journal order).
    pub seq: u64,
    /// The job.
    pub job_id: u64,
    /// Unix seconds.
    pub unix: f64,
    /// Task name ("" for job-level events).
    pub task: String,
    /// `{"state": n}`, `{"job_state": n}`, `{"progress": {...}}`, `{"metric": {...}}`, `{"log": s}`.
    pub body: serde_json::Value,
}

/// A known agent.
#[derive(Clone, Debug)]
pub struct Agent {
    /// What it said about itself.
    pub info: AgentInfo,
    /// Its liveliness token is up (or it spoke since the coordinator started).
    pub alive: bool,
    /// Unix seconds.
    pub last_seen: f64,
    /// Tasks it runs.
    pub running: BTreeSet<u64>,
}

/// A task in memory: its record plus live progress.
#[derive(Clone, Debug)]
pub struct Task {
    /// As journaled.
    pub record: TaskRecord,
    /// Progress (done, total, message).
    pub progress: (f64, f64, String),
    /// After a restart: the time by which its agent must be back.
    pub orphaned_until: Option<f64>,
    /// Started and not yet acknowledged by its agent: the time by which it must be.
    pub unacked_until: Option<f64>,
    /// Attempts that ended because an input went back to the queue: they do not count against
    /// [`RetryPolicy::max_attempts`].
    pub requeued: u32,
    /// How many of its job's tasks depend on it, directly or through others: among ready tasks
    /// otherwise equal, the one more work waits on starts first.
    pub dependents: usize,
}

/// A job in memory.
#[derive(Clone, Debug)]
pub struct Job {
    /// As journaled.
    pub record: JobRecord,
    /// Its task ids, in topological order.
    pub tasks: Vec<u64>,
    /// Its plan's priority.
    pub priority: i32,
}

/// The coordinator's state.
pub struct Scheduler {
    journal: Journal,
    root: PathBuf,
    /// The root's lock, held while this scheduler owns it.
    _root: RunRoot,
    policy: RetryPolicy,
    /// Jobs by id.
    pub jobs: BTreeMap<u64, Job>,
    /// Tasks by id.
    pub tasks: BTreeMap<u64, Task>,
    /// Agents by id.
    pub agents: BTreeMap<String, Agent>,
    /// Jobs that share their fair share with others, by job: the group (a sweep) they count in.
    share_groups: BTreeMap<u64, u64>,
    /// Artifact keys whose folders this coordinator checked, or saw made.
    verified: BTreeSet<String>,
    /// Artifacts a ready task would reuse, waiting to be checked: key → folder.
    unverified: BTreeMap<String, PathBuf>,
    tensorboard: crate::tensorboard::EventFiles,
    events: broadcast::Sender<Event>,
}

/// Checks a cached artifact's folder against its seal, off the scheduler's lock; a folder that
/// fails is set aside as `NAME.unverified-TIME` (nothing is deleted), so that its task runs
/// again into a clean one. Feed the outcome to [`Scheduler::artifact_checked`].
pub fn check_artifact(out: &Path) -> std::result::Result<(), String> {
    let outcome = hdmi_shared::artifact::verify(out);
    if outcome.is_err() {
        let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let aside = out.with_file_name(format!("{name}.unverified-{}", now() as u64));
        if let Err(e) = hdmi_shared::fs::rename_durably(out, &aside) {
            tracing::error!("cannot set {} aside: {e}", out.display());
        }
    }
    outcome
}

fn state_body(state: TaskState) -> serde_json::Value {
    json!({ "state": state as i32 })
}

/// A run root held by one coordinator: `ROOT/coordinator.lock` stays locked (an advisory lock
/// the OS drops when its holder exits, however it ends) while this value lives. A second
/// coordinator on the same root would resume this one's jobs and race it for their tasks and
/// artifacts; `hdmi run` takes the root before it writes anything there (its agent key).
pub struct RunRoot {
    path: PathBuf,
    _lock: std::fs::File,
}

impl RunRoot {
    /// Creates `root` if needed and locks it, or fails with [`Error::RootInUse`].
    pub fn lock(root: &Path) -> Result<Self> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |e: std::io::Error| Error::Io { path, reason: e.to_string() }
        };
        std::fs::create_dir_all(root).map_err(io(root))?;
        // Absolute, so that the journal's paths hold whatever the cwd of a later restart.
        let path = std::fs::canonicalize(root).map_err(io(root))?;
        let lock_file = path.join("coordinator.lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_file)
            .map_err(io(&lock_file))?;
        match file.try_lock() {
            Ok(()) => Ok(Self { path, _lock: file }),
            Err(std::fs::TryLockError::WouldBlock) => Err(Error::RootInUse(path)),
            Err(std::fs::TryLockError::Error(e)) => Err(io(&lock_file)(e)),
        }
    }

    /// The root, absolute.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Scheduler {
    /// Opens the journal under `root` (`journal.sqlite`) and rebuilds the state: finished tasks
    /// stay finished; running ones wait [`RetryPolicy::reattach_grace`] for their agent, then are
    /// re-queued. Refused ([`Error::RootInUse`]) while another scheduler holds `root`.
    pub fn open(root: &Path, policy: RetryPolicy, durability: Durability) -> Result<Self> {
        Self::open_locked(RunRoot::lock(root)?, policy, durability)
    }

    /// [`Scheduler::open`] on a root already locked.
    pub fn open_locked(
        run_root: RunRoot,
        policy: RetryPolicy,
        durability: Durability,
    ) -> Result<Self> {
        let root = run_root.path();
        std::fs::create_dir_all(root.join("artifacts"))
            .map_err(|e| Error::Io { path: root.join("artifacts"), reason: e.to_string() })?;
        let journal = Journal::open(&root.join("journal.sqlite"), durability)?;
        let (events, _) = broadcast::channel(4096);
        let mut s = Self {
            journal,
            root: root.to_owned(),
            _root: run_root,
            policy,
            jobs: BTreeMap::new(),
            tasks: BTreeMap::new(),
            agents: BTreeMap::new(),
            share_groups: BTreeMap::new(),
            verified: BTreeSet::new(),
            unverified: BTreeMap::new(),
            tensorboard: Default::default(),
            events,
        };
        for record in s.journal.jobs()? {
            let priority = record.plan.get("priority").and_then(serde_json::Value::as_i64);
            let priority = priority.and_then(|p| i32::try_from(p).ok()).unwrap_or(0);
            s.jobs.insert(record.id, Job { record, tasks: Vec::new(), priority });
        }
        let grace = now() + policy.reattach_grace.as_secs_f64();
        let requeued = s.journal.requeued_attempts()?;
        for record in s.journal.tasks()? {
            let orphaned_until = (record.state == TaskState::Running).then_some(grace);
            let requeued = requeued.get(&record.id).copied().unwrap_or(0);
            if let Some(job) = s.jobs.get_mut(&record.job_id) {
                job.tasks.push(record.id);
            }
            s.tasks.insert(
                record.id,
                Task {
                    record,
                    progress: (0.0, 0.0, String::new()),
                    orphaned_until,
                    unacked_until: None,
                    requeued,
                    dependents: 0,
                },
            );
        }
        let jobs: Vec<u64> = s.jobs.keys().copied().collect();
        for job in jobs {
            s.count_dependents(job);
        }
        Ok(s)
    }

    /// The run root (journal, artifacts, job folders).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Counts `job` in fair-share group `group` (a sweep's trials share one share, rather than
    /// each trial job having its own).
    pub fn share_group(&mut self, job: u64, group: u64) {
        self.share_groups.insert(job, group);
    }

    /// The journal, for read-only queries.
    pub fn journal(&self) -> &Journal {
        &self.journal
    }

    /// Watches every event from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }

    fn emit(&self, job_id: u64, task: &str, body: serde_json::Value) -> Result<()> {
        let unix = now();
        let seq = self.journal.insert_event(job_id, task, &body, unix)?;
        let _ = self.events.send(Event { seq, job_id, unix, task: task.to_owned(), body });
        Ok(())
    }

    /// Queues a planned job; returns its id. Writes the resolved config into the run folder first.
    pub fn submit(
        &mut self,
        config_toml: &str,
        plan: &JobPlan,
    ) -> std::result::Result<u64, SubmitError> {
        let dag = Dag::new(plan).map_err(SubmitError::Config)?;
        let created = now();
        let mut job = JobRecord {
            id: 0,
            name: plan.name.clone(),
            config: config_toml.to_owned(),
            plan: serde_json::to_value(plan).unwrap_or_default(),
            out: PathBuf::new(),
            state: JobState::Running,
            error: String::new(),
            created,
            finished: 0.0,
        };
        let root = self.root.clone();
        let (job_id, task_ids) = self
            .journal
            .transaction(|j| {
                let id = j.insert_job(&job)?;
                job.id = id;
                job.out = root.join("jobs").join(format!("{id:04}-{}", plan.name));
                j.update_job(&job)?;
                let mut ids = Vec::new();
                for (t, key) in dag.tasks.iter().zip(&dag.keys) {
                    let record = TaskRecord {
                        id: 0,
                        job_id: id,
                        name: t.name.clone(),
                        kind: t.kind.clone(),
                        spec: t.spec.clone(),
                        deps: t.deps.clone(),
                        follows: t.follows.clone(),
                        key: key.clone(),
                        out: root.join("artifacts").join(format!("{}-{}", t.kind, &key[..16])),
                        state: if t.deps.is_empty() {
                            TaskState::Ready
                        } else {
                            TaskState::Waiting
                        },
                        attempts: 0,
                        worker: String::new(),
                        cached: false,
                        error: String::new(),
                        not_before: 0.0,
                        summary: serde_json::Value::Null,
                    };
                    ids.push((j.insert_task(&record)?, record));
                }
                // Inside the transaction: a run folder that cannot be written leaves no job.
                write_run_folder(&job.out, &plan.resolved, config_toml)?;
                Ok((id, ids))
            })
            .map_err(SubmitError::Internal)?;
        let mut ids = Vec::new();
        for (id, mut record) in task_ids {
            record.id = id;
            ids.push(id);
            self.tasks.insert(
                id,
                Task {
                    record,
                    progress: (0.0, 0.0, String::new()),
                    orphaned_until: None,
                    unacked_until: None,
                    requeued: 0,
                    dependents: 0,
                },
            );
        }
        self.jobs.insert(job_id, Job { record: job, tasks: ids, priority: plan.priority });
        self.count_dependents(job_id);
        self.emit(job_id, "", json!({ "job_state": JobState::Running as i32 }))
            .map_err(SubmitError::Internal)?;
        Ok(job_id)
    }

    /// An agent registered (again).
    ///
    /// `running` is what the agent says it runs. Reconciled with the journal: an attempt the
    /// journal gives this agent that it does not list (it restarted, or never got the assignment)
    /// is lost and retried; the agent's own that the journal gives it are kept; the ones it lists
    /// that are not (another attempt runs, or the task ended) are returned: the agent stops them.
    pub fn register(&mut self, info: AgentInfo, running: &[RunningAttempt]) -> Result<Vec<u64>> {
        let t = now();
        self.journal.upsert_agent(&info.id, &serde_json::to_value(&info).unwrap_or_default(), t)?;
        let (mut kept, mut lost) = (BTreeSet::new(), Vec::new());
        for task in self.tasks.values_mut() {
            if task.record.state != TaskState::Running || task.record.worker != info.id {
                continue;
            }
            let here = RunningAttempt { task_id: task.record.id, attempt: task.record.attempts };
            if running.contains(&here) {
                kept.insert(here.task_id);
                task.orphaned_until = None;
                task.unacked_until = None;
            } else {
                lost.push(here.task_id);
            }
        }
        let cancel = running.iter().map(|r| r.task_id).filter(|id| !kept.contains(id)).collect();
        let id = info.id.clone();
        self.agents.insert(id.clone(), Agent { info, alive: true, last_seen: t, running: kept });
        for task in lost {
            self.attempt_ended(task, "lost", &format!("agent {id} registered without it"))?;
        }
        Ok(cancel)
    }

    /// An authenticated request of `agent` came in: it is alive. False for an agent this
    /// coordinator does not know (it should register again).
    pub fn heard_from(&mut self, agent: &str) -> bool {
        let Some(a) = self.agents.get_mut(agent) else { return false };
        a.alive = true;
        a.last_seen = now();
        true
    }

    /// `agent` is dead (`why` says how we know): its tasks are lost and retried. It is alive
    /// again once it is heard from.
    pub fn agent_died(&mut self, agent: &str, why: &str) -> Result<()> {
        let Some(a) = self.agents.get_mut(agent) else { return Ok(()) };
        a.alive = false;
        let lost: Vec<u64> = std::mem::take(&mut a.running).into_iter().collect();
        for id in lost {
            self.attempt_ended(id, "lost", &format!("agent {agent} {why}"))?;
        }
        Ok(())
    }

    /// Declares dead every live agent not heard from within [`RetryPolicy::agent_lease`] (a
    /// heartbeat comes every [`hdmi_shared::runtime::HEARTBEAT_EVERY`]); returns their ids.
    pub fn expire_silent_agents(&mut self) -> Result<Vec<String>> {
        let lease = self.policy.agent_lease.as_secs_f64();
        let t = now();
        let silent: Vec<String> = self
            .agents
            .iter()
            .filter(|(_, a)| a.alive && t - a.last_seen > lease)
            .map(|(id, _)| id.clone())
            .collect();
        for id in &silent {
            self.agent_died(id, &format!("was not heard from for {lease:.0} s"))?;
        }
        Ok(silent)
    }

    /// Hands a ready task to `agent`, or returns `None`. Also resolves cache hits on the way.
    pub fn next(&mut self, agent: &str) -> Result<Option<Assignment>> {
        if !self.heard_from(agent) {
            return Err(Error::UnknownAgent(agent.to_owned()));
        }
        // First free the slots of lost assignments (this agent's among them).
        self.expire_orphans()?;
        self.expire_unacknowledged()?;
        let Some(a) = self.agents.get(agent) else {
            return Err(Error::UnknownAgent(agent.to_owned()));
        };
        if a.running.len() as u32 >= a.info.slots {
            return Ok(None);
        }
        let kinds: BTreeSet<String> = a.info.kinds.iter().cloned().collect();
        let t = now();
        let busy_keys: BTreeSet<String> = self
            .tasks
            .values()
            .filter(|task| task.record.state == TaskState::Running)
            .map(|task| task.record.key.clone())
            .collect();
        let mut candidates: Vec<u64> = self
            .tasks
            .values()
            .filter(|task| task.record.state == TaskState::Ready && task.record.not_before <= t)
            .map(|task| task.record.id)
            .collect();
        // The highest priority first. Among equal priorities, fair sharing: the job (or, for a
        // sweep's trials, the sweep) with the fewest running tasks goes first; within it, the task
        // with the most dependents (the head of a long chain before a leaf); among equals, the
        // oldest task.
        let group = |job: u64| self.share_groups.get(&job).map_or((0u8, job), |g| (1u8, *g));
        let mut running: BTreeMap<(u8, u64), usize> = BTreeMap::new();
        for task in self.tasks.values().filter(|t| t.record.state == TaskState::Running) {
            *running.entry(group(task.record.job_id)).or_default() += 1;
        }
        candidates.sort_by_key(|id| {
            let job = self.tasks[id].record.job_id;
            let priority = self.jobs.get(&job).map_or(0, |j| j.priority);
            let share = running.get(&group(job)).copied().unwrap_or(0);
            (Reverse(priority), share, Reverse(self.tasks[id].dependents), *id)
        });
        for id in candidates {
            let record = self.tasks[&id].record.clone();
            if let Some((_, out, summary)) = self.journal.artifact(&record.key)?
                && out.exists()
            {
                if self.verified.contains(&record.key) {
                    self.finish_cached(id, out, summary)?;
                } else {
                    // Waits (ready) until the folder is checked.
                    self.unverified.insert(record.key.clone(), out);
                }
                continue;
            }
            if busy_keys.contains(&record.key) || !kinds.contains(&record.kind) {
                continue;
            }
            return self.start(id, agent).map(Some);
        }
        Ok(None)
    }

    /// Sets [`Task::dependents`] for the tasks of `job_id`.
    fn count_dependents(&mut self, job_id: u64) {
        let Some(job) = self.jobs.get(&job_id) else { return };
        let records: Vec<&TaskRecord> =
            job.tasks.iter().filter_map(|id| self.tasks.get(id)).map(|t| &t.record).collect();
        let counts: Vec<(u64, usize)> =
            records.iter().map(|r| r.id).zip(dependent_counts(&records)).collect();
        for (id, n) in counts {
            if let Some(task) = self.tasks.get_mut(&id) {
                task.dependents = n;
            }
        }
    }

    /// The artifacts ready tasks wait to reuse, to check against their seals (off the lock).
    pub fn unverified_artifacts(&self) -> Vec<(String, PathBuf)> {
        self.unverified.iter().map(|(k, o)| (k.clone(), o.clone())).collect()
    }

    /// Takes the outcome of checking artifact `key`'s folder: a sound one is served from now on;
    /// a broken one (already set aside by the checker) leaves the cache, so that its tasks run
    /// again.
    pub fn artifact_checked(
        &mut self,
        key: &str,
        outcome: std::result::Result<(), String>,
    ) -> Result<()> {
        let Some(out) = self.unverified.remove(key) else { return Ok(()) };
        match outcome {
            Ok(()) => {
                self.verified.insert(key.to_owned());
            }
            Err(problem) => {
                tracing::warn!("the cached artifact in {} is not reused: {problem}", out.display());
                self.journal.delete_artifact(key)?;
            }
        }
        Ok(())
    }

    fn start(&mut self, id: u64, agent: &str) -> Result<Assignment> {
        let t = now();
        let task = self.tasks.get(&id).ok_or(Error::UnknownTask(id))?;
        let mut record = task.record.clone();
        record.attempts += 1;
        record.state = TaskState::Running;
        record.worker = agent.to_owned();
        record.error.clear();
        // Journal first: if the write fails, memory still says what the journal says.
        self.journal.transaction(|j| {
            j.update_task(&record)?;
            j.start_attempt(id, record.attempts, agent, t)
        })?;
        let task = self.tasks.get_mut(&id).ok_or(Error::UnknownTask(id))?;
        task.record = record.clone();
        task.orphaned_until = None;
        task.unacked_until = Some(t + self.policy.ack_lease.as_secs_f64());
        if let Some(a) = self.agents.get_mut(agent) {
            a.running.insert(id);
        }
        self.emit(record.job_id, &record.name, state_body(TaskState::Running))?;
        // Its followers may start now.
        self.unblock(record.job_id)?;
        let mut inputs = BTreeMap::new();
        for dep in &record.deps {
            let Some(d) = self.task_by_name(record.job_id, dep) else { continue };
            inputs.insert(
                dep.clone(),
                InputArtifact {
                    task_id: d.record.id,
                    out: d.record.out.clone(),
                    key: d.record.key.clone(),
                    summary: d.record.summary.clone(),
                },
            );
        }
        Ok(Assignment {
            task_id: id,
            attempt: record.attempts,
            job_id: record.job_id,
            name: record.name.clone(),
            kind: record.kind.clone(),
            spec: record.spec.clone(),
            inputs,
            out: record.out.clone(),
        })
    }

    /// Job `job_id`'s task called `name`.
    pub(crate) fn task_by_name(&self, job_id: u64, name: &str) -> Option<&Task> {
        self.jobs
            .get(&job_id)?
            .tasks
            .iter()
            .filter_map(|id| self.tasks.get(id))
            .find(|t| t.record.name == name)
    }

    /// Applies one report. Stale attempts (an older attempt of a retried task) are told to stop.
    pub fn report(&mut self, report: Report) -> Result<ReportAck> {
        if !self.heard_from(&report.agent) {
            return Ok(ReportAck { cancel: false, unknown_agent: true });
        }
        let Some(task) = self.tasks.get(&report.task_id) else {
            return Ok(ReportAck { cancel: true, unknown_agent: false });
        };
        let current = task.record.state == TaskState::Running
            && task.record.attempts == report.attempt
            && task.record.worker == report.agent;
        if !current {
            return Ok(ReportAck { cancel: true, unknown_agent: false });
        }
        let (job_id, name) = (task.record.job_id, task.record.name.clone());
        let t = now();
        // Any report of the current attempt acknowledges the assignment.
        if let Some(task) = self.tasks.get_mut(&report.task_id) {
            task.unacked_until = None;
        }
        match report.event {
            TaskEvent::Started => {}
            TaskEvent::Progress { done, total, message } => {
                let body =
                    json!({ "progress": { "done": done, "total": total, "message": message } });
                if let Some(task) = self.tasks.get_mut(&report.task_id) {
                    task.progress = (done, total, message);
                    task.orphaned_until = None;
                }
                self.emit(job_id, &name, body)?;
            }
            TaskEvent::Metric { step, name: metric, value } => {
                self.journal.insert_metric(report.task_id, step, &metric, value, t)?;
                let job_out =
                    self.jobs.get(&job_id).map(|j| j.record.out.clone()).unwrap_or_default();
                let task = crate::tensorboard::TaskRef {
                    job_out: &job_out,
                    id: report.task_id,
                    name: &name,
                };
                if let Err(e) = self.tensorboard.scalar(task, &metric, step, value, t) {
                    tracing::warn!("TensorBoard file of {name}: {e}");
                }
                self.emit(
                    job_id,
                    &name,
                    json!({ "metric": { "step": step, "name": metric, "value": value } }),
                )?;
            }
            TaskEvent::Log(line) => self.emit(job_id, &name, json!({ "log": line }))?,
            TaskEvent::Checkpoint { step, path, sha256 } => {
                self.journal.insert_checkpoint(
                    report.task_id,
                    report.attempt,
                    step,
                    &path,
                    &sha256,
                    t,
                )?;
                self.emit(job_id, &name, json!({ "log": format!("checkpoint at step {step}: {path} (sha256 {sha256})") }))?;
            }
            TaskEvent::Done(summary) => {
                self.tensorboard.close(report.task_id);
                self.finish(report.task_id, summary)?
            }
            TaskEvent::Failed(error) => {
                self.tensorboard.close(report.task_id);
                if let Some(a) = self.agents.get_mut(&report.agent) {
                    a.running.remove(&report.task_id);
                }
                self.attempt_ended(report.task_id, "failed", &error)?;
            }
        }
        let job_running =
            self.jobs.get(&job_id).is_some_and(|j| j.record.state == JobState::Running);
        Ok(ReportAck { cancel: !job_running, unknown_agent: false })
    }

    fn finish(&mut self, id: u64, summary: serde_json::Value) -> Result<()> {
        let t = now();
        let task = self.tasks.get(&id).ok_or(Error::UnknownTask(id))?;
        let mut record = task.record.clone();
        record.state = TaskState::Done;
        record.summary = summary.clone();
        // Journal first: if the write fails, memory still says what the journal says.
        self.journal.transaction(|j| {
            j.update_task(&record)?;
            j.end_attempt(id, record.attempts, "done", "", t)?;
            if !j.insert_artifact(&record.key, id, &record.out, &summary, t)? {
                tracing::warn!(
                    "{}: the cache keeps the artifact it holds under its key",
                    record.name
                );
            }
            Ok(())
        })?;
        // Its agent sealed the folder as it finished.
        self.verified.insert(record.key.clone());
        let task = self.tasks.get_mut(&id).ok_or(Error::UnknownTask(id))?;
        task.record = record.clone();
        task.progress.0 = task.progress.1;
        if let Some(a) = self.agents.get_mut(&record.worker) {
            a.running.remove(&id);
        }
        link_task(&self.jobs[&record.job_id].record.out, &record.name, &record.out);
        self.emit(record.job_id, &record.name, state_body(TaskState::Done))?;
        self.unblock(record.job_id)
    }

    fn finish_cached(&mut self, id: u64, out: PathBuf, summary: serde_json::Value) -> Result<()> {
        let task = self.tasks.get(&id).ok_or(Error::UnknownTask(id))?;
        let mut record = task.record.clone();
        record.state = TaskState::Done;
        record.cached = true;
        record.out = out;
        record.summary = summary;
        self.journal.update_task(&record)?;
        let task = self.tasks.get_mut(&id).ok_or(Error::UnknownTask(id))?;
        task.record = record.clone();
        link_task(&self.jobs[&record.job_id].record.out, &record.name, &record.out);
        self.emit(
            record.job_id,
            &record.name,
            json!({ "state": TaskState::Done as i32, "cached": true }),
        )?;
        self.unblock(record.job_id)
    }

    /// Waiting tasks whose inputs are all done (the ones they follow: started) become ready; a
    /// job whose tasks are all done is done.
    fn unblock(&mut self, job_id: u64) -> Result<()> {
        let Some(job) = self.jobs.get(&job_id) else { return Ok(()) };
        if job.record.state != JobState::Running {
            return Ok(());
        }
        let names_in = |state: TaskState| -> BTreeSet<String> {
            job.tasks
                .iter()
                .filter_map(|id| self.tasks.get(id))
                .filter(|t| t.record.state == state)
                .map(|t| t.record.name.clone())
                .collect()
        };
        let done = names_in(TaskState::Done);
        let running = names_in(TaskState::Running);
        let ids = job.tasks.clone();
        for id in &ids {
            let task = &self.tasks[id];
            let available = |d: &String| {
                done.contains(d) || (running.contains(d) && task.record.follows.contains(d))
            };
            if task.record.state == TaskState::Waiting && task.record.deps.iter().all(available) {
                let task = self.tasks.get_mut(id).ok_or(Error::UnknownTask(*id))?;
                task.record.state = TaskState::Ready;
                let record = task.record.clone();
                self.journal.update_task(&record)?;
                self.emit(job_id, &record.name, state_body(TaskState::Ready))?;
            }
        }
        if done.len() == ids.len() {
            self.end_job(job_id, JobState::Done, "")?;
        }
        Ok(())
    }

    /// The current attempt of `id` ended without success: retry with backoff, or fail the job.
    fn attempt_ended(&mut self, id: u64, outcome: &str, error: &str) -> Result<()> {
        let t = now();
        let policy = self.policy;
        let mut record = self.tasks.get(&id).ok_or(Error::UnknownTask(id))?.record.clone();
        if record.state != TaskState::Running {
            return Ok(());
        }
        let job_id = record.job_id;
        let job_running =
            self.jobs.get(&job_id).is_some_and(|j| j.record.state == JobState::Running);
        let attempt = record.attempts;
        record.error = error.to_owned();
        let counted = attempt - self.tasks[&id].requeued.min(attempt);
        let retry = job_running && counted < policy.max_attempts;
        record.state = if !job_running {
            TaskState::Cancelled
        } else if retry {
            TaskState::Ready
        } else {
            TaskState::Failed
        };
        if retry {
            let backoff = policy.backoff.as_secs_f64() * 2f64.powi(attempt as i32 - 1);
            record.not_before = t + backoff.min(policy.max_backoff.as_secs_f64());
        }
        record.worker.clear();
        // Journal first: if the write fails, memory still says what the journal says.
        self.journal.transaction(|j| {
            j.update_task(&record)?;
            j.end_attempt(id, attempt, outcome, error, t)
        })?;
        self.tasks.get_mut(&id).ok_or(Error::UnknownTask(id))?.record = record.clone();
        let state = record.state;
        self.emit(
            job_id,
            &record.name,
            json!({ "state": state as i32, "error": error, "attempt": attempt }),
        )?;
        if retry {
            self.requeue_followers(job_id, &record.name)?;
        }
        if state == TaskState::Failed {
            let message =
                format!("task `{}` failed after {attempt} attempt(s): {error}", record.name);
            self.end_job(job_id, JobState::Failed, &message)?;
        }
        Ok(())
    }

    /// Task `name` went back to the queue: its followers wait for it to start again. A running
    /// follower's attempt ends (its agent learns it from the next ack) without counting as a
    /// failure, so that followers never hold slots that their inputs need.
    fn requeue_followers(&mut self, job_id: u64, name: &str) -> Result<()> {
        let Some(job) = self.jobs.get(&job_id) else { return Ok(()) };
        let followers: Vec<u64> = job
            .tasks
            .iter()
            .copied()
            .filter(|id| {
                let r = &self.tasks[id].record;
                r.follows.iter().any(|f| f == name)
                    && (r.state == TaskState::Ready || r.state == TaskState::Running)
            })
            .collect();
        let t = now();
        for id in followers {
            let mut record = self.tasks.get(&id).ok_or(Error::UnknownTask(id))?.record.clone();
            let was_running = record.state == TaskState::Running;
            let worker = std::mem::take(&mut record.worker);
            record.state = TaskState::Waiting;
            // Journal first: if the write fails, memory still says what the journal says.
            self.journal.transaction(|j| {
                j.update_task(&record)?;
                if was_running {
                    j.end_attempt(
                        id,
                        record.attempts,
                        "requeued",
                        &format!("`{name}` was requeued"),
                        t,
                    )?;
                }
                Ok(())
            })?;
            let task = self.tasks.get_mut(&id).ok_or(Error::UnknownTask(id))?;
            task.record = record.clone();
            task.requeued += u32::from(was_running);
            if let Some(a) = self.agents.get_mut(&worker) {
                a.running.remove(&id);
            }
            self.emit(job_id, &record.name, state_body(TaskState::Waiting))?;
        }
        Ok(())
    }

    /// Ends a job: its unfinished tasks are cancelled (running ones learn it from their next ack).
    fn end_job(&mut self, job_id: u64, state: JobState, error: &str) -> Result<()> {
        let Some(job) = self.jobs.get_mut(&job_id) else { return Ok(()) };
        if job.record.state != JobState::Running {
            return Ok(());
        }
        job.record.state = state;
        job.record.error = error.to_owned();
        job.record.finished = now();
        let record = job.record.clone();
        let ids = job.tasks.clone();
        self.journal.transaction(|j| {
            j.update_job(&record)?;
            for id in &ids {
                if let Some(t) = self.tasks.get(id) {
                    let s = t.record.state;
                    if s == TaskState::Waiting || s == TaskState::Ready {
                        let mut r = t.record.clone();
                        r.state = TaskState::Cancelled;
                        j.update_task(&r)?;
                    }
                }
            }
            Ok(())
        })?;
        for id in &ids {
            if let Some(t) = self.tasks.get_mut(id) {
                let s = t.record.state;
                if s == TaskState::Waiting || s == TaskState::Ready {
                    t.record.state = TaskState::Cancelled;
                }
            }
        }
        self.emit(job_id, "", json!({ "job_state": state as i32, "error": error }))
    }

    /// Cancels job `job_id` if it is still running (a sweep's trial whose job may have ended).
    pub(crate) fn cancel_if_running(&mut self, job_id: u64) -> Result<()> {
        if self.jobs.get(&job_id).is_some_and(|j| j.record.state == JobState::Running) {
            self.cancel(job_id)?;
        }
        Ok(())
    }

    /// Cancels a running job.
    pub fn cancel(&mut self, job_id: u64) -> Result<()> {
        if !self.jobs.contains_key(&job_id) {
            return Err(Error::UnknownJob(job_id));
        }
        self.end_job(job_id, JobState::Cancelled, "cancelled by the user")?;
        let running: Vec<u64> = self.jobs[&job_id]
            .tasks
            .iter()
            .copied()
            .filter(|id| self.tasks[id].record.state == TaskState::Running)
            .collect();
        for id in running {
            let worker = self.tasks[&id].record.worker.clone();
            if let Some(a) = self.agents.get_mut(&worker) {
                a.running.remove(&id);
            }
            self.attempt_ended(id, "cancelled", "cancelled by the user")?;
        }
        Ok(())
    }

    /// Running tasks whose agent did not come back after a restart are re-queued.
    pub fn expire_orphans(&mut self) -> Result<()> {
        let t = now();
        let expired: Vec<u64> = self
            .tasks
            .values()
            .filter(|task| task.orphaned_until.is_some_and(|until| until <= t))
            .filter(|task| !self.agents.get(&task.record.worker).is_some_and(|a| a.alive))
            .map(|task| task.record.id)
            .collect();
        for id in expired {
            if let Some(task) = self.tasks.get_mut(&id) {
                task.orphaned_until = None;
            }
            self.attempt_ended(
                id,
                "lost",
                "its agent did not come back after a coordinator restart",
            )?;
        }
        Ok(())
    }

    /// Assignments their agents never acknowledged within [`RetryPolicy::ack_lease`] are lost
    /// (the reply did not reach the agent, which asked again): their tasks return to the queue.
    pub fn expire_unacknowledged(&mut self) -> Result<()> {
        let t = now();
        let expired: Vec<(u64, String)> = self
            .tasks
            .values()
            .filter(|task| task.record.state == TaskState::Running)
            .filter(|task| task.unacked_until.is_some_and(|until| until <= t))
            .map(|task| (task.record.id, task.record.worker.clone()))
            .collect();
        for (id, agent) in expired {
            if let Some(task) = self.tasks.get_mut(&id) {
                task.unacked_until = None;
            }
            if let Some(a) = self.agents.get_mut(&agent) {
                a.running.remove(&id);
            }
            let why = format!("agent {agent} never acknowledged the assignment");
            self.attempt_ended(id, "lost", &why)?;
        }
        Ok(())
    }

    /// Where the latest checkpoint of `task_id` is (its agent must be known to name the host).
    pub fn checkpoint(
        &self,
        task_id: u64,
    ) -> Result<Option<hdmi_shared::runtime::CheckpointLocation>> {
        let Some(task) = self.tasks.get(&task_id) else { return Ok(None) };
        let Some(c) = self.journal.latest_checkpoint(task_id)? else { return Ok(None) };
        let Some(a) = self.agents.get(&c.agent) else { return Ok(None) };
        Ok(Some(hdmi_shared::runtime::CheckpointLocation {
            task_id,
            step: c.step,
            dir: task.record.out.join(c.path),
            manifest_sha256: c.sha256,
            host: a.info.host.clone(),
            agent: c.agent,
            finished: task.record.state == TaskState::Done,
            ticket: String::new(),
        }))
    }
}

/// Why a submission was refused.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    /// The config or its DAG is invalid.
    #[error("{0}")]
    Config(ConfigError),
    /// The journal or the run folder could not be written.
    #[error("{0}")]
    Internal(Error),
}

/// For one job's tasks in topological order (each after the tasks it depends on): how many of
/// them depend on each, directly or through others.
fn dependent_counts(tasks: &[&TaskRecord]) -> Vec<usize> {
    let index: BTreeMap<&str, usize> =
        tasks.iter().enumerate().map(|(i, t)| (t.name.as_str(), i)).collect();
    let mut below: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); tasks.len()];
    // In reverse order every dependent of a task has added itself, and its own, before the task
    // passes them on to its deps.
    for i in (0..tasks.len()).rev() {
        let mine = std::mem::take(&mut below[i]);
        for dep in &tasks[i].deps {
            if let Some(&j) = index.get(dep.as_str()) {
                below[j].insert(i);
                below[j].extend(&mine);
            }
        }
        below[i] = mine;
    }
    below.iter().map(BTreeSet::len).collect()
}

fn write_run_folder(out: &Path, resolved: &serde_json::Value, config: &str) -> Result<()> {
    let io = |e: std::io::Error| Error::Io { path: out.to_owned(), reason: e.to_string() };
    std::fs::create_dir_all(out).map_err(io)?;
    let text = serde_json::to_string_pretty(resolved).unwrap_or_default();
    hdmi_shared::fs::write_atomic(&out.join("config.json"), text.as_bytes())
        .map_err(|e| Error::Io { path: out.join("config.json"), reason: e.to_string() })?;
    hdmi_shared::fs::write_atomic(&out.join("job.toml"), config.as_bytes())
        .map_err(|e| Error::Io { path: out.join("job.toml"), reason: e.to_string() })
}

/// Links a finished task's output folder into its job's run folder as `tasks/<name>`.
fn link_task(job_out: &Path, name: &str, out: &Path) {
    let dir = job_out.join("tasks");
    let _ = std::fs::create_dir_all(&dir);
    let link = dir.join(name);
    let _ = std::fs::remove_file(&link);
    #[cfg(unix)]
    let _ = std::os::unix::fs::symlink(out, &link);
}

#[cfg(test)]
mod tests {
    use hdmi_shared::runtime::{AgentInfo, Role};

    use super::*;
    use crate::dag::TaskSpec;

    fn sleeps(name: &str, n: usize) -> JobPlan {
        JobPlan {
            name: name.into(),
            resolved: json!({}),
            tasks: (0..n)
                .map(|i| TaskSpec {
                    name: format!("sleep-{i}"),
                    kind: "sleep".into(),
                    version: 0,
                    spec: json!({ "ms": 0, "index": i, "job": name }),
                    deps: Vec::new(),
                    follows: Vec::new(),
                })
                .collect(),
            priority: 0,
        }
    }

    #[test]
    fn workers_are_shared_fairly_between_jobs() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let mut s = Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
            .unwrap_or_else(|e| panic!("{e}"));
        let a = s.submit("", &sleeps("a", 4)).unwrap_or_else(|_| panic!("submit a"));
        let b = s.submit("", &sleeps("b", 4)).unwrap_or_else(|_| panic!("submit b"));
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 4),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let order: Vec<u64> = (0..4)
            .map(|_| s.next("w").unwrap_or_else(|e| panic!("{e}")).map_or(0, |t| t.job_id))
            .collect();
        // The older job does not take every slot: each start goes to the job running fewer.
        assert_eq!(order, [a, b, a, b]);
    }

    #[test]
    fn a_run_root_has_one_scheduler_at_a_time() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let open = || Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full);
        let first = open().unwrap_or_else(|e| panic!("{e}"));
        let root = std::fs::canonicalize(dir.path()).unwrap_or_else(|e| panic!("{e}"));
        match open() {
            Err(Error::RootInUse(at)) => assert_eq!(at, root),
            Err(e) => panic!("a second scheduler failed otherwise: {e}"),
            Ok(_) => panic!("a second scheduler opened the root in use"),
        }
        drop(first);
        open().unwrap_or_else(|e| panic!("the root stayed locked after its scheduler ended: {e}"));
    }

    #[test]
    fn a_higher_priority_job_starts_first_and_keeps_its_priority_over_a_restart() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let open = || {
            Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let mut s = open();
        let low = s.submit("", &sleeps("low", 3)).unwrap_or_else(|_| panic!("submit low"));
        let urgent = JobPlan { priority: 5, ..sleeps("urgent", 2) };
        let high = s.submit("", &urgent).unwrap_or_else(|_| panic!("submit high"));
        drop(s);
        let mut s = open();
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 5),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let order: Vec<u64> = (0..5)
            .map(|_| s.next("w").unwrap_or_else(|e| panic!("{e}")).map_or(0, |t| t.job_id))
            .collect();
        assert_eq!(order, [high, high, low, low, low]);
    }

    #[test]
    fn the_head_of_a_long_chain_starts_before_older_leaves() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let open = || {
            Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
                .unwrap_or_else(|e| panic!("{e}"))
        };
        // Three leaves, and a chain head → middle → two tails: as a job's flat-model evaluations
        // beside its subgoal extraction, on which all training waits.
        let sleep = |name: &str, deps: &[&str]| TaskSpec {
            name: name.into(),
            kind: "sleep".into(),
            version: 0,
            spec: json!({ "ms": 0, "name": name }),
            deps: deps.iter().map(|d| d.to_string()).collect(),
            follows: Vec::new(),
        };
        let mut plan = sleeps("chain", 0);
        plan.tasks.push(sleep("head", &[]));
        plan.tasks.push(sleep("middle", &["head"]));
        plan.tasks.push(sleep("tail-0", &["middle"]));
        plan.tasks.push(sleep("tail-1", &["middle", "head"]));
        plan.tasks.extend(sleeps("chain", 3).tasks);
        let mut s = open();
        s.submit("", &plan).unwrap_or_else(|_| panic!("submit"));
        let counts = |s: &Scheduler| -> BTreeMap<String, usize> {
            s.tasks.values().map(|t| (t.record.name.clone(), t.dependents)).collect()
        };
        let expected: BTreeMap<String, usize> = [
            ("sleep-0", 0),
            ("sleep-1", 0),
            ("sleep-2", 0),
            ("head", 3),
            ("middle", 2),
            ("tail-0", 0),
            ("tail-1", 0),
        ]
        .into_iter()
        .map(|(n, c)| (n.to_string(), c))
        .collect();
        assert_eq!(counts(&s), expected);
        let id = |s: &Scheduler, name: &str| {
            s.tasks.values().find(|t| t.record.name == name).map_or(0, |t| t.record.id)
        };
        assert!(
            id(&s, "sleep-0").min(id(&s, "sleep-2")) < id(&s, "head"),
            "the plan's order puts the head before every leaf, so the test shows nothing"
        );
        // A restarted coordinator counts them again from the journal.
        drop(s);
        let mut s = open();
        assert_eq!(counts(&s), expected);
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 2),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let name =
            |s: &mut Scheduler| s.next("w").unwrap_or_else(|e| panic!("{e}")).map(|a| a.name);
        // The head first, though a leaf is older; then a leaf (the middle
        // waits on the head).
        assert_eq!(name(&mut s).as_deref(), Some("head"));
        let second = name(&mut s).unwrap_or_default();
        assert!(second.starts_with("sleep-"), "started {second} second");
    }

    fn state_of(s: &Scheduler, id: u64) -> TaskState {
        s.tasks[&id].record.state
    }

    #[test]
    fn an_assignment_its_agent_never_acknowledges_returns_to_the_queue() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let policy = RetryPolicy { backoff: Duration::ZERO, ..RetryPolicy::default() };
        let mut s =
            Scheduler::open(dir.path(), policy, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        s.submit("", &sleeps("j", 2)).unwrap_or_else(|_| panic!("submit"));
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 2),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let next = |s: &mut Scheduler| {
            s.next("w").unwrap_or_else(|e| panic!("{e}")).unwrap_or_else(|| panic!("none"))
        };
        // The first reply is lost; the second assignment is acknowledged.
        let (lost, kept) = (next(&mut s), next(&mut s));
        let ack = |task: &Assignment| Report {
            agent: "w".into(),
            task_id: task.task_id,
            attempt: task.attempt,
            event: TaskEvent::Started,
        };
        s.report(ack(&kept)).unwrap_or_else(|e| panic!("{e}"));
        assert!(s.tasks[&kept.task_id].unacked_until.is_none());
        // Past the lease (as if its 30 s were over), the next request finds the lost one back in
        // the queue, on attempt 2.
        for task in s.tasks.values_mut().filter(|t| t.unacked_until.is_some()) {
            task.unacked_until = Some(0.0);
        }
        let again = next(&mut s);
        assert_eq!((again.task_id, again.attempt), (lost.task_id, 2));
        assert_eq!(state_of(&s, kept.task_id), TaskState::Running);
        assert_eq!(s.agents["w"].running.len(), 2);
        // The first attempt's late reports are refused: it is no longer current.
        assert!(s.report(ack(&lost)).unwrap_or_else(|e| panic!("{e}")).cancel);
    }

    #[test]
    fn a_re_registering_agent_keeps_what_it_runs_loses_what_it_does_not_and_stops_the_rest() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let policy = RetryPolicy { backoff: Duration::ZERO, ..RetryPolicy::default() };
        let open = || {
            Scheduler::open(dir.path(), policy, Durability::Full).unwrap_or_else(|e| panic!("{e}"))
        };
        let worker = || AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 3);
        let mut s = open();
        s.submit("", &sleeps("j", 3)).unwrap_or_else(|_| panic!("submit"));
        s.register(worker(), &[]).unwrap_or_else(|e| panic!("{e}"));
        let mut given: Vec<RunningAttempt> = (0..3)
            .map(|_| {
                let t =
                    s.next("w").unwrap_or_else(|e| panic!("{e}")).unwrap_or_else(|| panic!("none"));
                RunningAttempt { task_id: t.task_id, attempt: t.attempt }
            })
            .collect();
        given.sort();
        let (kept, forgotten, stale) = (given[0], given[1], given[2]);
        // The coordinator restarts; the agent comes back running the first task, not the second
        // (it restarted too, say), and the third under an attempt that is not the journal's.
        drop(s);
        let mut s = open();
        let claimed = [kept, RunningAttempt { attempt: stale.attempt + 1, ..stale }];
        let cancel = s.register(worker(), &claimed).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cancel, [stale.task_id], "the agent stops the attempt that is not current");
        assert_eq!(state_of(&s, kept.task_id), TaskState::Running);
        assert!(s.tasks[&kept.task_id].orphaned_until.is_none());
        for lost in [forgotten, stale] {
            assert_eq!(state_of(&s, lost.task_id), TaskState::Ready, "task {}", lost.task_id);
        }
        assert_eq!(s.agents["w"].running, BTreeSet::from([kept.task_id]));
        // Both lost tasks run again, as second attempts.
        let mut again: Vec<(u64, u32)> = (0..2)
            .map(|_| {
                let t =
                    s.next("w").unwrap_or_else(|e| panic!("{e}")).unwrap_or_else(|| panic!("none"));
                (t.task_id, t.attempt)
            })
            .collect();
        again.sort();
        assert_eq!(again, [(forgotten.task_id, 2), (stale.task_id, 2)]);
    }

    #[test]
    fn a_job_whose_run_folder_cannot_be_written_leaves_neither_journal_nor_memory_changed() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let mut s = Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
            .unwrap_or_else(|e| panic!("{e}"));
        // A plain file where the jobs folder goes.
        let jobs = dir.path().join("jobs");
        let _ = std::fs::remove_dir_all(&jobs);
        std::fs::write(&jobs, b"not a folder").unwrap_or_else(|e| panic!("{e}"));
        assert!(s.submit("", &sleeps("j", 2)).is_err());
        assert!(s.jobs.is_empty() && s.tasks.is_empty());
        let db = rusqlite::Connection::open(dir.path().join("journal.sqlite"))
            .unwrap_or_else(|e| panic!("{e}"));
        let count = |table: &str| -> i64 {
            db.query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get(0))
                .unwrap_or_else(|e| panic!("{e}"))
        };
        assert_eq!((count("jobs"), count("tasks")), (0, 0));
        std::fs::remove_file(&jobs).unwrap_or_else(|e| panic!("{e}"));
        let id = s.submit("", &sleeps("j", 2)).unwrap_or_else(|_| panic!("submit"));
        assert_eq!((count("jobs"), count("tasks")), (1, 2));
        assert!(s.jobs[&id].record.out.join("config.json").exists());
    }

    #[test]
    fn a_start_the_journal_cannot_record_leaves_the_task_as_the_journal_has_it() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let mut s = Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
            .unwrap_or_else(|e| panic!("{e}"));
        s.submit("", &sleeps("j", 1)).unwrap_or_else(|_| panic!("submit"));
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 1),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let id = *s.tasks.keys().next().unwrap_or_else(|| panic!("no task"));
        // Another process holds the journal's write lock (past the 5 s busy timeout).
        let other = rusqlite::Connection::open(dir.path().join("journal.sqlite"))
            .unwrap_or_else(|e| panic!("{e}"));
        other.execute_batch("BEGIN IMMEDIATE").unwrap_or_else(|e| panic!("{e}"));
        assert!(s.next("w").is_err(), "a start was handed out that the journal never recorded");
        assert_eq!(state_of(&s, id), TaskState::Ready);
        assert_eq!(s.tasks[&id].record.attempts, 0);
        assert!(s.agents["w"].running.is_empty());
        other.execute_batch("COMMIT").unwrap_or_else(|e| panic!("{e}"));
        let task = s.next("w").unwrap_or_else(|e| panic!("{e}")).unwrap_or_else(|| panic!("none"));
        assert_eq!((task.task_id, task.attempt), (id, 1));
        assert_eq!(state_of(&s, id), TaskState::Running);
    }

    #[test]
    fn a_follower_starts_with_its_inputs_and_waits_again_when_one_is_requeued() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let policy = RetryPolicy { backoff: Duration::ZERO, ..RetryPolicy::default() };
        let mut s =
            Scheduler::open(dir.path(), policy, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        let mut plan = sleeps("j", 2);
        plan.tasks[1].deps = vec!["sleep-0".into()];
        plan.tasks[1].follows = vec!["sleep-0".into()];
        let mut last = sleeps("j", 3).tasks.swap_remove(2);
        last.deps = vec!["sleep-0".into()];
        plan.tasks.push(last);
        s.submit("", &plan).unwrap_or_else(|_| panic!("submit"));
        for w in ["w1", "w2", "w3"] {
            let info = AgentInfo::current(Some(w.into()), Role::Worker, vec!["sleep".into()], 1);
            s.register(info, &[]).unwrap_or_else(|e| panic!("{e}"));
        }
        let next = |s: &mut Scheduler, w: &str| {
            s.next(w).unwrap_or_else(|e| panic!("{e}")).map(|t| t.name)
        };
        let id = |s: &Scheduler, name: &str| s.task_by_name(1, name).map_or(0, |t| t.record.id);
        let (input, follower) = (id(&s, "sleep-0"), id(&s, "sleep-1"));
        assert_eq!(next(&mut s, "w2"), Some("sleep-0".into()));
        // The follower is ready as soon as its input runs; the plain dependent is not.
        assert_eq!(next(&mut s, "w1"), Some("sleep-1".into()));
        assert_eq!(next(&mut s, "w3"), None);
        // Its input's agent dies: the input is queued again and the follower waits for it,
        // freeing its slot; the follower's agent is told to stop at its next report.
        s.agent_died("w2", "died").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (state_of(&s, input), state_of(&s, follower)),
            (TaskState::Ready, TaskState::Waiting)
        );
        let report = |s: &mut Scheduler, agent: &str, task_id: u64, attempt: u32, event| {
            s.report(Report { agent: agent.into(), task_id, attempt, event })
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let metric = TaskEvent::Metric { step: 1, name: "score".into(), value: 1.0 };
        assert!(report(&mut s, "w1", follower, 1, metric).cancel);
        assert_eq!(next(&mut s, "w1"), Some("sleep-0".into()));
        assert_eq!(next(&mut s, "w3"), Some("sleep-1".into()));
        assert_eq!(s.tasks[&follower].record.attempts, 2);
        // The follower may end before or after its input; the dependent starts when it is done.
        report(&mut s, "w3", follower, 2, TaskEvent::Done(json!({})));
        assert_eq!(next(&mut s, "w3"), None);
        report(&mut s, "w1", input, 2, TaskEvent::Done(json!({})));
        assert_eq!(next(&mut s, "w3"), Some("sleep-2".into()));
        let attempts = s.journal.attempts(follower).unwrap_or_else(|e| panic!("{e}"));
        let outcomes: Vec<&str> = attempts.iter().map(|a| a.outcome.as_str()).collect();
        assert_eq!(outcomes, ["requeued", "done"]);
    }

    #[test]
    fn an_agent_unheard_past_its_lease_is_dead_and_its_task_retried() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let policy = RetryPolicy { backoff: Duration::ZERO, ..RetryPolicy::default() };
        let mut s =
            Scheduler::open(dir.path(), policy, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        s.submit("", &sleeps("j", 2)).unwrap_or_else(|_| panic!("submit"));
        for w in ["silent", "talking"] {
            let info = AgentInfo::current(Some(w.into()), Role::Worker, vec!["sleep".into()], 1);
            s.register(info, &[]).unwrap_or_else(|e| panic!("{e}"));
        }
        let next = |s: &mut Scheduler, w: &str| {
            s.next(w).unwrap_or_else(|e| panic!("{e}")).unwrap_or_else(|| panic!("no task"))
        };
        let (lost, kept) = (next(&mut s, "silent").task_id, next(&mut s, "talking").task_id);
        // Both were last heard from just beyond the lease ago; one then sends a heartbeat.
        let lease = policy.agent_lease.as_secs_f64();
        for a in s.agents.values_mut() {
            a.last_seen -= lease + 1.0;
        }
        assert!(s.heard_from("talking"));
        assert!(!s.heard_from("never-registered"));
        assert_eq!(s.expire_silent_agents().unwrap_or_else(|e| panic!("{e}")), ["silent"]);
        assert!(!s.agents["silent"].alive && s.agents["talking"].alive);
        assert_eq!(
            (state_of(&s, lost), state_of(&s, kept)),
            (TaskState::Ready, TaskState::Running)
        );
        let attempts = s.journal.attempts(lost).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(attempts[0].outcome, "lost");
        assert!(attempts[0].error.contains("was not heard from for 30 s"), "{:?}", attempts[0]);
        // Dead ones are not expired again; one heard from again is alive and takes work.
        assert!(s.expire_silent_agents().unwrap_or_else(|e| panic!("{e}")).is_empty());
        assert_eq!(next(&mut s, "silent").task_id, lost);
        assert!(s.agents["silent"].alive);
    }

    #[test]
    fn attempts_ended_by_a_requeued_input_do_not_use_up_the_followers_retries() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let policy =
            RetryPolicy { backoff: Duration::ZERO, max_attempts: 3, ..RetryPolicy::default() };
        let open = || {
            Scheduler::open(dir.path(), policy, Durability::Full).unwrap_or_else(|e| panic!("{e}"))
        };
        let mut s = open();
        let mut plan = sleeps("j", 2);
        plan.tasks[1].deps = vec!["sleep-0".into()];
        plan.tasks[1].follows = vec!["sleep-0".into()];
        s.submit("", &plan).unwrap_or_else(|_| panic!("submit"));
        let register = |s: &mut Scheduler, w: &str| {
            let info = AgentInfo::current(Some(w.into()), Role::Worker, vec!["sleep".into()], 1);
            s.register(info, &[]).unwrap_or_else(|e| panic!("{e}"));
        };
        register(&mut s, "input");
        register(&mut s, "follower");
        let next = |s: &mut Scheduler, w: &str| {
            s.next(w).unwrap_or_else(|e| panic!("{e}")).map(|t| (t.name, t.attempt))
        };
        // The input's agent dies twice while the follower runs: two requeued follower attempts.
        for attempt in 1..=2 {
            assert_eq!(next(&mut s, "input"), Some(("sleep-0".into(), attempt)));
            assert_eq!(next(&mut s, "follower"), Some(("sleep-1".into(), attempt)));
            s.agent_died("input", "died").unwrap_or_else(|e| panic!("{e}"));
            register(&mut s, "input");
        }
        assert_eq!(next(&mut s, "input"), Some(("sleep-0".into(), 3)));
        assert_eq!(next(&mut s, "follower"), Some(("sleep-1".into(), 3)));
        // Its third attempt is its first failure of its own: retried, not the job's end; the
        // count of requeued attempts survives a coordinator restart.
        drop(s);
        let mut s = open();
        let follower = s.task_by_name(1, "sleep-1").map_or(0, |t| t.record.id);
        assert_eq!(s.tasks[&follower].requeued, 2);
        // The follower's agent comes back without it (it restarted): the attempt is lost.
        register(&mut s, "follower");
        assert_eq!(state_of(&s, follower), TaskState::Ready);
        assert_eq!(s.jobs[&1].record.state, JobState::Running);
    }

    /// Checks the artifacts ready tasks wait for, as the coordinator's checker does (without a
    /// lock to leave here).
    fn check_artifacts(s: &mut Scheduler) {
        for (key, out) in s.unverified_artifacts() {
            let outcome = check_artifact(&out);
            s.artifact_checked(&key, outcome).unwrap_or_else(|e| panic!("{e}"));
        }
    }

    /// Runs every task of `plan` to completion on agent `w`; returns the names of the tasks
    /// that ran (the others were served from the cache).
    fn run_to_end(s: &mut Scheduler, plan: &JobPlan) -> Vec<String> {
        let job = s.submit("", plan).unwrap_or_else(|_| panic!("submit"));
        let mut ran = Vec::new();
        // A call that serves tasks from the cache may return none while their dependents are
        // left ready: ask again until the job is done.
        for _ in 0..4 * plan.tasks.len() {
            if s.jobs[&job].record.state == JobState::Done {
                return ran;
            }
            let Some(task) = s.next("w").unwrap_or_else(|e| panic!("{e}")) else {
                check_artifacts(s);
                continue;
            };
            hdmi_shared::artifact::seal(&task.out).unwrap_or_else(|e| panic!("{e}"));
            let event = TaskEvent::Done(json!({}));
            let report = Report { agent: "w".into(), task_id: task.task_id, attempt: 1, event };
            s.report(report).unwrap_or_else(|e| panic!("{e}"));
            ran.push(task.name);
        }
        panic!("job {job} is not done: it ran {ran:?}");
    }

    #[test]
    fn a_bumped_kind_reruns_its_tasks_and_their_dependents_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let mut s = Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
            .unwrap_or_else(|e| panic!("{e}"));
        s.register(
            AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 1),
            &[],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        // sleep-0 → sleep-1 → sleep-2, and sleep-3 beside them.
        let mut plan = sleeps("j", 4);
        plan.tasks[1].deps = vec!["sleep-0".into()];
        plan.tasks[2].deps = vec!["sleep-1".into()];
        assert_eq!(run_to_end(&mut s, &plan).len(), 4);
        assert!(run_to_end(&mut s, &plan).is_empty(), "the same code is served from the cache");
        plan.tasks[1].version = 1;
        assert_eq!(run_to_end(&mut s, &plan), ["sleep-1", "sleep-2"]);
    }

    #[test]
    fn a_cached_folder_that_no_longer_matches_its_seal_is_not_reused() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let open = || {
            Scheduler::open(dir.path(), RetryPolicy::default(), Durability::Full)
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let worker = || AgentInfo::current(Some("w".into()), Role::Worker, vec!["sleep".into()], 1);
        let mut s = open();
        s.register(worker(), &[]).unwrap_or_else(|e| panic!("{e}"));
        let plan = sleeps("j", 3);
        assert_eq!(run_to_end(&mut s, &plan).len(), 3);
        let out = |s: &Scheduler, name: &str| {
            s.tasks.values().find(|t| t.record.name == name).map(|t| t.record.out.clone())
        };
        let (changed, unsealed) = (out(&s, "sleep-1"), out(&s, "sleep-2"));
        let (changed, unsealed) = (changed.unwrap_or_default(), unsealed.unwrap_or_default());
        std::fs::write(changed.join("result.bin"), b"written after the seal")
            .unwrap_or_else(|e| panic!("{e}"));
        hdmi_shared::artifact::seal(&changed).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(changed.join("result.bin"), b"changed after the seal")
            .unwrap_or_else(|e| panic!("{e}"));
        std::fs::remove_file(unsealed.join(hdmi_shared::artifact::MANIFEST))
            .unwrap_or_else(|e| panic!("{e}"));
        // A restarted coordinator has checked nothing yet: the two broken folders run again, the
        // sound one is served from the cache once checked.
        drop(s);
        let mut s = open();
        s.register(worker(), &[]).unwrap_or_else(|e| panic!("{e}"));
        let mut ran = run_to_end(&mut s, &plan);
        ran.sort();
        assert_eq!(ran, ["sleep-1", "sleep-2"]);
        let name =
            changed.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let aside: Vec<_> = std::fs::read_dir(changed.parent().unwrap_or(&changed))
            .unwrap_or_else(|e| panic!("{e}"))
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().contains(&format!("{name}.unverified-")))
            .collect();
        assert!(aside.len() == 1 && aside[0].join("result.bin").exists(), "set aside, not lost");
        assert!(run_to_end(&mut s, &plan).is_empty(), "the new folders are served");
    }
}
