//! `hdmi-coordinator`: schedules jobs (DAGs of tasks) onto agents, journals everything in SQLite,
//! and serves the gRPC API. It links neither libtorch nor MuJoCo: what a task *does* is the
//! agents' business, and what a job config *means* is the [`dag::Planner`]'s (the `hdmi` binary
//! supplies the HDMI pipeline's planner).
//!
//! - [`dag`]: plans, their checking and ordering (petgraph), content addresses;
//! - [`journal`]: the SQLite (WAL) journal;
//! - [`scheduler`]: the state machine of jobs, tasks, attempts and agents; retries; the cache;
//! - [`api`]: the gRPC service (auth, validation, streaming);
//! - [`server`]: the coordinator process (gRPC + zenoh control services);
//! - [`launcher`]: starting agents: local child processes, Slurm batch scripts, Kubernetes Jobs.

pub mod api;
pub mod dag;
pub mod error;
pub mod journal;
pub mod launcher;
pub mod scheduler;
pub mod server;

pub use dag::{ConfigError, JobPlan, Planner, TaskSpec};
pub use error::{Error, Result};
pub use scheduler::RetryPolicy;
pub use server::{CoordinatorOptions, serve};
