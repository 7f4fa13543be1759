//! When each frame is due, when it is lost, and when the scanner starts
//! its simulation.
//!
//! Frames are acquired at absolute deadlines `t0 + k / rate` ([`Deadlines`])
//! and published `scanner.transfer_ms` after, as a real scanner's link
//! would deliver them; with `run.time_scale` k the world runs k times
//! slower than the wall clock, so frames leave k intervals apart. A frame
//! not yet started when its publish time plus the scanner's buffer
//! (`buffer_frames` intervals) has passed is lost: the buffer would have
//! overflowed. One published more than half an interval after its time is
//! late.
//!
//! A frame is due at `t_acq + transfer` and must be ready then: its
//! synthesis (and its copy for the recording) starts that long before by
//! the longest it took over the last [`WINDOW`] frames, plus a margin.
//! Starting much earlier than needed is not free on a machine of few
//! cores: the synthesis then overlaps the loop working on the frame before,
//! and each slows the other. The lead begins at one and a half times a
//! synthesis timed before the acquisition (the first frames come while the
//! beamformer is still locating the landmark, which slows them), and never
//! leaves [`MIN_LEAD_NS`] .. 0.8 of a frame interval.

use std::collections::VecDeque;

/// The deadlines of an acquisition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deadlines {
    t0_ns: u64,
    period_ns: f64,
    transfer_ns: u64,
    buffer_ns: u64,
}

impl Deadlines {
    /// Frame 0 acquired at `t0_ns`, then `volume_rate_hz` world frames a
    /// second, the world `time_scale` times slower than the wall clock;
    /// published `transfer_ms` after acquisition; `buffer_frames` intervals
    /// of the scanner's buffer.
    pub fn new(t0_ns: u64, volume_rate_hz: f64, time_scale: f64, transfer_ms: f64, buffer_frames: u32) -> Deadlines {
        let period_ns = 1e9 * time_scale / volume_rate_hz;
        Deadlines { t0_ns, period_ns, transfer_ns: (transfer_ms * 1e6) as u64, buffer_ns: (buffer_frames as f64 * period_ns) as u64 }
    }

    /// Wall-clock time between two frames, ns.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// When frame `k` is acquired.
    pub fn acquired_at(&self, k: u64) -> u64 {
        self.t0_ns + (k as f64 * self.period_ns).round() as u64
    }

    /// When frame `k` is due on the link.
    pub fn published_at(&self, k: u64) -> u64 {
        self.acquired_at(k) + self.transfer_ns
    }

    /// Whether frame `k`, not yet started at `now_ns`, is lost: the
    /// scanner's buffer would have overflowed before it was delivered.
    pub fn lost(&self, k: u64, now_ns: u64) -> bool {
        now_ns > self.published_at(k) + self.buffer_ns
    }

    /// Whether frame `k` published at `published_ns` is late: more than half
    /// an interval after its time.
    pub fn late(&self, k: u64, published_ns: u64) -> bool {
        published_ns.saturating_sub(self.published_at(k)) as f64 > 0.5 * self.period_ns
    }
}

/// Frames whose synthesis times the lead covers.
pub const WINDOW: usize = 64;
/// Added to the longest recent synthesis.
pub const MARGIN_NS: f64 = 1e6;
/// The shortest lead.
pub const MIN_LEAD_NS: f64 = 2e6;

/// The lead of the scanner's synthesis over each frame's publish time.
#[derive(Debug, Clone)]
pub struct Lead {
    recent_ns: VecDeque<f64>,
    max_ns: f64,
}

impl Lead {
    /// Starts from a synthesis timed before the acquisition
    /// (`first_synthesis_ns`), for frames `period_ns` apart.
    pub fn new(first_synthesis_ns: f64, period_ns: f64) -> Lead {
        Lead { recent_ns: VecDeque::from(vec![1.5 * first_synthesis_ns; WINDOW]), max_ns: 0.8 * period_ns }
    }

    /// How long before its publish time the next frame's work starts.
    pub fn lead_ns(&self) -> u64 {
        (self.recent_ns.iter().copied().fold(0.0, f64::max) + MARGIN_NS).clamp(MIN_LEAD_NS, self.max_ns.max(MIN_LEAD_NS)) as u64
    }

    /// What the last frame's work took.
    pub fn took(&mut self, busy_ns: f64) {
        self.recent_ns.pop_front();
        self.recent_ns.push_back(busy_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: f64 = 1e9 / 85.0;

    #[test]
    fn frames_are_due_at_absolute_deadlines_and_a_slower_world_spaces_them_by_its_scale() {
        let d = Deadlines::new(1_000_000_000, 85.0, 1.0, 2.0, 32);
        assert_eq!(d.acquired_at(0), 1_000_000_000);
        assert_eq!(d.acquired_at(85), 2_000_000_000, "one second later, whatever came between");
        assert_eq!(d.published_at(85), 2_002_000_000, "after the link's transfer");
        let slow = Deadlines::new(0, 85.0, 4.0, 0.0, 32);
        assert_eq!(slow.acquired_at(85), 4_000_000_000);
        assert!((slow.period_ns() - 4.0 * PERIOD).abs() < 1e-6);
    }

    #[test]
    fn a_frame_not_started_before_the_scanner_buffer_would_overflow_is_lost() {
        let d = Deadlines::new(0, 85.0, 1.0, 2.0, 32);
        let overflow = d.published_at(10) + (32.0 * PERIOD) as u64;
        assert!(!d.lost(10, d.published_at(10)), "on time");
        assert!(!d.lost(10, overflow), "the buffer's last moment still delivers it");
        assert!(d.lost(10, overflow + 1));
    }

    #[test]
    fn a_frame_published_more_than_half_an_interval_after_its_time_is_late() {
        let d = Deadlines::new(0, 85.0, 1.0, 2.0, 32);
        let due = d.published_at(3);
        assert!(!d.late(3, due - 1_000), "early is not late");
        assert!(!d.late(3, due + (0.5 * PERIOD) as u64));
        assert!(d.late(3, due + (0.5 * PERIOD) as u64 + 1));
    }

    #[test]
    fn the_lead_starts_at_one_and_a_half_times_the_timed_synthesis_and_follows_the_longest_recent_one() {
        let mut lead = Lead::new(4e6, PERIOD);
        assert_eq!(lead.lead_ns(), 7_000_000, "1.5 x 4 ms plus the margin");
        for _ in 0..WINDOW {
            lead.took(2e6);
        }
        assert_eq!(lead.lead_ns(), 3_000_000, "once the window holds only 2 ms frames");
        lead.took(5e6);
        assert_eq!(lead.lead_ns(), 6_000_000, "one slow frame is covered at once");
        for _ in 0..WINDOW - 1 {
            lead.took(2e6);
        }
        assert_eq!(lead.lead_ns(), 6_000_000, "and for the whole window");
        lead.took(2e6);
        assert_eq!(lead.lead_ns(), 3_000_000, "then forgotten");
    }

    #[test]
    fn the_lead_stays_between_two_milliseconds_and_most_of_a_frame_interval() {
        let mut lead = Lead::new(0.0, PERIOD);
        assert_eq!(lead.lead_ns(), MIN_LEAD_NS as u64);
        lead.took(50e6);
        assert_eq!(lead.lead_ns(), (0.8 * PERIOD) as u64, "a synthesis longer than a frame cannot start earlier than the frame before was published");
    }
}
