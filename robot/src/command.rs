//! What became of each estimate, as the robot stage records it: the target
//! the arm was ordered to, the outcome and reason in `robot-commands.csv`
//! and on the command stream, and the events that mark where runs of holds,
//! refusals and the arm's unavailability begin and end.
//!
//! The supervisor's level-1 watch reads the outcomes, and a person reviewing
//! the run reads the events, so both say the same thing in one place here:
//! the stage's loop only moves them to the file, the stream and the link.

use crate::control::{Decision, Edge};
use crate::link::{Order, Report};
use wire::events::{EventLog, Level};
use wire::{CommandOutcome, ControllerState, Pose};

/// The target the arm was last ordered to: a fresh one from an estimate, or
/// one streamed between estimates. A hold or a refusal orders nothing, and
/// its record shows this one (the arm holds it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aim {
    last: Pose,
}

impl Aim {
    /// Before any order: the arm's pose when the stage took it over.
    pub fn new(start: Pose) -> Aim {
        Aim { last: start }
    }

    /// The order a decision makes: its target, fresh (it may re-enter
    /// tracking after a stop from outside), for a sent one; none otherwise.
    pub fn decided(&mut self, decision: &Decision) -> Option<Order> {
        match decision {
            Decision::Send(pose) => Some(self.order(*pose, true)),
            Decision::Hold(_) | Decision::Refuse(_) => None,
        }
    }

    /// The order for a target streamed between estimates (not fresh: it
    /// does not re-enter tracking).
    pub fn streamed(&mut self, pose: Pose) -> Order {
        self.order(pose, false)
    }

    /// The target last ordered.
    pub fn last(&self) -> Pose {
        self.last
    }

    fn order(&mut self, pose: Pose, fresh: bool) -> Order {
        self.last = pose;
        Order::Target { pose, fresh }
    }
}

/// The outcome and reason recorded for a decision. An arm that took no
/// target at its last answer (`unavailable_since`: the state it reported)
/// holds: a sent decision is a hold in the records then.
pub fn recorded_outcome(decision: &Decision, unavailable_since: Option<u32>) -> (CommandOutcome, String) {
    match (decision, unavailable_since) {
        (Decision::Send(_), Some(state)) => (CommandOutcome::Held, format!("ArmUnavailable {{ state: {state} }}")),
        (Decision::Send(_), None) => (CommandOutcome::Sent, "sent".to_string()),
        (Decision::Hold(r), _) => (CommandOutcome::Held, format!("{r:?}")),
        (Decision::Refuse(r), _) => (CommandOutcome::Refused, format!("{r:?}")),
    }
}

/// Records when the arm stops and starts taking targets, from the link's
/// reports: one event when it stops, one when it is back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Availability {
    unavailable_since: Option<u32>,
}

impl Availability {
    /// The state the arm reported when it stopped taking targets, while it
    /// takes none.
    pub fn unavailable_since(&self) -> Option<u32> {
        self.unavailable_since
    }

    /// Takes one report in; the edges go to `events`. A failed connection
    /// is not this record's (the stage ends on it).
    pub fn note(&mut self, report: &Report, events: &mut EventLog) {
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

/// Whether a run of decisions with this cause is a run of refusals.
fn is_refusal(cause: &str) -> bool {
    cause.starts_with("refused")
}

/// The level of a run of decisions on the event log: a refusal is level 1
/// (the command bounds acted); holds are the loop's own.
pub fn event_level(cause: &str) -> Level {
    if is_refusal(cause) { Level::CommandBounds } else { Level::Tracking }
}

/// Puts one edge of the decisions ([`crate::control::DecisionEdges`]) on
/// the event log.
pub fn record_edge(events: &mut EventLog, edge: &Edge) {
    match edge {
        Edge::Began { cause, frame, detail } => {
            let action = if is_refusal(cause) { "not-sent; arm holds its last target" } else { "hold" };
            events.record(event_level(cause), cause, action, format!("began: {detail}"), Some(*frame));
        }
        Edge::Ended { cause, frame, frames } => {
            events.record(event_level(cause), cause, "resume", format!("ended after {frames} frames; tracking again"), Some(*frame));
        }
    }
}

/// At the end of the run: the run of holds (`cause`, since frame `since`)
/// still open, on the event log.
pub fn record_still_open(events: &mut EventLog, cause: &str, since: u64) {
    events.record(event_level(cause), cause, "hold", format!("still holding when the run ended (since frame {since})"), None);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{HoldReason, RefuseReason};
    use wire::WorldMm;

    fn pose(x: f64) -> Pose {
        Pose { position: WorldMm([x, 0.0, 100.0]), rotation_deg: [180.0, 0.0, 0.0] }
    }

    fn events(name: &str) -> (EventLog, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("tandem-robot-command-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        (EventLog::open(&dir, "robot").unwrap(), dir)
    }

    #[test]
    fn a_hold_or_a_refusal_orders_nothing_and_records_the_last_target_ordered_fresh_or_streamed() {
        let mut aim = Aim::new(pose(0.0));
        let held = Decision::Hold(HoldReason::LowConfidence { confidence: 0.1 });
        let refused = Decision::Refuse(RefuseReason::OutsideWorkspace { target: WorldMm([99.0, 0.0, 100.0]) });
        assert_eq!(aim.decided(&held), None);
        assert_eq!(aim.last(), pose(0.0), "before any order: the pose at take-over");
        assert_eq!(aim.decided(&Decision::Send(pose(1.0))), Some(Order::Target { pose: pose(1.0), fresh: true }));
        assert_eq!(aim.decided(&refused), None);
        assert_eq!(aim.last(), pose(1.0));
        assert_eq!(aim.streamed(pose(1.5)), Order::Target { pose: pose(1.5), fresh: false });
        assert_eq!(aim.decided(&held), None);
        assert_eq!(aim.last(), pose(1.5), "a streamed target is the one the arm holds");
    }

    #[test]
    fn a_sent_decision_is_recorded_as_held_while_the_arm_takes_no_targets() {
        let sent = Decision::Send(pose(1.0));
        assert_eq!(recorded_outcome(&sent, None), (CommandOutcome::Sent, "sent".to_string()));
        assert_eq!(recorded_outcome(&sent, Some(4)), (CommandOutcome::Held, "ArmUnavailable { state: 4 }".to_string()));
        let held = Decision::Hold(HoldReason::LowConfidence { confidence: 0.25 });
        assert_eq!(recorded_outcome(&held, Some(4)), (CommandOutcome::Held, "LowConfidence { confidence: 0.25 }".to_string()));
        let refused = Decision::Refuse(RefuseReason::OutsideWorkspace { target: WorldMm([81.0, 0.0, 100.0]) });
        let (outcome, reason) = recorded_outcome(&refused, Some(4));
        assert_eq!(outcome, CommandOutcome::Refused, "a refusal stays a refusal: level 1 counts it");
        assert_eq!(reason, "OutsideWorkspace { target: WorldMm([81.0, 0.0, 100.0]) }");
    }

    #[test]
    fn the_arm_becoming_unavailable_and_available_again_is_one_event_each() {
        let (mut log, dir) = events("availability");
        let mut a = Availability::default();
        a.note(&Report::Taken, &mut log);
        assert_eq!(a.unavailable_since(), None);
        a.note(&Report::Unavailable(5), &mut log);
        a.note(&Report::Unavailable(6), &mut log);
        assert_eq!(a.unavailable_since(), Some(5), "the state it stopped in");
        a.note(&Report::Failed("gone".into()), &mut log);
        a.note(&Report::Taken, &mut log);
        a.note(&Report::Taken, &mut log);
        assert_eq!(a.unavailable_since(), None);
        let seen: Vec<(&str, &str, Level)> = log.recorded().iter().map(|e| (e.cause.as_str(), e.action.as_str(), e.level)).collect();
        assert_eq!(seen, [("arm-unavailable", "hold", Level::Tracking), ("arm-unavailable", "resume", Level::Tracking)]);
        log.close();
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_run_of_refusals_is_a_level_1_event_and_a_run_of_holds_the_loops_own() {
        let (mut log, dir) = events("edges");
        record_edge(&mut log, &Edge::Began { cause: "refused-outside-workspace", frame: 7, detail: "OutsideWorkspace".into() });
        record_edge(&mut log, &Edge::Ended { cause: "refused-outside-workspace", frame: 9, frames: 2 });
        record_edge(&mut log, &Edge::Began { cause: "low-confidence", frame: 12, detail: "LowConfidence".into() });
        record_still_open(&mut log, "low-confidence", 12);
        let seen: Vec<(Level, &str, &str, Option<u64>)> = log.recorded().iter().map(|e| (e.level, e.action.as_str(), e.outcome.as_str(), e.frame)).collect();
        assert_eq!(
            seen,
            [
                (Level::CommandBounds, "not-sent; arm holds its last target", "began: OutsideWorkspace", Some(7)),
                (Level::CommandBounds, "resume", "ended after 2 frames; tracking again", Some(9)),
                (Level::Tracking, "hold", "began: LowConfidence", Some(12)),
                (Level::Tracking, "hold", "still holding when the run ended (since frame 12)", None),
            ]
        );
        log.close();
        let _ = std::fs::remove_dir_all(dir);
    }
}
