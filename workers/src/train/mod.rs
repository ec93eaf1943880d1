//! Training: the config, the window dataset, the trainer with EMA and metrics, and checkpoints.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod trainer;

pub use config::TrainConfig;
pub use data::{Batch, Dataset, WindowDataset};
pub use trainer::{FlatModel, StepLosses, Trainer};
