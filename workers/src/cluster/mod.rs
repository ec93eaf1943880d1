//! Clustering of trajectories for subgoal extraction (paper §3.1, appendix H.2.1).

pub mod episodes;
pub mod kmeans;

pub use episodes::{EpisodeClusters, cluster_count, cluster_episodes, splice_episodes};
pub use kmeans::{KMeans, KMeansConfig};
