//! The coordinator process: the gRPC API for users, the zenoh control services for agents
//! (register, next, report, liveliness), over one [`Scheduler`].

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdmi_shared::api::coordinator_server::CoordinatorServer;
use hdmi_shared::auth::{Audience, AuthError, Gate, Secret, TicketScope, Verified};
use hdmi_shared::exchange::FILES;
use hdmi_shared::runtime::{
    AGENTS, ALIVE, CHECKPOINT, CheckpointLocation, HEARTBEAT, Heartbeat, HeartbeatAck, LiveAgent,
    NEXT, NextRequest, REGISTER, REPORT, Registered, Registration, Report, ReportAck, Role, topic,
};
use hdmi_shared::sim::SIM;
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, PeerRights};

use crate::api::{Api, check_token};
use crate::dag::Planner;
use crate::error::{Error, Result};
use crate::journal::{Durability, Journal};
use crate::scheduler::{RetryPolicy, RunRoot, Scheduler, check_artifact};
use crate::state::Shared;
use crate::tls::ServerTls;
use tonic::service::interceptor::InterceptedService;

/// How to run a coordinator.
pub struct CoordinatorOptions {
    /// Run root, locked: `journal.sqlite`, `artifacts/`, `jobs/`.
    pub root: RunRoot,
    /// gRPC listen address.
    pub grpc: SocketAddr,
    /// zenoh listen endpoint for agents.
    pub zenoh: Endpoint,
    /// The zenoh listener's TLS identity and the users it accepts.
    pub zenoh_security: LinkSecurity,
    /// Users of the users file who log in as clients (`hdmi checkpoint fetch`), without the
    /// rights of agents.
    pub zenoh_clients: Vec<String>,
    /// The certificate and key the API and the dashboard serve TLS with, if any.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Bearer token required on every API call, if set.
    pub token: Option<String>,
    /// The key agents must register with (`None`: admit agents unauthenticated, `--insecure`).
    pub agent_key: Option<Secret>,
    /// Dashboard and Prometheus listen address (HTTP), if any.
    pub http: Option<SocketAddr>,
    /// Retries.
    pub policy: RetryPolicy,
    /// How journal writes reach the disk.
    pub durability: Durability,
}

/// Runs the planner's spec migrations on the journal at `path` (each once per journal).
fn migrate_specs(path: &Path, durability: Durability, planner: &dyn Planner) -> Result<()> {
    let migrations = planner.spec_migrations();
    if migrations.is_empty() {
        return Ok(());
    }
    let mut journal = Journal::open(path, durability)?;
    for m in &migrations {
        if let Some(done) = journal.migrate_specs(m)? {
            tracing::info!(
                "journal migration `{}`: {} tasks rewritten, {} artifacts moved to their new key, \
                 {} unfinished tasks' folders renamed after it, {} stale tasks left as they were",
                m.name,
                done.tasks,
                done.artifacts,
                done.folders,
                done.stale
            );
        }
    }
    Ok(())
}

/// Runs a coordinator until `stop` resolves.
pub async fn serve(
    opts: CoordinatorOptions,
    planner: Arc<dyn Planner>,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    if opts.token.as_deref().is_some_and(|t| t.trim().is_empty()) {
        // `Bearer ` + nothing would match it: an empty token lets every caller in.
        return Err(Error::Serve(
            "the API token is empty (--token \"\" or HDMI_TOKEN=): give a token, or unset it"
                .into(),
        ));
    }
    let tls = match &opts.tls {
        Some((cert, key)) => Some(ServerTls::load(cert, key)?),
        None => None,
    };
    let journal = opts.root.path().join("journal.sqlite");
    migrate_specs(&journal, opts.durability, planner.as_ref())?;
    let scheduler = Scheduler::open_locked(opts.root, opts.policy, opts.durability)?;
    let shared = Arc::new(Shared::new(scheduler, planner)?);
    let agent_users = match (&opts.zenoh_security.users_file, opts.zenoh_clients.is_empty()) {
        (Some(file), false) => hdmi_shared::transport::users_in(file)?
            .into_iter()
            .filter(|u| !opts.zenoh_clients.contains(u))
            .collect(),
        _ => Vec::new(),
    };
    let bus = Bus::open(&BusOptions {
        listen: vec![opts.zenoh.clone()],
        router: true,
        security: opts.zenoh_security.clone(),
        rights: Some(PeerRights {
            // Only agents' own services may be served by others: nobody but this process
            // answers on `hdmi/coord/*` (where registrations and tokens go).
            served_by_peers: vec![format!("{FILES}/*"), format!("{SIM}/*")],
            clients: opts.zenoh_clients.clone(),
            agents: agent_users,
            // Clients may ask where a checkpoint is and fetch it, nothing an agent asks.
            agents_only: [REGISTER, NEXT, REPORT, HEARTBEAT, AGENTS]
                .into_iter()
                .map(str::to_owned)
                .chain([format!("{SIM}/**")])
                .collect(),
        }),
        ..Default::default()
    })
    .await?;
    if opts.agent_key.is_none() {
        tracing::warn!("agents are admitted without authentication (--insecure)");
    }
    let gate = Arc::new(Gate::new(opts.agent_key.clone(), opts.token.clone()));
    let _services = control_services(&bus, shared.clone(), gate).await?;

    let token = opts.token.clone();
    let authenticated = move |req| check_token(&token, req);
    let api =
        CoordinatorServer::with_interceptor(Api { shared: shared.clone() }, authenticated.clone());
    // Reflection in both versions (gRPC's tools moved to v1, but clients such as Python's
    // grpcio-reflection still speak only v1alpha), behind the same token as the API: it lists
    // nothing secret, but a coordinator with a token answers nobody without it.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(hdmi_shared::api::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 =
        reflection().build_v1().map_err(|e| Error::Serve(format!("reflection: {e}")))?;
    let reflection_v1alpha =
        reflection().build_v1alpha().map_err(|e| Error::Serve(format!("reflection: {e}")))?;
    let reflection_v1 = InterceptedService::new(reflection_v1, authenticated.clone());
    let reflection_v1alpha = InterceptedService::new(reflection_v1alpha, authenticated);
    let listener = tokio::net::TcpListener::bind(opts.grpc)
        .await
        .map_err(|e| Error::Serve(format!("cannot listen on {} for gRPC: {e}", opts.grpc)))?;
    tracing::info!(
        "gRPC on {}://{}, agents on {}, journal {}",
        if tls.is_some() { "https" } else { "http" },
        listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        opts.zenoh,
        journal.display()
    );
    let _http = match opts.http {
        Some(addr) => {
            let l = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|e| Error::Serve(format!("cannot listen on {addr} for HTTP: {e}")))?;
            tracing::info!(
                "dashboard on {}://{}/ (Prometheus: /metrics)",
                if tls.is_some() { "https" } else { "http" },
                l.local_addr().map(|a| a.to_string()).unwrap_or_default()
            );
            let app = crate::http::router(shared.clone(), opts.token.clone());
            let tls = tls.clone();
            Some(AbortOnDrop(tokio::spawn(async move {
                let served = match tls {
                    Some(tls) => tls.serve(l, app).await,
                    None => axum::serve(l, app).await,
                };
                if let Err(e) = served {
                    tracing::error!("HTTP server: {e}");
                }
            })))
        }
        None => None,
    };
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = &tls {
        server =
            server.tls_config(tls.grpc()).map_err(|e| Error::Serve(format!("gRPC TLS: {e}")))?;
    }
    let result = server
        .add_service(api)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .serve_with_incoming_shutdown(incoming, stop)
        .await
        .map_err(|e| Error::Serve(format!("gRPC server: {e}")));
    bus.close().await.ok();
    result
}

/// The agent-facing services; dropping the returned value stops them. Each opens its requests
/// through `gate` ([`hdmi_shared::auth`]): a registration needs the agent key, everything after it
/// the session it made, and the body's agent must be the one that signed.
async fn control_services(bus: &Bus, shared: Arc<Shared>, gate: Arc<Gate>) -> Result<impl Send> {
    // Each service holds its own handles on the shared state and the gate, and each call its own.
    macro_rules! service {
        ($name:expr, |$s:ident, $g:ident, $bytes:ident| $body:block) => {{
            let (s, g) = (shared.clone(), gate.clone());
            bus.create_bytes_service(&topic($name), move |$bytes| {
                let ($s, $g) = (s.clone(), g.clone());
                async move $body
            })
            .await?
        }};
    }
    let register = service!(REGISTER, |s, g, bytes| {
        let (_, r): (_, Registration) =
            g.open(&topic(REGISTER), Audience::Registering, &bytes).map_err(|e| e.to_string())?;
        r.info.validate()?;
        let id = r.info.id.clone();
        let cancel = s.lock().scheduler.register(r.info, &r.running).map_err(|e| e.to_string())?;
        let session = g.register(&id, &bytes);
        tracing::info!(
            "agent {id} registered{}",
            if session.is_some() { "" } else { " (unauthenticated)" }
        );
        s.work.notify_waiters();
        json(&Registered { coordinator: s.instance.clone(), cancel, session })
    });
    let next = service!(NEXT, |s, g, bytes| {
        let (who, req): (_, NextRequest) =
            g.open(&topic(NEXT), Audience::Agents, &bytes).map_err(|e| e.to_string())?;
        signed_by(&who, &req.agent)?;
        let deadline = Instant::now() + Duration::from_millis(req.wait_ms.min(5000));
        loop {
            let notified = s.work.notified();
            if let Some(task) = s.lock().scheduler.next(&req.agent).map_err(|e| e.to_string())? {
                return json(&Some(task));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return json(&None::<()>);
            }
            let _ = tokio::time::timeout(left.min(Duration::from_millis(200)), notified).await;
        }
    });
    let report = service!(REPORT, |s, g, bytes| {
        let report = match g.open::<Report>(&topic(REPORT), Audience::Agents, &bytes) {
            Ok((who, report)) => {
                signed_by(&who, &report.agent)?;
                report
            }
            // A restarted coordinator knows no sessions: the agent registers again and
            // resends.
            Err(AuthError::UnknownSession(_)) => {
                return json(&ReportAck { cancel: false, unknown_agent: true });
            }
            Err(e) => return Err(e.to_string()),
        };
        let ends = matches!(
            report.event,
            hdmi_shared::runtime::TaskEvent::Done(_) | hdmi_shared::runtime::TaskEvent::Failed(_)
        );
        let ack = {
            let mut driver = s.lock();
            let ack = driver.scheduler.report(report).map_err(|e| e.to_string())?;
            if let Err(e) = driver.advance_sweeps(s.planner.as_ref()) {
                tracing::error!("sweeps: {e}");
            }
            ack
        };
        if ends {
            s.work.notify_waiters();
        }
        json(&ack)
    });
    let heartbeat = service!(HEARTBEAT, |s, g, bytes| {
        let beat = match g.open::<Heartbeat>(&topic(HEARTBEAT), Audience::Agents, &bytes) {
            Ok((who, beat)) => {
                signed_by(&who, &beat.agent)?;
                beat
            }
            Err(AuthError::UnknownSession(_)) => {
                return json(&HeartbeatAck { unknown_agent: true });
            }
            Err(e) => return Err(e.to_string()),
        };
        let known = s.lock().scheduler.heard_from(&beat.agent);
        json(&HeartbeatAck { unknown_agent: !known })
    });
    let checkpoint = service!(CHECKPOINT, |s, g, bytes| {
        let (_, task_id): (_, u64) = g
            .open(&topic(CHECKPOINT), Audience::AgentsAndClients, &bytes)
            .map_err(|e| e.to_string())?;
        let (location, out) = {
            let driver = s.lock();
            let location = driver.scheduler.checkpoint(task_id).map_err(|e| e.to_string())?;
            (location, driver.scheduler.tasks.get(&task_id).map(|t| t.record.out.clone()))
        };
        // The ticket opens the task's whole folder: a consumer pinned to an earlier
        // checkpoint of it fetches that one.
        json(&location.zip(out).map(|(loc, out)| CheckpointLocation {
            ticket: g.ticket(&loc.agent, TicketScope::Files(&out)),
            ..loc
        }))
    });
    let agents = service!(AGENTS, |s, g, bytes| {
        let (who, ()) =
            g.open(&topic(AGENTS), Audience::Agents, &bytes).map_err(|e| e.to_string())?;
        let asker = match &who {
            Verified::Agent(Some(agent)) => Some(agent.as_str()),
            _ => None,
        };
        let driver = s.lock();
        let live = driver.scheduler.agents.values().filter(|a| a.alive).map(|a| {
            // The asker's ticket for its sessions on each sim actor.
            let ticket = match (a.info.role, asker) {
                (Role::SimActor, Some(asker)) => {
                    g.ticket(&a.info.id, TicketScope::SimSessions(asker))
                }
                _ => String::new(),
            };
            LiveAgent { info: a.info.clone(), ticket }
        });
        json(&live.collect::<Vec<_>>())
    });
    // Cached artifacts are checked against their seals before any task reuses them, off the
    // lock (a large dataset takes a while to hash).
    let s = shared.clone();
    let checker = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            let pending = s.lock().scheduler.unverified_artifacts();
            for (key, out) in pending {
                let outcome = tokio::task::spawn_blocking(move || check_artifact(&out))
                    .await
                    .unwrap_or_else(|e| Err(e.to_string()));
                if let Err(e) = s.lock().scheduler.artifact_checked(&key, outcome) {
                    tracing::error!("{e}");
                }
                s.work.notify_waiters();
            }
        }
    });
    // On a clock: sweeps advance (after a restart, or when a trial ends without a report), and
    // agents not heard from within their lease are declared dead.
    let s = shared.clone();
    let clock = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let mut sched = s.lock();
            if let Err(e) = sched.advance_sweeps(s.planner.as_ref()) {
                tracing::error!("sweeps: {e}");
            }
            match sched.scheduler.expire_silent_agents() {
                Ok(silent) => {
                    for agent in silent {
                        tracing::warn!("agent {agent} went silent: its tasks are retried");
                    }
                }
                Err(e) => tracing::error!("{e}"),
            }
            drop(sched);
            s.work.notify_waiters();
        }
    });
    // A vanished liveliness token tells of a death at once. A token's appearance says nothing
    // (anyone may declare one under an agent's name): only a sealed request revives an agent.
    let watch = bus.open_liveliness(&format!("{ALIVE}/*")).await?;
    let s = shared;
    let liveliness = tokio::spawn(async move {
        while let Some((key, alive)) = watch.recv().await {
            if alive {
                continue;
            }
            let agent = key.rsplit('/').next().unwrap_or_default().to_owned();
            tracing::info!("agent {agent} is gone");
            if let Err(e) = s.lock().scheduler.agent_died(&agent, "died") {
                tracing::error!("{e}");
            }
            s.work.notify_waiters();
        }
    });
    Ok((
        (register, next, report, heartbeat, checkpoint, agents),
        AbortOnDrop(liveliness),
        AbortOnDrop(clock),
        AbortOnDrop(checker),
    ))
}

/// A reply as JSON.
fn json(reply: &impl serde::Serialize) -> std::result::Result<Vec<u8>, String> {
    serde_json::to_vec(reply).map_err(|e| e.to_string())
}

/// Checks that the agent a request names is the one whose session signed it (on an insecure
/// coordinator, the name is taken at its word).
fn signed_by(who: &Verified, agent: &str) -> std::result::Result<(), String> {
    match who {
        Verified::Agent(Some(signer)) if signer != agent => {
            Err(format!("a request signed by agent {signer} speaks for agent {agent}: refused"))
        }
        Verified::Client => Err("clients cannot speak for an agent".into()),
        _ => Ok(()),
    }
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
