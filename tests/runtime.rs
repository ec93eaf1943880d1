//! The distributed runtime with real processes: `hdmi coordinator`, `hdmi worker` and `hdmi
//! sim-actor` talking over zenoh (TCP), iceoryx2 and gRPC, journaled in SQLite. Killed processes
//! are killed with SIGKILL. The tests run one at a time (they share two cores).

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed run

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;

use common::*;

#[test]
fn a_job_runs_across_a_coordinator_two_workers_and_a_sim_actor_and_reruns_from_the_cache() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t1-worker-a");
    c.worker("t1-worker-b");
    c.sim_actor("t1-sim");
    let config = format!("name = \"whole\"\n{DATASET}{SUBGOALS}{}", train_section(150, 50));
    let job = c.submit(&config);
    let s = c.wait_done(job, Duration::from_secs(300));
    let names: Vec<&str> =
        s["tasks"].as_array().unwrap().iter().map(|t| t["name"].as_str().unwrap()).collect();
    for want in ["dataset", "cluster", "critic", "subgoals-0", "subgoals-1", "assemble", "train"] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    // Each task ran once, on an agent that runs its kind.
    for t in s["tasks"].as_array().unwrap() {
        assert_eq!(t["state"], "done", "{t:#}");
        assert_eq!(t["attempts"], 1, "{t:#}");
        let worker = t["worker"].as_str().unwrap();
        if t["name"] == "dataset" {
            assert_eq!(worker, "t1-sim");
        } else {
            assert!(worker.starts_with("t1-worker-"), "{t:#}");
        }
    }
    let assemble = Cluster::task(&s, "assemble");
    assert!(Path::new(assemble["out"].as_str().unwrap()).join("hierarchy.safetensors").exists());
    // The run folder has the resolved config and links to every task's output.
    let out = PathBuf::from(s["out"].as_str().unwrap());
    assert!(out.join("config.json").exists() && out.join("tasks/assemble/manifest.json").exists());

    let workers: Value = serde_json::from_str(&c.ok(&["job", "workers", "--json"])).unwrap();
    let alive: Vec<&str> = workers
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["alive"] == true)
        .map(|w| w["id"].as_str().unwrap())
        .collect();
    assert_eq!(alive.len(), 3, "{workers:#}");

    // The checkpoint exchange on one host goes over iceoryx2, and every file checks out.
    let train = Cluster::task(&s, "train");
    let fetched = c.root.join("fetched");
    let out = c.ok(&[
        "checkpoint",
        "fetch",
        "--coordinator",
        &c.zenoh_listen,
        "--task",
        &train["id"].to_string(),
        "--out",
        fetched.to_str().unwrap(),
        "--json",
    ]);
    let f: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(f["route"], "iceoryx2", "{f:#}");
    assert_eq!(f["step"], 150);
    let source = PathBuf::from(train["out"].as_str().unwrap()).join("checkpoints/step-000000150");
    for file in f["files"].as_array().unwrap() {
        let name = file["file"].as_str().unwrap();
        assert_eq!(
            sha256(&PathBuf::from(f["dir"].as_str().unwrap()).join(name)),
            sha256(&source.join(name)),
            "{name}"
        );
    }

    // The same job again: every task is served from the content-addressed cache.
    let again = c.submit(&config);
    let s = c.wait_done(again, Duration::from_secs(60));
    for t in s["tasks"].as_array().unwrap() {
        assert_eq!((t["cached"].as_bool(), t["attempts"].as_u64()), (Some(true), Some(0)), "{t:#}");
    }
}

#[test]
fn a_worker_killed_mid_training_is_replaced_and_the_shard_resumes_from_its_checkpoint() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t2-worker-a");
    c.worker("t2-worker-b");
    c.sim_actor("t2-sim");
    let job = c.submit(&format!("name = \"killworker\"\n{DATASET}{}", train_section(1200, 100)));
    let s = c.wait_until(job, "training past step 300", Duration::from_secs(300), |s| {
        let t = Cluster::task(s, "train");
        t["state"] == "running" && t["progress"][0].as_f64().unwrap_or(0.0) >= 300.0
    });
    let victim = Cluster::task(&s, "train")["worker"].as_str().unwrap().to_owned();
    c.agents.get_mut(&victim).unwrap().kill9();
    let s = c.wait_done(job, Duration::from_secs(300));
    let train = Cluster::task(&s, "train");
    let id = train["id"].as_u64().unwrap();
    let db = c.journal();
    let a = attempts(&db, id);
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!((a[0].1.as_str(), a[0].2.as_str()), (victim.as_str(), "lost"));
    assert_eq!(a[1].2, "done");
    assert_ne!(a[1].1, victim, "the retry ran on the surviving worker");
    let resumed = summary(&db, id)["resumed_from"].as_u64().unwrap();
    assert!(resumed >= 300, "the second attempt resumed from step {resumed}");
    assert_eq!(summary(&db, id)["step"], 1200);
}

/// A worker SIGKILLed while SAC learns: the retry, on the other worker, resumes from the newest
/// checkpoint (the learner, its optimizers and its replay buffer) and finishes the run, bit for
/// bit as an uninterrupted run on a worker with another thread count does.
#[test]
fn a_worker_killed_mid_sac_is_replaced_and_the_learner_resumes_from_its_checkpoint() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t2s-worker-a");
    c.worker("t2s-worker-b");
    c.sim_actor("t2s-sim");
    let config = "name = \"killsac\"\n[sac]\nenv = \"hopper\"\ntransitions = 8000\nenvs = 2\n\
                  warmup = 500\ncheckpoint_every = 500\neval_episodes = 2\n\
                  [sac.sac]\nhidden = 32\nbatch_size = 64\nbuffer_size = 20000\n";
    let job = c.submit(config);
    let s = c.wait_until(job, "SAC past 2000 transitions", Duration::from_secs(300), |s| {
        let t = Cluster::task(s, "sac");
        t["state"] == "running" && t["progress"][0].as_f64().unwrap_or(0.0) >= 2000.0
    });
    let victim = Cluster::task(&s, "sac")["worker"].as_str().unwrap().to_owned();
    c.agents.get_mut(&victim).unwrap().kill9();
    let s = c.wait_done(job, Duration::from_secs(300));
    let id = Cluster::task(&s, "sac")["id"].as_u64().unwrap();
    let db = c.journal();
    let a = attempts(&db, id);
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!((a[0].1.as_str(), a[0].2.as_str()), (victim.as_str(), "lost"));
    assert_ne!(a[1].1, victim, "the retry ran on the surviving worker");
    let summary = summary(&db, id);
    let resumed = summary["resumed_from"].as_u64().unwrap();
    assert!(resumed >= 2000 && resumed.is_multiple_of(500), "resumed from {resumed}");
    // The buffer and the counters came back: as many updates as an uninterrupted run makes.
    assert_eq!(
        (summary["transitions"].as_u64(), summary["updates"].as_u64()),
        (Some(8000), Some(7502))
    );
    // And the envs came back where they were: the run ends bit for bit as an uninterrupted run
    // of the same job does (its learner, its replay buffer, its evaluations).
    let out = |db: &rusqlite::Connection, id: u64| -> PathBuf {
        let out: String =
            db.query_row("SELECT out FROM tasks WHERE id = ?1", [id as i64], |r| r.get(0)).unwrap();
        PathBuf::from(out).join("checkpoints/step-000008000")
    };
    let files = ["sac.safetensors", "replay.safetensors", "episodes.json", "evaluations.json"];
    let killed: Vec<String> = files.iter().map(|f| sha256(&out(&db, id).join(f))).collect();
    drop(db);
    drop(c);
    // The fresh run's worker has two libtorch threads where the first run's had one: SAC runs its
    // learner on one whatever the worker's count, so its key names one run.
    let mut fresh = Cluster::new(None);
    let endpoint = fresh.zenoh_listen.clone();
    fresh.agent_with_threads("worker", "t2s-worker-c", &endpoint, None, 2);
    fresh.sim_actor("t2s-sim-2");
    let job = fresh.submit(config);
    let s = fresh.wait_done(job, Duration::from_secs(300));
    let id2 = Cluster::task(&s, "sac")["id"].as_u64().unwrap();
    let db2 = fresh.journal();
    for (file, killed) in files.iter().zip(&killed) {
        assert_eq!(killed, &sha256(&out(&db2, id2).join(file)), "{file}");
    }
    assert_eq!(common::summary(&db2, id2)["eval_return"], summary["eval_return"]);
}

#[test]
fn a_coordinator_killed_mid_job_resumes_from_its_journal_without_rerunning_finished_tasks() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t3-worker-a");
    c.worker("t3-worker-b");
    c.sim_actor("t3-sim");
    let job =
        c.submit(&format!("name = \"killcoord\"\n{DATASET}{SUBGOALS}{}", train_section(1500, 100)));
    c.wait_until(job, "the dataset and a running training", Duration::from_secs(300), |s| {
        Cluster::task(s, "dataset")["state"] == "done"
            && Cluster::task(s, "train")["state"] == "running"
    });
    c.coordinator.as_mut().unwrap().kill9();
    let killed_at = hdmi_now();
    let done_before: Vec<(u64, usize)> = {
        let db = c.journal();
        let mut stmt = db.prepare("SELECT id FROM tasks WHERE state = 4").unwrap();
        let ids: Vec<u64> = stmt
            .query_map([], |r| r.get::<_, i64>(0))
            .unwrap()
            .map(|r| r.unwrap() as u64)
            .collect();
        ids.into_iter().map(|id| (id, attempts(&db, id).len())).collect()
    };
    assert!(!done_before.is_empty());
    std::thread::sleep(Duration::from_secs(1));
    c.start_coordinator();
    let s = c.wait_done(job, Duration::from_secs(300));
    let db = c.journal();
    for (id, n) in &done_before {
        let a = attempts(&db, *id);
        assert_eq!(a.len(), *n, "finished task {id} ran again after the restart: {a:?}");
        assert!(a.iter().all(|x| x.3 < killed_at), "{a:?}");
    }
    for t in s["tasks"].as_array().unwrap() {
        let a = attempts(&db, t["id"].as_u64().unwrap());
        assert_eq!(a.iter().filter(|x| x.2 == "done").count(), 1, "{}: {a:?}", t["name"]);
    }
}

/// Issue 26, item 9: a cached folder is checked against the seal its agent wrote before another
/// job reuses it. Changed after the fact, or never sealed, it is set aside (not deleted) and its
/// task runs again; a sound one is served from the cache.
#[test]
fn a_cached_folder_changed_after_its_task_is_set_aside_and_the_task_runs_again() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t9-worker");
    let config = "name = \"sealed\"\n[sleep]\ntasks = 3\nms = 50\n";
    let first = c.wait_done(c.submit(config), Duration::from_secs(60));
    let out = |name: &str| PathBuf::from(Cluster::task(&first, name)["out"].as_str().unwrap());
    let seal = hdmi_shared::artifact::MANIFEST;
    assert!(out("sleep-0").join(seal).exists(), "the worker sealed the folder");
    // Restarted, the coordinator has checked nothing; meanwhile one folder changes and another
    // loses its seal.
    c.coordinator.as_mut().unwrap().kill9();
    std::fs::write(out("sleep-1").join(seal), "{\"files\": {\"weights.bin\": \"00\"}}").unwrap();
    std::fs::write(out("sleep-1").join("weights.bin"), b"tampered").unwrap();
    std::fs::remove_file(out("sleep-2").join(seal)).unwrap();
    c.start_coordinator();
    let second = c.wait_done(c.submit(config), Duration::from_secs(60));
    let cached = |name: &str| Cluster::task(&second, name)["cached"].as_bool();
    assert_eq!(cached("sleep-0"), Some(true), "{second:#}");
    assert_eq!((cached("sleep-1"), cached("sleep-2")), (Some(false), Some(false)), "{second:#}");
    for name in ["sleep-1", "sleep-2"] {
        assert!(out(name).join(seal).exists(), "{name} ran again into a clean, sealed folder");
    }
    let parent = out("sleep-1").parent().unwrap().to_owned();
    let aside: Vec<String> = std::fs::read_dir(&parent)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".unverified-"))
        .collect();
    assert_eq!(aside.len(), 2, "both broken folders set aside: {aside:?}");
    assert!(c.logs().contains("is not reused"), "the coordinator says why");
}

#[test]
fn an_agent_restarted_while_the_coordinator_was_down_gets_its_lost_task_again() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t9-worker");
    c.sim_actor("t9-sim");
    let job = c.submit(&format!("name = \"reregister\"\n{DATASET}{}", train_section(1200, 100)));
    c.wait_until(job, "training past step 200", Duration::from_secs(300), |s| {
        let t = Cluster::task(s, "train");
        t["state"] == "running" && t["progress"][0].as_f64().unwrap_or(0.0) >= 200.0
    });
    c.coordinator.as_mut().unwrap().kill9();
    c.agents.get_mut("t9-worker").unwrap().kill9();
    // The same agent id comes back as a new process, running nothing: the journal's "running on
    // t9-worker" is no longer true, and registering says so.
    c.worker("t9-worker");
    c.start_coordinator();
    let s = c.wait_done(job, Duration::from_secs(300));
    let id = Cluster::task(&s, "train")["id"].as_u64().unwrap();
    let db = c.journal();
    let a = attempts(&db, id);
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!((a[0].1.as_str(), a[0].2.as_str()), ("t9-worker", "lost"));
    assert_eq!((a[1].1.as_str(), a[1].2.as_str()), ("t9-worker", "done"));
    let resumed = summary(&db, id)["resumed_from"].as_u64().unwrap();
    assert!(resumed >= 200, "the retry resumed from step {resumed}");
}

#[test]
fn a_worker_stopped_past_its_lease_never_writes_beside_its_retry() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t10-worker-a");
    c.worker("t10-worker-b");
    c.sim_actor("t10-sim");
    let job = c.submit(&format!("name = \"stopped\"\n{DATASET}{}", train_section(1500, 100)));
    let s = c.wait_until(job, "training past step 200", Duration::from_secs(300), |s| {
        let t = Cluster::task(s, "train");
        t["state"] == "running" && t["progress"][0].as_f64().unwrap_or(0.0) >= 200.0
    });
    let victim = Cluster::task(&s, "train")["worker"].as_str().unwrap().to_owned();
    // Stopped past its liveliness lease: declared dead, its attempt lost, the task retried on
    // the other worker of this host while the first attempt's process still holds the folder.
    c.agents[&victim].signal(libc::SIGSTOP);
    let stopped = Instant::now();
    c.wait_until(job, "the retry", Duration::from_secs(60), |s| {
        Cluster::task(s, "train")["attempts"].as_u64().unwrap_or(0) >= 2
    });
    std::thread::sleep(Duration::from_secs(15).saturating_sub(stopped.elapsed()));
    c.agents[&victim].signal(libc::SIGCONT);
    let s = c.wait_done(job, Duration::from_secs(300));
    let id = Cluster::task(&s, "train")["id"].as_u64().unwrap();
    let db = c.journal();
    let a = attempts(&db, id);
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!((a[0].1.as_str(), a[0].2.as_str()), (victim.as_str(), "lost"));
    assert_eq!(a[1].2, "done");
    assert_ne!(a[1].1, victim);
    // The retry waited for the stopped attempt to let go of the folder before it wrote a thing.
    let logs: Vec<String> = db
        .prepare("SELECT body FROM events WHERE job_id = ?1 AND task = 'train' ORDER BY seq")
        .unwrap()
        .query_map([job as i64], |r| r.get::<_, String>(0))
        .unwrap()
        .map(|r| r.unwrap())
        .filter(|b| b.contains("\"log\""))
        .collect();
    let waited = logs.iter().position(|l| l.contains("waiting for an earlier attempt"));
    let resumed = logs.iter().position(|l| l.contains("resuming from the checkpoint"));
    assert!(matches!((waited, resumed), (Some(w), Some(r)) if w < r), "{logs:#?}");
    assert_eq!(summary(&db, id)["step"], 1500);
}

/// (job, started, ended) of every attempt of the tasks of `jobs`.
fn slot_times(db: &rusqlite::Connection, jobs: &[u64]) -> Vec<(u64, f64, f64)> {
    let mut stmt = db
        .prepare(
            "SELECT t.job_id, a.started, a.ended FROM attempts a JOIN tasks t ON t.id = a.task_id",
        )
        .unwrap();
    stmt.query_map([], |r| Ok((r.get::<_, i64>(0)? as u64, r.get(1)?, r.get(2)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .filter(|(job, _, _)| jobs.contains(job))
        .collect()
}

#[test]
fn two_jobs_submitted_together_share_the_workers_and_a_priority_goes_first() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("t11-worker-a");
    c.worker("t11-worker-b");
    // Two jobs of 12 tasks of 300 ms (values differ, so the cache serves neither from the other).
    let sleeps = |name: &str, value: f64, priority: i32| {
        format!(
            "name = \"{name}\"\npriority = {priority}\n[sleep]\ntasks = 12\nms = 300\nvalue = {value}\n"
        )
    };
    let (a, b) = (c.submit(&sleeps("share-a", 1.0, 0)), c.submit(&sleeps("share-b", 2.0, 0)));
    c.wait_done(a, Duration::from_secs(120));
    c.wait_done(b, Duration::from_secs(120));
    let times = slot_times(&c.journal(), &[a, b]);
    // While both have work (from the later job's first start to the earlier job's end), each
    // holds at least 40 % of the slot-time.
    let of = |job| times.iter().filter(move |t| t.0 == job);
    let start = |job| of(job).map(|t| t.1).fold(f64::MAX, f64::min);
    let end = |job| of(job).map(|t| t.2).fold(0.0, f64::max);
    let (from, until) = (start(a).max(start(b)), end(a).min(end(b)));
    let held = |job| -> f64 { of(job).map(|t| (t.2.min(until) - t.1.max(from)).max(0.0)).sum() };
    let (held_a, held_b) = (held(a), held(b));
    let share_a = held_a / (held_a + held_b);
    assert!((0.4..=0.6).contains(&share_a), "job a held {held_a:.2} s, job b {held_b:.2} s");

    // A job of priority 1 submitted after a job of priority 0: once its first task runs, none
    // of the earlier job's starts before all of its own have.
    let low = c.submit(&sleeps("prio-low", 3.0, 0));
    let high = c.submit(&sleeps("prio-high", 4.0, 1));
    c.wait_done(low, Duration::from_secs(120));
    c.wait_done(high, Duration::from_secs(120));
    let times = slot_times(&c.journal(), &[low, high]);
    let first_high = times.iter().filter(|t| t.0 == high).map(|t| t.1).fold(f64::MAX, f64::min);
    let last_high = times.iter().filter(|t| t.0 == high).map(|t| t.1).fold(0.0, f64::max);
    let low_between = times.iter().filter(|t| t.0 == low && t.1 > first_high && t.1 < last_high);
    assert_eq!(low_between.count(), 0, "{times:?}");
}

fn hdmi_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

#[test]
fn the_api_requires_its_token_names_bad_fields_streams_events_in_order_and_serves_reflection() {
    let _serial = serial();
    let mut c = Cluster::new(Some("s3cret"));
    let no_token = c.api_with(&["job", "list"], None);
    assert!(!no_token.status.success());
    assert!(String::from_utf8_lossy(&no_token.stderr).contains("unauthenticated"), "{no_token:?}");
    let wrong = c.api_with(&["job", "list"], Some("guess"));
    assert!(
        String::from_utf8_lossy(&wrong.stderr)
            .contains("unauthenticated: the bearer token is wrong"),
        "{wrong:?}"
    );

    let bad = c.root.join("bad.toml");
    std::fs::write(&bad, "name = \"bad\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 0\n").unwrap();
    let out = c.api(&["job", "submit", bad.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("invalid argument") && err.contains("`dataset.steps`: must be at least 1"),
        "{err}"
    );
    std::fs::write(&bad, "name = \"bad\"\n[sleep]\ntasks = 1\nsnooze = 3\n").unwrap();
    let err = String::from_utf8_lossy(&c.api(&["job", "submit", bad.to_str().unwrap()]).stderr)
        .into_owned();
    assert!(err.contains("`sleep.snooze`: unknown field `snooze`"), "{err}");
    let err = String::from_utf8_lossy(&c.api(&["job", "status", "0"]).stderr).into_owned();
    assert!(err.contains("invalid argument: `job_id`"), "{err}");
    // A dataset that never ends (a device) is refused, not read: the coordinator answers.
    std::fs::write(&bad, "name = \"bad\"\n[dataset]\npath = \"/dev/zero\"\n[train]\n").unwrap();
    let err = String::from_utf8_lossy(&c.api(&["job", "submit", bad.to_str().unwrap()]).stderr)
        .into_owned();
    assert!(err.contains("`dataset.path`") && err.contains("not a regular file"), "{err}");

    c.worker("t4-worker");
    let job = c.submit("name = \"sleepy\"\n[sleep]\ntasks = 3\nms = 50\ncheckpoint_mib = 1\n");
    let out = c.ok(&["job", "watch", &job.to_string(), "--json"]);
    let events: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let seqs: Vec<u64> = events.iter().map(|e| e["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    for task in ["sleep-0", "sleep-1", "sleep-2"] {
        let states: Vec<&str> = events
            .iter()
            .filter(|e| e["task"] == task)
            .filter_map(|e| e["state"].as_str())
            .collect();
        assert_eq!(states, ["running", "done"], "{task}: {events:#?}");
    }
    assert_eq!(events.last().unwrap()["job_state"], "done");
    assert_eq!(events.first().unwrap()["job_state"], "running");

    // GetArtifact streams a finished task's file with its sha256 and size, and refuses a path
    // out of the task's folder.
    let status = c.status(job);
    let task_id = Cluster::task(&status, "sleep-0")["id"].as_u64().unwrap();
    let task_out = PathBuf::from(Cluster::task(&status, "sleep-0")["out"].as_str().unwrap());
    let blob = "checkpoints/step-000000001/blob.bin";
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let fetch = |path: &str| {
        rt.block_on(async {
            let mut client = hdmi_shared::api::coordinator_client::CoordinatorClient::connect(
                format!("http://{}", c.grpc),
            )
            .await
            .unwrap();
            let mut req = tonic::Request::new(hdmi_shared::api::GetArtifactRequest {
                task_id,
                path: path.into(),
            });
            req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
            let mut stream = client.get_artifact(req).await?.into_inner();
            let mut chunks = Vec::new();
            while let Some(chunk) = stream.message().await? {
                chunks.push(chunk);
            }
            Ok::<_, tonic::Status>(chunks)
        })
    };
    let chunks = fetch(blob).unwrap();
    let data: Vec<u8> = chunks.iter().flat_map(|ch| ch.data.iter().copied()).collect();
    let on_disk = std::fs::read(task_out.join(blob));
    assert_eq!(Some(&data), on_disk.as_ref().ok(), "the streamed bytes are the file's");
    assert_eq!((data.len(), chunks[0].size), (1 << 20, 1 << 20));
    let sha256sum = Command::new("sha256sum").arg(task_out.join(blob)).output().unwrap();
    let sha = String::from_utf8_lossy(&sha256sum.stdout).split(' ').next().unwrap().to_owned();
    assert_eq!(chunks[0].sha256, sha);
    let refused = fetch("../sleep-1/checkpoints/step-000000001/blob.bin").unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");

    // Server reflection lists the service, to clients of either version (Python's
    // grpcio-reflection speaks only v1alpha), behind the API's token.
    let channel = rt.block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{}", c.grpc));
        tokio::time::timeout(Duration::from_secs(10), endpoint.unwrap().connect())
            .await
            .unwrap()
            .unwrap()
    });
    // The two versions' messages are the same, in modules of their own.
    macro_rules! list_services {
        ($version:ident, $token:expr) => {
            rt.block_on(async {
                use tonic_reflection::pb::$version::ServerReflectionRequest;
                use tonic_reflection::pb::$version::server_reflection_client::ServerReflectionClient;
                use tonic_reflection::pb::$version::server_reflection_request::MessageRequest;
                use tonic_reflection::pb::$version::server_reflection_response::MessageResponse;
                let req = ServerReflectionRequest {
                    host: String::new(),
                    message_request: Some(MessageRequest::ListServices(String::new())),
                };
                let token: Option<&str> = $token;
                let bearer: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>> =
                    token.map(|t| format!("Bearer {t}").parse().unwrap());
                let mut client = ServerReflectionClient::with_interceptor(
                    channel.clone(),
                    move |mut req: tonic::Request<()>| {
                        if let Some(b) = &bearer {
                            req.metadata_mut().insert("authorization", b.clone());
                        }
                        Ok(req)
                    },
                );
                let call = client.server_reflection_info(tokio_stream::iter(vec![req]));
                let answer = tokio::time::timeout(Duration::from_secs(10), call).await.unwrap();
                let mut stream = match answer {
                    Ok(stream) => stream.into_inner(),
                    Err(status) => return Err(status),
                };
                match stream.message().await.unwrap().unwrap().message_response {
                    Some(MessageResponse::ListServicesResponse(l)) => {
                        Ok(l.service.into_iter().map(|s| s.name).collect::<Vec<_>>())
                    }
                    other => panic!("{other:?}"),
                }
            })
        };
    }
    let v1 = list_services!(v1, Some("s3cret")).unwrap();
    let v1alpha = list_services!(v1alpha, Some("s3cret")).unwrap();
    for services in [v1, v1alpha] {
        assert!(services.contains(&"hdmi.v1.Coordinator".to_owned()), "{services:?}");
    }
    for refused in [list_services!(v1, None), list_services!(v1alpha, Some("guess"))] {
        assert_eq!(refused.unwrap_err().code(), tonic::Code::Unauthenticated);
    }
    // An agent whose id would rewrite a terminal (here: clear the screen) is refused before it
    // connects, saying why; the coordinator refuses its registration too (AgentInfo::validate).
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["worker", "--coordinator", &c.zenoh_listen, "--id", "evil\u{1b}[2J"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("agent id") && err.contains("not allowed"),
        "{err}"
    );
    assert!(!c.ok(&["job", "workers"]).contains('\u{1b}'));
    drop(c.agents.remove("t4-worker"));
}

/// Two network namespaces joined by a veth pair; removed when dropped.
struct Namespaces {
    a: String,
    b: String,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip").args(args).status().is_ok_and(|s| s.success())
}

/// Removes a namespace if it exists (left by an interrupted run), silently.
fn remove_netns(name: &str) {
    let _ = Command::new("ip").args(["netns", "del", name]).stderr(Stdio::null()).status();
}

impl Namespaces {
    fn create(tag: &str) -> Option<Self> {
        let (a, b) = (format!("hdmi-{tag}-a"), format!("hdmi-{tag}-b"));
        remove_netns(&a);
        remove_netns(&b);
        if !ip(&["netns", "add", &a]) {
            return None;
        }
        let ns = Self { a, b };
        let (va, vb) = (format!("v{tag}a"), format!("v{tag}b"));
        let ok = ip(&["netns", "add", &ns.b])
            && ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb])
            && ip(&["link", "set", &va, "netns", &ns.a])
            && ip(&["link", "set", &vb, "netns", &ns.b])
            && ip(&["-n", &ns.a, "addr", "add", "10.203.7.1/24", "dev", &va])
            && ip(&["-n", &ns.b, "addr", "add", "10.203.7.2/24", "dev", &vb])
            && ip(&["-n", &ns.a, "link", "set", &va, "up"])
            && ip(&["-n", &ns.b, "link", "set", &vb, "up"])
            && ip(&["-n", &ns.a, "link", "set", "lo", "up"])
            && ip(&["-n", &ns.b, "link", "set", "lo", "up"]);
        assert!(ok, "could not set up the veth pair between {} and {}", ns.a, ns.b);
        Some(ns)
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        remove_netns(&self.a);
        remove_netns(&self.b);
    }
}

#[test]
fn a_worker_in_another_network_namespace_trains_over_zenoh_tcp_and_its_checkpoint_crosses_intact() {
    let _serial = serial();
    let is_root = unsafe { libc::geteuid() } == 0;
    let Some(ns) =
        Namespaces::create(&format!("{}", std::process::id() % 10000)).filter(|_| is_root)
    else {
        // Creating network namespaces needs root (CI runs as root).
        eprintln!("SKIPPED: cannot create network namespaces here (not root)");
        assert!(!is_root, "root but no network namespaces");
        return;
    };
    let endpoint = format!("tcp/10.203.7.1:{}", free_port());
    let mut c = Cluster::with_zenoh(None, &endpoint, Some(&ns.a));
    c.agent("sim-actor", "t5-sim", &endpoint, Some(&ns.a));
    c.agent("worker", "t5-worker-remote", &endpoint, Some(&ns.b));
    // The worker's namespace cannot reach the coordinator's loopback: zenoh over the veth is all.
    let job = c.submit(&format!("name = \"crosshost\"\n{DATASET}{}", train_section(120, 40)));
    let s = c.wait_done(job, Duration::from_secs(300));
    let train = Cluster::task(&s, "train");
    assert_eq!(train["worker"], "t5-worker-remote");
    let fetched = c.root.join("fetched");
    let mut cmd = hdmi_command(Some(&ns.a));
    let out = cmd
        .args([
            "checkpoint",
            "fetch",
            "--coordinator",
            &endpoint,
            "--task",
            &train["id"].to_string(),
            "--out",
        ])
        .arg(&fetched)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stderr), c.logs());
    let f: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(f["route"], "zenoh", "{f:#}");
    assert_eq!(f["agent"], "t5-worker-remote");
    let source = PathBuf::from(train["out"].as_str().unwrap()).join("checkpoints/step-000000120");
    let files = f["files"].as_array().unwrap();
    assert!(files.len() >= 4, "{f:#}");
    for file in files {
        let name = file["file"].as_str().unwrap();
        let got = PathBuf::from(f["dir"].as_str().unwrap()).join(name);
        assert_eq!(sha256(&got), sha256(&source.join(name)), "{name}");
        assert_eq!(sha256(&got), file["sha256"].as_str().unwrap(), "{name}");
    }
    c.agents.clear();
    c.coordinator = None;
}

#[test]
fn a_sim_actor_steps_batches_over_iceoryx2_and_zenoh_exactly_like_in_process_envs() {
    use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Route};
    use hdmi_sim::remote::{OpenRequest, SimClient};
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.sim_actor("t6-sim");
    // A second coordinator on this host with a sim actor of the same id (two `hdmi run`s): its
    // iceoryx2 service is scoped to its own coordinator, so it comes up beside the first one.
    let mut other = Cluster::new(None);
    other.sim_actor("t6-sim");
    // This process talks to the first coordinator's agents, as they do.
    hdmi_shared::transport::shm::scope_to(&Endpoint::parse(&c.zenoh_listen).unwrap());
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let bus = rt
        .block_on(Bus::open(&BusOptions::client(
            Endpoint::parse(&c.zenoh_listen).unwrap(),
            LinkSecurity::default(),
            Some(Duration::from_secs(30)),
        )))
        .unwrap();
    // Sessions need a ticket, which the coordinator gives registered agents.
    let me = rt.block_on(common::join_as_agent(&bus, &c.agent_key, "t6-client"));
    let ticket = rt.block_on(common::sim_ticket(&bus, &me, "t6-sim"));
    let open = OpenRequest {
        session: 1,
        client: "t6-client".into(),
        env: "maze2d-umaze".into(),
        batch: 8,
        seed: 3,
        threads: 1,
        random_targets: false,
    };
    let compiled = hdmi_sim::CompiledMaze::by_name("maze2d-umaze").unwrap();
    let actions: Vec<Vec<f32>> =
        (0..30).map(|t| (0..16).map(|i| (((t * 16 + i) as f32) * 0.37).sin()).collect()).collect();
    for route in [Route::SharedMemory, Route::Network] {
        // The service comes up shortly after the process starts.
        let deadline = Instant::now() + Duration::from_secs(20);
        let (mut client, first) = loop {
            let link = Some((bus.clone(), rt.handle().clone()));
            match SimClient::open(route, "t6-sim", link, &open, &ticket) {
                Ok(x) => break x,
                Err(e) => {
                    assert!(Instant::now() < deadline, "{route:?}: {e}{}", c.logs());
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        };
        let mut local = hdmi_sim::VecEnv::with_threads(&compiled, 8, 3, 1);
        assert_eq!(first.observations, local.observations, "{route:?}: reset observations");
        for a in &actions {
            let remote = client.step(a).unwrap();
            local.actions.copy_from_slice(a);
            local.step();
            assert_eq!(remote.observations, local.observations, "{route:?}");
            assert_eq!(remote.rewards, local.rewards, "{route:?}");
        }
        let e = client.step(&[0.0; 3]).unwrap_err().to_string();
        assert!(e.contains("encode") || e.contains("needs") || e.contains("shape"), "{e}");
    }
    // A locomotion body on both routes: its own sizes, and the episode ends (a fall) flagged as
    // terminal with the fallen body's last observation, as a local vector env has them.
    let hopper = OpenRequest { session: 2, env: "hopper".into(), ..open.clone() };
    let body = hdmi_sim::locomotion::CompiledBody::load(hdmi_sim::Body::Hopper).unwrap();
    let actions: Vec<Vec<f32>> =
        (0..120).map(|t| (0..24).map(|i| (((t * 24 + i) as f32) * 0.61).sin()).collect()).collect();
    for route in [Route::SharedMemory, Route::Network] {
        let (mut client, first) = SimClient::open(
            route,
            "t6-sim",
            Some((bus.clone(), rt.handle().clone())),
            &hopper,
            &ticket,
        )
        .unwrap();
        assert_eq!((client.dims().obs, client.dims().act, first.targets.len()), (11, 3, 0));
        let mut local = hdmi_sim::VecEnv::locomotion(&body, 8, 3, 1);
        assert_eq!(first.observations, local.observations, "{route:?}: reset observations");
        let mut falls = 0;
        for a in &actions {
            let remote = client.step(a).unwrap();
            local.actions.copy_from_slice(a);
            local.step();
            assert_eq!(remote.observations, local.observations, "{route:?}");
            assert_eq!(remote.rewards, local.rewards, "{route:?}");
            let flags = |v: &[u8]| v.iter().map(|&d| d == 1).collect::<Vec<_>>();
            assert_eq!(remote.terminals, flags(&local.terminals), "{route:?}");
            assert_eq!(remote.dones, flags(&local.dones), "{route:?}");
            for (i, _) in remote.dones.iter().enumerate().filter(|(_, d)| **d) {
                let row = i * 11..(i + 1) * 11;
                assert_eq!(remote.final_observations[row.clone()], local.final_observations[row]);
            }
            falls += remote.terminals.iter().filter(|&&t| t).count();
        }
        assert!(falls >= 8, "{route:?}: every hopper falls in 120 steps ({falls} falls)");
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while !other.logs().contains("sim-actor t6-sim connected to") {
        assert!(
            Instant::now() < deadline,
            "the second sim actor did not come up: {}",
            other.logs()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Online SAC as a job: the learner on a worker, the hoppers on a sim actor, checkpoints that
/// hold the learner, its optimizers and its replay buffer (each file's sha256 in a manifest),
/// return curves and losses in the journal.
#[test]
fn hdmi_run_drives_online_sac_with_its_envs_on_a_sim_actor() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke-sac-hopper.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("smoke-sac-hopper — done"), "{stdout}");
    let task = dir.path().join("jobs/0001-smoke-sac-hopper/tasks/sac");
    let resolved: serde_json::Value =
        serde_json::from_slice(&std::fs::read(task.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        (resolved["env"].as_str(), resolved["sac"]["gamma"].as_f64()),
        (Some("hopper"), Some(0.99))
    );
    let checkpoint = task.join("checkpoints/step-000002000");
    for file in
        ["sac.safetensors", "sac.json", "replay.safetensors", "episodes.json", "manifest.json"]
    {
        assert!(checkpoint.join(file).is_file(), "{file} in {}", checkpoint.display());
    }
    let db = rusqlite::Connection::open(dir.path().join("journal.sqlite")).unwrap();
    let summary: String =
        db.query_row("SELECT summary FROM tasks WHERE name = 'sac'", [], |r| r.get(0)).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&summary).unwrap();
    let s = &summary; // the summary, with the task's seconds beside it
    assert_eq!(
        (s["transitions"].as_u64(), s["updates"].as_u64()),
        (Some(2000), Some(1502)),
        "{summary}"
    );
    assert!(s["eval_return"].as_f64().unwrap().is_finite() && s["episodes"].as_u64().unwrap() > 2);
    let count = |name: &str| -> i64 {
        db.query_row("SELECT COUNT(*) FROM metrics WHERE name = ?1", [name], |r| r.get(0)).unwrap()
    };
    assert_eq!(count("eval_return"), 3, "evaluations at 0, 1000 and at the end");
    for step in ["000000000", "000001000", "000002000"] {
        assert!(task.join("policies").join(format!("step-{step}/sac.safetensors")).is_file());
    }
    let evaluations: serde_json::Value =
        serde_json::from_slice(&std::fs::read(task.join("evaluations.json")).unwrap()).unwrap();
    assert_eq!(evaluations, s["evaluations"], "the summary lists the evaluations");
    assert!(count("train_return") > 2 && count("critic_loss") >= 1);
}

#[test]
fn hdmi_run_makes_d4rls_five_datasets_from_one_sac_run() {
    use hdmi_shared::D4rlDataset;
    use hdmi_shared::body::Body;
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke-d4rl-hopper.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let tasks = dir.path().join("jobs/0001-smoke-d4rl-hopper/tasks");
    let sac = tasks.join("sac");
    let read = |recipe: &str| {
        let path = tasks.join(format!("d4rl-{recipe}/hopper-{recipe}-v2.hdf5"));
        let data = D4rlDataset::read_hdf5(&path).unwrap();
        data.check_body(Body::Hopper, &path).unwrap();
        (path, data)
    };
    let evaluations: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(sac.join("evaluations.json")).unwrap()).unwrap();
    let steps: Vec<u64> = evaluations.iter().map(|e| e["transitions"].as_u64().unwrap()).collect();
    assert_eq!(steps, [0, 500, 1000, 1500, 2000, 2500, 3000]);
    let normalized: Vec<f64> =
        evaluations.iter().map(|e| e["normalized"].as_f64().unwrap()).collect();
    // The medium policy: the first evaluated after the start at a third of the final's return.
    let medium_step = steps[1..]
        .iter()
        .zip(&normalized[1..])
        .find(|(_, n)| **n >= normalized[6] / 3.0)
        .unwrap()
        .0;
    let mut parts = Vec::new();
    for (recipe, policy) in [("random", 0), ("medium", *medium_step), ("expert", 3000)] {
        let (path, data) = read(recipe);
        assert_eq!(data.len(), 2000, "{recipe}");
        let meta = &data.metadata;
        assert_eq!(meta["env"], format!("hopper-{recipe}-v2"));
        assert_eq!(meta["recipe"], recipe);
        assert_eq!(meta["policy_transitions"], policy.to_string(), "{recipe}");
        let weights = sac.join(format!("policies/step-{policy:09}/sac.safetensors"));
        assert_eq!(meta["policy_sha256"], sha256(&weights), "{recipe}: the policy's hash");
        // The policy's actions were sampled: their log-densities are recorded, and they vary.
        let log_probs = data.action_log_probs.as_ref().unwrap();
        assert!(log_probs.iter().all(|p| p.is_finite()));
        // Each row's state: qpos without x is the observation's head, and gymnasium agrees.
        let qpos = data.qpos.as_ref().unwrap();
        for t in [0, 999, 1999] {
            assert_eq!(&qpos.row(t)[1..], &data.observations.row(t)[..5], "{recipe} row {t}");
        }
        let check = Command::new(
            std::env::var_os("HDMI_PYTHON").expect("HDMI_PYTHON is set (ops/setup.sh's venv)"),
        )
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/check_d4rl_dataset.py"))
        .arg(&path)
        .args(["--body", "hopper", "--states", "500"])
        .output()
        .unwrap();
        let report = String::from_utf8_lossy(&check.stdout);
        assert!(
            check.status.success(),
            "{recipe}: {}{report}",
            String::from_utf8_lossy(&check.stderr)
        );
        let report: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
        assert_eq!(report["states_checked"], 500);
        assert_eq!(report["metadata"]["env"], format!("hopper-{recipe}-v2"));
        let ours = data.episode_returns(Body::Hopper.ref_scores()).unwrap();
        assert_eq!(report["episodes"].as_u64(), Some(ours.episodes as u64), "{recipe}");
        let numpy = report["mean_normalized"].as_f64().unwrap();
        assert!(
            (numpy - ours.normalized.mean).abs() < 1e-3,
            "{recipe}: {numpy} against {}",
            ours.normalized.mean
        );
        parts.push(data);
    }
    // `hdmi dataset info` sets the file beside D4RL's own of its name and its quality bar.
    let medium = tasks.join("d4rl-medium/hopper-medium-v2.hdf5");
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["dataset", "info", "--json"])
        .arg(&medium)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (info["name"].as_str(), info["body"].as_str()),
        (Some("hopper-medium-v2"), Some("hopper"))
    );
    assert_eq!(info["published"]["episodes"], 2187, "TFDS's count of D4RL's file");
    assert_eq!(info["published"]["finished"]["mean"], 1422.06);
    let mean = info["returns"]["normalized"]["mean"].as_f64().unwrap();
    assert_eq!(info["quality"]["met"], (25.0..=60.0).contains(&mean), "{info}");
    assert_eq!(info["metadata"]["policy_transitions"], medium_step.to_string());
    // Random play falls fast; the expert (a few thousand updates of tiny networks) is no expert,
    // but stands longer than the random policy.
    let episodes = |d: &D4rlDataset| d.episode_returns(Body::Hopper.ref_scores()).unwrap().episodes;
    assert!(
        episodes(&parts[0]) > episodes(&parts[2]),
        "{} {}",
        episodes(&parts[0]),
        episodes(&parts[2])
    );
    // Medium-replay: the run's transitions up to the medium policy, from its replay buffer.
    let (path, replay) = read("medium-replay");
    assert_eq!(replay.len() as u64, *medium_step);
    assert!(replay.qpos.is_none() && replay.action_log_probs.is_none());
    let check = Command::new(
        std::env::var_os("HDMI_PYTHON").expect("HDMI_PYTHON is set (ops/setup.sh's venv)"),
    )
    .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/check_d4rl_dataset.py"))
    .arg(&path)
    .args(["--body", "hopper"])
    .output()
    .unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    // Medium-expert: medium's rows, then expert's.
    let (_, both) = read("medium-expert");
    let mut expected = parts[1].clone();
    expected.append(&parts[2]).unwrap();
    assert_eq!((both.observations, both.rewards), (expected.observations, expected.rewards));
    assert_eq!(both.metadata["parts"], "hopper-medium-v2 + hopper-expert-v2");
    assert_eq!(both.metadata["expert_policy_sha256"], parts[2].metadata["policy_sha256"]);
}

#[test]
fn dataset_generate_makes_a_d4rl_name_through_a_sac_run_and_reuses_it_for_the_next() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let generate = |name: &str| {
        let out = dir.path().join(format!("{name}.hdf5"));
        let run = Command::new(env!("CARGO_BIN_EXE_hdmi"))
            .args([
                "dataset",
                "generate",
                "--env",
                name,
                "--steps",
                "300",
                "--sac-transitions",
                "1200",
            ])
            .arg("--root")
            .arg(dir.path().join("runs"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
        assert!(run.status.success(), "{stdout}{}", String::from_utf8_lossy(&run.stderr));
        (out, stdout)
    };
    let (random, stdout) = generate("walker2d-random-v2");
    assert!(stdout.contains("D4RL's own walker2d-random-v2"), "{stdout}");
    let data = hdmi_shared::D4rlDataset::read_hdf5(&random).unwrap();
    assert_eq!((data.len(), data.metadata["env"].as_str()), (300, "walker2d-random-v2"));
    assert_eq!(data.metadata["policy_transitions"], "0");
    let (expert, _) = generate("walker2d-expert-v2");
    let data = hdmi_shared::D4rlDataset::read_hdf5(&expert).unwrap();
    assert_eq!(data.metadata["policy_transitions"], "1200");
    // The second name's SAC run came from the artifact cache: the learner ran once.
    let db = rusqlite::Connection::open(dir.path().join("runs/journal.sqlite")).unwrap();
    let runs: Vec<(i64, i64)> = db
        .prepare("SELECT job_id, cached FROM tasks WHERE name = 'sac' ORDER BY job_id")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert_eq!(runs, [(1, 0), (2, 1)]);
    // A name that is neither a map nor D4RL's is refused, naming both.
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["dataset", "generate", "--env", "hopper-mediocre-v2", "--out"])
        .arg(dir.path().join("x.hdf5"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("neither a Maze2D map nor a D4RL locomotion name"),
        "{stderr}"
    );
}

/// The processes of this build's `hdmi` whose `--id` starts with `prefix`: the local agents of
/// an `hdmi run` started by these tests (`hdmi run` starts them from its own binary), and not
/// those of another `hdmi run` on this machine.
fn local_agents(prefix: &str) -> Vec<String> {
    let exe = std::fs::canonicalize(env!("CARGO_BIN_EXE_hdmi")).unwrap();
    let pattern = format!("^{} .*--id {prefix}", exe.display());
    let out = Command::new("pgrep").args(["-f", "--", &pattern]).output().unwrap();
    String::from_utf8_lossy(&out.stdout).split_whitespace().map(str::to_owned).collect()
}

#[test]
fn hdmi_run_drives_the_shipped_smoke_job_with_local_processes() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke-umaze.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("smoke-umaze — done"), "{stdout}");
    for task in [
        "dataset",
        "cluster",
        "critic",
        "subgoals-0",
        "subgoals-1",
        "assemble",
        "train",
        "train-diffuser",
        "train-goal",
        "train-trajectory",
        "train-inverse",
        "evaluate-hdmi-single-0",
        "evaluate-flat-multi2d-1",
        "evaluate-diffuser-single-0",
        "reference",
        "report",
    ] {
        assert!(
            stdout.lines().any(|l| l.trim_start().starts_with(task) && l.contains("done")),
            "{task}: {stdout}"
        );
    }
    let folder = dir.path().join("jobs/0001-smoke-umaze");
    assert!(stdout.contains(&format!("run folder: {}", folder.display())), "{stdout}");
    assert!(
        folder.join("config.json").exists()
            && folder.join("tasks/assemble/hierarchy.safetensors").exists()
    );
    // The report: its path printed, the score table (rows per protocol, reference rows, the
    // published numbers), the JSON twin, and both figures as real PNGs.
    let report = folder.join("tasks/report");
    assert!(
        stdout.contains(&format!("report: {}", report.join("report.md").display())),
        "{stdout}"
    );
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    for row in [
        "| single_task | HDMI |",
        "| multi2d | HDMI |",
        "| single_task | Flat diffuser |",
        "| multi2d | Diffuser-style |",
        "| single_task | Re-planning expert |",
        "| single_task | HDMI (published; Alg. 5, inverse dynamics) | 120.1 ± 2.5 |",
    ] {
        assert!(md.contains(row) && stdout.contains(row), "{row}: {md}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("report.json")).unwrap()).unwrap();
    let scores = json["scores"].as_array().unwrap();
    let hdmi =
        scores.iter().find(|r| r["row"] == "HDMI" && r["protocol"] == "single_task").unwrap();
    assert_eq!(hdmi["episodes"], 4);
    assert!(hdmi["mean"].as_f64().unwrap().is_finite());
    // The reference rows: the oracle's shortest path reaches the goal in every episode, and
    // scores above the same pipeline with untrained networks.
    let row = |name: &str| {
        let found = scores.iter().find(|r| r["row"] == name && r["protocol"] == "single_task");
        found.unwrap_or_else(|| panic!("no row {name}: {scores:?}"))
    };
    let (oracle, untrained) = (row("HDMI (oracle_waypoint)"), row("HDMI (untrained)"));
    assert_eq!(oracle["reached_goal"], 4, "{oracle}");
    assert!(oracle["mean"].as_f64().unwrap() > untrained["mean"].as_f64().unwrap() + 50.0);
    // How often the flat baseline aimed at its inpainted goal: counted over its steps.
    let aims = &row("Flat diffuser")["aims"];
    assert!(aims["decisions"].as_u64().unwrap() >= aims["at_end"].as_u64().unwrap(), "{aims}");
    assert!(aims["decisions"].as_u64().unwrap() > 0, "{aims}");
    let curves: Vec<&str> = json["learning_curves"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c["task"].as_str())
        .collect();
    assert!(curves.contains(&"train-diffuser") && curves.contains(&"train"), "{curves:?}");
    // The maze figure draws HDMI's episodes, whatever other rows sort before it.
    assert_eq!(json["figures"]["episodes_from"], "evaluate-hdmi-single-0");
    for png in ["figures/learning_curves.png", "figures/episodes.png"] {
        let bytes = std::fs::read(report.join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 1000, "{png}");
    }
    // Per-episode records.
    let episodes =
        std::fs::read_to_string(folder.join("tasks/evaluate-hdmi-single-0/episodes.jsonl"))
            .unwrap();
    let first: serde_json::Value = serde_json::from_str(episodes.lines().next().unwrap()).unwrap();
    for key in ["start", "goal", "episode_return", "steps_to_goal", "subgoals_used", "path"] {
        assert!(first.get(key).is_some(), "{key}: {first}");
    }
    assert!(local_agents("local-worker-").is_empty(), "local workers outlived hdmi run");
    // The code version is recorded: the build's commit and every task's kind version.
    assert!(json["code"]["report"]["commit"].is_string(), "{}", json["code"]);
    assert_eq!(json["code"]["tasks"]["train-goal"]["kind"], "train-level", "{}", json["code"]);
    // Run again from nothing: every score is the same to the last digit (training, extraction
    // and evaluation are seeded, whichever process and thread ran them).
    let again = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(again.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rerun: serde_json::Value = serde_json::from_slice(
        &std::fs::read(again.path().join("jobs/0001-smoke-umaze/tasks/report/report.json"))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(rerun["scores"], json["scores"], "a second run scored differently");
}

#[test]
fn ctrl_c_cancels_hdmi_run_stops_its_processes_and_leaves_the_journal_consistent() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("long.toml");
    std::fs::write(&config, format!("name = \"long\"\n{DATASET}{}", train_section(100_000, 500)))
        .unwrap();
    let mut run = Proc(
        Command::new(env!("CARGO_BIN_EXE_hdmi"))
            .args(["run", config.to_str().unwrap(), "--root"])
            .arg(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let journal = dir.path().join("journal.sqlite");
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let running = journal.exists()
            && rusqlite::Connection::open(&journal)
                .and_then(|db| {
                    db.query_row(
                        "SELECT COUNT(*) FROM tasks WHERE name = 'train' AND state = 3",
                        [],
                        |r| r.get::<_, i64>(0),
                    )
                })
                .is_ok_and(|n| n == 1);
        if running {
            break;
        }
        assert!(Instant::now() < deadline, "training never started");
        std::thread::sleep(Duration::from_millis(200));
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(run.0.id() as i32, libc::SIGINT) };
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = run.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "hdmi run did not exit after Ctrl-C");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!status.success());
    assert!(
        local_agents("local-worker-").is_empty() && local_agents("local-sim-").is_empty(),
        "agents left running"
    );
    let db = rusqlite::Connection::open(&journal).unwrap();
    let job_state: i64 = db.query_row("SELECT state FROM jobs", [], |r| r.get(0)).unwrap();
    assert_eq!(job_state, 4, "the job is journaled as cancelled");
    let running: i64 =
        db.query_row("SELECT COUNT(*) FROM tasks WHERE state = 3", [], |r| r.get(0)).unwrap();
    assert_eq!(running, 0, "no task is left running in the journal");
    let open_attempts: i64 = db
        .query_row("SELECT COUNT(*) FROM attempts WHERE outcome = 'running'", [], |r| r.get(0))
        .unwrap();
    assert_eq!(open_attempts, 0);
}

/// `hdmi run` killed before its job ended (SIGKILL, so it cancelled nothing) left the job
/// running in the journal: the same command again resumes that job rather than submitting a
/// second one, and the tasks finished before the kill do not run again. An edit of the config's
/// comments and layout in between leaves it the same config.
#[test]
fn hdmi_run_again_resumes_its_unfinished_job_rather_than_submitting_another() {
    use std::os::unix::process::CommandExt;
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("sleep.toml");
    std::fs::write(&config, "name = \"again\"\n[sleep]\ntasks = 4\nms = 1500\n").unwrap();
    let run = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_hdmi"));
        c.args(["run", config.to_str().unwrap(), "--root"]).arg(dir.path());
        c
    };
    // Its own process group, so that one kill takes its local agents with it.
    let mut first =
        Proc(run().process_group(0).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap());
    let journal = dir.path().join("journal.sqlite");
    // Read only: opening it to write would make the file before `hdmi run` does.
    let count = |sql: &str| {
        rusqlite::Connection::open_with_flags(&journal, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
            .and_then(|db| db.query_row(sql, [], |r| r.get::<_, i64>(0)))
            .unwrap_or(0)
    };
    let deadline = Instant::now() + Duration::from_secs(120);
    while count("SELECT COUNT(*) FROM tasks WHERE state = 4") == 0 {
        assert!(Instant::now() < deadline, "no task finished");
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on our own child's process group.
    unsafe { libc::kill(-(first.0.id() as i32), libc::SIGKILL) };
    first.0.wait().unwrap();
    let done_before = count("SELECT COUNT(*) FROM tasks WHERE state = 4");
    assert!(done_before < 4, "the job ended before the kill");
    let edited = "# resumed\nname = \"again\"\n\n[sleep]\ntasks = 4   # four\nms = 1500\n";
    std::fs::write(&config, edited).unwrap();
    let out = run().output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming job 1"), "{stderr}");
    assert_eq!(count("SELECT COUNT(*) FROM jobs"), 1, "a second job was submitted");
    assert_eq!(count("SELECT state FROM jobs"), 2, "the job is done");
    assert_eq!(count("SELECT COUNT(*) FROM tasks WHERE state = 4"), 4);
    let reruns = "SELECT COUNT(*) FROM attempts WHERE outcome = 'done' GROUP BY task_id \
                  ORDER BY COUNT(*) DESC LIMIT 1";
    assert_eq!(count(reruns), 1, "a finished task ran twice");
}

/// With `HDMI_LOG_FORMAT=json` the coordinator's log events are JSON lines (level, target,
/// message), and a bad `HDMI_LOG` filter is reported once and replaced by the default rather than
/// stopping the process or silencing it.
#[test]
fn log_events_are_json_lines_when_asked_and_a_bad_filter_falls_back_to_the_default() {
    use std::io::{BufRead, BufReader};
    let root = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["coordinator", "--root"])
        .arg(root.path())
        .args(["--grpc", "127.0.0.1:0", "--zenoh"])
        .arg(format!("tcp/127.0.0.1:{}", common::free_port()))
        .env("HDMI_LOG_FORMAT", "json")
        .env("HDMI_LOG", "hdmi=[")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    let mut lines = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !lines.iter().any(|l: &String| l.contains("gRPC on")) {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => lines.push(line),
            Err(e) => panic!("no `gRPC on` line ({e}): {lines:#?}"),
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(lines[0].contains("HDMI_LOG=\"hdmi=[\" is not a log filter"), "{lines:#?}");
    let event: Value = serde_json::from_str(lines.last().unwrap()).unwrap();
    assert_eq!(event["level"], "INFO", "{event}");
    assert_eq!(event["target"], "hdmi_coordinator::server", "{event}");
    assert!(event["fields"]["message"].as_str().unwrap().starts_with("gRPC on http://127.0.0.1:"));
}

/// Issue 25, end to end at toy scale: SAC makes a hopper-medium dataset, HDMI's levels train on
/// its subgoals (the goal level conditioned on return, with no goal), and HDMI, the
/// Decision-Diffuser-style baseline and BC each plan real MuJoCo hopper episodes on a sim actor
/// under the reward protocol; the report sets them beside the dataset's own return and the
/// paper's Table 3 row for hopper-medium.
#[test]
fn hdmi_run_plans_reward_maximizing_hopper_episodes_beside_its_baselines() {
    use hdmi_shared::D4rlDataset;
    use hdmi_shared::body::Body;
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke-hdmi-hopper.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_hdmi"))
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let tasks = dir.path().join("jobs/0001-smoke-hdmi-hopper/tasks");
    let report: Value =
        serde_json::from_slice(&std::fs::read(tasks.join("report/report.json")).unwrap()).unwrap();
    assert_eq!(report["env"], "hopper-medium-v2");
    let refs = Body::Hopper.ref_scores();
    let row = |label: &str| {
        report["scores"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["row"] == label)
            .unwrap_or_else(|| panic!("no row {label}: {}", report["scores"]))
            .clone()
    };
    for (label, slug) in [("HDMI", "hdmi"), ("DD-style", "flat"), ("BC", "bc")] {
        let r = row(label);
        assert_eq!((r["protocol"].as_str(), r["split"].as_str()), (Some("reward"), Some("test")));
        assert_eq!(r["episodes"], 2, "{label}");
        // Each episode is a real hopper episode: at most 1,000 steps, no goal, its score D4RL's
        // normalization of its return.
        let file = tasks.join(format!("evaluate-{slug}-reward-0/episodes.jsonl"));
        let episodes: Vec<Value> = std::fs::read_to_string(&file)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(episodes.len(), 2, "{label}");
        let mut scores = Vec::new();
        let mean_of = |key: &str| {
            episodes.iter().map(|e| e[key].as_f64().unwrap()).sum::<f64>() / episodes.len() as f64
        };
        assert_eq!(r["mean_episode_steps"].as_f64(), Some(mean_of("steps")), "{label}: {r}");
        assert_eq!(r["subgoals_per_episode"].as_f64(), Some(mean_of("subgoals_used")), "{r}");
        for e in &episodes {
            let steps = e["steps"].as_u64().unwrap();
            assert!((1..=1000).contains(&steps), "{label}: {steps} steps");
            assert!(e.get("goal").is_none(), "{label}: {e}");
            let (ret, score) =
                (e["episode_return"].as_f64().unwrap(), e["score"].as_f64().unwrap());
            assert!((score - refs.normalize(ret)).abs() < 1e-9, "{label}: {e}");
            assert_eq!(e["start"].as_array().unwrap().len(), 11, "{label}: a hopper observation");
            scores.push(score);
        }
        let mean = scores.iter().sum::<f64>() / 2.0;
        assert!((r["mean"].as_f64().unwrap() - mean).abs() < 1e-9, "{label}: {r}");
        // Action tracking: the planners' actions aim at planned states one env step on, and the
        // states reached miss them by some distance; BC plans no states.
        let miss = r["next_state_miss"].as_f64();
        match label {
            "BC" => assert_eq!(miss, None, "{r}"),
            _ => assert!(miss.is_some_and(|m| m > 0.0 && m.is_finite()), "{label}: {r}"),
        }
    }
    // The reference row: the dataset's own episodes, normalized as D4RL does.
    let data = D4rlDataset::read_hdf5(&tasks.join("d4rl-medium/hopper-medium-v2.hdf5")).unwrap();
    let own = data.episode_returns(refs).unwrap();
    let dataset_row = row("Dataset (its episodes)");
    assert!((dataset_row["mean"].as_f64().unwrap() - own.normalized.mean).abs() < 1e-9);
    assert_eq!(dataset_row["episodes"].as_u64(), Some(own.episodes as u64));
    // The paper's row for this dataset, quoted with its source.
    let published = &report["published"];
    assert!(published["source"].as_str().unwrap().contains("Table 3"));
    let rows = published["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1, "{published}");
    assert_eq!(rows[0]["hdmi"], serde_json::json!([76.4, 2.6]));
    let md = std::fs::read_to_string(tasks.join("report/report.md")).unwrap();
    assert!(md.contains("| reward | HDMI |") && md.contains("| reward | BC |"), "{md}");
}

/// Two coordinators on one run root would each resume the other's jobs and race for their tasks
/// and artifacts: a second `hdmi run` or `hdmi coordinator` on a root in use is refused, naming
/// the root, before it writes a job, and the first coordinator's job runs on to its end.
#[test]
fn a_run_root_in_use_by_a_coordinator_refuses_a_second_one() {
    let _serial = serial();
    let mut c = Cluster::new(None);
    c.worker("w");
    let job = c.submit("name = \"owner\"\n[sleep]\ntasks = 2\nms = 500\n");
    let config = c.root.join("second.toml");
    std::fs::write(&config, "name = \"second\"\n[sleep]\ntasks = 1\nms = 1\n").unwrap();
    let key = c.agent_key.to_str().unwrap().to_owned();
    let root = c.root.to_str().unwrap().to_owned();
    let runs: [Vec<&str>; 2] = [
        vec!["run", config.to_str().unwrap(), "--root", &root],
        vec!["coordinator", "--root", &root, "--agent-key-file", &key],
    ];
    for args in runs {
        let out = hdmi_command(None).args(&args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} ran beside the coordinator: {stderr}");
        let root = std::fs::canonicalize(&c.root).unwrap();
        assert!(
            stderr.contains("is in use by another coordinator")
                && stderr.contains(&root.display().to_string()),
            "{args:?}: {stderr}"
        );
    }
    let s = c.wait_done(job, Duration::from_secs(60));
    assert_eq!(s["state"], "done", "{s:#}");
    let jobs = c.ok(&["job", "list", "--json"]);
    assert!(!jobs.contains("second"), "the refused run's job reached the journal: {jobs}");
}

/// An embedded coordinator that cannot start (here its dashboard's address is taken) ends
/// `hdmi run` with the coordinator's own reason, not with a client that gave up waiting for it.
#[test]
fn hdmi_run_says_why_its_coordinator_could_not_start() {
    let dir = tempfile::tempdir().unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let config = dir.path().join("sleep.toml");
    std::fs::write(&config, "name = \"blocked\"\n[sleep]\ntasks = 1\nms = 1\n").unwrap();
    let out = hdmi_command(None)
        .args(["run", config.to_str().unwrap(), "--root"])
        .arg(dir.path().join("runs"))
        .args(["--http", &addr])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("could not start") && stderr.contains(&format!("cannot listen on {addr}")),
        "{stderr}"
    );
}
