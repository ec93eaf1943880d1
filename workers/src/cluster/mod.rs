//! Clustering of trajectories for subgoal extraction (paper §3.1, appendix H.2.1).

pub mod kmeans;

pub use kmeans::{KMeans, KMeansConfig};
