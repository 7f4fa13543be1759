//! The control law: from one motion estimate to one arm command, or to none.
//!
//! The registration measures where the target moved in the image, and the
//! image was taken from the probe pose at acquisition, which the arm has
//! since left. The command is therefore built from the pose at acquisition,
//! carried in the estimate, never from the pose now:
//! `target = probe_pose_at_acquisition + gain * displacement` (the
//! displacement turned into the world frame). Using the pose now would add
//! the arm's own motion since the frame to the correction, and the loop
//! would overshoot.
//!
//! This is also level 1 of the safety design: a target outside the safe
//! workspace is refused here and never sent. The law is pure (no I/O, no
//! clock), so every rule is tested without an arm.

pub use wire::SafeWorkspace;
use wire::config::Tracking;
use wire::{CommandOutcome, MotionEstimate, MotionStatus, Pose, WorldMm};

use crate::predict::{Predictor, PredictorKind, PredictorParams};
use crate::trajectory::MotionLimits;

/// Why an estimate was not acted on; the arm keeps its last target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HoldReason {
    /// `tracking.enabled` is false: everything runs, the arm holds.
    TrackingDisabled,
    /// The estimate is not [`MotionStatus::Tracked`] (its raw status code).
    NotTracked { status: u32 },
    /// Confidence below `tracking.min_confidence`.
    LowConfidence { confidence: f64 },
    /// A NaN or infinity in the pose, displacement or confidence.
    NonFinite,
    /// The target moved farther than `tracking.max_jump_mm` from the last
    /// target sent: physically impossible here, so a wrong estimate.
    Jump { jump_mm: f64 },
    /// The target moves faster than the arm may (its estimated speed above
    /// `robot.max_speed_mm_s`): chasing it would leave it behind anyway, so
    /// the arm holds until the target slows down or is found again.
    Outrun { speed_mm_s: f64 },
}

impl HoldReason {
    /// The name the event log and the records use.
    pub fn name(&self) -> &'static str {
        match self {
            HoldReason::TrackingDisabled => "tracking-disabled",
            HoldReason::NotTracked { status } if *status == MotionStatus::Reference as u32 => "reference-frame",
            HoldReason::NotTracked { .. } => "target-lost",
            HoldReason::LowConfidence { .. } => "low-confidence",
            HoldReason::NonFinite => "non-finite-estimate",
            HoldReason::Jump { .. } => "impossible-jump",
            HoldReason::Outrun { .. } => "target-outran-arm",
        }
    }
}

/// Why a target was refused (level 1): it is never sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefuseReason {
    OutsideWorkspace { target: WorldMm },
}

/// What to do with one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Send this tracking target.
    Send(Pose),
    Hold(HoldReason),
    Refuse(RefuseReason),
}

impl Decision {
    /// What became of the estimate (`wire::RobotCommand::outcome`).
    pub fn outcome(&self) -> CommandOutcome {
        match self {
            Decision::Send(_) => CommandOutcome::Sent,
            Decision::Hold(_) => CommandOutcome::Held,
            Decision::Refuse(_) => CommandOutcome::Refused,
        }
    }
}

/// How many estimates ended each way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecisionCounts {
    pub sent: u64,
    pub held_disabled: u64,
    pub held_not_tracked: u64,
    pub held_low_confidence: u64,
    pub held_non_finite: u64,
    pub held_jump: u64,
    pub held_outrun: u64,
    pub refused: u64,
    /// Targets sent between estimates by [`ControlLaw::stream_at`].
    pub streamed: u64,
}

impl DecisionCounts {
    pub fn held(&self) -> u64 {
        self.held_disabled + self.held_not_tracked + self.held_low_confidence + self.held_non_finite + self.held_jump + self.held_outrun
    }
}

/// What the event log is told: the beginning and the end of each run of
/// holds or refusals (not each frame of it).
#[derive(Debug, Clone, PartialEq)]
pub enum Edge {
    /// A run of `cause` began at `frame`; `detail` is its first reason.
    Began { cause: &'static str, frame: u64, detail: String },
    /// It ended at `frame` (the first frame sent again) after `frames`.
    Ended { cause: &'static str, frame: u64, frames: u64 },
}

/// Turns the decisions, frame by frame, into [`Edge`]s.
#[derive(Debug, Clone, Default)]
pub struct DecisionEdges {
    open: Option<(&'static str, u64)>,
}

impl DecisionEdges {
    /// The edges this decision makes. The reference frame and holds while
    /// tracking is disabled are expected and make none.
    pub fn observe(&mut self, decision: &Decision, frame: u64) -> Vec<Edge> {
        let cause = match decision {
            Decision::Send(_) => None,
            Decision::Hold(r) if matches!(r.name(), "reference-frame" | "tracking-disabled") => None,
            Decision::Hold(r) => Some((r.name(), format!("{r:?}"))),
            Decision::Refuse(r) => Some(("refused-outside-workspace", format!("{r:?}"))),
        };
        let mut edges = Vec::new();
        if let Some((open, since)) = self.open
            && cause.as_ref().map(|c| c.0) != Some(open)
        {
            edges.push(Edge::Ended { cause: open, frame, frames: frame.saturating_sub(since) });
            self.open = None;
        }
        if let Some((name, detail)) = cause
            && self.open.is_none()
        {
            edges.push(Edge::Began { cause: name, frame, detail });
            self.open = Some((name, frame));
        }
        edges
    }

    /// At the end of the run: the run of holds still open (its cause and
    /// first frame), if any.
    pub fn close(&mut self) -> Option<(&'static str, u64)> {
        self.open.take()
    }
}

/// The law, with the memory it needs: the last target sent and the
/// predictor's state.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlLaw {
    enabled: bool,
    gain: f64,
    min_confidence: f64,
    max_jump_mm: f64,
    workspace: SafeWorkspace,
    last_sent: Option<WorldMm>,
    counts: DecisionCounts,
    predictor: Predictor,
    /// The arm's acceleration limit: how long it takes to catch up with a
    /// moving target sets how far ahead to aim.
    arm_accel_mm_s2: f64,
    /// The arm's speed limit: a target faster than this outruns it.
    arm_speed_mm_s: f64,
    /// Acquisition time of the last estimate taken as a measurement.
    last_measured_ns: Option<u64>,
    /// Acquisition time of the last estimate that passed the screen
    /// (tracked, confident, finite), taken or held.
    last_seen_ns: Option<u64>,
    /// Whether the target went unseen for longer than the predictor's
    /// restart gap since the last estimate taken.
    lost: bool,
    /// Where the last estimate put a lost target when it was held as a
    /// jump: the next one must agree with it.
    found_at: Option<WorldMm>,
    /// The tool rotation to hold (from the last estimate's pose).
    rotation_deg: [f64; 3],
    /// Whether the last decision sent a target (streaming continues only
    /// then; a hold or a refusal stops it).
    streaming: bool,
}

impl ControlLaw {
    /// From the pipeline's `[tracking]` section and the workspace of this
    /// acquisition.
    pub fn new(tracking: &Tracking, workspace: SafeWorkspace) -> ControlLaw {
        ControlLaw {
            enabled: tracking.enabled,
            gain: tracking.gain,
            min_confidence: tracking.min_confidence,
            max_jump_mm: tracking.max_jump_mm,
            workspace,
            last_sent: None,
            counts: DecisionCounts::default(),
            predictor: Predictor::new(PredictorParams { kind: PredictorKind::None, ..PredictorParams::default() }),
            arm_accel_mm_s2: 250.0,
            arm_speed_mm_s: f64::INFINITY,
            last_measured_ns: None,
            last_seen_ns: None,
            lost: false,
            found_at: None,
            rotation_deg: [0.0; 3],
            streaming: false,
        }
    }

    /// The law with a predictor: [`ControlLaw::decide_at`] then aims where
    /// the target will be when the command takes effect.
    pub fn with_predictor(mut self, predictor: Predictor, arm: MotionLimits) -> ControlLaw {
        self.predictor = predictor;
        self.arm_accel_mm_s2 = arm.max_accel_mm_s2;
        self.arm_speed_mm_s = arm.max_speed_mm_s;
        self
    }

    pub fn predictor(&self) -> &Predictor {
        &self.predictor
    }

    /// Decides on one estimate at time `now_ns`, through the predictor: the
    /// estimate is a measurement of the target's world position at its
    /// frame's acquisition time; the target sent is the prediction for the
    /// moment the arm gets there (now, plus the time a trajectory limited to
    /// the arm's acceleration takes to match the target's speed). Holds and
    /// refusals as [`ControlLaw::decide`]; a jump is judged against the
    /// prediction for the frame's own time. After the target went unseen
    /// (no estimate through the screen) for longer than the predictor's
    /// restart gap, a jump held once is taken if the very next estimate
    /// agrees with it (within the jump limit): the target moved while it
    /// was lost, and is tracked again from there, with a fresh prediction.
    /// A jump without a loss is held however long it persists.
    pub fn decide_at(&mut self, estimate: &MotionEstimate, now_ns: u64) -> Decision {
        let decision = match self.screen(estimate) {
            Err(d) => {
                self.found_at = None;
                d
            }
            Ok(measured) => {
                // Unseen for longer than the predictor keeps its velocity:
                // lost, and the extrapolation across the loss cannot tell a
                // jump from where the target went meanwhile.
                if self.last_seen_ns.is_some_and(|t| wire::clock::seconds_between(t, estimate.t_acq_ns) > self.predictor.restart_after_s()) {
                    self.lost = true;
                }
                self.last_seen_ns = Some(estimate.t_acq_ns);
                let expected = self.predictor.predict(estimate.t_acq_ns).or(self.last_sent).unwrap_or(estimate.probe_pose.position);
                let jump_mm = (measured - expected).norm();
                let jumped = self.predictor.is_started() && jump_mm > self.max_jump_mm;
                // A lost target is found again where two estimates in a row agree.
                let found_again = jumped && self.lost && self.found_at.is_some_and(|p| (measured - p).norm() <= self.max_jump_mm);
                self.found_at = (jumped && self.lost).then_some(measured);
                if jumped && !found_again {
                    Decision::Hold(HoldReason::Jump { jump_mm })
                } else {
                    // Found again, the predictor restarts by itself: its
                    // last measurement is older than the loss.
                    (self.lost, self.found_at) = (false, None);
                    self.predictor.update(measured, estimate.t_acq_ns);
                    self.last_measured_ns = Some(estimate.t_acq_ns);
                    self.rotation_deg = estimate.probe_pose.rotation_deg;
                    let speed = self.predictor.velocity().norm();
                    let catch_up_ns = (1e9 * (speed / (2.0 * self.arm_accel_mm_s2) + 1e-3)) as u64;
                    let target = self.predictor.predict(now_ns + catch_up_ns).unwrap_or(measured);
                    if speed > self.arm_speed_mm_s {
                        Decision::Hold(HoldReason::Outrun { speed_mm_s: speed })
                    } else if !target.is_finite() {
                        Decision::Hold(HoldReason::NonFinite)
                    } else if !self.workspace.contains(target) {
                        Decision::Refuse(RefuseReason::OutsideWorkspace { target })
                    } else {
                        Decision::Send(Pose { position: target, rotation_deg: estimate.probe_pose.rotation_deg })
                    }
                }
            }
        };
        self.count(decision);
        decision
    }

    /// Between estimates: where to aim now, so that the arm follows a target
    /// that moves continuously instead of jumping to a new point each frame
    /// and waiting there. `lead_ns` is how long a command takes to act (the
    /// controller's measured answer time). `None` while holding, with no
    /// prediction (the paper's law has none), or when the estimate the
    /// prediction rests on is older than `max_age_ns`; a target outside the
    /// safe workspace is never returned (level 1).
    pub fn stream_at(&mut self, now_ns: u64, lead_ns: u64, max_age_ns: u64) -> Option<Pose> {
        if self.predictor.kind() == PredictorKind::None || !self.streaming {
            return None;
        }
        let last = self.last_measured_ns?;
        if now_ns.saturating_sub(last) > max_age_ns {
            return None;
        }
        let speed = self.predictor.velocity().norm();
        let catch_up_ns = (1e9 * (speed / (2.0 * self.arm_accel_mm_s2) + 1e-3)) as u64;
        let target = self.predictor.predict(now_ns + catch_up_ns + lead_ns)?;
        (target.is_finite() && self.workspace.contains(target)).then(|| {
            self.last_sent = Some(target);
            self.counts.streamed += 1;
            Pose { position: target, rotation_deg: self.rotation_deg }
        })
    }

    /// The checks every estimate passes before it is a measurement: the
    /// target's world position it implies, or the decision that ends it.
    fn screen(&self, e: &MotionEstimate) -> Result<WorldMm, Decision> {
        if !self.enabled {
            return Err(Decision::Hold(HoldReason::TrackingDisabled));
        }
        let pose = e.probe_pose;
        let finite = pose.position.is_finite() && pose.rotation_deg.iter().all(|v| v.is_finite()) && e.displacement.is_finite() && e.confidence.is_finite();
        if !finite {
            return Err(Decision::Hold(HoldReason::NonFinite));
        }
        if MotionStatus::from_code(e.status) != Some(MotionStatus::Tracked) {
            return Err(Decision::Hold(HoldReason::NotTracked { status: e.status }));
        }
        if e.confidence < self.min_confidence {
            return Err(Decision::Hold(HoldReason::LowConfidence { confidence: e.confidence }));
        }
        // The pose the image was taken from, not the pose now.
        Ok(pose.position + pose.displacement_to_world(e.displacement) * self.gain)
    }

    pub fn workspace(&self) -> SafeWorkspace {
        self.workspace
    }

    pub fn counts(&self) -> DecisionCounts {
        self.counts
    }

    pub fn last_sent(&self) -> Option<WorldMm> {
        self.last_sent
    }

    /// Forgets the last target, so the next jump is measured from the probe
    /// pose of its frame (after the arm was moved by other means, or tracking
    /// restarted).
    pub fn forget_last_target(&mut self) {
        self.last_sent = None;
    }

    /// Decides on one estimate, in this order: tracking disabled, non-finite
    /// values, status not tracked, low confidence, outside the workspace
    /// (refused), jump too large (held), else send.
    pub fn decide(&mut self, estimate: &MotionEstimate) -> Decision {
        let decision = self.rule(estimate);
        self.count(decision);
        decision
    }

    fn count(&mut self, decision: Decision) {
        self.streaming = matches!(decision, Decision::Send(_));
        let c = &mut self.counts;
        match decision {
            Decision::Send(pose) => {
                c.sent += 1;
                self.last_sent = Some(pose.position);
            }
            Decision::Hold(HoldReason::TrackingDisabled) => c.held_disabled += 1,
            Decision::Hold(HoldReason::NotTracked { .. }) => c.held_not_tracked += 1,
            Decision::Hold(HoldReason::LowConfidence { .. }) => c.held_low_confidence += 1,
            Decision::Hold(HoldReason::NonFinite) => c.held_non_finite += 1,
            Decision::Hold(HoldReason::Jump { .. }) => c.held_jump += 1,
            Decision::Hold(HoldReason::Outrun { .. }) => c.held_outrun += 1,
            Decision::Refuse(_) => c.refused += 1,
        }
    }

    fn rule(&self, e: &MotionEstimate) -> Decision {
        let target = match self.screen(e) {
            Ok(t) => t,
            Err(d) => return d,
        };
        if !self.workspace.contains(target) {
            return Decision::Refuse(RefuseReason::OutsideWorkspace { target });
        }
        let jump_mm = (target - self.last_sent.unwrap_or(e.probe_pose.position)).norm();
        if jump_mm > self.max_jump_mm {
            return Decision::Hold(HoldReason::Jump { jump_mm });
        }
        Decision::Send(Pose { position: target, rotation_deg: e.probe_pose.rotation_deg })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::ProbeMm;
    use wire::config::Safety;

    fn law() -> ControlLaw {
        let tracking = Tracking { enabled: true, gain: 1.0, min_confidence: 0.5, max_jump_mm: 5.0 };
        ControlLaw::new(&tracking, SafeWorkspace::from_config(&Safety::default(), WorldMm([0.0, 0.0, 100.0])))
    }

    fn estimate(probe_at_acquisition: [f64; 3], displacement: [f64; 3], confidence: f64) -> MotionEstimate {
        MotionEstimate {
            probe_pose: Pose { position: WorldMm(probe_at_acquisition), rotation_deg: [180.0, 0.0, 0.0] },
            displacement: ProbeMm(displacement),
            confidence,
            status: MotionStatus::Tracked as u32,
            ..Default::default()
        }
    }

    #[test]
    fn with_a_predictor_the_target_leads_a_moving_landmark() {
        use crate::predict::{Predictor, PredictorKind, PredictorParams};
        // The landmark moves at 5 mm/s along x; each estimate is 30 ms old
        // when it is decided on, taken with the probe still at x = 0.
        let mut with = law().with_predictor(
            Predictor::new(PredictorParams { kind: PredictorKind::Kalman, ..PredictorParams::default() }),
            MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 },
        );
        let mut without = law();
        let (mut last_with, mut last_without) = (0.0, 0.0);
        for k in 0..60u64 {
            let t_acq_ns = k * 23_529_412;
            let mut e = estimate([0.0, 0.0, 100.0], [5.0 * t_acq_ns as f64 * 1e-9, 0.0, 0.0], 0.9);
            e.t_acq_ns = t_acq_ns;
            let now = t_acq_ns + 30_000_000;
            if let Decision::Send(p) = with.decide_at(&e, now) {
                last_with = p.position.0[0] - 5.0 * now as f64 * 1e-9;
            }
            if let Decision::Send(p) = without.decide(&e) {
                last_without = p.position.0[0] - 5.0 * now as f64 * 1e-9;
            }
        }
        // Without prediction the target lags by v x 30 ms = 0.15 mm; with it,
        // it leads by the arm's catch-up, v / 2a + 1 ms: 0.055 mm.
        assert!((last_without + 0.15).abs() < 1e-6, "{last_without}");
        assert!((last_with - 0.055).abs() < 0.01, "{last_with}");
        assert_eq!(with.counts().sent, 60);
    }

    #[test]
    fn streaming_follows_the_prediction_between_frames_and_stops_on_a_hold() {
        use crate::predict::{Predictor, PredictorParams};
        let mut l = law().with_predictor(Predictor::new(PredictorParams::default()), MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 });
        assert!(l.stream_at(0, 0, 100_000_000).is_none(), "nothing to stream before a measurement");
        for k in 0..40u64 {
            let t = k * 25_000_000;
            let mut e = estimate([0.0, 0.0, 100.0], [4.0 * t as f64 * 1e-9, 0.0, 0.0], 0.9);
            e.t_acq_ns = t;
            l.decide_at(&e, t + 20_000_000);
        }
        // Between two estimates the target keeps moving at the target's speed.
        let t = 39 * 25_000_000 + 20_000_000;
        let a = l.stream_at(t, 3_000_000, 100_000_000).unwrap().position.0[0];
        let b = l.stream_at(t + 10_000_000, 3_000_000, 100_000_000).unwrap().position.0[0];
        assert!(((b - a) / 0.01 - 4.0).abs() < 0.2, "{}", (b - a) / 0.01);
        assert!(l.stream_at(t + 500_000_000, 3_000_000, 100_000_000).is_none(), "a stale estimate is not extrapolated");
        let mut held = estimate([0.0, 0.0, 100.0], [0.0; 3], 0.1);
        held.t_acq_ns = t + 5_000_000;
        assert!(matches!(l.decide_at(&held, t + 6_000_000), Decision::Hold(_)));
        assert!(l.stream_at(t + 7_000_000, 3_000_000, 100_000_000).is_none(), "a hold stops the stream");
        assert!(law().stream_at(t, 0, u64::MAX).is_none(), "the paper's law does not stream");
    }

    #[test]
    fn with_a_predictor_an_impossible_jump_is_held() {
        use crate::predict::{Predictor, PredictorParams};
        let mut l = law().with_predictor(Predictor::new(PredictorParams::default()), MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 });
        for k in 0..10u64 {
            let mut e = estimate([0.0, 0.0, 100.0], [0.0; 3], 0.9);
            e.t_acq_ns = k * 20_000_000;
            assert!(matches!(l.decide_at(&e, e.t_acq_ns + 10_000_000), Decision::Send(_)));
        }
        let mut e = estimate([0.0, 0.0, 100.0], [9.0, 0.0, 0.0], 0.9);
        e.t_acq_ns = 10 * 20_000_000;
        assert!(matches!(l.decide_at(&e, e.t_acq_ns + 10_000_000), Decision::Hold(HoldReason::Jump { .. })));
    }

    #[test]
    fn a_target_lost_for_longer_than_the_prediction_holds_is_found_again_where_two_estimates_agree() {
        use crate::predict::{Predictor, PredictorParams};
        let mut l = law().with_predictor(Predictor::new(PredictorParams::default()), MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 });
        let frame_ns = 11_764_706;
        let mut t = 0;
        let mut next = |l: &mut ControlLaw, x_mm: f64, status: MotionStatus| {
            t += frame_ns;
            let mut e = estimate([0.0, 0.0, 100.0], [x_mm, 0.0, 0.0], 0.9);
            (e.t_acq_ns, e.status) = (t, status as u32);
            l.decide_at(&e, t + 5_000_000)
        };
        let tracked = MotionStatus::Tracked;
        // Tracked at 5 mm/s along x for half a second.
        for k in 1..=43 {
            assert!(matches!(next(&mut l, 5.0 * (k * frame_ns) as f64 * 1e-9, tracked), Decision::Send(_)));
        }
        // Lost for 2 s, during which the target turned back: the old
        // velocity carried across the loss puts it 12 mm on, the image
        // finds it at x = 0.
        for _ in 0..170 {
            assert!(matches!(next(&mut l, 0.0, MotionStatus::LowConfidence), Decision::Hold(HoldReason::NotTracked { .. })));
        }
        assert!(matches!(next(&mut l, 0.0, tracked), Decision::Hold(HoldReason::Jump { jump_mm }) if jump_mm > 10.0));
        // A second estimate elsewhere does not confirm the first, nor does
        // one after a frame not tracked ...
        assert!(matches!(next(&mut l, 6.0, tracked), Decision::Hold(HoldReason::Jump { .. })));
        assert!(matches!(next(&mut l, 6.0, MotionStatus::LowConfidence), Decision::Hold(HoldReason::NotTracked { .. })));
        assert!(matches!(next(&mut l, 6.0, tracked), Decision::Hold(HoldReason::Jump { .. })));
        // ... the next one, agreeing with it, finds the target there, with
        // a fresh prediction (no velocity yet).
        let Decision::Send(p) = next(&mut l, 6.05, tracked) else { panic!("not found again") };
        assert!((p.position.0[0] - 6.05).abs() < 1e-9, "{p:?}");
        assert_eq!(l.predictor().velocity().0, [0.0; 3]);
        assert!(matches!(next(&mut l, 6.1, tracked), Decision::Send(_)));
        // Without a loss, a jump is held however long it persists.
        for _ in 0..170 {
            assert!(matches!(next(&mut l, 30.0, tracked), Decision::Hold(HoldReason::Jump { .. })));
        }
        assert_eq!(l.counts().held_jump, 3 + 170);
    }

    #[test]
    fn the_target_is_built_from_the_pose_at_acquisition() {
        let mut l = law();
        // The arm is elsewhere by now; only the estimate's pose counts.
        let d = l.decide(&estimate([2.0, -1.0, 100.0], [1.5, 0.5, -0.25], 0.9));
        let Decision::Send(p) = d else { panic!("{d:?}") };
        assert_eq!(p.position, WorldMm([3.5, -0.5, 99.75]));
        assert_eq!(p.rotation_deg, [180.0, 0.0, 0.0]);
        // The same displacement seen from another acquisition pose.
        let Decision::Send(p) = l.decide(&estimate([4.0, -1.0, 100.0], [1.5, 0.5, -0.25], 0.9)) else { panic!() };
        assert_eq!(p.position, WorldMm([5.5, -0.5, 99.75]));
        assert_eq!(l.last_sent(), Some(WorldMm([5.5, -0.5, 99.75])));
        assert_eq!(l.counts().sent, 2);
    }

    #[test]
    fn the_gain_scales_the_correction() {
        let tracking = Tracking { gain: 0.5, ..Tracking::default() };
        let mut l = ControlLaw::new(&tracking, law().workspace());
        let Decision::Send(p) = l.decide(&estimate([0.0, 0.0, 100.0], [2.0, -4.0, 1.0], 0.9)) else { panic!() };
        assert_eq!(p.position, WorldMm([1.0, -2.0, 100.5]));
    }

    #[test]
    fn low_confidence_bad_status_and_non_finite_values_hold() {
        let mut l = law();
        assert_eq!(l.decide(&estimate([0.0, 0.0, 100.0], [1.0, 0.0, 0.0], 0.49)), Decision::Hold(HoldReason::LowConfidence { confidence: 0.49 }));
        assert!(matches!(l.decide(&estimate([0.0, 0.0, 100.0], [1.0, 0.0, 0.0], 0.5)), Decision::Send(_)));
        for status in [MotionStatus::LowConfidence as u32, MotionStatus::Failed as u32, MotionStatus::Reference as u32, 99] {
            let mut e = estimate([0.0, 0.0, 100.0], [1.0, 0.0, 0.0], 0.9);
            e.status = status;
            assert_eq!(l.decide(&e), Decision::Hold(HoldReason::NotTracked { status }));
        }
        for e in [
            estimate([0.0, 0.0, 100.0], [f64::NAN, 0.0, 0.0], 0.9),
            estimate([0.0, 0.0, 100.0], [0.0, f64::INFINITY, 0.0], 0.9),
            estimate([0.0, 0.0, 100.0], [0.0, 0.0, 0.0], f64::NAN),
            estimate([f64::NAN, 0.0, 100.0], [0.0, 0.0, 0.0], 0.9),
        ] {
            assert_eq!(l.decide(&e), Decision::Hold(HoldReason::NonFinite));
        }
        let c = l.counts();
        assert_eq!((c.sent, c.held_low_confidence, c.held_not_tracked, c.held_non_finite), (1, 1, 4, 4));
        assert_eq!(c.held(), 9);
        assert_eq!(l.last_sent(), Some(WorldMm([1.0, 0.0, 100.0])), "holds do not move the last target");
    }

    #[test]
    fn jumps_from_the_last_sent_target_hold() {
        let mut l = law();
        // The first command is measured from its own acquisition pose.
        assert_eq!(l.decide(&estimate([0.0, 0.0, 100.0], [5.5, 0.0, 0.0], 0.9)), Decision::Hold(HoldReason::Jump { jump_mm: 5.5 }));
        assert!(matches!(l.decide(&estimate([0.0, 0.0, 100.0], [3.0, 0.0, 0.0], 0.9)), Decision::Send(_)));
        // 3 -> 8.5 is 5.5 mm: held, though only 4.5 mm from its own pose.
        let d = l.decide(&estimate([4.0, 0.0, 100.0], [4.5, 0.0, 0.0], 0.9));
        assert!(matches!(d, Decision::Hold(HoldReason::Jump { jump_mm }) if (jump_mm - 5.5).abs() < 1e-12), "{d:?}");
        assert!(matches!(l.decide(&estimate([4.0, 0.0, 100.0], [3.9, 0.0, 0.0], 0.9)), Decision::Send(_)));
        l.forget_last_target();
        assert_eq!(l.last_sent(), None);
        assert_eq!(l.counts().held_jump, 2);
    }

    #[test]
    fn targets_outside_the_workspace_are_refused() {
        let mut l = law();
        let w = l.workspace();
        assert!(w.contains(WorldMm([50.0, -50.0, 105.0])));
        assert!(!w.contains(WorldMm([50.001, 0.0, 100.0])));
        assert!(!w.contains(WorldMm([0.0, 0.0, 94.9])));
        // Depth is the tight axis: +-5 mm.
        let d = l.decide(&estimate([0.0, 0.0, 103.0], [0.0, 0.0, 2.5], 0.9));
        assert_eq!(d, Decision::Refuse(RefuseReason::OutsideWorkspace { target: WorldMm([0.0, 0.0, 105.5]) }));
        assert_eq!(d.outcome(), CommandOutcome::Refused);
        let d = l.decide(&estimate([49.0, 0.0, 100.0], [1.5, 0.0, 0.0], 0.9));
        assert!(matches!(d, Decision::Refuse(_)));
        assert_eq!(l.counts().refused, 2);
        assert_eq!(l.last_sent(), None, "a refused target is never sent");
        let s = crate::protocol::SafeSpace::from(w);
        assert_eq!(s.min, WorldMm([-50.0, -50.0, 95.0]));
        assert_eq!(s.max, WorldMm([50.0, 50.0, 105.0]));
    }

    #[test]
    fn a_target_faster_than_the_arm_is_held_and_followed_again_when_it_slows() {
        let mut l = law().with_predictor(
            Predictor::new(PredictorParams { kind: PredictorKind::Kalman, ..PredictorParams::default() }),
            MotionLimits { max_speed_mm_s: 20.0, max_accel_mm_s2: 250.0 },
        );
        let mut edges = DecisionEdges::default();
        let mut log = Vec::new();
        let (mut x, mut t) = (0.0, 0u64);
        let frame_ns = 11_764_706u64;
        let mut decisions = Vec::new();
        // 1 s at 5 mm/s, 0.5 s at 40 mm/s (twice the arm's limit), 1 s at 5 mm/s.
        for frame in 0..213u64 {
            let speed = if (85..128).contains(&frame) { 40.0 } else { 5.0 };
            x += speed * frame_ns as f64 * 1e-9;
            t += frame_ns;
            let mut e = estimate([0.0, 0.0, 100.0], [x, 0.0, 0.0], 0.9);
            e.t_acq_ns = t;
            let d = l.decide_at(&e, t + 20_000_000);
            log.extend(edges.observe(&d, frame));
            decisions.push(d);
        }
        let outrun = |d: &Decision| matches!(d, Decision::Hold(HoldReason::Outrun { .. }));
        assert!(decisions[..85].iter().all(|d| matches!(d, Decision::Send(_))), "5 mm/s is followed");
        let first = decisions.iter().position(outrun).unwrap();
        let last = decisions.iter().rposition(outrun).unwrap();
        assert!(decisions[100..128].iter().all(outrun), "40 mm/s is held once the speed is known");
        assert!(decisions[150..].iter().all(|d| matches!(d, Decision::Send(_))), "followed again after slowing");
        assert_eq!(l.counts().held_outrun, decisions.iter().filter(|d| outrun(d)).count() as u64);
        // One event when it began and one when it ended, not one a frame.
        assert_eq!(log.len(), 2, "{log:?}");
        assert!(matches!(log[0], Edge::Began { cause: "target-outran-arm", frame, .. } if frame == first as u64));
        assert!(matches!(log[1], Edge::Ended { cause: "target-outran-arm", frame, frames } if frame == last as u64 + 1 && frames > 28));
    }

    #[test]
    fn edges_mark_each_run_of_holds_and_ignore_the_expected_ones() {
        let mut edges = DecisionEdges::default();
        let sent = Decision::Send(Pose::default());
        let reference = Decision::Hold(HoldReason::NotTracked { status: MotionStatus::Reference as u32 });
        let lost = Decision::Hold(HoldReason::NotTracked { status: MotionStatus::Failed as u32 });
        let low = Decision::Hold(HoldReason::LowConfidence { confidence: 0.1 });
        let refused = Decision::Refuse(RefuseReason::OutsideWorkspace { target: WorldMm([99.0, 0.0, 0.0]) });
        let seq = [reference, sent, lost, lost, low, low, sent, refused, refused, sent];
        let all: Vec<Edge> = seq.iter().enumerate().flat_map(|(i, d)| edges.observe(d, i as u64)).collect();
        let names: Vec<String> = all
            .iter()
            .map(|e| match e {
                Edge::Began { cause, frame, .. } => format!("+{cause}@{frame}"),
                Edge::Ended { cause, frame, frames } => format!("-{cause}@{frame}/{frames}"),
            })
            .collect();
        assert_eq!(
            names,
            [
                "+target-lost@2",
                "-target-lost@4/2",
                "+low-confidence@4",
                "-low-confidence@6/2",
                "+refused-outside-workspace@7",
                "-refused-outside-workspace@9/2"
            ]
        );
    }

    #[test]
    fn tracking_disabled_always_holds() {
        let tracking = Tracking { enabled: false, ..Tracking::default() };
        let mut l = ControlLaw::new(&tracking, law().workspace());
        assert_eq!(l.decide(&estimate([0.0, 0.0, 100.0], [1.0, 0.0, 0.0], 0.9)), Decision::Hold(HoldReason::TrackingDisabled));
        assert_eq!(l.counts().held_disabled, 1);
    }
}
