//! Delay-and-sum beamforming of matrix-probe channel data.
//!
//! A library first: [`BeamformPlan`] beamforms one RF frame into an envelope
//! volume on any [`wire::Grid`], with no process around it, so the stage, the
//! offline tools, tests and benches all run the same code. The slow, obvious
//! beamformer ([`reference::beamform`]) stays public: every fast kernel is
//! tested against it.
//!
//! [`locate`] finds the landmark in a first, larger volume, around which the
//! tracking volume is then formed every frame.

//!
//! The modules, leaves first:
//! - [`params`] (what a plan is asked for), [`signal`] (channel data, its
//!   analytic signal, the apodisation taper and the CoV weight),
//!   [`analytic`], [`aperture`], [`receive`] (composing multiplexed and AM
//!   frames), [`workers`];
//! - the engines: [`column`] (any grid; portable and AVX2 kernels) and
//!   [`lattice`] (grids on the element lattice), each using only the leaves;
//!   and `gpu` (any grid, on a GPU through wgpu; the "gpu" feature);
//! - [`plan`]: [`BeamformPlan`] over an engine, what every caller uses;
//! - [`reference`], [`grids`], [`locate`], [`tracking`].

pub mod analytic;
pub mod aperture;
pub mod column;
pub mod error;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod grids;
pub mod lattice;
pub mod locate;
pub mod params;
pub mod plan;
pub mod receive;
pub mod reference;
pub mod signal;
pub mod tracking;
pub mod workers;

pub use column::best_column_kernel;
pub use error::BeamformError;
pub use params::{BeamformParams, Beamformer, Contrast, Device, Engine, Input, Interpolation, Kernel};
pub use plan::{BeamformPlan, Scratch};
pub use receive::Receive;
pub use signal::Channels;
