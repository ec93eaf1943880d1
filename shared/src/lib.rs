//! `hdmi-shared`: the layer every hdmi crate and process agrees on. It links neither libtorch nor
//! MuJoCo, so it builds in seconds and its tests need no native library but HDF5.
//!
//! - [`d4rl`]: offline datasets in the D4RL HDF5 layout (`observations`, `actions`, `rewards`,
//!   `terminals`, `timeouts`, `infos/*`): validated reading, atomic writing, episode segmentation.
//! - [`error`]: the crate's error type; every message names the file, key or field at fault.
//!
//! - [`body`]: D4RL's locomotion bodies: sizes, rewards, healthy ranges, REF scores.
//! - [`api`]: the coordinator's gRPC API, generated from `shared/proto/hdmi.proto`.
//! - [`transport`]: the one transport API (zenoh [`transport::Bus`] for control and cross-host
//!   bytes, iceoryx2 [`transport::shm`] for same-host bulk bytes), topics, bulk arrays.
//! - [`artifact`]: a finished task's output folder sealed with a manifest, and checked against it
//!   before the cache serves it again.
//! - [`auth`]: who speaks on the bus: the agent key, agent sessions, sealed requests, file
//!   tickets, and the coordinator's [`auth::Gate`].
//! - [`runtime`]: the coordinator ↔ agent control protocol (registration, task pull, reports).
//! - [`exchange`]: task files (checkpoints) between agents, shared memory or zenoh by host, sha256-checked.
//! - [`sim`]: the sim actors' batched-step protocol and its client.
//! - [`agent`]: the loop `hdmi worker` and `hdmi sim-actor` run around an executor (a bounded
//!   report queue; one attempt per output folder per host).
//! - [`fs`]: file hashes, and writes that are atomic and durable (temporary, sync, rename, sync
//!   the folder), leaving nothing behind when they fail.
//! - [`score`]: D4RL's normalized score ([`score::RefScores`]).
//! - [`serde_defaults`]: the generic defaults and skip tests of config and spec fields.
//! - [`task`]: task contracts: kinds with typed specs and summaries, the names tasks find each
//!   other by, the task error.

pub mod agent;
pub mod api;
pub mod artifact;
pub mod auth;
pub mod body;
pub mod d4rl;
pub mod error;
pub mod exchange;
pub mod fs;
pub mod runtime;
pub mod score;
pub mod serde_defaults;
pub mod sim;
pub mod task;
pub mod transport;

pub use d4rl::{D4rlDataset, Episode, EpisodeEnd, Rows, Segmentation};
pub use error::{Error, Result};
