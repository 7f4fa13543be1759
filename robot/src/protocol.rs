//! The arm's ASCII protocol, both ways: typed requests and replies, parsed
//! and formatted.
//!
//! The framing is the Han's Robot Elfin controller's (see `robot/PROTOCOL.md`):
//! a request is `Name,arg1,...,argN,;`, a reply `Name,OK,v1,...,vn,;` or
//! `Name,Fail,<code>,;`. The `;` ends a
//! message, so line ends are not needed; whitespace around fields and between
//! messages (a CRLF a terminal adds) is ignored. The simulator parses requests
//! and formats replies; the driver does the reverse, so both directions live
//! here and are tested against each other.
//!
//! Reply values are kept as text: what they mean depends on the command, and
//! a real controller may answer with fields this simulator never sends. The
//! typed payloads ([`ActualPosition`], [`CommandedPosition`],
//! [`RobotStateFlags`]) read them.

use crate::trajectory::MotionLimits;
use std::io::{self, BufRead};
use std::str::FromStr;
use wire::{Pose, WorldMm};

/// The Elfin controller's command port.
pub const DEFAULT_PORT: u16 = 10003;

/// The robot id argument: one arm per control box.
pub const ROBOT_ID: u32 = 0;

/// Longest message either side accepts, bytes. The longest real message
/// (`ReadActPos`'s reply, 24 numbers) is well under 1 kB.
pub const MAX_MESSAGE_BYTES: usize = 4096;

/// The codes a `Fail` reply carries. 20018 is the controller's own code; the
/// others are the simulator's (the real codes are not public).
pub mod code {
    /// Malformed request: syntax, argument count, robot id, a number that is
    /// not finite, an argument out of its range.
    pub const BAD_REQUEST: u32 = 20001;
    /// A command name the controller does not implement.
    pub const UNKNOWN_COMMAND: u32 = 20002;
    /// Refused in the current state (the controller's own code).
    pub const REFUSED_IN_STATE: u32 = 20018;
    /// A target outside the controller's safe space (level 2).
    pub const OUTSIDE_SAFE_SPACE: u32 = 20020;
    /// Motion limits above the controller's built-in limits.
    pub const MOTION_LIMIT_EXCEEDED: u32 = 20021;
    /// A target whose tool rotation differs from the held rotation (the
    /// simulated arm translates only).
    pub const ROTATION_NOT_SUPPORTED: u32 = 20022;

    /// A few words for a code, for error messages.
    pub fn describe(code: u32) -> &'static str {
        match code {
            BAD_REQUEST => "malformed request",
            UNKNOWN_COMMAND => "unknown command",
            REFUSED_IN_STATE => "refused in the current state",
            OUTSIDE_SAFE_SPACE => "target outside the safe space",
            MOTION_LIMIT_EXCEEDED => "motion limit above the controller's built-in limit",
            ROTATION_NOT_SUPPORTED => "rotation change not supported",
            _ => "controller error",
        }
    }
}

/// The controller-side workspace (level 2): an axis-aligned box in the base
/// frame, inclusive of its faces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeSpace {
    pub min: WorldMm,
    pub max: WorldMm,
}

impl SafeSpace {
    /// Finite, and `min <= max` on every axis.
    pub fn is_valid(&self) -> bool {
        self.min.is_finite() && self.max.is_finite() && (0..3).all(|a| self.min.0[a] <= self.max.0[a])
    }

    pub fn contains(&self, p: WorldMm) -> bool {
        p.is_finite() && (0..3).all(|a| p.0[a] >= self.min.0[a] && p.0[a] <= self.max.0[a])
    }
}

impl From<wire::SafeWorkspace> for SafeSpace {
    /// The box as the controller takes it (level 2 loads it).
    fn from(w: wire::SafeWorkspace) -> SafeSpace {
        let h = WorldMm(w.half_mm);
        SafeSpace { min: w.centre - h, max: w.centre + h }
    }
}

/// One request, as the driver sends it and the controller handles it.
///
/// The last five are the simulator's stand-ins for hardware inputs (the
/// e-stop button, the mains switch, a servo fault); a real controller does
/// not know them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    ConnectToBox,
    /// 48 V on.
    Electrify,
    /// Arm power off: motors off, brakes on, the pose frozen.
    BlackOut,
    StartMaster,
    CloseMaster,
    /// Enable the motors.
    GrpPowerOn,
    /// Disable the motors (after a controlled stop if moving).
    GrpPowerOff,
    /// Clear an error or out-of-safe-space state.
    GrpReset,
    /// Controlled stop of any motion.
    GrpStop,
    /// One straight move to a pose (mm, deg).
    MoveL(Pose),
    SetPcsSafeSpaceLimit(SafeSpace),
    SetMovePcsMotionLimits(MotionLimits),
    /// Enter (`true`) or leave (`false`) pose tracking.
    SetPoseTrackingState {
        tracking: bool,
    },
    /// A new target for pose tracking.
    SetUpdateTrackingPose(Pose),
    /// The tracking watchdog: no target for this long stops the arm.
    SetPoseTrackingStopTimeOut {
        timeout_s: f64,
    },
    ReadActPos,
    ReadCmdPos,
    ReadRobotState,
    ReadCurFSM,
    /// Stand-in: the emergency-stop button pressed (latches).
    EStop,
    /// Stand-in: the emergency-stop button released.
    EStopReset,
    /// Stand-in: the mains switch opened (everything off until restored).
    PowerCut,
    /// Stand-in: the mains switch closed again.
    PowerRestore,
    /// Stand-in: a servo fault with this code (error state until reset).
    SimFault {
        code: u32,
    },
}

/// How a command's fields look on the wire.
struct Spec {
    name: &'static str,
    /// Whether the first argument is the robot id.
    robot_id: bool,
    /// Names of the numeric arguments after the robot id, for error messages.
    args: &'static [&'static str],
}

const POSE_ARGS: &[&str] = &["x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg"];
const fn spec(name: &'static str, robot_id: bool, args: &'static [&'static str]) -> Spec {
    Spec { name, robot_id, args }
}
const SPECS: &[Spec] = &[
    spec("ConnectToBox", false, &[]),
    spec("Electrify", false, &[]),
    spec("BlackOut", false, &[]),
    spec("StartMaster", false, &[]),
    spec("CloseMaster", false, &[]),
    spec("GrpPowerOn", true, &[]),
    spec("GrpPowerOff", true, &[]),
    spec("GrpReset", true, &[]),
    spec("GrpStop", true, &[]),
    spec("MoveL", true, POSE_ARGS),
    spec("SetPcsSafeSpaceLimit", true, &["x_min_mm", "x_max_mm", "y_min_mm", "y_max_mm", "z_min_mm", "z_max_mm"]),
    spec("SetMovePcsMotionLimits", true, &["max_speed_mm_s", "max_accel_mm_s2"]),
    spec("SetPoseTrackingState", true, &["state"]),
    spec("SetUpdateTrackingPose", true, POSE_ARGS),
    spec("SetPoseTrackingStopTimeOut", true, &["timeout_s"]),
    spec("ReadActPos", true, &[]),
    spec("ReadCmdPos", true, &[]),
    spec("ReadRobotState", true, &[]),
    spec("ReadCurFSM", true, &[]),
    spec("EStop", false, &[]),
    spec("EStopReset", false, &[]),
    spec("PowerCut", false, &[]),
    spec("PowerRestore", false, &[]),
    spec("SimFault", false, &["code"]),
];

fn find_spec(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.name == name)
}

/// Why a message could not be read. Every variant is answered by the
/// controller with a `Fail` reply carrying [`ProtocolError::code`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error("empty message")]
    Empty,
    #[error("message does not end with \",;\": {0:?}")]
    MissingTerminator(String),
    #[error("field {index} of {message:?} is empty")]
    EmptyField { message: String, index: usize },
    #[error("unknown command {0:?}")]
    UnknownCommand(String),
    #[error("{command} takes {expected} argument(s), found {found}")]
    WrongArgumentCount { command: &'static str, expected: usize, found: usize },
    #[error("{command}: the robot id must be 0, found {found:?}")]
    BadRobotId { command: &'static str, found: String },
    #[error("{command}: argument {name} must be {expected}, found {found:?}")]
    BadArgument { command: &'static str, name: &'static str, expected: &'static str, found: String },
    #[error("reply status must be OK or Fail, found {0:?}")]
    BadStatus(String),
    #[error("{command}: a Fail reply must carry one numeric error code, found {found:?}")]
    BadFailCode { command: String, found: String },
    #[error("message longer than {MAX_MESSAGE_BYTES} bytes")]
    TooLong,
    #[error("message is not UTF-8 text")]
    NotText,
}

impl ProtocolError {
    /// The `Fail` code the controller answers this error with.
    pub fn code(&self) -> u32 {
        match self {
            ProtocolError::UnknownCommand(_) => code::UNKNOWN_COMMAND,
            _ => code::BAD_REQUEST,
        }
    }
}

/// Splits `Name,f1,...,fn,;` into trimmed fields; refuses anything else.
fn split_fields(text: &str) -> Result<Vec<&str>, ProtocolError> {
    let t = text.trim();
    if t.is_empty() {
        return Err(ProtocolError::Empty);
    }
    let body = t.strip_suffix(';').ok_or_else(|| ProtocolError::MissingTerminator(t.to_string()))?;
    let body = body.trim_end().strip_suffix(',').ok_or_else(|| ProtocolError::MissingTerminator(t.to_string()))?;
    let fields: Vec<&str> = body.split(',').map(str::trim).collect();
    if let Some(index) = fields.iter().position(|f| f.is_empty()) {
        return Err(ProtocolError::EmptyField { message: t.to_string(), index });
    }
    if fields.iter().any(|f| f.contains(';')) {
        return Err(ProtocolError::MissingTerminator(t.to_string()));
    }
    Ok(fields)
}

fn finite(command: &'static str, name: &'static str, text: &str) -> Result<f64, ProtocolError> {
    match f64::from_str(text) {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(ProtocolError::BadArgument { command, name, expected: "a finite number", found: text.to_string() }),
    }
}

fn pose_from(v: &[f64]) -> Pose {
    Pose { position: WorldMm([v[0], v[1], v[2]]), rotation_deg: [v[3], v[4], v[5]] }
}

fn pose_values(p: &Pose) -> Vec<f64> {
    let [x, y, z] = p.position.0;
    let [rx, ry, rz] = p.rotation_deg;
    vec![x, y, z, rx, ry, rz]
}

impl Request {
    /// The command name on the wire.
    pub fn name(&self) -> &'static str {
        self.spec().name
    }

    /// Whether this is one of the simulator's stand-ins for hardware inputs.
    pub fn is_stand_in(&self) -> bool {
        matches!(self, Request::EStop | Request::EStopReset | Request::PowerCut | Request::PowerRestore | Request::SimFault { .. })
    }

    /// Whether this only reads the controller's state.
    pub fn is_read(&self) -> bool {
        matches!(self, Request::ReadActPos | Request::ReadCmdPos | Request::ReadRobotState | Request::ReadCurFSM)
    }

    fn spec(&self) -> &'static Spec {
        let name = match self {
            Request::ConnectToBox => "ConnectToBox",
            Request::Electrify => "Electrify",
            Request::BlackOut => "BlackOut",
            Request::StartMaster => "StartMaster",
            Request::CloseMaster => "CloseMaster",
            Request::GrpPowerOn => "GrpPowerOn",
            Request::GrpPowerOff => "GrpPowerOff",
            Request::GrpReset => "GrpReset",
            Request::GrpStop => "GrpStop",
            Request::MoveL(_) => "MoveL",
            Request::SetPcsSafeSpaceLimit(_) => "SetPcsSafeSpaceLimit",
            Request::SetMovePcsMotionLimits(_) => "SetMovePcsMotionLimits",
            Request::SetPoseTrackingState { .. } => "SetPoseTrackingState",
            Request::SetUpdateTrackingPose(_) => "SetUpdateTrackingPose",
            Request::SetPoseTrackingStopTimeOut { .. } => "SetPoseTrackingStopTimeOut",
            Request::ReadActPos => "ReadActPos",
            Request::ReadCmdPos => "ReadCmdPos",
            Request::ReadRobotState => "ReadRobotState",
            Request::ReadCurFSM => "ReadCurFSM",
            Request::EStop => "EStop",
            Request::EStopReset => "EStopReset",
            Request::PowerCut => "PowerCut",
            Request::PowerRestore => "PowerRestore",
            Request::SimFault { .. } => "SimFault",
        };
        find_spec(name).expect("every request has a spec")
    }

    /// The numeric arguments after the robot id, in wire order.
    fn args(&self) -> Vec<f64> {
        match self {
            Request::MoveL(p) | Request::SetUpdateTrackingPose(p) => pose_values(p),
            Request::SetPcsSafeSpaceLimit(s) => {
                vec![s.min.0[0], s.max.0[0], s.min.0[1], s.max.0[1], s.min.0[2], s.max.0[2]]
            }
            Request::SetMovePcsMotionLimits(l) => vec![l.max_speed_mm_s, l.max_accel_mm_s2],
            Request::SetPoseTrackingState { tracking } => vec![if *tracking { 1.0 } else { 0.0 }],
            Request::SetPoseTrackingStopTimeOut { timeout_s } => vec![*timeout_s],
            Request::SimFault { code } => vec![*code as f64],
            _ => Vec::new(),
        }
    }

    /// The request on the wire, `Name,args,;` (no line end).
    pub fn format(&self) -> String {
        let spec = self.spec();
        let mut s = String::from(spec.name);
        if spec.robot_id {
            s.push_str(&format!(",{ROBOT_ID}"));
        }
        for v in self.args() {
            s.push_str(&format!(",{v}"));
        }
        s.push_str(",;");
        s
    }

    /// Reads one request. Arguments must be finite numbers; flags 0 or 1.
    pub fn parse(text: &str) -> Result<Request, ProtocolError> {
        let fields = split_fields(text)?;
        let spec = find_spec(fields[0]).ok_or_else(|| ProtocolError::UnknownCommand(fields[0].to_string()))?;
        let mut rest = &fields[1..];
        let expected = spec.args.len() + spec.robot_id as usize;
        if rest.len() != expected {
            return Err(ProtocolError::WrongArgumentCount { command: spec.name, expected, found: rest.len() });
        }
        if spec.robot_id {
            if rest[0].parse::<u32>() != Ok(ROBOT_ID) {
                return Err(ProtocolError::BadRobotId { command: spec.name, found: rest[0].to_string() });
            }
            rest = &rest[1..];
        }
        let mut v = Vec::with_capacity(rest.len());
        for (text, name) in rest.iter().zip(spec.args) {
            v.push(finite(spec.name, name, text)?);
        }
        let bad = |name: &'static str, expected: &'static str, found: &str| ProtocolError::BadArgument {
            command: spec.name,
            name,
            expected,
            found: found.to_string(),
        };
        Ok(match spec.name {
            "ConnectToBox" => Request::ConnectToBox,
            "Electrify" => Request::Electrify,
            "BlackOut" => Request::BlackOut,
            "StartMaster" => Request::StartMaster,
            "CloseMaster" => Request::CloseMaster,
            "GrpPowerOn" => Request::GrpPowerOn,
            "GrpPowerOff" => Request::GrpPowerOff,
            "GrpReset" => Request::GrpReset,
            "GrpStop" => Request::GrpStop,
            "MoveL" => Request::MoveL(pose_from(&v)),
            "SetPcsSafeSpaceLimit" => Request::SetPcsSafeSpaceLimit(SafeSpace { min: WorldMm([v[0], v[2], v[4]]), max: WorldMm([v[1], v[3], v[5]]) }),
            "SetMovePcsMotionLimits" => Request::SetMovePcsMotionLimits(MotionLimits { max_speed_mm_s: v[0], max_accel_mm_s2: v[1] }),
            "SetPoseTrackingState" => match v[0] {
                0.0 => Request::SetPoseTrackingState { tracking: false },
                1.0 => Request::SetPoseTrackingState { tracking: true },
                _ => return Err(bad("state", "0 or 1", rest[0])),
            },
            "SetUpdateTrackingPose" => Request::SetUpdateTrackingPose(pose_from(&v)),
            "SetPoseTrackingStopTimeOut" => Request::SetPoseTrackingStopTimeOut { timeout_s: v[0] },
            "ReadActPos" => Request::ReadActPos,
            "ReadCmdPos" => Request::ReadCmdPos,
            "ReadRobotState" => Request::ReadRobotState,
            "ReadCurFSM" => Request::ReadCurFSM,
            "EStop" => Request::EStop,
            "EStopReset" => Request::EStopReset,
            "PowerCut" => Request::PowerCut,
            "PowerRestore" => Request::PowerRestore,
            "SimFault" => match rest[0].parse::<u32>() {
                Ok(code) if code > 0 => Request::SimFault { code },
                _ => return Err(bad("code", "a positive integer", rest[0])),
            },
            _ => unreachable!("every spec is matched"),
        })
    }
}

impl std::fmt::Display for Request {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.format())
    }
}

impl FromStr for Request {
    type Err = ProtocolError;
    fn from_str(s: &str) -> Result<Request, ProtocolError> {
        Request::parse(s)
    }
}

/// One reply: the command it answers, then its values or a failure code.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    Ok { command: String, values: Vec<String> },
    Fail { command: String, code: u32 },
}

impl Reply {
    /// A success reply with numeric values (formatted so they parse back exactly).
    pub fn ok(command: &str, values: &[f64]) -> Reply {
        Reply::Ok { command: command.to_string(), values: values.iter().map(|v| v.to_string()).collect() }
    }

    pub fn fail(command: &str, code: u32) -> Reply {
        Reply::Fail { command: command.to_string(), code }
    }

    /// The reply to a request that could not be read: it names the command
    /// when the first field looks like one (else `Error`) and carries the
    /// error's code.
    pub fn to_bad_request(text: &str, error: &ProtocolError) -> Reply {
        let first = text.trim().split([',', ';']).next().unwrap_or("").trim();
        let looks_like_name = !first.is_empty() && first.len() <= 64 && first.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        Reply::fail(if looks_like_name { first } else { "Error" }, error.code())
    }

    pub fn command(&self) -> &str {
        match self {
            Reply::Ok { command, .. } | Reply::Fail { command, .. } => command,
        }
    }

    /// The reply on the wire, `Name,OK,v1,...,;` or `Name,Fail,code,;` (no line end).
    pub fn format(&self) -> String {
        match self {
            Reply::Ok { command, values } => {
                let mut s = format!("{command},OK,");
                for v in values {
                    s.push_str(v);
                    s.push(',');
                }
                s.push(';');
                s
            }
            Reply::Fail { command, code } => format!("{command},Fail,{code},;"),
        }
    }

    pub fn parse(text: &str) -> Result<Reply, ProtocolError> {
        let fields = split_fields(text)?;
        let command = fields[0].to_string();
        match fields.get(1).copied() {
            Some("OK") => Ok(Reply::Ok { command, values: fields[2..].iter().map(|s| s.to_string()).collect() }),
            Some("Fail") => match &fields[2..] {
                [c] => match c.parse::<u32>() {
                    Ok(code) => Ok(Reply::Fail { command, code }),
                    Err(_) => Err(ProtocolError::BadFailCode { command, found: c.to_string() }),
                },
                other => Err(ProtocolError::BadFailCode { command, found: other.join(",") }),
            },
            other => Err(ProtocolError::BadStatus(other.unwrap_or("").to_string())),
        }
    }

    /// The values as numbers, or which one is not a finite number.
    pub fn numbers(&self) -> Result<Vec<f64>, String> {
        match self {
            Reply::Ok { values, .. } => values.iter().map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| v.clone())).collect(),
            Reply::Fail { .. } => Ok(Vec::new()),
        }
    }
}

impl std::fmt::Display for Reply {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.format())
    }
}

impl FromStr for Reply {
    type Err = ProtocolError;
    fn from_str(s: &str) -> Result<Reply, ProtocolError> {
        Reply::parse(s)
    }
}

/// `ReadActPos`'s 24 values: joints J1..J6 (deg; the simulator has no
/// kinematics and reports zeros), the tool pose X Y Z (mm) Rx Ry Rz (deg) in
/// the base frame, the TCP definition (X..Rz of the tool relative to the
/// flange) and the UCS (the user frame relative to the base). The simulator's
/// TCP and UCS are zeros: tool at the flange, user frame = base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActualPosition {
    pub joints_deg: [f64; 6],
    pub pose: Pose,
    pub tcp: [f64; 6],
    pub ucs: [f64; 6],
}

impl ActualPosition {
    pub const VALUES: usize = 24;

    /// What the simulator reports for a pose.
    pub fn of_pose(pose: Pose) -> ActualPosition {
        ActualPosition { joints_deg: [0.0; 6], pose, tcp: [0.0; 6], ucs: [0.0; 6] }
    }

    pub fn to_values(&self) -> Vec<f64> {
        let mut v = self.joints_deg.to_vec();
        v.extend(pose_values(&self.pose));
        v.extend(self.tcp);
        v.extend(self.ucs);
        v
    }

    /// Reads the values; extra trailing values are ignored (a newer
    /// controller may add some), fewer than 24 is an error.
    pub fn from_values(v: &[f64]) -> Option<ActualPosition> {
        if v.len() < Self::VALUES {
            return None;
        }
        let six = |at: usize| -> [f64; 6] { v[at..at + 6].try_into().expect("six values") };
        Some(ActualPosition { joints_deg: six(0), pose: pose_from(&v[6..12]), tcp: six(12), ucs: six(18) })
    }
}

/// `ReadCmdPos`'s 12 values: commanded joints J1..J6 (zeros in the
/// simulator), then the commanded tool pose X Y Z Rx Ry Rz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandedPosition {
    pub joints_deg: [f64; 6],
    pub pose: Pose,
}

impl CommandedPosition {
    pub const VALUES: usize = 12;

    pub fn to_values(&self) -> Vec<f64> {
        let mut v = self.joints_deg.to_vec();
        v.extend(pose_values(&self.pose));
        v
    }

    pub fn from_values(v: &[f64]) -> Option<CommandedPosition> {
        if v.len() < Self::VALUES {
            return None;
        }
        Some(CommandedPosition { joints_deg: v[0..6].try_into().expect("six values"), pose: pose_from(&v[6..12]) })
    }
}

/// `ReadRobotState`'s 13 values, in the controller's order. Each flag is
/// sent as 0 or 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RobotStateFlags {
    /// The arm is moving (a motion, or a stop, in progress).
    pub moving: bool,
    /// Motors enabled.
    pub enabled: bool,
    /// In an error or out-of-safe-space state.
    pub error: bool,
    /// The error's code (0 without error).
    pub error_code: u32,
    /// The joint that raised the error (always 0 here).
    pub error_axis: u32,
    /// Brakes released (motors holding the arm).
    pub brake_open: bool,
    pub paused: bool,
    /// The emergency stop is latched.
    pub emergency_stop: bool,
    pub safety_guard: bool,
    /// 48 V on.
    pub electrified: bool,
    pub box_connected: bool,
    /// No move command in progress.
    pub blending_done: bool,
    /// At rest at the commanded pose.
    pub in_position: bool,
}

impl RobotStateFlags {
    pub const VALUES: usize = 13;

    pub fn to_values(&self) -> Vec<f64> {
        let b = |x: bool| if x { 1.0 } else { 0.0 };
        vec![
            b(self.moving),
            b(self.enabled),
            b(self.error),
            self.error_code as f64,
            self.error_axis as f64,
            b(self.brake_open),
            b(self.paused),
            b(self.emergency_stop),
            b(self.safety_guard),
            b(self.electrified),
            b(self.box_connected),
            b(self.blending_done),
            b(self.in_position),
        ]
    }

    /// Reads the values; a flag other than 0 or 1 is an error.
    pub fn from_values(v: &[f64]) -> Option<RobotStateFlags> {
        if v.len() < Self::VALUES {
            return None;
        }
        let flag = |i: usize| match v[i] {
            0.0 => Some(false),
            1.0 => Some(true),
            _ => None,
        };
        let count = |i: usize| (v[i] >= 0.0 && v[i].fract() == 0.0 && v[i] <= u32::MAX as f64).then_some(v[i] as u32);
        Some(RobotStateFlags {
            moving: flag(0)?,
            enabled: flag(1)?,
            error: flag(2)?,
            error_code: count(3)?,
            error_axis: count(4)?,
            brake_open: flag(5)?,
            paused: flag(6)?,
            emergency_stop: flag(7)?,
            safety_guard: flag(8)?,
            electrified: flag(9)?,
            box_connected: flag(10)?,
            blending_done: flag(11)?,
            in_position: flag(12)?,
        })
    }
}

/// Why a message could not be taken off a stream.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// Reading failed; a timeout (`WouldBlock` or `TimedOut`) keeps what
    /// was read so far, and the next call goes on from there.
    #[error("reading a message: {0}")]
    Io(#[from] io::Error),
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
}

/// Takes `;`-terminated messages off a byte stream.
pub struct MessageReader<R> {
    inner: R,
    partial: Vec<u8>,
}

impl<R: BufRead> MessageReader<R> {
    pub fn new(inner: R) -> MessageReader<R> {
        MessageReader { inner, partial: Vec::new() }
    }

    pub fn get_ref(&self) -> &R {
        &self.inner
    }

    /// The next message up to and including its `;`, or `None` when the
    /// peer closed the stream (a partial message at the close is dropped).
    /// A message over [`MAX_MESSAGE_BYTES`] is an error; the rest of the
    /// stream cannot be trusted after it.
    pub fn read_message(&mut self) -> Result<Option<String>, FrameError> {
        loop {
            let available = match self.inner.fill_buf() {
                Ok(b) => b,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(FrameError::Io(e)),
            };
            if available.is_empty() {
                self.partial.clear();
                return Ok(None);
            }
            let (take, done) = match available.iter().position(|&c| c == b';') {
                Some(i) => (i + 1, true),
                None => (available.len(), false),
            };
            self.partial.extend_from_slice(&available[..take]);
            self.inner.consume(take);
            if self.partial.len() > MAX_MESSAGE_BYTES {
                self.partial.clear();
                return Err(ProtocolError::TooLong.into());
            }
            if done {
                let bytes = std::mem::take(&mut self.partial);
                return match String::from_utf8(bytes) {
                    Ok(s) => Ok(Some(s)),
                    Err(_) => Err(ProtocolError::NotText.into()),
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, z: f64) -> Pose {
        Pose { position: WorldMm([x, y, z]), rotation_deg: [180.0, -0.25, 1e-7] }
    }

    fn every_request() -> Vec<Request> {
        vec![
            Request::ConnectToBox,
            Request::Electrify,
            Request::BlackOut,
            Request::StartMaster,
            Request::CloseMaster,
            Request::GrpPowerOn,
            Request::GrpPowerOff,
            Request::GrpReset,
            Request::GrpStop,
            Request::MoveL(pose(1.5, -2.25, 1.0 / 3.0)),
            Request::SetPcsSafeSpaceLimit(SafeSpace { min: WorldMm([-50.0, -50.5, -5.0]), max: WorldMm([50.0, 49.5, 5.0]) }),
            Request::SetMovePcsMotionLimits(MotionLimits { max_speed_mm_s: 30.0, max_accel_mm_s2: 125.5 }),
            Request::SetPoseTrackingState { tracking: true },
            Request::SetPoseTrackingState { tracking: false },
            Request::SetUpdateTrackingPose(pose(0.1, 0.2, -0.3)),
            Request::SetPoseTrackingStopTimeOut { timeout_s: 0.25 },
            Request::ReadActPos,
            Request::ReadCmdPos,
            Request::ReadRobotState,
            Request::ReadCurFSM,
            Request::EStop,
            Request::EStopReset,
            Request::PowerCut,
            Request::PowerRestore,
            Request::SimFault { code: 30001 },
        ]
    }

    #[test]
    fn every_request_round_trips() {
        let all = every_request();
        // Every command of the table is exercised.
        for s in SPECS {
            assert!(all.iter().any(|r| r.name() == s.name), "{} not covered", s.name);
        }
        for r in all {
            let text = r.format();
            assert!(text.ends_with(",;"), "{text}");
            assert_eq!(Request::parse(&text), Ok(r), "{text}");
        }
    }

    #[test]
    fn requests_use_the_arm_framing() {
        assert_eq!(Request::GrpPowerOn.format(), "GrpPowerOn,0,;");
        assert_eq!(Request::Electrify.format(), "Electrify,;");
        assert_eq!(Request::MoveL(Pose { position: WorldMm([1.0, 2.5, -3.0]), rotation_deg: [180.0, 0.0, 0.0] }).format(), "MoveL,0,1,2.5,-3,180,0,0,;");
        assert_eq!(Request::SetPoseTrackingState { tracking: true }.format(), "SetPoseTrackingState,0,1,;");
    }

    #[test]
    fn whitespace_and_line_ends_are_tolerated() {
        assert_eq!(Request::parse("  GrpStop , 0 ,;\r\n"), Ok(Request::GrpStop));
        assert_eq!(Request::parse("\nReadCurFSM,0, ;"), Ok(Request::ReadCurFSM));
        let r = Request::parse("MoveL, 0, 1.0, 2, 3e0, 180, 0, -0 ,;\r\n").unwrap();
        assert_eq!(r, Request::MoveL(Pose { position: WorldMm([1.0, 2.0, 3.0]), rotation_deg: [180.0, 0.0, -0.0] }));
    }

    #[test]
    fn malformed_requests_give_typed_errors_and_codes() {
        use ProtocolError::*;
        type Check = fn(&ProtocolError) -> bool;
        let cases: Vec<(&str, Check)> = vec![
            ("", |e| *e == Empty),
            ("   \r\n", |e| *e == Empty),
            ("GrpStop,0", |e| matches!(e, MissingTerminator(_))),
            ("GrpStop,0;", |e| matches!(e, MissingTerminator(_))),
            ("GrpStop,,0,;", |e| matches!(e, EmptyField { index: 1, .. })),
            ("Fly,0,;", |e| *e == UnknownCommand("Fly".into())),
            ("GrpStop,;", |e| matches!(e, WrongArgumentCount { command: "GrpStop", expected: 1, found: 0 })),
            ("MoveL,0,1,2,3,;", |e| matches!(e, WrongArgumentCount { command: "MoveL", expected: 7, found: 4 })),
            ("GrpPowerOn,1,;", |e| matches!(e, BadRobotId { .. })),
            ("MoveL,0,1,2,NaN,0,0,0,;", |e| matches!(e, BadArgument { name: "z_mm", .. })),
            ("MoveL,0,1,2,inf,0,0,0,;", |e| matches!(e, BadArgument { name: "z_mm", .. })),
            ("MoveL,0,1,x,3,0,0,0,;", |e| matches!(e, BadArgument { name: "y_mm", .. })),
            ("SetPoseTrackingState,0,2,;", |e| matches!(e, BadArgument { name: "state", .. })),
            ("SimFault,-3,;", |e| matches!(e, BadArgument { name: "code", .. })),
        ];
        for (text, check) in cases {
            let e = Request::parse(text).unwrap_err();
            assert!(check(&e), "{text:?} gave {e:?}");
            let expected = if matches!(e, UnknownCommand(_)) { code::UNKNOWN_COMMAND } else { code::BAD_REQUEST };
            assert_eq!(e.code(), expected);
        }
    }

    #[test]
    fn bad_request_replies_name_the_command_when_they_can() {
        let e = Request::parse("MoveL,0,1,;").unwrap_err();
        assert_eq!(Reply::to_bad_request("MoveL,0,1,;", &e).format(), "MoveL,Fail,20001,;");
        let e = Request::parse("$$$,;").unwrap_err();
        assert_eq!(Reply::to_bad_request("$$$,;", &e).format(), "Error,Fail,20002,;");
    }

    #[test]
    fn replies_round_trip() {
        let flags = RobotStateFlags { moving: true, error_code: 20020, electrified: true, ..Default::default() };
        let act = ActualPosition::of_pose(pose(1.25, -3.0, 7.0 / 3.0));
        let cmd = CommandedPosition { joints_deg: [0.0; 6], pose: pose(4.0, 5.0, 6.0) };
        let replies = vec![
            Reply::ok("GrpPowerOn", &[]),
            Reply::ok("ReadCurFSM", &[33.0]),
            Reply::ok("ReadRobotState", &flags.to_values()),
            Reply::ok("ReadActPos", &act.to_values()),
            Reply::ok("ReadCmdPos", &cmd.to_values()),
            Reply::fail("MoveL", code::REFUSED_IN_STATE),
        ];
        for r in replies {
            let text = r.format();
            assert_eq!(Reply::parse(&text), Ok(r.clone()), "{text}");
            assert_eq!(Reply::parse(&format!(" {text}\r\n")), Ok(r), "{text}");
        }
        assert_eq!(Reply::ok("GrpPowerOn", &[]).format(), "GrpPowerOn,OK,;");
        assert_eq!(Reply::fail("MoveL", 20018).format(), "MoveL,Fail,20018,;");

        let back = Reply::parse(&Reply::ok("ReadActPos", &act.to_values()).format()).unwrap();
        assert_eq!(ActualPosition::from_values(&back.numbers().unwrap()), Some(act));
        let back = Reply::parse(&Reply::ok("ReadRobotState", &flags.to_values()).format()).unwrap();
        assert_eq!(RobotStateFlags::from_values(&back.numbers().unwrap()), Some(flags));
        assert_eq!(CommandedPosition::from_values(&cmd.to_values()), Some(cmd));
    }

    #[test]
    fn malformed_replies_give_typed_errors() {
        assert!(matches!(Reply::parse("ReadCurFSM,Maybe,33,;"), Err(ProtocolError::BadStatus(_))));
        assert!(matches!(Reply::parse("ReadCurFSM,;"), Err(ProtocolError::BadStatus(_))));
        assert!(matches!(Reply::parse("MoveL,Fail,,;"), Err(ProtocolError::EmptyField { .. })));
        assert!(matches!(Reply::parse("MoveL,Fail,x,;"), Err(ProtocolError::BadFailCode { .. })));
        assert!(matches!(Reply::parse("MoveL,Fail,1,2,;"), Err(ProtocolError::BadFailCode { .. })));
        assert!(matches!(Reply::parse("MoveL,OK"), Err(ProtocolError::MissingTerminator(_))));
        assert_eq!(Reply::parse("ReadCurFSM,OK,abc,;").unwrap().numbers(), Err("abc".to_string()));
        assert_eq!(RobotStateFlags::from_values(&[0.0; 12]), None);
        assert_eq!(RobotStateFlags::from_values(&[2.0; 13]), None);
        assert_eq!(ActualPosition::from_values(&[0.0; 23]), None);
    }

    #[test]
    fn reader_frames_on_semicolons_and_refuses_long_messages() {
        let text = b"GrpStop,0,;\r\nReadCurFSM,0,;ReadActPos,0,;\npartial";
        let mut r = MessageReader::new(&text[..]);
        assert_eq!(Request::parse(&r.read_message().unwrap().unwrap()), Ok(Request::GrpStop));
        assert_eq!(Request::parse(&r.read_message().unwrap().unwrap()), Ok(Request::ReadCurFSM));
        assert_eq!(Request::parse(&r.read_message().unwrap().unwrap()), Ok(Request::ReadActPos));
        assert!(r.read_message().unwrap().is_none());

        let long = vec![b'A'; MAX_MESSAGE_BYTES + 10];
        let mut r = MessageReader::new(&long[..]);
        assert!(matches!(r.read_message(), Err(FrameError::Protocol(ProtocolError::TooLong))));

        let bad = b"Grp\xff,0,;";
        let mut r = MessageReader::new(&bad[..]);
        assert!(matches!(r.read_message(), Err(FrameError::Protocol(ProtocolError::NotText))));
    }

    #[test]
    fn safe_space_contains_its_faces_only() {
        let s = SafeSpace { min: WorldMm([-1.0, -2.0, -3.0]), max: WorldMm([1.0, 2.0, 3.0]) };
        assert!(s.is_valid());
        assert!(s.contains(WorldMm([1.0, -2.0, 3.0])));
        assert!(!s.contains(WorldMm([1.0 + 1e-9, 0.0, 0.0])));
        assert!(!s.contains(WorldMm([f64::NAN, 0.0, 0.0])));
        assert!(!SafeSpace { min: WorldMm([1.0, 0.0, 0.0]), max: WorldMm([0.0, 1.0, 1.0]) }.is_valid());
    }
}
