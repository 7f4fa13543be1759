//! The simulated controller behind a TCP port, as the real arm's is.
//!
//! [`SimServer::bind`] opens a loopback port (port 0 picks a free one);
//! [`SimServer::run`] then ticks the [`ArmController`] at the servo rate on
//! the calling thread and serves any number of connections (the motion
//! connection, the supervisor's e-stop connection, a monitor) on threads of
//! their own. Each request is one lock of the controller, so a request sees
//! the state between two ticks, never half a tick.
//!
//! The servo loop sleeps to absolute deadlines `t0 + k / rate` on the shared
//! monotonic clock, so servo time does not drift from wall time. A late tick
//! runs at once; if the loop falls far behind (a stalled machine), the missed
//! ticks are folded into one longer tick and counted, rather than raced
//! through.

use crate::controller::{ArmController, ControllerConfigError};
use crate::protocol::{FrameError, MessageReader, ProtocolError, Reply, Request};
use std::io::{self, BufReader, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::Duration;
use wire::RobotTelemetry;
use wire::clock::{now_ns, sleep_until_ns};
use wire::config::Robot;

/// How often connection threads look at the stop flag while idle.
const POLL: Duration = Duration::from_millis(20);

/// Behind by more than this many periods, the loop folds the missed ticks
/// into one.
const MAX_CATCH_UP_TICKS: u64 = 50;

/// Why the simulator could not start or had to end.
#[derive(Debug, thiserror::Error)]
pub enum SimServerError {
    #[error("robot.address = {0}: the simulated controller binds to loopback addresses only, unless robot.allow_remote_bind = true")]
    NotLoopback(SocketAddr),
    #[error("binding {addr}: {source}")]
    Bind { addr: SocketAddr, source: io::Error },
    #[error("robot.servo_rate_hz = {0}: must be finite and positive")]
    BadServoRate(f64),
    #[error(transparent)]
    Config(#[from] ControllerConfigError),
    #[error("accepting connections: {0}")]
    Io(#[from] io::Error),
}

/// What a run did, for the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RunSummary {
    pub ticks: u64,
    /// Ticks that started more than one period after their deadline.
    pub late_ticks: u64,
    /// Periods folded into longer ticks because the loop fell far behind.
    pub folded_ticks: u64,
    pub connections: u64,
    /// What the controller did: refusals, watchdog, safe-space and
    /// emergency stops.
    pub controller: crate::controller::ControllerCounters,
}

struct Shared {
    controller: Mutex<ArmController>,
    stop: AtomicBool,
    connections: AtomicU64,
    /// How long a motion command takes to reach the controller, and the
    /// spread of that time (uniform in `[latency, latency + jitter]`), ns.
    command_latency_ns: u64,
    command_jitter_ns: u64,
}

impl Shared {
    /// The controller; a connection thread that panicked while holding it
    /// leaves it usable (every request is one whole state change).
    fn controller(&self) -> MutexGuard<'_, ArmController> {
        self.controller.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Stops a running server from another thread (a signal handler, a test).
#[derive(Clone)]
pub struct StopHandle(Arc<Shared>);

impl StopHandle {
    pub fn stop(&self) {
        self.0.stop.store(true, Ordering::SeqCst);
    }
}

/// A bound, not yet running, simulated controller.
pub struct SimServer {
    listener: TcpListener,
    local_addr: SocketAddr,
    servo_rate_hz: f64,
    shared: Arc<Shared>,
}

impl SimServer {
    /// Binds `addr` (loopback only; port 0 picks a free port) and builds the
    /// controller from the pipeline's `[robot]` section: start pose, built-in
    /// limits, servo rate.
    pub fn bind(addr: SocketAddr, config: &Robot) -> Result<SimServer, SimServerError> {
        if !addr.ip().is_loopback() && !config.allow_remote_bind {
            return Err(SimServerError::NotLoopback(addr));
        }
        if !(config.servo_rate_hz.is_finite() && config.servo_rate_hz > 0.0) {
            return Err(SimServerError::BadServoRate(config.servo_rate_hz));
        }
        let controller = ArmController::new(config, now_ns())?;
        let listener = TcpListener::bind(addr).map_err(|source| SimServerError::Bind { addr, source })?;
        let local_addr = listener.local_addr()?;
        Ok(SimServer {
            listener,
            local_addr,
            servo_rate_hz: config.servo_rate_hz,
            shared: Arc::new(Shared {
                controller: Mutex::new(controller),
                stop: AtomicBool::new(false),
                connections: AtomicU64::new(0),
                command_latency_ns: (config.command_latency_ms.max(0.0) * 1e6) as u64,
                command_jitter_ns: (config.command_jitter_ms.max(0.0) * 1e6) as u64,
            }),
        })
    }

    /// The bound address (with the port the OS picked).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    pub fn stop_handle(&self) -> StopHandle {
        StopHandle(self.shared.clone())
    }

    /// Serves until `on_tick` returns false or the stop handle is used.
    /// `on_tick` sees every tick's telemetry, outside the controller's lock;
    /// it runs on the servo thread, so it must be quick (publishing one
    /// sample is).
    pub fn run(self, mut on_tick: impl FnMut(&RobotTelemetry) -> bool) -> Result<RunSummary, SimServerError> {
        self.listener.set_nonblocking(true)?;
        let shared = self.shared.clone();
        let listener = self.listener;
        let acceptor = thread::Builder::new().name("robot-sim-accept".into()).spawn(move || accept_loop(listener, shared))?;

        let period_ns = 1e9 / self.servo_rate_hz;
        let dt_s = 1.0 / self.servo_rate_hz;
        let t0 = now_ns();
        self.shared.controller().set_clock_origin_ns(t0);
        let mut summary = RunSummary::default();
        let mut k: u64 = 0;
        while !self.shared.stop.load(Ordering::SeqCst) {
            k += 1;
            let deadline = t0 + (k as f64 * period_ns).round() as u64;
            let now = now_ns();
            let mut periods = 1;
            if now < deadline {
                sleep_until_ns(deadline);
            } else {
                let behind = ((now - deadline) as f64 / period_ns) as u64;
                if behind >= 1 {
                    summary.late_ticks += 1;
                }
                if behind > MAX_CATCH_UP_TICKS {
                    // Fold the missed periods into this tick: servo time
                    // stays on wall time, the loop does not race.
                    periods += behind;
                    k += behind;
                    summary.folded_ticks += behind;
                }
            }
            let telemetry = {
                let mut c = self.shared.controller();
                c.tick(dt_s * periods as f64);
                c.telemetry()
            };
            summary.ticks += 1;
            if !on_tick(&telemetry) {
                break;
            }
        }
        self.shared.stop.store(true, Ordering::SeqCst);
        let accepted = acceptor.join();
        summary.connections = self.shared.connections.load(Ordering::SeqCst);
        summary.controller = self.shared.controller().counters();
        match accepted {
            Ok(result) => result.map(|_| summary),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) -> Result<(), SimServerError> {
    let mut connections: Vec<JoinHandle<()>> = Vec::new();
    let result = loop {
        if shared.stop.load(Ordering::SeqCst) {
            break Ok(());
        }
        match listener.accept() {
            Ok((stream, _peer)) => {
                shared.connections.fetch_add(1, Ordering::SeqCst);
                let shared = shared.clone();
                let spawned = thread::Builder::new().name("robot-sim-conn".into()).spawn(move || {
                    // A connection that fails only ends itself.
                    let _ = serve(stream, &shared);
                });
                match spawned {
                    Ok(h) => connections.push(h),
                    Err(e) => break Err(SimServerError::Io(e)),
                }
                connections.retain(|h| !h.is_finished());
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => thread::sleep(Duration::from_millis(5)),
            Err(e) if matches!(e.kind(), io::ErrorKind::ConnectionAborted | io::ErrorKind::Interrupted) => {}
            Err(e) => break Err(SimServerError::Io(e)),
        }
    };
    shared.stop.store(true, Ordering::SeqCst);
    for h in connections {
        let _ = h.join();
    }
    result
}

/// One connection: read a request, answer it, until the peer leaves or the
/// server stops.
fn serve(stream: TcpStream, shared: &Shared) -> io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(POLL))?;
    // A peer that stops reading must not hold the server open at shutdown.
    stream.set_write_timeout(Some(Duration::from_secs(1)))?;
    let mut writer = stream.try_clone()?;
    let mut reader = MessageReader::new(BufReader::new(stream));
    // Seeded per connection: the jitter is reproducible within a run.
    let mut jitter_state = 0x9e37_79b9_7f4a_7c15u64 ^ now_ns();
    while !shared.stop.load(Ordering::SeqCst) {
        let reply = match reader.read_message() {
            Ok(Some(text)) => match Request::parse(&text) {
                Ok(request) => {
                    // A motion command takes effect after the controller's
                    // command latency (reads and the stand-in hardware inputs
                    // are immediate): the reply, as on a real arm, comes then.
                    if !request.is_read() && !request.is_stand_in() && shared.command_latency_ns + shared.command_jitter_ns > 0 {
                        jitter_state ^= jitter_state << 13;
                        jitter_state ^= jitter_state >> 7;
                        jitter_state ^= jitter_state << 17;
                        let jitter = if shared.command_jitter_ns > 0 { jitter_state % shared.command_jitter_ns } else { 0 };
                        sleep_until_ns(now_ns() + shared.command_latency_ns + jitter);
                    }
                    shared.controller().handle(request)
                }
                Err(e) => Reply::to_bad_request(&text, &e),
            },
            Ok(None) => return Ok(()),
            Err(FrameError::Io(e)) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {
                continue;
            }
            Err(FrameError::Io(e)) => return Err(e),
            Err(FrameError::Protocol(e @ ProtocolError::NotText)) => Reply::to_bad_request("", &e),
            Err(FrameError::Protocol(e)) => {
                // Too long: the framing is lost, so answer once and hang up.
                writer.write_all(format!("{}\r\n", Reply::to_bad_request("", &e)).as_bytes())?;
                hang_up(writer);
                return Ok(());
            }
        };
        // The line end is for people at a terminal; clients frame on ';'.
        writer.write_all(format!("{reply}\r\n").as_bytes())?;
    }
    Ok(())
}

/// Closes after a final reply. Unread input makes the OS answer the close
/// with a reset, which can destroy the reply in flight, so the input is
/// drained (briefly) after the write side is shut.
fn hang_up(mut stream: TcpStream) {
    let _ = stream.shutdown(Shutdown::Write);
    let until = now_ns() + 200_000_000;
    let mut scratch = [0u8; 4096];
    while now_ns() < until {
        match stream.read(&mut scratch) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {}
            Err(_) => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufRead;

    fn start() -> (SocketAddr, StopHandle, JoinHandle<Result<RunSummary, SimServerError>>) {
        let server = SimServer::bind("127.0.0.1:0".parse().unwrap(), &Robot::default()).unwrap();
        let addr = server.local_addr();
        assert_ne!(addr.port(), 0);
        let stop = server.stop_handle();
        (addr, stop, thread::spawn(move || server.run(|_| true)))
    }

    #[test]
    fn non_loopback_addresses_are_refused() {
        let e = SimServer::bind("0.0.0.0:0".parse().unwrap(), &Robot::default()).err().unwrap();
        assert!(matches!(e, SimServerError::NotLoopback(_)), "{e}");
        let bad_rate = Robot { servo_rate_hz: 0.0, ..Robot::default() };
        assert!(matches!(SimServer::bind("127.0.0.1:0".parse().unwrap(), &bad_rate), Err(SimServerError::BadServoRate(_))));
    }

    #[test]
    fn raw_lines_get_replies_and_malformed_ones_fail_with_codes() {
        let (addr, stop, h) = start();
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        // Two requests in one write, one split across writes, garbage.
        s.write_all(b"ConnectToBox,;\r\nReadCurFSM,0,;Read").unwrap();
        s.flush().unwrap();
        thread::sleep(Duration::from_millis(30));
        s.write_all(b"CurFSM,0,;\nMoveL,0,1,;\nFly,;\n").unwrap();
        let mut r = std::io::BufReader::new(s.try_clone().unwrap());
        let mut lines = Vec::new();
        for _ in 0..5 {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            lines.push(l.trim().to_string());
        }
        assert_eq!(lines, ["ConnectToBox,OK,;", "ReadCurFSM,OK,7,;", "ReadCurFSM,OK,7,;", "MoveL,Fail,20001,;", "Fly,Fail,20002,;"]);
        // An endless message is answered once, then the connection closes.
        s.write_all(&vec![b'A'; crate::protocol::MAX_MESSAGE_BYTES + 100]).unwrap();
        let mut rest = String::new();
        r.read_to_string(&mut rest).unwrap();
        assert_eq!(rest.trim(), "Error,Fail,20001,;");
        stop.stop();
        let summary = h.join().unwrap().unwrap();
        assert_eq!(summary.connections, 1);
    }

    #[test]
    fn the_servo_loop_keeps_wall_time() {
        let server = SimServer::bind("127.0.0.1:0".parse().unwrap(), &Robot::default()).unwrap();
        let stop = server.stop_handle();
        // (servo time, wall time) of every tick.
        let h = thread::spawn(move || {
            let mut seen = Vec::new();
            let summary = server.run(|t| {
                seen.push((t.tick, t.t_ns, now_ns()));
                true
            });
            (summary, seen)
        });
        thread::sleep(Duration::from_millis(300));
        stop.stop();
        let (summary, seen) = h.join().unwrap();
        let summary = summary.unwrap();
        assert_eq!(seen.len() as u64, summary.ticks);
        let (first, last) = (seen[0], seen[seen.len() - 1]);
        // Servo time advances one period per tick (folded periods included).
        let servo_ms = (last.1 - first.1) / 1_000_000;
        assert_eq!((last.1 - first.1) % 1_000_000, 0);
        assert_eq!(servo_ms, last.0 - first.0 + summary.folded_ticks);
        assert!((250..=330).contains(&servo_ms), "{servo_ms} ms of servo time in about 300 ms");
        // No drift: ticks run at their deadlines, late by a little at most.
        let mut lateness: Vec<i128> = seen.iter().map(|&(_, t, wall)| wall as i128 - t as i128).collect();
        lateness.sort();
        let median_ms = lateness[lateness.len() / 2] as f64 * 1e-6;
        assert!((0.0..5.0).contains(&median_ms), "median lateness {median_ms} ms");
        let tail: Vec<i128> = seen[seen.len() - 20..].iter().map(|&(_, t, wall)| wall as i128 - t as i128).collect();
        assert!(*tail.iter().min().unwrap() < 10_000_000, "the loop fell behind: {tail:?}");
    }
}
