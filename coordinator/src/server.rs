//! The coordinator process: the gRPC API for users, the zenoh control services for agents
//! (register, next, report, liveliness), over one [`Scheduler`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdmi_shared::api::coordinator_server::CoordinatorServer;
use hdmi_shared::runtime::{
    AGENTS, ALIVE, CHECKPOINT, NEXT, NextRequest, REGISTER, REPORT, Registered, Registration,
    Report, topic,
};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity};

use crate::api::{Api, check_token};
use crate::dag::Planner;
use crate::error::{Error, Result};
use crate::journal::Durability;
use crate::scheduler::{RetryPolicy, Scheduler};
use crate::state::Shared;
use crate::tls::ServerTls;
use tonic::service::interceptor::InterceptedService;

/// How to run a coordinator.
#[derive(Clone)]
pub struct CoordinatorOptions {
    /// Run root: `journal.sqlite`, `artifacts/`, `jobs/`.
    pub root: PathBuf,
    /// gRPC listen address.
    pub grpc: SocketAddr,
    /// zenoh listen endpoint for agents.
    pub zenoh: Endpoint,
    /// The zenoh listener's TLS identity and the users it accepts.
    pub zenoh_security: LinkSecurity,
    /// The certificate and key the API and the dashboard serve TLS with, if any.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Bearer token required on every API call, if set.
    pub token: Option<String>,
    /// Dashboard and Prometheus listen address (HTTP), if any.
    pub http: Option<SocketAddr>,
    /// Retries.
    pub policy: RetryPolicy,
    /// How journal writes reach the disk.
    pub durability: Durability,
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
    let scheduler = Scheduler::open(&opts.root, opts.policy, opts.durability)?;
    let shared = Arc::new(Shared::new(scheduler, planner)?);
    let bus = Bus::open(&BusOptions {
        listen: vec![opts.zenoh.clone()],
        router: true,
        security: opts.zenoh_security.clone(),
        ..Default::default()
    })
    .await?;
    let _services = control_services(&bus, shared.clone()).await?;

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
        opts.root.join("journal.sqlite").display()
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

/// The agent-facing services; dropping the returned value stops them.
async fn control_services(bus: &Bus, shared: Arc<Shared>) -> Result<impl Send> {
    let s = shared.clone();
    let register = bus
        .create_service(&topic(REGISTER), move |r: Registration| {
            let s = s.clone();
            async move {
                r.info.validate()?;
                let id = r.info.id.clone();
                let cancel =
                    s.lock().scheduler.register(r.info, &r.running).map_err(|e| e.to_string())?;
                tracing::info!("agent {id} registered");
                s.work.notify_waiters();
                Ok(Registered { coordinator: s.instance.clone(), cancel })
            }
        })
        .await?;
    let s = shared.clone();
    let next = bus
        .create_service(&topic(NEXT), move |req: NextRequest| {
            let s = s.clone();
            async move {
                let deadline = Instant::now() + Duration::from_millis(req.wait_ms.min(5000));
                loop {
                    let notified = s.work.notified();
                    if let Some(task) =
                        s.lock().scheduler.next(&req.agent).map_err(|e| e.to_string())?
                    {
                        return Ok(Some(task));
                    }
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        return Ok(None);
                    }
                    let _ =
                        tokio::time::timeout(left.min(Duration::from_millis(200)), notified).await;
                }
            }
        })
        .await?;
    let s = shared.clone();
    let report = bus
        .create_service(&topic(REPORT), move |report: Report| {
            let s = s.clone();
            async move {
                let ends = matches!(
                    report.event,
                    hdmi_shared::runtime::TaskEvent::Done(_)
                        | hdmi_shared::runtime::TaskEvent::Failed(_)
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
                Ok(ack)
            }
        })
        .await?;
    let s = shared.clone();
    let checkpoint = bus
        .create_service(&topic(CHECKPOINT), move |task_id: u64| {
            let s = s.clone();
            async move { s.lock().scheduler.checkpoint(task_id).map_err(|e| e.to_string()) }
        })
        .await?;
    let s = shared.clone();
    let agents = bus
        .create_service(&topic(AGENTS), move |(): ()| {
            let s = s.clone();
            async move {
                let driver = s.lock();
                Ok(driver
                    .scheduler
                    .agents
                    .values()
                    .filter(|a| a.alive)
                    .map(|a| a.info.clone())
                    .collect::<Vec<_>>())
            }
        })
        .await?;
    // Sweeps also advance on a clock: after a restart, or when a trial ends without a report.
    let s = shared.clone();
    let sweeps = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let mut sched = s.lock();
            if let Err(e) = sched.advance_sweeps(s.planner.as_ref()) {
                tracing::error!("sweeps: {e}");
            }
            drop(sched);
            s.work.notify_waiters();
        }
    });
    let watch = bus.open_liveliness(&format!("{ALIVE}/*")).await?;
    let s = shared;
    let liveliness = tokio::spawn(async move {
        while let Some((key, alive)) = watch.recv().await {
            let agent = key.rsplit('/').next().unwrap_or_default().to_owned();
            if !alive {
                tracing::info!("agent {agent} is gone");
            }
            if let Err(e) = s.lock().scheduler.set_alive(&agent, alive) {
                tracing::error!("{e}");
            }
            s.work.notify_waiters();
        }
    });
    Ok((register, next, report, checkpoint, agents, AbortOnDrop(liveliness), AbortOnDrop(sweeps)))
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
