//! Helpers of the runtime tests: a coordinator and its agents as real `hdmi` processes, API
//! calls through the CLI, and journal queries.

#![allow(clippy::unwrap_used, dead_code)] // test helpers; each test file uses some of them

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::Value;

pub static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child process killed (SIGKILL) and reaped when dropped.
pub struct Proc(pub Child);

impl Proc {
    pub fn kill9(&mut self) {
        self.signal(libc::SIGKILL);
        let _ = self.0.wait();
    }

    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.0.id() as i32, signal) };
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// A coordinator and its agents, each a separate `hdmi` process; `prefix` runs every command
/// inside a network namespace (`ip netns exec NS`) when set.
pub struct Cluster {
    pub root: PathBuf,
    pub _dir: tempfile::TempDir,
    pub grpc: String,
    /// The dashboard and Prometheus address (HTTP).
    pub http: String,
    pub zenoh_listen: String,
    pub token: Option<String>,
    pub coordinator: Option<Proc>,
    pub agents: BTreeMap<String, Proc>,
    pub netns: Option<String>,
    /// TLS on every listener and a zenoh log-in for agents, when set.
    pub secure: Option<Secure>,
    /// The agent key the coordinator and its agents are given.
    pub agent_key: PathBuf,
    /// More arguments for `hdmi coordinator` (set them, then `restart_coordinator`).
    pub coordinator_args: Vec<String>,
}

/// A secured cluster's files: `hdmi certs` output in `dir`, the agents' zenoh user, and a
/// client user (`viewer`, password file `viewer-password`).
pub struct Secure {
    pub dir: PathBuf,
    pub user: String,
    pub password_file: PathBuf,
}

impl Secure {
    /// Certificates, a users file and a password file under `dir`.
    pub fn create(dir: &Path) -> Self {
        let out = hdmi_command(None).args(["certs", "--out"]).arg(dir).output().unwrap();
        assert!(out.status.success(), "hdmi certs: {}", String::from_utf8_lossy(&out.stderr));
        std::fs::write(
            dir.join("users"),
            "agent:correct horse\nother:battery staple\nviewer:look only\n",
        )
        .unwrap();
        let password_file = dir.join("password");
        std::fs::write(&password_file, "correct horse\n").unwrap();
        std::fs::write(dir.join("viewer-password"), "look only\n").unwrap();
        Self { dir: dir.to_path_buf(), user: "agent".into(), password_file }
    }

    pub fn file(&self, name: &str) -> String {
        self.dir.join(name).to_str().unwrap().to_owned()
    }

    /// What an agent adds to log in.
    pub fn agent_args(&self) -> Vec<String> {
        vec![
            "--zenoh-ca".into(),
            self.file("ca.pem"),
            "--zenoh-user".into(),
            self.user.clone(),
            "--zenoh-password-file".into(),
            self.password_file.to_str().unwrap().to_owned(),
        ]
    }
}

pub fn hdmi_command(netns: Option<&str>) -> Command {
    match netns {
        Some(ns) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_hdmi")]);
            c
        }
        None => Command::new(env!("CARGO_BIN_EXE_hdmi")),
    }
}

/// Writes a new agent key (64 hex digits, mode 600), as `hdmi certs` does.
pub fn write_agent_key(path: &Path) {
    use std::os::unix::fs::PermissionsExt;
    let mut bytes = [0u8; 32];
    std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom").unwrap(), &mut bytes)
        .unwrap();
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(path, format!("{hex}\n")).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
}

impl Cluster {
    pub fn new(token: Option<&str>) -> Self {
        Self::with_zenoh(token, &format!("tcp/127.0.0.1:{}", free_port()), None)
    }

    pub fn with_zenoh(token: Option<&str>, zenoh_listen: &str, netns: Option<&str>) -> Self {
        Self::build(token, zenoh_listen, netns, false)
    }

    /// A coordinator serving TLS on every listener (zenoh `tls/`, gRPC, dashboard) and
    /// requiring a zenoh log-in; `worker`/`sim_actor`/`api` use the matching credentials.
    pub fn secure(token: Option<&str>) -> Self {
        Self::build(token, &format!("tls/127.0.0.1:{}", free_port()), None, true)
    }

    fn build(token: Option<&str>, zenoh_listen: &str, netns: Option<&str>, secure: bool) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let secure = secure.then(|| {
            let certs = dir.path().join("certs");
            Secure::create(&certs)
        });
        let agent_key = dir.path().join("agent.key");
        write_agent_key(&agent_key);
        let mut c = Self {
            agent_key,
            root: dir.path().join("runs"),
            _dir: dir,
            grpc: format!("127.0.0.1:{}", free_port()),
            http: format!("127.0.0.1:{}", free_port()),
            zenoh_listen: zenoh_listen.to_owned(),
            token: token.map(str::to_owned),
            coordinator: None,
            agents: BTreeMap::new(),
            netns: netns.map(str::to_owned),
            secure,
            coordinator_args: Vec::new(),
        };
        c.start_coordinator();
        c
    }

    pub fn log(&self, name: &str) -> std::fs::File {
        std::fs::create_dir_all(self.root.join("logs")).unwrap();
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.root.join("logs").join(format!("{name}.log")))
            .unwrap()
    }

    pub fn start_coordinator(&mut self) {
        let mut cmd = hdmi_command(self.netns.as_deref());
        cmd.args(["coordinator", "--root"]).arg(&self.root).args([
            "--grpc",
            &self.grpc,
            "--zenoh",
            &self.zenoh_listen,
            "--http",
            &self.http,
        ]);
        if let Some(t) = &self.token {
            cmd.args(["--token", t]);
        }
        cmd.arg("--agent-key-file").arg(&self.agent_key).args(&self.coordinator_args);
        if self.netns.is_some() && self.secure.is_none() {
            // The cross-namespace test's zenoh listens on a veth address, in the clear.
            cmd.arg("--insecure");
        }
        if let Some(s) = &self.secure {
            let (cert, key) = (s.file("node.pem"), s.file("node.key"));
            cmd.args(["--api-cert", &cert, "--api-key", &key, "--zenoh-cert", &cert]);
            cmd.args(["--zenoh-key", &key, "--zenoh-users", &s.file("users")]);
            // `viewer` logs in as a client: no agent rights.
            cmd.args(["--zenoh-client-users", "viewer"]);
        }
        let log = self.log("coordinator");
        cmd.stdout(log.try_clone().unwrap()).stderr(log).stdin(Stdio::null());
        self.coordinator = Some(Proc(cmd.spawn().unwrap()));
        let deadline = Instant::now() + Duration::from_secs(30);
        while !self.api(&["job", "list"]).status.success() {
            assert!(Instant::now() < deadline, "the coordinator did not come up: {}", self.logs());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn agent(&mut self, role: &str, id: &str, endpoint: &str, netns: Option<&str>) {
        self.agent_with_threads(role, id, endpoint, netns, 1);
    }

    /// An agent whose libtorch runs `threads` intra-op threads.
    pub fn agent_with_threads(
        &mut self,
        role: &str,
        id: &str,
        endpoint: &str,
        netns: Option<&str>,
        threads: usize,
    ) {
        let mut cmd = hdmi_command(netns);
        let threads = threads.to_string();
        cmd.args([role, "--coordinator", endpoint, "--id", id, "--threads", &threads]);
        cmd.arg("--agent-key-file").arg(&self.agent_key);
        if let Some(s) = &self.secure {
            cmd.args(s.agent_args());
        }
        let log = self.log(id);
        cmd.stdout(log.try_clone().unwrap()).stderr(log).stdin(Stdio::null());
        self.agents.insert(id.to_owned(), Proc(cmd.spawn().unwrap()));
    }

    pub fn worker(&mut self, id: &str) {
        let ep = self.zenoh_listen.clone();
        self.agent("worker", id, &ep, None);
    }

    pub fn sim_actor(&mut self, id: &str) {
        let ep = self.zenoh_listen.clone();
        self.agent("sim-actor", id, &ep, None);
    }

    pub fn logs(&self) -> String {
        let mut out = String::new();
        if let Ok(dir) = std::fs::read_dir(self.root.join("logs")) {
            for e in dir.flatten() {
                let text = std::fs::read_to_string(e.path()).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(15).collect();
                out += &format!(
                    "\n--- {} ---\n{}",
                    e.path().display(),
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                );
            }
        }
        out
    }

    /// Runs an `hdmi` API command against this coordinator (with its token).
    pub fn api(&self, args: &[&str]) -> Output {
        self.api_with(args, self.token.as_deref())
    }

    pub fn api_with(&self, args: &[&str], token: Option<&str>) -> Output {
        let mut cmd = hdmi_command(self.netns.as_deref());
        cmd.args(args).env("HDMI_API", self.api_url()).env_remove("HDMI_TOKEN");
        if let Some(s) = &self.secure {
            cmd.env("HDMI_API_CA", s.file("ca.pem"));
        }
        if let Some(t) = token {
            cmd.env("HDMI_TOKEN", t);
        }
        cmd.output().unwrap()
    }

    /// The API's URL (https when secure).
    pub fn api_url(&self) -> String {
        let scheme = if self.secure.is_some() { "https" } else { "http" };
        format!("{scheme}://{}", self.grpc)
    }

    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.api(args);
        assert!(
            out.status.success(),
            "hdmi {args:?} failed: {}{}",
            String::from_utf8_lossy(&out.stderr),
            self.logs()
        );
        String::from_utf8(out.stdout).unwrap()
    }

    pub fn submit(&self, config: &str) -> u64 {
        let path = self.root.join(format!("job-{}.toml", free_port()));
        std::fs::write(&path, config).unwrap();
        self.ok(&["job", "submit", path.to_str().unwrap()]).trim().parse().unwrap()
    }

    pub fn status(&self, job: u64) -> Value {
        serde_json::from_str(&self.ok(&["job", "status", &job.to_string(), "--json"])).unwrap()
    }

    pub fn task<'a>(status: &'a Value, name: &str) -> &'a Value {
        status["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["name"] == name)
            .unwrap_or_else(|| panic!("no task {name}"))
    }

    /// Polls until `pred` holds on the job's status.
    pub fn wait_until(
        &self,
        job: u64,
        what: &str,
        timeout: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let s = self.status(job);
            if pred(&s) {
                return s;
            }
            assert!(
                s["state"] == "running" || pred(&s),
                "job ended before {what}: {s:#}{}",
                self.logs()
            );
            assert!(
                Instant::now() < deadline,
                "timed out waiting for {what}: {s:#}{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(150));
        }
    }

    pub fn wait_done(&self, job: u64, timeout: Duration) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let s = self.status(job);
            if s["state"] != "running" {
                assert_eq!(s["state"], "done", "job {job}: {s:#}{}", self.logs());
                return s;
            }
            assert!(Instant::now() < deadline, "job {job} still running: {s:#}{}", self.logs());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    pub fn journal(&self) -> rusqlite::Connection {
        rusqlite::Connection::open(self.root.join("journal.sqlite")).unwrap()
    }
}

/// Attempts of `task_id`: (attempt, worker, outcome, started).
pub fn attempts(db: &rusqlite::Connection, task_id: u64) -> Vec<(u32, String, String, f64)> {
    let mut stmt = db.prepare("SELECT attempt, worker, outcome, started FROM attempts WHERE task_id = ?1 ORDER BY attempt").unwrap();
    stmt.query_map([task_id as i64], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect()
}

pub fn summary(db: &rusqlite::Connection, task_id: u64) -> Value {
    let text: String = db
        .query_row("SELECT summary FROM tasks WHERE id = ?1", [task_id as i64], |r| r.get(0))
        .unwrap();
    serde_json::from_str(&text).unwrap()
}

pub const DATASET: &str = "[dataset]\nenv = \"maze2d-umaze\"\nsteps = 5000\n";

pub fn train_section(steps: u64, checkpoint_every: u64) -> String {
    format!(
        "[train]\n[train.model]\npreset = \"laptop\"\n[train.diffusion]\nsteps = 10\n\
         [train.train]\nsteps = {steps}\nbatch_size = 8\nlog_every = 20\ncheckpoint_every = {checkpoint_every}\nema_start = 10\n"
    )
}

pub const SUBGOALS: &str = "[subgoals]\n[subgoals.data]\ngoal_dims = 2\n[subgoals.cluster]\ntarget_size = 20\n\
    [subgoals.critic]\nhidden = 64\n[subgoals.critic_train]\nsteps = 800\nbatch_size = 64\ncritic_lr = 1e-3\nactor_lr = 1e-3\n\
    checkpoint_every = 200\n[subgoals.search]\nbuffer_size = 60\nmax_dist = 8.0\n";

pub fn sha256(path: &Path) -> String {
    let out = Command::new("sha256sum").arg(path).output().unwrap();
    String::from_utf8(out.stdout).unwrap().split_whitespace().next().unwrap().to_owned()
}

/// `GET path` on the coordinator's HTTP side: (status code, body).
pub fn http_get(addr: &str, path: &str, token: Option<&str>) -> (u16, String) {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    let auth = token.map(|t| format!("authorization: Bearer {t}\r\n")).unwrap_or_default();
    write!(stream, "GET {path} HTTP/1.1\r\nhost: {addr}\r\n{auth}connection: close\r\n\r\n")
        .unwrap();
    let mut text = String::new();
    stream.read_to_string(&mut text).unwrap();
    let code = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_owned()).unwrap_or_default();
    (code, body)
}

/// This process registered as agent `id` of the coordinator at `bus`'s other end, with the
/// cluster's agent key, as `hdmi worker` registers (it runs nothing).
pub async fn join_as_agent(
    bus: &hdmi_shared::transport::Bus,
    agent_key: &Path,
    id: &str,
) -> std::sync::Arc<hdmi_shared::auth::AgentSession> {
    use hdmi_shared::runtime::{AgentInfo, REGISTER, Registered, Registration, Role, topic};
    let key = hdmi_shared::auth::Secret::load(agent_key).unwrap();
    let session = hdmi_shared::auth::AgentSession::new(id, Some(key));
    let info = AgentInfo::current(Some(id.into()), Role::Worker, vec!["nothing".into()], 1);
    let (sealed, pending) =
        session.seal_registration(&topic(REGISTER), &Registration { info, running: vec![] });
    let reply = bus.request_bytes(&topic(REGISTER), sealed, Duration::from_secs(10)).await.unwrap();
    let registered: Registered = serde_json::from_slice(&reply).unwrap();
    session.establish(pending, registered.session.as_deref());
    session
}

/// Our ticket for sessions on the sim actor `sim`, from the coordinator's list of live agents
/// (waiting up to 20 s for the sim actor to be listed).
pub async fn sim_ticket(
    bus: &hdmi_shared::transport::Bus,
    session: &std::sync::Arc<hdmi_shared::auth::AgentSession>,
    sim: &str,
) -> String {
    use hdmi_shared::runtime::{AGENTS, LiveAgent, topic};
    let me = hdmi_shared::auth::Identity::Agent(session.clone());
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let live: Vec<LiveAgent> =
            me.request(bus, &topic(AGENTS), &(), Duration::from_secs(5)).await.unwrap();
        if let Some(a) = live.iter().find(|a| a.info.id == sim) {
            assert!(!a.ticket.is_empty(), "no ticket for {sim}'s sessions");
            return a.ticket.clone();
        }
        assert!(Instant::now() < deadline, "{sim} is not listed: {live:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}
