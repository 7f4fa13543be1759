//! Restart policies: whether a stage that ended is started again, and when.

use std::collections::VecDeque;
use wire::config::{Restart, StageSpec};

/// What to do about a stage that ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AfterExit {
    /// Start it again at this time (the back-off from now).
    RestartAt { at_ns: u64, attempt: u32 },
    /// Its policy does not restart it for this exit.
    NotRestarted,
    /// It has used up its restarts in the window.
    GaveUp { restarts: u32 },
}

/// One stage's restarts.
#[derive(Debug, Clone)]
pub struct RestartTracker {
    policy: Restart,
    max_restarts: u32,
    window_ns: u64,
    backoff_ns: u64,
    /// When each restart within the window was decided.
    recent: VecDeque<u64>,
    pub total: u32,
}

impl RestartTracker {
    pub fn new(id: &str, spec: &StageSpec) -> RestartTracker {
        RestartTracker {
            policy: spec.restart_for(id),
            max_restarts: spec.max_restarts,
            window_ns: (spec.restart_window_s * 1e9) as u64,
            backoff_ns: (spec.restart_backoff_ms * 1e6) as u64,
            recent: VecDeque::new(),
            total: 0,
        }
    }

    pub fn policy(&self) -> Restart {
        self.policy
    }

    /// The stage ended with `code` (0 a clean exit) at `now_ns`.
    pub fn on_exit(&mut self, code: i32, now_ns: u64) -> AfterExit {
        let wanted = match self.policy {
            Restart::Never => false,
            Restart::OnFailure => code != 0,
            Restart::Always => true,
        };
        if !wanted {
            return AfterExit::NotRestarted;
        }
        while self.recent.front().is_some_and(|&t| now_ns.saturating_sub(t) > self.window_ns) {
            self.recent.pop_front();
        }
        if self.recent.len() as u32 >= self.max_restarts {
            return AfterExit::GaveUp { restarts: self.recent.len() as u32 };
        }
        // Doubling back-off for each restart already in the window.
        let backoff = self.backoff_ns.saturating_mul(1 << self.recent.len().min(16));
        self.recent.push_back(now_ns);
        self.total += 1;
        AfterExit::RestartAt { at_ns: now_ns + backoff, attempt: self.total }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(restart: Restart) -> StageSpec {
        let mut s = wire::config::Pipeline::default().stages.beamform;
        s.restart = Some(restart);
        s.max_restarts = 3;
        s.restart_window_s = 10.0;
        s.restart_backoff_ms = 100.0;
        s
    }

    const S: u64 = 1_000_000_000;

    #[test]
    fn on_failure_restarts_with_doubling_backoff_until_the_window_is_used_up() {
        let mut t = RestartTracker::new("beamform", &spec(Restart::OnFailure));
        assert_eq!(t.on_exit(0, 0), AfterExit::NotRestarted, "a clean exit is not a failure");
        assert_eq!(t.on_exit(137, S), AfterExit::RestartAt { at_ns: S + S / 10, attempt: 1 });
        assert_eq!(t.on_exit(1, 2 * S), AfterExit::RestartAt { at_ns: 2 * S + S / 5, attempt: 2 });
        assert_eq!(t.on_exit(1, 3 * S), AfterExit::RestartAt { at_ns: 3 * S + 2 * S / 5, attempt: 3 });
        assert_eq!(t.on_exit(1, 4 * S), AfterExit::GaveUp { restarts: 3 });
        // Once the first restarts leave the window, restarts are allowed again.
        assert!(matches!(t.on_exit(1, 12 * S), AfterExit::RestartAt { attempt: 4, .. }));
    }

    #[test]
    fn never_and_always_mean_what_they_say() {
        let mut never = RestartTracker::new("beamform", &spec(Restart::Never));
        assert_eq!(never.on_exit(137, S), AfterExit::NotRestarted);
        let mut always = RestartTracker::new("beamform", &spec(Restart::Always));
        assert!(matches!(always.on_exit(0, S), AfterExit::RestartAt { .. }));
        // The defaults: the scanner and the controller are never restarted.
        let p = wire::config::Pipeline::default();
        assert_eq!(RestartTracker::new("acquire", &p.stages.acquire).policy(), Restart::Never);
        assert_eq!(RestartTracker::new("robot", &p.stages.robot).policy(), Restart::OnFailure);
    }
}
