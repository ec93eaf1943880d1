//! `hdmi-coordinator`: the control plane of hdmi. It will own job DAGs (petgraph), the scheduler
//! and artifact cache, sweeps and their searchers/schedulers, the SQLite journal, the tonic gRPC
//! API, the launchers (local, Slurm, Kubernetes) and the dashboard. It links neither libtorch nor
//! MuJoCo, so it builds and tests quickly.
//!
//! Nothing here yet: issue 5 brings the distributed runtime.
