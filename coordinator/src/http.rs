//! The coordinator's HTTP side (`--http`): a live dashboard, its JSON, and a Prometheus text
//! endpoint. Every path needs the API's bearer token when one is set, as `authorization: Bearer
//! TOKEN` or `?token=TOKEN` (the dashboard passes its own on to its requests).
//!
//! - `GET /`: the dashboard (one page, no external assets): jobs, sweeps, workers, the DAG of
//!   the selected job, its live training curves and evaluation scores, and a sweep view (the
//!   objective against each parameter, the best trials). It polls the JSON below.
//! - `GET /api/overview`: jobs (with tasks), sweeps (with trials) and workers.
//! - `GET /api/jobs/{id}/metrics`: every metric series of the job's tasks.
//! - `GET /metrics`: Prometheus text format (workers, tasks by state, queue depth, steps/s of
//!   running tasks, transport bytes of this process).

use std::collections::BTreeMap;
use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use hdmi_shared::api::TaskState;
use serde_json::{Value, json};

use crate::journal::Journal;
use crate::state::Shared;
use crate::sweep::driver::SweepDriver;

const DASHBOARD: &str = include_str!("dashboard.html");

struct Http {
    shared: Arc<Shared>,
    token: Option<String>,
}

/// The router, for [`crate::serve`].
pub fn router(shared: Arc<Shared>, token: Option<String>) -> Router {
    Router::new()
        .route("/", get(dashboard))
        .route("/metrics", get(prometheus))
        .route("/api/overview", get(overview))
        .route("/api/jobs/{id}/metrics", get(job_metrics))
        .with_state(Arc::new(Http { shared, token }))
}

type Params = Query<BTreeMap<String, String>>;

/// `Err(401)` unless the request carries the token (when one is set).
fn authorize(
    h: &Http,
    headers: &HeaderMap,
    params: &BTreeMap<String, String>,
) -> Result<(), Response> {
    let Some(token) = &h.token else { return Ok(()) };
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    let given = bearer.or(params.get("token").map(String::as_str));
    if given.is_some_and(|g| crate::api::constant_time_eq(g.as_bytes(), token.as_bytes())) {
        Ok(())
    } else {
        Err((
            StatusCode::UNAUTHORIZED,
            "this coordinator requires its token: `authorization: Bearer TOKEN` or `?token=TOKEN`\n",
        )
            .into_response())
    }
}

async fn dashboard(State(h): State<Arc<Http>>, headers: HeaderMap, Query(p): Params) -> Response {
    if let Err(r) = authorize(&h, &headers, &p) {
        return r;
    }
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], DASHBOARD).into_response()
}

/// The dashboard's data: jobs (newest first) with their DAGs, sweeps with trials, workers.
pub fn overview_json(driver: &SweepDriver) -> Value {
    let s = &driver.scheduler;
    let jobs: Vec<Value> = s
        .jobs
        .values()
        .rev()
        .map(|j| {
            let tasks: Vec<Value> = j
                .tasks
                .iter()
                .filter_map(|id| s.tasks.get(id))
                .map(|t| {
                    let r = &t.record;
                    json!({
                        "id": r.id, "name": r.name, "kind": r.kind, "state": r.state.name(),
                        "deps": r.deps, "follows": r.follows, "cached": r.cached, "worker": r.worker, "error": r.error,
                        "progress": [t.progress.0, t.progress.1], "message": t.progress.2,
                        "metrics": r.summary.get("metrics"),
                    })
                })
                .collect();
            json!({
                "id": j.record.id, "name": j.record.name, "state": j.record.state.name(),
                "error": j.record.error, "created": j.record.created, "tasks": tasks,
            })
        })
        .collect();
    let sweeps: Vec<Value> = driver
        .sweeps
        .values()
        .rev()
        .map(|run| {
            let o = &run.sweep.settings.objective;
            let trials: Vec<Value> = run
                .trials
                .iter()
                .map(|t| {
                    json!({
                        "index": t.index, "state": t.state as i32, "params": t.point, "value": t.value,
                        "jobs": t.jobs, "error": t.error,
                    })
                })
                .collect();
            json!({
                "id": run.record.id, "name": run.record.name,
                "state": run.record.state.name(), "error": run.record.error,
                "metric": o.metric, "mode": if o.mode == crate::sweep::Mode::Max { "max" } else { "min" },
                "num_trials": run.sweep.num_trials, "params": run.sweep.space.keys().collect::<Vec<_>>(),
                "trials": trials,
            })
        })
        .collect();
    let workers: Vec<Value> = s
        .agents
        .values()
        .map(|a| {
            json!({
                "id": a.info.id, "role": a.info.role, "host": a.info.hostname, "cores": a.info.cores,
                "alive": a.alive, "running": a.running.len(), "last_seen": a.last_seen,
            })
        })
        .collect();
    json!({ "jobs": jobs, "sweeps": sweeps, "workers": workers })
}

async fn overview(State(h): State<Arc<Http>>, headers: HeaderMap, Query(p): Params) -> Response {
    if let Err(r) = authorize(&h, &headers, &p) {
        return r;
    }
    let v = overview_json(&h.shared.lock());
    axum::Json(v).into_response()
}

async fn job_metrics(
    State(h): State<Arc<Http>>,
    headers: HeaderMap,
    Path(id): Path<u64>,
    Query(p): Params,
) -> Response {
    if let Err(r) = authorize(&h, &headers, &p) {
        return r;
    }
    let (tasks, journal) = {
        let guard = h.shared.lock();
        let s = &guard.scheduler;
        let Some(job) = s.jobs.get(&id) else {
            return (StatusCode::NOT_FOUND, format!("no job {id}\n")).into_response();
        };
        let tasks: Vec<(u64, String)> = job
            .tasks
            .iter()
            .filter_map(|tid| s.tasks.get(tid).map(|t| (*tid, t.record.name.clone())))
            .collect();
        (tasks, s.journal().path().to_owned())
    };
    // The series from a reader of the journal's own, outside the scheduler's lock.
    let read = crate::journal::read(journal, move |j| {
        let mut out = serde_json::Map::new();
        for (tid, name) in tasks {
            let mut series: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
            for (step, metric, value) in j.metrics(tid)? {
                series.entry(metric).or_default().push([step as f64, value]);
            }
            if !series.is_empty() {
                out.insert(name, json!(series));
            }
        }
        Ok(out)
    });
    match read.await {
        Ok(out) => axum::Json(Value::Object(out)).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("{e}\n")).into_response(),
    }
}

/// The Prometheus text exposition of the scheduler's state, less the running tasks' speeds,
/// which [`speeds_text`] reads from the journal: those tasks as (task id, labels).
pub fn prometheus_text(driver: &SweepDriver) -> (String, Vec<(u64, String)>) {
    let s = &driver.scheduler;
    let mut out = String::new();
    let mut gauge = |name: &str, help: &str, rows: Vec<(String, f64)>| {
        out += &format!("# HELP {name} {help}\n# TYPE {name} gauge\n");
        for (labels, v) in rows {
            out += &format!("{name}{labels} {v}\n");
        }
    };
    let mut agents: BTreeMap<(String, bool), f64> = BTreeMap::new();
    for a in s.agents.values() {
        *agents.entry((format!("{:?}", a.info.role).to_lowercase(), a.alive)).or_default() += 1.0;
    }
    gauge(
        "hdmi_agents",
        "Registered workers and sim actors, by role and liveliness.",
        agents
            .into_iter()
            .map(|((role, alive), n)| (format!("{{role=\"{role}\",alive=\"{alive}\"}}"), n))
            .collect(),
    );
    let mut by_state: BTreeMap<&str, f64> =
        ["waiting", "ready", "running", "done", "failed", "cancelled"]
            .iter()
            .map(|k| (*k, 0.0))
            .collect();
    for t in s.tasks.values() {
        *by_state.entry(t.record.state.name()).or_default() += 1.0;
    }
    let ready = by_state.get("ready").copied().unwrap_or(0.0);
    gauge(
        "hdmi_tasks",
        "Tasks by state.",
        by_state.into_iter().map(|(k, v)| (format!("{{state=\"{k}\"}}"), v)).collect(),
    );
    gauge(
        "hdmi_queue_depth",
        "Tasks ready and waiting for a worker.",
        vec![(String::new(), ready)],
    );
    let by_state = |states: Vec<&str>| {
        let mut counts: BTreeMap<&str, f64> = BTreeMap::new();
        for state in states {
            *counts.entry(state).or_default() += 1.0;
        }
        counts.into_iter().map(|(k, v)| (format!("{{state=\"{k}\"}}"), v)).collect()
    };
    let jobs = s.jobs.values().map(|j| j.record.state.name()).collect();
    gauge("hdmi_jobs", "Jobs by state.", by_state(jobs));
    let sweeps = driver.sweeps.values().map(|r| r.record.state.name()).collect();
    gauge("hdmi_sweeps", "Sweeps by state.", by_state(sweeps));
    let running = s
        .tasks
        .values()
        .filter(|t| t.record.state == TaskState::Running)
        .map(|t| {
            (t.record.id, format!("{{job=\"{}\",task=\"{}\"}}", t.record.job_id, t.record.name))
        })
        .collect();
    let (sent, received) = hdmi_shared::transport::traffic();
    out +=
        "# HELP hdmi_transport_bytes_total Bytes this coordinator sent and received over zenoh.\n";
    out += "# TYPE hdmi_transport_bytes_total counter\n";
    out += &format!("hdmi_transport_bytes_total{{direction=\"sent\"}} {sent}\n");
    out += &format!("hdmi_transport_bytes_total{{direction=\"received\"}} {received}\n");
    (out, running)
}

/// The speeds gauge: the last `steps_per_s` of each running task, (task id, labels).
fn speeds_text(j: &Journal, running: &[(u64, String)]) -> crate::Result<String> {
    let mut out = String::from(
        "# HELP hdmi_task_steps_per_second Training steps per second of running tasks.\n\
         # TYPE hdmi_task_steps_per_second gauge\n",
    );
    for (task, labels) in running {
        if let Some(v) = j.last_metric(*task, "steps_per_s")? {
            out += &format!("hdmi_task_steps_per_second{labels} {v}\n");
        }
    }
    Ok(out)
}

async fn prometheus(State(h): State<Arc<Http>>, headers: HeaderMap, Query(p): Params) -> Response {
    if let Err(r) = authorize(&h, &headers, &p) {
        return r;
    }
    let ((mut text, running), journal) = {
        let guard = h.shared.lock();
        (prometheus_text(&guard), guard.scheduler.journal().path().to_owned())
    };
    match crate::journal::read(journal, move |j| speeds_text(j, &running)).await {
        Ok(speeds) => text += &speeds,
        Err(e) => return (StatusCode::INTERNAL_SERVER_ERROR, format!("{e}\n")).into_response(),
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}
