//! `robot`: the control stage. Turns each motion estimate into an arm
//! target with the control law, keeps level-1 bounds (a target outside the
//! safe workspace is never sent), loads level 2 into the controller, and
//! drives the arm through its own protocol.

use iceoryx2::prelude::*;
use robot::control::{ControlLaw, Decision, DecisionEdges, Edge, SafeWorkspace};
use robot::driver::ArmClient;
use robot::link::{Fault, Link, Order, Report};
use robot::predict::{Predictor, PredictorKind, PredictorParams};
use robot::trajectory::MotionLimits;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::time::Duration;
use wire::clock::now_ns;
use wire::events::{EventLog, Level};
use wire::run::{RunContext, main_with};
use wire::{CommandOutcome, ControllerState, Pose, RobotCommand, iox, services};

/// How long a refused command's line may take to reach the file before
/// the command is published anyway (a disk that slow loses the line if
/// the stage is then killed; it is not worth more of the loop's time).
const REFUSAL_WRITTEN_WITHIN: Duration = Duration::from_millis(20);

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
        if let Ok(text) = std::fs::read_to_string(&file)
            && let Ok(a) = text.trim().parse()
        {
            return Ok(a);
        }
        if now_ns() > deadline {
            return Err(format!("{} did not appear: is robot-sim running?", file.display()).into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The workspace the supervisor wrote for this acquisition.
fn wait_for_workspace(ctx: &RunContext) -> Result<SafeWorkspace, Box<dyn std::error::Error + Send + Sync>> {
    let deadline = now_ns() + (ctx.config.robot.connect_timeout_s * 1e9) as u64;
    loop {
        if let Some(w) = SafeWorkspace::read(&ctx.run_dir)? {
            return Ok(w);
        }
        if now_ns() > deadline {
            return Err(
                format!("{} did not appear: the supervisor prepares the arm before this stage starts", ctx.path(wire::run::WORKSPACE_FILE).display()).into()
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Takes the arm over at standby. A predecessor that died while tracking
/// leaves the arm tracking (until the watchdog stops it): stop it first. An
/// arm in e-stop, error or without power is not this stage's to revive.
fn take_over(arm: &mut ArmClient, ctx: &RunContext) -> Result<Pose, Box<dyn std::error::Error + Send + Sync>> {
    let until = now_ns() + 2_000_000_000;
    loop {
        let state = arm.read_state_id()?;
        match ControllerState::from_code(state) {
            Some(ControllerState::Standby) => return Ok(arm.read_pose()?),
            Some(ControllerState::Moving) => {
                ctx.log("the arm is still tracking (a previous robot stage): stopping it first");
                arm.stop()?;
            }
            Some(ControllerState::Stopping) => {}
            other => return Err(format!(
                "the controller is in state {state} ({other:?}), not standby: the arm must be brought up (and an e-stop released) by a person or the supervisor"
            )
            .into()),
        }
        if now_ns() > until {
            return Err("the arm did not come to standby within 2 s".into());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config;
    let addr = controller_address(&ctx)?;
    let timeout = Duration::from_secs_f64(cfg.robot.connect_timeout_s);
    let mut arm = ArmClient::connect_within(addr, Duration::from_millis(500), timeout)?;
    // The supervisor brought the arm up, centred the safe workspace on its
    // pose at the start of the acquisition and loaded level 2; this stage
    // keeps level 1 on the same box, also after a restart.
    let workspace = wait_for_workspace(&ctx)?;
    let start = take_over(&mut arm, &ctx)?;
    let watchdog_s = cfg.robot.watchdog_ms * 1e-3;
    if cfg.tracking.enabled {
        arm.start_tracking(watchdog_s)?;
    }
    let kind = PredictorKind::from_name(&cfg.robot.predictor)
        .ok_or_else(|| format!("robot.predictor = {:?}: use \"kalman\", \"alpha-beta\" or \"none\"", cfg.robot.predictor))?;
    let predictor = Predictor::new(PredictorParams {
        kind,
        accel_noise_mm_s2: cfg.robot.predictor_accel_noise_mm_s2,
        measurement_noise_mm: cfg.robot.predictor_measurement_noise_mm,
        ..PredictorParams::default()
    });
    let mut law = ControlLaw::new(&cfg.tracking, workspace)
        .with_predictor(predictor, MotionLimits { max_speed_mm_s: cfg.safety.max_speed_mm_s, max_accel_mm_s2: cfg.safety.max_accel_mm_s2 });

    let node = ctx.transport.node("robot")?;
    let motion = iox::motion_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::MOTION)?.listener_builder().create()?;
    let commands = iox::robot_command_service(&node)?.publisher_builder().create()?;
    let mut csv = ctx.append_csv("robot-commands.csv", "frame,t_acq_ns,t_estimated_ns,t_command_ns,outcome,reason,target_x,target_y,target_z,confidence")?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let on_motion = waitset.attach_notification(&wake)?;
    let stream_every = (cfg.robot.stream_interval_ms > 0.0).then(|| Duration::from_secs_f64(cfg.robot.stream_interval_ms * 1e-3));
    let stream = stream_every.map(|d| waitset.attach_interval(d)).transpose()?;
    // The arm's connection on its own thread (robot::link): the loop never
    // waits for the controller's answers. It re-sends the target often
    // enough that the watchdog never fires while this stage lives and holds.
    let keep_alive = Duration::from_secs_f64(watchdog_s / 3.0);
    let link = Link::start(arm, start, keep_alive, watchdog_s, cfg.tracking.enabled, ctx.events()?);
    // The link's reports are read on every wake-up; this one comes even
    // without estimates or streaming, so a failed connection ends the
    // stage (and its restart policy applies) while it holds.
    let _reports_tick = waitset.attach_interval(keep_alive)?;
    ctx.ready()?;
    ctx.log(format!("connected to {addr}; workspace centred on {:?}; tracking {}, predictor {}", start.position.0, cfg.tracking.enabled, cfg.robot.predictor));

    let mut injection = Injection::from_args(&ctx.extra_args)?.filter(|_| wire::run::first_start());
    if let Some(i) = &injection {
        ctx.log(format!("FAULT INJECTION: {:?} after {} s (a test of the safety levels)", i.kind, i.after_ns as f64 * 1e-9));
    }
    let started_ns = now_ns();
    let mut events = ctx.events()?;
    let mut availability = Availability { unavailable_since: None };
    let mut edges = DecisionEdges::default();
    let mut last_target: Pose = start;
    let mut skipped = 0u64;
    let mut failure: Option<String> = None;
    let result = iox::run_waitset(&waitset, |id| {
        for report in link.reports() {
            match report {
                Report::Failed(why) => {
                    failure = Some(why);
                    return CallbackProgression::Stop;
                }
                r => availability.note(&r, &mut events),
            }
        }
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
                let fault = injection.as_ref().filter(|i| now_ns() > started_ns + i.after_ns).map(|i| i.kind);
                if let Some(FaultKind::Connection(kind)) = fault {
                    injection = None;
                    ctx.log(format!("FAULT INJECTION: committing {kind:?}"));
                    link.order(Order::Fault(kind));
                }
                let mut decision = law.decide_at(&e, now_ns());
                if let (Some(FaultKind::RefusedTargets), Decision::Send(pose)) = (fault, decision) {
                    // A computation gone wrong after the law: level 1, the
                    // last check before sending, must refuse its targets.
                    let mut bad = pose;
                    bad.position.0[0] += 80.0;
                    decision = if workspace.contains(bad.position) {
                        Decision::Send(bad)
                    } else {
                        Decision::Refuse(robot::control::RefuseReason::OutsideWorkspace { target: bad.position })
                    };
                }
                // The loop latency ends here, when the command is computed;
                // the controller's answer comes after its own latency.
                let t_command_ns = now_ns();
                let mut target = last_target;
                if let Decision::Send(pose) = decision {
                    link.order(Order::Target { pose, fresh: true });
                    last_target = pose;
                    target = pose;
                }
                for edge in edges.observe(&decision, e.frame) {
                    record(&mut events, &edge);
                }
                // An arm that took no target at its last answer holds: a
                // sent decision is a hold in the records then.
                let (outcome, reason) = match (decision, availability.unavailable_since) {
                    (Decision::Send(_), Some(state)) => (CommandOutcome::Held, format!("ArmUnavailable {{ state: {state} }}")),
                    (Decision::Send(_), None) => (CommandOutcome::Sent, "sent".to_string()),
                    (Decision::Hold(r), _) => (CommandOutcome::Held, format!("{r:?}")),
                    (Decision::Refuse(r), _) => (CommandOutcome::Refused, format!("{r:?}")),
                };
                wire::run::progressed();
                let p = target.position.0;
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},\"{}\",{:.5},{:.5},{:.5},{:.4}",
                    e.frame, e.t_acq_ns, e.t_estimated_ns, t_command_ns, outcome as u32, reason, p[0], p[1], p[2], e.confidence
                );
                if outcome == CommandOutcome::Refused {
                    // Refusals are the evidence of a level-1 kill, which
                    // comes a moment after the last of them: on the disk
                    // before the supervisor can see it. Nothing goes to
                    // the arm while this waits.
                    csv.send_and_wait(REFUSAL_WRITTEN_WITHIN);
                } else {
                    csv.send();
                }
                let _ = commands.send_copy(RobotCommand {
                    frame: e.frame,
                    t_acq_ns: e.t_acq_ns,
                    t_command_ns,
                    target: target.position,
                    outcome: outcome as u32,
                    _reserved: 0,
                });
            }
        }
        if stream.as_ref().is_some_and(|s| id.has_event_from(s))
            && let Some(pose) = law.stream_at(now_ns(), link.answer_ns(), 4 * keep_alive.as_nanos() as u64)
        {
            link.order(Order::Target { pose, fresh: false });
            last_target = pose;
        }
        CallbackProgression::Continue
    });
    drop(csv);
    if let Some((cause, since)) = edges.close() {
        events.record(event_level(cause), cause, "hold", format!("still holding when the run ended (since frame {since})"), None);
    }
    // Leaving: the link brings the arm to rest, whatever ended the loop.
    let stopped = link.finish();
    let c = law.counts();
    ctx.log(format!(
        "decisions: {} sent, {} held, {} refused; {} targets streamed between them; {skipped} stale estimates skipped",
        c.sent,
        c.held(),
        c.refused,
        c.streamed
    ));
    if let Some(f) = failure {
        return Err(f.into());
    }
    result?;
    stopped?;
    Ok(())
}

/// Faults this stage can be told to commit (`--inject-fault KIND@SECONDS`
/// in `stages.robot.args`), to test the levels behind it. Only at the
/// stage's first start: a restarted stage behaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FaultKind {
    /// Targets shifted 80 mm after the law: level 1 refuses each.
    RefusedTargets,
    /// A fault the connection commits past level 1 ([`Fault`]).
    Connection(Fault),
}

#[derive(Debug)]
struct Injection {
    kind: FaultKind,
    after_ns: u64,
}

impl Injection {
    fn from_args(args: &[String]) -> Result<Option<Injection>, String> {
        let Some(i) = args.iter().position(|a| a == "--inject-fault") else {
            return match args.first() {
                Some(a) => Err(format!("unknown argument {a:?}: the robot stage takes only --inject-fault KIND@SECONDS")),
                None => Ok(None),
            };
        };
        let spec = args.get(i + 1).ok_or("--inject-fault needs KIND@SECONDS")?;
        let (kind, at) = spec.split_once('@').ok_or_else(|| format!("--inject-fault {spec:?}: expected KIND@SECONDS"))?;
        let kind = match kind {
            "refused-targets" => FaultKind::RefusedTargets,
            "out-of-bounds" => FaultKind::Connection(Fault::OutOfBounds),
            "nan" => FaultKind::Connection(Fault::Nan),
            "drop-connection" => FaultKind::Connection(Fault::DropConnection),
            other => return Err(format!("--inject-fault: unknown fault {other:?}: refused-targets, out-of-bounds, nan or drop-connection")),
        };
        let s: f64 = at.parse().map_err(|_| format!("--inject-fault {spec:?}: {at:?} is not a number of seconds"))?;
        Ok(Some(Injection { kind, after_ns: (s.max(0.0) * 1e9) as u64 }))
    }
}

/// Records when the arm stops and starts taking targets.
struct Availability {
    unavailable_since: Option<u32>,
}

impl Availability {
    fn note(&mut self, report: &Report, events: &mut EventLog) {
        match (report, self.unavailable_since) {
            (Report::Unavailable(state), None) => {
                self.unavailable_since = Some(*state);
                let _ = events.record(
                    Level::Tracking,
                    "arm-unavailable",
                    "hold",
                    format!("the controller takes no targets in state {state} ({:?}); holding until it is back at standby", ControllerState::from_code(*state)),
                    None,
                );
            }
            (Report::Taken, Some(_)) => {
                self.unavailable_since = None;
                let _ = events.record(Level::Tracking, "arm-unavailable", "resume", "the arm takes targets again", None);
            }
            _ => {}
        }
    }
}

/// One edge of the decisions on the event log: a refusal is level 1 (the
/// command bounds acted); holds are the loop's own.
fn event_level(cause: &str) -> Level {
    if cause.starts_with("refused") { Level::CommandBounds } else { Level::Tracking }
}

fn record(events: &mut EventLog, edge: &Edge) {
    match edge {
        Edge::Began { cause, frame, detail } => {
            let action = if cause.starts_with("refused") { "not-sent; arm holds its last target" } else { "hold" };
            events.record(event_level(cause), cause, action, format!("began: {detail}"), Some(*frame));
        }
        Edge::Ended { cause, frame, frames } => {
            events.record(event_level(cause), cause, "resume", format!("ended after {frames} frames; tracking again"), Some(*frame));
        }
    }
}
