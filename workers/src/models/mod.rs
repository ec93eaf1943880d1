//! Networks: the DiT noise model and the inverse-dynamics MLP.

pub mod dit;
pub mod inverse_dynamics;

pub use dit::{Dit, DitConfig};
pub use inverse_dynamics::{InverseDynamics, InverseDynamicsConfig};
