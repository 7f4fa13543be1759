//! The arm: its line protocol, a simulated controller, a client driver, and
//! the control law that keeps the target centred.
//!
//! The robot stage turns motion estimates into tracking targets
//! ([`control`]) and sends them over TCP ([`driver`]) to an arm controller.
//! Here the controller is simulated ([`controller`], served by
//! [`sim_server`]) behind the same ASCII protocol as the Han's Robot Elfin
//! arm's ([`protocol`], `PROTOCOL.md`), so a real arm could take its place.
//! The simulated arm moves by [`trajectory`]: online re-planning every servo
//! tick within speed and acceleration limits.
//!
//! The robot stage's own rules beside the law: what each estimate's command
//! records and orders ([`command`]), and the faults it can be told to
//! commit to test the levels behind level 1 ([`fault`]).
//!
//! Safety levels in this crate: level 1 (command bounds) is
//! [`control::ControlLaw`], which never sends a target outside the safe
//! workspace; level 2 (controller limits), the e-stop input (level 3) and
//! the power input (level 4's stand-in) are enforced by
//! [`controller::ArmController`] on its own, with a watchdog that stops a
//! tracking arm when targets stop coming.
//!
//! The binaries `robot` and `robot-sim` wire this library to iceoryx2; no
//! algorithm lives in them.

pub mod command;
pub mod control;
pub mod controller;
pub mod driver;
pub mod fault;
pub mod link;
pub mod predict;
pub mod protocol;
pub mod sim_server;
pub mod trajectory;

pub use control::{ControlLaw, Decision, SafeWorkspace};
pub use controller::ArmController;
pub use driver::{ArmClient, DriverError};
pub use protocol::{Reply, Request, SafeSpace};
pub use sim_server::SimServer;
pub use trajectory::{MotionLimits, Trajectory};
