//! `hdmi-workers`: the learning side of hdmi, and the only crate that links libtorch (tch).
//!
//! - [`diffusion`]: the cosine schedule, ε-prediction loss (hybrid when σ is learned), inpainting,
//!   classifier-free guidance, low-temperature DDPM and DDIM samplers;
//! - [`models`]: the 1-D DiT noise model and the inverse-dynamics MLP;
//! - [`normalizer`]: limits ([−1, 1]) and z-score normalizers, fitted on data, serializable;
//! - [`optim`]: Adam with its state exposed for exact checkpoint resume;
//! - [`error`]: the crate's error type.
//!
//! Still to come (issues 3–6): the temporal U-Net backbone, the trainer with EMA and checkpoints, k-means, the distance critic, graph search and
//! subgoal extraction, the planners, and the worker role.

pub mod diffusion;
pub mod error;
pub mod models;
pub mod normalizer;
pub mod optim;

pub use error::{Error, Result};

/// Sets libtorch's intra-op and inter-op thread counts (a 2-core laptop wants 2 and 1).
pub fn set_threads(intra_op: i32) {
    tch::set_num_threads(intra_op);
    tch::set_num_interop_threads(1);
}
