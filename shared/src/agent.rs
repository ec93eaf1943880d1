//! The loop every agent process runs (`hdmi worker`, `hdmi sim-actor`): connect to the
//! coordinator over the [`Bus`], hold a liveliness token, register, pull tasks into free slots,
//! run each on its own OS thread through an [`Executor`], and forward its events — each one
//! retried until the coordinator acknowledges it, so a coordinator restart loses nothing.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use crate::auth::{AgentSession, Identity};
use crate::runtime::{
    ALIVE, AgentInfo, Assignment, HEARTBEAT, HEARTBEAT_EVERY, Heartbeat, HeartbeatAck, NEXT,
    NextRequest, REGISTER, REPORT, Registered, Registration, Report, ReportAck, RunningAttempt,
    TaskEvent, topic,
};
use crate::task::TaskError;
use crate::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Result, Topic, TransportError};

/// The attempts running here, each with the flag that cancels it.
type Cancels = Arc<Mutex<Vec<(RunningAttempt, Arc<AtomicBool>)>>>;

/// Runs tasks of the kinds it names.
pub trait Executor: Send + Sync + 'static {
    /// Task kinds this executor runs.
    fn kinds(&self) -> Vec<String>;
    /// Runs one task to its end on the calling (dedicated) thread: `Ok(summary)` (its kind's
    /// [`TaskKind::Summary`](crate::task::TaskKind::Summary)) or the error. Long tasks call
    /// [`TaskContext::progress`] and stop when [`TaskContext::cancelled`].
    fn run(
        &self,
        task: &Assignment,
        ctx: &TaskContext,
    ) -> std::result::Result<serde_json::Value, TaskError>;
}

/// Reports queued for the coordinator at most; a task that reports faster than they leave (a
/// coordinator out of reach) waits.
const REPORT_QUEUE: usize = 1024;

/// The agent's tasks' reports on their way to the coordinator: bounded, so that a coordinator out
/// of reach holds up the tasks that report, backing off, rather than filling the agent's memory.
#[derive(Clone)]
struct ReportQueue(mpsc::Sender<Report>);

impl ReportQueue {
    fn new(capacity: usize) -> (Self, mpsc::Receiver<Report>) {
        let (tx, rx) = mpsc::channel(capacity);
        (Self(tx), rx)
    }

    /// Queues `report`, waiting while the queue is full (10 ms, doubling up to 1 s); it is
    /// dropped only when the agent has stopped (the queue is closed). Called from task threads.
    fn push(&self, mut report: Report) {
        let mut wait = Duration::from_millis(10);
        loop {
            match self.0.try_send(report) {
                Ok(()) | Err(mpsc::error::TrySendError::Closed(_)) => return,
                Err(mpsc::error::TrySendError::Full(r)) => {
                    report = r;
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(1));
                }
            }
        }
    }
}

/// A running task's line to the coordinator.
pub struct TaskContext {
    task_id: u64,
    attempt: u32,
    events: ReportQueue,
    agent: String,
    cancel: Arc<AtomicBool>,
    last_progress: Mutex<Option<Instant>>,
    bus: Bus,
    session: Arc<AgentSession>,
    runtime: tokio::runtime::Handle,
}

impl TaskContext {
    fn send(&self, event: TaskEvent) {
        self.events.push(Report {
            agent: self.agent.clone(),
            task_id: self.task_id,
            attempt: self.attempt,
            event,
        });
    }

    /// Reports progress; at most five times a second, and always the last unit.
    pub fn progress(&self, done: f64, total: f64, message: &str) {
        let mut last = self.last_progress.lock().unwrap_or_else(|p| p.into_inner());
        let due = last.is_none_or(|t| t.elapsed() >= Duration::from_millis(200)) || done >= total;
        if due {
            *last = Some(Instant::now());
            drop(last);
            self.send(TaskEvent::Progress { done, total, message: message.to_owned() });
        }
    }

    /// Reports a scalar.
    pub fn metric(&self, step: u64, name: &str, value: f64) {
        self.send(TaskEvent::Metric { step, name: name.to_owned(), value });
    }

    /// Reports a log line.
    pub fn log(&self, line: impl Into<String>) {
        self.send(TaskEvent::Log(line.into()));
    }

    /// Reports a written checkpoint.
    pub fn checkpoint(&self, step: u64, path: &str, sha256: &str) {
        self.send(TaskEvent::Checkpoint { step, path: path.to_owned(), sha256: sha256.to_owned() });
    }

    /// True once the coordinator asked this task to stop.
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// The agent's connection to the coordinator, and the runtime that drives it (a task's
    /// thread is not a runtime thread: use `runtime().block_on`).
    pub fn bus(&self) -> (&Bus, &tokio::runtime::Handle) {
        (&self.bus, &self.runtime)
    }

    /// The agent running the task.
    pub fn agent(&self) -> &str {
        &self.agent
    }

    /// Who this task's requests to the coordinator come from: its agent's session.
    pub fn identity(&self) -> Identity {
        Identity::Agent(self.session.clone())
    }

    /// The cancellation flag, for code that polls it.
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }
}

/// How an agent connects and how much it runs at once.
#[derive(Clone, Debug)]
pub struct AgentOptions {
    /// The coordinator's zenoh endpoint.
    pub coordinator: Endpoint,
    /// TLS and credentials for the link to it.
    pub security: LinkSecurity,
    /// Who we are.
    pub info: AgentInfo,
    /// Our session with the coordinator, made with the key we register with (without one,
    /// only an `--insecure` coordinator admits us); a sim actor's step service shares it.
    pub session: Arc<AgentSession>,
}

/// Runs the agent until `stop` resolves (Ctrl-C, SIGTERM). Running tasks are abandoned on stop:
/// the coordinator retries them elsewhere from their last checkpoint.
pub async fn run_agent(
    opts: AgentOptions,
    executor: Arc<dyn Executor>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<()> {
    // The coordinator refuses such an agent; refuse it here too, where the user sees why.
    opts.info.validate().map_err(|reason| crate::transport::TransportError::Invalid {
        what: "agent description",
        value: format!("{:?}", opts.info.id),
        reason,
    })?;
    let bus = Bus::open(&BusOptions::client(opts.coordinator.clone(), opts.security.clone(), None))
        .await?;
    let info = opts.info.clone();
    let _alive = bus.create_liveliness(&topic(ALIVE).join(&info.id)?).await?;
    let session = opts.session.clone();
    let files = crate::exchange::serve_files(&bus, session.clone()).await?;
    let cancels: Cancels = Arc::default();
    register(&bus, &info, &cancels, &session).await?;
    tracing::info!(
        "{} {} connected to {} (kinds: {}; {} slot(s))",
        info.role.as_str(),
        info.id,
        opts.coordinator,
        info.kinds.join(", "),
        info.slots
    );

    let (events_tx, events_rx) = ReportQueue::new(REPORT_QUEUE);
    let forwarder = tokio::spawn(forward_reports(
        bus.clone(),
        info.clone(),
        events_rx,
        cancels.clone(),
        session.clone(),
    ));
    let heartbeats =
        tokio::spawn(send_heartbeats(bus.clone(), info.clone(), cancels.clone(), session.clone()));
    let busy = Arc::new(AtomicU32::new(0));
    // Woken by a task thread when its slot frees.
    let slot_freed = Arc::new(tokio::sync::Notify::new());
    let poll = async {
        let next = topic(NEXT);
        loop {
            if busy.load(Ordering::SeqCst) >= info.slots {
                let _ =
                    tokio::time::timeout(Duration::from_millis(500), slot_freed.notified()).await;
                continue;
            }
            let request = NextRequest { agent: info.id.clone(), wait_ms: 1000 };
            let asked = Identity::Agent(session.clone())
                .request::<_, Option<Assignment>>(&bus, &next, &request, Duration::from_secs(5))
                .await;
            match asked {
                Ok(Some(task)) => {
                    busy.fetch_add(1, Ordering::SeqCst);
                    files.served.allow(&task.out);
                    let cancel = Arc::new(AtomicBool::new(false));
                    cancels.lock().unwrap_or_else(|p| p.into_inner()).push((
                        RunningAttempt { task_id: task.task_id, attempt: task.attempt },
                        cancel.clone(),
                    ));
                    let ctx = TaskContext {
                        task_id: task.task_id,
                        attempt: task.attempt,
                        events: events_tx.clone(),
                        agent: info.id.clone(),
                        cancel,
                        last_progress: Mutex::new(None),
                        bus: bus.clone(),
                        session: session.clone(),
                        runtime: tokio::runtime::Handle::current(),
                    };
                    let executor = executor.clone();
                    let busy = busy.clone();
                    let slot_freed = slot_freed.clone();
                    let cancels = cancels.clone();
                    let spawned = std::thread::Builder::new()
                        .name(format!("task-{}", task.task_id))
                        .spawn(move || {
                            // Acknowledge at once: an assignment whose reply was lost on the way
                            // is requeued by the coordinator when no acknowledgement comes.
                            ctx.send(TaskEvent::Started);
                            let outcome = hold_output(&task.out, &ctx).and_then(|_held| {
                                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                    executor.run(&task, &ctx).and_then(|summary| {
                                        // Sealed while the folder is still ours alone.
                                        crate::artifact::seal(&task.out)
                                            .map_err(TaskError::io(&task.out))?;
                                        Ok(summary)
                                    })
                                }))
                                .unwrap_or_else(|panic| {
                                    let what = panic
                                        .downcast_ref::<String>()
                                        .cloned()
                                        .or_else(|| {
                                            panic.downcast_ref::<&str>().map(|s| (*s).to_owned())
                                        })
                                        .unwrap_or_else(|| "unknown panic".into());
                                    Err(TaskError::Failed(format!("the task panicked: {what}")))
                                })
                            });
                            ctx.send(match outcome {
                                Ok(summary) => TaskEvent::Done(summary),
                                Err(e) => TaskEvent::Failed(e.to_string()),
                            });
                            cancels
                                .lock()
                                .unwrap_or_else(|p| p.into_inner())
                                .retain(|(running, _)| running.task_id != task.task_id);
                            busy.fetch_sub(1, Ordering::SeqCst);
                            slot_freed.notify_one();
                        });
                    if let Err(e) = spawned {
                        tracing::error!("cannot start a task thread: {e}");
                    }
                }
                Ok(None) => {}
                Err(TransportError::Remote { message, .. })
                    if message.contains("unknown agent") =>
                {
                    register(&bus, &info, &cancels, &session).await?;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(500)).await,
            }
        }
    };
    let outcome: Result<()> = tokio::select! {
        r = poll => r,
        () = stop => Ok(()),
    };
    forwarder.abort();
    heartbeats.abort();
    bus.close().await.ok();
    outcome
}

/// Takes a task's output folder for this attempt: an exclusive lock on `.NAME.lock` beside it,
/// which the kernel drops when the attempt's process ends. Another attempt of the task on this
/// host (one whose agent was declared dead but still runs, say after a SIGSTOP) holds it until
/// it stops, which it does at its next report, refused as stale; meanwhile this one waits, so
/// that two attempts never write one folder at once. (Across hosts each writes its own copy, and
/// only the current attempt's announcements are taken.)
fn hold_output(out: &Path, ctx: &TaskContext) -> std::result::Result<std::fs::File, TaskError> {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let parent = out.parent().unwrap_or(out);
    let path = parent.join(format!(".{name}.lock"));
    std::fs::create_dir_all(parent).map_err(TaskError::io(parent))?;
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(TaskError::io(&path))?;
    let mut waiting = false;
    loop {
        match lock.try_lock() {
            Ok(()) => return Ok(lock),
            Err(std::fs::TryLockError::WouldBlock) => {
                if !waiting {
                    ctx.log(format!(
                        "waiting for an earlier attempt, still running on this host, to release {}",
                        out.display()
                    ));
                    waiting = true;
                }
                if ctx.cancelled() {
                    return Err(TaskError::Cancelled);
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(TaskError::io(&path)(e)),
        }
    }
}

/// Registers with the attempts running here, retrying until the coordinator answers, and stops
/// those it says are no longer ours. A coordinator that refuses our credentials is an error.
async fn register(
    bus: &Bus,
    info: &AgentInfo,
    cancels: &Cancels,
    session: &AgentSession,
) -> Result<()> {
    let register = topic(REGISTER);
    let mut warned = false;
    loop {
        let running =
            cancels.lock().unwrap_or_else(|p| p.into_inner()).iter().map(|(r, _)| *r).collect();
        let registration = Registration { info: info.clone(), running };
        let (sealed, pending) = session.seal_registration(&register, &registration);
        let answer =
            bus.request_bytes(&register, sealed, Duration::from_secs(3)).await.and_then(|bytes| {
                serde_json::from_slice::<Registered>(&bytes).map_err(|e| TransportError::Decode {
                    topic: register.to_string(),
                    reason: e.to_string(),
                })
            });
        match answer {
            Ok(registered) => {
                session.establish(pending, registered.session.as_deref());
                cancel(cancels, &registered.cancel);
                return Ok(());
            }
            Err(e @ TransportError::Remote { .. }) if e.to_string().contains("refused") => {
                return Err(e);
            }
            Err(e) => {
                if !warned {
                    tracing::warn!("waiting for the coordinator: {e}");
                    warned = true;
                }
                tokio::time::sleep(Duration::from_millis(300)).await;
            }
        }
    }
}

/// Raises the cancel flags of `tasks`.
fn cancel(cancels: &Cancels, tasks: &[u64]) {
    for (running, flag) in cancels.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        if tasks.contains(&running.task_id) {
            tracing::warn!("task {} is no longer ours: stopping it", running.task_id);
            flag.store(true, Ordering::Relaxed);
        }
    }
}

/// Sends each report in order, retrying each until acknowledged; applies cancellations.
async fn forward_reports(
    bus: Bus,
    info: AgentInfo,
    mut events: mpsc::Receiver<Report>,
    cancels: Cancels,
    session: Arc<AgentSession>,
) {
    let report: Topic = topic(REPORT);
    let identity = Identity::Agent(session.clone());
    while let Some(event) = events.recv().await {
        loop {
            match identity
                .request::<_, ReportAck>(&bus, &report, &event, Duration::from_secs(5))
                .await
            {
                Ok(ack) => {
                    if ack.unknown_agent {
                        if let Err(e) = register(&bus, &info, &cancels, &session).await {
                            tracing::error!("{e}");
                            return;
                        }
                        continue;
                    }
                    if ack.cancel {
                        cancel(&cancels, &[event.task_id]);
                    }
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(300)).await,
            }
        }
    }
}

/// Tells the coordinator every [`HEARTBEAT_EVERY`] that this agent lives, however long its tasks
/// stay quiet (one not heard from within its lease counts as dead), and registers again when the
/// coordinator does not know us.
async fn send_heartbeats(bus: Bus, info: AgentInfo, cancels: Cancels, session: Arc<AgentSession>) {
    let (heartbeat, identity) = (topic(HEARTBEAT), Identity::Agent(session.clone()));
    let beat = Heartbeat { agent: info.id.clone() };
    loop {
        tokio::time::sleep(HEARTBEAT_EVERY).await;
        match identity.request::<_, HeartbeatAck>(&bus, &heartbeat, &beat, HEARTBEAT_EVERY).await {
            Ok(ack) if ack.unknown_agent => {
                if let Err(e) = register(&bus, &info, &cancels, &session).await {
                    tracing::error!("{e}");
                    return;
                }
            }
            Ok(_) => {}
            Err(e) => tracing::debug!("heartbeat: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    fn report(step: u64) -> Report {
        Report {
            agent: "w".into(),
            task_id: 1,
            attempt: 1,
            event: TaskEvent::Metric { step, name: "loss".into(), value: 0.0 },
        }
    }

    #[test]
    fn a_full_report_queue_holds_up_its_task_and_loses_nothing() {
        let (queue, mut rx) = ReportQueue::new(2);
        let pushed = Arc::new(AtomicUsize::new(0));
        let task = {
            let pushed = pushed.clone();
            std::thread::spawn(move || {
                for step in 0..5 {
                    queue.push(report(step));
                    pushed.fetch_add(1, Ordering::SeqCst);
                }
            })
        };
        // Nobody drains: the task waits after filling the queue.
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(pushed.load(Ordering::SeqCst), 2);
        let mut steps = Vec::new();
        while steps.len() < 5 {
            match rx.try_recv() {
                Ok(Report { event: TaskEvent::Metric { step, .. }, .. }) => steps.push(step),
                Ok(other) => panic!("unexpected {other:?}"),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        task.join().unwrap_or_else(|_| panic!("the task thread panicked"));
        assert_eq!(steps, [0, 1, 2, 3, 4], "every report, in order");
        // Once the agent has stopped, a report is dropped rather than waited on forever.
        let (queue, rx) = ReportQueue::new(1);
        drop(rx);
        queue.push(report(9));
    }
}
