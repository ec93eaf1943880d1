//! `hdmi-coordinator`: schedules jobs (DAGs of tasks) onto agents, journals everything in SQLite,
//! and serves the gRPC API. It links neither libtorch nor MuJoCo: what a task *does* is the
//! agents' business, and what a job config *means* is the [`dag::Planner`]'s (the `hdmi` binary
//! supplies the HDMI pipeline's planner).
//!
//! - [`dag`]: plans, their checking and ordering (petgraph), content addresses;
//! - [`journal`]: the SQLite (WAL) journal, and its readers for long reads outside the lock;
//! - [`scheduler`]: the state machine of jobs, tasks, attempts and agents; retries; the cache;
//!   the run root's lock ([`RunRoot`]: one coordinator per root);
//! - [`api`]: the gRPC service (auth, validation, streaming);
//! - [`state`]: the state the API, the dashboard and the control services share;
//! - [`server`]: the coordinator process (gRPC + zenoh control services);
//! - [`http`]: the dashboard, its JSON and the Prometheus endpoint;
//! - [`tensorboard`]: per-task TensorBoard event files of every reported metric;
//! - [`tls`]: TLS for the API and the dashboard (zenoh's TLS and log-in live in the transport);
//! - [`launcher`]: starting agents: local child processes, Slurm batch scripts, Kubernetes Jobs;
//! - [`sweep`]: sweep files, search spaces, searchers (grid, random, TPE) and trial schedulers
//!   (ASHA, median stopping, PBT).
//!
//! Choices where DESIGN.md or the issue left room, and where this departs from them:
//! - "Cluster profiles" are whatever other hosts can reach: a coordinator listening beyond
//!   loopback must have a bearer token (API, dashboard) and TLS or a users file (zenoh) unless
//!   started `--insecure`; the launchers hold agents to the same rule.
//! - A task may *follow* some of its inputs ([`dag::TaskSpec::follows`]): it starts once they
//!   have started rather than finished, and goes back to waiting if one is requeued, so that it
//!   never holds a slot its input needs. Evaluation during training is such a task; it reads
//!   the checkpoints its inputs announce while they run.
//! - PBT's exploit step is a new job for the trial, not a change to a running one: jobs and
//!   their DAGs stay immutable, and the warm start is part of the trainer's content address.
//! - Agents *pull* work (a long poll on `hdmi/coord/next`) rather than being pushed to: a slot
//!   that frees asks at once, so there is no assignment state to lose when either side dies.
//! - The coordinator's zenoh session is a *router* and agents are its *clients*: with scouting
//!   off, zenoh peers would not reach each other through it, and the router forwards between
//!   hosts (the cross-namespace test checks it).
//! - Subgoal extraction fans out into one task per *shard of clusters* (`subgoals-i` plans the
//!   clusters `c` with `c % n == i`), not one per cluster: k is only known once the dataset exists,
//!   and DAGs are fixed at submission. `runtime.subgoal_shards` sets n.
//! - Extraction tasks' content addresses cover the whole extraction config, so changing, e.g., the
//!   search settings also recomputes the clusters and the critic (safe, sometimes wasteful).
//! - A task's output folder is its content address under the run root; a retry reuses it and
//!   resumes from the newest whole checkpoint there. On one host, an attempt holds the folder
//!   with a lock beside it (`shared::agent`), so a retry never writes beside a stale attempt
//!   that still runs; across hosts each writes its own copy and only the current attempt's
//!   announcements are taken. Checkpoints are announced to the coordinator (journaled
//!   with the sha256 of their manifest) and pulled by consumers from the agent that wrote them.
//! - Job configs are parsed by the binary's planner ([`Planner`]), which knows the pipeline's
//!   config types: this crate never links libtorch or MuJoCo.

pub mod api;
pub mod dag;
pub mod error;
pub mod http;
pub mod journal;
pub mod launcher;
pub mod scheduler;
pub mod server;
pub mod state;
pub mod sweep;
pub mod tensorboard;
pub mod tls;

pub use dag::{ConfigError, JobPlan, Planner, TaskSpec};
pub use error::{Error, Result};
pub use journal::Durability;
pub use scheduler::{RetryPolicy, RunRoot};
pub use server::{CoordinatorOptions, serve};
