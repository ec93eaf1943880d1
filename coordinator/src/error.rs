//! The coordinator's error type.

use std::path::PathBuf;

/// Coordinator errors; each names the file, job, task or agent at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The SQLite journal failed.
    #[error("journal {path}: {reason}")]
    Journal {
        /// The journal file.
        path: PathBuf,
        /// SQLite's message.
        reason: String,
    },
    /// A file or folder could not be written or read.
    #[error("{path}: {reason}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS's message.
        reason: String,
    },
    /// Another coordinator holds the run root.
    #[error(
        "run root {0} is in use by another coordinator (an `hdmi run` or `hdmi coordinator` on \
         it): wait for it to end, or give another --root"
    )]
    RootInUse(PathBuf),
    /// No job with this id.
    #[error("no job {0}")]
    UnknownJob(u64),
    /// No sweep with this id.
    #[error("no sweep {0}")]
    UnknownSweep(u64),
    /// No task with this id.
    #[error("no task {0}")]
    UnknownTask(u64),
    /// An agent spoke without registering (the coordinator restarted).
    #[error("unknown agent {0}: register first")]
    UnknownAgent(String),
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] hdmi_shared::transport::TransportError),
    /// A server could not start.
    #[error("{0}")]
    Serve(String),
}

/// Coordinator results.
pub type Result<T> = std::result::Result<T, Error>;
