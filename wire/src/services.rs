//! Service names, in one place, shaped `tandem/<producer>/<stream>`.
//!
//! Each pub-sub service has an event service of the same name: producers
//! notify it after each send so consumers sleep in a WaitSet instead of
//! polling.

/// RF frames: `[i16]` with [`crate::RfHeader`].
pub const RF: &str = "tandem/acquire/rf";
/// The sequence descriptor: `[u8]` postcard bytes, history 1.
pub const SEQUENCE: &str = "tandem/acquire/sequence";
/// Beamformed volumes: `[f32]` with [`crate::VolumeHeader`].
pub const VOLUME: &str = "tandem/beamform/volume";
/// Motion estimates: [`crate::MotionEstimate`].
pub const MOTION: &str = "tandem/register/motion";
/// Commands the robot stage sent or withheld: [`crate::RobotCommand`].
pub const ROBOT_COMMAND: &str = "tandem/robot/command";
/// Arm telemetry at the servo rate: [`crate::RobotTelemetry`].
pub const TELEMETRY: &str = "tandem/robot-sim/telemetry";

/// Stage heartbeats: [`crate::Heartbeat`], one publisher per process.
pub const HEALTH: &str = "tandem/health";
/// Processes that may beat at once (stages, restarts, swaps).
pub const MAX_HEARTBEATS: usize = 16;

/// Publishers allowed per stream: two, so that a replacement stage can start
/// publishing before the one it replaces stops.
pub const MAX_PUBLISHERS: usize = 2;
/// Subscribers allowed per stream (stages, recorder, supervisor, tools).
pub const MAX_SUBSCRIBERS: usize = 6;
