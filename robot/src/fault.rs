//! Faults the robot stage can be told to commit, to test the safety levels
//! behind level 1 (`--inject-fault KIND@SECONDS` in `stages.robot.args`).
//!
//! A fault is due once the stage has run for `SECONDS`, and only at the
//! stage's first start (the stage decides that): a restarted stage behaves,
//! so the test sees the levels recover. What each fault does:
//! - `refused-targets`: every target the law sends from then on is shifted
//!   [`REFUSED_TARGET_SHIFT_MM`] along x after the law, the way a
//!   computation gone wrong would; level 1, the last check before sending,
//!   must refuse it (and the supervisor then kills the stage);
//! - `out-of-bounds`, `nan`, `drop-connection`: committed once on the arm's
//!   connection, past level 1 ([`crate::link::Fault`]), for level 2 and the
//!   restart policy to catch.

use crate::control::{Decision, RefuseReason, SafeWorkspace};
use crate::link::Fault;

/// How far a `refused-targets` fault moves each target along x, mm: more
/// than the workspace's half-width, so level 1 refuses every one.
pub const REFUSED_TARGET_SHIFT_MM: f64 = 80.0;

/// A fault to commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// Targets shifted [`REFUSED_TARGET_SHIFT_MM`] after the law: level 1
    /// refuses each.
    RefusedTargets,
    /// A fault the connection commits past level 1 ([`Fault`]).
    Connection(Fault),
}

impl FaultKind {
    /// What the fault does to one decision of the law. Only a sent target
    /// of a `refused-targets` fault changes: shifted, and refused when the
    /// shift takes it out of `workspace`. Connection faults act on the link,
    /// not on decisions.
    pub fn apply(self, decision: Decision, workspace: &SafeWorkspace) -> Decision {
        match (self, decision) {
            (FaultKind::RefusedTargets, Decision::Send(pose)) => {
                let mut bad = pose;
                bad.position.0[0] += REFUSED_TARGET_SHIFT_MM;
                if workspace.contains(bad.position) { Decision::Send(bad) } else { Decision::Refuse(RefuseReason::OutsideWorkspace { target: bad.position }) }
            }
            _ => decision,
        }
    }
}

/// One fault and when it is due.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Injection {
    pub kind: FaultKind,
    /// Time since the stage started after which the fault is due, ns.
    pub after_ns: u64,
}

/// Why the stage's arguments do not name a fault to inject.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FaultSpecError {
    /// An argument other than `--inject-fault` (the first one given).
    #[error("unknown argument {0:?}: the robot stage takes only --inject-fault KIND@SECONDS")]
    UnknownArgument(String),
    /// `--inject-fault` with nothing after it.
    #[error("--inject-fault needs KIND@SECONDS")]
    MissingSpec,
    /// The spec has no `@`.
    #[error("--inject-fault {0:?}: expected KIND@SECONDS")]
    NoTime(String),
    /// The kind is none of the four.
    #[error("--inject-fault: unknown fault {0:?}: refused-targets, out-of-bounds, nan or drop-connection")]
    UnknownFault(String),
    /// The time (`spec`, then the part after `@`) is not a number.
    #[error("--inject-fault {0:?}: {1:?} is not a number of seconds")]
    NotSeconds(String, String),
}

impl Injection {
    /// The fault the stage's extra arguments name, if any: none, or exactly
    /// `--inject-fault KIND@SECONDS` (a negative time counts as 0).
    pub fn from_args(args: &[String]) -> Result<Option<Injection>, FaultSpecError> {
        let Some(i) = args.iter().position(|a| a == "--inject-fault") else {
            return match args.first() {
                Some(a) => Err(FaultSpecError::UnknownArgument(a.clone())),
                None => Ok(None),
            };
        };
        let spec = args.get(i + 1).ok_or(FaultSpecError::MissingSpec)?;
        let (kind, at) = spec.split_once('@').ok_or_else(|| FaultSpecError::NoTime(spec.clone()))?;
        let kind = match kind {
            "refused-targets" => FaultKind::RefusedTargets,
            "out-of-bounds" => FaultKind::Connection(Fault::OutOfBounds),
            "nan" => FaultKind::Connection(Fault::Nan),
            "drop-connection" => FaultKind::Connection(Fault::DropConnection),
            other => return Err(FaultSpecError::UnknownFault(other.to_string())),
        };
        let s: f64 = at.parse().map_err(|_| FaultSpecError::NotSeconds(spec.clone(), at.to_string()))?;
        Ok(Some(Injection { kind, after_ns: (s.max(0.0) * 1e9) as u64 }))
    }
}

/// The stage's fault, while it has one to commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultPlan {
    injection: Option<Injection>,
    started_ns: u64,
}

impl FaultPlan {
    /// `injection` for a stage that started at `started_ns`.
    pub fn new(injection: Option<Injection>, started_ns: u64) -> FaultPlan {
        FaultPlan { injection, started_ns }
    }

    /// The fault in force at `now_ns` (strictly after it is due), if any. A
    /// connection fault is committed once: it is returned this once and the
    /// plan is empty afterwards; a `refused-targets` fault lasts.
    pub fn due_at(&mut self, now_ns: u64) -> Option<FaultKind> {
        let kind = self.injection.filter(|i| now_ns > self.started_ns + i.after_ns).map(|i| i.kind);
        if let Some(FaultKind::Connection(_)) = kind {
            self.injection = None;
        }
        kind
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Safety;
    use wire::{Pose, WorldMm};

    fn args(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    fn workspace() -> SafeWorkspace {
        SafeWorkspace::from_config(&Safety::default(), WorldMm([0.0, 0.0, 100.0]))
    }

    #[test]
    fn each_fault_spec_parses_to_its_kind_and_time() {
        let parse = |a: &[&str]| Injection::from_args(&args(a)).unwrap();
        assert_eq!(parse(&[]), None, "no arguments, no fault");
        assert_eq!(parse(&["--inject-fault", "refused-targets@2"]), Some(Injection { kind: FaultKind::RefusedTargets, after_ns: 2_000_000_000 }));
        assert_eq!(parse(&["--inject-fault", "out-of-bounds@0.5"]), Some(Injection { kind: FaultKind::Connection(Fault::OutOfBounds), after_ns: 500_000_000 }));
        assert_eq!(parse(&["--inject-fault", "nan@1"]), Some(Injection { kind: FaultKind::Connection(Fault::Nan), after_ns: 1_000_000_000 }));
        assert_eq!(
            parse(&["--inject-fault", "drop-connection@3"]),
            Some(Injection { kind: FaultKind::Connection(Fault::DropConnection), after_ns: 3_000_000_000 })
        );
        assert_eq!(parse(&["--inject-fault", "nan@-4"]).map(|i| i.after_ns), Some(0), "a negative time is due at once");
    }

    #[test]
    fn a_bad_fault_spec_is_refused_with_what_is_wrong_in_words() {
        let error = |a: &[&str]| Injection::from_args(&args(a)).unwrap_err().to_string();
        assert_eq!(error(&["--fast"]), "unknown argument \"--fast\": the robot stage takes only --inject-fault KIND@SECONDS");
        assert_eq!(error(&["--inject-fault"]), "--inject-fault needs KIND@SECONDS");
        assert_eq!(error(&["--inject-fault", "nan"]), "--inject-fault \"nan\": expected KIND@SECONDS");
        assert_eq!(error(&["--inject-fault", "fire@2"]), "--inject-fault: unknown fault \"fire\": refused-targets, out-of-bounds, nan or drop-connection");
        assert_eq!(error(&["--inject-fault", "nan@soon"]), "--inject-fault \"nan@soon\": \"soon\" is not a number of seconds");
    }

    #[test]
    fn a_refused_targets_fault_after_its_start_turns_a_sent_target_into_a_refusal() {
        let injection = Injection { kind: FaultKind::RefusedTargets, after_ns: 2_000_000_000 };
        let mut plan = FaultPlan::new(Some(injection), 1_000);
        let sent = Decision::Send(Pose { position: WorldMm([1.0, -2.0, 100.0]), rotation_deg: [180.0, 0.0, 0.0] });
        let fault = plan.due_at(1_000 + 2_000_000_001);
        assert_eq!(fault, Some(FaultKind::RefusedTargets));
        let d = fault.unwrap().apply(sent, &workspace());
        assert_eq!(d, Decision::Refuse(RefuseReason::OutsideWorkspace { target: WorldMm([81.0, -2.0, 100.0]) }));
        // It lasts: every later target is refused too.
        assert_eq!(plan.due_at(1_000 + 9_000_000_000), Some(FaultKind::RefusedTargets));
        // Holds and refusals of the law's own stay what they were.
        let held = Decision::Hold(crate::control::HoldReason::LowConfidence { confidence: 0.1 });
        assert_eq!(FaultKind::RefusedTargets.apply(held, &workspace()), held);
    }

    #[test]
    fn before_its_start_a_fault_changes_nothing() {
        let injection = Injection { kind: FaultKind::RefusedTargets, after_ns: 2_000_000_000 };
        let mut plan = FaultPlan::new(Some(injection), 1_000);
        assert_eq!(plan.due_at(1_000), None);
        assert_eq!(plan.due_at(1_000 + 2_000_000_000), None, "due strictly after its time");
        assert_eq!(FaultPlan::new(None, 0).due_at(u64::MAX), None, "no fault, nothing due");
    }

    #[test]
    fn a_connection_fault_is_committed_once_and_leaves_decisions_alone() {
        let injection = Injection { kind: FaultKind::Connection(Fault::DropConnection), after_ns: 0 };
        let mut plan = FaultPlan::new(Some(injection), 0);
        assert_eq!(plan.due_at(1), Some(FaultKind::Connection(Fault::DropConnection)));
        assert_eq!(plan.due_at(2), None, "committed once");
        let sent = Decision::Send(Pose { position: WorldMm([1.0, 0.0, 100.0]), rotation_deg: [180.0, 0.0, 0.0] });
        assert_eq!(FaultKind::Connection(Fault::Nan).apply(sent, &workspace()), sent);
    }
}
