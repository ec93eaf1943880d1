//! `hdmi launch slurm --submit` on a real single-node Slurm (Debian's slurm-wlm and munge, which
//! the test command installs; `ops/slurm/single-node.sh` starts munged, slurmctld and slurmd with
//! every file in a temporary folder): the worker and sim actor it launches connect to a real
//! coordinator and run a job to its end.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed run

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

mod common;

use common::*;

/// The single-node Slurm, stopped (and its jobs with it) when dropped.
struct Slurm {
    dir: PathBuf,
    conf: String,
}

impl Slurm {
    /// Starts it, or `None` when Slurm is not installed here (the only reason to skip).
    fn start(dir: &Path) -> Option<Self> {
        let out = Command::new(script()).arg("start").arg(dir).output().unwrap();
        if out.status.code() == Some(3) {
            eprintln!("skipped: {}", String::from_utf8_lossy(&out.stderr).trim());
            return None;
        }
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let conf = String::from_utf8(out.stdout).unwrap().trim().to_owned();
        Some(Self { dir: dir.to_owned(), conf })
    }

    fn command(&self, program: &str) -> Command {
        let mut cmd = Command::new(program);
        cmd.env("SLURM_CONF", &self.conf);
        cmd
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        let _ = self.command("scancel").args(["--user", "root"]).status();
        std::thread::sleep(Duration::from_secs(1));
        let _ = Command::new(script()).arg("stop").arg(&self.dir).status();
    }
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("ops/slurm/single-node.sh")
}

#[test]
fn agents_launched_through_slurm_connect_and_run_a_job() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let Some(slurm) = Slurm::start(&dir.path().join("slurm")) else { return };
    let c = Cluster::new(None);
    // A log folder that does not exist yet: Slurm would not create it.
    let logs = dir.path().join("slurm-logs").join("agents");
    let script = dir.path().join("hdmi.sbatch");
    let launched = slurm
        .command(env!("CARGO_BIN_EXE_hdmi"))
        // Plain TCP on this host (--insecure), with the run's agent key.
        .args(["launch", "slurm", "--coordinator", &c.zenoh_listen, "--insecure"])
        .arg("--agent-key-file")
        .arg(&c.agent_key)
        .args(["--workers", "1", "--sim-actors", "1", "--threads", "1", "--time", "00:15:00"])
        .args(["--job-name", "hdmi-test", "--program", env!("CARGO_BIN_EXE_hdmi")])
        .arg("--log-dir")
        .arg(&logs)
        .arg("--out")
        .arg(&script)
        .arg("--submit")
        .output()
        .unwrap();
    assert!(launched.status.success(), "{}", String::from_utf8_lossy(&launched.stderr));

    let job = c.submit(&format!("name = \"slurm\"\n{DATASET}{}", train_section(60, 30)));
    let s = c.wait_done(job, Duration::from_secs(300));
    for t in s["tasks"].as_array().unwrap() {
        let worker = t["worker"].as_str().unwrap();
        assert!(worker.starts_with("slurm-"), "{} ran on {worker}", t["name"]);
    }
    let dataset = Cluster::task(&s, "dataset")["worker"].as_str().unwrap().to_owned();
    assert!(dataset.contains("-sim-"), "{dataset}");
    // Slurm wrote the job's output file into the folder the launcher created.
    let files: Vec<_> = std::fs::read_dir(&logs).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(files.iter().any(|f| f.to_string_lossy().starts_with("hdmi-test-")), "{files:?}");
}
