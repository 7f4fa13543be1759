//! The simulated arm controller as a pure state machine, without I/O.
//!
//! [`ArmController::handle`] answers one request, [`ArmController::tick`]
//! advances the servo by one period; the TCP server ([`crate::sim_server`])
//! only moves bytes and time into it, so every rule of the controller is
//! tested here without sockets or clocks.
//!
//! The state machine (ids as `ReadCurFSM` reports them, [`ControllerState`]):
//! ```text
//!  48 V cut (7) --Electrify--> disabled (24) --StartMaster, GrpPowerOn--> standby (33)
//!  standby <--> moving (25): MoveL (one-shot) or pose tracking (stays 25 until left)
//!  moving --GrpStop / watchdog / leave tracking--> stopping (27) --at rest--> standby
//!  target outside the safe space --> out of safe space (20), braking; GrpReset at rest --> standby
//!  servo fault --> error (22), braking; GrpReset at rest --> standby
//!  e-stop input --> emergency stop (5): brake at the built-in max decel, then motors off;
//!                   latched until the input is released (EStopReset) --> disabled (24)
//!  BlackOut / power input --> 48 V cut (7): motors off, brakes on, the pose frozen at once
//! ```
//! When several apply, `ReadCurFSM` reports the first of: 48 V cut,
//! emergency stop, out of safe space, error, stopping, moving, standby,
//! disabled.
//!
//! Level 2 of the safety design lives here: the safe space is checked on
//! every target and on the actual position every tick, and the motion
//! limits can only be lowered below the built-in ones.

use crate::protocol::{ActualPosition, CommandedPosition, Reply, Request, RobotStateFlags, SafeSpace, code};
use crate::trajectory::{MotionLimits, Trajectory};
use wire::config::Robot;
use wire::{ControllerState, Pose, RobotTelemetry, WorldMm};

/// The tracking watchdog before `SetPoseTrackingStopTimeOut` sets one, s.
pub const DEFAULT_TRACKING_TIMEOUT_S: f64 = 0.5;

/// How far a target's rotation may differ from the held rotation, deg (the
/// simulated arm translates only).
pub const ROTATION_TOLERANCE_DEG: f64 = 1e-3;

/// A pipeline's `[robot]` values that a controller cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControllerConfigError {
    #[error("robot.max_speed_mm_s = {max_speed_mm_s}, robot.max_accel_mm_s2 = {max_accel_mm_s2}: both must be finite and positive")]
    BadLimits { max_speed_mm_s: f64, max_accel_mm_s2: f64 },
    #[error("robot.start_position_mm / start_rotation_deg must be finite")]
    BadStartPose,
}

/// What stopped the arm by itself and holds it until `GrpReset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// A servo fault with its code (the simulator raises it on `SimFault`).
    Error { code: u32 },
    /// A target, or the arm itself, outside the safe space.
    OutOfSafeSpace,
}

/// What the arm is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Idle,
    /// A one-shot `MoveL`.
    Moving {
        target: WorldMm,
    },
    /// Pose tracking: following streamed targets, watched by the watchdog.
    Tracking {
        target: WorldMm,
        last_update_s: f64,
    },
    /// A controlled stop at `decel_mm_s2`; the motors are disabled once at
    /// rest when `disable_after`.
    Stopping {
        decel_mm_s2: f64,
        disable_after: bool,
    },
}

/// Counts of the controller's own interventions, for the run report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ControllerCounters {
    /// Requests answered with `Fail`.
    pub refused: u64,
    /// Tracking stopped because no target came within the timeout.
    pub watchdog_stops: u64,
    /// Safe-space violations (targets refused, or the arm outside).
    pub safe_space_stops: u64,
    pub emergency_stops: u64,
    pub power_cuts: u64,
    /// Ticks at which the servo held the arm on a face of the safe space.
    pub safe_space_clamps: u64,
}

/// The simulated controller.
#[derive(Debug, Clone)]
pub struct ArmController {
    built_in: MotionLimits,
    /// Braking on an emergency stop (the hardware's, harder than any
    /// planned motion).
    estop_decel_mm_s2: f64,
    /// The boxes the controller accepts as a safe space lie inside this
    /// one (the arm's reach around its start pose).
    reach: SafeSpace,
    trajectory: Trajectory,
    rotation_deg: [f64; 3],
    /// Where the arm is heading: the last accepted target while moving or
    /// tracking, the actual position otherwise.
    commanded: WorldMm,
    safe_space: Option<SafeSpace>,
    tracking_timeout_s: f64,
    box_connected: bool,
    electrified: bool,
    master_started: bool,
    enabled: bool,
    estop_latched: bool,
    mains_cut: bool,
    fault: Option<Fault>,
    motion: Motion,
    clock_origin_ns: u64,
    elapsed_ns: u64,
    ticks: u64,
    counters: ControllerCounters,
}

type Outcome = Result<Vec<f64>, u32>;

/// Whether two rotations are the same, modulo full turns.
fn same_rotation(a: [f64; 3], b: [f64; 3]) -> bool {
    (0..3).all(|i| {
        let d = (a[i] - b[i]).rem_euclid(360.0);
        d.min(360.0 - d) <= ROTATION_TOLERANCE_DEG
    })
}

impl ArmController {
    /// A controller with its 48 V off, the arm at the configured start pose,
    /// the built-in limits from the configuration. `clock_origin_ns` is where
    /// tick time zero lies on the shared monotonic clock (telemetry times).
    pub fn new(config: &Robot, clock_origin_ns: u64) -> Result<ArmController, ControllerConfigError> {
        let built_in = MotionLimits { max_speed_mm_s: config.max_speed_mm_s, max_accel_mm_s2: config.max_accel_mm_s2 };
        if !built_in.is_valid() {
            return Err(ControllerConfigError::BadLimits { max_speed_mm_s: built_in.max_speed_mm_s, max_accel_mm_s2: built_in.max_accel_mm_s2 });
        }
        let start = WorldMm(config.start_position_mm);
        if !start.is_finite() || !config.start_rotation_deg.iter().all(|v| v.is_finite()) {
            return Err(ControllerConfigError::BadStartPose);
        }
        let reach_half = WorldMm(config.reach_half_mm);
        Ok(ArmController {
            built_in,
            estop_decel_mm_s2: config.estop_decel_mm_s2.max(built_in.max_accel_mm_s2),
            reach: SafeSpace { min: start - reach_half, max: start + reach_half },
            trajectory: Trajectory::at_rest(start, built_in),
            rotation_deg: config.start_rotation_deg,
            commanded: start,
            safe_space: None,
            tracking_timeout_s: DEFAULT_TRACKING_TIMEOUT_S,
            box_connected: false,
            electrified: false,
            master_started: false,
            enabled: false,
            estop_latched: false,
            mains_cut: false,
            fault: None,
            motion: Motion::Idle,
            clock_origin_ns,
            elapsed_ns: 0,
            ticks: 0,
            counters: ControllerCounters::default(),
        })
    }

    /// Moves tick time zero on the shared clock (the server sets it when its
    /// servo loop starts).
    pub fn set_clock_origin_ns(&mut self, clock_origin_ns: u64) {
        self.clock_origin_ns = clock_origin_ns;
    }

    /// Seconds of servo time since the start.
    pub fn time_s(&self) -> f64 {
        self.elapsed_ns as f64 * 1e-9
    }

    /// The controller's time on the shared monotonic clock.
    pub fn now_ns(&self) -> u64 {
        self.clock_origin_ns + self.elapsed_ns
    }

    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    pub fn state(&self) -> ControllerState {
        if !self.electrified {
            ControllerState::PowerCut
        } else if self.estop_latched {
            ControllerState::EmergencyStop
        } else if self.fault == Some(Fault::OutOfSafeSpace) {
            ControllerState::OutOfSafeSpace
        } else if self.fault.is_some() {
            ControllerState::Error
        } else {
            match self.motion {
                Motion::Stopping { .. } => ControllerState::Stopping,
                Motion::Moving { .. } | Motion::Tracking { .. } => ControllerState::Moving,
                Motion::Idle if self.enabled => ControllerState::Standby,
                Motion::Idle => ControllerState::Disabled,
            }
        }
    }

    pub fn motion(&self) -> Motion {
        self.motion
    }

    pub fn fault(&self) -> Option<Fault> {
        self.fault
    }

    pub fn actual_pose(&self) -> Pose {
        Pose { position: self.trajectory.position(), rotation_deg: self.rotation_deg }
    }

    pub fn commanded_pose(&self) -> Pose {
        Pose { position: self.commanded, rotation_deg: self.rotation_deg }
    }

    pub fn velocity_mm_s(&self) -> WorldMm {
        self.trajectory.velocity()
    }

    /// The limits in force (the built-in ones unless lowered).
    pub fn limits(&self) -> MotionLimits {
        self.trajectory.limits()
    }

    pub fn built_in_limits(&self) -> MotionLimits {
        self.built_in
    }

    pub fn safe_space(&self) -> Option<SafeSpace> {
        self.safe_space
    }

    pub fn tracking_timeout_s(&self) -> f64 {
        self.tracking_timeout_s
    }

    pub fn counters(&self) -> ControllerCounters {
        self.counters
    }

    pub fn flags(&self) -> RobotStateFlags {
        let at_rest = self.trajectory.is_at_rest();
        RobotStateFlags {
            moving: !at_rest || matches!(self.motion, Motion::Moving { .. }),
            enabled: self.enabled,
            error: self.fault.is_some(),
            error_code: match self.fault {
                Some(Fault::Error { code }) => code,
                Some(Fault::OutOfSafeSpace) => code::OUTSIDE_SAFE_SPACE,
                None => 0,
            },
            error_axis: 0,
            brake_open: self.enabled,
            paused: false,
            emergency_stop: self.estop_latched,
            safety_guard: false,
            electrified: self.electrified,
            box_connected: self.box_connected,
            blending_done: !matches!(self.motion, Motion::Moving { .. } | Motion::Stopping { .. }),
            in_position: at_rest && (self.trajectory.position() - self.commanded).norm() < 1e-9,
        }
    }

    /// The telemetry sample for this tick.
    pub fn telemetry(&self) -> RobotTelemetry {
        RobotTelemetry {
            t_ns: self.now_ns(),
            tick: self.ticks,
            commanded: self.commanded_pose(),
            actual: self.actual_pose(),
            velocity_mm_s: self.trajectory.velocity(),
            state: self.state() as u32,
            _reserved: 0,
        }
    }

    /// Answers one request. Refusals never change the state, except a target
    /// outside the safe space, which also stops the arm (state 20).
    pub fn handle(&mut self, request: Request) -> Reply {
        match self.apply(request) {
            Ok(values) => Reply::ok(request.name(), &values),
            Err(code) => {
                self.counters.refused += 1;
                Reply::fail(request.name(), code)
            }
        }
    }

    /// One servo period of `dt_s`.
    pub fn tick(&mut self, dt_s: f64) {
        self.elapsed_ns += (dt_s * 1e9).round() as u64;
        self.ticks += 1;
        if let Motion::Tracking { last_update_s, .. } = self.motion
            && self.time_s() - last_update_s > self.tracking_timeout_s
        {
            // No target within the timeout: the sender is gone or stuck.
            self.counters.watchdog_stops += 1;
            self.stop(self.limits().max_accel_mm_s2, false);
        }
        match self.motion {
            Motion::Idle => {}
            Motion::Moving { target } => {
                if self.trajectory.step(dt_s, target) {
                    self.motion = Motion::Idle;
                }
            }
            Motion::Tracking { target, .. } => {
                self.trajectory.step(dt_s, target);
            }
            Motion::Stopping { decel_mm_s2, disable_after } => {
                if self.trajectory.brake_at(dt_s, decel_mm_s2) {
                    self.motion = Motion::Idle;
                    if disable_after {
                        self.enabled = false;
                    }
                }
            }
        }
        if !matches!(self.motion, Motion::Moving { .. } | Motion::Tracking { .. }) {
            self.commanded = self.trajectory.position();
        }
        // Level 2 on its own: the arm never passes a face of the safe space
        // (a curved tracking path, or a stop, would by a hair); reaching past
        // one while moving stops it like a refused target does.
        if let Some(space) = self.safe_space
            && self.trajectory.clamp_into(space.min, space.max)
        {
            self.counters.safe_space_clamps += 1;
            if matches!(self.motion, Motion::Moving { .. } | Motion::Tracking { .. }) {
                self.trip_safe_space();
            }
        }
    }

    fn is_standby(&self) -> bool {
        self.state() == ControllerState::Standby
    }

    fn in_motion(&self) -> bool {
        self.motion != Motion::Idle || !self.trajectory.is_at_rest()
    }

    /// A controlled stop; the motors stay enabled unless `disable_after`.
    /// A stop already under way keeps the harder of the two decelerations
    /// and disables if either asks (an e-stop is never softened by a later
    /// request).
    fn stop(&mut self, decel_mm_s2: f64, disable_after: bool) {
        let (decel_mm_s2, disable_after) = match self.motion {
            Motion::Stopping { decel_mm_s2: d, disable_after: off } => (d.max(decel_mm_s2), off || disable_after),
            _ => (decel_mm_s2, disable_after),
        };
        self.motion = if self.trajectory.is_at_rest() {
            if disable_after {
                self.enabled = false;
            }
            Motion::Idle
        } else {
            Motion::Stopping { decel_mm_s2, disable_after }
        };
    }

    fn trip_safe_space(&mut self) {
        self.counters.safe_space_stops += 1;
        self.fault = Some(Fault::OutOfSafeSpace);
        self.stop(self.built_in.max_accel_mm_s2, false);
    }

    /// Everything off at once: motors off, brakes on, the pose frozen.
    fn power_off(&mut self) {
        self.electrified = false;
        self.master_started = false;
        self.enabled = false;
        self.fault = None;
        self.motion = Motion::Idle;
        self.trajectory.halt();
        self.commanded = self.trajectory.position();
    }

    /// A target pose the arm can take: finite, the held rotation, inside the
    /// safe space (else the arm stops: state 20).
    fn check_target(&mut self, pose: &Pose) -> Result<WorldMm, u32> {
        if !pose.position.is_finite() || !pose.rotation_deg.iter().all(|v| v.is_finite()) {
            return Err(code::BAD_REQUEST);
        }
        if !same_rotation(pose.rotation_deg, self.rotation_deg) {
            return Err(code::ROTATION_NOT_SUPPORTED);
        }
        if let Some(space) = self.safe_space
            && !space.contains(pose.position)
        {
            self.trip_safe_space();
            return Err(code::OUTSIDE_SAFE_SPACE);
        }
        Ok(pose.position)
    }

    fn apply(&mut self, request: Request) -> Outcome {
        use Request::*;
        const REFUSED: u32 = code::REFUSED_IN_STATE;
        let ok = Ok(Vec::new());
        // With the mains off only reads and the hardware stand-ins get through.
        if self.mains_cut && !request.is_read() && !request.is_stand_in() {
            return Err(REFUSED);
        }
        match request {
            ConnectToBox => {
                self.box_connected = true;
                ok
            }
            Electrify => {
                if !self.box_connected {
                    return Err(REFUSED);
                }
                self.electrified = true;
                ok
            }
            BlackOut => {
                self.counters.power_cuts += 1;
                self.power_off();
                ok
            }
            StartMaster => {
                if !self.electrified {
                    return Err(REFUSED);
                }
                self.master_started = true;
                ok
            }
            CloseMaster => {
                if self.enabled {
                    return Err(REFUSED);
                }
                self.master_started = false;
                ok
            }
            GrpPowerOn => {
                let disabling = matches!(self.motion, Motion::Stopping { disable_after: true, .. });
                if !self.electrified || !self.master_started || self.estop_latched || self.fault.is_some() || disabling {
                    return Err(REFUSED);
                }
                self.enabled = true;
                ok
            }
            GrpPowerOff => {
                if self.electrified {
                    self.stop(self.limits().max_accel_mm_s2, true);
                }
                ok
            }
            GrpReset => {
                if self.estop_latched || self.in_motion() {
                    return Err(REFUSED);
                }
                self.fault = None;
                ok
            }
            GrpStop => {
                if matches!(self.motion, Motion::Moving { .. } | Motion::Tracking { .. }) {
                    self.stop(self.limits().max_accel_mm_s2, false);
                }
                ok
            }
            MoveL(pose) => {
                if !self.is_standby() {
                    return Err(REFUSED);
                }
                let target = self.check_target(&pose)?;
                self.motion = Motion::Moving { target };
                self.commanded = target;
                ok
            }
            SetPcsSafeSpaceLimit(space) => {
                if !space.is_valid() {
                    return Err(code::BAD_REQUEST);
                }
                if !(self.reach.contains(space.min) && self.reach.contains(space.max)) {
                    return Err(code::MOTION_LIMIT_EXCEEDED);
                }
                if self.in_motion() {
                    return Err(REFUSED);
                }
                if !space.contains(self.trajectory.position()) {
                    return Err(code::OUTSIDE_SAFE_SPACE);
                }
                self.safe_space = Some(space);
                ok
            }
            SetMovePcsMotionLimits(limits) => {
                if !limits.is_valid() {
                    return Err(code::BAD_REQUEST);
                }
                if limits.max_speed_mm_s > self.built_in.max_speed_mm_s || limits.max_accel_mm_s2 > self.built_in.max_accel_mm_s2 {
                    return Err(code::MOTION_LIMIT_EXCEEDED);
                }
                if self.in_motion() {
                    return Err(REFUSED);
                }
                self.trajectory.set_limits(limits);
                ok
            }
            SetPoseTrackingState { tracking: true } => {
                if !self.is_standby() {
                    return Err(REFUSED);
                }
                let here = self.trajectory.position();
                self.motion = Motion::Tracking { target: here, last_update_s: self.time_s() };
                self.commanded = here;
                ok
            }
            SetPoseTrackingState { tracking: false } => {
                if let Motion::Tracking { .. } = self.motion {
                    self.stop(self.limits().max_accel_mm_s2, false);
                }
                ok
            }
            SetUpdateTrackingPose(pose) => {
                if !matches!(self.motion, Motion::Tracking { .. }) || self.state() != ControllerState::Moving {
                    return Err(REFUSED);
                }
                let target = self.check_target(&pose)?;
                self.motion = Motion::Tracking { target, last_update_s: self.time_s() };
                self.commanded = target;
                ok
            }
            SetPoseTrackingStopTimeOut { timeout_s } => {
                // Zero would switch the watchdog off; this controller always has one.
                if !(timeout_s.is_finite() && timeout_s > 0.0) {
                    return Err(code::BAD_REQUEST);
                }
                self.tracking_timeout_s = timeout_s;
                ok
            }
            ReadActPos => Ok(ActualPosition::of_pose(self.actual_pose()).to_values()),
            ReadCmdPos => Ok(CommandedPosition { joints_deg: [0.0; 6], pose: self.commanded_pose() }.to_values()),
            ReadRobotState => Ok(self.flags().to_values()),
            ReadCurFSM => Ok(vec![self.state() as u32 as f64]),
            EStop => {
                self.counters.emergency_stops += 1;
                self.estop_latched = true;
                // Category 1: brake at the hardware's own limit, then motors off.
                self.stop(self.estop_decel_mm_s2, true);
                ok
            }
            EStopReset => {
                if self.in_motion() {
                    return Err(REFUSED);
                }
                self.estop_latched = false;
                ok
            }
            PowerCut => {
                self.counters.power_cuts += 1;
                self.mains_cut = true;
                self.power_off();
                ok
            }
            PowerRestore => {
                self.mains_cut = false;
                ok
            }
            SimFault { code } => {
                if !self.electrified {
                    return Err(REFUSED);
                }
                self.fault = Some(Fault::Error { code });
                self.stop(self.built_in.max_accel_mm_s2, false);
                ok
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-3;

    fn config() -> Robot {
        Robot { start_position_mm: [10.0, -5.0, 100.0], ..Robot::default() }
    }

    fn pose(x: f64, y: f64, z: f64) -> Pose {
        Pose { position: WorldMm([x, y, z]), rotation_deg: Robot::default().start_rotation_deg }
    }

    fn ok(c: &mut ArmController, r: Request) -> Vec<f64> {
        match c.handle(r) {
            Reply::Ok { values, .. } => values.iter().map(|v| v.parse().unwrap()).collect(),
            other => panic!("{r:?} gave {other:?} in state {:?}", c.state()),
        }
    }

    fn fails(c: &mut ArmController, r: Request) -> u32 {
        match c.handle(r) {
            Reply::Fail { code, .. } => code,
            other => panic!("{r:?} gave {other:?} in state {:?}", c.state()),
        }
    }

    fn run(c: &mut ArmController, seconds: f64) {
        for _ in 0..(seconds / DT).round() as usize {
            c.tick(DT);
        }
    }

    fn standby() -> ArmController {
        let mut c = ArmController::new(&config(), 0).unwrap();
        for r in [Request::ConnectToBox, Request::Electrify, Request::StartMaster, Request::GrpPowerOn] {
            ok(&mut c, r);
        }
        assert_eq!(c.state(), ControllerState::Standby);
        c
    }

    fn space_around(c: &ArmController, half: f64) -> SafeSpace {
        let p = c.actual_pose().position;
        SafeSpace { min: p - WorldMm([half; 3]), max: p + WorldMm([half; 3]) }
    }

    #[test]
    fn bring_up_walks_the_states_and_refuses_steps_out_of_order() {
        let mut c = ArmController::new(&config(), 0).unwrap();
        assert_eq!(c.state(), ControllerState::PowerCut);
        assert_eq!(fails(&mut c, Request::Electrify), code::REFUSED_IN_STATE);
        ok(&mut c, Request::ConnectToBox);
        assert_eq!(fails(&mut c, Request::StartMaster), code::REFUSED_IN_STATE);
        ok(&mut c, Request::Electrify);
        assert_eq!(c.state(), ControllerState::Disabled);
        assert_eq!(fails(&mut c, Request::GrpPowerOn), code::REFUSED_IN_STATE);
        assert_eq!(fails(&mut c, Request::MoveL(pose(0.0, 0.0, 0.0))), code::REFUSED_IN_STATE);
        ok(&mut c, Request::StartMaster);
        ok(&mut c, Request::GrpPowerOn);
        assert_eq!(c.state(), ControllerState::Standby);
        assert_eq!(ok(&mut c, Request::ReadCurFSM), vec![33.0]);
        assert_eq!(fails(&mut c, Request::CloseMaster), code::REFUSED_IN_STATE);
        ok(&mut c, Request::GrpPowerOff);
        assert_eq!(c.state(), ControllerState::Disabled);
        ok(&mut c, Request::CloseMaster);
        assert_eq!(fails(&mut c, Request::GrpPowerOn), code::REFUSED_IN_STATE);
        assert_eq!(c.counters().refused, 6);
    }

    #[test]
    fn move_l_reaches_its_target_and_is_refused_while_moving() {
        let mut c = standby();
        let target = pose(12.0, -5.0, 100.0);
        ok(&mut c, Request::MoveL(target));
        assert_eq!(c.state(), ControllerState::Moving);
        assert_eq!(c.commanded_pose(), target);
        assert_eq!(fails(&mut c, Request::MoveL(pose(0.0, 0.0, 100.0))), code::REFUSED_IN_STATE);
        assert_eq!(fails(&mut c, Request::SetPoseTrackingState { tracking: true }), code::REFUSED_IN_STATE);
        let limits = c.limits();
        assert_eq!(fails(&mut c, Request::SetMovePcsMotionLimits(limits)), code::REFUSED_IN_STATE);
        // 2 mm at 250 mm/s^2: 2 sqrt(2 / 250) = 0.179 s.
        run(&mut c, 0.17);
        assert_eq!(c.state(), ControllerState::Moving);
        run(&mut c, 0.015);
        assert_eq!(c.state(), ControllerState::Standby);
        assert_eq!(c.actual_pose(), target);
        let v = ok(&mut c, Request::ReadActPos);
        assert_eq!(v.len(), 24);
        assert_eq!(&v[..6], &[0.0; 6]);
        assert_eq!(&v[6..9], &target.position.0);
        assert!(c.flags().in_position && !c.flags().moving);
    }

    #[test]
    fn rotation_changes_are_refused() {
        let mut c = standby();
        let mut p = pose(11.0, -5.0, 100.0);
        p.rotation_deg[2] = 5.0;
        assert_eq!(fails(&mut c, Request::MoveL(p)), code::ROTATION_NOT_SUPPORTED);
        // -180 is 180.
        p.rotation_deg = [-180.0, 0.0, 360.0];
        ok(&mut c, Request::MoveL(p));
    }

    #[test]
    fn a_target_outside_the_safe_space_stops_the_arm_until_reset() {
        let mut c = standby();
        let space = space_around(&c, 5.0);
        ok(&mut c, Request::SetPcsSafeSpaceLimit(space));
        ok(&mut c, Request::SetPoseTrackingState { tracking: true });
        ok(&mut c, Request::SetUpdateTrackingPose(pose(14.0, -5.0, 100.0)));
        run(&mut c, 0.1);
        assert!(c.velocity_mm_s().norm() > 10.0);
        let p_refused = c.actual_pose().position;
        assert_eq!(fails(&mut c, Request::SetUpdateTrackingPose(pose(15.5, -5.0, 100.0))), code::OUTSIDE_SAFE_SPACE);
        assert_eq!(c.state(), ControllerState::OutOfSafeSpace);
        assert_eq!(c.flags().error_code, code::OUTSIDE_SAFE_SPACE);
        assert_eq!(fails(&mut c, Request::GrpReset), code::REFUSED_IN_STATE, "reset while still braking");
        // Braking at the built-in 250 mm/s^2 from v: done within v / a.
        let v = c.velocity_mm_s().norm();
        run(&mut c, v / 250.0 + 0.002);
        assert!(c.velocity_mm_s() == WorldMm::ZERO);
        let travelled = (c.actual_pose().position - p_refused).norm();
        assert!(travelled <= v * v / 500.0 + 1e-3, "braked over {travelled} mm");
        assert!(space.contains(c.actual_pose().position));
        assert_eq!(c.state(), ControllerState::OutOfSafeSpace, "latched");
        assert_eq!(fails(&mut c, Request::MoveL(pose(11.0, -5.0, 100.0))), code::REFUSED_IN_STATE);
        assert_eq!(fails(&mut c, Request::SetUpdateTrackingPose(pose(11.0, -5.0, 100.0))), code::REFUSED_IN_STATE);
        ok(&mut c, Request::GrpReset);
        assert_eq!(c.state(), ControllerState::Standby);
        // A MoveL outside from standby is refused the same way.
        assert_eq!(fails(&mut c, Request::MoveL(pose(10.0, -5.0, 106.0))), code::OUTSIDE_SAFE_SPACE);
        assert_eq!(c.state(), ControllerState::OutOfSafeSpace);
        assert_eq!(c.counters().safe_space_stops, 2);
    }

    #[test]
    fn safe_space_must_hold_the_arm_and_be_a_box() {
        let mut c = standby();
        let far = SafeSpace { min: WorldMm([50.0; 3]), max: WorldMm([60.0; 3]) };
        assert_eq!(fails(&mut c, Request::SetPcsSafeSpaceLimit(far)), code::OUTSIDE_SAFE_SPACE);
        let inverted = SafeSpace { min: WorldMm([1.0; 3]), max: WorldMm([0.0; 3]) };
        assert_eq!(fails(&mut c, Request::SetPcsSafeSpaceLimit(inverted)), code::BAD_REQUEST);
        assert_eq!(c.safe_space(), None);
        assert_eq!(c.state(), ControllerState::Standby);
    }

    #[test]
    fn motion_limits_can_only_be_lowered() {
        let mut c = standby();
        let up = MotionLimits { max_speed_mm_s: 60.0, max_accel_mm_s2: 250.0 };
        assert_eq!(fails(&mut c, Request::SetMovePcsMotionLimits(up)), code::MOTION_LIMIT_EXCEEDED);
        let zero = MotionLimits { max_speed_mm_s: 0.0, max_accel_mm_s2: 250.0 };
        assert_eq!(fails(&mut c, Request::SetMovePcsMotionLimits(zero)), code::BAD_REQUEST);
        let low = MotionLimits { max_speed_mm_s: 5.0, max_accel_mm_s2: 100.0 };
        ok(&mut c, Request::SetMovePcsMotionLimits(low));
        assert_eq!(c.limits(), low);
        // 20 mm at 5 mm/s, 100 mm/s^2: 4.05 s; the speed never above 5 mm/s.
        ok(&mut c, Request::MoveL(pose(30.0, -5.0, 100.0)));
        let mut top: f64 = 0.0;
        for _ in 0..4000 {
            c.tick(DT);
            top = top.max(c.velocity_mm_s().norm());
        }
        assert!(top <= 5.0 + 1e-9, "{top}");
        assert_eq!(c.state(), ControllerState::Moving);
        run(&mut c, 0.06);
        assert_eq!(c.state(), ControllerState::Standby);
    }

    #[test]
    fn tracking_follows_targets_and_the_watchdog_stops_it() {
        let mut c = standby();
        assert_eq!(fails(&mut c, Request::SetUpdateTrackingPose(pose(10.0, -5.0, 100.0))), code::REFUSED_IN_STATE);
        ok(&mut c, Request::SetPoseTrackingStopTimeOut { timeout_s: 0.2 });
        ok(&mut c, Request::SetPoseTrackingState { tracking: true });
        assert_eq!(c.state(), ControllerState::Moving);
        // Targets every 10 ms for 0.5 s along a 5 mm/s ramp: no watchdog.
        for k in 0..50 {
            let x = 10.0 + 0.05 * k as f64;
            ok(&mut c, Request::SetUpdateTrackingPose(pose(x, -5.0, 100.0)));
            run(&mut c, 0.01);
        }
        assert_eq!(c.counters().watchdog_stops, 0);
        assert_eq!(c.state(), ControllerState::Moving);
        let lag = 12.45 - c.actual_pose().position.0[0];
        assert!(lag > 0.0 && lag < 0.2, "lag {lag} mm");
        // Then silence: stopped 0.2 s after the last target, not before.
        run(&mut c, 0.18);
        assert_eq!(c.counters().watchdog_stops, 0);
        run(&mut c, 0.04);
        assert_eq!(c.counters().watchdog_stops, 1);
        assert!(matches!(c.state(), ControllerState::Stopping | ControllerState::Standby));
        run(&mut c, 0.05);
        assert_eq!(c.state(), ControllerState::Standby);
        assert!(c.velocity_mm_s() == WorldMm::ZERO);
        assert_eq!(fails(&mut c, Request::SetUpdateTrackingPose(pose(13.0, -5.0, 100.0))), code::REFUSED_IN_STATE);
        assert_eq!(fails(&mut c, Request::SetPoseTrackingStopTimeOut { timeout_s: 0.0 }), code::BAD_REQUEST);
    }

    #[test]
    fn leaving_tracking_and_grp_stop_are_controlled_stops() {
        let mut c = standby();
        ok(&mut c, Request::SetPoseTrackingState { tracking: true });
        ok(&mut c, Request::SetUpdateTrackingPose(pose(30.0, -5.0, 100.0)));
        run(&mut c, 0.3);
        ok(&mut c, Request::SetPoseTrackingState { tracking: false });
        assert_eq!(c.state(), ControllerState::Stopping);
        assert_eq!(fails(&mut c, Request::MoveL(pose(0.0, 0.0, 100.0))), code::REFUSED_IN_STATE);
        run(&mut c, 0.25);
        assert_eq!(c.state(), ControllerState::Standby);
        assert!(c.flags().in_position, "commanded follows the stop");

        ok(&mut c, Request::MoveL(pose(0.0, -5.0, 100.0)));
        run(&mut c, 0.2);
        ok(&mut c, Request::GrpStop);
        assert_eq!(c.state(), ControllerState::Stopping);
        run(&mut c, 0.21);
        assert_eq!(c.state(), ControllerState::Standby);
    }

    #[test]
    fn emergency_stop_brakes_in_bounded_time_and_latches() {
        let mut c = standby();
        ok(&mut c, Request::SetMovePcsMotionLimits(MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 100.0 }));
        ok(&mut c, Request::MoveL(pose(60.0, -5.0, 100.0)));
        run(&mut c, 0.8);
        assert!((c.velocity_mm_s().norm() - 50.0).abs() < 1e-6);
        ok(&mut c, Request::EStop);
        assert_eq!(c.state(), ControllerState::EmergencyStop);
        // Braking starts on the next tick, at the e-stop's 2500 mm/s^2 (not
        // the lowered 100): 50 mm/s stops within 20 ms.
        let mut prev = c.velocity_mm_s().norm();
        let mut ticks = 0;
        while c.velocity_mm_s() != WorldMm::ZERO {
            c.tick(DT);
            let v = c.velocity_mm_s().norm();
            assert!(v < prev, "speed did not drop at tick {ticks}");
            prev = v;
            ticks += 1;
            assert!(ticks <= 21, "still moving after {ticks} ms");
        }
        assert!(ticks >= 19);
        assert!(!c.flags().enabled && c.flags().emergency_stop);
        // Latched: nothing from the motion connection undoes it.
        for r in [Request::GrpReset, Request::GrpPowerOn, Request::MoveL(pose(10.0, -5.0, 100.0))] {
            assert_eq!(fails(&mut c, r), code::REFUSED_IN_STATE, "{r:?}");
        }
        run(&mut c, 1.0);
        assert_eq!(c.state(), ControllerState::EmergencyStop);
        assert_eq!(fails(&mut c, Request::GrpPowerOn), code::REFUSED_IN_STATE);
        ok(&mut c, Request::EStopReset);
        assert_eq!(c.state(), ControllerState::Disabled);
        ok(&mut c, Request::GrpPowerOn);
        assert_eq!(c.state(), ControllerState::Standby);
    }

    #[test]
    fn later_requests_never_soften_an_emergency_stop() {
        let mut c = standby();
        ok(&mut c, Request::SetMovePcsMotionLimits(MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 100.0 }));
        ok(&mut c, Request::MoveL(pose(60.0, -5.0, 100.0)));
        run(&mut c, 0.8);
        ok(&mut c, Request::EStop);
        // A fault and a power-off asked for mid-brake (at the lowered 100
        // mm/s^2, without disabling) do not slow the brake or keep the motors on.
        ok(&mut c, Request::SimFault { code: 30002 });
        ok(&mut c, Request::GrpPowerOff);
        run(&mut c, 0.202);
        assert_eq!(c.velocity_mm_s(), WorldMm::ZERO, "still braking: not at the built-in 250 mm/s^2");
        assert!(!c.flags().enabled);
    }

    #[test]
    fn black_out_freezes_the_pose_at_once() {
        let mut c = standby();
        ok(&mut c, Request::MoveL(pose(30.0, -5.0, 100.0)));
        run(&mut c, 0.3);
        assert!(c.velocity_mm_s().norm() > 40.0);
        ok(&mut c, Request::BlackOut);
        let frozen = c.actual_pose();
        assert_eq!(c.state(), ControllerState::PowerCut);
        run(&mut c, 0.5);
        assert_eq!(c.actual_pose(), frozen);
        assert_eq!(c.telemetry().velocity_mm_s, WorldMm::ZERO);
        assert_eq!(c.telemetry().state, 7);
        // Back up from scratch.
        assert_eq!(fails(&mut c, Request::GrpPowerOn), code::REFUSED_IN_STATE);
        for r in [Request::Electrify, Request::StartMaster, Request::GrpPowerOn] {
            ok(&mut c, r);
        }
        assert_eq!(c.state(), ControllerState::Standby);
        assert_eq!(c.actual_pose(), frozen);
    }

    #[test]
    fn the_power_input_holds_everything_off_until_restored() {
        let mut c = standby();
        ok(&mut c, Request::PowerCut);
        assert_eq!(c.state(), ControllerState::PowerCut);
        assert_eq!(fails(&mut c, Request::Electrify), code::REFUSED_IN_STATE);
        assert_eq!(ok(&mut c, Request::ReadCurFSM), vec![7.0], "reads still answered");
        ok(&mut c, Request::PowerRestore);
        assert_eq!(c.state(), ControllerState::PowerCut);
        ok(&mut c, Request::Electrify);
        assert_eq!(c.state(), ControllerState::Disabled);
    }

    #[test]
    fn a_servo_fault_stops_the_arm_until_reset() {
        let mut c = standby();
        ok(&mut c, Request::MoveL(pose(30.0, -5.0, 100.0)));
        run(&mut c, 0.1);
        ok(&mut c, Request::SimFault { code: 30001 });
        assert_eq!(c.state(), ControllerState::Error);
        assert_eq!(c.flags().error_code, 30001);
        run(&mut c, 0.2);
        assert!(c.velocity_mm_s() == WorldMm::ZERO);
        assert_eq!(c.state(), ControllerState::Error);
        assert_eq!(fails(&mut c, Request::GrpPowerOn), code::REFUSED_IN_STATE);
        ok(&mut c, Request::GrpReset);
        assert_eq!(c.state(), ControllerState::Standby);
    }

    #[test]
    fn telemetry_carries_time_poses_and_state() {
        let mut c = ArmController::new(&config(), 1_000_000_000).unwrap();
        for r in [Request::ConnectToBox, Request::Electrify, Request::StartMaster, Request::GrpPowerOn] {
            ok(&mut c, r);
        }
        ok(&mut c, Request::MoveL(pose(20.0, -5.0, 100.0)));
        run(&mut c, 0.1);
        let t = c.telemetry();
        assert_eq!(t.t_ns, 1_100_000_000);
        assert_eq!(t.tick, 100);
        assert_eq!(t.commanded.position, WorldMm([20.0, -5.0, 100.0]));
        assert!((t.actual.position.0[0] - (10.0 + 0.5 * 250.0 * 0.01)).abs() < 1e-6);
        assert!((t.velocity_mm_s.0[0] - 25.0).abs() < 1e-6);
        assert_eq!(t.state, 25);
    }

    #[test]
    fn bad_configs_are_refused() {
        let bad = Robot { max_accel_mm_s2: 0.0, ..Robot::default() };
        assert!(matches!(ArmController::new(&bad, 0), Err(ControllerConfigError::BadLimits { .. })));
        let bad = Robot { start_position_mm: [f64::NAN, 0.0, 0.0], ..Robot::default() };
        assert_eq!(ArmController::new(&bad, 0).unwrap_err(), ControllerConfigError::BadStartPose);
    }
}
