//! The `hdmi` binary as a user runs it: real processes, real files, MuJoCo's Python bindings as the
//! independent reference (from the venv `ops/setup.sh` makes; `HDMI_PYTHON` names its interpreter).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn hdmi(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hdmi")).args(args).output().expect("the hdmi binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = hdmi(args);
    assert!(out.status.success(), "hdmi {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("utf-8 output")
}

/// Runs a command that must fail and returns its stderr, which must be one line.
fn fails(args: &[&str]) -> String {
    let out = hdmi(args);
    assert!(!out.status.success(), "hdmi {args:?} should fail");
    let err = String::from_utf8(out.stderr).expect("utf-8 stderr");
    assert_eq!(err.trim_end().lines().count(), 1, "hdmi {args:?}: not one line:\n{err}");
    err
}

fn python() -> PathBuf {
    let py = std::env::var_os("HDMI_PYTHON")
        .expect("HDMI_PYTHON is set (run ops/setup.sh; .cargo/config.toml points at its venv)");
    let py = PathBuf::from(py);
    assert!(py.exists(), "{} does not exist: run ops/setup.sh", py.display());
    py
}

fn generate(dir: &Path, env: &str, steps: usize) -> PathBuf {
    let out = dir.join(format!("{env}.hdf5"));
    ok(&[
        "dataset",
        "generate",
        "--env",
        env,
        "--steps",
        &steps.to_string(),
        "--seed",
        "5",
        "--out",
        out.to_str().expect("a UTF-8 temporary path"),
    ]);
    out
}

/// Independent reference: from every row's stored state and action, MuJoCo's Python bindings (on the
/// MJCF `hdmi env xml` prints, with D4RL's exact step sequence) and hdmi's env (`hdmi dataset
/// replay`) reach the same next state to 1e-5, which matches the next stored row; h5py reads every
/// key with D4RL's dtypes.
#[test]
fn generated_datasets_replay_in_mujoco_python() {
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/replay_maze2d.py");
    for env in ["maze2d-umaze", "maze2d-large", "maze2d-medium-2"] {
        let data = generate(dir.path(), env, 20_000);
        let xml = dir.path().join(format!("{env}.xml"));
        std::fs::write(&xml, ok(&["env", "xml", env])).unwrap();
        let list: serde_json::Value =
            serde_json::from_str(&ok(&["env", "list", "--json"])).unwrap();
        let maps = list["maps"].as_array().unwrap();
        let goal = &maps.iter().find(|m| m["name"] == env).unwrap()["goal"];
        let rust = dir.path().join(format!("{env}.replay"));
        let replayed = ok(&[
            "dataset",
            "replay",
            data.to_str().unwrap(),
            "--env",
            env,
            "--rows",
            "20000",
            "--out",
            rust.to_str().unwrap(),
        ]);
        assert!(replayed.contains("replayed 19999 transitions"), "{replayed}");
        let out = Command::new(python())
            .arg(&script)
            .args([
                "--hdf5",
                data.to_str().unwrap(),
                "--xml",
                xml.to_str().unwrap(),
                "--rows",
                "20000",
            ])
            .args(["--rust-replay", rust.to_str().unwrap()])
            .args(["--goal", &goal[0].to_string(), &goal[1].to_string()])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{env}: {stdout}{}", String::from_utf8_lossy(&out.stderr));
        assert!(stdout.contains("replayed 19999 transitions"), "{stdout}");
    }
}

/// Users' real D4RL locomotion files: a file in D4RL's v2 layout written by h5py (metadata
/// strings and policy weights included) is read, checked against its body, and its episode
/// returns match numpy's statistics of the same file; foreign, inconsistent and truncated files
/// are refused, each naming what is wrong.
#[test]
fn d4rl_locomotion_files_from_h5py_are_read_checked_and_summarized() {
    let dir = tempfile::tempdir().unwrap();
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/write_d4rl_locomotion.py");
    let write = |fault: &str| {
        let path = dir.path().join(format!("hopper-{fault}.hdf5"));
        let out = Command::new(python())
            .arg(&script)
            .args(["--body", "hopper", "--rows", "6000", "--fault", fault, "--out"])
            .arg(&path)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let numpy: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (path.to_str().unwrap().to_owned(), numpy)
    };
    let (good, numpy) = write("none");
    let info: serde_json::Value =
        serde_json::from_str(&ok(&["dataset", "info", &good, "--env", "hopper", "--json"]))
            .unwrap();
    assert_eq!(info["body"], "hopper");
    assert_eq!(info["returns"]["episodes"], numpy["episodes"]);
    assert_eq!(info["ends"], numpy["ends"]);
    for scale in ["raw", "normalized"] {
        for stat in ["mean", "std", "min", "p25", "median", "p75", "max"] {
            let (ours, theirs) = (&info["returns"][scale][stat], &numpy[scale][stat]);
            let (ours, theirs) = (ours.as_f64().unwrap(), theirs.as_f64().unwrap());
            assert!(
                (ours - theirs).abs() < 1e-6 * theirs.abs().max(1.0),
                "{scale} {stat}: {ours} vs numpy {theirs}"
            );
        }
    }
    let keys: Vec<_> =
        info["keys"].as_array().unwrap().iter().map(|k| k[0].as_str().unwrap()).collect();
    assert!(
        keys.contains(&"next_observations") && keys.contains(&"infos/action_log_probs"),
        "{keys:?}"
    );
    let text = ok(&["dataset", "info", &good, "--env", "hopper"]);
    assert!(text.contains("hopper episode returns over") && text.contains("normalized"), "{text}");

    let (foreign, _) = write("foreign");
    let e = fails(&["dataset", "info", &foreign, "--env", "hopper"]);
    assert!(e.contains("`observations`") && e.contains("for hopper"), "{e}");
    let (both, _) = write("both-flags");
    let e = fails(&["dataset", "info", &both, "--env", "hopper"]);
    assert!(e.contains("set in both `terminals` and `timeouts`"), "{e}");
    let (no_next, _) = write("no-next");
    let e = fails(&["dataset", "info", &no_next, "--env", "hopper"]);
    assert!(e.contains("missing key `next_observations`"), "{e}");
    let (truncated, _) = write("truncated");
    let e = fails(&["dataset", "info", &truncated, "--env", "hopper"]);
    assert!(e.contains(&truncated), "{e}");
}

#[test]
fn generate_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(dir.path(), "maze2d-medium", 8_000);
    // The resolved settings were written beside the dataset.
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("maze2d-medium.hdf5.json")).unwrap())
            .unwrap();
    assert_eq!(
        (record["env"].as_str(), record["steps"].as_u64(), record["action_noise"].as_f64()),
        (Some("maze2d-medium"), Some(8000), Some(0.5))
    );

    let info: serde_json::Value =
        serde_json::from_str(&ok(&["dataset", "info", data.to_str().unwrap(), "--json"])).unwrap();
    assert_eq!(info["rows"], 8000);
    assert_eq!(info["keys"].as_array().unwrap().len(), 8);
    let episodes = info["episodes"].as_u64().unwrap();
    assert!(episodes > 20, "{info}");
    assert!(info["goal_reach_rate"].as_f64().unwrap() > 0.9, "{info}");
    let text = ok(&[
        "dataset",
        "info",
        data.to_str().unwrap(),
        "--segmentation",
        "diffuser",
        "--env",
        "maze2d-medium",
    ]);
    assert!(text.contains("episodes:") && text.contains("infos/qvel"), "{text}");
}

#[test]
fn env_commands() {
    let list: serde_json::Value = serde_json::from_str(&ok(&["env", "list", "--json"])).unwrap();
    assert_eq!(list["maps"].as_array().unwrap().len(), 20);
    let bodies: Vec<_> = list["locomotion"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| (b["name"].as_str().unwrap(), b["observations"].as_u64(), b["dt"].as_f64()))
        .collect();
    assert_eq!(
        bodies,
        [
            ("halfcheetah", Some(17), Some(0.05)),
            ("hopper", Some(11), Some(0.008)),
            ("walker2d", Some(17), Some(0.008))
        ]
    );
    assert_eq!(list["locomotion"][1]["d4rl"]["min"], -20.272305);
    let hopper: serde_json::Value =
        serde_json::from_str(&ok(&["env", "ref-scores", "hopper", "--episodes", "5", "--json"]))
            .unwrap();
    assert_eq!(
        (hopper[0]["body"].as_str(), hopper[0]["random"]["episodes"].as_u64()),
        (Some("hopper"), Some(5))
    );
    assert_eq!(hopper[0]["d4rl"]["max"], 3234.3);
    let xml = ok(&["env", "xml", "maze2d-umaze"]);
    assert!(
        xml.contains(r#"timestep="0.01""#)
            && xml.contains(r#"gear="100""#)
            && xml.contains("wall_0_0")
    );
    let scores: serde_json::Value = serde_json::from_str(&ok(&[
        "env",
        "ref-scores",
        "maze2d-umaze",
        "--episodes",
        "5",
        "--json",
    ]))
    .unwrap();
    let row = &scores[0];
    assert_eq!(row["random"]["episodes"], 5);
    assert!(
        row["replanning_expert"]["mean"].as_f64().unwrap()
            > row["random"]["mean"].as_f64().unwrap()
    );
    assert_eq!(row["d4rl"]["max"], 161.86);
}

#[test]
fn user_errors_are_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.hdf5");
    let out = out.to_str().unwrap();
    assert!(fails(&["env", "xml", "maze2d-huge"]).contains("unknown map `maze2d-huge`"));
    assert!(
        fails(&["dataset", "generate", "--env", "maze2d-hug", "--out", out])
            .contains("unknown map")
    );
    assert!(
        fails(&["dataset", "generate", "--env", "maze2d-umaze", "--steps", "12x", "--out", out])
            .contains("12x")
    );
    assert!(
        fails(&["dataset", "generate", "--env", "maze2d-umaze", "--steps", "0", "--out", out])
            .contains("0")
    );
    assert!(
        fails(&[
            "dataset",
            "generate",
            "--env",
            "maze2d-umaze",
            "--steps",
            "10",
            "--noise",
            "-1",
            "--out",
            out
        ])
        .contains("action_noise")
    );
    assert!(fails(&["env", "ref-scores", "maze2d-umaze", "--episodes", "many"]).contains("many"));
    let unwritable = fails(&[
        "dataset",
        "generate",
        "--env",
        "maze2d-umaze",
        "--steps",
        "10",
        "--out",
        "/nonexistent-dir/x.hdf5",
    ]);
    assert!(unwritable.contains("cannot write /nonexistent-dir/x.hdf5"), "{unwritable}");
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "not a dataset").unwrap();
    assert!(fails(&["dataset", "info", text.to_str().unwrap()]).contains("is not an HDF5 file"));
    assert!(
        fails(&["dataset", "info", "/nonexistent.hdf5"]).contains("cannot open /nonexistent.hdf5")
    );
    assert!(
        fails(&["dataset", "info", text.to_str().unwrap(), "--segmentation", "diffuser"])
            .contains("--env")
    );
}

/// `hdmi train` writes its resolved config, metrics and checkpoints; `--resume` continues from the
/// newest checkpoint; `hdmi sample` returns plans that start and end where asked.
#[test]
fn train_resume_and_sample() {
    let dir = tempfile::tempdir().unwrap();
    let data = generate(dir.path(), "maze2d-umaze", 6_000);
    let run = dir.path().join("run");
    let config = |steps: u32| {
        format!(
            "[run]\nout = \"{}\"\nthreads = 1\n[data]\npath = \"{}\"\nhorizon = 8\n[model]\nwidth = 32\ndepth = 1\nmlp_dim = 64\ninverse_dynamics_hidden = 32\n[diffusion]\nsteps = 20\n[train]\nsteps = {steps}\nbatch_size = 4\nlog_every = 5\ncheckpoint_every = 10\n",
            run.display(),
            data.display()
        )
    };
    let cfg = dir.path().join("train.toml");
    std::fs::write(&cfg, config(20)).unwrap();
    let out = ok(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(out.contains("step-000000020"), "{out}");
    let resolved: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(resolved["train"]["steps"], 20);
    assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().count(), 4);

    std::fs::write(&cfg, config(30)).unwrap();
    let out = ok(&["train", "--config", cfg.to_str().unwrap(), "--resume", run.to_str().unwrap()]);
    assert!(out.contains("step-000000030"), "{out}");
    assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().count(), 6);

    let plans: serde_json::Value = serde_json::from_str(&ok(&[
        "sample",
        "--checkpoint",
        run.to_str().unwrap(),
        "--start",
        "3,1,0,0",
        "--goal",
        "1,1",
        "--samples",
        "2",
        "--json",
    ]))
    .unwrap();
    assert_eq!(plans["step"], 30);
    let plans = plans["plans"].as_array().unwrap();
    assert_eq!(plans.len(), 2);
    for p in plans {
        let p = p.as_array().unwrap();
        assert_eq!(p.len(), 8);
        let (first, last) = (&p[0], &p[7]);
        let close =
            |v: &serde_json::Value, i: usize, x: f64| (v[i].as_f64().unwrap() - x).abs() < 1e-3;
        assert!(close(first, 0, 3.0) && close(first, 1, 1.0), "{first}");
        assert!(close(last, 0, 1.0) && close(last, 1, 1.0) && close(last, 2, 0.0), "{last}");
    }
    // Bad input: a config field out of range, a start of the wrong size, a missing checkpoint.
    std::fs::write(&cfg, config(30).replace("batch_size = 4", "batch_size = 0")).unwrap();
    assert!(fails(&["train", "--config", cfg.to_str().unwrap()]).contains("train.batch_size"));
    assert!(
        fails(&[
            "sample",
            "--checkpoint",
            run.to_str().unwrap(),
            "--start",
            "3,1",
            "--goal",
            "1,1"
        ])
        .contains("start")
    );
    assert!(
        fails(&[
            "sample",
            "--checkpoint",
            dir.path().to_str().unwrap(),
            "--start",
            "3,1,0,0",
            "--goal",
            "1,1"
        ])
        .contains("neither a checkpoint")
    );
}

/// BFS shortest path, in cells (4-connected, one unit per move), between the cells of two
/// maze positions.
fn bfs_cells(maze: &hdmi_sim::maps::Maze, a: [f32; 2], b: [f32; 2]) -> Option<u32> {
    let cell = |p: [f32; 2]| (p[0].round() as i64, p[1].round() as i64);
    let (from, to) = (cell(a), cell(b));
    let mut dist = std::collections::HashMap::from([(from, 0u32)]);
    let mut queue = std::collections::VecDeque::from([from]);
    while let Some(c) = queue.pop_front() {
        if c == to {
            return Some(dist[&c]);
        }
        for (dr, dc) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
            let n = (c.0 + dr, c.1 + dc);
            if maze.grid.get(n.0, n.1).is_free() && !dist.contains_key(&n) {
                dist.insert(n, dist[&c] + 1);
                queue.push_back(n);
            }
        }
    }
    None
}

#[test]
fn umaze_subgoals_stay_in_free_space_and_follow_short_paths() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let data = generate(dir.path(), "maze2d-umaze", 150_000);
    let out = dir.path().join("hierarchy");
    let config = dir.path().join("extract.toml");
    std::fs::write(
        &config,
        format!(
            r#"
[run]
out = "{}"
seed = 0
threads = 2
[data]
path = "{}"
stride = 5
goal_dims = 2
[cluster]
target_size = 400
[critic]
hidden = 128
[critic_train]
steps = 2500
critic_lr = 1e-3
actor_lr = 1e-3
log_every = 500
[search]
buffer_size = 250
"#,
            out.display(),
            data.display()
        ),
    )
    .expect("config written");
    let summary = ok(&["subgoals", "extract", "--config", config.to_str().expect("utf-8")]);
    assert!(summary.contains("time per stage:") && summary.contains("clusters"), "{summary}");
    assert!(out.join("config.json").exists() && out.join("critic/metrics.jsonl").exists());

    let sha = hdmi_workers::train::data::file_sha256(&data).expect("dataset readable");
    let (arrays, manifest) =
        hdmi_workers::hierarchy::store::read(&out, Some(&sha)).expect("a valid dataset");
    let maze = hdmi_sim::maps::Maze::by_name("maze2d-umaze").expect("umaze");
    let s = arrays.state_dim;
    let mut ratios = Vec::new();
    for g in 0..arrays.goals() {
        let len = arrays.goal_lengths[g] as usize;
        let seq: Vec<[f32; 2]> =
            arrays.goal_sequence(g)[..len * s].chunks(s).map(|r| [r[0], r[1]]).collect();
        for p in &seq {
            let cell = (p[0].round() as i64, p[1].round() as i64);
            assert!(maze.grid.get(cell.0, cell.1).is_free(), "sequence {g}: {p:?} is in a wall");
        }
        let (first, last) = (seq[0], seq[len - 1]);
        let shortest = bfs_cells(&maze, first, last).expect("free cells are connected") as f32;
        if shortest < 1.0 {
            continue; // both endpoints in one cell: nothing to plan
        }
        let path: f32 = seq.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum();
        ratios.push(path / shortest);
        assert!(
            path <= 1.25 * shortest,
            "sequence {g}: subgoal path {path:.2} vs shortest {shortest:.2} ({seq:?})"
        );
    }
    assert!(!ratios.is_empty(), "no cluster had endpoints far enough apart to check");
    ratios.sort_by(f32::total_cmp);
    eprintln!("subgoal path / BFS path: {ratios:?}");
    assert_eq!(manifest.clusters.len(), arrays.goals());
    assert!(arrays.segment_count() > 0 && arrays.segment_len == 20);

    // The PNG of a cluster.
    let png = ok(&["subgoals", "show", out.to_str().expect("utf-8"), "--sequence", "0"]);
    assert!(Path::new(png.trim()).exists(), "{png}");

    // A dataset file that is not the one extracted from.
    let other = generate(dir.path(), "maze2d-open", 2_000);
    let other_sha = hdmi_workers::train::data::file_sha256(&other).expect("readable");
    let err = hdmi_workers::hierarchy::store::read(&out, Some(&other_sha)).unwrap_err();
    assert!(err.to_string().contains("extracted from a dataset with sha256"), "{err}");
    // Nothing to cluster.
    let empty = dir.path().join("empty.toml");
    let text = std::fs::read_to_string(&config).expect("readable");
    std::fs::write(
        &empty,
        text.replace("target_size = 400", "target_size = 400\nmin_episode_len = 100000"),
    )
    .expect("writable");
    let err = fails(&["subgoals", "extract", "--config", empty.to_str().expect("utf-8")]);
    assert!(err.contains("no episode of at least 100000 rows"), "{err}");
    // A corrupted arrays file.
    let arrays_file = out.join(hdmi_workers::hierarchy::store::ARRAYS_FILE);
    let mut bytes = std::fs::read(&arrays_file).expect("readable");
    let n = bytes.len() - 1;
    bytes[n] ^= 0xff;
    std::fs::write(&arrays_file, bytes).expect("writable");
    let err = fails(&["subgoals", "show", out.to_str().expect("utf-8")]);
    assert!(err.contains("hierarchy.safetensors has sha256"), "{err}");
}

#[test]
fn launch_writes_a_slurm_script_and_kubernetes_jobs_for_the_coordinator() {
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("hdmi.sbatch");
    ok(&[
        "launch",
        "slurm",
        "--coordinator",
        "tls/10.1.2.3:7447",
        "--zenoh-ca",
        "/shared/certs/ca.pem",
        "--zenoh-user",
        "agent",
        "--zenoh-password-file",
        "/shared/certs/password",
        "--agent-key-file",
        "/shared/certs/agent.key",
        "--workers",
        "3",
        "--sim-actors",
        "1",
        "--threads",
        "8",
        "--partition",
        "gpu",
        "--gpus-per-worker",
        "1",
        "--out",
        script.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(&script).unwrap();
    for want in [
        "#SBATCH --ntasks=4",
        "--coordinator tls/10.1.2.3:7447",
        "--zenoh-ca /shared/certs/ca.pem --zenoh-user agent --zenoh-password-file /shared/certs/password --agent-key-file /shared/certs/agent.key",
    ] {
        assert!(text.contains(want), "missing {want:?} in {text}");
    }
    assert!(Command::new("bash").arg("-n").arg(&script).status().unwrap().success());
    let k8s = dir.path().join("k8s");
    let out = ok(&[
        "launch",
        "kubernetes",
        "--coordinator",
        "tcp/hdmi-coordinator:7447",
        "--zenoh-user",
        "agent",
        "--zenoh-password-file",
        "/etc/hdmi/zenoh/password",
        "--agent-key-file",
        "/etc/hdmi/zenoh/agent.key",
        "--zenoh-secret",
        "hdmi-zenoh",
        "--image",
        "hdmi:0.1",
        "--workers",
        "2",
        "--out-dir",
        k8s.to_str().unwrap(),
    ]);
    assert_eq!(out.lines().count(), 2, "{out}");
    let workers: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(k8s.join("hdmi-workers.yaml")).unwrap())
            .unwrap();
    assert_eq!(workers["spec"]["parallelism"], 2);
    assert_eq!(workers["spec"]["template"]["spec"]["containers"][0]["image"], "hdmi:0.1");
    let pod = &workers["spec"]["template"]["spec"];
    assert_eq!(pod["volumes"][1]["secret"]["secretName"], "hdmi-zenoh", "{pod:#}");
    let args = pod["containers"][0]["args"].to_string();
    assert!(args.contains(r#""--zenoh-password-file","/etc/hdmi/zenoh/password""#), "{args}");
    assert!(args.contains(r#""--agent-key-file","/etc/hdmi/zenoh/agent.key""#), "{args}");
    // Without the agent key, cluster agents are not launched (they would be refused).
    let err = fails(&[
        "launch",
        "slurm",
        "--coordinator",
        "tls/10.1.2.3:7447",
        "--zenoh-ca",
        "/shared/certs/ca.pem",
        "--out",
        script.to_str().unwrap(),
    ]);
    assert!(err.contains("--agent-key-file"), "{err}");
    let err = fails(&[
        "launch",
        "slurm",
        "--coordinator",
        "udp/1.2.3.4:5",
        "--out",
        script.to_str().unwrap(),
    ]);
    assert!(err.contains("invalid endpoint `udp/1.2.3.4:5`"), "{err}");
    // Agents on plain TCP with no log-in are refused, and TLS needs the CA.
    let out = script.to_str().unwrap();
    let err = fails(&["launch", "slurm", "--coordinator", "tcp/1.2.3.4:5", "--out", out]);
    assert!(err.contains("--insecure") && err.contains("--zenoh-user"), "{err}");
    let err = fails(&["launch", "slurm", "--coordinator", "tls/1.2.3.4:5", "--out", out]);
    assert!(err.contains("--zenoh-ca"), "{err}");
    ok(&["launch", "slurm", "--coordinator", "tcp/1.2.3.4:5", "--insecure", "--out", out]);
    // A header field with a newline would add a directive of its own: refused, nothing written.
    std::fs::remove_file(&script).unwrap();
    let base = ["launch", "slurm", "--coordinator", "tcp/1.2.3.4:5", "--insecure", "--out", out];
    let err = fails(&[&base[..], &["--job-name", "x\n#SBATCH --uid=0"]].concat());
    assert!(err.contains("--job-name") && err.contains("'\\n'"), "{err}");
    assert!(!script.exists(), "a refused script was written");
}
