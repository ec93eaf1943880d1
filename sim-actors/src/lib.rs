//! `hdmi-sim`: the simulation side of hdmi. It links MuJoCo (mujoco-rs over the PyPI wheel's
//! `libmujoco.so.3.17.0`); nothing else in the workspace does.
//!
//! - [`maps`]: the Maze2D character grids — D4RL's maps and the tiled long-horizon ones — with goals,
//!   reset cells, time limits and reward kinds;
//! - [`mjcf`]: the MJCF document a map compiles to (D4RL's `point_maze`);
//! - [`locomotion`]: D4RL's Hopper, HalfCheetah and Walker2d on gymnasium's model files;
//! - [`env`]: one Maze2D env with D4RL's step, reward and reset semantics;
//! - [`vec_env`]: N envs stepped together on persistent threads into flat buffers, with auto-reset;
//! - [`controller`]: D4RL's waypoint controller (Q-iteration + PD);
//! - [`dataset`]: D4RL-style dataset generation;
//! - [`ref_scores`]: REF_MIN / REF_MAX / re-planning expert, published and measured;
//! - [`remote`]: the batched-step service sim actors serve over iceoryx2 and zenoh;
//! - [`role`]: the sim actor's task kinds (`dataset`, `reference`) and their executor;
//! - [`error`]: the crate's error type.

pub mod controller;
pub mod dataset;
pub mod env;
pub mod error;
pub mod locomotion;
pub mod maps;
pub mod mjcf;
pub mod ref_scores;
pub mod remote;
pub mod role;
pub mod vec_env;

pub use controller::WaypointController;
pub use dataset::{GeneratorConfig, generate};
pub use env::{CompiledMaze, Maze2dEnv};
pub use error::{Error, Result};
pub use locomotion::{Body, CompiledBody, LocomotionEnv};
pub use maps::{Maze, RewardKind};
pub use vec_env::VecEnv;
