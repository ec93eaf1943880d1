//! `hdmi launch slurm | kubernetes`: agents started by a cluster's own engine.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use hdmi_coordinator::launcher::{AgentFleet, AgentSecurity, KubernetesOptions, SlurmOptions};
use hdmi_shared::transport::Endpoint;

use super::roles::ZenohClientSecurity;

/// `hdmi launch ...`: start agents on a cluster.
#[derive(Subcommand)]
pub enum LaunchCommand {
    /// Write an sbatch script that starts workers and sim actors with srun (`--submit` runs sbatch).
    Slurm {
        #[command(flatten)]
        fleet: FleetArgs,
        /// `--job-name`.
        #[arg(long, default_value = "hdmi")]
        job_name: String,
        /// `--partition`.
        #[arg(long)]
        partition: Option<String>,
        /// `--time`.
        #[arg(long, default_value = "24:00:00")]
        time: String,
        /// GPUs per worker.
        #[arg(long, default_value_t = 0)]
        gpus_per_worker: u32,
        /// The hdmi binary on the nodes.
        #[arg(long, default_value = "hdmi")]
        program: String,
        /// Folder for Slurm's output files.
        #[arg(long, default_value = "logs")]
        log_dir: String,
        /// Where to write the script.
        #[arg(long, default_value = "ops/slurm/hdmi.sbatch")]
        out: PathBuf,
        /// Submit it with sbatch.
        #[arg(long)]
        submit: bool,
    },
    /// Write Kubernetes Job manifests for workers and sim actors.
    Kubernetes {
        #[command(flatten)]
        fleet: FleetArgs,
        /// Name prefix.
        #[arg(long, default_value = "hdmi")]
        name: String,
        /// Namespace.
        #[arg(long, default_value = "default")]
        namespace: String,
        /// Container image with the hdmi binary.
        #[arg(long)]
        image: String,
        /// GPUs per worker pod.
        #[arg(long, default_value_t = 0)]
        gpus_per_worker: u32,
        /// Memory per pod.
        #[arg(long, default_value = "8Gi")]
        memory: String,
        /// A Secret (the agents' CA certificate, password file) mounted read-only at
        /// /etc/hdmi/zenoh in every pod: point --zenoh-ca and --zenoh-password-file into it.
        #[arg(long)]
        zenoh_secret: Option<String>,
        /// Folder for the manifests.
        #[arg(long, default_value = "ops/kubernetes")]
        out_dir: PathBuf,
    },
}

/// Agents to start.
#[derive(Args)]
pub struct FleetArgs {
    /// The coordinator's zenoh endpoint as the nodes see it.
    #[arg(long)]
    coordinator: String,
    /// Worker processes.
    #[arg(long, default_value_t = 2)]
    workers: u32,
    /// Sim-actor processes.
    #[arg(long, default_value_t = 1)]
    sim_actors: u32,
    /// Tasks per worker.
    #[arg(long, default_value_t = 1)]
    worker_slots: u32,
    /// Threads per agent.
    #[arg(long, default_value_t = 4)]
    threads: u32,
    /// How agents authenticate to the coordinator: paths as the nodes see them.
    #[command(flatten)]
    security: ZenohClientSecurity,
    /// The run's agent key, as the nodes see it (the coordinator's --agent-key-file; `hdmi
    /// certs` makes one).
    #[arg(long)]
    agent_key_file: Option<PathBuf>,
    /// Launch agents that reach the coordinator over plain TCP with no user and password, or
    /// without an agent key (refused otherwise).
    #[arg(long)]
    insecure: bool,
}

impl FleetArgs {
    fn fleet(&self) -> Result<AgentFleet> {
        let ep = Endpoint::parse(&self.coordinator)?;
        let fleet = AgentFleet {
            coordinator: ep.to_string(),
            workers: self.workers,
            sim_actors: self.sim_actors,
            worker_slots: self.worker_slots,
            threads: self.threads,
            security: AgentSecurity {
                agent_key_file: self.agent_key_file.as_ref().map(|p| p.display().to_string()),
                ..self.security.agent_args()
            },
        };
        if ep.is_tls() && self.security.zenoh_ca.is_none() {
            bail!("--coordinator {ep} is TLS: give the agents the CA certificate (--zenoh-ca)");
        }
        if !self.insecure && !ep.is_tls() && self.security.zenoh_user.is_none() {
            bail!(
                "cluster agents must reach the coordinator over TLS (a tls/ --coordinator) or log in \
                 (--zenoh-user, --zenoh-password-file); --insecure launches them without either"
            );
        }
        if !self.insecure && self.agent_key_file.is_none() {
            bail!(
                "cluster agents register with the run's agent key: give its path as the nodes \
                 see it (--agent-key-file; `hdmi certs` makes one); --insecure launches them \
                 without one"
            );
        }
        Ok(fleet)
    }
}

/// `hdmi launch ...`.
pub fn launch(cmd: LaunchCommand) -> Result<()> {
    match cmd {
        LaunchCommand::Slurm {
            fleet,
            job_name,
            partition,
            time,
            gpus_per_worker,
            program,
            log_dir,
            out,
            submit,
        } => {
            let options =
                SlurmOptions { job_name, partition, time, gpus_per_worker, program, log_dir };
            options.validate().map_err(anyhow::Error::msg)?;
            let script = hdmi_coordinator::launcher::slurm_script(&fleet.fleet()?, &options);
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("cannot create {}", dir.display()))?;
            }
            hdmi_shared::fs::write_atomic(&out, script.as_bytes())
                .with_context(|| format!("cannot write {}", out.display()))?;
            println!("{}", out.display());
            if submit {
                // Slurm does not create the --output folder: a job whose folder is missing dies
                // at once, with no output file to say why.
                std::fs::create_dir_all(&options.log_dir)
                    .with_context(|| format!("cannot create the log folder {}", options.log_dir))?;
                let status = std::process::Command::new("sbatch")
                    .arg(&out)
                    .status()
                    .context("cannot run sbatch (is Slurm installed here?)")?;
                if !status.success() {
                    bail!("sbatch {} failed: {status}", out.display());
                }
            }
        }
        LaunchCommand::Kubernetes {
            fleet,
            name,
            namespace,
            image,
            gpus_per_worker,
            memory,
            zenoh_secret,
            out_dir,
        } => {
            let files = hdmi_coordinator::launcher::kubernetes_manifests(
                &fleet.fleet()?,
                &KubernetesOptions {
                    name,
                    namespace,
                    image,
                    gpus_per_worker,
                    memory,
                    zenoh_secret,
                },
            );
            std::fs::create_dir_all(&out_dir)
                .with_context(|| format!("cannot create {}", out_dir.display()))?;
            for (file, text) in files {
                let path = out_dir.join(file);
                hdmi_shared::fs::write_atomic(&path, text.as_bytes())
                    .with_context(|| format!("cannot write {}", path.display()))?;
                println!("{}", path.display());
            }
        }
    }
    Ok(())
}
