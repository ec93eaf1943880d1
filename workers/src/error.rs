//! The error type of `hdmi-workers`.

/// Errors from models, training and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// libtorch refused an operation (shape mismatch, bad device, out of memory…).
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A setting out of its range.
    #[error("invalid {field}: {problem}")]
    InvalidConfig {
        /// The setting, as its config path.
        field: String,
        /// What is wrong and what would be right.
        problem: String,
    },
    /// A file or folder could not be read or written.
    #[error("{path}: {reason}")]
    Io {
        /// The file or folder.
        path: std::path::PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A checkpoint that is corrupt or does not belong to this run.
    #[error("checkpoint {dir}: {problem}")]
    Checkpoint {
        /// The checkpoint folder.
        dir: std::path::PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// The dataset could not be used.
    #[error(transparent)]
    Dataset(#[from] hdmi_shared::Error),
    /// Training was asked to stop (its task was cancelled); a checkpoint of `step` was written.
    #[error("stopped at step {step} (checkpoint written)")]
    Stopped {
        /// The last update done.
        step: u64,
    },
    /// Inputs whose shapes do not fit the model.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// Stepping the envs failed (the sim actor's step service refused or went away).
    #[error("stepping the envs: {0}")]
    Env(String),
    /// The subgoal search found no subgoals (no route through the graph, an empty cluster).
    #[error("{0}")]
    Search(String),
}

/// `Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// An [`Error::InvalidConfig`] for `field`.
pub fn invalid(field: &str, problem: impl Into<String>) -> Error {
    Error::InvalidConfig { field: field.to_owned(), problem: problem.into() }
}

impl From<Error> for hdmi_shared::task::TaskError {
    fn from(e: Error) -> Self {
        Self::Failed(e.to_string())
    }
}
