//! What securing the control plane costs (issue 26), measured between real `hdmi` processes on
//! this host, in one run, for three coordinators in turn, each with one worker:
//!
//! - **plain**: `--insecure`, no agent key, no API token, zenoh over TCP (the path before agents
//!   authenticated);
//! - **agent key**: the agent key and an API token (what `hdmi run` and `hdmi coordinator` do
//!   by default), zenoh over TCP;
//! - **agent key + TLS**: the same, with zenoh over TLS and a user/password log-in (a cluster
//!   profile).
//!
//! For each: the scheduling overhead per task (jobs of trivial tasks, one worker slot), and a
//! 64 MiB checkpoint file fetched from the worker over zenoh and over iceoryx2 (with the
//! coordinator's ticket where there is one). Each figure is the median of several repetitions;
//! the ratios are against the plain coordinator of the same run.
//!
//! `cargo bench --locked --bench link_cost` (results in BENCHMARKS.md).

#![allow(clippy::unwrap_used)] // a benchmark: a failed unwrap is a failed run

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdmi_shared::api::coordinator_client::CoordinatorClient;
use hdmi_shared::api::{self, JobState};
use hdmi_shared::auth::Identity;
use hdmi_shared::exchange::{FileSource, fetch_file_via, locate_checkpoint};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Route};

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn hdmi(args: &[String], log: &Path) -> Command {
    let f = std::fs::File::create(log).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hdmi"));
    cmd.args(args).stdout(f.try_clone().unwrap()).stderr(f).stdin(Stdio::null());
    cmd.env_remove("HDMI_TOKEN").env_remove("HDMI_AGENT_KEY_FILE");
    cmd
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[derive(Clone, Copy, PartialEq)]
enum Setup {
    Plain,
    AgentKey,
    AgentKeyTls,
}

impl Setup {
    fn name(self) -> &'static str {
        match self {
            Self::Plain => "plain",
            Self::AgentKey => "agent key",
            Self::AgentKeyTls => "agent key + TLS",
        }
    }
}

/// One coordinator and one worker of `setup`, and this process's line to them.
struct Cluster {
    _procs: Vec<Proc>,
    url: String,
    token: Option<String>,
    bus: Bus,
}

fn start(setup: Setup, dir: &Path, rt: &tokio::runtime::Runtime) -> Cluster {
    std::fs::create_dir_all(dir).unwrap();
    let s = |x: &str| x.to_owned();
    let p = |x: &Path| x.display().to_string();
    let grpc = format!("127.0.0.1:{}", free_port());
    let scheme = if setup == Setup::AgentKeyTls { "tls" } else { "tcp" };
    let zenoh = format!("{scheme}/127.0.0.1:{}", free_port());
    let root = dir.join("runs");
    let mut coordinator =
        vec![s("coordinator"), s("--root"), p(&root), s("--grpc"), grpc.clone(), s("--zenoh")];
    coordinator.push(zenoh.clone());
    let mut worker = vec![s("worker"), s("--coordinator"), zenoh.clone(), s("--id"), s("w1")];
    let mut link = LinkSecurity::default();
    let token = (setup != Setup::Plain).then(|| "bench-token".to_owned());
    match setup {
        Setup::Plain => coordinator.push(s("--insecure")),
        Setup::AgentKey | Setup::AgentKeyTls => {
            let certs = dir.join("certs");
            let out = hdmi(&[s("certs"), s("--out"), p(&certs)], &dir.join("certs.log"))
                .status()
                .unwrap();
            assert!(out.success());
            let key = p(&certs.join(hdmi_shared::auth::AGENT_KEY_FILE));
            coordinator.extend([
                s("--agent-key-file"),
                key.clone(),
                s("--token"),
                s("bench-token"),
            ]);
            worker.extend([s("--agent-key-file"), key]);
            if setup == Setup::AgentKeyTls {
                std::fs::write(certs.join("users"), "agent:correct horse\n").unwrap();
                let password = certs.join("password");
                std::fs::write(&password, "correct horse\n").unwrap();
                coordinator.extend([s("--zenoh-cert"), p(&certs.join("node.pem"))]);
                coordinator.extend([s("--zenoh-key"), p(&certs.join("node.key"))]);
                coordinator.extend([s("--zenoh-users"), p(&certs.join("users"))]);
                worker.extend([s("--zenoh-ca"), p(&certs.join("ca.pem")), s("--zenoh-user")]);
                worker.extend([s("agent"), s("--zenoh-password-file"), p(&password)]);
                link = LinkSecurity {
                    tls_ca: Some(certs.join("ca.pem")),
                    credentials: Some((s("agent"), password)),
                    ..LinkSecurity::default()
                };
            }
        }
    }
    let procs = vec![
        Proc(hdmi(&coordinator, &dir.join("coordinator.log")).spawn().unwrap()),
        Proc(hdmi(&worker, &dir.join("worker.log")).spawn().unwrap()),
    ];
    let endpoint = Endpoint::parse(&zenoh).unwrap();
    hdmi_shared::transport::shm::scope_to(&endpoint);
    let bus = rt
        .block_on(Bus::open(&BusOptions::client(endpoint, link, Some(Duration::from_secs(30)))))
        .unwrap();
    Cluster { _procs: procs, url: format!("http://{grpc}"), token, bus }
}

async fn client(
    c: &Cluster,
) -> CoordinatorClient<
    tonic::service::interceptor::InterceptedService<
        tonic::transport::Channel,
        impl tonic::service::Interceptor,
    >,
> {
    let deadline = Instant::now() + Duration::from_secs(30);
    let channel = loop {
        match tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await {
            Ok(ch) => break ch,
            Err(e) => {
                assert!(Instant::now() < deadline, "coordinator: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    let header = c
        .token
        .as_ref()
        .map(|t| format!("Bearer {t}").parse::<tonic::metadata::MetadataValue<_>>().unwrap());
    CoordinatorClient::with_interceptor(channel, move |mut req: tonic::Request<()>| {
        if let Some(h) = &header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    })
}

/// Runs a job to its end; returns it and the seconds it took.
fn run_job(c: &Cluster, rt: &tokio::runtime::Runtime, toml: &str) -> (api::Job, f64) {
    rt.block_on(async {
        let mut client = client(c).await;
        let start = Instant::now();
        let job = client
            .submit_job(api::SubmitJobRequest {
                config_toml: toml.to_owned(),
                origin: "bench".into(),
            })
            .await
            .unwrap()
            .into_inner();
        loop {
            let job =
                client.get_job(api::GetJobRequest { job_id: job.id }).await.unwrap().into_inner();
            if job.state != JobState::Running as i32 {
                assert_eq!(job.state, JobState::Done as i32, "{}", job.error);
                return (job, start.elapsed().as_secs_f64());
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
}

struct Figures {
    ms_per_task: f64,
    zenoh_mb_s: f64,
    iceoryx2_mb_s: f64,
}

fn measure(setup: Setup, dir: &Path, rt: &tokio::runtime::Runtime) -> Figures {
    let c = start(setup, dir, rt);
    // Warm up: the worker registered and polling.
    run_job(&c, rt, "name = \"warm\"\n[sleep]\ntasks = 4\n");
    let tasks = 200;
    // Each repetition's tasks differ (`value`), so that none is served from the cache.
    let ms_per_task = median(
        (1..=5)
            .map(|rep| {
                let toml = format!("name = \"trivial\"\n[sleep]\ntasks = {tasks}\nvalue = {rep}\n");
                1000.0 * run_job(&c, rt, &toml).1 / tasks as f64
            })
            .collect(),
    );
    let (job, _) = run_job(&c, rt, "name = \"blob\"\n[sleep]\ntasks = 1\ncheckpoint_mib = 64\n");
    let task = job.tasks[0].id;
    let identity = Identity::Client(c.token.clone());
    let loc =
        rt.block_on(locate_checkpoint(&c.bus, &identity, task, Duration::from_secs(10))).unwrap();
    let path: PathBuf = loc.dir.join("blob.bin");
    let mb = (64u64 << 20) as f64 / 1e6;
    let rate = |route: Route| {
        median(
            (0..7)
                .map(|_| {
                    let source =
                        FileSource { agent: &loc.agent, host: &loc.host, ticket: &loc.ticket };
                    let t = Instant::now();
                    let got = rt
                        .block_on(fetch_file_via(
                            &c.bus,
                            route,
                            source,
                            &path,
                            Duration::from_secs(60),
                        ))
                        .unwrap();
                    assert_eq!(got.len(), 64 << 20);
                    mb / t.elapsed().as_secs_f64()
                })
                .collect(),
        )
    };
    let figures = Figures {
        ms_per_task,
        zenoh_mb_s: rate(Route::Network),
        iceoryx2_mb_s: rate(Route::SharedMemory),
    };
    rt.block_on(c.bus.close()).ok();
    figures
}

/// Runs setup `i` in a process of its own (iceoryx2's services are scoped to one coordinator
/// per process), which prints its figures on a line of its own.
fn child(i: usize) -> Figures {
    let exe = std::env::current_exe().unwrap();
    let out = Command::new(exe).args(["--setup", &i.to_string()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().find_map(|l| l.strip_prefix("FIGURES "));
    let Some(line) = line else {
        panic!("setup {i} printed no figures: {text}{}", String::from_utf8_lossy(&out.stderr))
    };
    let v: Vec<f64> = line.split_whitespace().map(|x| x.parse().unwrap()).collect();
    Figures { ms_per_task: v[0], zenoh_mb_s: v[1], iceoryx2_mb_s: v[2] }
}

const SETUPS: [Setup; 3] = [Setup::Plain, Setup::AgentKey, Setup::AgentKeyTls];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--setup") {
        let setup = SETUPS[args[i + 1].parse::<usize>().unwrap()];
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let f = measure(setup, dir.path(), &rt);
        println!("FIGURES {} {} {}", f.ms_per_task, f.zenoh_mb_s, f.iceoryx2_mb_s);
        return;
    }
    let mut plain: Option<Figures> = None;
    for (i, setup) in SETUPS.into_iter().enumerate() {
        let f = child(i);
        let ratio = |x: f64, base: Option<f64>| {
            base.map_or(String::new(), |b| format!(" ({:.2}x plain)", x / b))
        };
        let base = plain.as_ref();
        println!(
            "link {}: scheduling {:.2} ms/task{}; 64 MiB over zenoh {:.0} MB/s{}, over iceoryx2 {:.0} MB/s{}",
            setup.name(),
            f.ms_per_task,
            ratio(f.ms_per_task, base.map(|p| p.ms_per_task)),
            f.zenoh_mb_s,
            ratio(f.zenoh_mb_s, base.map(|p| p.zenoh_mb_s)),
            f.iceoryx2_mb_s,
            ratio(f.iceoryx2_mb_s, base.map(|p| p.iceoryx2_mb_s)),
        );
        if plain.is_none() {
            plain = Some(f);
        }
    }
}
