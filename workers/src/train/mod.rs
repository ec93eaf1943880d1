//! Training: the shared trainer (EMA, metrics, checkpoints, exact resume) behind the [`Learner`]
//! trait, the shared config sections, the window dataset, the flat model's learner, and HDMI's
//! three learners.
//!
//! - [`learner`]: what a trainable component is ([`Learner`], [`Loss`]);
//! - [`trainer`]: the [`Trainer`] and loading a trained model ([`load_ema`]);
//! - [`checkpoint`]: checkpoint folders (safetensors, manifest with every file's sha256);
//! - [`config`]: the config sections every learner shares, and the flat model's config;
//! - [`data`]: the window dataset over D4RL episodes;
//! - [`flat`]: the flat model's learner;
//! - [`hierarchical`]: HDMI's goal, trajectory and inverse-dynamics learners;
//! - [`bc`]: behaviour cloning, the locomotion table's reference policy.

pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod flat;
pub mod hierarchical;
pub mod learner;
pub mod trainer;

pub use bc::{Bc, BcConfig};
pub use config::{LoopConfig, Place, RunConfig, SegmentationConfig, TrainConfig, TrainerConfig};
pub use data::{Batch, Dataset, WindowDataset};
pub use flat::{Flat, FlatMeta, FlatNets};
pub use hierarchical::{InverseLearner, Level, LevelConfig, LevelDiffuser};
pub use learner::{Learner, Loss};
pub use trainer::{Loaded, StepLosses, Trainer, load_ema, load_initial};
