//! `robot-sim`: the simulated arm controller as its own process.
//!
//! Serves the arm's line protocol on a loopback TCP port, ticks the
//! controller at its servo rate, publishes every tick's telemetry (where the
//! scanner simulation then puts the probe) and records it as `robot.csv`.

use robot::sim_server::SimServer;
use std::fmt::Write as _;
use std::net::SocketAddr;
use wire::iox;
use wire::run::{RunContext, main_with};

/// Where the controller writes the address it listens on.
pub const ADDR_FILE: &str = "robot-sim.addr";

/// Asked to stop with the arm moving, the controller waits this long at
/// most for it to come to rest.
const LEAVE_WITHIN_NS: u64 = 3_000_000_000;

fn main() {
    main_with("robot-sim", run)
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config.robot;
    let addr: SocketAddr = cfg.address.parse()?;
    let server = SimServer::bind(addr, cfg)?;
    let bound = server.local_addr();
    std::fs::write(ctx.path(ADDR_FILE), format!("{bound}\n"))?;

    let node = ctx.transport.node("robot-sim")?;
    let telemetry = iox::telemetry_service(&node)?.publisher_builder().create()?;
    // Line by line, off the servo tick (wire::records): a power cut ends
    // this process with SIGKILL, and the telemetry up to that moment is the
    // record of the arm coming to rest; a disk that is slow or full never
    // holds up or stops the controller (its lost lines are counted).
    let mut csv = ctx.append_csv("robot.csv", "t_ns,state,cmd_x,cmd_y,cmd_z,act_x,act_y,act_z,vel_x,vel_y,vel_z")?;
    ctx.ready()?;
    let scope = if bound.ip().is_loopback() { "loopback only" } else { "NOT loopback: robot.allow_remote_bind = true, reachable from the network" };
    ctx.log(format!("listening on {bound} ({scope}), servo {} Hz", cfg.servo_rate_hz));

    let mut publish_error = None;
    let mut leaving_since: Option<u64> = None;
    let summary = server.run(|t| {
        if let Err(e) = telemetry.send_copy(*t) {
            publish_error = Some(format!("{e:?}"));
            return false;
        }
        let (c, a, v) = (t.commanded.position.0, t.actual.position.0, t.velocity_mm_s.0);
        let _ =
            writeln!(csv, "{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4}", t.t_ns, t.state, c[0], c[1], c[2], a[0], a[1], a[2], v[0], v[1], v[2]);
        csv.send();
        // On SIGTERM / SIGINT (iceoryx2 catches them for us), or when the
        // supervisor dies: a controller does not drop a moving arm. Keep
        // serving until the arm is at rest and out of tracking (the robot
        // stage stops it, or the watchdog does once its targets stop), at
        // most LEAVE_WITHIN_NS.
        if leaving_since.is_none() && t.tick % 10 == 0 && iox::asked_to_stop(&node) {
            leaving_since = Some(t.t_ns);
        }
        match leaving_since {
            None => true,
            // Tracking, even at rest, is a motion a new target could resume:
            // wait for the robot stage's stop or the watchdog's.
            Some(since) => {
                (t.velocity_mm_s != wire::WorldMm::ZERO || t.state == wire::ControllerState::Moving as u32) && t.t_ns.saturating_sub(since) < LEAVE_WITHIN_NS
            }
        }
    })?;
    let lines_lost = csv.finish();
    let c = summary.controller;
    ctx.log(format!(
        "stopped after {} ticks ({} late, {} folded), {} connections; {} requests refused, {} watchdog stops, {} safe-space stops, {} safe-space clamps, {} e-stops",
        summary.ticks, summary.late_ticks, summary.folded_ticks, summary.connections, c.refused, c.watchdog_stops, c.safe_space_stops, c.safe_space_clamps, c.emergency_stops
    ));
    if let Some(e) = publish_error {
        return Err(format!("publishing telemetry: {e}").into());
    }
    if lines_lost > 0 {
        ctx.log(format!("robot.csv: {lines_lost} lines of telemetry could not be written (the controller went on)"));
    }
    Ok(())
}
