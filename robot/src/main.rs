//! `robot`: the control stage. Turns each motion estimate into an arm
//! target with the control law, keeps level-1 bounds (a target outside the
//! safe workspace is never sent), loads level 2 into the controller, and
//! drives the arm through its own protocol.

use robot::control::{ControlLaw, Decision, DecisionEdges, Edge, SafeWorkspace};
use robot::driver::ArmClient;
use robot::predict::{Predictor, PredictorKind, PredictorParams};
use robot::trajectory::MotionLimits;
use std::io::{BufWriter, Write};
use std::net::SocketAddr;
use std::time::Duration;
use iceoryx2::prelude::*;
use wire::clock::now_ns;
use wire::events::{EventLog, Level};
use wire::run::{RunContext, main_with};
use wire::{Pose, RobotCommand, iox, services};

fn main() {
    main_with("robot", run)
}

/// The controller's address: the configured one, or the one the simulator
/// wrote when it picked a free port.
fn controller_address(ctx: &RunContext) -> Result<SocketAddr, Box<dyn std::error::Error + Send + Sync>> {
    let addr: SocketAddr = ctx.config.robot.address.parse()?;
    if addr.port() != 0 {
        return Ok(addr);
    }
    let file = ctx.path("robot-sim.addr");
    let deadline = now_ns() + (ctx.config.robot.connect_timeout_s * 1e9) as u64;
    loop {
        if let Ok(text) = std::fs::read_to_string(&file) {
            if let Ok(a) = text.trim().parse() {
                return Ok(a);
            }
        }
        if now_ns() > deadline {
            return Err(format!("{} did not appear: is robot-sim running?", file.display()).into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn run(ctx: RunContext) -> wire::run::anyhow_like::Result {
    let cfg = &ctx.config;
    let addr = controller_address(&ctx)?;
    let timeout = Duration::from_secs_f64(cfg.robot.connect_timeout_s);
    let mut arm = ArmClient::connect_within(addr, Duration::from_millis(500), timeout)?;
    arm.bring_up()?;
    // The safe workspace is centred on the arm's pose at the start of the
    // acquisition (level 1 here, level 2 loaded into the controller).
    let start = arm.read_pose()?;
    let workspace = SafeWorkspace::from_config(&cfg.safety, start.position);
    arm.set_safe_space(workspace.to_safe_space())?;
    arm.set_motion_limits(MotionLimits { max_speed_mm_s: cfg.safety.max_speed_mm_s, max_accel_mm_s2: cfg.safety.max_accel_mm_s2 })?;
    let watchdog_s = cfg.robot.watchdog_ms * 1e-3;
    if cfg.tracking.enabled {
        arm.start_tracking(watchdog_s)?;
    }
    let kind = PredictorKind::from_name(&cfg.robot.predictor).ok_or_else(|| format!("robot.predictor = {:?}: use \"kalman\", \"alpha-beta\" or \"none\"", cfg.robot.predictor))?;
    let predictor = Predictor::new(PredictorParams {
        kind,
        accel_noise_mm_s2: cfg.robot.predictor_accel_noise_mm_s2,
        measurement_noise_mm: cfg.robot.predictor_measurement_noise_mm,
        ..PredictorParams::default()
    });
    let mut law = ControlLaw::new(&cfg.tracking, workspace).with_predictor(predictor, MotionLimits { max_speed_mm_s: cfg.safety.max_speed_mm_s, max_accel_mm_s2: cfg.safety.max_accel_mm_s2 });

    let node = ctx.transport.node("robot")?;
    let motion = iox::motion_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::MOTION)?.listener_builder().create()?;
    let commands = iox::robot_command_service(&node)?.publisher_builder().create()?;
    let mut csv = BufWriter::new(std::fs::File::create(ctx.path("robot-commands.csv"))?);
    writeln!(csv, "frame,t_acq_ns,t_estimated_ns,t_command_ns,t_acked_ns,outcome,reason,target_x,target_y,target_z,confidence")?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let on_motion = waitset.attach_notification(&wake)?;
    // Re-send the target often enough that the watchdog never fires while
    // this stage is alive and holding.
    let keep_alive = Duration::from_secs_f64(watchdog_s / 3.0);
    let tick = waitset.attach_interval(keep_alive)?;
    let stream_every = (cfg.robot.stream_interval_ms > 0.0).then(|| Duration::from_secs_f64(cfg.robot.stream_interval_ms * 1e-3));
    let stream = stream_every.map(|d| waitset.attach_interval(d)).transpose()?;
    // How long the controller takes to answer a motion command: the lead
    // the streamed targets need.
    let mut answer_ns = 0.0f64;
    ctx.ready()?;
    ctx.log(format!("connected to {addr}; workspace centred on {:?}; tracking {}, predictor {}", start.position.0, cfg.tracking.enabled, cfg.robot.predictor));

    let mut events = ctx.events()?;
    let mut edges = DecisionEdges::default();
    let mut last_target: Pose = start;
    let mut last_sent_ns = now_ns();
    let mut skipped = 0u64;
    let mut failure: Option<String> = None;
    let result = waitset.wait_and_process(|id| {
        if id.has_event_from(&on_motion) {
            let _ = wake.try_wait(|_| {});
            // Act on the newest estimate; older ones are stale.
            let newest = match iox::newest(|| motion.receive(), &mut skipped) {
                Ok(n) => n.map(|s| *s.payload()),
                Err(e) => {
                    failure = Some(format!("receiving estimates: {e:?}"));
                    return CallbackProgression::Stop;
                }
            };
            if let Some(e) = newest {
                let decision = law.decide_at(&e, now_ns());
                // The loop latency ends here, when the command is computed;
                // the controller's answer comes after its own latency.
                let t_command_ns = now_ns();
                let mut target = last_target;
                if let Decision::Send(pose) = decision {
                    if let Err(err) = arm.update_target(pose) {
                        failure = Some(format!("sending a target: {err}"));
                        return CallbackProgression::Stop;
                    }
                    last_target = pose;
                    last_sent_ns = now_ns();
                    target = pose;
                    answer_ns = 0.9 * answer_ns + 0.1 * (last_sent_ns - t_command_ns) as f64;
                }
                let t_acked_ns = now_ns();
                for edge in edges.observe(&decision, e.frame) {
                    if let Err(err) = record(&mut events, &edge) {
                        failure = Some(format!("writing {}: {err}", events.path().display()));
                        return CallbackProgression::Stop;
                    }
                }
                let reason = match decision {
                    Decision::Send(_) => "sent".to_string(),
                    Decision::Hold(r) => format!("{r:?}"),
                    Decision::Refuse(r) => format!("{r:?}"),
                };
                let p = target.position.0;
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},{},\"{}\",{:.5},{:.5},{:.5},{:.4}",
                    e.frame, e.t_acq_ns, e.t_estimated_ns, t_command_ns, t_acked_ns, decision.outcome_code(), reason, p[0], p[1], p[2], e.confidence
                );
                let _ = commands.send_copy(RobotCommand {
                    frame: e.frame,
                    t_acq_ns: e.t_acq_ns,
                    t_command_ns,
                    target: target.position,
                    outcome: decision.outcome_code(),
                    _reserved: 0,
                });
            }
        }
        if stream.as_ref().is_some_and(|s| id.has_event_from(s)) {
            let now = now_ns();
            if let Some(pose) = law.stream_at(now, answer_ns as u64, 4 * keep_alive.as_nanos() as u64) {
                if let Err(err) = arm.update_target(pose) {
                    failure = Some(format!("streaming a target: {err}"));
                    return CallbackProgression::Stop;
                }
                last_target = pose;
                last_sent_ns = now_ns();
                answer_ns = 0.9 * answer_ns + 0.1 * (last_sent_ns - now) as f64;
            }
        }
        if id.has_event_from(&tick) && cfg.tracking.enabled && now_ns() - last_sent_ns > keep_alive.as_nanos() as u64 {
            if let Err(err) = arm.update_target(last_target) {
                failure = Some(format!("keeping the watchdog alive: {err}"));
                return CallbackProgression::Stop;
            }
            last_sent_ns = now_ns();
        }
        CallbackProgression::Continue
    });
    csv.flush()?;
    if let Some((cause, since)) = edges.close() {
        let level = if cause.starts_with("refused") { Level::CommandBounds } else { Level::Tracking };
        events.record(level, cause, "hold", format!("still holding when the run ended (since frame {since})"), None)?;
    }
    // Leaving: bring the arm to rest, whatever ended the loop.
    let stopped = arm.stop();
    let c = law.counts();
    ctx.log(format!("decisions: {} sent, {} held, {} refused; {} targets streamed between them; {skipped} stale estimates skipped", c.sent, c.held(), c.refused, c.streamed));
    if let Some(f) = failure {
        return Err(f.into());
    }
    result?;
    stopped?;
    Ok(())
}

/// One edge of the decisions on the event log: a refusal is level 1 (the
/// command bounds acted); holds are the loop's own.
fn record(events: &mut EventLog, edge: &Edge) -> std::io::Result<()> {
    let level = |cause: &str| if cause.starts_with("refused") { Level::CommandBounds } else { Level::Tracking };
    match edge {
        Edge::Began { cause, frame, detail } => {
            let action = if cause.starts_with("refused") { "not-sent; arm holds its last target" } else { "hold" };
            events.record(level(cause), cause, action, format!("began: {detail}"), Some(*frame))?;
        }
        Edge::Ended { cause, frame, frames } => {
            events.record(level(cause), cause, "resume", format!("ended after {frames} frames; tracking again"), Some(*frame))?;
        }
    }
    Ok(())
}
