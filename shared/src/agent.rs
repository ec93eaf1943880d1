//! The loop every agent process runs (`hdmi worker`, `hdmi sim-actor`): connect to the
//! coordinator over the [`Bus`], hold a liveliness token, register, pull tasks into free slots,
//! run each on its own OS thread through an [`Executor`], and forward its events — each one
//! retried until the coordinator acknowledges it, so a coordinator restart loses nothing.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use crate::runtime::{
    ALIVE, AgentInfo, Assignment, NEXT, NextRequest, REGISTER, REPORT, Registered, Registration,
    Report, ReportAck, RunningAttempt, TaskEvent, topic,
};
use crate::task::TaskError;
use crate::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Result, Topic};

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

/// A running task's line to the coordinator.
pub struct TaskContext {
    task_id: u64,
    attempt: u32,
    events: mpsc::UnboundedSender<Report>,
    agent: String,
    cancel: Arc<AtomicBool>,
    last_progress: Mutex<Option<Instant>>,
    bus: Bus,
    runtime: tokio::runtime::Handle,
}

impl TaskContext {
    fn send(&self, event: TaskEvent) {
        let _ = self.events.send(Report {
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
    let files = crate::exchange::serve_files(&bus, &info.id).await?;
    let cancels: Cancels = Arc::default();
    register(&bus, &info, &cancels).await;
    tracing::info!(
        "{} {} connected to {} (kinds: {}; {} slot(s))",
        info.role.as_str(),
        info.id,
        opts.coordinator,
        info.kinds.join(", "),
        info.slots
    );

    let (events_tx, events_rx) = mpsc::unbounded_channel::<Report>();
    let forwarder =
        tokio::spawn(forward_reports(bus.clone(), info.clone(), events_rx, cancels.clone()));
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
            match bus
                .request::<_, Option<Assignment>>(&next, &request, Duration::from_secs(5))
                .await
            {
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
                        runtime: tokio::runtime::Handle::current(),
                    };
                    // Acknowledge at once: an assignment whose reply was lost on the way is
                    // requeued by the coordinator when no acknowledgement comes.
                    ctx.send(TaskEvent::Started);
                    let executor = executor.clone();
                    let busy = busy.clone();
                    let slot_freed = slot_freed.clone();
                    let cancels = cancels.clone();
                    let spawned = std::thread::Builder::new()
                        .name(format!("task-{}", task.task_id))
                        .spawn(move || {
                            let outcome =
                                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                    executor.run(&task, &ctx)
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
                Err(crate::transport::TransportError::Remote { message, .. })
                    if message.contains("unknown agent") =>
                {
                    register(&bus, &info, &cancels).await;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(500)).await,
            }
        }
    };
    tokio::select! {
        () = poll => {}
        () = stop => {}
    }
    forwarder.abort();
    bus.close().await.ok();
    Ok(())
}

/// Registers with the attempts running here, retrying until the coordinator answers, and stops
/// those it says are no longer ours.
async fn register(bus: &Bus, info: &AgentInfo, cancels: &Cancels) {
    let register = topic(REGISTER);
    let mut warned = false;
    loop {
        let running =
            cancels.lock().unwrap_or_else(|p| p.into_inner()).iter().map(|(r, _)| *r).collect();
        let registration = Registration { info: info.clone(), running };
        match bus.request::<_, Registered>(&register, &registration, Duration::from_secs(3)).await {
            Ok(registered) => {
                cancel(cancels, &registered.cancel);
                return;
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
    mut events: mpsc::UnboundedReceiver<Report>,
    cancels: Cancels,
) {
    let report: Topic = topic(REPORT);
    while let Some(event) = events.recv().await {
        loop {
            match bus.request::<_, ReportAck>(&report, &event, Duration::from_secs(5)).await {
                Ok(ack) => {
                    if ack.unknown_agent {
                        register(&bus, &info, &cancels).await;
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
