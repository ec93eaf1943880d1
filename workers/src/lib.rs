//! `hdmi-workers`: the learning side of hdmi. It will own everything that links libtorch (tch):
//! the DiT and temporal U-Net noise models, DDPM/DDIM diffusion with classifier-free guidance and
//! inpainting, inverse dynamics, the distance critic, k-means clustering, graph search and subgoal
//! extraction, the trainer and its checkpoints, the hierarchical planners, and the worker role.
//!
//! Nothing here yet: issue 3 brings the diffusion core, issue 4 subgoal extraction. Until then the
//! crate has no dependencies, so the workspace builds without libtorch (which `ops/setup.sh`
//! already installs).
