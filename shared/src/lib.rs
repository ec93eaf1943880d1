//! `hdmi-shared`: the layer every hdmi crate and process agrees on. It links neither libtorch nor
//! MuJoCo, so it builds in seconds and its tests need no native library but HDF5.
//!
//! - [`d4rl`]: offline datasets in the D4RL HDF5 layout (`observations`, `actions`, `rewards`,
//!   `terminals`, `timeouts`, `infos/*`): validated reading, atomic writing, episode segmentation.
//! - [`error`]: the crate's error type; every message names the file, key or field at fault.
//!
//! Later issues add here: the job/sweep config schema, ids and messages, the gRPC protos
//! (`shared/proto/`), the transport API over iceoryx2 and zenoh, and checkpoint/artifact formats.

pub mod d4rl;
pub mod error;

pub use d4rl::{D4rlDataset, Episode, EpisodeEnd, Rows, Segmentation};
pub use error::{Error, Result};
