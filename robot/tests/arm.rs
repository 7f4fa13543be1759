//! The simulated controller and the driver over real loopback TCP: what the
//! `robot` stage and the supervisor will do to a `robot-sim` process.

use robot::protocol::{SafeSpace, code};
use robot::{ArmClient, DriverError, MotionLimits, SafeWorkspace, SimServer};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};
use wire::config::{Robot, Safety};
use wire::{ControllerState, Pose, RobotTelemetry, WorldMm};

const TIMEOUT: Duration = Duration::from_secs(2);

struct Sim {
    addr: SocketAddr,
    stop: robot::sim_server::StopHandle,
    thread: Option<JoinHandle<()>>,
    telemetry: Arc<Mutex<Vec<RobotTelemetry>>>,
}

impl Sim {
    fn start(config: &Robot) -> Sim {
        let server = SimServer::bind("127.0.0.1:0".parse().unwrap(), config).unwrap();
        let addr = server.local_addr();
        let stop = server.stop_handle();
        let telemetry = Arc::new(Mutex::new(Vec::new()));
        let log = telemetry.clone();
        let thread = thread::spawn(move || {
            server
                .run(move |t| {
                    log.lock().unwrap().push(*t);
                    true
                })
                .unwrap();
        });
        Sim { addr, stop, thread: Some(thread), telemetry }
    }

    fn client(&self) -> ArmClient {
        ArmClient::connect_within(self.addr, TIMEOUT, TIMEOUT).unwrap()
    }

    fn telemetry(&self) -> Vec<RobotTelemetry> {
        self.telemetry.lock().unwrap().clone()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.stop.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn config() -> Robot {
    Robot { start_position_mm: [5.0, -3.0, 120.0], ..Robot::default() }
}

fn at(p: [f64; 3]) -> Pose {
    Pose { position: WorldMm(p), rotation_deg: Robot::default().start_rotation_deg }
}

/// Polls `ReadActPos` until the arm is within `tol_mm` of `target`; returns
/// how long it took.
fn time_to_reach(c: &mut ArmClient, target: WorldMm, tol_mm: f64, within: Duration) -> Duration {
    let t0 = Instant::now();
    loop {
        let p = c.read_pose().unwrap().position;
        if (p - target).norm() <= tol_mm {
            return t0.elapsed();
        }
        assert!(t0.elapsed() < within, "at {p:?}, not at {target:?} after {within:?}");
        thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn bring_up_then_tracking_moves_the_arm_to_the_target_in_the_expected_time() {
    let sim = Sim::start(&config());
    let mut c = sim.client();
    assert_eq!(c.read_state().unwrap(), ControllerState::PowerCut);
    c.bring_up().unwrap();
    assert_eq!(c.read_state().unwrap(), ControllerState::Standby);
    let start = c.read_pose().unwrap();
    assert_eq!(start, at([5.0, -3.0, 120.0]));

    let workspace = SafeWorkspace::from_config(&Safety::default(), start.position);
    c.set_safe_space(workspace.into()).unwrap();
    c.set_motion_limits(MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 }).unwrap();
    c.start_tracking(0.5).unwrap();
    assert_eq!(c.read_state().unwrap(), ControllerState::Moving);

    // 2.29 mm: triangular, 2 sqrt(2.29 / 250) = 0.19 s.
    let target = start.position + WorldMm([2.0, 1.0, -0.5]);
    let expected_s = MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 }.point_to_point_time_s(2.29129);
    c.update_target(at(target.0)).unwrap();
    let took = time_to_reach(&mut c, target, 1e-9, Duration::from_secs(2)).as_secs_f64();
    assert!(took > expected_s - 0.03 && took < expected_s + 0.1, "took {took} s, expected {expected_s} s");

    // ReadActPos reflects it, and the commanded pose is the target.
    let p = c.read_actual_position().unwrap();
    assert_eq!(p.pose, at(target.0));
    assert_eq!(p.joints_deg, [0.0; 6]);
    assert_eq!(c.read_commanded_pose().unwrap(), at(target.0));
    let flags = c.wait_in_position(Duration::from_secs(1), Duration::from_millis(5)).unwrap();
    assert!(flags.enabled && flags.electrified && flags.box_connected && !flags.error);

    // The telemetry saw the move within the limits, tick by tick.
    let tel = sim.telemetry();
    let moving: Vec<_> = tel.iter().filter(|t| t.velocity_mm_s.norm() > 0.0).collect();
    assert!(moving.len() as f64 >= expected_s * 900.0, "{} moving ticks", moving.len());
    assert!(tel.iter().all(|t| t.velocity_mm_s.norm() <= 50.0 + 1e-9));
    for w in tel.windows(2) {
        assert_eq!(w[1].tick, w[0].tick + 1);
        let dt = (w[1].t_ns - w[0].t_ns) as f64 * 1e-9;
        let accel = (w[1].velocity_mm_s - w[0].velocity_mm_s).norm() / dt;
        assert!(accel <= 250.0 * (1.0 + 1e-9), "accel {accel}");
    }
    let last = tel.last().unwrap();
    assert_eq!(last.actual.position, target);
    assert_eq!(last.state, ControllerState::Moving as u32, "tracking mode reports 25");

    c.stop_tracking().unwrap();
    thread::sleep(Duration::from_millis(20));
    assert_eq!(c.read_state().unwrap(), ControllerState::Standby);
}

#[test]
fn a_target_outside_the_safe_space_is_refused_and_stops_the_arm() {
    let sim = Sim::start(&config());
    let mut c = sim.client();
    c.bring_up().unwrap();
    let here = c.read_pose().unwrap().position;
    c.set_safe_space(SafeSpace { min: here - WorldMm([10.0, 10.0, 2.0]), max: here + WorldMm([10.0, 10.0, 2.0]) }).unwrap();
    c.start_tracking(0.5).unwrap();
    let e = c.update_target(at((here + WorldMm([0.0, 0.0, 2.5])).0)).unwrap_err();
    assert!(matches!(e, DriverError::Refused { command: "SetUpdateTrackingPose", code: code::OUTSIDE_SAFE_SPACE }), "{e}");
    assert_eq!(c.read_state().unwrap(), ControllerState::OutOfSafeSpace);
    let e = c.move_to(at(here.0)).unwrap_err();
    assert_eq!(e.refusal_code(), Some(code::REFUSED_IN_STATE));
    assert_eq!(c.read_pose().unwrap().position, here, "never moved toward it");
    c.reset().unwrap();
    assert_eq!(c.read_state().unwrap(), ControllerState::Standby);
    // Limits above the built-in ones are refused too.
    let e = c.set_motion_limits(MotionLimits { max_speed_mm_s: 80.0, max_accel_mm_s2: 250.0 }).unwrap_err();
    assert_eq!(e.refusal_code(), Some(code::MOTION_LIMIT_EXCEEDED));
}

#[test]
fn the_estop_connection_stops_the_arm_whatever_the_motion_connection_does() {
    let sim = Sim::start(&config());
    let mut motion = sim.client();
    let mut estop = sim.client();
    motion.bring_up().unwrap();
    let start = motion.read_pose().unwrap().position;
    motion.move_to(at((start + WorldMm([30.0, 0.0, 0.0])).0)).unwrap();
    thread::sleep(Duration::from_millis(150));
    let t_press = wire::clock::now_ns();
    estop.emergency_stop().unwrap();
    assert_eq!(motion.read_state().unwrap(), ControllerState::EmergencyStop);
    for e in [motion.reset().unwrap_err(), motion.move_to(at(start.0)).unwrap_err()] {
        assert_eq!(e.refusal_code(), Some(code::REFUSED_IN_STATE), "{e}");
    }
    let flags = motion.wait_in_position(Duration::from_secs(1), Duration::from_millis(5)).unwrap();
    assert!(flags.emergency_stop && !flags.enabled);

    // From the telemetry: braking at 250 mm/s^2 from the speed at the press.
    let tel = sim.telemetry();
    let at_press = tel.iter().rev().find(|t| t.t_ns <= t_press).unwrap();
    let v = at_press.velocity_mm_s.norm();
    assert!(v > 10.0, "{v} mm/s at the press");
    let rest = tel.iter().find(|t| t.t_ns > t_press && t.velocity_mm_s.norm() == 0.0).unwrap();
    let braking_s = (rest.t_ns - t_press) as f64 * 1e-9;
    assert!(braking_s <= v / 250.0 + 0.03, "stopped {braking_s} s after the press from {v} mm/s");
    assert!(rest.actual.position.0[0] < start.0[0] + 30.0 - 1.0);

    thread::sleep(Duration::from_millis(50));
    assert_eq!(motion.read_state().unwrap(), ControllerState::EmergencyStop, "latched");
    estop.release_emergency_stop().unwrap();
    assert_eq!(motion.read_state().unwrap(), ControllerState::Disabled);
    motion.bring_up().unwrap();
    assert_eq!(motion.read_state().unwrap(), ControllerState::Standby);
}

#[test]
fn the_watchdog_stops_the_arm_when_the_sender_disappears() {
    let sim = Sim::start(&config());
    let mut sender = sim.client();
    sender.bring_up().unwrap();
    let start = sender.read_pose().unwrap().position;
    sender.start_tracking(0.1).unwrap();
    let target = start + WorldMm([0.0, 40.0, 0.0]);
    sender.update_target(at(target.0)).unwrap();
    drop(sender);

    let mut monitor = sim.client();
    // 0.1 s of acceleration, then at most 0.1 s of braking.
    let flags = monitor.wait_in_position(Duration::from_secs(1), Duration::from_millis(5)).unwrap();
    assert!(!flags.moving);
    assert_eq!(monitor.read_state().unwrap(), ControllerState::Standby);
    let travelled = (monitor.read_pose().unwrap().position - start).norm();
    // Accelerating for 0.1 s and braking as long: 2 * 0.5 * 250 * 0.1^2 = 2.5 mm.
    assert!(travelled > 1.5 && travelled < 4.0, "travelled {travelled} mm of 40");
    let e = monitor.update_target(at(target.0)).unwrap_err();
    assert_eq!(e.refusal_code(), Some(code::REFUSED_IN_STATE), "tracking was left");
}

#[test]
fn the_server_stops_when_the_tick_hook_says_so_and_refuses_other_hosts() {
    let server = SimServer::bind("127.0.0.1:0".parse().unwrap(), &config()).unwrap();
    let mut n = 0;
    let summary = server
        .run(|_| {
            n += 1;
            n < 50
        })
        .unwrap();
    assert_eq!(summary.ticks, 50);
    assert!(SimServer::bind("192.0.2.1:0".parse().unwrap(), &config()).is_err());
}
