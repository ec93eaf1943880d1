//! Starting agents. The coordinator never logs into machines: agents are started by
//!
//! - [`LocalLauncher`]: child processes of this machine (the laptop default behind `hdmi run`),
//!   supervised: one that dies is started again, up to a bound;
//! - [`slurm_script`]: an `sbatch` script whose `srun` steps start workers and sim actors on the
//!   allocation (`hdmi launch slurm` writes it, `--submit` hands it to `sbatch`);
//! - [`kubernetes_manifests`]: Kubernetes Jobs for workers and sim actors (written as JSON, which
//!   is also YAML, so `kubectl apply -f` takes the files as they are).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::json;

/// Which agents to start and how to reach the coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentFleet {
    /// The coordinator's zenoh endpoint as the agents see it (`tcp/HOST:PORT`).
    pub coordinator: String,
    /// Worker processes.
    pub workers: u32,
    /// Sim-actor processes.
    pub sim_actors: u32,
    /// Tasks each worker runs at once.
    pub worker_slots: u32,
    /// Threads each agent uses (libtorch, rayon).
    pub threads: u32,
    /// How the agents authenticate to the coordinator.
    #[serde(default)]
    pub security: AgentSecurity,
}

/// Where agents find their zenoh credentials: paths as the agents' nodes see them (a shared
/// filesystem under Slurm, a mounted Secret under Kubernetes).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AgentSecurity {
    /// The CA certificate that signed the coordinator's (`tls/` endpoints).
    pub zenoh_ca: Option<String>,
    /// The user agents log in as.
    pub zenoh_user: Option<String>,
    /// The file holding its password.
    pub zenoh_password_file: Option<String>,
    /// The run's agent key file.
    pub agent_key_file: Option<String>,
}

impl AgentFleet {
    /// The arguments that start one agent (`role` is `worker` or `sim-actor`), after the program.
    pub fn agent_args(&self, role: &str, id: &str) -> Vec<String> {
        let mut args = vec![role.to_owned(), "--coordinator".into(), self.coordinator.clone()];
        args.extend(["--id".to_owned(), id.to_owned()]);
        if role == "worker" {
            args.extend(["--slots".to_owned(), self.worker_slots.to_string()]);
        }
        args.extend(["--threads".to_owned(), self.threads.to_string()]);
        let s = &self.security;
        for (flag, value) in [
            ("--zenoh-ca", &s.zenoh_ca),
            ("--zenoh-user", &s.zenoh_user),
            ("--zenoh-password-file", &s.zenoh_password_file),
            ("--agent-key-file", &s.agent_key_file),
        ] {
            if let Some(v) = value {
                args.extend([flag.to_owned(), v.clone()]);
            }
        }
        args
    }
}

/// Local child processes of `program` (the `hdmi` binary), restarted when they die.
pub struct LocalLauncher {
    program: PathBuf,
    fleet: AgentFleet,
    log_dir: PathBuf,
    children: Vec<(String, Vec<String>, Child)>,
    restarts: u32,
    max_restarts: u32,
}

impl LocalLauncher {
    /// Starts the fleet; agents' stderr goes to `log_dir/<agent>.log`.
    pub fn start(program: PathBuf, fleet: AgentFleet, log_dir: PathBuf) -> std::io::Result<Self> {
        std::fs::create_dir_all(&log_dir)?;
        let mut l =
            Self { program, fleet, log_dir, children: Vec::new(), restarts: 0, max_restarts: 10 };
        let f = l.fleet.clone();
        for i in 0..f.workers {
            let id = format!("local-worker-{i}");
            l.spawn(id.clone(), f.agent_args("worker", &id))?;
        }
        for i in 0..f.sim_actors {
            let id = format!("local-sim-{i}");
            l.spawn(id.clone(), f.agent_args("sim-actor", &id))?;
        }
        Ok(l)
    }

    fn spawn(&mut self, id: String, args: Vec<String>) -> std::io::Result<()> {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_dir.join(format!("{id}.log")))?;
        let child = Command::new(&self.program)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()?;
        self.children.push((id, args, child));
        Ok(())
    }

    /// Restarts agents that exited; returns the ids restarted.
    pub fn supervise(&mut self) -> std::io::Result<Vec<String>> {
        let mut dead = Vec::new();
        for (i, (_, _, child)) in self.children.iter_mut().enumerate() {
            if child.try_wait()?.is_some() {
                dead.push(i);
            }
        }
        let mut restarted = Vec::new();
        for i in dead.into_iter().rev() {
            let (id, args, _) = self.children.remove(i);
            if self.restarts < self.max_restarts {
                self.restarts += 1;
                self.spawn(id.clone(), args)?;
                restarted.push(id);
            }
        }
        Ok(restarted)
    }

    /// Stops every agent: SIGTERM, then SIGKILL after `grace`.
    pub fn stop(&mut self, grace: Duration) {
        for (_, _, child) in &self.children {
            // SAFETY: kill(2) on our own child's pid touches no memory.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        }
        let deadline = Instant::now() + grace;
        for (_, _, child) in &mut self.children {
            while Instant::now() < deadline {
                if matches!(child.try_wait(), Ok(Some(_))) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
        self.children.clear();
    }
}

impl Drop for LocalLauncher {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(2));
    }
}

/// Slurm resources of a cluster launch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlurmOptions {
    /// `--job-name`.
    pub job_name: String,
    /// `--partition`, if any.
    pub partition: Option<String>,
    /// `--time` (`HH:MM:SS`).
    pub time: String,
    /// GPUs per worker (`--gpus-per-task`), 0 for none.
    pub gpus_per_worker: u32,
    /// The `hdmi` binary on the cluster's nodes.
    pub program: String,
    /// Where Slurm writes the steps' output (`%x-%j`).
    pub log_dir: String,
}

impl SlurmOptions {
    /// Checks the fields that become `#SBATCH` header lines: a newline or other control
    /// character would end the line and add a directive (or a command) of its own, and a space
    /// ends the value where sbatch reads it. Errors name the option and the problem.
    pub fn validate(&self) -> Result<(), String> {
        let name_like = |c: char| c.is_ascii_alphanumeric() || "._-".contains(c);
        header_field("--job-name", &self.job_name, name_like, "letters, digits, '.', '_' and '-'")?;
        if let Some(p) = &self.partition {
            let allowed = |c: char| name_like(c) || c == ',';
            header_field("--partition", p, allowed, "letters, digits, '.', '_', '-' and ','")?;
        }
        let time = |c: char| c.is_ascii_digit() || ":-".contains(c);
        header_field("--time", &self.time, time, "digits, ':' and '-'")?;
        let path = |c: char| !c.is_control() && !c.is_whitespace();
        header_field("--log-dir", &self.log_dir, path, "no spaces or control characters")
    }
}

/// `value` of the header `option` if non-empty and made only of `allowed` characters (`what`
/// says which, for the error).
fn header_field(
    option: &str,
    value: &str,
    allowed: impl Fn(char) -> bool,
    what: &str,
) -> Result<(), String> {
    if value.is_empty() {
        return Err(format!("{option} is empty"));
    }
    match value.chars().find(|&c| !allowed(c)) {
        Some(c) => Err(format!("{option} {value:?} holds {c:?}: it may hold {what}")),
        None => Ok(()),
    }
}

/// The `sbatch` script: one allocation, one `srun` step for the workers and one for the sim
/// actors, each starting its agents with `--id` from the Slurm task id. The options must pass
/// [`SlurmOptions::validate`].
pub fn slurm_script(fleet: &AgentFleet, o: &SlurmOptions) -> String {
    let tasks = fleet.workers + fleet.sim_actors;
    let mut s = String::from("#!/bin/bash\n");
    s += &format!("#SBATCH --job-name={}\n", o.job_name);
    if let Some(p) = &o.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    s += &format!("#SBATCH --ntasks={tasks}\n");
    s += &format!("#SBATCH --cpus-per-task={}\n", fleet.threads);
    s += &format!("#SBATCH --time={}\n", o.time);
    s += &format!("#SBATCH --output={}/%x-%j.out\n", o.log_dir);
    s += "# Generated by `hdmi launch slurm`: workers and sim actors dial the coordinator over zenoh.\n";
    s += "set -euo pipefail\n";
    s += &format!("export OMP_NUM_THREADS={}\n", fleet.threads);
    let gpus = if o.gpus_per_worker > 0 {
        format!(" --gpus-per-task={}", o.gpus_per_worker)
    } else {
        String::new()
    };
    // Each step's inner shell expands the Slurm ids; every other word is quoted for it.
    let command = |role: &str, tag: &str| {
        let id = format!("slurm-$SLURM_JOB_ID-{tag}-$SLURM_PROCID");
        let words: Vec<String> = std::iter::once(o.program.clone())
            .chain(fleet.agent_args(role, &id))
            .map(|w| if w == id { format!("\"{w}\"") } else { double_quoted(&w) })
            .collect();
        words.join(" ")
    };
    s += &format!(
        "srun --exclusive --ntasks={w} --cpus-per-task={t}{gpus} bash -c '{cmd}' &\n",
        w = fleet.workers,
        t = fleet.threads,
        cmd = command("worker", "worker"),
    );
    if fleet.sim_actors > 0 {
        s += &format!(
            "srun --exclusive --ntasks={n} --cpus-per-task={t} bash -c '{cmd}' &\n",
            n = fleet.sim_actors,
            t = fleet.threads,
            cmd = command("sim-actor", "sim"),
        );
    }
    s += "wait\n";
    s
}

/// `w` for a shell inside single quotes: as it is when plain, else double-quoted with `"`, `\`,
/// `$` and backquotes escaped; a single quote (which would end the outer quotes) becomes `'\''`.
fn double_quoted(w: &str) -> String {
    let plain = |c: char| c.is_ascii_alphanumeric() || "/._:-=@,+%".contains(c);
    if !w.is_empty() && w.chars().all(plain) {
        return w.to_owned();
    }
    let mut out = String::from("\"");
    for c in w.chars() {
        match c {
            '"' | '\\' | '$' | '`' => {
                out.push('\\');
                out.push(c);
            }
            '\'' => out.push_str("'\\''"),
            _ => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Kubernetes options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KubernetesOptions {
    /// Name prefix of the Jobs.
    pub name: String,
    /// Namespace.
    pub namespace: String,
    /// Container image holding the `hdmi` binary.
    pub image: String,
    /// GPUs per worker pod (`nvidia.com/gpu`), 0 for none.
    pub gpus_per_worker: u32,
    /// Memory request per pod (`4Gi`).
    pub memory: String,
    /// A Secret mounted read-only at [`ZENOH_SECRET_DIR`] in every pod (the agents' CA
    /// certificate, password file and agent key), if any.
    #[serde(default)]
    pub zenoh_secret: Option<String>,
}

/// Where [`KubernetesOptions::zenoh_secret`] is mounted.
pub const ZENOH_SECRET_DIR: &str = "/etc/hdmi/zenoh";

/// Two Job manifests (workers, sim actors) as (file name, JSON text).
pub fn kubernetes_manifests(fleet: &AgentFleet, o: &KubernetesOptions) -> Vec<(String, String)> {
    let job = |role: &str, count: u32, gpus: u32| {
        let mut limits = json!({ "cpu": fleet.threads.to_string(), "memory": o.memory });
        if gpus > 0 {
            limits["nvidia.com/gpu"] = json!(gpus.to_string());
        }
        // Each pod is one agent, named after itself.
        let args = fleet.agent_args(role, "$(POD_NAME)");
        let mut mounts = vec![json!({ "name": "dshm", "mountPath": "/dev/shm" })];
        let mut volumes = vec![json!({ "name": "dshm", "emptyDir": { "medium": "Memory" } })];
        if let Some(secret) = &o.zenoh_secret {
            mounts
                .push(json!({ "name": "zenoh", "mountPath": ZENOH_SECRET_DIR, "readOnly": true }));
            volumes.push(json!({ "name": "zenoh", "secret": { "secretName": secret } }));
        }
        json!({
            "apiVersion": "batch/v1",
            "kind": "Job",
            "metadata": {
                "name": format!("{}-{role}", o.name),
                "namespace": o.namespace,
                "labels": { "app.kubernetes.io/name": "hdmi", "app.kubernetes.io/component": role }
            },
            "spec": {
                "parallelism": count,
                "completions": count,
                "completionMode": "Indexed",
                "backoffLimit": 6,
                "template": {
                    "metadata": { "labels": { "app.kubernetes.io/name": "hdmi", "app.kubernetes.io/component": role } },
                    "spec": {
                        "restartPolicy": "OnFailure",
                        "containers": [{
                            "name": role,
                            "image": o.image,
                            "command": ["hdmi"],
                            "args": args,
                            "env": [
                                { "name": "OMP_NUM_THREADS", "value": fleet.threads.to_string() },
                                { "name": "POD_NAME", "valueFrom": { "fieldRef": { "fieldPath": "metadata.name" } } }
                            ],
                            "resources": { "requests": limits.clone(), "limits": limits },
                            "volumeMounts": mounts
                        }],
                        "volumes": volumes
                    }
                }
            }
        })
    };
    let mut out = vec![(
        format!("{}-workers.yaml", o.name),
        serde_json::to_string_pretty(&job("worker", fleet.workers, o.gpus_per_worker))
            .unwrap_or_default(),
    )];
    if fleet.sim_actors > 0 {
        out.push((
            format!("{}-sim-actors.yaml", o.name),
            serde_json::to_string_pretty(&job("sim-actor", fleet.sim_actors, 0))
                .unwrap_or_default(),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fleet() -> AgentFleet {
        AgentFleet {
            coordinator: "tcp/10.0.0.5:7447".into(),
            workers: 4,
            sim_actors: 2,
            worker_slots: 1,
            threads: 8,
            security: AgentSecurity {
                zenoh_ca: Some("/shared/hdmi certs/ca.pem".into()),
                zenoh_user: Some("agent".into()),
                zenoh_password_file: Some("/shared/it's $HOME/password".into()),
                agent_key_file: Some("/shared/hdmi certs/agent.key".into()),
            },
        }
    }

    #[test]
    fn the_slurm_script_starts_every_agent_and_parses_as_bash() {
        let o = SlurmOptions {
            job_name: "hdmi-umaze".into(),
            partition: Some("gpu".into()),
            time: "04:00:00".into(),
            gpus_per_worker: 1,
            program: "/opt/hdmi/bin/hdmi".into(),
            log_dir: "/scratch/logs".into(),
        };
        let s = slurm_script(&fleet(), &o);
        for want in [
            "#SBATCH --job-name=hdmi-umaze",
            "#SBATCH --partition=gpu",
            "#SBATCH --ntasks=6",
            "#SBATCH --cpus-per-task=8",
            "#SBATCH --time=04:00:00",
            "srun --exclusive --ntasks=4 --cpus-per-task=8 --gpus-per-task=1",
            "/opt/hdmi/bin/hdmi worker --coordinator tcp/10.0.0.5:7447",
            "srun --exclusive --ntasks=2 --cpus-per-task=8 bash -c '/opt/hdmi/bin/hdmi sim-actor",
            "\nwait\n",
        ] {
            assert!(s.contains(want), "missing {want:?} in\n{s}");
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("job.sbatch");
        std::fs::write(&p, &s).unwrap();
        let ok = Command::new("bash").arg("-n").arg(&p).status().unwrap();
        assert!(ok.success(), "bash -n rejects the script");

        // Run it with a stand-in `srun` (one task per step, Slurm's variables set) and a
        // stand-in program that records its arguments: every word arrives intact.
        let bin = dir.path().join("bin");
        std::fs::create_dir_all(&bin).unwrap();
        let script = |name: &str, text: &str| {
            use std::os::unix::fs::PermissionsExt;
            let f = bin.join(name);
            std::fs::write(&f, text).unwrap();
            std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o755)).unwrap();
        };
        script(
            "srun",
            "#!/bin/bash\nwhile [[ $1 == --* ]]; do shift; done\nSLURM_JOB_ID=77 SLURM_PROCID=3 \"$@\"\n",
        );
        script("hdmi", "#!/bin/bash\nprintf '%s\\n' \"$@\" > \"$ARGS_DIR/$1\"\n");
        let o = SlurmOptions { program: bin.join("hdmi").display().to_string(), ..o };
        std::fs::write(&p, slurm_script(&fleet(), &o)).unwrap();
        let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
        let out = Command::new("bash")
            .arg(&p)
            .env("PATH", path)
            .env("ARGS_DIR", dir.path())
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let args = |role: &str| std::fs::read_to_string(dir.path().join(role)).unwrap();
        let worker = args("worker");
        assert_eq!(
            worker.lines().collect::<Vec<_>>(),
            [
                "worker",
                "--coordinator",
                "tcp/10.0.0.5:7447",
                "--id",
                "slurm-77-worker-3",
                "--slots",
                "1",
                "--threads",
                "8",
                "--zenoh-ca",
                "/shared/hdmi certs/ca.pem",
                "--zenoh-user",
                "agent",
                "--zenoh-password-file",
                "/shared/it's $HOME/password",
                "--agent-key-file",
                "/shared/hdmi certs/agent.key",
            ]
        );
        assert!(args("sim-actor").contains("--id\nslurm-77-sim-3\n"), "{}", args("sim-actor"));
    }

    #[test]
    fn slurm_header_fields_cannot_add_lines_of_their_own() {
        let ok = SlurmOptions {
            job_name: "hdmi-umaze".into(),
            partition: Some("gpu,cpu".into()),
            time: "1-04:00:00".into(),
            gpus_per_worker: 0,
            program: "/opt/hdmi/bin/hdmi".into(),
            log_dir: "/scratch/logs".into(),
        };
        assert_eq!(ok.validate(), Ok(()));
        let injected = "x\n#SBATCH --uid=0";
        for (o, option) in [
            (SlurmOptions { job_name: injected.into(), ..ok.clone() }, "--job-name"),
            (SlurmOptions { partition: Some(injected.into()), ..ok.clone() }, "--partition"),
            (SlurmOptions { time: "04:00:00\nrm".into(), ..ok.clone() }, "--time"),
            (SlurmOptions { log_dir: "/logs\nsrun evil".into(), ..ok.clone() }, "--log-dir"),
            (SlurmOptions { log_dir: "/my logs".into(), ..ok.clone() }, "--log-dir"),
            (SlurmOptions { job_name: String::new(), ..ok.clone() }, "--job-name"),
        ] {
            let e = o.validate().unwrap_err();
            assert!(e.starts_with(option), "{option}: {e}");
        }
    }

    #[test]
    fn kubernetes_jobs_name_the_coordinator_and_resources() {
        let o = KubernetesOptions {
            name: "hdmi-umaze".into(),
            namespace: "research".into(),
            image: "registry.example/hdmi:0.1".into(),
            gpus_per_worker: 1,
            memory: "8Gi".into(),
            zenoh_secret: Some("hdmi-zenoh".into()),
        };
        let files = kubernetes_manifests(&fleet(), &o);
        assert_eq!(files.len(), 2);
        let w: serde_json::Value = serde_json::from_str(&files[0].1).unwrap();
        assert_eq!(w["kind"], "Job");
        assert_eq!(w["metadata"]["namespace"], "research");
        assert_eq!(w["spec"]["parallelism"], 4);
        let c = &w["spec"]["template"]["spec"]["containers"][0];
        assert_eq!(c["args"][0], "worker");
        assert_eq!(c["args"][2], "tcp/10.0.0.5:7447");
        assert_eq!(c["resources"]["limits"]["nvidia.com/gpu"], "1");
        assert_eq!(c["resources"]["limits"]["cpu"], "8");
        let args: Vec<&str> =
            c["args"].as_array().unwrap().iter().map(|a| a.as_str().unwrap()).collect();
        for pair in [
            ["--id", "$(POD_NAME)"],
            ["--zenoh-user", "agent"],
            ["--zenoh-ca", "/shared/hdmi certs/ca.pem"],
        ] {
            assert!(args.windows(2).any(|w| w == pair), "missing {pair:?} in {args:?}");
        }
        let pod = &w["spec"]["template"]["spec"];
        assert_eq!(pod["volumes"][1]["secret"]["secretName"], "hdmi-zenoh");
        assert_eq!(c["volumeMounts"][1]["mountPath"], ZENOH_SECRET_DIR);
        assert_eq!(c["volumeMounts"][1]["readOnly"], true);
        let s: serde_json::Value = serde_json::from_str(&files[1].1).unwrap();
        assert_eq!(s["spec"]["completions"], 2);
        assert!(
            s["spec"]["template"]["spec"]["containers"][0]["resources"]["limits"]
                .get("nvidia.com/gpu")
                .is_none()
        );
    }
}
