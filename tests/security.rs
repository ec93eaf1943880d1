//! Cluster security (DESIGN.md §2): zenoh links over TLS with user/password log-in, and the API
//! and dashboard over TLS, with certificates from `hdmi certs`. Real sessions and processes: the
//! right peers get through, every wrong one is refused.

#![allow(clippy::unwrap_used)]

mod common;

use std::process::Command;
use std::time::Duration;

use common::{Cluster, Secure, free_port, hdmi_command, serial};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Topic};

fn link(s: &Secure, password_file: &std::path::Path) -> LinkSecurity {
    LinkSecurity {
        tls_ca: Some(s.dir.join("ca.pem")),
        credentials: Some((s.user.clone(), password_file.to_path_buf())),
        ..LinkSecurity::default()
    }
}

/// Opens a client of `ep` and asks the test service once the link is up; `Err` when the session
/// cannot open (its router refused it) or no reply comes.
async fn ask(ep: &Endpoint, security: LinkSecurity) -> Result<i64, String> {
    let opts = BusOptions::client(ep.clone(), security, Some(Duration::from_secs(3)));
    let bus = Bus::open(&opts).await.map_err(|e| e.to_string())?;
    let topic = Topic::new("test/secure/double").unwrap();
    let mut last = String::new();
    for _ in 0..20 {
        match bus.request::<i64, i64>(&topic, &21, Duration::from_secs(2)).await {
            Ok(v) => return Ok(v),
            Err(e) => last = e.to_string(),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(last)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_over_tls_admits_only_peers_with_the_ca_and_a_valid_log_in() {
    let dir = tempfile::tempdir().unwrap();
    let s = Secure::create(&dir.path().join("certs"));
    let other = Secure::create(&dir.path().join("other-certs"));
    let ep = Endpoint::parse(&format!("tls/127.0.0.1:{}", free_port())).unwrap();
    let router = Bus::open(&BusOptions {
        listen: vec![ep.clone()],
        router: true,
        security: LinkSecurity {
            tls_identity: Some((s.dir.join("node.pem"), s.dir.join("node.key"))),
            users_file: Some(s.dir.join("users")),
            ..LinkSecurity::default()
        },
        ..BusOptions::default()
    })
    .await
    .unwrap();
    let _svc = router
        .create_service(&Topic::new("test/secure/double").unwrap(), |x: i64| async move {
            Ok::<_, String>(2 * x)
        })
        .await
        .unwrap();

    assert_eq!(ask(&ep, link(&s, &s.password_file)).await, Ok(42));

    let wrong = dir.path().join("wrong-password");
    std::fs::write(&wrong, "incorrect horse\n").unwrap();
    let e = ask(&ep, link(&s, &wrong)).await.unwrap_err();
    assert!(e.contains("cannot open the zenoh session"), "a wrong password got through: {e}");

    let no_login = LinkSecurity { tls_ca: Some(s.dir.join("ca.pem")), ..LinkSecurity::default() };
    let e = ask(&ep, no_login).await.unwrap_err();
    assert!(e.contains("cannot open the zenoh session"), "no log-in got through: {e}");

    let e = ask(&ep, link(&other, &s.password_file)).await.unwrap_err();
    assert!(e.contains("cannot open the zenoh session"), "another CA was trusted: {e}");

    let plain = Endpoint::parse(&ep.as_str().replace("tls/", "tcp/")).unwrap();
    let e = ask(&plain, link(&s, &s.password_file)).await.unwrap_err();
    assert!(e.contains("cannot open the zenoh session"), "plain TCP got through: {e}");

    // Missing pieces are named before zenoh is asked.
    let e = ask(&ep, LinkSecurity::default()).await.unwrap_err();
    assert!(e.contains("needs the CA certificate") && e.contains("--zenoh-ca"), "{e}");
    let gone = dir.path().join("no-such-password");
    let e = ask(&ep, link(&s, &gone)).await.unwrap_err();
    assert!(e.contains("no-such-password"), "{e}");
    let e = Bus::open(&BusOptions { listen: vec![ep.clone()], router: true, ..Default::default() })
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--zenoh-cert"), "{e}");
    router.close().await.unwrap();
}

#[test]
fn a_secured_cluster_runs_jobs_and_refuses_impostors() {
    let _one = serial();
    let token = "tls-test-token";
    let mut c = Cluster::secure(Some(token));
    c.worker("w-good");
    let job = c.submit("name = \"secure\"\n[sleep]\ntasks = 2\nms = 50\n");
    let status = c.wait_done(job, Duration::from_secs(60));
    for t in status["tasks"].as_array().unwrap() {
        assert_eq!(t["worker"], "w-good", "{status:#}");
    }

    // An agent with a wrong password never registers.
    let s = c.secure.as_ref().unwrap();
    let wrong = s.dir.join("wrong");
    std::fs::write(&wrong, "battery staple\n").unwrap();
    let mut impostor = hdmi_command(None);
    impostor
        .args(["worker", "--coordinator", &c.zenoh_listen, "--id", "w-bad", "--zenoh-ca"])
        .args([
            s.file("ca.pem"),
            "--zenoh-user".into(),
            s.user.clone(),
            "--zenoh-password-file".into(),
        ])
        .arg(&wrong)
        .stdout(c.log("w-bad"))
        .stderr(c.log("w-bad"));
    let _impostor = common::Proc(impostor.spawn().unwrap());
    std::thread::sleep(Duration::from_secs(4));
    let workers: serde_json::Value =
        serde_json::from_str(&c.ok(&["job", "workers", "--json"])).unwrap();
    let ids: Vec<&str> =
        workers.as_array().unwrap().iter().map(|w| w["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["w-good"], "{workers:#}");
    let bad_log = std::fs::read_to_string(c.root.join("logs/w-bad.log")).unwrap();
    assert!(bad_log.contains("waiting for"), "the impostor did not report its refusal: {bad_log}");

    // A client user (`--zenoh-client-users viewer`) holding even the agent key cannot act as an
    // agent: zenoh's access control drops its registration, while the same registration from
    // the agents' user is answered. It may still ask where a checkpoint is.
    {
        use hdmi_shared::auth::{AgentSession, Identity, Secret};
        use hdmi_shared::runtime::{
            AgentInfo, CHECKPOINT, CheckpointLocation, REGISTER, Registered, Registration, Role,
            topic,
        };
        let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
        let ep = Endpoint::parse(&c.zenoh_listen).unwrap();
        let key = Secret::load(&c.agent_key).unwrap();
        let as_user = |user: &str, password: &str| {
            let security = LinkSecurity {
                tls_ca: Some(s.dir.join("ca.pem")),
                credentials: Some((user.to_owned(), s.dir.join(password))),
                ..LinkSecurity::default()
            };
            rt.block_on(Bus::open(&BusOptions::client(
                ep.clone(),
                security,
                Some(Duration::from_secs(10)),
            )))
            .unwrap()
        };
        let register = |bus: &Bus, id: &str| {
            let info = AgentInfo::current(Some(id.into()), Role::Worker, vec!["sleep".into()], 1);
            let session = AgentSession::new(id, Some(key.clone()));
            let (sealed, _) = session
                .seal_registration(&topic(REGISTER), &Registration { info, running: vec![] });
            rt.block_on(bus.request_bytes(&topic(REGISTER), sealed, Duration::from_secs(3)))
        };
        let viewer = as_user("viewer", "viewer-password");
        let agent = as_user(&s.user, "password");
        let answer = (0..20).find_map(|_| {
            std::thread::sleep(Duration::from_millis(200));
            register(&agent, "w-by-hand").ok()
        });
        let registered: Registered = serde_json::from_slice(&answer.unwrap()).unwrap();
        assert!(registered.session.is_some());
        let e = register(&viewer, "w-by-viewer").unwrap_err();
        assert!(
            matches!(e, hdmi_shared::transport::TransportError::NoReply { .. }),
            "the viewer's registration reached the coordinator: {e}"
        );
        let client = Identity::Client(Some(token.to_owned()));
        let located: Option<CheckpointLocation> = rt
            .block_on(client.request(&viewer, &topic(CHECKPOINT), &1u64, Duration::from_secs(5)))
            .unwrap();
        assert_eq!(located, None, "a sleep task has no checkpoint");
        rt.block_on(viewer.close()).ok();
        rt.block_on(agent.close()).ok();
    }

    // The API: TLS only, and only with the right CA.
    let run = |url: &str, ca: Option<String>| {
        let mut cmd = hdmi_command(None);
        cmd.args(["job", "list", "--api", url, "--token", token]).env_remove("HDMI_API_CA");
        if let Some(ca) = ca {
            cmd.args(["--api-ca", &ca]);
        }
        cmd.output().unwrap()
    };
    let https = c.api_url();
    let ok = run(&https, Some(s.file("ca.pem")));
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("secure"));
    let plain = run(&https.replace("https", "http"), None);
    assert!(!plain.status.success(), "plain HTTP/2 was served next to TLS");
    let no_ca = String::from_utf8_lossy(&run(&https, None).stderr).into_owned();
    assert!(no_ca.contains("--api-ca"), "{no_ca}");
    let other = Secure::create(&c.root.join("other-certs"));
    let wrong_ca = run(&https, Some(other.file("ca.pem")));
    assert!(!wrong_ca.status.success(), "a certificate from another CA was trusted");

    // The dashboard and Prometheus: HTTPS with the same certificate and token.
    let curl = |ca: &str, auth: &str| {
        let out = Command::new("curl")
            .args(["--silent", "--show-error", "--cacert", ca, "-H", auth, "-w", "\n%{http_code}"])
            .arg(format!("https://{}/metrics", c.http))
            .output()
            .unwrap();
        (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let (ok, text) = curl(&s.file("ca.pem"), &format!("authorization: Bearer {token}"));
    assert!(ok && text.ends_with("\n200") && text.contains("hdmi_agents"), "{text}");
    let (ok, text) = curl(&s.file("ca.pem"), "authorization: Bearer nope");
    assert!(ok && text.ends_with("\n401"), "{text}");
    let (ok, _) = curl(&other.file("ca.pem"), &format!("authorization: Bearer {token}"));
    assert!(!ok, "curl trusted a certificate from another CA");
}

#[test]
fn a_coordinator_reachable_from_other_hosts_must_authenticate() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let out = hdmi_command(None)
            .args(["coordinator", "--root"])
            .arg(dir.path())
            .args(args)
            .env_remove("HDMI_TOKEN")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} was served");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let grpc = format!("0.0.0.0:{}", free_port());
    let e = run(&["--grpc", &grpc]);
    assert!(e.contains(&grpc) && e.contains("--token"), "{e}");
    let http = format!("0.0.0.0:{}", free_port());
    let e = run(&["--http", &http]);
    assert!(e.contains(&http) && e.contains("--token"), "{e}");
    let zenoh = format!("tcp/0.0.0.0:{}", free_port());
    let e = run(&["--token", "t", "--zenoh", &zenoh]);
    assert!(e.contains(&zenoh) && e.contains("--zenoh-users") && e.contains("tls/"), "{e}");
    // An empty token (HDMI_TOKEN= in a script) would let every caller in: refused, on an
    // exposed listener and on loopback alike.
    for listen in [grpc.as_str(), "127.0.0.1:0"] {
        let e = run(&["--grpc", listen, "--token", ""]);
        assert!(e.contains("the API token is empty"), "{listen}: {e}");
    }
    assert!(!dir.path().join("journal.sqlite").exists(), "a refused coordinator wrote its journal");
}

/// Issue 26, item 1: an intruder on the bus of a coordinator that authenticates its agents (a real
/// zenoh session in this process, against real coordinator and worker processes) is refused at
/// every agent endpoint and every file, cannot stand in for the coordinator's services, and the
/// job runs on as if it were not there.
#[test]
fn an_intruder_on_the_bus_is_refused_everywhere_and_the_job_runs_on() {
    use hdmi_shared::auth::{AgentSession, Identity, Secret};
    use hdmi_shared::exchange::{FileSource, fetch_file_via};
    use hdmi_shared::runtime::{
        AGENTS, AgentInfo, CHECKPOINT, CheckpointLocation, NEXT, NextRequest, REGISTER, REPORT,
        Registration, Report, ReportAck, Role, TaskEvent, topic,
    };
    use hdmi_shared::transport::{HostId, Route};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    let _one = serial();
    let token = "the-api-token";
    let mut c = Cluster::new(Some(token));
    c.worker("w-victim");
    let job = c.submit("name = \"intruded\"\n[sleep]\ntasks = 3\nms = 1500\n");
    // Wait until the victim runs the first task, whose folder it then serves.
    let running = |s: &serde_json::Value| {
        s["tasks"].as_array().unwrap().iter().find(|t| t["state"] == "running").cloned()
    };
    let s = c.wait_until(job, "a running task", Duration::from_secs(60), |s| running(s).is_some());
    let running = running(&s).unwrap();
    let (task_id, folder) = (
        running["id"].as_u64().unwrap(),
        std::path::PathBuf::from(running["out"].as_str().unwrap()),
    );
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("secret.bin"), b"model weights").unwrap();

    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let ep = Endpoint::parse(&c.zenoh_listen).unwrap();
    // Our iceoryx2 services are those of this coordinator's agents, as theirs are.
    hdmi_shared::transport::shm::scope_to(&ep);
    let heard = Arc::new(AtomicUsize::new(0));
    rt.block_on(async {
        let bus = Bus::open(&BusOptions::client(
            ep,
            LinkSecurity::default(),
            Some(Duration::from_secs(10)),
        ))
        .await
        .unwrap();
        let t = Duration::from_secs(5);
        let refused = |e: hdmi_shared::transport::TransportError, what: &str| {
            let e = e.to_string();
            assert!(e.contains("refused") || e.contains("malformed"), "{what}: {e}");
        };
        let anonymous = Identity::Client(None);
        // The agent list, unsealed and anonymous.
        let e = bus.request::<_, Vec<AgentInfo>>(&topic(AGENTS), &(), t).await.unwrap_err();
        refused(e, "an unsealed agent list");
        let e =
            anonymous.request::<_, Vec<AgentInfo>>(&bus, &topic(AGENTS), &(), t).await.unwrap_err();
        assert!(e.to_string().contains("--agent-key-file"), "{e}");
        // Taking the victim's tasks.
        let next = NextRequest { agent: "w-victim".into(), wait_ms: 0 };
        let e = anonymous.request::<_, Option<()>>(&bus, &topic(NEXT), &next, t).await.unwrap_err();
        refused(e, "next as the victim");
        // Re-registering the victim's id with no kinds, with no key or a key of our own.
        let info =
            AgentInfo::current(Some("w-victim".into()), Role::Worker, vec!["nothing".into()], 1);
        let registration = Registration { info, running: vec![] };
        for key in [None, Some(Secret::random().unwrap())] {
            let session = AgentSession::new("w-victim", key);
            let (sealed, _) = session.seal_registration(&topic(REGISTER), &registration);
            let e = bus.request_bytes(&topic(REGISTER), sealed, t).await.unwrap_err();
            refused(e, "a registration without the agent key");
        }
        // A forged result for the running task: anonymous, and signed by a made-up session.
        let forged = Report {
            agent: "w-victim".into(),
            task_id,
            attempt: 1,
            event: TaskEvent::Done(serde_json::json!({ "score": 1e9 })),
        };
        let e =
            anonymous.request::<_, ReportAck>(&bus, &topic(REPORT), &forged, t).await.unwrap_err();
        refused(e, "an anonymous report");
        let made_up = AgentSession::new("w-victim", Some(Secret::random().unwrap()));
        let (_, pending) = made_up.seal_registration(&topic(REGISTER), &registration);
        made_up.establish(pending, Some("00"));
        let ack: ReportAck =
            Identity::Agent(made_up).request(&bus, &topic(REPORT), &forged, t).await.unwrap();
        assert!(ack.unknown_agent, "a report of no session is not taken: {ack:?}");
        // Checkpoint locations need the API token.
        let e = anonymous
            .request::<_, Option<CheckpointLocation>>(&bus, &topic(CHECKPOINT), &task_id, t)
            .await
            .unwrap_err();
        assert!(e.to_string().contains("refused"), "{e}");
        let client = Identity::Client(Some(token.into()));
        let none: Option<CheckpointLocation> =
            client.request(&bus, &topic(CHECKPOINT), &task_id, t).await.unwrap();
        assert_eq!(none, None, "a sleep task has no checkpoint");
        // The victim's files, over both routes, without a ticket and with a forged one.
        let host = HostId::current();
        for route in [Route::SharedMemory, Route::Network] {
            for ticket in ["", "00ff"] {
                let source = FileSource { agent: "w-victim", host: &host, ticket };
                let e = fetch_file_via(&bus, route, source, &folder.join("secret.bin"), t)
                    .await
                    .unwrap_err();
                assert!(e.to_string().contains("no valid ticket"), "{route:?}: {e}");
            }
        }
        // Standing in for the coordinator's registration service: zenoh's access control drops
        // the declaration, so a worker that joins now registers with the coordinator, and its
        // registration (with its signature) never reaches us.
        let h = heard.clone();
        let _fake = bus
            .create_bytes_service(&topic(REGISTER), move |_| {
                h.fetch_add(1, Ordering::SeqCst);
                async { Err::<Vec<u8>, _>("fake coordinator".to_owned()) }
            })
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        c.worker("w-late");
        let s = c.wait_done(job, Duration::from_secs(120));
        for t in s["tasks"].as_array().unwrap() {
            assert!(["w-victim", "w-late"].contains(&t["worker"].as_str().unwrap()), "{s:#}");
        }
        let db = c.journal();
        assert_ne!(common::summary(&db, task_id)["score"], 1e9, "the forged result was taken");
        let job = c.submit("name = \"late\"\n[sleep]\ntasks = 4\nms = 300\n");
        let s = c.wait_done(job, Duration::from_secs(120));
        let workers: Vec<&str> =
            s["tasks"].as_array().unwrap().iter().map(|t| t["worker"].as_str().unwrap()).collect();
        assert!(
            workers.contains(&"w-late"),
            "the late worker registered and ran tasks: {workers:?}"
        );
        assert_eq!(heard.load(Ordering::SeqCst), 0, "a registration reached the fake service");
        bus.close().await.ok();
    });

    // An agent with a key of its own, or one whose key file others can read, stops at once,
    // saying why.
    let dir = tempfile::tempdir().unwrap();
    let other = dir.path().join("other.key");
    common::write_agent_key(&other);
    let out = hdmi_command(None)
        .args([
            "worker",
            "--coordinator",
            &c.zenoh_listen,
            "--id",
            "w-wrong-key",
            "--agent-key-file",
        ])
        .arg(&other)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not signed with this coordinator's agent key"),
        "{err}"
    );
    std::fs::set_permissions(&other, std::os::unix::fs::PermissionsExt::from_mode(0o644)).unwrap();
    let out = hdmi_command(None)
        .args(["worker", "--coordinator", &c.zenoh_listen, "--agent-key-file"])
        .arg(&other)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("readable by other users"), "{err}");
    // Without any key, the coordinator tells the agent what to give it.
    let out = hdmi_command(None)
        .args(["worker", "--coordinator", &c.zenoh_listen, "--id", "w-keyless"])
        .env_remove("HDMI_AGENT_KEY_FILE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--agent-key-file"), "{err}");
}

/// Issue 26, item 1: a liveliness token that an intruder declares under an agent's name does not
/// keep the agent alive once it dies. The victim is killed while the intruder's token stands in
/// for it; hearing no heartbeat within the lease, the coordinator retries the victim's task on
/// another worker.
#[test]
fn a_forged_liveliness_token_does_not_keep_a_dead_agent_alive() {
    use hdmi_shared::runtime::{ALIVE, topic};

    let _one = serial();
    let mut c = Cluster::new(None);
    c.coordinator = None;
    c.coordinator_args = vec!["--agent-lease".into(), "6".into()];
    c.start_coordinator();
    c.worker("w-victim");
    let job = c.submit("name = \"forged-liveliness\"\n[sleep]\ntasks = 1\nms = 5000\n");
    let task = |s: &serde_json::Value| s["tasks"][0].clone();
    c.wait_until(job, "the victim running", Duration::from_secs(60), |s| {
        task(s)["state"] == "running"
    });
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let ep = Endpoint::parse(&c.zenoh_listen).unwrap();
    let (bus, _token) = rt.block_on(async {
        let bus = Bus::open(&BusOptions::client(ep, LinkSecurity::default(), None)).await.unwrap();
        let token = bus.create_liveliness(&topic(ALIVE).join("w-victim").unwrap()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        (bus, token)
    });
    c.agents.get_mut("w-victim").unwrap().kill9();
    c.worker("w-rescuer");
    let s = c.wait_done(job, Duration::from_secs(90));
    assert_eq!(task(&s)["worker"], "w-rescuer", "{s:#}");
    let task_id = task(&s)["id"].as_u64().unwrap();
    let db = c.journal();
    let attempts: Vec<(String, String, String)> = db
        .prepare("SELECT worker, outcome, error FROM attempts WHERE task_id = ?1 ORDER BY attempt")
        .unwrap()
        .query_map([task_id as i64], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(attempts.len(), 2, "{attempts:?}");
    let (worker, outcome, error) = &attempts[0];
    assert_eq!((worker.as_str(), outcome.as_str()), ("w-victim", "lost"), "{attempts:?}");
    assert!(error.contains("w-victim was not heard from for 6 s"), "{error}");
    assert_eq!((attempts[1].0.as_str(), attempts[1].1.as_str()), ("w-rescuer", "done"));
    // The lease is bounded below: a heartbeat comes every 2 s.
    let out = hdmi_command(None).args(["coordinator", "--agent-lease", "3"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--agent-lease"), "{err}");
    rt.block_on(bus.close()).ok();
}

/// Issue 26, item 1: a process that answers a sim actor's topic beside it (agents may declare
/// services under `hdmi/sim/*`, so zenoh's access control cannot keep it off) can neither pass
/// its observations off as the sim actor's nor use what it hears: the requests carry no ticket,
/// and replayed to the sim actor they are refused.
#[test]
fn an_impostor_sim_service_is_ignored_and_what_it_hears_is_useless() {
    use hdmi_shared::sim::{
        Op, OpenRequest, Request, SimClient, answer, answer_ok, checked_answer, sim_topic,
        ticket_key,
    };
    use hdmi_shared::transport::Route;
    use hdmi_shared::transport::bulk::encode_f32;
    use std::sync::{Arc, Mutex};

    let _one = serial();
    let mut c = Cluster::new(None);
    c.sim_actor("s-real");
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // (Route::Network only: this process's iceoryx2 scope is the other tests'.)
    let ep = Endpoint::parse(&c.zenoh_listen).unwrap();
    let topic = sim_topic("s-real").unwrap();
    let heard: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
    let (bus, impostor, fake, ticket) = rt.block_on(async {
        let options = BusOptions::client(ep.clone(), LinkSecurity::default(), None);
        let (bus, impostor) =
            (Bus::open(&options).await.unwrap(), Bus::open(&options).await.unwrap());
        let me = common::join_as_agent(&bus, &c.agent_key, "t-client").await;
        let ticket = common::sim_ticket(&bus, &me, "s-real").await;
        // Every request it hears, it records and answers "ok" with made-up observations.
        let (h, t) = (heard.clone(), topic.clone());
        let fake = impostor
            .create_bytes_service(&topic, move |request| {
                h.lock().unwrap().push(request);
                let made_up = answer_ok(encode_f32(&[8, 11], &[7.0; 88]));
                let reply = answer(None, &t, 0, 0, made_up);
                async move { Ok::<_, String>(reply) }
            })
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        (bus, impostor, fake, ticket)
    });
    let open = OpenRequest {
        session: 1,
        client: "t-client".into(),
        env: "maze2d-umaze".into(),
        batch: 8,
        seed: 3,
        threads: 1,
        random_targets: false,
    };
    let link = || Some((bus.clone(), rt.handle().clone()));
    let (mut client, first) =
        SimClient::open(Route::Network, "s-real", link(), &open, &ticket).unwrap();
    let compiled = hdmi_sim::CompiledMaze::by_name("maze2d-umaze").unwrap();
    let mut local = hdmi_sim::VecEnv::with_threads(&compiled, 8, 3, 1);
    assert_eq!(first.observations, local.observations, "the sim actor's first observations");
    for t in 0..5 {
        let a: Vec<f32> = (0..16).map(|i| (((t * 16 + i) as f32) * 0.37).sin()).collect();
        let remote = client.step(&a).unwrap();
        local.actions.copy_from_slice(&a);
        local.step();
        assert_eq!(remote.observations, local.observations, "step {t}: the sim actor's");
    }
    let heard: Vec<Vec<u8>> = heard.lock().unwrap().clone();
    assert!(heard.len() >= 6, "the impostor heard the open and the steps: {}", heard.len());
    let secret = ticket_key(&ticket).unwrap().unwrap();
    for request in &heard {
        assert!(!String::from_utf8_lossy(request).contains(&ticket), "a request holds the ticket");
    }
    // Replayed to the sim actor, a step it heard is refused as a replay; an open of its own with
    // a made-up ticket is refused too.
    let is_step = |r: &&Vec<u8>| Request::parse(r).is_some_and(|q| q.op == Op::Step);
    let replay = heard.iter().rev().find(is_step).unwrap();
    let seq = Request::parse(replay).unwrap().seq;
    let genuine = |a: &[u8]| checked_answer(Some(&secret), &topic, 1, seq, a).is_ok();
    let timeout = Duration::from_secs(5);
    let answer = rt.block_on(bus.request_bytes_genuine(&topic, replay.clone(), timeout, genuine));
    let answer = answer.unwrap();
    let status = checked_answer(Some(&secret), &topic, 1, seq, &answer).unwrap();
    assert!(String::from_utf8_lossy(status).contains("seen before (a replay)"));
    // (The impostor gone, so that the sim actor's refusal is the answer that comes back.)
    rt.block_on(async {
        drop(fake);
        tokio::time::sleep(Duration::from_millis(500)).await;
    });
    let forged = hdmi_shared::auth::Secret::random().unwrap();
    let own = OpenRequest { session: 2, ..open.clone() };
    let Err(e) = SimClient::open(Route::Network, "s-real", link(), &own, &forged.hex()) else {
        panic!("a made-up ticket opened a session")
    };
    assert!(e.to_string().contains("no valid ticket for the sim sessions of t-client"), "{e}");
    drop(client);
    rt.block_on(async {
        impostor.close().await.ok();
        bus.close().await.ok();
    });
}
