//! The roles: `hdmi coordinator`, `hdmi worker` and `hdmi sim-actor`, with their link security.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Result, bail};
use clap::Args;
use hdmi_coordinator::launcher::AgentSecurity;
use hdmi_coordinator::{CoordinatorOptions, Durability, RetryPolicy, RunRoot};
use hdmi_shared::agent::{AgentOptions, run_agent};
use hdmi_shared::auth::{AGENT_KEY_FILE, AgentSession, Secret};
use hdmi_shared::runtime::{AgentInfo, Role};
use hdmi_shared::transport::{Endpoint, LinkSecurity};

use super::{runtime, shutdown_signal};

/// `hdmi coordinator`.
#[derive(Args)]
pub struct CoordinatorArgs {
    /// Run root: journal.sqlite, artifacts/, jobs/.
    #[arg(long, default_value = "runs")]
    root: PathBuf,
    /// gRPC listen address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    grpc: SocketAddr,
    /// zenoh listen endpoint for workers and sim actors.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    zenoh: String,
    /// Require this bearer token on every API call (or set HDMI_TOKEN).
    #[arg(long, env = "HDMI_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Attempts per task before its job fails.
    #[arg(long, default_value_t = 3)]
    max_attempts: u32,
    /// Seconds an agent may go unheard (it sends a heartbeat every 2 s) before it counts as dead
    /// and its tasks are retried.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(6..))]
    agent_lease: u64,
    /// How journal writes reach the disk: `full` (each transition on disk before it is
    /// acknowledged) or `normal` (fewer fsyncs; a power loss may undo the last transitions).
    #[arg(long, default_value = "full")]
    journal_sync: Durability,
    /// Serve the dashboard and Prometheus metrics (HTTP) on this address.
    #[arg(long)]
    http: Option<SocketAddr>,
    /// Serve the API and the dashboard over TLS with this certificate (PEM; `hdmi certs` makes
    /// one).
    #[arg(long, env = "HDMI_API_CERT", requires = "api_key")]
    api_cert: Option<PathBuf>,
    /// The private key (PEM) of --api-cert.
    #[arg(long, env = "HDMI_API_KEY", requires = "api_cert")]
    api_key: Option<PathBuf>,
    #[command(flatten)]
    zenoh_security: ZenohListenSecurity,
    /// The key agents must register with (64 hex digits, mode 600; `hdmi certs` makes one).
    /// Default: RUN_ROOT/agent.key, made if missing.
    #[arg(long, env = "HDMI_AGENT_KEY_FILE")]
    agent_key_file: Option<PathBuf>,
    /// Listen beyond loopback without the cluster safeguards (refused otherwise): a token for
    /// the API and dashboard, and TLS or a users file for zenoh; and, unless --agent-key-file
    /// is given, admit agents without authentication.
    #[arg(long)]
    insecure: bool,
}

/// The coordinator's zenoh listener: TLS on a `tls/` endpoint, and the users agents must log
/// in as (cluster profiles; DESIGN.md §2).
#[derive(Args, Clone, Default)]
pub struct ZenohListenSecurity {
    /// The certificate (PEM) a tls/ zenoh endpoint presents.
    #[arg(long, env = "HDMI_ZENOH_CERT", requires = "zenoh_key")]
    zenoh_cert: Option<PathBuf>,
    /// The private key (PEM) of --zenoh-cert.
    #[arg(long, env = "HDMI_ZENOH_KEY", requires = "zenoh_cert")]
    zenoh_key: Option<PathBuf>,
    /// `user:password` lines: agents must log in as one of them.
    #[arg(long, env = "HDMI_ZENOH_USERS")]
    zenoh_users: Option<PathBuf>,
    /// Users of --zenoh-users who log in as clients (`hdmi checkpoint fetch`), comma-separated:
    /// they may fetch checkpoints but not register, ask for tasks, report, serve or step sims.
    #[arg(long, env = "HDMI_ZENOH_CLIENT_USERS", value_delimiter = ',', requires = "zenoh_users")]
    zenoh_client_users: Vec<String>,
}

impl ZenohListenSecurity {
    /// The client users, each checked to be in the users file.
    fn clients(&self) -> Result<Vec<String>> {
        let Some(file) = &self.zenoh_users else { return Ok(Vec::new()) };
        if self.zenoh_client_users.is_empty() {
            return Ok(Vec::new());
        }
        let users = hdmi_shared::transport::users_in(file)?;
        for client in &self.zenoh_client_users {
            if !users.contains(client) {
                bail!("--zenoh-client-users {client}: no such user in {}", file.display());
            }
        }
        Ok(self.zenoh_client_users.clone())
    }

    fn link(&self) -> LinkSecurity {
        LinkSecurity {
            tls_identity: self.zenoh_cert.clone().zip(self.zenoh_key.clone()),
            users_file: self.zenoh_users.clone(),
            ..LinkSecurity::default()
        }
    }
}

/// How an agent (or the CLI) proves itself to the coordinator's zenoh listener and checks it.
#[derive(Args, Clone, Default)]
pub struct ZenohClientSecurity {
    /// The CA certificate (PEM) that signed the coordinator's zenoh certificate (tls/ endpoints).
    #[arg(long, env = "HDMI_ZENOH_CA")]
    pub(crate) zenoh_ca: Option<PathBuf>,
    /// The user to log in as (with --zenoh-password-file).
    #[arg(long, env = "HDMI_ZENOH_USER", requires = "zenoh_password_file")]
    pub(crate) zenoh_user: Option<String>,
    /// The file holding that user's password.
    #[arg(long, env = "HDMI_ZENOH_PASSWORD_FILE", requires = "zenoh_user")]
    zenoh_password_file: Option<PathBuf>,
}

impl ZenohClientSecurity {
    pub(crate) fn link(&self) -> LinkSecurity {
        LinkSecurity {
            tls_ca: self.zenoh_ca.clone(),
            credentials: self.zenoh_user.clone().zip(self.zenoh_password_file.clone()),
            ..LinkSecurity::default()
        }
    }

    /// The same settings as an agent's arguments (paths as the agent's node sees them).
    pub(crate) fn agent_args(&self) -> AgentSecurity {
        let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
        AgentSecurity {
            zenoh_ca: path(&self.zenoh_ca),
            zenoh_user: self.zenoh_user.clone(),
            zenoh_password_file: path(&self.zenoh_password_file),
            agent_key_file: None,
        }
    }
}

/// `hdmi worker` and `hdmi sim-actor`.
#[derive(Args)]
pub struct AgentArgs {
    /// The coordinator's zenoh endpoint.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    coordinator: String,
    /// Agent id (default: role-hostname-pid).
    #[arg(long)]
    id: Option<String>,
    /// Tasks run at once.
    #[arg(long, default_value_t = 1)]
    slots: u32,
    /// Threads per task (libtorch intra-op, rayon); `sac` and `d4rl` run libtorch on one whatever
    /// this says (`hdmi_workers::ONLINE_THREADS`).
    #[arg(long, default_value_t = 1)]
    threads: u32,
    #[command(flatten)]
    security: ZenohClientSecurity,
    /// The run's agent key (the coordinator's --agent-key-file; RUN_ROOT/agent.key by default
    /// there). Without it, only an --insecure coordinator admits this agent.
    #[arg(long, env = "HDMI_AGENT_KEY_FILE")]
    agent_key_file: Option<PathBuf>,
}

/// `hdmi coordinator`.
pub fn coordinator(args: CoordinatorArgs) -> Result<()> {
    let zenoh = Endpoint::parse(&args.zenoh)?;
    if !args.insecure {
        // What other hosts can reach is a cluster profile: it must authenticate (DESIGN.md §2).
        let exposed = |a: &SocketAddr| !a.ip().is_loopback();
        if args.token.is_none()
            && let Some(a) = std::iter::once(args.grpc).chain(args.http).find(exposed)
        {
            bail!(
                "{a} is reachable from other hosts: set a bearer token (--token or HDMI_TOKEN), \
                 or pass --insecure"
            );
        }
        if !zenoh.is_loopback() && !zenoh.is_tls() && args.zenoh_security.zenoh_users.is_none() {
            bail!(
                "--zenoh {zenoh} is reachable from other hosts: use a tls/ endpoint \
                 (--zenoh-cert, --zenoh-key) or make agents log in (--zenoh-users), or pass \
                 --insecure"
            );
        }
    }
    // The root first: a coordinator already on it keeps it, and its agent key, untouched.
    let root = RunRoot::lock(&args.root)?;
    let agent_key = match (&args.agent_key_file, args.insecure) {
        (Some(file), _) => Some(Secret::load(file)?),
        (None, true) => None,
        (None, false) => {
            let file = args.root.join(AGENT_KEY_FILE);
            let key = if file.exists() { Secret::load(&file)? } else { Secret::create(&file)? };
            eprintln!("agents register with the key in {} (--agent-key-file)", file.display());
            Some(key)
        }
    };
    let opts = CoordinatorOptions {
        root,
        grpc: args.grpc,
        zenoh,
        zenoh_security: args.zenoh_security.link(),
        zenoh_clients: args.zenoh_security.clients()?,
        tls: args.api_cert.zip(args.api_key),
        token: args.token,
        agent_key,
        http: args.http,
        policy: RetryPolicy {
            max_attempts: args.max_attempts.max(1),
            agent_lease: Duration::from_secs(args.agent_lease),
            ..RetryPolicy::default()
        },
        durability: args.journal_sync,
    };
    runtime()?.block_on(hdmi_coordinator::serve(
        opts,
        Arc::new(crate::job::JobPlanner),
        shutdown_signal(),
    ))?;
    Ok(())
}

/// `hdmi worker` / `hdmi sim-actor`.
pub fn agent(role: Role, args: AgentArgs) -> Result<()> {
    let coordinator = Endpoint::parse(&args.coordinator)?;
    hdmi_shared::transport::shm::scope_to(&coordinator);
    let security = args.security.link();
    // Before this process makes iceoryx2 resources of its own: iceoryx2 tells a dead node by its
    // process lock, which a process cannot see on its own nodes.
    let cleaned = hdmi_shared::transport::shm::remove_stale_resources();
    if cleaned > 0 {
        eprintln!("removed the shared-memory resources of {cleaned} dead process(es)");
    }
    let threads = args.threads.max(1);
    let _ = rayon::ThreadPoolBuilder::new().num_threads(threads as usize).build_global();
    let executor: Arc<dyn hdmi_shared::agent::Executor> = match role {
        Role::Worker => Arc::new(crate::report::ReportExecutor {
            inner: Arc::new(hdmi_workers::role::WorkerExecutor { threads: threads as i32 }),
        }),
        Role::SimActor => Arc::new(hdmi_sim::role::SimExecutor),
    };
    let info = AgentInfo::current(args.id, role, executor.kinds(), args.slots);
    let agent_key = args.agent_key_file.as_deref().map(Secret::load).transpose()?;
    let session = AgentSession::new(&info.id, agent_key);
    runtime()?.block_on(async move {
        // A sim actor also serves batched env steps (iceoryx2 on this host, zenoh elsewhere) to
        // the holders of its session's tickets.
        let _steps = match role {
            Role::SimActor => {
                Some(hdmi_sim::remote::serve_steps(&coordinator, &security, session.clone()).await?)
            }
            Role::Worker => None,
        };
        let opts = AgentOptions { coordinator, security, info, session };
        run_agent(opts, executor, shutdown_signal()).await
    })?;
    Ok(())
}
