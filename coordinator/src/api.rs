//! The gRPC API (`hdmi.v1.Coordinator`, shared/proto/hdmi.proto) over the scheduler, with
//! bearer-token auth ([`check_token`]). Malformed requests get INVALID_ARGUMENT naming the field;
//! unknown ids get NOT_FOUND.

use std::io::Read;
use std::pin::Pin;
use std::sync::Arc;

use hdmi_shared::api::coordinator_server::Coordinator;
use hdmi_shared::api::{self, JobState, TaskState, job_event};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use crate::scheduler::{Event, Scheduler, SubmitError};
use crate::state::Shared;
use crate::sweep::driver::SweepDriver;

/// Events a watcher reads from the journal at a time while it catches up.
const BACKLOG_PAGE: usize = 1000;

/// Checks `authorization: Bearer TOKEN` when a token is configured.
#[allow(clippy::result_large_err)]
pub fn check_token(token: &Option<String>, req: Request<()>) -> Result<Request<()>, Status> {
    let Some(token) = token else { return Ok(req) };
    let given = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
    match given.and_then(|v| v.strip_prefix("Bearer ")) {
        Some(t) if constant_time_eq(t.as_bytes(), token.as_bytes()) => Ok(req),
        Some(_) => Err(Status::unauthenticated("the bearer token is wrong")),
        None => Err(Status::unauthenticated(
            "this coordinator requires `authorization: Bearer TOKEN` (hdmi: --token or HDMI_TOKEN)",
        )),
    }
}

pub(crate) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The service.
pub struct Api {
    pub(crate) shared: Arc<Shared>,
}

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

fn require_id(id: u64, field: &str) -> Result<u64, Status> {
    if id == 0 {
        Err(Status::invalid_argument(format!("`{field}`: must be set (ids start at 1)")))
    } else {
        Ok(id)
    }
}

/// A job as the API shows it.
pub fn job_view(s: &Scheduler, id: u64) -> Option<api::Job> {
    let job = s.jobs.get(&id)?;
    let tasks = job
        .tasks
        .iter()
        .filter_map(|t| s.tasks.get(t))
        .map(|t| api::Task {
            id: t.record.id,
            name: t.record.name.clone(),
            kind: t.record.kind.clone(),
            state: t.record.state.into(),
            depends_on: t.record.deps.clone(),
            key: t.record.key.clone(),
            attempts: t.record.attempts,
            worker: t.record.worker.clone(),
            progress_done: t.progress.0,
            progress_total: t.progress.1,
            message: t.progress.2.clone(),
            error: t.record.error.clone(),
            cached: t.record.cached,
            out: t.record.out.to_string_lossy().into_owned(),
        })
        .collect();
    Some(api::Job {
        id,
        name: job.record.name.clone(),
        state: job.record.state.into(),
        error: job.record.error.clone(),
        out: job.record.out.to_string_lossy().into_owned(),
        tasks,
        created_unix: job.record.created,
        finished_unix: job.record.finished,
    })
}

/// A journaled event as the API shows it.
pub fn event_view(seq: u64, unix: f64, task: &str, body: &serde_json::Value) -> api::JobEvent {
    let event = if let Some(s) = body.get("job_state").and_then(|v| v.as_i64()) {
        Some(job_event::Event::JobState(s as i32))
    } else if let Some(s) = body.get("state").and_then(|v| v.as_i64()) {
        Some(job_event::Event::State(s as i32))
    } else if let Some(p) = body.get("progress") {
        Some(job_event::Event::Progress(api::Progress {
            done: p["done"].as_f64().unwrap_or(0.0),
            total: p["total"].as_f64().unwrap_or(0.0),
            message: p["message"].as_str().unwrap_or_default().to_owned(),
        }))
    } else if let Some(m) = body.get("metric") {
        Some(job_event::Event::Metric(api::Metric {
            step: m["step"].as_u64().unwrap_or(0),
            name: m["name"].as_str().unwrap_or_default().to_owned(),
            value: m["value"].as_f64().unwrap_or(f64::NAN),
        }))
    } else {
        body.get("log").and_then(|l| l.as_str()).map(|l| job_event::Event::Log(l.to_owned()))
    };
    api::JobEvent { seq, unix, task: task.to_owned(), event }
}

fn is_final(body: &serde_json::Value) -> bool {
    body.get("job_state").and_then(|v| v.as_i64()).is_some_and(|s| s != JobState::Running as i64)
}

type EventStream = Pin<Box<dyn Stream<Item = Result<api::JobEvent, Status>> + Send>>;
type ChunkStream = Pin<Box<dyn Stream<Item = Result<api::ArtifactChunk, Status>> + Send>>;
type SweepStream = Pin<Box<dyn Stream<Item = Result<api::Sweep, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Api {
    async fn submit_job(
        &self,
        req: Request<api::SubmitJobRequest>,
    ) -> Result<Response<api::Job>, Status> {
        let req = req.into_inner();
        if req.config_toml.trim().is_empty() {
            return Err(Status::invalid_argument("`config_toml`: empty"));
        }
        let origin =
            if req.origin.is_empty() { "the submitted config".to_owned() } else { req.origin };
        let planner = self.shared.planner.clone();
        let text = req.config_toml.clone();
        let plan = tokio::task::spawn_blocking(move || planner.plan(&text, &origin))
            .await
            .map_err(internal)?
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let mut guard = self.shared.lock();
        let s = &mut guard.scheduler;
        let id = s.submit(&req.config_toml, &plan).map_err(|e| match e {
            SubmitError::Config(e) => Status::invalid_argument(e.to_string()),
            SubmitError::Internal(e) => internal(e),
        })?;
        let view = job_view(s, id);
        drop(guard);
        self.shared.work.notify_waiters();
        view.map(Response::new).ok_or_else(|| Status::internal("job vanished"))
    }

    async fn get_job(
        &self,
        req: Request<api::GetJobRequest>,
    ) -> Result<Response<api::Job>, Status> {
        let id = require_id(req.into_inner().job_id, "job_id")?;
        job_view(&self.shared.lock().scheduler, id)
            .map(Response::new)
            .ok_or_else(|| Status::not_found(format!("no job {id}")))
    }

    async fn list_jobs(
        &self,
        _: Request<api::ListJobsRequest>,
    ) -> Result<Response<api::ListJobsResponse>, Status> {
        let guard = self.shared.lock();
        let s = &guard.scheduler;
        let jobs = s.jobs.keys().filter_map(|&id| job_view(s, id)).collect();
        Ok(Response::new(api::ListJobsResponse { jobs }))
    }

    async fn cancel_job(
        &self,
        req: Request<api::CancelJobRequest>,
    ) -> Result<Response<api::Job>, Status> {
        let id = require_id(req.into_inner().job_id, "job_id")?;
        let mut guard = self.shared.lock();
        let s = &mut guard.scheduler;
        if !s.jobs.contains_key(&id) {
            return Err(Status::not_found(format!("no job {id}")));
        }
        s.cancel(id).map_err(internal)?;
        job_view(s, id).map(Response::new).ok_or_else(|| Status::internal("job vanished"))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        req: Request<api::WatchJobRequest>,
    ) -> Result<Response<EventStream>, Status> {
        let req = req.into_inner();
        let id = require_id(req.job_id, "job_id")?;
        let (mut live, journal) = {
            let guard = self.shared.lock();
            let s = &guard.scheduler;
            if !s.jobs.contains_key(&id) {
                return Err(Status::not_found(format!("no job {id}")));
            }
            // Subscribe before reading the backlog, so that no event falls between the two.
            (s.subscribe(), s.journal().path().to_owned())
        };
        let (tx, rx) = tokio::sync::mpsc::channel(256);
        tokio::spawn(async move {
            let mut last = req.after_seq;
            // The backlog a page at a time, from a reader of its own, outside the lock.
            loop {
                let journal = journal.clone();
                let page =
                    match crate::journal::read(journal, move |j| j.events(id, last, BACKLOG_PAGE))
                        .await
                    {
                        Ok(page) => page,
                        Err(e) => {
                            let _ = tx.send(Err(internal(e))).await;
                            return;
                        }
                    };
                let full = page.len() == BACKLOG_PAGE;
                for (seq, unix, task, body) in page {
                    last = seq;
                    if tx.send(Ok(event_view(seq, unix, &task, &body))).await.is_err()
                        || is_final(&body)
                    {
                        return;
                    }
                }
                if !full {
                    break;
                }
            }
            loop {
                let Event { seq, job_id, unix, task, body } = match live.recv().await {
                    Ok(e) => e,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                        let _ = tx.send(Err(Status::data_loss(format!("watcher fell {n} events behind; watch again with after_seq = {last}")))).await;
                        return;
                    }
                    Err(_) => return,
                };
                if job_id != id || seq <= last {
                    continue;
                }
                last = seq;
                if tx.send(Ok(event_view(seq, unix, &task, &body))).await.is_err()
                    || is_final(&body)
                {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list_workers(
        &self,
        _: Request<api::ListWorkersRequest>,
    ) -> Result<Response<api::ListWorkersResponse>, Status> {
        let guard = self.shared.lock();
        let s = &guard.scheduler;
        let workers = s
            .agents
            .values()
            .map(|a| api::Worker {
                id: a.info.id.clone(),
                role: a.info.role.as_str().to_owned(),
                host: a.info.hostname.clone(),
                cores: a.info.cores,
                devices: a.info.devices.clone(),
                free_memory_bytes: a.info.free_memory_bytes,
                kinds: a.info.kinds.clone(),
                alive: a.alive,
                running: a
                    .running
                    .iter()
                    .filter_map(|t| s.tasks.get(t))
                    .map(|t| format!("{}/{}", t.record.job_id, t.record.name))
                    .collect(),
                last_seen_unix: a.last_seen,
            })
            .collect();
        Ok(Response::new(api::ListWorkersResponse { workers }))
    }

    type GetArtifactStream = ChunkStream;

    async fn get_artifact(
        &self,
        req: Request<api::GetArtifactRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        let req = req.into_inner();
        let id = require_id(req.task_id, "task_id")?;
        let rel = std::path::Path::new(&req.path);
        if req.path.is_empty()
            || rel.is_absolute()
            || rel.components().any(|c| !matches!(c, std::path::Component::Normal(_)))
        {
            return Err(Status::invalid_argument(format!(
                "`path`: `{}` must be a relative path inside the task's output folder",
                req.path
            )));
        }
        let out = {
            let guard = self.shared.lock();
            let task = guard
                .scheduler
                .tasks
                .get(&id)
                .ok_or_else(|| Status::not_found(format!("no task {id}")))?;
            if task.record.state != TaskState::Done {
                return Err(Status::failed_precondition(format!("task {id} is not done")));
            }
            task.record.out.clone()
        };
        let file = out.join(rel);
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let sha = tokio::task::spawn_blocking({
            let file = file.clone();
            move || -> std::io::Result<(String, u64)> {
                Ok((hdmi_shared::fs::file_sha256(&file)?, std::fs::metadata(&file)?.len()))
            }
        })
        .await
        .map_err(internal)?
        .map_err(|e| Status::not_found(format!("{}: {e}", file.display())))?;
        tokio::task::spawn_blocking(move || {
            let mut f = match std::fs::File::open(&file) {
                Ok(f) => f,
                Err(e) => {
                    let _ = tx
                        .blocking_send(Err(Status::not_found(format!("{}: {e}", file.display()))));
                    return;
                }
            };
            let mut first = true;
            loop {
                let mut buf = vec![0u8; 1 << 20];
                let n = match f.read(&mut buf) {
                    Ok(n) => n,
                    Err(e) => {
                        let _ = tx.blocking_send(Err(Status::internal(e.to_string())));
                        return;
                    }
                };
                if n == 0 && !first {
                    return;
                }
                buf.truncate(n);
                let chunk = api::ArtifactChunk {
                    data: buf,
                    sha256: if first { sha.0.clone() } else { String::new() },
                    size: if first { sha.1 } else { 0 },
                };
                first = false;
                if tx.blocking_send(Ok(chunk)).is_err() || n == 0 {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn submit_sweep(
        &self,
        req: Request<api::SubmitSweepRequest>,
    ) -> Result<Response<api::Sweep>, Status> {
        let req = req.into_inner();
        if req.sweep_toml.trim().is_empty() {
            return Err(Status::invalid_argument("`sweep_toml`: empty"));
        }
        let origin =
            if req.origin.is_empty() { "the submitted sweep".to_owned() } else { req.origin };
        let shared = self.shared.clone();
        let id = tokio::task::spawn_blocking(move || {
            let planner = shared.planner.clone();
            let mut s = shared.lock();
            s.submit_sweep(&req.sweep_toml, &origin, planner.as_ref())
        })
        .await
        .map_err(internal)?
        .map_err(|e| match e {
            SubmitError::Config(e) => Status::invalid_argument(e.to_string()),
            SubmitError::Internal(e) => internal(e),
        })?;
        self.shared.work.notify_waiters();
        sweep_view(&self.shared.lock(), id, false)
            .map(Response::new)
            .ok_or_else(|| Status::internal("sweep vanished"))
    }

    async fn get_sweep(
        &self,
        req: Request<api::GetSweepRequest>,
    ) -> Result<Response<api::Sweep>, Status> {
        let id = require_id(req.into_inner().sweep_id, "sweep_id")?;
        sweep_view(&self.shared.lock(), id, true)
            .map(Response::new)
            .ok_or_else(|| Status::not_found(format!("no sweep {id}")))
    }

    async fn list_sweeps(
        &self,
        _: Request<api::ListSweepsRequest>,
    ) -> Result<Response<api::ListSweepsResponse>, Status> {
        let s = self.shared.lock();
        let sweeps = s.sweeps.keys().filter_map(|&id| sweep_view(&s, id, false)).collect();
        Ok(Response::new(api::ListSweepsResponse { sweeps }))
    }

    type WatchSweepStream = SweepStream;

    async fn watch_sweep(
        &self,
        req: Request<api::WatchSweepRequest>,
    ) -> Result<Response<SweepStream>, Status> {
        let id = require_id(req.into_inner().sweep_id, "sweep_id")?;
        if !self.shared.lock().sweeps.contains_key(&id) {
            return Err(Status::not_found(format!("no sweep {id}")));
        }
        let shared = self.shared.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        tokio::spawn(async move {
            // Trials change state on the scheduler's clock; a snapshot goes out when they did.
            let fingerprint = |v: &api::Sweep| {
                (v.state, v.trials.iter().map(|t| (t.state, t.job_ids.len())).collect::<Vec<_>>())
            };
            let mut last = None;
            loop {
                let Some(view) = sweep_view(&shared.lock(), id, false) else { return };
                let now = fingerprint(&view);
                let ended = view.state != api::SweepState::Running as i32;
                if last.as_ref() != Some(&now) {
                    last = Some(now);
                    if tx.send(Ok(view)).await.is_err() {
                        return;
                    }
                }
                if ended {
                    return;
                }
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn cancel_sweep(
        &self,
        req: Request<api::CancelSweepRequest>,
    ) -> Result<Response<api::Sweep>, Status> {
        let id = require_id(req.into_inner().sweep_id, "sweep_id")?;
        let mut s = self.shared.lock();
        if !s.sweeps.contains_key(&id) {
            return Err(Status::not_found(format!("no sweep {id}")));
        }
        s.cancel_sweep(id).map_err(internal)?;
        sweep_view(&s, id, false)
            .map(Response::new)
            .ok_or_else(|| Status::internal("sweep vanished"))
    }
}

/// A sweep as the API shows it; trials' checkpoints only `with_checkpoints` (GetSweep: they
/// take journal queries per trial).
pub fn sweep_view(s: &SweepDriver, id: u64, with_checkpoints: bool) -> Option<api::Sweep> {
    let run = s.sweeps.get(&id)?;
    let o = &run.sweep.settings.objective;
    let (cached, executed) = s.sweep_task_counts(id);
    Some(api::Sweep {
        id,
        name: run.record.name.clone(),
        state: run.record.state.into(),
        error: run.record.error.clone(),
        objective_task: o.task.clone(),
        objective_metric: o.metric.clone(),
        mode: match o.mode {
            crate::sweep::Mode::Max => "max".into(),
            crate::sweep::Mode::Min => "min".into(),
        },
        num_trials: run.sweep.num_trials as u32,
        trials: run
            .trials
            .iter()
            .map(|t| api::Trial {
                index: t.index as u32,
                state: t.state.into(),
                params_json: t.point.to_string(),
                job_ids: t.jobs.clone(),
                has_value: t.value.is_some(),
                value: t.value.unwrap_or(0.0),
                error: t.error.clone(),
                checkpoints: if with_checkpoints {
                    s.trial_checkpoints(run, t).unwrap_or_default()
                } else {
                    Vec::new()
                },
            })
            .collect(),
        cached_tasks: cached as u32,
        executed_tasks: executed as u32,
        created_unix: run.record.created,
        finished_unix: run.record.finished,
    })
}
