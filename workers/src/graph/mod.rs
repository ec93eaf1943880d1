//! Graph search for subgoal extraction (paper §3.1, Alg. 1, eq. 3): all-pairs shortest paths over
//! the dense distance matrix of a cluster's search buffer, Alg. 1's subgoal sequence, and the
//! segments it cuts each trajectory into.

pub mod floyd_warshall;
pub mod segments;
pub mod subgoals;

pub use floyd_warshall::{DistanceMatrix, shortest_path};
pub use subgoals::subgoal_sequence;
