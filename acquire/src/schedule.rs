//! When the scanner starts each frame's simulation.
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
