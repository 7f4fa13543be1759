//! Following the target volume after volume, as the register stage does.
//!
//! Each volume is registered to the reference warm-started from the last
//! answer that was followed. A warm-started refinement can slip into a
//! wrong basin a fraction of a voxel from the true one and then stay there,
//! since every frame starts from the last (seen once in eight sweep runs: a
//! 0.1 mm offset held for the rest of a run). Its sign is the confidence:
//! an answer whose confidence falls more than [`CONFIDENCE_DROP`] below its
//! recent typical value (a slow running mean of the followed answers) is
//! searched for again globally, and the better of the two kept. An answer
//! below `min_confidence` is reported as low-confidence and not followed:
//! the next volume starts from the last good answer again.

use crate::{GlobalSearch, RegisterError, RegisterParams, TranslationTracker};
use wire::MotionStatus;

/// How far below its typical value a confidence may fall before the
/// global search runs again for that volume.
pub const CONFIDENCE_DROP: f64 = 0.04;

/// Weight of a new confidence in the running mean of the typical one.
const TYPICAL_WEIGHT: f64 = 0.02;

/// One volume's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Followed {
    pub status: MotionStatus,
    /// NaN when the registration failed.
    pub displacement_mm: [f64; 3],
    pub confidence: f64,
    pub iterations: u32,
    pub used_global_search: bool,
    /// Whether a drop in confidence made the global search run again.
    pub rechecked: bool,
    /// Why it failed, when it did.
    pub error: Option<RegisterError>,
}

/// The registration of every volume to one reference, warm-started.
pub struct Follower {
    tracker: TranslationTracker,
    min_confidence: f64,
    warm: Option<[f64; 3]>,
    typical_confidence: Option<f64>,
    /// Volumes searched for again after a drop in confidence.
    pub rechecks: u64,
}

impl Follower {
    /// Plans the registration against `reference`.
    pub fn new(reference: &[f32], dims: [usize; 3], spacing_mm: [f64; 3], params: RegisterParams, min_confidence: f64) -> Result<Follower, RegisterError> {
        Ok(Follower {
            tracker: TranslationTracker::new(reference, dims, spacing_mm, params)?,
            min_confidence,
            warm: None,
            typical_confidence: None,
            rechecks: 0,
        })
    }

    /// Registers one volume to the reference.
    pub fn follow(&mut self, moving: &[f32]) -> Followed {
        let failed = |confidence, iterations, used_global_search, error| Followed {
            status: MotionStatus::Failed,
            displacement_mm: [f64::NAN; 3],
            confidence,
            iterations,
            used_global_search,
            rechecked: false,
            error,
        };
        let mut answer = match self.tracker.estimate(moving, self.warm) {
            Ok(e) => e,
            Err(e) => return failed(0.0, 0, false, Some(e)),
        };
        let rechecked = self.typical_confidence.is_some_and(|c| answer.confidence < c - CONFIDENCE_DROP);
        if rechecked {
            let mode = self.tracker.params().global_search;
            self.tracker.set_global_search(GlobalSearch::Always);
            let again = self.tracker.estimate(moving, self.warm);
            self.tracker.set_global_search(mode);
            self.rechecks += 1;
            if let Ok(g) = again
                && g.confidence > answer.confidence
            {
                answer = g;
            }
        }
        if !answer.displacement_mm.iter().all(|v| v.is_finite()) {
            return failed(answer.confidence, answer.iterations, answer.used_global_search, None);
        }
        // The confidence decides: a refinement stopped by its divergence
        // guard next to the optimum is still a good answer.
        let status = if answer.confidence >= self.min_confidence { MotionStatus::Tracked } else { MotionStatus::LowConfidence };
        if status == MotionStatus::Tracked {
            self.warm = Some(answer.displacement_mm);
            self.typical_confidence =
                Some(self.typical_confidence.map_or(answer.confidence, |c| (1.0 - TYPICAL_WEIGHT) * c + TYPICAL_WEIGHT * answer.confidence));
        }
        Followed {
            status,
            displacement_mm: answer.displacement_mm,
            confidence: answer.confidence,
            iterations: answer.iterations,
            used_global_search: answer.used_global_search,
            rechecked,
            error: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth;

    const DIMS: [usize; 3] = [31, 31, 31];
    const SP: [f64; 3] = [0.4; 3];

    #[test]
    fn each_volume_starts_from_the_last_followed_answer_and_a_poor_match_is_not_followed() {
        let scene = synth::ball_in_speckle(7, DIMS, SP, 5.0);
        let mut f = Follower::new(&scene.render(DIMS, SP, [0.0; 3]), DIMS, SP, RegisterParams::default(), 0.5).unwrap();
        for k in 1..6 {
            let shift = [0.1 * k as f64, -0.05 * k as f64, 0.03 * k as f64];
            let a = f.follow(&scene.render(DIMS, SP, shift));
            assert_eq!(a.status, MotionStatus::Tracked);
            assert!((0..3).all(|i| (a.displacement_mm[i] - shift[i]).abs() < 0.02), "{a:?} against {shift:?}");
            assert!(!a.used_global_search || k == 1, "frame {k}: warm-started, no global search: {a:?}");
        }
        // Unrelated speckle: low confidence, reported but not followed, and
        // the next good volume is found from the last good answer.
        let other = synth::ball_in_speckle(99, DIMS, SP, 5.0).render(DIMS, SP, [0.0; 3]);
        let a = f.follow(&other);
        assert_eq!(a.status, MotionStatus::LowConfidence, "{a:?}");
        let back = f.follow(&scene.render(DIMS, SP, [0.55, -0.3, 0.15]));
        assert_eq!(back.status, MotionStatus::Tracked);
        assert!((back.displacement_mm[0] - 0.55).abs() < 0.02, "{back:?}");
    }

    #[test]
    fn a_drop_in_confidence_searches_globally_again_and_keeps_the_better_answer() {
        let scene = synth::ball_in_speckle(3, DIMS, SP, 5.0);
        // The tracker left to itself never searches globally: only the
        // drop in confidence can make it.
        let params = RegisterParams { global_search: GlobalSearch::Never, ..RegisterParams::default() };
        let mut f = Follower::new(&scene.render(DIMS, SP, [0.0; 3]), DIMS, SP, params, 0.2).unwrap();
        for k in 0..20 {
            let a = f.follow(&scene.render(DIMS, SP, [0.01 * k as f64, 0.0, 0.0]));
            assert_eq!(a.status, MotionStatus::Tracked);
            assert!(!a.rechecked, "a steady confidence never re-checks: {a:?}");
        }
        // The content jumps six voxels: the refinement from the warm start
        // (0.19 mm) lands in a worse basin, and the drop in confidence
        // brings the global search back.
        let jump = [2.4, -1.6, 1.2];
        let a = f.follow(&scene.render(DIMS, SP, jump));
        assert!(a.rechecked && a.used_global_search, "{a:?}");
        assert!((0..3).all(|i| (a.displacement_mm[i] - jump[i]).abs() < 0.02), "{a:?} against {jump:?}");
        assert_eq!(f.rechecks, 1);
    }
}
