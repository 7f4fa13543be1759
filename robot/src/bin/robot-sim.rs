//! `robot-sim`: the simulated arm controller as its own process.
//!
//! Serves the arm's line protocol on a loopback TCP port, ticks the
//! controller at its servo rate, publishes every tick's telemetry (where the
//! scanner simulation then puts the probe) and records it as `robot.csv`.

use robot::sim_server::SimServer;
use std::io::{BufWriter, Write};
use std::net::SocketAddr;
use std::time::Duration;
use wire::iox;
use wire::run::{RunContext, main_with};

/// Where the controller writes the address it listens on.
pub const ADDR_FILE: &str = "robot-sim.addr";

fn main() {
    main_with("robot-sim", run)
}

fn run(ctx: RunContext) -> wire::run::anyhow_like::Result {
    let cfg = &ctx.config.robot;
    let addr: SocketAddr = cfg.address.parse()?;
    let server = SimServer::bind(addr, cfg)?;
    let bound = server.local_addr();
    std::fs::write(ctx.path(ADDR_FILE), format!("{bound}\n"))?;

    let node = ctx.transport.node("robot-sim")?;
    let telemetry = iox::telemetry_service(&node)?.publisher_builder().create()?;
    let mut csv = BufWriter::new(std::fs::File::create(ctx.path("robot.csv"))?);
    writeln!(csv, "t_ns,state,cmd_x,cmd_y,cmd_z,act_x,act_y,act_z,vel_x,vel_y,vel_z")?;
    ctx.ready()?;
    ctx.log(format!("listening on {bound}, servo {} Hz", cfg.servo_rate_hz));

    let mut publish_error = None;
    let mut write_error = None;
    let summary = server.run(|t| {
        if let Err(e) = telemetry.send_copy(*t) {
            publish_error = Some(format!("{e:?}"));
            return false;
        }
        let (c, a, v) = (t.commanded.position.0, t.actual.position.0, t.velocity_mm_s.0);
        if let Err(e) = writeln!(
            csv,
            "{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4}",
            t.t_ns, t.state, c[0], c[1], c[2], a[0], a[1], a[2], v[0], v[1], v[2]
        ) {
            write_error = Some(e);
            return false;
        }
        // Leave on SIGTERM / SIGINT (iceoryx2 catches them for us).
        t.tick % 10 != 0 || node.wait(Duration::ZERO).is_ok()
    })?;
    csv.flush()?;
    ctx.log(format!(
        "stopped after {} ticks ({} late, {} folded), {} connections",
        summary.ticks, summary.late_ticks, summary.folded_ticks, summary.connections
    ));
    if let Some(e) = publish_error {
        return Err(format!("publishing telemetry: {e}").into());
    }
    if let Some(e) = write_error {
        return Err(format!("writing robot.csv: {e}").into());
    }
    Ok(())
}
