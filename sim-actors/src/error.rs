//! The error type of `hdmi-sim`.

/// Errors from building or running environments and generating data.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No map has this name.
    #[error("unknown map `{name}`; known maps: {known}")]
    UnknownMap {
        /// The name asked for.
        name: String,
        /// Every known name.
        known: String,
    },
    /// A character grid that cannot be a maze.
    #[error("bad maze grid: {0}")]
    BadMaze(String),
    /// MuJoCo refused the generated model.
    #[error("MuJoCo could not load the model of `{map}`: {message}")]
    Model {
        /// The map.
        map: String,
        /// MuJoCo's message.
        message: String,
    },
    /// A locomotion body's model file is not where it is looked for.
    #[error(
        "the {body} model file {path} is missing: run ops/setup.sh (it installs gymnasium, whose \
         wheel ships the model, and links its envs/mujoco/assets as $HDMI_DEPS/mjcf), or set \
         HDMI_MJCF_DIR to a folder holding gymnasium's model files"
    )]
    MissingModelFile {
        /// The body.
        body: &'static str,
        /// Where it was looked for.
        path: std::path::PathBuf,
    },
    /// A setting out of its range.
    #[error("invalid {field}: {problem}")]
    InvalidArgument {
        /// The setting.
        field: &'static str,
        /// What is wrong and what would be right.
        problem: String,
    },
    /// Dataset I/O failed.
    #[error(transparent)]
    Dataset(#[from] hdmi_shared::Error),
}

/// `Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
