//! Where the probe is when a frame is acquired: the arm's telemetry,
//! remembered for two seconds.
//!
//! The scanner synthesises a frame a few milliseconds before its
//! acquisition time, and a frame the simulation delivers late is still
//! acquired with the pose the arm really had then. So the pose at a time is
//! read from the sample nearest to it when one lies within
//! [`NEAREST_WITHIN_NS`], else extrapolated at constant velocity from the
//! newest sample. Telemetry that has stopped (the controller lost its power
//! or ended) leaves the probe where it last was, on the arm's brakes, rather
//! than extrapolated away.

use std::collections::VecDeque;
use wire::{Pose, RobotTelemetry, WorldMm};

/// Telemetry older than this is from an arm that no longer reports (the
/// servo publishes every millisecond).
pub const TELEMETRY_STALE_NS: u64 = 20_000_000;

/// A sample this close to the time asked for is read instead of
/// extrapolating from the newest.
pub const NEAREST_WITHIN_NS: u64 = 2_000_000;

/// Telemetry samples kept (the servo publishes every millisecond).
pub const HISTORY: usize = 2048;

/// The arm's recent states, as its telemetry told them.
#[derive(Debug, Clone, Default)]
pub struct ArmHistory {
    latest: Option<RobotTelemetry>,
    recent: VecDeque<RobotTelemetry>,
}

impl ArmHistory {
    pub fn new() -> ArmHistory {
        ArmHistory { latest: None, recent: VecDeque::with_capacity(HISTORY) }
    }

    /// Whether any telemetry has come yet.
    pub fn has_reported(&self) -> bool {
        self.latest.is_some()
    }

    /// One telemetry sample, in the order they were published.
    pub fn absorb(&mut self, t: RobotTelemetry) {
        self.latest = Some(t);
        if self.recent.len() == HISTORY {
            self.recent.pop_front();
        }
        self.recent.push_back(t);
    }

    /// The probe pose and velocity at `t_ns` (see the module doc); `None`
    /// before any telemetry.
    pub fn pose_at(&self, t_ns: u64) -> Option<(Pose, WorldMm)> {
        if let Some(s) = self.nearest(t_ns) {
            return Some((extrapolate(s, t_ns), s.velocity_mm_s));
        }
        let s = self.latest?;
        if t_ns.saturating_sub(s.t_ns) > TELEMETRY_STALE_NS {
            return Some((s.actual, WorldMm::ZERO));
        }
        Some((extrapolate(&s, t_ns), s.velocity_mm_s))
    }

    /// The pose at `t_ns` from the sample nearest to it, once one within
    /// [`NEAREST_WITHIN_NS`] exists: what the arm really did, to measure the
    /// extrapolation against.
    pub fn measured_at(&self, t_ns: u64) -> Option<Pose> {
        self.nearest(t_ns).map(|s| extrapolate(s, t_ns))
    }

    fn nearest(&self, t_ns: u64) -> Option<&RobotTelemetry> {
        // Sorted by time: the first sample at or after t_ns, or the one before it.
        let i = self.recent.partition_point(|s| s.t_ns < t_ns);
        let candidates = [i.checked_sub(1), Some(i)];
        let s = candidates.into_iter().flatten().filter_map(|k| self.recent.get(k)).min_by_key(|s| s.t_ns.abs_diff(t_ns))?;
        (s.t_ns.abs_diff(t_ns) <= NEAREST_WITHIN_NS).then_some(s)
    }
}

/// Sample `s` moved on at its velocity to `t_ns` (back, for an earlier time).
fn extrapolate(s: &RobotTelemetry, t_ns: u64) -> Pose {
    let dt = wire::clock::seconds_between(s.t_ns, t_ns);
    Pose { position: s.actual.position + s.velocity_mm_s * dt, rotation_deg: s.actual.rotation_deg }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// The arm at `x_mm` at `t_ns`, moving along x at `v_mm_s`.
    fn sample(t_ns: u64, x_mm: f64, v_mm_s: f64) -> RobotTelemetry {
        let pose = Pose { position: WorldMm([x_mm, 0.0, 100.0]), rotation_deg: [180.0, 0.0, 0.0] };
        RobotTelemetry { t_ns, actual: pose, commanded: pose, velocity_mm_s: WorldMm([v_mm_s, 0.0, 0.0]), ..RobotTelemetry::default() }
    }

    fn x(p: Option<(Pose, WorldMm)>) -> f64 {
        p.unwrap().0.position.0[0]
    }

    #[test]
    fn before_any_telemetry_there_is_no_pose() {
        let h = ArmHistory::new();
        assert!(!h.has_reported());
        assert_eq!(h.pose_at(0), None);
        assert_eq!(h.measured_at(0), None);
    }

    #[test]
    fn the_pose_ahead_of_the_newest_sample_is_extrapolated_at_its_velocity() {
        let mut h = ArmHistory::new();
        h.absorb(sample(1000 * MS, 1.0, 10.0));
        assert!(h.has_reported());
        let (pose, v) = h.pose_at(1005 * MS).unwrap();
        assert!((pose.position.0[0] - 1.05).abs() < 1e-9, "5 ms at 10 mm/s: {pose:?}");
        assert_eq!(v, WorldMm([10.0, 0.0, 0.0]));
        assert_eq!(h.measured_at(1005 * MS), None, "nothing measured that close yet");
    }

    #[test]
    fn a_late_frame_takes_the_pose_of_the_sample_nearest_its_acquisition() {
        let mut h = ArmHistory::new();
        // The arm stopped at 2 mm at 1.010 s after moving at 100 mm/s: the
        // newest sample's velocity would put a frame of 1.000 s at 1 mm.
        for k in 0..=10 {
            h.absorb(sample((1000 + k) * MS, 1.0 + 0.1 * k as f64, if k < 10 { 100.0 } else { 0.0 }));
        }
        h.absorb(sample(1015 * MS, 2.0, 0.0));
        assert!((x(h.pose_at(1003 * MS)) - 1.3).abs() < 1e-9, "read at the sample of 1.003 s");
        assert!((h.measured_at(1003 * MS).unwrap().position.0[0] - 1.3).abs() < 1e-9);
        // Between two samples, the nearer one moved on at its velocity.
        assert!((x(h.pose_at(1003 * MS + 400_000)) - 1.34).abs() < 1e-9);
    }

    #[test]
    fn when_the_telemetry_stops_the_probe_stays_where_the_arm_last_was() {
        let mut h = ArmHistory::new();
        h.absorb(sample(1000 * MS, 1.0, 10.0));
        let (pose, v) = h.pose_at(1000 * MS + TELEMETRY_STALE_NS + 1).unwrap();
        assert_eq!(pose.position.0[0], 1.0, "on its brakes, not extrapolated");
        assert_eq!(v, WorldMm::ZERO);
        assert!((x(h.pose_at(1000 * MS + TELEMETRY_STALE_NS)) - 1.2).abs() < 1e-9, "up to the limit it is extrapolated");
    }

    #[test]
    fn the_history_keeps_the_last_two_seconds_of_samples() {
        let mut h = ArmHistory::new();
        for k in 0..(HISTORY as u64 + 100) {
            h.absorb(sample(k * MS, k as f64, 0.0));
        }
        assert_eq!(h.recent.len(), HISTORY);
        assert_eq!(h.measured_at(50 * MS), None, "forgotten");
        assert_eq!(h.measured_at(200 * MS).unwrap().position.0[0], 200.0);
    }
}
