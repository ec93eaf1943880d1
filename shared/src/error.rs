//! The error type of `hdmi-shared`.

use std::path::PathBuf;

/// Errors from dataset and artifact I/O. Each names the file and, where there is one, the key.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file does not exist or cannot be opened at all.
    #[error("cannot open {path}: {reason}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said (not a `source`, so that chained printing does not say it twice).
        reason: std::io::Error,
    },
    /// The file exists but does not start with the HDF5 signature.
    #[error("{path} is not an HDF5 file (no HDF5 signature at its start)")]
    NotHdf5 {
        /// The file.
        path: PathBuf,
    },
    /// The HDF5 library rejected the file or one of its objects (truncated file, corrupt chunk…).
    #[error("{path}: HDF5 error{}: {message}", key.as_ref().map(|k| format!(" in key `{k}`")).unwrap_or_default())]
    Hdf5 {
        /// The file.
        path: PathBuf,
        /// The key being read or written, if any.
        key: Option<String>,
        /// The HDF5 library's message.
        message: String,
    },
    /// A required key is absent.
    #[error("{path}: missing key `{key}` (a D4RL-layout file needs {required})")]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The missing key.
        key: String,
        /// The keys a file must have.
        required: &'static str,
    },
    /// A key has the wrong shape.
    #[error("{path}: key `{key}` has shape {found:?}, expected {expected}")]
    BadShape {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What it should be, in words.
        expected: String,
        /// What it is.
        found: Vec<usize>,
    },
    /// A key has the wrong element type.
    #[error("{path}: key `{key}` has dtype {found}, expected {expected}")]
    BadDtype {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What it should be.
        expected: &'static str,
        /// What it is.
        found: String,
    },
    /// Values that are well-typed but unusable (NaN observations, empty dataset…).
    #[error("{path}: key `{key}`: {problem}")]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What is wrong.
        problem: String,
    },
    /// An in-memory dataset whose arrays disagree (a programming error upstream, reported not panicked).
    #[error("inconsistent dataset: {0}")]
    Inconsistent(String),
}

/// `Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
