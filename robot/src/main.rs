//! `robot`: the control stage. Turns each motion estimate into an arm
//! target with the control law, keeps level-1 bounds (a target outside the
//! safe workspace is never sent), loads level 2 into the controller, and
//! drives the arm through its own protocol.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use robot::command::{self, Aim, Availability};
use robot::control::{ControlLaw, DecisionEdges, SafeWorkspace};
use robot::driver::ArmClient;
use robot::fault::{FaultKind, FaultPlan, Injection};
use robot::link::{Link, Order, Report};
use robot::predict::{Predictor, PredictorParams};
use robot::trajectory::MotionLimits;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::time::Duration;
use wire::clock::now_ns;
use wire::events::EventLog;
use wire::records::RecordFile;
use wire::run::{RunContext, main_with};
use wire::{CommandOutcome, ControllerState, MotionEstimate, Pose, RobotCommand, iox, services};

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
    let predictor = Predictor::new(PredictorParams {
        kind: cfg.robot.predictor,
        accel_noise_mm_s2: cfg.robot.predictor_accel_noise_mm_s2,
        measurement_noise_mm: cfg.robot.predictor_measurement_noise_mm,
        ..PredictorParams::default()
    });
    let law = ControlLaw::new(&cfg.tracking, workspace)
        .with_predictor(predictor, MotionLimits { max_speed_mm_s: cfg.safety.max_speed_mm_s, max_accel_mm_s2: cfg.safety.max_accel_mm_s2 });

    let node = ctx.transport.node("robot")?;
    let motion = iox::motion_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::MOTION)?.listener_builder().create()?;
    let commands = iox::robot_command_service(&node)?.publisher_builder().create()?;
    let csv = ctx.append_csv("robot-commands.csv", "frame,t_acq_ns,t_estimated_ns,t_command_ns,outcome,reason,target_x,target_y,target_z,confidence")?;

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

    let injection = Injection::from_args(&ctx.extra_args)?.filter(|_| wire::run::first_start());
    if let Some(i) = &injection {
        ctx.log(format!("FAULT INJECTION: {:?} after {} s (a test of the safety levels)", i.kind, i.after_ns as f64 * 1e-9));
    }
    let mut stage = Stage {
        ctx: &ctx,
        motion: &motion,
        wake: &wake,
        commands: &commands,
        faults: FaultPlan::new(injection, now_ns()),
        events: ctx.events()?,
        law,
        link,
        aim: Aim::new(start),
        availability: Availability::default(),
        edges: DecisionEdges::default(),
        csv,
        stream_max_age_ns: 4 * keep_alive.as_nanos() as u64,
        skipped: 0,
    };
    let mut failure: Option<String> = None;
    let result = iox::run_waitset(&waitset, |id| {
        let woken = Woken { motion: id.has_event_from(&on_motion), stream: stream.as_ref().is_some_and(|s| id.has_event_from(s)) };
        match stage.handle(woken) {
            Ok(()) => CallbackProgression::Continue,
            Err(why) => {
                failure = Some(why);
                CallbackProgression::Stop
            }
        }
    });
    let Stage { csv, mut edges, mut events, law, link, skipped, .. } = stage;
    drop(csv);
    if let Some((cause, since)) = edges.close() {
        command::record_still_open(&mut events, cause, since);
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

/// What woke the loop (the link's reports are read on every wake-up).
struct Woken {
    /// The estimator published an estimate.
    motion: bool,
    /// It is time to stream a target between estimates.
    stream: bool,
}

/// The loop's ports and memory: everything one wake-up needs.
struct Stage<'a> {
    ctx: &'a RunContext,
    motion: &'a Subscriber<ipc::Service, MotionEstimate, ()>,
    wake: &'a Listener<ipc::Service>,
    commands: &'a Publisher<ipc::Service, RobotCommand, ()>,
    faults: FaultPlan,
    events: EventLog,
    law: ControlLaw,
    link: Link,
    aim: Aim,
    availability: Availability,
    edges: DecisionEdges,
    csv: RecordFile,
    /// A prediction resting on an estimate older than this is not streamed.
    stream_max_age_ns: u64,
    /// Estimates overtaken by a newer one before they were acted on.
    skipped: u64,
}

impl Stage<'_> {
    /// One wake-up: the link's reports, then the newest estimate, then a
    /// streamed target. `Err`: why the stage ends.
    fn handle(&mut self, woken: Woken) -> Result<(), String> {
        for report in self.link.reports() {
            match report {
                Report::Failed(why) => return Err(why),
                r => self.availability.note(&r, &mut self.events),
            }
        }
        if woken.motion {
            let _ = self.wake.try_wait(|_| {});
            // Act on the newest estimate; older ones are stale.
            let newest = iox::newest(|| self.motion.receive(), &mut self.skipped).map_err(|e| format!("receiving estimates: {e:?}"))?;
            if let Some(e) = newest.map(|s| *s.payload()) {
                self.handle_estimate(&e);
            }
        }
        if woken.stream
            && let Some(pose) = self.law.stream_at(now_ns(), self.link.answer_ns(), self.stream_max_age_ns)
        {
            self.link.order(self.aim.streamed(pose));
        }
        Ok(())
    }

    /// One estimate: the law's decision (and an injected fault's), the
    /// order to the arm, the events, the record, then the command.
    fn handle_estimate(&mut self, e: &MotionEstimate) {
        let fault = self.faults.due_at(now_ns());
        if let Some(FaultKind::Connection(kind)) = fault {
            self.ctx.log(format!("FAULT INJECTION: committing {kind:?}"));
            self.link.order(Order::Fault(kind));
        }
        let mut decision = self.law.decide_at(e, now_ns());
        if let Some(fault) = fault {
            // A computation gone wrong after the law: level 1, the last
            // check before sending, must refuse its targets.
            decision = fault.apply(decision, &self.law.workspace());
        }
        // The loop latency ends here, when the command is computed;
        // the controller's answer comes after its own latency.
        let t_command_ns = now_ns();
        if let Some(order) = self.aim.decided(&decision) {
            self.link.order(order);
        }
        let target = self.aim.last();
        for edge in self.edges.observe(&decision, e.frame) {
            command::record_edge(&mut self.events, &edge);
        }
        let (outcome, reason) = command::recorded_outcome(&decision, self.availability.unavailable_since());
        wire::run::progressed();
        let p = target.position.0;
        let _ = writeln!(
            self.csv,
            "{},{},{},{},{},\"{}\",{:.5},{:.5},{:.5},{:.4}",
            e.frame, e.t_acq_ns, e.t_estimated_ns, t_command_ns, outcome as u32, reason, p[0], p[1], p[2], e.confidence
        );
        if outcome == CommandOutcome::Refused {
            // Refusals are the evidence of a level-1 kill, which
            // comes a moment after the last of them: on the disk
            // before the supervisor can see it. Nothing goes to
            // the arm while this waits.
            self.csv.send_and_wait(REFUSAL_WRITTEN_WITHIN);
        } else {
            self.csv.send();
        }
        let _ = self.commands.send_copy(RobotCommand {
            frame: e.frame,
            t_acq_ns: e.t_acq_ns,
            t_command_ns,
            target: target.position,
            outcome: outcome as u32,
            _reserved: 0,
        });
    }
}
