//! The client side of the arm's protocol: what the robot stage and the
//! supervisor use to drive a controller, simulated or real.
//!
//! One synchronous request/reply at a time, each reply awaited with a read
//! timeout. A request whose reply did not come in time is remembered: its
//! reply, if it comes late, is read and dropped before the next request's,
//! so a slow controller never shifts replies onto the wrong requests.

use crate::protocol::{ActualPosition, CommandedPosition, FrameError, MessageReader, Reply, Request, RobotStateFlags, SafeSpace, code};
use crate::trajectory::MotionLimits;
use std::io::{self, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};
use wire::{ControllerState, Pose};

/// Why a request to the controller did not succeed.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("controller connection: {0}")]
    Io(#[from] io::Error),
    #[error("{command}: no reply within {timeout:?}")]
    Timeout { command: &'static str, timeout: Duration },
    #[error("{command} refused by the controller with code {code} ({})", code::describe(*code))]
    Refused { command: &'static str, code: u32 },
    #[error("{command}: unexpected reply {reply:?}: {reason}")]
    BadReply { command: &'static str, reply: String, reason: String },
    #[error("the controller closed the connection")]
    Closed,
}

impl DriverError {
    /// The controller's refusal code, if it was a refusal.
    pub fn refusal_code(&self) -> Option<u32> {
        match self {
            DriverError::Refused { code, .. } => Some(*code),
            _ => None,
        }
    }
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut)
}

/// A connection to an arm controller.
pub struct ArmClient {
    reader: MessageReader<BufReader<TcpStream>>,
    writer: TcpStream,
    timeout: Duration,
    /// Requests sent whose replies have not been read yet (they timed out).
    unanswered: usize,
}

impl ArmClient {
    /// Connects; `timeout` bounds the connect and every later reply.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<ArmClient, DriverError> {
        let stream = TcpStream::connect_timeout(&addr, timeout)?;
        stream.set_nodelay(true)?;
        stream.set_read_timeout(Some(timeout))?;
        stream.set_write_timeout(Some(timeout))?;
        let writer = stream.try_clone()?;
        Ok(ArmClient { reader: MessageReader::new(BufReader::new(stream)), writer, timeout, unanswered: 0 })
    }

    /// Connects, retrying while the controller is not listening yet, for at
    /// most `give_up_after` (a stage started beside its simulator).
    pub fn connect_within(addr: SocketAddr, timeout: Duration, give_up_after: Duration) -> Result<ArmClient, DriverError> {
        let until = Instant::now() + give_up_after;
        loop {
            match ArmClient::connect(addr, timeout) {
                Ok(c) => return Ok(c),
                Err(DriverError::Io(e)) if Instant::now() < until && matches!(e.kind(), io::ErrorKind::ConnectionRefused | io::ErrorKind::TimedOut) => {
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Closes the connection (both directions) as a cut cable would.
    pub fn shutdown(&mut self) -> io::Result<()> {
        self.writer.shutdown(std::net::Shutdown::Both)
    }

    /// A new bound on every later reply (a safety channel wants a short one).
    pub fn set_timeout(&mut self, timeout: Duration) -> Result<(), DriverError> {
        self.writer.set_read_timeout(Some(timeout))?;
        self.writer.set_write_timeout(Some(timeout))?;
        self.timeout = timeout;
        Ok(())
    }

    pub fn peer_addr(&self) -> io::Result<SocketAddr> {
        self.writer.peer_addr()
    }

    fn read_reply(&mut self, command: &'static str) -> Result<String, DriverError> {
        match self.reader.read_message() {
            Ok(Some(text)) => Ok(text),
            Ok(None) => Err(DriverError::Closed),
            Err(FrameError::Io(e)) if is_timeout(&e) => Err(DriverError::Timeout { command, timeout: self.timeout }),
            Err(FrameError::Io(e)) => Err(DriverError::Io(e)),
            Err(FrameError::Protocol(e)) => Err(DriverError::BadReply { command, reply: String::new(), reason: e.to_string() }),
        }
    }

    /// Sends one request and returns the values of its `OK` reply.
    pub fn request(&mut self, request: &Request) -> Result<Vec<String>, DriverError> {
        let command = request.name();
        // Late replies to requests that timed out come first: drop them.
        while self.unanswered > 0 {
            self.read_reply(command)?;
            self.unanswered -= 1;
        }
        self.writer.write_all(request.format().as_bytes())?;
        let text = match self.read_reply(command) {
            Err(e @ DriverError::Timeout { .. }) => {
                self.unanswered += 1;
                return Err(e);
            }
            other => other?,
        };
        let bad = |reason: String| DriverError::BadReply { command, reply: text.trim().to_string(), reason };
        let reply = Reply::parse(&text).map_err(|e| bad(e.to_string()))?;
        if reply.command() != command {
            return Err(bad(format!("it answers {:?}", reply.command())));
        }
        match reply {
            Reply::Ok { values, .. } => Ok(values),
            Reply::Fail { code, .. } => Err(DriverError::Refused { command, code }),
        }
    }

    /// [`ArmClient::request`] with the values read as finite numbers.
    fn request_numbers(&mut self, request: &Request) -> Result<Vec<f64>, DriverError> {
        let values = self.request(request)?;
        values.iter().map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite())).collect::<Option<Vec<f64>>>().ok_or_else(|| DriverError::BadReply {
            command: request.name(),
            reply: values.join(","),
            reason: "a value is not a finite number".into(),
        })
    }

    fn expect<T>(command: &'static str, values: &[f64], parsed: Option<T>, what: &str) -> Result<T, DriverError> {
        parsed.ok_or_else(|| DriverError::BadReply {
            command,
            reply: values.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(","),
            reason: format!("expected {what}"),
        })
    }

    fn send(&mut self, request: Request) -> Result<(), DriverError> {
        self.request(&request).map(|_| ())
    }

    /// ConnectToBox, Electrify, StartMaster, GrpPowerOn: power-off to standby.
    pub fn bring_up(&mut self) -> Result<(), DriverError> {
        for r in [Request::ConnectToBox, Request::Electrify, Request::StartMaster, Request::GrpPowerOn] {
            self.send(r)?;
        }
        Ok(())
    }

    /// Everything `ReadActPos` returns.
    pub fn read_actual_position(&mut self) -> Result<ActualPosition, DriverError> {
        let v = self.request_numbers(&Request::ReadActPos)?;
        Self::expect("ReadActPos", &v, ActualPosition::from_values(&v), "24 values")
    }

    /// The actual tool pose (`ReadActPos`).
    pub fn read_pose(&mut self) -> Result<Pose, DriverError> {
        Ok(self.read_actual_position()?.pose)
    }

    /// The commanded tool pose (`ReadCmdPos`).
    pub fn read_commanded_pose(&mut self) -> Result<Pose, DriverError> {
        let v = self.request_numbers(&Request::ReadCmdPos)?;
        Ok(Self::expect("ReadCmdPos", &v, CommandedPosition::from_values(&v), "12 values")?.pose)
    }

    /// The raw state id (`ReadCurFSM`); a real arm has more states than
    /// [`ControllerState`] names.
    pub fn read_state_id(&mut self) -> Result<u32, DriverError> {
        let v = self.request_numbers(&Request::ReadCurFSM)?;
        let id = v.first().filter(|x| x.fract() == 0.0 && **x >= 0.0 && **x <= u32::MAX as f64).map(|x| *x as u32);
        Self::expect("ReadCurFSM", &v, id, "a state id")
    }

    /// The controller's state (`ReadCurFSM`).
    pub fn read_state(&mut self) -> Result<ControllerState, DriverError> {
        let id = self.read_state_id()?;
        Self::expect("ReadCurFSM", &[id as f64], ControllerState::from_code(id), "a known state id")
    }

    /// The state flags (`ReadRobotState`).
    pub fn read_flags(&mut self) -> Result<RobotStateFlags, DriverError> {
        let v = self.request_numbers(&Request::ReadRobotState)?;
        Self::expect("ReadRobotState", &v, RobotStateFlags::from_values(&v), "13 flags")
    }

    /// Loads the controller-side workspace (level 2).
    pub fn set_safe_space(&mut self, space: SafeSpace) -> Result<(), DriverError> {
        self.send(Request::SetPcsSafeSpaceLimit(space))
    }

    /// Lowers the controller's speed and acceleration limits.
    pub fn set_motion_limits(&mut self, limits: MotionLimits) -> Result<(), DriverError> {
        self.send(Request::SetMovePcsMotionLimits(limits))
    }

    /// Sets the tracking watchdog to `timeout_s`, then enters pose tracking
    /// (the arm holds where it is until the first target).
    pub fn start_tracking(&mut self, timeout_s: f64) -> Result<(), DriverError> {
        self.send(Request::SetPoseTrackingStopTimeOut { timeout_s })?;
        self.send(Request::SetPoseTrackingState { tracking: true })
    }

    /// Leaves pose tracking (a controlled stop).
    pub fn stop_tracking(&mut self) -> Result<(), DriverError> {
        self.send(Request::SetPoseTrackingState { tracking: false })
    }

    /// A new tracking target; also what keeps the watchdog fed.
    pub fn update_target(&mut self, pose: Pose) -> Result<(), DriverError> {
        self.send(Request::SetUpdateTrackingPose(pose))
    }

    /// A controlled stop of any motion (`GrpStop`).
    pub fn stop(&mut self) -> Result<(), DriverError> {
        self.send(Request::GrpStop)
    }

    /// One straight move (`MoveL`); returns once accepted, not once there.
    pub fn move_to(&mut self, pose: Pose) -> Result<(), DriverError> {
        self.send(Request::MoveL(pose))
    }

    /// Clears an error or out-of-safe-space state (`GrpReset`).
    pub fn reset(&mut self) -> Result<(), DriverError> {
        self.send(Request::GrpReset)
    }

    /// Motors off (`GrpPowerOff`).
    pub fn power_off(&mut self) -> Result<(), DriverError> {
        self.send(Request::GrpPowerOff)
    }

    /// Arm power off (`BlackOut`).
    pub fn black_out(&mut self) -> Result<(), DriverError> {
        self.send(Request::BlackOut)
    }

    /// The simulator's e-stop input (`EStop`; a real arm has a wire for it).
    pub fn emergency_stop(&mut self) -> Result<(), DriverError> {
        self.send(Request::EStop)
    }

    /// Releases the simulator's e-stop input (`EStopReset`).
    pub fn release_emergency_stop(&mut self) -> Result<(), DriverError> {
        self.send(Request::EStopReset)
    }

    /// Polls `ReadRobotState` every `poll` until the arm is at rest at its
    /// commanded pose; a timeout error after `within`.
    pub fn wait_in_position(&mut self, within: Duration, poll: Duration) -> Result<RobotStateFlags, DriverError> {
        let until = Instant::now() + within;
        loop {
            let flags = self.read_flags()?;
            if flags.in_position && !flags.moving {
                return Ok(flags);
            }
            if Instant::now() >= until {
                return Err(DriverError::Timeout { command: "ReadRobotState", timeout: within });
            }
            std::thread::sleep(poll);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::MessageReader;
    use std::net::TcpListener;

    /// A fake controller that answers the n-th request with `answers[n]`
    /// after `delays[n]`.
    fn fake(answers: Vec<(&'static str, Duration)>) -> SocketAddr {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        std::thread::spawn(move || {
            let (s, _) = l.accept().unwrap();
            let mut w = s.try_clone().unwrap();
            let mut r = MessageReader::new(BufReader::new(s));
            for (answer, delay) in answers {
                if r.read_message().ok().flatten().is_none() {
                    return;
                }
                std::thread::sleep(delay);
                if w.write_all(answer.as_bytes()).is_err() {
                    return;
                }
            }
        });
        addr
    }

    #[test]
    fn refusals_and_bad_replies_are_typed() {
        let z = Duration::ZERO;
        let addr = fake(vec![
            ("GrpPowerOn,Fail,20018,;", z),
            ("ReadCurFSM,OK,33,;", z),
            ("ReadCurFSM,OK,21,;", z),
            ("ReadActPos,OK,1,2,;", z),
            ("GrpStop,OK,;", z),
            ("Nonsense", z),
        ]);
        let mut c = ArmClient::connect(addr, Duration::from_secs(2)).unwrap();
        let e = c.send(Request::GrpPowerOn).unwrap_err();
        assert!(matches!(e, DriverError::Refused { command: "GrpPowerOn", code: 20018 }), "{e}");
        assert_eq!(e.refusal_code(), Some(20018));
        assert_eq!(c.read_state().unwrap(), ControllerState::Standby);
        // 21 (collision stop) is a real state the simulator never enters.
        assert!(matches!(c.read_state(), Err(DriverError::BadReply { .. })));
        assert!(matches!(c.read_pose(), Err(DriverError::BadReply { .. })));
        // A reply to another command is not taken for this one.
        assert!(matches!(c.reset(), Err(DriverError::BadReply { .. })));
        // The fake sends no terminator, then hangs up.
        assert!(matches!(c.stop(), Err(DriverError::Closed)));
    }

    #[test]
    fn a_late_reply_is_dropped_not_taken_for_the_next() {
        let addr = fake(vec![("ReadCurFSM,OK,25,;", Duration::from_millis(300)), ("ReadCurFSM,OK,33,;", Duration::ZERO)]);
        let mut c = ArmClient::connect(addr, Duration::from_millis(100)).unwrap();
        let e = c.read_state().unwrap_err();
        assert!(matches!(e, DriverError::Timeout { command: "ReadCurFSM", .. }), "{e}");
        // Without the bookkeeping this would read the late 25.
        c.timeout = Duration::from_secs(2);
        c.writer.set_read_timeout(Some(c.timeout)).unwrap();
        assert_eq!(c.read_state().unwrap(), ControllerState::Standby);
    }
}
