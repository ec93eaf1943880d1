//! The coordinator's state as its services share it: the scheduler and its sweeps behind one
//! lock, the job
//! planner, and the signal that work may have become ready. The gRPC API, the dashboard and the
//! agents' control services each hold an `Arc` of it.

use std::sync::{Mutex, MutexGuard};

use tokio::sync::Notify;

use crate::dag::Planner;
use crate::scheduler::Scheduler;
use crate::sweep::driver::SweepDriver;

/// State shared by the API, the dashboard and the control services.
pub struct Shared {
    coordinator: Mutex<SweepDriver>,
    /// Turns submitted job configs into DAGs.
    pub(crate) planner: std::sync::Arc<dyn Planner>,
    /// Woken when tasks may have become ready.
    pub(crate) work: Notify,
    /// This coordinator process (agents re-register when it changes).
    pub(crate) instance: String,
}

impl Shared {
    /// The state of a coordinator that starts with `scheduler`, its sweeps resumed.
    pub fn new(scheduler: Scheduler, planner: std::sync::Arc<dyn Planner>) -> crate::Result<Self> {
        Ok(Self {
            coordinator: Mutex::new(SweepDriver::open(scheduler)?),
            planner,
            work: Notify::new(),
            instance: format!("{}-{}", std::process::id(), crate::journal::now()),
        })
    }

    /// Locks the scheduler and its sweeps (a panic elsewhere does not poison the coordinator).
    pub fn lock(&self) -> MutexGuard<'_, SweepDriver> {
        self.coordinator.lock().unwrap_or_else(|p| p.into_inner())
    }
}
