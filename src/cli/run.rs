//! `hdmi run`: an embedded coordinator, local worker and sim-actor processes on loopback, one job.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use hdmi_coordinator::launcher::{AgentFleet, AgentSecurity, LocalLauncher};
use hdmi_coordinator::{CoordinatorOptions, Durability, RetryPolicy, RunRoot};
use hdmi_shared::api::JobState;
use hdmi_shared::transport::{Endpoint, LinkSecurity};

use super::client::{ApiArgs, Client};
use super::job::{print_job, print_report, watch};
use super::{runtime, shutdown_signal};
use crate::job::JobConfig;

/// `hdmi run`.
#[derive(Args)]
pub struct RunArgs {
    /// The job config (TOML).
    config: PathBuf,
    /// Run root: journal.sqlite, artifacts/, jobs/ (reused across runs: finished tasks are cached).
    #[arg(long, default_value = "runs")]
    root: PathBuf,
    /// Serve the dashboard and Prometheus metrics (HTTP) on this address; the URL printed carries
    /// the run's token.
    #[arg(long)]
    http: Option<SocketAddr>,
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// `hdmi run`: an embedded coordinator, local agents, one job.
pub fn run(args: RunArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let origin = args.config.display().to_string();
    let job = run_job(&text, &origin, &args.root, args.http)?;
    print_report(&job);
    Ok(())
}

/// Runs the job config `text` (from `origin`, for messages) with an embedded coordinator over
/// the run root `root` and local agents, to its end; returns the finished job, or the error
/// that ended it.
pub fn run_job(
    text: &str,
    origin: &str,
    root: &std::path::Path,
    http: Option<SocketAddr>,
) -> Result<hdmi_shared::api::Job> {
    let cfg = crate::job::parse(text, origin).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?.config;
    let grpc: SocketAddr = format!("127.0.0.1:{}", free_port()?).parse()?;
    let zenoh = Endpoint::parse(&format!("tcp/127.0.0.1:{}", free_port()?))?;
    // The embedded coordinator's API listens on loopback only, behind a one-run token.
    let mut secret = [0u8; 16];
    std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom")?, &mut secret)
        .context("cannot read /dev/urandom for the API token")?;
    let token = Some(hdmi_shared::fs::hex(&secret));
    // The root first: a coordinator already on it keeps it, and its agent key, untouched.
    let run_root = RunRoot::lock(root)?;
    let unfinished = unfinished_job(root, &cfg)?;
    // And its agents register with a one-run key.
    let agent_key_file = root.join(hdmi_shared::auth::AGENT_KEY_FILE);
    let agent_key = hdmi_shared::auth::Secret::create(&agent_key_file)?;
    let rt = runtime()?;
    rt.block_on(async move {
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = CoordinatorOptions {
            root: run_root,
            grpc,
            zenoh: zenoh.clone(),
            zenoh_security: LinkSecurity::default(),
            zenoh_clients: Vec::new(),
            tls: None,
            token: token.clone(),
            agent_key: Some(agent_key),
            http,
            policy: RetryPolicy {
                max_attempts: cfg.runtime.max_attempts,
                ..RetryPolicy::default()
            },
            durability: Durability::Full,
        };
        if let (Some(addr), Some(t)) = (http, &token) {
            eprintln!("dashboard: http://{addr}/?token={t}");
        }
        let mut server =
            tokio::spawn(hdmi_coordinator::serve(opts, Arc::new(crate::job::JobPlanner), async {
                let _ = stop_rx.await;
            }));
        let fleet = AgentFleet {
            coordinator: zenoh.to_string(),
            workers: cfg.runtime.workers,
            sim_actors: cfg.runtime.sim_actors,
            worker_slots: cfg.runtime.worker_slots,
            threads: cfg.runtime.threads,
            security: AgentSecurity {
                agent_key_file: Some(agent_key_file.display().to_string()),
                ..AgentSecurity::default()
            },
        };
        let exe = std::env::current_exe().context("cannot find the hdmi binary")?;
        let launcher = LocalLauncher::start(exe, fleet, root.join("logs"))
            .context("cannot start the local workers")?;
        let launcher = Arc::new(std::sync::Mutex::new(launcher));
        let supervisor = {
            let l = launcher.clone();
            tokio::spawn(async move {
                loop {
                    tokio::time::sleep(Duration::from_millis(500)).await;
                    let restarted = l.lock().unwrap_or_else(|p| p.into_inner()).supervise();
                    if let Ok(ids) = restarted {
                        for id in ids {
                            eprintln!("restarted {id}, which had exited");
                        }
                    }
                }
            })
        };
        let mut server_ended = false;
        let outcome = async {
            let api = ApiArgs { api: format!("http://{grpc}"), token: token.clone(), api_ca: None };
            // A coordinator that cannot start (an address in use, say) ends its task: say why
            // at once rather than after the client's patience runs out.
            let mut client = tokio::select! {
                client = Client::connect(&api, Duration::from_secs(30)) => client?,
                ended = &mut server => {
                    server_ended = true;
                    match ended {
                        Ok(Err(e)) => bail!("the embedded coordinator could not start: {e}"),
                        Ok(Ok(())) => bail!("the embedded coordinator stopped before the job"),
                        Err(e) => bail!("the embedded coordinator failed: {e}"),
                    }
                }
            };
            let id = match unfinished {
                Some(id) => {
                    eprintln!("resuming job {id}: this root's journal has it unfinished, from the same config");
                    id
                }
                None => client.submit(text, origin).await?.id,
            };
            let mut watcher = Client::connect(&api, Duration::from_secs(5)).await?;
            tokio::select! {
                job = watch(&mut watcher, id, false) => job,
                () = shutdown_signal() => {
                    eprintln!("interrupted: cancelling job {id}");
                    let job = client.cancel(id).await?;
                    print_job(&job);
                    bail!("job {id} cancelled");
                }
            }
        }
        .await;
        supervisor.abort();
        launcher.lock().unwrap_or_else(|p| p.into_inner()).stop(Duration::from_secs(3));
        let _ = stop_tx.send(());
        if !server_ended {
            let _ = server.await;
        }
        let job = outcome?;
        if job.state != JobState::Done as i32 {
            bail!("job {} {}: {}", job.id, JobState::name_of(job.state), job.error);
        }
        Ok(job)
    })
}

/// The newest job in `root`'s journal that is still running and was submitted with the config
/// `cfg` (compared parsed, so an edit of its comments or layout is the same config): an
/// `hdmi run` that ended before its job did (killed, or its machine gone) left it there, and
/// running the same config again resumes it rather than submitting a second job.
fn unfinished_job(root: &std::path::Path, cfg: &JobConfig) -> Result<Option<u64>> {
    let path = root.join("journal.sqlite");
    if !path.exists() {
        return Ok(None);
    }
    let journal = hdmi_coordinator::journal::Journal::reader(&path)?;
    let jobs = journal.jobs()?;
    // A config this code no longer parses is not this one.
    let same = |text: &str| crate::job::parse(text, "the journal").is_ok_and(|j| j.config == *cfg);
    let running = jobs.iter().rev().find(|j| j.state == JobState::Running && same(&j.config));
    Ok(running.map(|j| j.id))
}
