//! Monitoring a running coordinator: the dashboard in real headless Chromium (Debian's
//! `chromium`), the Prometheus endpoint, TensorBoard event files read back with the
//! `tensorboard` package's own reader, and `hdmi top`.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed run

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

const TOKEN: &str = "s3cret-dashboard";

/// A sweep of four sleep trials, each reporting `value` over five steps.
fn run_sweep(c: &Cluster) -> Value {
    let file = c.root.join("watch.toml");
    std::fs::write(
        &file,
        "[sweep]\nname = \"watched\"\nnum_trials = 4\nmax_concurrent = 2\n[sweep.objective]\n\
         task = \"sleep-0\"\nmetric = \"value\"\n[sweep.search]\nalgorithm = \"random\"\nseed = 4\n\
         [params]\n\"sleep.value\" = { uniform = [0.0, 10.0] }\n\
         [base]\nname = \"t\"\n[base.sleep]\ntasks = 1\nms = 500\nsteps = 5\n",
    )
    .unwrap();
    let id = c.ok(&["sweep", "submit", file.to_str().unwrap()]).trim().to_owned();
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let s: Value = serde_json::from_str(&c.ok(&["sweep", "status", &id, "--json"])).unwrap();
        if s["state"] != "running" {
            assert_eq!(s["state"], "done", "{s:#}{}", c.logs());
            return s;
        }
        assert!(Instant::now() < deadline, "{s:#}{}", c.logs());
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn the_dashboard_prometheus_tensorboard_and_top_show_a_live_sweep() {
    let _one = serial();
    let mut c = Cluster::new(Some(TOKEN));
    c.worker("w0");
    c.worker("w1");
    let sweep = run_sweep(&c);
    let trials = sweep["trials"].as_array().unwrap();

    // The HTTP side wants the token too.
    let (code, _) = http_get(&c.http, "/metrics", None);
    assert_eq!(code, 401);
    let (code, metrics) = http_get(&c.http, "/metrics", Some(TOKEN));
    assert_eq!(code, 200, "{metrics}");
    assert!(metrics.contains("hdmi_agents{role=\"worker\",alive=\"true\"} 2"), "{metrics}");
    assert!(metrics.contains("hdmi_tasks{state=\"done\"} 4"), "{metrics}");
    assert!(metrics.contains("hdmi_queue_depth 0"), "{metrics}");
    assert!(metrics.contains("hdmi_sweeps{state=\"done\"} 1"), "{metrics}");
    let received: f64 = metrics
        .lines()
        .find(|l| l.starts_with("hdmi_transport_bytes_total{direction=\"received\"}"))
        .and_then(|l| l.split_whitespace().last())
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(received > 1000.0, "the coordinator heard its agents: {received} bytes");

    // The dashboard, rendered by Chromium after its scripts have fetched the live state.
    let shot = c.root.join("dashboard.png");
    let url = format!("http://{}/?token={TOKEN}", c.http);
    let chromium = |extra: &[&str]| {
        let out = Command::new("chromium")
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000"])
            .arg("--window-size=1400,2000")
            .arg(format!("--user-data-dir={}", c.root.join("chromium-profile").display()))
            .args(extra)
            .arg(&url)
            .output()
            .expect("Debian's chromium is installed (ops/setup.sh)");
        assert!(out.status.success(), "chromium: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    // What the scripts rendered (the page's own script text would match some of these).
    let dump = chromium(&["--dump-dom"]);
    let dom = dump.split("<script>").next().unwrap();
    for id in ["w0", "w1", "watched", "watched-t000", "watched-t003"] {
        assert!(dom.contains(id), "the dashboard shows {id}:\n{dump}");
    }
    assert!(dom.contains("data-task=\"sleep-0\" data-state=\"done\""), "the DAG of the newest job");
    assert!(dom.contains("class=\"curve\""), "live curves of the selected job");
    assert!(dom.contains("data-param=\"sleep.value\""), "the sweep view per parameter");
    assert_eq!(
        dom.matches("<circle class=\"trial\"").count(),
        trials.len(),
        "one point per finished trial"
    );
    let best = trials[0]["value"].as_f64().unwrap();
    assert!(
        dom.contains(&format!("{best:.4}"))
            || dom.contains(&format!("{:.5}", best).trim_end_matches('0').to_owned()),
        "best value {best} shown"
    );
    chromium(&[&format!("--screenshot={}", shot.display())]);
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&shot).unwrap()));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!((info.width, info.height), (1400, 2000));

    // TensorBoard: every trial's task wrote its metric, read back by tensorboard's own reader.
    let db = c.journal();
    let out_of = |job: u64| -> String {
        db.query_row("SELECT out FROM jobs WHERE id = ?1", [job as i64], |r| r.get(0)).unwrap()
    };
    let python = std::env::var("HDMI_PYTHON").expect("HDMI_PYTHON is set (ops/setup.sh's venv)");
    for t in trials {
        let dir = std::path::Path::new(&out_of(t["jobs"][0].as_u64().unwrap()))
            .join("tensorboard/sleep-0");
        let out = Command::new(&python)
            .arg("-c")
            .arg(
                "import sys, json\n\
                 from tensorboard.backend.event_processing.event_accumulator import EventAccumulator\n\
                 ea = EventAccumulator(sys.argv[1]); ea.Reload()\n\
                 print(json.dumps([[e.step, e.value] for e in ea.Scalars('value')]))",
            )
            .arg(&dir)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let points: Vec<(u64, f64)> = serde_json::from_slice(&out.stdout).unwrap();
        let v = t["value"].as_f64().unwrap();
        let want: Vec<u64> = (1..=5).collect();
        assert_eq!(points.iter().map(|p| p.0).collect::<Vec<_>>(), want);
        for (step, value) in points {
            assert!(
                (value - v * step as f64 / 5.0).abs() < 1e-4 * v.max(1.0),
                "step {step}: {value} vs {v}"
            );
        }
    }

    // hdmi top, drawn once.
    let top = c.ok(&["top", "--once"]);
    assert!(top.contains("agents 2/2 alive"), "{top}");
    assert!(top.contains("watched") && top.contains("4/4"), "{top}");
    assert!(top.contains("w0") && top.contains("w1"), "{top}");
}
