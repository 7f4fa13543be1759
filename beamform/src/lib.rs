//! Delay-and-sum beamforming of matrix-probe channel data.
//!
//! A library first: [`DasPlan`] beamforms one RF frame into an envelope
//! volume on any [`wire::Grid`], with no process around it, so the stage, the
//! offline tools, tests and benches all run the same code. The slow, obvious
//! beamformer ([`reference::beamform`]) stays public: every fast kernel is
//! tested against it.
//!
//! [`locate`] finds the landmark in a first, larger volume, around which the
//! tracking volume is then formed every frame.

pub mod analytic;
pub mod aperture;
pub mod das;
pub mod error;
pub mod grids;
#[cfg(target_arch = "x86_64")]
mod kernel_avx2;
mod kernel_portable;
pub mod lattice;
pub mod locate;
pub mod receive;
pub mod reference;
pub mod tracking;

pub use das::{DasParams, DasPlan, Kernel, Scratch};
pub use error::BeamformError;
pub use receive::{Contrast, Receive};
