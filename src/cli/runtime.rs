//! The distributed runtime's commands: the roles (`hdmi coordinator | worker | sim-actor`), the
//! API client (`hdmi job submit | list | status | watch | cancel`), the laptop launcher
//! (`hdmi run`), and the cluster launchers (`hdmi launch slurm | kubernetes`).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use hdmi_coordinator::launcher::{
    AgentFleet, AgentSecurity, KubernetesOptions, LocalLauncher, SlurmOptions,
};
use hdmi_coordinator::{CoordinatorOptions, RetryPolicy};
use hdmi_shared::agent::{AgentOptions, run_agent};
use hdmi_shared::api::coordinator_client::CoordinatorClient;
use hdmi_shared::api::{self, JobState, TaskState, job_event};
use hdmi_shared::runtime::{AgentInfo, Role};
use hdmi_shared::transport::{Endpoint, LinkSecurity};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tonic::transport::Channel;

use crate::progress::{LinePacer, percent};

/// The default gRPC address of a standalone coordinator.
pub const DEFAULT_API: &str = "http://127.0.0.1:50051";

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
    /// Listen beyond loopback without the cluster safeguards (refused otherwise): a token for
    /// the API and dashboard, and TLS or a users file for zenoh.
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
}

impl ZenohListenSecurity {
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
    zenoh_ca: Option<PathBuf>,
    /// The user to log in as (with --zenoh-password-file).
    #[arg(long, env = "HDMI_ZENOH_USER", requires = "zenoh_password_file")]
    zenoh_user: Option<String>,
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
    fn agent_args(&self) -> AgentSecurity {
        let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
        AgentSecurity {
            zenoh_ca: path(&self.zenoh_ca),
            zenoh_user: self.zenoh_user.clone(),
            zenoh_password_file: path(&self.zenoh_password_file),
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
    /// Threads per task (libtorch intra-op, rayon).
    #[arg(long, default_value_t = 1)]
    threads: u32,
    #[command(flatten)]
    security: ZenohClientSecurity,
}

/// How to reach the API.
#[derive(Args, Clone)]
pub struct ApiArgs {
    /// The coordinator's gRPC URL.
    #[arg(long, env = "HDMI_API", default_value = DEFAULT_API)]
    pub(crate) api: String,
    /// Bearer token (or HDMI_TOKEN).
    #[arg(long, env = "HDMI_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    /// The CA certificate (PEM) that signed the coordinator's, for an https:// API.
    #[arg(long, env = "HDMI_API_CA")]
    pub(crate) api_ca: Option<PathBuf>,
}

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
}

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

/// `hdmi launch ...`: start agents on a cluster.
#[derive(Subcommand)]
pub enum LaunchCommand {
    /// Write an sbatch script that starts workers and sim actors with srun (`--submit` runs sbatch).
    Slurm {
        #[command(flatten)]
        fleet: FleetArgs,
        /// `--job-name`.
        #[arg(long, default_value = "hdmi")]
        job_name: String,
        /// `--partition`.
        #[arg(long)]
        partition: Option<String>,
        /// `--time`.
        #[arg(long, default_value = "24:00:00")]
        time: String,
        /// GPUs per worker.
        #[arg(long, default_value_t = 0)]
        gpus_per_worker: u32,
        /// The hdmi binary on the nodes.
        #[arg(long, default_value = "hdmi")]
        program: String,
        /// Folder for Slurm's output files.
        #[arg(long, default_value = "logs")]
        log_dir: String,
        /// Where to write the script.
        #[arg(long, default_value = "ops/slurm/hdmi.sbatch")]
        out: PathBuf,
        /// Submit it with sbatch.
        #[arg(long)]
        submit: bool,
    },
    /// Write Kubernetes Job manifests for workers and sim actors.
    Kubernetes {
        #[command(flatten)]
        fleet: FleetArgs,
        /// Name prefix.
        #[arg(long, default_value = "hdmi")]
        name: String,
        /// Namespace.
        #[arg(long, default_value = "default")]
        namespace: String,
        /// Container image with the hdmi binary.
        #[arg(long)]
        image: String,
        /// GPUs per worker pod.
        #[arg(long, default_value_t = 0)]
        gpus_per_worker: u32,
        /// Memory per pod.
        #[arg(long, default_value = "8Gi")]
        memory: String,
        /// A Secret (the agents' CA certificate, password file) mounted read-only at
        /// /etc/hdmi/zenoh in every pod: point --zenoh-ca and --zenoh-password-file into it.
        #[arg(long)]
        zenoh_secret: Option<String>,
        /// Folder for the manifests.
        #[arg(long, default_value = "ops/kubernetes")]
        out_dir: PathBuf,
    },
}

/// Agents to start.
#[derive(Args)]
pub struct FleetArgs {
    /// The coordinator's zenoh endpoint as the nodes see it.
    #[arg(long)]
    coordinator: String,
    /// Worker processes.
    #[arg(long, default_value_t = 2)]
    workers: u32,
    /// Sim-actor processes.
    #[arg(long, default_value_t = 1)]
    sim_actors: u32,
    /// Tasks per worker.
    #[arg(long, default_value_t = 1)]
    worker_slots: u32,
    /// Threads per agent.
    #[arg(long, default_value_t = 4)]
    threads: u32,
    /// How agents authenticate to the coordinator: paths as the nodes see them.
    #[command(flatten)]
    security: ZenohClientSecurity,
    /// Launch agents that reach the coordinator over plain TCP with no user and password
    /// (refused otherwise: cluster links use TLS or user/password).
    #[arg(long)]
    insecure: bool,
}

impl FleetArgs {
    fn fleet(&self) -> Result<AgentFleet> {
        let ep = Endpoint::parse(&self.coordinator)?;
        let fleet = AgentFleet {
            coordinator: ep.to_string(),
            workers: self.workers,
            sim_actors: self.sim_actors,
            worker_slots: self.worker_slots,
            threads: self.threads,
            security: self.security.agent_args(),
        };
        if ep.is_tls() && self.security.zenoh_ca.is_none() {
            bail!("--coordinator {ep} is TLS: give the agents the CA certificate (--zenoh-ca)");
        }
        if !self.insecure && !ep.is_tls() && self.security.zenoh_user.is_none() {
            bail!(
                "cluster agents must reach the coordinator over TLS (a tls/ --coordinator) or log in \
                 (--zenoh-user, --zenoh-password-file); --insecure launches them without either"
            );
        }
        Ok(fleet)
    }
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// Resolves on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
    }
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
    let opts = CoordinatorOptions {
        root: args.root,
        grpc: args.grpc,
        zenoh,
        zenoh_security: args.zenoh_security.link(),
        tls: args.api_cert.zip(args.api_key),
        token: args.token,
        http: args.http,
        policy: RetryPolicy { max_attempts: args.max_attempts.max(1), ..RetryPolicy::default() },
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
    runtime()?.block_on(async move {
        // A sim actor also serves batched env steps (iceoryx2 on this host, zenoh elsewhere).
        let _steps = match role {
            Role::SimActor => {
                Some(hdmi_sim::remote::serve_steps(&coordinator, &security, &info.id).await?)
            }
            Role::Worker => None,
        };
        run_agent(AgentOptions { coordinator, security, info }, executor, shutdown_signal()).await
    })?;
    Ok(())
}

/// An API client that adds the bearer token to each call.
pub struct Client {
    pub(crate) inner: CoordinatorClient<Channel>,
    token: Option<String>,
}

impl Client {
    /// Connects to the API `api` names, retrying for up to `patience`.
    pub async fn connect(api: &ApiArgs, patience: Duration) -> Result<Self> {
        let url = &api.api;
        let mut endpoint = tonic::transport::Endpoint::from_shared(url.clone())
            .with_context(|| format!("invalid API URL {url}"))?;
        match &api.api_ca {
            Some(ca) => {
                let pem = std::fs::read(ca)
                    .with_context(|| format!("cannot read the API CA {}", ca.display()))?;
                let tls = tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(pem));
                endpoint = endpoint.tls_config(tls).with_context(|| format!("TLS for {url}"))?;
            }
            None if url.starts_with("https://") => {
                bail!(
                    "{url} is https: give the CA certificate that signed the coordinator's (--api-ca)"
                )
            }
            None => {}
        }
        let token = api.token.clone();
        let deadline = std::time::Instant::now() + patience;
        loop {
            match endpoint.connect().await {
                Ok(channel) => {
                    let inner = CoordinatorClient::new(channel).max_decoding_message_size(64 << 20);
                    return Ok(Self { inner, token });
                }
                Err(e) if std::time::Instant::now() >= deadline => {
                    bail!(
                        "cannot reach the coordinator at {url}: {e} (is `hdmi coordinator` running?)"
                    )
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    }

    pub(crate) fn req<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = &self.token
            && let Ok(v) = format!("Bearer {t}").parse()
        {
            r.metadata_mut().insert("authorization", v);
        }
        r
    }

    /// SubmitJob.
    pub async fn submit(&mut self, config: &str, origin: &str) -> Result<api::Job> {
        let r = self.req(api::SubmitJobRequest {
            config_toml: config.to_owned(),
            origin: origin.to_owned(),
        });
        Ok(self.inner.submit_job(r).await.map_err(status)?.into_inner())
    }

    /// GetJob.
    pub async fn job(&mut self, id: u64) -> Result<api::Job> {
        let r = self.req(api::GetJobRequest { job_id: id });
        Ok(self.inner.get_job(r).await.map_err(status)?.into_inner())
    }

    /// CancelJob.
    pub async fn cancel(&mut self, id: u64) -> Result<api::Job> {
        let r = self.req(api::CancelJobRequest { job_id: id });
        Ok(self.inner.cancel_job(r).await.map_err(status)?.into_inner())
    }

    /// Follows a job until it ends, showing its tasks (or printing JSON lines); returns the
    /// final job.
    pub async fn watch(&mut self, id: u64, json: bool) -> Result<api::Job> {
        let job = self.job(id).await?;
        let mut display = (!json).then(|| JobDisplay::new(&job));
        let r = self.req(api::WatchJobRequest { job_id: id, after_seq: 0 });
        let mut stream = self.inner.watch_job(r).await.map_err(status)?.into_inner();
        while let Some(event) = stream.message().await.map_err(status)? {
            match &mut display {
                Some(d) => d.event(&event),
                None => println!("{}", event_json(&event)),
            }
        }
        let job = self.job(id).await?;
        if let Some(d) = &mut display {
            d.finish(&job);
        }
        Ok(job)
    }
}

pub(crate) fn status(s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{}: {}", code_name(s.code()), s.message())
}

fn code_name(c: tonic::Code) -> &'static str {
    match c {
        tonic::Code::InvalidArgument => "invalid argument",
        tonic::Code::Unauthenticated => "unauthenticated",
        tonic::Code::NotFound => "not found",
        tonic::Code::Unavailable => "coordinator unavailable",
        tonic::Code::FailedPrecondition => "failed precondition",
        _ => "error",
    }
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

fn print_job(job: &api::Job) {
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

/// Prints the report's score tables (the scores, and their spread over planning seeds when
/// there are several) and its path, when the job made one.
fn print_report(job: &api::Job) {
    let path = std::path::Path::new(&job.out).join("tasks/report").join(crate::report::REPORT_MD);
    let Ok(text) = std::fs::read_to_string(&path) else { return };
    let mut in_table = false;
    for line in text.lines() {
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

fn event_json(e: &api::JobEvent) -> serde_json::Value {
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
        let connect = |a: &ApiArgs| {
            let a = a.clone();
            async move { Client::connect(&a, Duration::from_secs(3)).await }
        };
        match cmd {
            JobCommand::Submit { config, watch, api } => {
                let text = std::fs::read_to_string(&config)
                    .with_context(|| format!("cannot read {}", config.display()))?;
                let mut c = connect(&api).await?;
                let job = c.submit(&text, &config.display().to_string()).await?;
                println!("{}", job.id);
                if watch {
                    let job = c.watch(job.id, false).await?;
                    if job.state != JobState::Done as i32 {
                        bail!("job {} {}: {}", job.id, JobState::name_of(job.state), job.error);
                    }
                }
            }
            JobCommand::List { json, api } => {
                let mut c = connect(&api).await?;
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
                let job = connect(&api).await?.job(id).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&job_json(&job))?);
                } else {
                    print_job(&job);
                }
            }
            JobCommand::Watch { id, json, api } => {
                let job = connect(&api).await?.watch(id, json).await?;
                if job.state != JobState::Done as i32 {
                    bail!("job {id} {}: {}", JobState::name_of(job.state), job.error);
                }
            }
            JobCommand::Cancel { id, api } => {
                let job = connect(&api).await?.cancel(id).await?;
                println!("job {id} {}", JobState::name_of(job.state));
            }
            JobCommand::Workers { json, api } => {
                let mut c = connect(&api).await?;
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
        }
        Ok(())
    })
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// `hdmi run`: an embedded coordinator, local agents, one job.
pub fn run(args: RunArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let origin = args.config.display().to_string();
    let cfg =
        crate::job::parse(&text, &origin).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?.config;
    let grpc: SocketAddr = format!("127.0.0.1:{}", free_port()?).parse()?;
    let zenoh = Endpoint::parse(&format!("tcp/127.0.0.1:{}", free_port()?))?;
    // The embedded coordinator's API listens on loopback only, behind a one-run token.
    let mut secret = [0u8; 16];
    std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom")?, &mut secret)
        .context("cannot read /dev/urandom for the API token")?;
    let token = Some(hdmi_shared::fs::hex(&secret));
    let rt = runtime()?;
    rt.block_on(async move {
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = CoordinatorOptions {
            root: args.root.clone(),
            grpc,
            zenoh: zenoh.clone(),
            zenoh_security: LinkSecurity::default(),
            tls: None,
            token: token.clone(),
            http: args.http,
            policy: RetryPolicy {
                max_attempts: cfg.runtime.max_attempts,
                ..RetryPolicy::default()
            },
        };
        if let (Some(addr), Some(t)) = (args.http, &token) {
            eprintln!("dashboard: http://{addr}/?token={t}");
        }
        let server =
            tokio::spawn(hdmi_coordinator::serve(opts, Arc::new(crate::job::JobPlanner), async {
                let _ = stop_rx.await;
            }));
        let fleet = AgentFleet {
            coordinator: zenoh.to_string(),
            workers: cfg.runtime.workers,
            sim_actors: cfg.runtime.sim_actors,
            worker_slots: cfg.runtime.worker_slots,
            threads: cfg.runtime.threads,
            security: AgentSecurity::default(),
        };
        let exe = std::env::current_exe().context("cannot find the hdmi binary")?;
        let launcher = LocalLauncher::start(exe, fleet, args.root.join("logs"))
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
        let outcome = async {
            let api = ApiArgs { api: format!("http://{grpc}"), token: token.clone(), api_ca: None };
            let mut client = Client::connect(&api, Duration::from_secs(30)).await?;
            let job = client.submit(&text, &origin).await?;
            let id = job.id;
            let mut watcher = Client::connect(&api, Duration::from_secs(5)).await?;
            tokio::select! {
                job = watcher.watch(id, false) => job,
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
        let _ = server.await;
        let job = outcome?;
        if job.state != JobState::Done as i32 {
            bail!("job {} {}: {}", job.id, JobState::name_of(job.state), job.error);
        }
        print_report(&job);
        Ok(())
    })
}

/// `hdmi launch ...`.
pub fn launch(cmd: LaunchCommand) -> Result<()> {
    match cmd {
        LaunchCommand::Slurm {
            fleet,
            job_name,
            partition,
            time,
            gpus_per_worker,
            program,
            log_dir,
            out,
            submit,
        } => {
            let script = hdmi_coordinator::launcher::slurm_script(
                &fleet.fleet()?,
                &SlurmOptions { job_name, partition, time, gpus_per_worker, program, log_dir },
            );
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("cannot create {}", dir.display()))?;
            }
            hdmi_shared::fs::write_atomic(&out, script.as_bytes())
                .with_context(|| format!("cannot write {}", out.display()))?;
            println!("{}", out.display());
            if submit {
                let status = std::process::Command::new("sbatch")
                    .arg(&out)
                    .status()
                    .context("cannot run sbatch (is Slurm installed here?)")?;
                if !status.success() {
                    bail!("sbatch {} failed: {status}", out.display());
                }
            }
        }
        LaunchCommand::Kubernetes {
            fleet,
            name,
            namespace,
            image,
            gpus_per_worker,
            memory,
            zenoh_secret,
            out_dir,
        } => {
            let files = hdmi_coordinator::launcher::kubernetes_manifests(
                &fleet.fleet()?,
                &KubernetesOptions {
                    name,
                    namespace,
                    image,
                    gpus_per_worker,
                    memory,
                    zenoh_secret,
                },
            );
            std::fs::create_dir_all(&out_dir)
                .with_context(|| format!("cannot create {}", out_dir.display()))?;
            for (file, text) in files {
                let path = out_dir.join(file);
                hdmi_shared::fs::write_atomic(&path, text.as_bytes())
                    .with_context(|| format!("cannot write {}", path.display()))?;
                println!("{}", path.display());
            }
        }
    }
    Ok(())
}
