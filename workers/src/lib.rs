//! `hdmi-workers`: the learning side of hdmi, and the only crate that links libtorch (tch).
//!
//! - [`diffusion`]: the cosine schedule, ε-prediction loss (hybrid when σ is learned), inpainting,
//!   classifier-free guidance, low-temperature DDPM and DDIM samplers;
//! - [`models`]: the 1-D DiT and temporal U-Net noise models and the inverse-dynamics MLP;
//! - [`cluster`]: mini-batch k-means with k-means++ seeding (scikit-learn's `MiniBatchKMeans`), and
//!   the clustering of episodes by their endpoints;
//! - [`critic`]: the goal-conditioned distributional distance critic (D4PG / IQN ensembles);
//! - [`graph`]: blocked, parallel Floyd–Warshall, Alg. 1's subgoal sequence, and trajectory
//!   segments ending at subgoals;
//! - [`hierarchy`]: the extraction pipeline, the TS/RS/VS baselines and the hierarchical dataset;
//! - [`normalizer`]: limits ([−1, 1]) and z-score normalizers, fitted on data, serializable;
//! - [`optim`]: Adam with its state exposed for exact checkpoint resume;
//! - [`sac`]: soft actor-critic as D4RL collected its locomotion data with, and its replay buffer;
//! - [`d4rl`]: the `d4rl` task, D4RL's locomotion datasets by its recipe from a SAC run;
//! - [`train`]: the one trainer of every learner (EMA or target networks, metrics, checkpoints,
//!   exact resume), the flat model's learner (return-conditioned for the Decision-Diffuser-style
//!   baseline) and its window dataset, HDMI's three learners, behaviour cloning;
//! - [`error`]: the crate's error type.
//!
//! - [`planner`]: HDMI's batched hierarchical planner (Alg. 5 toward a goal, Alg. 3 for return),
//!   the flat baseline planner, and the cloned policy;
//! - [`oracle`]: the reference rows' oracle planner, the shortest path over the maze's free cells
//!   fed to an action rule;
//! - [`evaluate`]: the `evaluate` task (a planner on the worker, episodes on a sim actor: Maze2D's
//!   goal protocols, the locomotion reward protocol);
//! - [`kinds`]: the worker's task kinds: names, specs and summaries;
//! - `task_io`: how tasks read their inputs and publish their checkpoints;
//! - [`role`]: the worker's executor of those kinds.

pub mod cluster;
pub mod critic;
pub mod d4rl;
pub mod diffusion;
pub mod error;
pub mod evaluate;
pub mod graph;
pub mod hierarchy;
pub mod kinds;
pub mod models;
pub mod normalizer;
pub mod optim;
pub mod oracle;
pub mod planner;
pub mod role;
pub mod sac;
mod task_io;
pub mod train;

pub use error::{Error, Result};

/// Sets libtorch's intra-op thread count (a 2-core laptop wants 2), and its inter-op count to 1
/// the first time (libtorch allows that only once per process, before any parallel work).
pub fn set_threads(intra_op: i32) {
    static INTEROP: std::sync::Once = std::sync::Once::new();
    INTEROP.call_once(|| {
        let _ = std::panic::catch_unwind(|| tch::set_num_interop_threads(1));
    });
    tch::set_num_threads(intra_op);
}

/// libtorch's intra-op threads in the tasks whose policy makes its own data (`sac`, and `d4rl`'s
/// collection), whatever the worker's count. A matmul on two threads rounds otherwise than on
/// one, and where a policy's actions choose the states it learns from, that difference grows
/// into another run: hopper's 300k-transition SAC at two threads and at one evaluate 94.4 and
/// 99.8 at the end, and their medium datasets score 49.3 and 73.0. Their content keys hold no
/// thread count, so one key must name one run: these tasks run on one thread.
pub const ONLINE_THREADS: i32 = 1;

/// Parses `cpu`, `cuda` or `cuda:N` (syntax only; [`open_device`] also checks availability).
pub fn parse_device(name: &str) -> Result<tch::Device> {
    match name {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" => Ok(tch::Device::Cuda(0)),
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(tch::Device::Cuda)
            .ok_or_else(|| {
                error::invalid("device", format!("`{other}` is not cpu, cuda or cuda:N"))
            }),
    }
}

/// Parses a device and checks that libtorch can use it: a CUDA device needs a CUDA libtorch and a
/// binary built with `HDMI_CUDA=1`, and its index must exist.
pub fn open_device(name: &str) -> Result<tch::Device> {
    let device = parse_device(name)?;
    if let tch::Device::Cuda(i) = device {
        let count = if tch::Cuda::is_available() { tch::Cuda::device_count() } else { 0 };
        if i as i64 >= count {
            return Err(error::invalid(
                "device",
                format!(
                    "`{name}` is not available: libtorch sees {count} CUDA device(s) (a GPU needs \
                     a CUDA libtorch and a build with HDMI_CUDA=1)"
                ),
            ));
        }
    }
    Ok(device)
}
