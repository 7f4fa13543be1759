//! The supervisor's watch over the arm: what triggers levels 3 and 4, and
//! when the robot stage must be killed.
//!
//! [`ArmWatch`] is pure: it is fed the arm's telemetry, the robot stage's
//! decisions and the time, and answers with the [`Action`]s to take. The run
//! loop carries them out (through the supervisor's own connection to the
//! controller, and by signalling processes) and records each as an event.
//!
//! The checks, all on what the controller itself reports:
//! - the arm's actual position outside the safe workspace, or its speed
//!   above the level-2 limit (each with a small slack for the servo's
//!   one-millisecond steps): e-stop;
//! - no telemetry for `safety.telemetry_timeout_ms` while the arm has power
//!   (a dead or hung controller link): e-stop;
//! - an e-stop, whoever caused it, that has not brought the arm to rest
//!   within `safety.estop_rest_within_ms`: power cut;
//! - `safety.max_refusals_in_a_row` level-1 refusals in a row from the robot
//!   stage: kill it (its policy may restart it).

use wire::SafeWorkspace;
use wire::config::Safety;
use wire::{ControllerState, RobotCommand, RobotTelemetry};

/// What the run loop must do now.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Level 3: e-stop through the supervisor's own channel.
    EStop { cause: &'static str, detail: String },
    /// Level 4: the arm's power off, its controller ended.
    PowerCut { cause: &'static str, detail: String },
    /// Kill the robot stage.
    KillRobot { cause: &'static str, detail: String },
    /// Nothing to do, but worth a line on the event log (an e-stop came to
    /// rest, with how long it took).
    Note { level: wire::events::Level, cause: &'static str, detail: String },
}

/// What the watch has seen, for the report.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WatchCounts {
    pub telemetry_samples: u64,
    /// Samples with the arm outside the workspace (beyond the slack).
    pub outside_workspace: u64,
    pub over_speed: u64,
    pub estops: u64,
    pub power_cuts: u64,
    pub robot_kills: u64,
    /// The longest e-stop to rest, ns.
    pub longest_stop_ns: u64,
    /// The farthest the arm was outside the workspace, mm (0: never).
    pub max_outside_mm: f64,
}

/// The watch over one run's arm.
#[derive(Debug, Clone)]
pub struct ArmWatch {
    workspace: SafeWorkspace,
    max_speed_mm_s: f64,
    slack: f64,
    rest_within_ns: u64,
    telemetry_timeout_ns: u64,
    max_refusals: u32,
    /// When the newest telemetry sample arrived (the supervisor's clock).
    last_seen_ns: Option<u64>,
    last: Option<RobotTelemetry>,
    /// An e-stop under way: since when, and whether it was ours.
    stopping_since_ns: Option<u64>,
    power_cut: bool,
    /// The controller reports its e-stop latched (seen once per latch).
    estop_latched: bool,
    refusals_in_a_row: u32,
    counts: WatchCounts,
}

/// Whether the controller reports its 48 V off (nothing can move).
fn unpowered(state: u32) -> bool {
    state == ControllerState::PowerCut as u32
}

impl ArmWatch {
    pub fn new(safety: &Safety, workspace: SafeWorkspace) -> ArmWatch {
        ArmWatch {
            workspace,
            max_speed_mm_s: safety.max_speed_mm_s,
            slack: safety.telemetry_slack,
            rest_within_ns: (safety.estop_rest_within_ms * 1e6) as u64,
            telemetry_timeout_ns: (safety.telemetry_timeout_ms * 1e6) as u64,
            max_refusals: safety.max_refusals_in_a_row,
            last_seen_ns: None,
            last: None,
            stopping_since_ns: None,
            power_cut: false,
            estop_latched: false,
            refusals_in_a_row: 0,
            counts: WatchCounts::default(),
        }
    }

    pub fn counts(&self) -> WatchCounts {
        self.counts
    }

    pub fn workspace(&self) -> SafeWorkspace {
        self.workspace
    }

    /// The newest telemetry sample seen.
    pub fn last(&self) -> Option<RobotTelemetry> {
        self.last
    }

    pub fn is_power_cut(&self) -> bool {
        self.power_cut
    }

    /// Whether an e-stop is under way (sent, the arm not yet at rest).
    pub fn is_stopping(&self) -> bool {
        self.stopping_since_ns.is_some()
    }

    /// One telemetry sample, received at `now_ns`.
    pub fn on_telemetry(&mut self, t: &RobotTelemetry, now_ns: u64) -> Vec<Action> {
        self.counts.telemetry_samples += 1;
        self.last_seen_ns = Some(now_ns);
        self.last = Some(*t);
        let mut actions = Vec::new();
        let outside = self.workspace.outside_mm(t.actual.position);
        if outside > 0.0 {
            self.counts.max_outside_mm = self.counts.max_outside_mm.max(outside);
        }
        let speed = t.velocity_mm_s.norm();
        let latched = t.state == ControllerState::EmergencyStop as u32;
        if latched && !self.estop_latched && self.stopping_since_ns.is_none() {
            // An e-stop from elsewhere (the button, the controller): watched
            // like ours.
            self.stopping_since_ns = Some(now_ns);
            actions.push(Action::Note {
                level: wire::events::Level::EStop,
                cause: "estop-seen",
                detail: format!("the controller reports an e-stop at {speed:.1} mm/s"),
            });
        }
        self.estop_latched = latched;
        if self.stopping_since_ns.is_none() && !self.power_cut && !latched {
            if outside > self.slack {
                self.counts.outside_workspace += 1;
                actions.push(Action::EStop {
                    cause: "arm-outside-workspace",
                    detail: format!("actual position {:?} is {outside:.3} mm outside the safe workspace", t.actual.position.0),
                });
            } else if speed > self.max_speed_mm_s + self.slack {
                self.counts.over_speed += 1;
                actions.push(Action::EStop { cause: "arm-over-speed", detail: format!("{speed:.2} mm/s, above the {:.1} mm/s limit", self.max_speed_mm_s) });
            }
        }
        if let Some(since) = self.stopping_since_ns
            && speed == 0.0
        {
            let took = now_ns.saturating_sub(since);
            self.counts.longest_stop_ns = self.counts.longest_stop_ns.max(took);
            self.stopping_since_ns = None;
            actions.push(Action::Note {
                level: wire::events::Level::EStop,
                cause: "arm-at-rest",
                detail: format!("at rest {:.1} ms after the e-stop, at {:?}", took as f64 * 1e-6, t.actual.position.0),
            });
        }
        actions
    }

    /// One decision of the robot stage.
    pub fn on_command(&mut self, c: &RobotCommand) -> Vec<Action> {
        if wire::CommandOutcome::from_code(c.outcome) != Some(wire::CommandOutcome::Refused) {
            self.refusals_in_a_row = 0;
            return Vec::new();
        }
        self.refusals_in_a_row += 1;
        if self.refusals_in_a_row == self.max_refusals {
            self.counts.robot_kills += 1;
            self.refusals_in_a_row = 0;
            return vec![Action::KillRobot {
                cause: "robot-refused-repeatedly",
                detail: format!("{} commands in a row outside the safe workspace (last {:?})", self.max_refusals, c.target.0),
            }];
        }
        Vec::new()
    }

    /// The run loop tells the watch it sent an e-stop at `now_ns`.
    pub fn estop_sent(&mut self, now_ns: u64) {
        self.counts.estops += 1;
        self.stopping_since_ns.get_or_insert(now_ns);
    }

    /// The run loop tells the watch the arm's power is cut.
    pub fn power_cut_done(&mut self) {
        self.counts.power_cuts += 1;
        self.power_cut = true;
        self.stopping_since_ns = None;
    }

    /// Time passing: a stale telemetry stream, an e-stop that takes too long.
    pub fn on_tick(&mut self, now_ns: u64) -> Vec<Action> {
        if self.power_cut {
            return Vec::new();
        }
        let mut actions = Vec::new();
        let powered = self.last.is_some_and(|t| !unpowered(t.state));
        if let Some(seen) = self.last_seen_ns {
            let silent = now_ns.saturating_sub(seen);
            if powered && silent > self.telemetry_timeout_ns && self.stopping_since_ns.is_none() {
                actions.push(Action::EStop { cause: "telemetry-lost", detail: format!("no telemetry for {:.0} ms from a powered arm", silent as f64 * 1e-6) });
            }
        }
        if let Some(since) = self.stopping_since_ns {
            let waited = now_ns.saturating_sub(since);
            if waited > self.rest_within_ns {
                let speed = self.last.map_or(f64::NAN, |t| t.velocity_mm_s.norm());
                actions.push(Action::PowerCut {
                    cause: "estop-not-at-rest",
                    detail: format!("still not at rest {:.0} ms after the e-stop (last speed {speed:.2} mm/s)", waited as f64 * 1e-6),
                });
            }
        }
        actions
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::{Pose, WorldMm};

    fn watch() -> ArmWatch {
        ArmWatch::new(&Safety::default(), SafeWorkspace { centre: WorldMm([0.0, 0.0, 100.0]), half_mm: [50.0, 50.0, 5.0] })
    }

    fn sample(x: f64, vx: f64, state: ControllerState) -> RobotTelemetry {
        let p = Pose { position: WorldMm([x, 0.0, 100.0]), rotation_deg: [180.0, 0.0, 0.0] };
        RobotTelemetry { commanded: p, actual: p, velocity_mm_s: WorldMm([vx, 0.0, 0.0]), state: state as u32, ..Default::default() }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn an_arm_outside_the_workspace_or_too_fast_is_estopped_once() {
        let mut w = watch();
        assert!(w.on_telemetry(&sample(49.9, 20.0, ControllerState::Moving), MS).is_empty());
        let a = w.on_telemetry(&sample(50.2, 20.0, ControllerState::Moving), 2 * MS);
        assert!(matches!(a[..], [Action::EStop { cause: "arm-outside-workspace", .. }]), "{a:?}");
        w.estop_sent(2 * MS);
        // Not again while the stop is under way.
        assert!(w.on_telemetry(&sample(50.3, 10.0, ControllerState::EmergencyStop), 3 * MS).is_empty());
        let a = w.on_telemetry(&sample(50.3, 0.0, ControllerState::EmergencyStop), 22 * MS);
        assert!(matches!(a[..], [Action::Note { cause: "arm-at-rest", .. }]), "{a:?}");
        assert_eq!(w.counts().longest_stop_ns, 20 * MS);
        // The latch stays: no more events while it does.
        for t in 23..100 {
            assert!(w.on_telemetry(&sample(50.3, 0.0, ControllerState::EmergencyStop), t * MS).is_empty());
        }
        let mut w = watch();
        let a = w.on_telemetry(&sample(0.0, 51.0, ControllerState::Moving), MS);
        assert!(matches!(a[..], [Action::EStop { cause: "arm-over-speed", .. }]), "{a:?}");
    }

    #[test]
    fn an_estop_that_does_not_stop_the_arm_cuts_its_power() {
        let mut w = watch();
        w.on_telemetry(&sample(0.0, 40.0, ControllerState::Moving), 0);
        w.estop_sent(MS);
        for t in (2..60).map(|t| t * MS) {
            w.on_telemetry(&sample(0.0, 40.0, ControllerState::EmergencyStop), t);
            assert!(w.on_tick(t).is_empty(), "within the bound at {t}");
        }
        let a = w.on_tick(62 * MS);
        assert!(matches!(a[..], [Action::PowerCut { cause: "estop-not-at-rest", .. }]), "{a:?}");
        w.power_cut_done();
        assert!(w.on_tick(200 * MS).is_empty(), "nothing after the power is cut");
    }

    #[test]
    fn silence_from_a_powered_arm_is_estopped_then_cut() {
        let mut w = watch();
        w.on_telemetry(&sample(0.0, 5.0, ControllerState::Moving), 0);
        assert!(w.on_tick(50 * MS).is_empty());
        let a = w.on_tick(51 * MS);
        assert!(matches!(a[..], [Action::EStop { cause: "telemetry-lost", .. }]), "{a:?}");
        w.estop_sent(51 * MS);
        let a = w.on_tick(112 * MS);
        assert!(matches!(a[..], [Action::PowerCut { .. }]), "{a:?}");
        // An unpowered arm may be silent.
        let mut w = watch();
        w.on_telemetry(&sample(0.0, 0.0, ControllerState::PowerCut), 0);
        assert!(w.on_tick(500 * MS).is_empty());
    }

    #[test]
    fn repeated_refusals_kill_the_robot_stage_and_a_sent_command_resets_the_count() {
        let mut w = watch();
        let c = |outcome| RobotCommand { outcome, ..Default::default() };
        for _ in 0..9 {
            assert!(w.on_command(&c(3)).is_empty());
        }
        assert!(w.on_command(&c(1)).is_empty());
        for _ in 0..9 {
            assert!(w.on_command(&c(3)).is_empty());
        }
        assert!(matches!(w.on_command(&c(3))[..], [Action::KillRobot { .. }]));
        assert_eq!(w.counts().robot_kills, 1);
    }
}
