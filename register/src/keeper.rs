//! The register stage's reference, kept for the whole run, and what each
//! volume becomes against it.
//!
//! Every estimate is a displacement from one reference volume: the point
//! the arm holds the target at. A new reference would silently move that
//! point, so the stage keeps one as long as it can, in this order:
//! 1. a volume that does not fill its grid, or holds NaN or infinity, is
//!    skipped ([`measurable`]): never measured, never a reference;
//! 2. before the first reference, a reference an earlier register of this
//!    run saved is taken over, if it is on the volume's grid and grid epoch
//!    (a saved one that is not is dropped, once);
//! 3. a volume on the reference's grid and epoch is measured against it
//!    ([`Follower::follow`]: warm-started, searched again after a drop in
//!    confidence);
//! 4. otherwise (no reference yet, or the beamformer changed its grid) the
//!    volume becomes the new reference; if it cannot be one, its estimate
//!    fails and the old reference, if any, stays.

use crate::{Followed, Follower, RegisterError, RegisterParams};
use wire::{Grid, MotionStatus, VolumeHeader};

/// Which volume a reference is, and the grid it is on: what is saved beside
/// its voxels, and what every later volume is compared with.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceMeta {
    pub frame: u64,
    pub grid: Grid,
    pub grid_epoch: u32,
}

impl ReferenceMeta {
    /// The reference a volume with this header would be.
    pub fn of(h: &VolumeHeader) -> ReferenceMeta {
        ReferenceMeta { frame: h.frame, grid: h.grid, grid_epoch: h.grid_epoch }
    }

    /// Whether a volume with this header can be measured against it.
    fn matches(&self, h: &VolumeHeader) -> bool {
        self.grid_epoch == h.grid_epoch && self.grid == h.grid
    }
}

/// Whether a volume can be measured at all: it fills its grid and every
/// value is finite.
pub fn measurable(grid: &Grid, volume: &[f32]) -> bool {
    volume.len() == grid.len() && volume.iter().all(|v| v.is_finite())
}

/// Volumes skipped as not [`measurable`], counted; the log hears of the
/// 1st, 2nd, 4th, 8th... so that a stream of them does not flood it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BadVolumes {
    pub count: u64,
}

impl BadVolumes {
    /// Counts one; true when this one is to be logged.
    pub fn count_one(&mut self) -> bool {
        self.count += 1;
        self.count.is_power_of_two()
    }
}

/// What became of one (measurable) volume.
#[derive(Debug, Clone, PartialEq)]
pub enum Measured {
    /// Measured against the reference. `taken_over`: the frame of a saved
    /// reference taken over for this volume, the first one measured.
    Followed { answer: Followed, taken_over: Option<u64> },
    /// The volume is the new reference (the first, or on a new grid); the
    /// stage saves it.
    NewReference,
    /// The volume was to be the new reference and cannot be one.
    NotAReference(RegisterError),
}

/// The figures an estimate carries, whatever became of its volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    pub status: MotionStatus,
    /// NaN when the estimate failed.
    pub displacement_mm: [f64; 3],
    pub confidence: f64,
    pub iterations: u32,
    pub used_global_search: bool,
}

impl Measured {
    /// A new reference is zero displacement at full confidence by
    /// definition; a volume that cannot be one fails with NaN.
    pub fn answer(&self) -> Answer {
        match self {
            Measured::Followed { answer: a, .. } => Answer {
                status: a.status,
                displacement_mm: a.displacement_mm,
                confidence: a.confidence,
                iterations: a.iterations,
                used_global_search: a.used_global_search,
            },
            Measured::NewReference => {
                Answer { status: MotionStatus::Reference, displacement_mm: [0.0; 3], confidence: 1.0, iterations: 0, used_global_search: false }
            }
            Measured::NotAReference(_) => {
                Answer { status: MotionStatus::Failed, displacement_mm: [f64::NAN; 3], confidence: 0.0, iterations: 0, used_global_search: false }
            }
        }
    }
}

/// The reference of the run and the registration against it.
pub struct ReferenceKeeper {
    params: RegisterParams,
    min_confidence: f64,
    held: Option<(Follower, ReferenceMeta)>,
    /// A reference an earlier register of this run saved, until the first
    /// volume decides whether it is taken over.
    saved: Option<(ReferenceMeta, Vec<f32>)>,
}

impl ReferenceKeeper {
    /// No reference yet; `saved`, if any, is offered to the first volume.
    pub fn new(params: RegisterParams, min_confidence: f64, saved: Option<(ReferenceMeta, Vec<f32>)>) -> ReferenceKeeper {
        ReferenceKeeper { params, min_confidence, held: None, saved }
    }

    /// Measures one volume that is [`measurable`] (see the module doc for
    /// the order of the rules).
    pub fn measure(&mut self, h: &VolumeHeader, volume: &[f32]) -> Measured {
        let dims = h.grid.dims_usize();
        let mut taken_over = None;
        if self.held.is_none()
            && let Some((meta, voxels)) = self.saved.take().filter(|(m, _)| m.matches(h))
            && let Ok(f) = Follower::new(&voxels, dims, h.grid.spacing_mm, self.params, self.min_confidence)
        {
            taken_over = Some(meta.frame);
            self.held = Some((f, meta));
        }
        match &mut self.held {
            Some((f, reference)) if reference.matches(h) => Measured::Followed { answer: f.follow(volume), taken_over },
            _ => match Follower::new(volume, dims, h.grid.spacing_mm, self.params, self.min_confidence) {
                Ok(f) => {
                    self.held = Some((f, ReferenceMeta::of(h)));
                    Measured::NewReference
                }
                Err(e) => Measured::NotAReference(e),
            },
        }
    }

    /// The frame of the reference held; 0 before there is one.
    pub fn reference_frame(&self) -> u64 {
        self.held.as_ref().map_or(0, |(_, r)| r.frame)
    }

    /// Volumes searched for again after a drop in confidence, against the
    /// reference held now (a new reference starts again from 0).
    pub fn rechecks(&self) -> u64 {
        self.held.as_ref().map_or(0, |(f, _)| f.rechecks)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth;
    use wire::ProbeMm;

    const DIMS: [usize; 3] = [31, 31, 31];
    const SP: [f64; 3] = [0.4; 3];

    fn header(frame: u64, grid_epoch: u32) -> VolumeHeader {
        VolumeHeader { frame, grid: Grid::centred(ProbeMm([0.0, 0.0, 20.0]), SP, [31, 31, 31]), grid_epoch, ..VolumeHeader::default() }
    }

    fn scene(seed: u64) -> synth::Scene {
        synth::ball_in_speckle(seed, DIMS, SP, 5.0)
    }

    fn keeper(saved: Option<(ReferenceMeta, Vec<f32>)>) -> ReferenceKeeper {
        ReferenceKeeper::new(RegisterParams::default(), 0.5, saved)
    }

    #[test]
    fn a_volume_that_does_not_fill_its_grid_or_is_not_finite_is_not_measured() {
        let grid = header(0, 0).grid;
        let good = scene(1).render(DIMS, SP, [0.0; 3]);
        assert!(measurable(&grid, &good));
        assert!(!measurable(&grid, &good[1..]), "one voxel short");
        let mut nan = good.clone();
        nan[100] = f32::NAN;
        assert!(!measurable(&grid, &nan));
        nan[100] = f32::INFINITY;
        assert!(!measurable(&grid, &nan));
    }

    #[test]
    fn bad_volumes_are_logged_at_the_first_second_fourth_and_every_doubling() {
        let mut bad = BadVolumes::default();
        let logged: Vec<u64> = (1..=20).filter(|_| bad.count_one()).collect();
        assert_eq!(logged, [1, 2, 4, 8, 16]);
        assert_eq!(bad.count, 20);
    }

    #[test]
    fn the_first_volume_is_the_reference_and_the_next_ones_are_measured_against_it() {
        let s = scene(2);
        let mut k = keeper(None);
        assert_eq!(k.reference_frame(), 0);
        let first = k.measure(&header(10, 0), &s.render(DIMS, SP, [0.0; 3]));
        assert_eq!(first, Measured::NewReference);
        let a = first.answer();
        assert_eq!((a.status, a.displacement_mm, a.confidence, a.iterations, a.used_global_search), (MotionStatus::Reference, [0.0; 3], 1.0, 0, false));
        assert_eq!(k.reference_frame(), 10);
        let shift = [0.3, -0.2, 0.1];
        let Measured::Followed { answer, taken_over: None } = k.measure(&header(11, 0), &s.render(DIMS, SP, shift)) else { panic!("not measured") };
        assert_eq!(answer.status, MotionStatus::Tracked);
        assert!((0..3).all(|i| (answer.displacement_mm[i] - shift[i]).abs() < 0.02), "{answer:?}");
        assert_eq!(k.reference_frame(), 10, "the reference is kept");
    }

    #[test]
    fn a_saved_reference_on_the_same_grid_and_epoch_is_taken_over_instead_of_the_first_volume() {
        let s = scene(3);
        let saved = (ReferenceMeta::of(&header(4, 2)), s.render(DIMS, SP, [0.0; 3]));
        let mut k = keeper(Some(saved));
        let shift = [0.2, 0.1, -0.1];
        let m = k.measure(&header(500, 2), &s.render(DIMS, SP, shift));
        let Measured::Followed { answer, taken_over: Some(4) } = m else { panic!("not taken over: {m:?}") };
        assert!((answer.displacement_mm[0] - 0.2).abs() < 0.02, "measured from the saved reference: {answer:?}");
        assert_eq!(k.reference_frame(), 4);
        let Measured::Followed { taken_over: None, .. } = k.measure(&header(501, 2), &s.render(DIMS, SP, shift)) else { panic!() };
    }

    #[test]
    fn a_saved_reference_from_another_grid_epoch_is_dropped_and_the_volume_becomes_the_reference() {
        let s = scene(4);
        let saved = (ReferenceMeta::of(&header(4, 1)), s.render(DIMS, SP, [0.0; 3]));
        let mut k = keeper(Some(saved));
        assert_eq!(k.measure(&header(500, 2), &s.render(DIMS, SP, [0.5, 0.0, 0.0])), Measured::NewReference);
        assert_eq!(k.reference_frame(), 500);
        // Dropped for good: a later volume on the saved one's epoch is a
        // new grid again, not a take-over.
        assert_eq!(k.measure(&header(501, 1), &s.render(DIMS, SP, [0.0; 3])), Measured::NewReference);
        assert_eq!(k.reference_frame(), 501);
    }

    #[test]
    fn a_new_grid_or_grid_epoch_takes_a_new_reference() {
        let s = scene(5);
        let mut k = keeper(None);
        assert_eq!(k.measure(&header(1, 0), &s.render(DIMS, SP, [0.0; 3])), Measured::NewReference);
        assert_eq!(k.measure(&header(2, 1), &s.render(DIMS, SP, [0.4, 0.0, 0.0])), Measured::NewReference);
        assert_eq!(k.reference_frame(), 2);
        let mut moved = header(3, 1);
        moved.grid.origin_mm.0[2] += 1.0;
        assert_eq!(k.measure(&moved, &s.render(DIMS, SP, [0.0; 3])), Measured::NewReference, "same epoch, another grid");
        assert_eq!(k.reference_frame(), 3);
    }

    #[test]
    fn a_volume_that_cannot_be_a_reference_fails_and_the_old_reference_stays() {
        let s = scene(6);
        let flat = vec![1.0f32; DIMS.iter().product()];
        let mut k = keeper(None);
        let m = k.measure(&header(1, 0), &flat);
        assert_eq!(m, Measured::NotAReference(RegisterError::FlatReference));
        let a = m.answer();
        assert_eq!((a.status, a.confidence, a.iterations, a.used_global_search), (MotionStatus::Failed, 0.0, 0, false));
        assert!(a.displacement_mm.iter().all(|v| v.is_nan()));
        assert_eq!(k.reference_frame(), 0, "still none");
        // The next volume is tried as the reference.
        assert_eq!(k.measure(&header(2, 0), &s.render(DIMS, SP, [0.0; 3])), Measured::NewReference);
        // A flat volume on a new grid leaves the reference there is.
        assert!(matches!(k.measure(&header(3, 1), &flat), Measured::NotAReference(_)));
        assert_eq!(k.reference_frame(), 2);
        assert!(matches!(k.measure(&header(4, 0), &s.render(DIMS, SP, [0.1, 0.0, 0.0])), Measured::Followed { .. }));
    }
}
