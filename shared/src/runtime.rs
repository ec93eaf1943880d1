//! The control protocol between the coordinator and its agents (workers and sim actors), carried
//! by the [`Bus`](crate::transport::Bus) as JSON:
//!
//! | topic | who serves | request → reply |
//! |---|---|---|
//! | [`REGISTER`] | coordinator | [`Registration`] → [`Registered`] |
//! | [`NEXT`] | coordinator | [`NextRequest`] → `Option<`[`Assignment`]`>` (a long poll) |
//! | [`REPORT`] | coordinator | [`Report`] → [`ReportAck`], sent after the journal write |
//! | [`CHECKPOINT`] | coordinator | task id (`u64`) → `Option<`[`CheckpointLocation`]`>` |
//! | [`AGENTS`] | coordinator | `()` → the live agents, `Vec<`[`LiveAgent`]`>` |
//! | [`HEARTBEAT`] | coordinator | [`Heartbeat`] → [`HeartbeatAck`], every [`HEARTBEAT_EVERY`] |
//! | `hdmi/files/<agent>` | each agent | a file of its task folders ([`crate::exchange`]) |
//! | `hdmi/alive/<agent>` | agent's liveliness token | vanishes when the agent dies |
//!
//! Agents pull work: a free slot asks [`NEXT`]; the coordinator answers with a task whose kind the
//! agent runs, or with nothing after `wait_ms`.
//!
//! An agent is alive while it is heard from: its sealed requests (a heartbeat at least every
//! [`HEARTBEAT_EVERY`]), which nobody without its session can forge or replay. Its liveliness
//! token only hurries the news of its death: anyone on the bus may declare a token under its
//! name, so a token never keeps an agent alive.
//!
//! Every request to a `hdmi/coord/*` service travels sealed ([`crate::auth::Sealed`]): a
//! registration signed with the run's agent key, every later request with the session it made,
//! [`CHECKPOINT`] also with the API token (`hdmi checkpoint fetch`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::transport::{HostId, Topic};

/// Agents register here.
pub const REGISTER: &str = "hdmi/coord/register";
/// Agents ask for work here.
pub const NEXT: &str = "hdmi/coord/next";
/// Agents report task events here.
pub const REPORT: &str = "hdmi/coord/report";
/// Consumers ask where a task's latest checkpoint is here.
pub const CHECKPOINT: &str = "hdmi/coord/checkpoint";
/// Tasks ask which agents are alive here (an evaluation task looks for sim actors).
pub const AGENTS: &str = "hdmi/coord/agents";
/// Parent of the agents' liveliness tokens.
pub const ALIVE: &str = "hdmi/alive";
/// Agents say that they are alive here.
pub const HEARTBEAT: &str = "hdmi/coord/heartbeat";
/// How often an agent sends its [`Heartbeat`].
pub const HEARTBEAT_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// A topic constant as a [`Topic`].
pub fn topic(name: &str) -> Topic {
    Topic::new(name).unwrap_or_else(|e| unreachable!("protocol topic {name}: {e}"))
}

/// Which role an agent plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// `hdmi worker`: models, training, graph search.
    Worker,
    /// `hdmi sim-actor`: MuJoCo environments, datasets, rollouts.
    SimActor,
}

impl Role {
    /// The role's name on the command line and in the API.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Worker => "worker",
            Self::SimActor => "sim-actor",
        }
    }
}

/// What an agent tells the coordinator about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentInfo {
    /// Unique agent id (`<hostname>-<pid>` unless given).
    pub id: String,
    /// Its role.
    pub role: Role,
    /// Host identity: equal ids share shared memory.
    pub host: HostId,
    /// Human-readable host name.
    pub hostname: String,
    /// CPU cores.
    pub cores: u32,
    /// Compute devices (`cpu`, `cuda:0`…).
    pub devices: Vec<String>,
    /// Free memory at registration, bytes.
    pub free_memory_bytes: u64,
    /// Task kinds it runs.
    pub kinds: Vec<String>,
    /// Tasks it runs at once.
    pub slots: u32,
}

impl AgentInfo {
    /// Checks the strings that reach logs, terminals and the dashboard: the id and every kind are
    /// names (letters, digits and `._:@-`, at most 128 characters), the host name and devices
    /// printable (no control characters, which could rewrite a terminal), at most 255. Errors name
    /// the field.
    pub fn validate(&self) -> Result<(), String> {
        let name = |c: char| c.is_ascii_alphanumeric() || "._:@-".contains(c);
        let printable = |c: char| !c.is_control();
        let mut fields = vec![("id", self.id.as_str(), 128, &name as &dyn Fn(char) -> bool)];
        fields.push(("hostname", &self.hostname, 255, &printable));
        fields.extend(
            self.kinds.iter().map(|k| ("kinds", k.as_str(), 128, &name as &dyn Fn(char) -> bool)),
        );
        fields.extend(
            self.devices
                .iter()
                .map(|d| ("devices", d.as_str(), 255, &printable as &dyn Fn(char) -> bool)),
        );
        for (field, value, max, allowed) in fields {
            if value.is_empty() && field != "hostname" {
                return Err(format!("agent {field}: empty"));
            }
            if value.chars().count() > max {
                return Err(format!("agent {field}: longer than {max} characters"));
            }
            if let Some(c) = value.chars().find(|&c| !allowed(c)) {
                return Err(format!("agent {field} {:?}: {c:?} is not allowed", value));
            }
        }
        Ok(())
    }

    /// Describes this process.
    pub fn current(id: Option<String>, role: Role, kinds: Vec<String>, slots: u32) -> Self {
        let hostname = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|s| s.trim().to_owned())
            .unwrap_or_else(|_| "localhost".into());
        let id =
            id.unwrap_or_else(|| format!("{}-{}-{}", role.as_str(), hostname, std::process::id()));
        let cores = std::thread::available_parallelism().map(|n| n.get() as u32).unwrap_or(1);
        Self {
            id,
            role,
            host: HostId::current(),
            hostname,
            cores,
            devices: vec!["cpu".into()],
            free_memory_bytes: free_memory_bytes(),
            kinds,
            slots: slots.max(1),
        }
    }
}

/// `MemAvailable` from /proc/meminfo, bytes (0 if unknown).
pub fn free_memory_bytes() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|kb| kb.parse::<u64>().ok()))
        })
        .map(|kb| kb * 1024)
        .unwrap_or(0)
}

/// What an agent registers with: who it is, and the task attempts it is running now (none when
/// it has just started; those it kept running when it comes back to a restarted coordinator).
/// The coordinator reconciles them with its journal: an attempt the journal gives this agent but
/// the agent does not list is lost and retried; one the agent lists but the journal does not give
/// it is cancelled ([`Registered::cancel`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    /// Who we are.
    pub info: AgentInfo,
    /// The attempts running here.
    pub running: Vec<RunningAttempt>,
}

/// One task attempt an agent is running.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct RunningAttempt {
    /// The task.
    pub task_id: u64,
    /// Its attempt number.
    pub attempt: u32,
}

/// The reply to a registration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Registered {
    /// The coordinator instance (changes on restart).
    pub coordinator: String,
    /// Tasks of [`Registration::running`] that are no longer this agent's: stop them.
    pub cancel: Vec<u64>,
    /// The coordinator's half of the session key ([`crate::auth`]); none from an `--insecure`
    /// coordinator.
    #[serde(default)]
    pub session: Option<String>,
}

/// A free slot asks for work.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NextRequest {
    /// The agent.
    pub agent: String,
    /// How long the coordinator may hold the request waiting for a task, ms.
    pub wait_ms: u64,
}

/// A live agent, as the coordinator lists them to an agent ([`AGENTS`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LiveAgent {
    /// What it said about itself.
    #[serde(flatten)]
    pub info: AgentInfo,
    /// For a sim actor: the asking agent's ticket for its sessions there
    /// ([`crate::auth::TicketScope::SimSessions`]); empty otherwise, and from an insecure
    /// coordinator.
    #[serde(default)]
    pub ticket: String,
}

/// An agent is alive (sent every [`HEARTBEAT_EVERY`], whatever its tasks do).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// The agent.
    pub agent: String,
}

/// The coordinator's answer to a [`Heartbeat`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeartbeatAck {
    /// The coordinator does not know this agent (it restarted, or declared the agent dead and
    /// forgot it): register again.
    pub unknown_agent: bool,
}

/// A finished task's output, as an input of another.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputArtifact {
    /// The producing task's id.
    pub task_id: u64,
    /// Its output folder.
    pub out: PathBuf,
    /// Its content address.
    pub key: String,
    /// Its result summary.
    pub summary: serde_json::Value,
}

/// A task handed to an agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    /// Task id.
    pub task_id: u64,
    /// Attempt number, from 1.
    pub attempt: u32,
    /// The job.
    pub job_id: u64,
    /// Task name in its job.
    pub name: String,
    /// Task kind.
    pub kind: String,
    /// The task's own config.
    pub spec: serde_json::Value,
    /// Outputs of the tasks it depends on, by task name.
    pub inputs: BTreeMap<String, InputArtifact>,
    /// Its output folder (content-addressed: a retry finds the previous attempt's checkpoints).
    pub out: PathBuf,
}

/// What happened in a running task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskEvent {
    /// The agent received the assignment and started it: its acknowledgement, without which the
    /// coordinator takes the assignment for lost after a lease.
    Started,
    /// Work done so far.
    Progress {
        /// Units done.
        done: f64,
        /// Units in all.
        total: f64,
        /// What it is doing.
        message: String,
    },
    /// A scalar at a step (loss, score).
    Metric {
        /// Step.
        step: u64,
        /// Name.
        name: String,
        /// Value.
        value: f64,
    },
    /// A log line.
    Log(String),
    /// A checkpoint was written (path relative to the task's output folder).
    Checkpoint {
        /// Step.
        step: u64,
        /// Path.
        path: String,
        /// sha256 of its manifest.
        sha256: String,
    },
    /// Finished, with a summary (the artifact's record).
    Done(serde_json::Value),
    /// Failed, with the error.
    Failed(String),
}

/// One event of one attempt.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The agent.
    pub agent: String,
    /// The task.
    pub task_id: u64,
    /// The attempt.
    pub attempt: u32,
    /// The event.
    pub event: TaskEvent,
}

/// The coordinator's answer to a report, sent once the report is journaled.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReportAck {
    /// Stop the task: its job was cancelled or failed, or the attempt is no longer current.
    pub cancel: bool,
    /// The coordinator does not know this agent (it restarted): register again.
    pub unknown_agent: bool,
}

/// Where a task's latest checkpoint is, and how to check it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointLocation {
    /// The task.
    pub task_id: u64,
    /// The checkpoint's step.
    pub step: u64,
    /// Its folder on the producer's host.
    pub dir: PathBuf,
    /// sha256 of its `manifest.json` (which holds the sha256 of every other file).
    pub manifest_sha256: String,
    /// The agent that wrote it (and serves it).
    pub agent: String,
    /// That agent's host.
    pub host: HostId,
    /// The task is done: this is its last checkpoint.
    #[serde(default)]
    pub finished: bool,
    /// What lets the asker fetch the folder's files from the agent ([`crate::auth`]); empty from
    /// an `--insecure` coordinator.
    #[serde(default)]
    pub ticket: String,
}

#[cfg(test)]
mod agent_info_tests {
    use super::*;

    #[test]
    fn agent_strings_that_could_rewrite_a_terminal_are_refused() {
        let ok = AgentInfo::current(
            Some("worker-node1-7".into()),
            Role::Worker,
            vec!["train".into()],
            1,
        );
        assert_eq!(ok.validate(), Ok(()));
        let clear_screen = "worker\u{1b}[2J".to_owned();
        let cases = [
            (AgentInfo { id: clear_screen.clone(), ..ok.clone() }, "agent id"),
            (AgentInfo { hostname: "node\r\n1".into(), ..ok.clone() }, "agent hostname"),
            (AgentInfo { kinds: vec![clear_screen], ..ok.clone() }, "agent kinds"),
            (AgentInfo { id: "w".repeat(129), ..ok.clone() }, "agent id"),
            (AgentInfo { id: String::new(), ..ok.clone() }, "agent id"),
        ];
        for (info, field) in cases {
            let e = info.validate().unwrap_err();
            assert!(e.starts_with(field), "{field}: {e}");
            assert!(
                !e.contains('\u{1b}') && !e.contains('\r'),
                "the error itself is escaped: {e:?}"
            );
        }
    }
}
