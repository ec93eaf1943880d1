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
