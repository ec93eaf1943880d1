//! Networks: the DiT and temporal U-Net noise models, and the inverse-dynamics MLP.

pub mod dit;
pub mod inverse_dynamics;
pub mod unet;

pub use dit::{Dit, DitConfig};
pub use inverse_dynamics::{InverseDynamics, InverseDynamicsConfig};
pub use unet::{TemporalUnet, UnetConfig};
