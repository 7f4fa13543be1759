//! Headers and fixed messages of every service.
//!
//! Every message derived from an RF frame carries that frame's index and
//! acquisition time (`frame`, `t_acq_ns`) and the probe pose at acquisition,
//! so that latency is measured end to end and the control law can use the
//! pose the image was taken from, not the pose now. Enumerations travel as
//! `u32` codes so that no process can ever read an invalid bit pattern.

use crate::geometry::{Grid, Pose, ProbeMm, WorldMm};
use iceoryx2::prelude::ZeroCopySend;

/// A short name carried in fixed-size messages (UTF-8, zero padded).
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[derive(Default)]
pub struct ShortName(pub [u8; 32]);

impl ShortName {
    pub fn new(s: &str) -> ShortName {
        let mut b = [0u8; 32];
        let n = s.len().min(32);
        b[..n].copy_from_slice(&s.as_bytes()[..n]);
        ShortName(b)
    }

    pub fn as_str(&self) -> &str {
        let n = self.0.iter().position(|&c| c == 0).unwrap_or(32);
        std::str::from_utf8(&self.0[..n]).unwrap_or("?")
    }
}

impl std::fmt::Debug for ShortName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// Simulator ground truth attached to an RF frame. The tracking path never
/// reads it; it is what makes residual motion measurable exactly.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct SimTruth {
    /// Stage displacement from its start position, world frame.
    pub stage_mm: WorldMm,
    /// The landmark centre in the probe frame at acquisition.
    pub target_probe: ProbeMm,
    /// 1 while the stage is moving, 0 at rest.
    pub stage_moving: u32,
    pub _reserved: u32,
}

/// Header of one RF frame: all transmit events of one volume, channel data
/// as `i16` laid out `[event][channel][sample]`.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::RfHeader")]
pub struct RfHeader {
    pub frame: u64,
    /// When the first transmit of this volume fired.
    pub t_acq_ns: u64,
    /// When the frame was handed to shared memory.
    pub t_published_ns: u64,
    /// Identifies the sequence descriptor this frame must be read with.
    pub sequence_id: u64,
    pub n_events: u32,
    pub n_channels: u32,
    pub n_samples: u32,
    /// Frames whose deadline passed without being acquired, so far.
    pub skipped_deadlines: u32,
    /// The probe pose when the frame was acquired.
    pub probe_pose: Pose,
    pub truth: SimTruth,
}

/// What a volume holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum VolumeKind {
    /// Envelope-detected (linear, not log) B-mode.
    BMode = 1,
    /// Contrast (amplitude modulation) envelope.
    Contrast = 2,
}

impl VolumeKind {
    pub fn from_code(c: u32) -> Option<VolumeKind> {
        match c {
            1 => Some(VolumeKind::BMode),
            2 => Some(VolumeKind::Contrast),
            _ => None,
        }
    }
}

/// Header of one beamformed volume; voxels are `f32` in the grid's order.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::VolumeHeader")]
pub struct VolumeHeader {
    pub frame: u64,
    pub t_acq_ns: u64,
    /// When beamforming of this volume finished.
    pub t_beamformed_ns: u64,
    pub probe_pose: Pose,
    pub grid: Grid,
    /// A [`VolumeKind`] code.
    pub kind: u32,
    /// Increases whenever the beamformer changes its grid (a consumer must
    /// then take a new reference).
    pub grid_epoch: u32,
    /// Which beamformer made it (process-unique name).
    pub beamformer: ShortName,
    pub truth: SimTruth,
}

/// How a motion estimate ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MotionStatus {
    /// Converged with a confidence at or above the stage's threshold.
    Tracked = 1,
    /// Converged, but the confidence is too low to act on (target lost or
    /// decorrelated): the arm must hold.
    LowConfidence = 2,
    /// The estimate failed (no convergence, non-finite).
    Failed = 3,
    /// This volume became the reference (displacement zero by definition).
    Reference = 4,
}

impl MotionStatus {
    pub fn from_code(c: u32) -> Option<MotionStatus> {
        match c {
            1 => Some(MotionStatus::Tracked),
            2 => Some(MotionStatus::LowConfidence),
            3 => Some(MotionStatus::Failed),
            4 => Some(MotionStatus::Reference),
            _ => None,
        }
    }
}

/// The target's translation between the reference volume and one new volume.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::MotionEstimate")]
pub struct MotionEstimate {
    pub frame: u64,
    pub t_acq_ns: u64,
    pub t_beamformed_ns: u64,
    pub t_estimated_ns: u64,
    /// The probe pose when the frame was acquired.
    pub probe_pose: Pose,
    /// Target position now minus target position in the reference, probe frame.
    pub displacement: ProbeMm,
    /// Normalised cross-correlation of the aligned volumes, in [-1, 1].
    pub confidence: f64,
    pub iterations: u32,
    /// A [`MotionStatus`] code.
    pub status: u32,
    pub reference_frame: u64,
    pub truth: SimTruth,
}

/// A motion command the robot stage sent (or withheld), for monitoring.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::RobotCommand")]
pub struct RobotCommand {
    pub frame: u64,
    pub t_acq_ns: u64,
    pub t_command_ns: u64,
    pub target: WorldMm,
    /// A [`CommandOutcome`] code.
    pub outcome: u32,
    pub _reserved: u32,
}

/// What the robot stage did with one decision (`RobotCommand::outcome`,
/// `robot-commands.csv`'s `outcome`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum CommandOutcome {
    /// The target went to the arm.
    Sent = 1,
    /// Held: the estimate was not acted on (low confidence, not tracked,
    /// tracking off, a jump) or the arm takes no targets now.
    Held = 2,
    /// Refused by the command bounds (level 1): never sent.
    Refused = 3,
}

impl CommandOutcome {
    pub fn from_code(c: u32) -> Option<CommandOutcome> {
        match c {
            1 => Some(CommandOutcome::Sent),
            2 => Some(CommandOutcome::Held),
            3 => Some(CommandOutcome::Refused),
            _ => None,
        }
    }
}

/// The controller's state machine, with the arm's own state ids
/// (`ReadCurFSM`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControllerState {
    Standby = 33,
    Moving = 25,
    Stopping = 27,
    Disabled = 24,
    Error = 22,
    OutOfSafeSpace = 20,
    EmergencyStop = 5,
    PowerCut = 7,
}

impl ControllerState {
    pub fn from_code(c: u32) -> Option<ControllerState> {
        use ControllerState::*;
        [Standby, Moving, Stopping, Disabled, Error, OutOfSafeSpace, EmergencyStop, PowerCut].into_iter().find(|s| *s as u32 == c)
    }
}

/// Where a stage process is in its life, sent with each of its heartbeats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum StagePhase {
    /// Handling its input.
    Working = 0,
    /// Its loop has ended and it only writes out what it holds (the
    /// scanner's recording): the stages after it get no more input, and
    /// are not stalled for having none.
    Finishing = 1,
    /// Its work is done and the process is ending: its log's last lines
    /// and its files go to the disk, which a slow one can hold for longer
    /// than the hang timeout. Its heartbeats stop on the way out; it has
    /// `run.stop_timeout_s` from its last one to exit.
    Exiting = 2,
}

impl StagePhase {
    /// A code that is no phase reads as working (the strictest watch).
    pub fn from_code(c: u32) -> StagePhase {
        [StagePhase::Finishing, StagePhase::Exiting].into_iter().find(|p| *p as u32 == c).unwrap_or(StagePhase::Working)
    }
}

/// The arm's state, published by the controller at its servo rate.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::RobotTelemetry")]
pub struct RobotTelemetry {
    pub t_ns: u64,
    pub tick: u64,
    pub commanded: Pose,
    pub actual: Pose,
    pub velocity_mm_s: WorldMm,
    /// A [`ControllerState`] code.
    pub state: u32,
    pub _reserved: u32,
}

/// A stage's sign of life, sent by a thread of its own every
/// `run.heartbeat_ms`: a stopped or frozen process stops sending.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Heartbeat {
    pub t_ns: u64,
    pub seq: u64,
    /// Items the stage's own loop has handled (frames, volumes, estimates,
    /// decisions): a loop that stops while the process lives stops this.
    pub progress: u64,
    pub pid: u32,
    /// Lines of its records the stage could not write (a full or failing
    /// disk, a queue a slow disk overflowed): the stage goes on without them.
    pub records_lost: u32,
    /// A [`StagePhase`] code: working, finishing (its loop has ended), or
    /// exiting (its work is done).
    pub phase: u32,
    pub _reserved: u32,
    pub stage: ShortName,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_names_round_trip_and_truncate() {
        assert_eq!(ShortName::new("das-cpu").as_str(), "das-cpu");
        let long = "x".repeat(40);
        assert_eq!(ShortName::new(&long).as_str().len(), 32);
    }

    #[test]
    fn codes_round_trip() {
        for s in [MotionStatus::Tracked, MotionStatus::LowConfidence, MotionStatus::Failed, MotionStatus::Reference] {
            assert_eq!(MotionStatus::from_code(s as u32), Some(s));
        }
        assert_eq!(ControllerState::from_code(25), Some(ControllerState::Moving));
        assert_eq!(ControllerState::from_code(0), None);
        assert_eq!(VolumeKind::from_code(1), Some(VolumeKind::BMode));
        for p in [StagePhase::Working, StagePhase::Finishing, StagePhase::Exiting] {
            assert_eq!(StagePhase::from_code(p as u32), p);
        }
        assert_eq!(StagePhase::from_code(7), StagePhase::Working, "an unknown phase is watched as working");
    }
}
