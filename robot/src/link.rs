//! The robot stage's motion connection, on a thread of its own.
//!
//! The arm's protocol is request and answer, and the controller answers a
//! motion command once it has taken effect (`robot.command_latency_ms`,
//! 2 ms plus up to 1 of jitter). On the stage's own thread every streamed
//! target held the next estimate back that long, and targets stream every
//! 5 ms: half the time an estimate waited (from estimate to command p50
//! 2.4 ms, p99 11 ms, docs/BENCHMARKS.md). Here the stage's loop hands each
//! target over and goes on; this thread sends the newest one (a target
//! overtaken before it went is not sent: the arm would only be sent past
//! it), reports what the controller said, and re-sends the last target
//! when nothing new came for a keep-alive period, so the controller's
//! watchdog never fires while the stage lives and holds.

use crate::driver::{ArmClient, DriverError};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use wire::events::{EventLog, Level};
use wire::{ControllerState, Pose};

/// What the stage asks of the connection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Order {
    /// A tracking target. `fresh`: from a new estimate (it may re-enter
    /// tracking after a stop from outside; a streamed one does not).
    Target { pose: Pose, fresh: bool },
    /// A fault committed on the connection, past level 1 (tests of the
    /// levels behind it).
    Fault(Fault),
}

/// Faults the connection can be made to commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// One target 80 mm outside the workspace: the controller (level 2)
    /// refuses it and stops the arm.
    OutOfBounds,
    /// One target with a NaN coordinate.
    Nan,
    /// The connection cut.
    DropConnection,
}

/// What the controller said.
#[derive(Debug, Clone, PartialEq)]
pub enum Report {
    /// It took a target.
    Taken,
    /// It takes no targets in this state (e-stop, fault, no power): the
    /// stage holds, not an error of its own.
    Unavailable(u32),
    /// The connection failed: the stage ends (its restart policy applies).
    Failed(String),
}

/// The connection's thread.
pub struct Link {
    orders: Option<Sender<Order>>,
    reports: Receiver<Report>,
    /// The controller's recent answer time for a target, ns (a running mean).
    answer_ns: Arc<AtomicU64>,
    thread: Option<JoinHandle<Result<(), DriverError>>>,
}

impl Link {
    /// Hands `arm` (at `start`, tracking entered if `tracking`) to its own
    /// thread, which re-sends the last target when nothing new came for
    /// `keep_alive`.
    pub fn start(arm: ArmClient, start: Pose, keep_alive: Duration, watchdog_s: f64, tracking: bool, events: EventLog) -> Link {
        let (orders, inbox) = std::sync::mpsc::channel();
        let (to_stage, reports) = std::sync::mpsc::channel();
        let answer_ns = Arc::new(AtomicU64::new(0));
        let answer = answer_ns.clone();
        let thread = std::thread::Builder::new()
            .name("arm-link".into())
            .spawn(move || serve(arm, start, keep_alive, watchdog_s, tracking, events, inbox, to_stage, answer))
            .expect("the connection's thread starts");
        Link { orders: Some(orders), reports, answer_ns, thread: Some(thread) }
    }

    /// Queues an order; the thread sends the newest target it has.
    pub fn order(&self, order: Order) {
        if let Some(o) = &self.orders {
            let _ = o.send(order);
        }
    }

    /// What the controller said since the last call.
    pub fn reports(&self) -> Vec<Report> {
        self.reports.try_iter().collect()
    }

    /// The controller's recent answer time for a target, ns.
    pub fn answer_ns(&self) -> u64 {
        self.answer_ns.load(Ordering::Relaxed)
    }

    /// Brings the arm to rest (a stop request) and ends the thread.
    pub fn finish(mut self) -> Result<(), DriverError> {
        drop(self.orders.take());
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            _ => Err(DriverError::Closed),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn serve(
    mut arm: ArmClient,
    start: Pose,
    keep_alive: Duration,
    watchdog_s: f64,
    tracking: bool,
    mut events: EventLog,
    inbox: Receiver<Order>,
    to_stage: Sender<Report>,
    answer_ns: Arc<AtomicU64>,
) -> Result<(), DriverError> {
    let mut last = start;
    let mut last_sent = Instant::now();
    let mut failed = false;
    while !failed {
        let wait = keep_alive.saturating_sub(last_sent.elapsed());
        let first = match inbox.recv_timeout(wait) {
            Ok(order) => Some(order),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        // The newest target of what waits; faults in their turn.
        let mut target: Option<(Pose, bool)> = None;
        for order in first.into_iter().chain(inbox.try_iter()) {
            match order {
                Order::Target { pose, fresh } => target = Some((pose, fresh || target.is_some_and(|(_, f)| f))),
                Order::Fault(fault) => {
                    if let Err(e) = commit(&mut arm, fault, last) {
                        failed = true;
                        let _ = to_stage.send(Report::Failed(format!("after the injected fault {fault:?}: {e}")));
                    }
                }
            }
        }
        if failed {
            continue;
        }
        // Nothing new for a keep-alive period: the last target again.
        let (pose, fresh) = match target {
            Some(t) => t,
            None if tracking && last_sent.elapsed() >= keep_alive => (last, false),
            None => continue,
        };
        let t = Instant::now();
        match send_target(&mut arm, pose, fresh, watchdog_s, &mut events) {
            Ok(report) => {
                let took = t.elapsed().as_nanos() as f64;
                let mean = answer_ns.load(Ordering::Relaxed) as f64;
                answer_ns.store((if mean == 0.0 { took } else { 0.9 * mean + 0.1 * took }) as u64, Ordering::Relaxed);
                last = pose;
                last_sent = Instant::now();
                let _ = to_stage.send(report);
            }
            Err(e) => {
                failed = true;
                let _ = to_stage.send(Report::Failed(format!("sending a target: {e}")));
            }
        }
    }
    if failed {
        // The stage ends on the report; orders until then go nowhere.
        for _ in inbox.iter() {}
    }
    // Leaving: bring the arm to rest, whatever ended the stage (after a
    // failure the connection may be gone: the controller's watchdog then
    // stops the arm).
    let stopped = arm.stop();
    if failed { Ok(()) } else { stopped }
}

/// Commits an injected fault on the connection, past level 1.
fn commit(arm: &mut ArmClient, fault: Fault, last: Pose) -> Result<(), DriverError> {
    match fault {
        Fault::OutOfBounds => {
            let mut p = last;
            p.position.0[0] += 80.0;
            arm.update_target(p)
        }
        Fault::Nan => {
            let mut p = last;
            p.position.0[1] = f64::NAN;
            arm.update_target(p)
        }
        Fault::DropConnection => arm.shutdown().map_err(Into::into),
    }
}

/// Sends a tracking target. An arm that was brought to a controlled stop
/// from outside (the supervisor, while a stage was missing; the watchdog)
/// refuses targets until tracking is entered again: re-enter it, and record
/// that. Only a target from a new estimate (`fresh`) re-enters tracking: one
/// streamed or re-sent from the last estimate does not, so an arm stopped
/// while a stage is missing stays stopped until estimates come again.
fn send_target(arm: &mut ArmClient, pose: Pose, fresh: bool, watchdog_s: f64, events: &mut EventLog) -> Result<Report, DriverError> {
    match arm.update_target(pose) {
        Ok(()) => Ok(Report::Taken),
        Err(e) if e.refusal_code() == Some(crate::protocol::code::REFUSED_IN_STATE) => {
            let state = arm.read_state_id()?;
            if state != ControllerState::Standby as u32 || !fresh {
                return Ok(Report::Unavailable(state));
            }
            arm.start_tracking(watchdog_s)?;
            let _ = events.record(Level::Tracking, "tracking-reentered", "re-enter tracking", "the arm had been stopped from outside; tracking again", None);
            arm.update_target(pose).map(|()| Report::Taken)
        }
        Err(e) => Err(e),
    }
}
