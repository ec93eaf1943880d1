//! Sweeps through a real coordinator and workers (separate processes), submitted and inspected
//! with `hdmi sweep`: trials share upstream tasks through the cache, ASHA stops trials (on
//! scripted curves, and on evaluation scores reported during training), bad sweep files are
//! refused naming the field, a coordinator killed mid-sweep resumes it, and PBT clones.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed run

mod common;

use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

fn write(c: &Cluster, name: &str, text: &str) -> String {
    let path = c.root.join(name);
    std::fs::create_dir_all(&c.root).unwrap();
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

fn sweep_status(c: &Cluster, id: &str) -> Value {
    serde_json::from_str(&c.ok(&["sweep", "status", id, "--json"])).unwrap()
}

fn wait_sweep(c: &Cluster, id: &str, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let s = sweep_status(c, id);
        if s["state"] != "running" {
            return s;
        }
        assert!(Instant::now() < deadline, "sweep {id} still running: {s:#}{}", c.logs());
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// (name, executed, cached) counts of done tasks by name over every job.
fn task_runs(c: &Cluster, name: &str) -> (i64, i64) {
    let db = c.journal();
    let count = |cached: i64| -> i64 {
        db.query_row(
            "SELECT COUNT(*) FROM tasks WHERE name = ?1 AND state = 4 AND cached = ?2",
            rusqlite::params![name, cached],
            |r| r.get(0),
        )
        .unwrap()
    };
    (count(0), count(1))
}

#[test]
fn a_small_sweep_of_the_tiny_maze_job_completes_and_shares_its_upstream_tasks() {
    let _one = serial();
    let mut c = Cluster::new(None);
    c.worker("w0");
    c.worker("w1");
    c.sim_actor("sim0");
    let base = std::fs::canonicalize("configs/smoke-umaze.toml").unwrap();
    // The objective is a validation row, so the base gains a validation split.
    let file = write(
        &c,
        "sweep.toml",
        &format!(
            "[sweep]\nname = \"goal-lr\"\nbase = \"{}\"\nmax_concurrent = 2\n\
             [sweep.objective]\nmetric = \"HDMI/single_task\"\n[sweep.search]\nalgorithm = \"grid\"\n\
             [params]\n\"hdmi.goal.train.adam.lr\" = {{ grid = [1e-4, 3e-4, 1e-3, 3e-3] }}\n\
             [base.evaluate.validation]\nepisodes = 2\n",
            base.display()
        ),
    );
    let out = c.api(&["sweep", "submit", &file, "--watch"]);
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stderr), c.logs());
    let stdout = String::from_utf8(out.stdout).unwrap();
    let id = stdout.lines().next().unwrap().trim().to_owned();
    assert!(stdout.contains("4/4 trials"), "{stdout}");
    let s = sweep_status(&c, &id);
    assert_eq!(s["state"], "done", "{s:#}");
    let trials = s["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 4);
    let mut lrs: Vec<f64> = trials
        .iter()
        .map(|t| {
            assert_eq!(t["state"], "done", "{t:#}");
            assert!(t["value"].as_f64().is_some_and(f64::is_finite), "{t:#}");
            t["params"]["hdmi.goal.train.adam.lr"].as_f64().unwrap()
        })
        .collect();
    lrs.sort_by(f64::total_cmp);
    assert_eq!(lrs, [1e-4, 3e-4, 1e-3, 3e-3]);
    // Ranked best first.
    let values: Vec<f64> = trials.iter().map(|t| t["value"].as_f64().unwrap()).collect();
    assert!(values.windows(2).all(|w| w[0] >= w[1]), "{values:?}");
    // The trials differ only in the goal diffuser: everything upstream of it ran once.
    for shared in
        ["dataset", "cluster", "critic", "assemble", "train", "train-trajectory", "train-inverse"]
    {
        assert_eq!(task_runs(&c, shared), (1, 3), "{shared}: (run, from the cache)");
    }
    for own in ["train-goal", "evaluate-hdmi-single-0", "report"] {
        assert_eq!(task_runs(&c, own), (4, 0), "{own}: one run per trial");
    }
    let cached = s["cached_tasks"].as_u64().unwrap();
    assert!(cached >= 7 * 3, "cache saved {cached} task runs");
    let best: Value = serde_json::from_str(&c.ok(&["sweep", "best", &id, "--json"])).unwrap();
    assert_eq!(best["value"], trials[0]["value"]);
    // The report keeps no checkpoint: the best trial's are its trainers' last ones, kept.
    let job = best["jobs"][0].as_i64().unwrap();
    let checkpoints: Vec<&str> =
        best["checkpoints"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    for trainer in ["train-goal", "train-trajectory", "train-inverse"] {
        let out = task_out(&c, job, trainer);
        assert!(
            checkpoints
                .iter()
                .any(|c| c.starts_with(&out)
                    && std::path::Path::new(c).join("manifest.json").is_file()),
            "no kept checkpoint of {trainer} ({out}) in {checkpoints:?}"
        );
    }
}

/// The output folder of task `name` of job `job`.
fn task_out(c: &Cluster, job: i64, name: &str) -> String {
    c.journal()
        .query_row(
            "SELECT out FROM tasks WHERE job_id = ?1 AND name = ?2",
            rusqlite::params![job, name],
            |r| r.get(0),
        )
        .unwrap()
}

/// A sleep job whose task reports `value` rising to `sleep.value` over its steps.
const SLEEP_BASE: &str =
    "[base]\nname = \"t\"\n[base.sleep]\ntasks = 1\nms = 900\nsteps = 9\nvalue = 0.0\n";

#[test]
fn asha_stops_weak_trials_and_bad_sweep_files_are_refused_naming_the_field() {
    let _one = serial();
    let mut c = Cluster::new(None);
    c.worker("w0");
    c.worker("w1");
    // Best first: the first trial sets a high bar at the rungs, the weaker ones that follow fall
    // outside the top third.
    let file = write(
        &c,
        "asha.toml",
        &format!(
            "[sweep]\nname = \"asha\"\nmax_concurrent = 2\n[sweep.objective]\ntask = \"sleep-0\"\n\
             metric = \"value\"\n[sweep.search]\nalgorithm = \"grid\"\n[sweep.scheduler]\n\
             algorithm = \"asha\"\ngrace_period = 1\nreduction_factor = 3\nmax_t = 9\n\
             [params]\n\"sleep.value\" = {{ grid = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2] }}\n{SLEEP_BASE}"
        ),
    );
    let id = c.ok(&["sweep", "submit", &file]).trim().to_owned();
    let s = wait_sweep(&c, &id, Duration::from_secs(120));
    assert_eq!(s["state"], "done", "{s:#}");
    let trials = s["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 8);
    assert_eq!(trials[0]["params"]["sleep.value"], 0.9, "best first: {s:#}");
    assert_eq!(trials[0]["state"], "done");
    assert!((trials[0]["value"].as_f64().unwrap() - 0.9).abs() < 1e-9);
    let stopped: Vec<&Value> = trials.iter().filter(|t| t["state"] == "stopped").collect();
    assert!(stopped.len() >= 4, "ASHA stopped only {}: {s:#}", stopped.len());
    let db = c.journal();
    for t in &stopped {
        let v = t["value"].as_f64().unwrap();
        let full = t["params"]["sleep.value"].as_f64().unwrap();
        assert!(v < full, "a stopped trial reported only part of its curve: {t:#}");
        // Its job was cancelled, not left running.
        let job = t["jobs"][0].as_u64().unwrap();
        let state: i64 = db
            .query_row("SELECT state FROM jobs WHERE id = ?1", [job as i64], |r| r.get(0))
            .unwrap();
        assert_eq!(state, 4, "job {job} of a stopped trial is cancelled");
    }

    // Bad files: each refused with the field at fault, and nothing is journaled.
    let bad = |name: &str, sweep: &str, params: &str| -> String {
        let f = write(
            &c,
            name,
            &format!(
                "[sweep]\nname = \"bad\"\n{sweep}[sweep.objective]\ntask = \"sleep-0\"\nmetric = \"value\"\n\
                 [params]\n{params}{SLEEP_BASE}"
            ),
        );
        let out = c.api(&["sweep", "submit", &f]);
        assert!(!out.status.success(), "{name} was accepted");
        String::from_utf8(out.stderr).unwrap()
    };
    let e = bad("unknown.toml", "num_trials = 2\n", "\"sleep.valu\" = { uniform = [0.0, 1.0] }\n");
    assert!(e.contains("params.\"sleep.valu\"") && e.contains("valu"), "{e}");
    let e = bad("empty.toml", "num_trials = 2\n", "");
    assert!(e.contains("`params`") && e.contains("empty"), "{e}");
    let e = bad("budget.toml", "num_trials = -3\n", "\"sleep.value\" = { uniform = [0.0, 1.0] }\n");
    assert!(e.contains("sweep.num_trials") && e.contains("-3"), "{e}");
    let e =
        bad("range.toml", "num_trials = 2\n", "\"sleep.value\" = { log_uniform = [0.0, 1.0] }\n");
    assert!(e.contains("params.\"sleep.value\"") && e.contains("0 < low"), "{e}");
    // PBT clones the objective task's checkpoints: a sleep task has none, and one job per trial.
    let pbt = "num_trials = 2\n[sweep.scheduler]\nalgorithm = \"pbt\"\ninterval = 3\n";
    let e = bad("pbt-kind.toml", pbt, "\"sleep.value\" = { uniform = [0.0, 1.0] }\n");
    assert!(e.contains("sweep.objective.task") && e.contains("`sleep`"), "{e}");
    let seeds = format!("seeds = 2\nseed_paths = [\"sleep.steps\"]\n{pbt}");
    let e = bad("pbt-seeds.toml", &seeds, "\"sleep.value\" = { uniform = [0.0, 1.0] }\n");
    assert!(e.contains("sweep.seeds") && e.contains("one seed"), "{e}");
    let sweeps: i64 = db.query_row("SELECT COUNT(*) FROM sweeps", [], |r| r.get(0)).unwrap();
    assert_eq!(sweeps, 1, "refused sweeps are not journaled");
}

#[test]
fn a_coordinator_killed_mid_sweep_resumes_it_without_losing_or_repeating_a_trial() {
    let _one = serial();
    let mut c = Cluster::new(None);
    c.worker("w0");
    c.worker("w1");
    let file = write(
        &c,
        "tpe.toml",
        &format!(
            "[sweep]\nname = \"tpe\"\nnum_trials = 8\nmax_concurrent = 2\n[sweep.objective]\n\
             task = \"sleep-0\"\nmetric = \"value\"\n[sweep.search]\nalgorithm = \"tpe\"\nstartup = 3\n\
             [params]\n\"sleep.value\" = {{ uniform = [0.0, 1.0] }}\n\"sleep.ms\" = {{ int = [600, 900] }}\n\
             {SLEEP_BASE}"
        ),
    );
    let id = c.ok(&["sweep", "submit", &file]).trim().to_owned();
    // Kill the coordinator once some trials have settled and others run.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let s = sweep_status(&c, &id);
        let settled =
            s["trials"].as_array().unwrap().iter().filter(|t| t["state"] == "done").count();
        if settled >= 3 {
            break;
        }
        assert!(Instant::now() < deadline, "{s:#}{}", c.logs());
        std::thread::sleep(Duration::from_millis(100));
    }
    c.coordinator.as_mut().unwrap().kill9();
    let before: Vec<(i64, String)> = {
        let db = c.journal();
        let mut st = db.prepare("SELECT idx, point FROM trials ORDER BY idx").unwrap();
        st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).unwrap().map(Result::unwrap).collect()
    };
    c.start_coordinator();
    let s = wait_sweep(&c, &id, Duration::from_secs(120));
    assert_eq!(s["state"], "done", "{s:#}");
    let db = c.journal();
    let after: Vec<(i64, String, String, i64)> = {
        let mut st = db.prepare("SELECT idx, point, jobs, state FROM trials ORDER BY idx").unwrap();
        st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))
            .unwrap()
            .map(Result::unwrap)
            .collect()
    };
    assert_eq!(after.iter().map(|t| t.0).collect::<Vec<_>>(), (0..8).collect::<Vec<i64>>());
    // Trials proposed before the kill kept their points.
    for (idx, point) in &before {
        assert_eq!(&after[*idx as usize].1, point, "trial {idx} changed its point");
    }
    // Every trial done, with exactly one job, and no job name twice: nothing rerun.
    for t in &after {
        assert_eq!(t.3, 2, "trial {} state", t.0);
        let jobs: Vec<u64> = serde_json::from_str(&t.2).unwrap();
        assert_eq!(jobs.len(), 1, "trial {}: {jobs:?}", t.0);
    }
    let repeated: i64 = db
        .query_row(
            "SELECT COUNT(*) FROM (SELECT name FROM jobs GROUP BY name HAVING COUNT(*) > 1)",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(repeated, 0, "a trial's job was submitted twice");
    let sleeps_run = task_runs(&c, "sleep-0").0;
    assert_eq!(sleeps_run, 8, "each trial's task ran once");
}

#[test]
fn pbt_continues_a_lagging_trial_from_the_leaders_checkpoint() {
    let _one = serial();
    let mut c = Cluster::new(None);
    c.worker("w0");
    c.worker("w1");
    c.sim_actor("sim0");
    // Two trials of a tiny flat-diffuser job, one with a learning rate too small to learn: at
    // every 100 steps the worse one (by its latest training loss) takes the better one's latest
    // checkpoint and a perturbed point.
    let file = write(
        &c,
        "pbt.toml",
        &format!(
            "[sweep]\nname = \"pbt\"\nmax_concurrent = 2\n\
             [sweep.objective]\ntask = \"train\"\nmetric = \"loss\"\nmode = \"min\"\n\
             [sweep.search]\nalgorithm = \"grid\"\n\
             [sweep.scheduler]\nalgorithm = \"pbt\"\ninterval = 100\nquantile = 0.5\nresample_prob = 0.0\n\
             [params]\n\"train.train.adam.lr\" = {{ grid = [1e-7, 2e-3] }}\n\
             [base]\nname = \"t\"\n{}{}",
            DATASET.replace("[dataset]", "[base.dataset]"),
            train_section(600, 50).replace("[train", "[base.train")
        ),
    );
    let out = c.api(&["sweep", "submit", &file]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let id = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    let s = wait_sweep(&c, &id, Duration::from_secs(600));
    assert_eq!(s["state"], "done", "{s:#}{}", c.logs());

    let db = c.journal();
    let exploits: Vec<(i64, i64, i64, i64, i64, i64)> = db
        .prepare("SELECT trial, step, source, source_task, source_step, job FROM exploits ORDER BY rowid")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert!(!exploits.is_empty(), "no exploit step{}", c.logs());
    let (trial, step, source, _, _, _) = exploits[0];
    assert_eq!((trial, source), (0, 1), "the lagging trial (lr 1e-7) exploits the other first");
    assert!(step >= 100, "{exploits:?}");
    // The trial's last exploit (earlier ones' jobs were cancelled by the next): its trainer
    // started from the source's checkpoint, not from scratch, and ran to the end.
    let &(_, _, _, source_task, source_step, job) =
        exploits.iter().rev().find(|e| e.0 == 0).unwrap();
    assert!(source_step >= 50, "{exploits:?}");
    let (task_id, summary): (i64, String) = db
        .query_row(
            "SELECT id, summary FROM tasks WHERE job_id = ?1 AND name = 'train'",
            [job],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    let summary: Value = serde_json::from_str(&summary).unwrap();
    assert_eq!(summary["warm_started_from"]["task"], source_task, "{summary:#}");
    assert_eq!(summary["warm_started_from"]["step"], source_step, "{summary:#}");
    assert_eq!(summary["step"], 600, "{summary:#}");
    let first_step: i64 = db
        .query_row(
            "SELECT MIN(step) FROM metrics WHERE task_id = ?1 AND name = 'loss'",
            [task_id],
            |r| r.get(0),
        )
        .unwrap();
    // Its first reading is the cloned weights' own (or later, when an identical earlier exploit
    // job, cancelled, had trained the same run part of the way and this one resumed it).
    assert!(first_step >= source_step, "it reported from step {first_step}, before its start");
    // The trial now carries its last explored point (the source's, perturbed: with resampling
    // off, the grid value moves to a neighbour), its lineage of jobs, and a value.
    let trials = s["trials"].as_array().unwrap();
    let t0 = trials.iter().find(|t| t["index"] == 0).unwrap();
    let last_point: String = db
        .query_row(
            "SELECT point FROM exploits WHERE trial = 0 ORDER BY rowid DESC LIMIT 1",
            [],
            |r| r.get(0),
        )
        .unwrap();
    let last_point: Value = serde_json::from_str(&last_point).unwrap();
    assert_eq!(t0["params"], last_point, "{t0:#}");
    assert_eq!(t0["state"], "done", "{t0:#}");
    assert!(t0["value"].as_f64().is_some_and(f64::is_finite), "{t0:#}");
    let jobs: Vec<i64> = serde_json::from_str(
        &db.query_row("SELECT jobs FROM trials WHERE idx = 0", [], |r| r.get::<_, String>(0))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(jobs.last(), Some(&job), "{jobs:?}");
    assert_eq!(jobs.len(), 1 + exploits.iter().filter(|e| e.0 == 0).count(), "{jobs:?}");

    // The best trial's best checkpoint is kept: the last checkpoint at or before its lowest loss.
    let best: Value = serde_json::from_str(&c.ok(&["sweep", "best", &id, "--json"])).unwrap();
    let job = best["jobs"].as_array().unwrap().last().unwrap().as_i64().unwrap();
    let out = task_out(&c, job, "train");
    let checkpoints = best["checkpoints"].as_array().unwrap();
    assert_eq!(checkpoints.len(), 1, "{best:#}");
    let dir = std::path::Path::new(checkpoints[0].as_str().unwrap());
    assert!(
        dir.starts_with(&out),
        "{} is not the best job's train checkpoint ({out})",
        dir.display()
    );
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let best_step: i64 = db
        .query_row(
            "SELECT m.step FROM metrics m JOIN tasks t ON t.id = m.task_id
             WHERE t.job_id = ?1 AND t.name = 'train' AND m.name = 'loss' ORDER BY m.value LIMIT 1",
            [job],
            |r| r.get(0),
        )
        .unwrap();
    let first: i64 = db
        .query_row(
            "SELECT MIN(c.step) FROM checkpoints c JOIN tasks t ON t.id = c.task_id
             WHERE t.job_id = ?1 AND t.name = 'train'",
            [job],
            |r| r.get(0),
        )
        .unwrap();
    let step = manifest["step"].as_i64().unwrap();
    if best_step >= first {
        // Checkpoints every 50 steps: the one just before the best loss.
        assert!(
            step <= best_step && best_step - step < 50,
            "checkpoint {step}, best at {best_step}"
        );
    } else {
        assert_eq!(step, first, "the best loss came before any checkpoint: the first is kept");
    }
}

/// (step, value) of metric `name` of task `task` of job `job`, in step order.
fn metric_rows(db: &rusqlite::Connection, job: i64, task: &str, name: &str) -> Vec<(i64, f64)> {
    db.prepare(
        "SELECT m.step, m.value FROM metrics m JOIN tasks t ON t.id = m.task_id
         WHERE t.job_id = ?1 AND t.name = ?2 AND m.name = ?3 ORDER BY m.rowid",
    )
    .unwrap()
    .query_map(rusqlite::params![job, task, name], |r| Ok((r.get(0)?, r.get(1)?)))
    .unwrap()
    .map(Result::unwrap)
    .collect()
}

#[test]
fn trials_report_evaluation_scores_during_training_and_asha_reads_them() {
    let _one = serial();
    let mut c = Cluster::new(None);
    c.worker("w0");
    c.worker("w1");
    c.sim_actor("sim0");
    // A tiny flat-diffuser job whose `progress-flat` task follows the trainer and scores its
    // checkpoints every 100 steps; ASHA's rungs are on those steps. One trial at a time, so
    // that a trial's trainer and its follower each have a worker.
    let file = write(
        &c,
        "progress.toml",
        &format!(
            "[sweep]\nname = \"progress\"\nmax_concurrent = 1\n\
             [sweep.objective]\ntask = \"progress-flat\"\nmetric = \"score\"\nmode = \"max\"\n\
             [sweep.search]\nalgorithm = \"grid\"\n\
             [sweep.scheduler]\nalgorithm = \"asha\"\ngrace_period = 100\nreduction_factor = 2\nmax_t = 600\n\
             [params]\n\"train.train.adam.lr\" = {{ grid = [2e-3, 1e-4] }}\n\
             [base]\nname = \"t\"\n{}{}\
             [base.evaluate]\nepisodes = 2\nreference_episodes = 2\n\
             [base.evaluate.progress]\nevery = 100\nepisodes = 2\n\
             [base.evaluate.flat_planner.plan.sampler]\nmethod = {{ kind = \"ddim\", steps = 5, eta = 0.0 }}\n",
            DATASET.replace("[dataset]", "[base.dataset]"),
            train_section(600, 50).replace("[train", "[base.train")
        ),
    );
    let out = c.api(&["sweep", "submit", &file]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let id = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    let s = wait_sweep(&c, &id, Duration::from_secs(600));
    assert_eq!(s["state"], "done", "{s:#}{}", c.logs());
    let db = c.journal();
    let trials = s["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 2);
    for t in trials {
        let job = t["jobs"][0].as_i64().unwrap();
        let scores = metric_rows(&db, job, "progress-flat", "score");
        assert!(!scores.is_empty(), "trial {t:#} reported no score{}", c.logs());
        assert!(scores.windows(2).all(|w| w[0].0 < w[1].0), "steps go forward: {scores:?}");
        // Every score is of a checkpoint the trainer announced, read while it trained.
        let checkpoints: Vec<i64> = db
            .prepare(
                "SELECT c.step FROM checkpoints c JOIN tasks t ON t.id = c.task_id
                 WHERE t.job_id = ?1 AND t.name = 'train'",
            )
            .unwrap()
            .query_map([job], |r| r.get(0))
            .unwrap()
            .map(Result::unwrap)
            .collect();
        for (step, _) in &scores {
            assert!(checkpoints.contains(step), "score at step {step}, no checkpoint there");
        }
        // The trial's value is its latest score (ASHA's input at each rung).
        let value = t["value"].as_f64().unwrap();
        assert!((value - scores.last().unwrap().1).abs() < 1e-9, "{t:#} vs {scores:?}");
        if t["state"] == "done" {
            // It ran to the end: intermediate scores, then the final checkpoint's.
            assert!(scores.len() >= 2, "{scores:?}");
            assert_eq!(scores.last().unwrap().0, 600, "{scores:?}");
            let started = |name: &str| -> f64 {
                db.query_row(
                    "SELECT MIN(a.started) FROM attempts a JOIN tasks t ON t.id = a.task_id
                     WHERE t.job_id = ?1 AND t.name = ?2",
                    rusqlite::params![job, name],
                    |r| r.get(0),
                )
                .unwrap()
            };
            let train_ended: f64 = db
                .query_row(
                    "SELECT MAX(a.ended) FROM attempts a JOIN tasks t ON t.id = a.task_id
                     WHERE t.job_id = ?1 AND t.name = 'train'",
                    [job],
                    |r| r.get(0),
                )
                .unwrap();
            assert!(started("progress-flat") < train_ended, "the follower started after training");
            assert!(started("evaluate-flat-single-0") >= train_ended, "a plain evaluation waits");
            let report = std::path::Path::new(&task_out(&c, job, "report")).join("report.md");
            let md = std::fs::read_to_string(&report).unwrap();
            assert!(md.contains("## Score during training: Flat diffuser"), "{md}");
            assert!(md.contains("| 600 |"), "{md}");
        } else {
            assert_eq!(t["state"], "stopped", "{t:#}");
        }
    }
}
