//! The contract between tandem's processes.
//!
//! Everything that crosses a process boundary is defined here and nowhere
//! else: the `#[repr(C)]` headers and fixed messages of every iceoryx2
//! service, the service names, the one clock all processes share, the
//! sequence descriptor that tells a beamformer how to read channel data, and
//! the pipeline configuration every stage reads from its run folder.
//!
//! Coordinates are millimetres. Two frames exist and the types say which:
//! [`WorldMm`] is the lab frame (the arm's base), [`ProbeMm`] the probe frame
//! (x lateral, y elevational, z depth). The probe is mounted with its axes
//! parallel to the base axes, so a pose is a translation plus the arm's
//! reported rotation, which the 3-DoF loop keeps constant.

#[macro_use]
pub mod choice;
pub mod clock;
pub mod config;
pub mod events;
pub mod geometry;
pub mod iox;
pub mod messages;
pub mod records;
pub mod rng;
pub mod run;
pub mod sequence;
pub mod services;
pub mod stats;

pub use geometry::{Grid, Pose, ProbeMm, SafeWorkspace, WorldMm};
pub use messages::{
    CommandOutcome, ControllerState, Heartbeat, MotionEstimate, MotionStatus, RfHeader, RobotCommand, RobotTelemetry, SimTruth, StagePhase, VolumeHeader,
    VolumeKind,
};
