//! Where did the target go? 3-DoF translation between two ultrasound volumes.
//!
//! tandem tracks a target in every volume (85 Hz) and moves the robot arm to
//! follow it. This crate estimates the translation of the volume content
//! between a *reference* volume and each *moving* volume, to sub-voxel
//! precision, on one CPU core, and says when the answer cannot be trusted.
//!
//! Two stages:
//! 1. **Capture** (`src/phase.rs`): FFT phase correlation finds shifts of up to
//!    ~40% of the volume in either direction, to within a fraction of a voxel.
//! 2. **Refinement** (`src/gauss_newton.rs`): inverse-compositional Gauss-Newton
//!    on the sum of squared differences, for pure translation, from a warm
//!    start (the previous frame's answer) or from the capture result.
//!
//! The confidence is the Pearson correlation between the reference and the
//! moving volume resampled at the answer, over the voxels they share.
//!
//! Plan once, run many: [`TranslationTracker::new`] takes the reference and
//! builds everything (gradients, FFT plans, reference spectrum, buffers);
//! [`TranslationTracker::estimate`] runs per frame and does not allocate.
//!
//! The register stage follows the target volume after volume against one
//! reference ([`follow`]), kept for the whole run ([`keeper`]: taken over
//! from a predecessor, renewed only when the grid changes).
//!
//! # Conventions
//! - Volumes are `&[f32]`, `dims = [nx, ny, nz]`, z fastest:
//!   `index = (ix * ny + iy) * nz + iz`. Axes x, y, z are the volume's index
//!   axes (in tandem the probe frame: lateral, elevational, depth).
//! - `spacing_mm` is the voxel size per axis.
//! - If the content moved by `d` mm, `moving(x) = reference(x - d)`, the
//!   estimate is `displacement_mm = d`.
//!
//! # Strategy of [`TranslationTracker::estimate`]
//! In order:
//! 1. With a warm start (`initial_mm`), refine from it.
//! 2. With no warm start, or if that run did not converge, or its confidence
//!    is below [`RegisterParams::global_search_below_confidence`] (default 0.7), or
//!    its overlap is below [`RegisterParams::min_overlap_fraction`]: phase
//!    correlation, then refine from its answer.
//! 3. If both ran, keep the one with the higher confidence.
//!
//! [`GlobalSearch::Always`] runs step 2 on every call (and still runs step 1
//! when a warm start is given); [`GlobalSearch::Never`] never runs it (a cold
//! call then refines from zero displacement).
//!
//! # Accuracy and cost (31^3 voxels at 0.4 mm, one core)
//! - Sub-voxel error 0.02-0.04 voxel on envelope speckle (PSF sigma
//!   0.5/0.5/0.35 mm), under 0.01 voxel on smooth content, whole-voxel shifts
//!   exact. The residual is trilinear-interpolation bias: systematic in the
//!   fractional part of the shift, not noise.
//! - Phase correlation alone: within about 0.2 voxel, shifts up to 12 voxels.
//! - Confidence above 0.95 for true matches on the synthetic data, below 0.15
//!   for decorrelated volumes (independent speckle, target moved out).
//! - About 0.35 ms for a warm-started frame, 0.9 ms with the global search
//!   (`cargo bench -p register`).
//!
//! # Example
//! ```
//! use register::{RegisterParams, TranslationTracker, synth};
//! let (dims, spacing_mm) = ([31, 31, 31], [0.4; 3]);
//! let scene = synth::ball_in_speckle(1, dims, spacing_mm, 4.0);
//! let reference = scene.render(dims, spacing_mm, [0.0; 3]);
//! let moving = scene.render(dims, spacing_mm, [1.3, -0.7, 0.25]);
//! let mut tracker = TranslationTracker::new(&reference, dims, spacing_mm, RegisterParams::default()).unwrap();
//! let est = tracker.estimate(&moving, None).unwrap();
//! assert!((est.displacement_mm[0] - 1.3).abs() < 0.02);
//! assert!(est.confidence > 0.8);
//! ```

pub mod follow;
mod gauss_newton;
pub mod keeper;
pub mod lm;
mod phase;
pub mod reference;
pub mod rsgd;
mod shift;
pub mod synth;

pub use follow::{Followed, Follower};
pub use reference::{SearchWindow, brute_force_ssd};
pub use shift::sample_trilinear;

use gauss_newton::{GaussNewton, Refined};
use phase::PhaseCorrelator;

/// Smallest size per axis: the template is the interior (n - 2), and fewer
/// than 2 interior voxels per axis leaves nothing to register.
pub const MIN_DIM: usize = 4;

/// When to run the wide-capture phase correlation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GlobalSearch {
    /// On a cold start, or when the warm-started refinement fails (did not
    /// converge, low confidence, too little overlap). The default.
    #[default]
    Auto,
    /// On every call.
    Always,
    /// Never; a cold start refines from zero displacement.
    Never,
}

/// Tuning of [`TranslationTracker`]. Every field has a default (see
/// [`RegisterParams::default`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegisterParams {
    /// Most Gauss-Newton iterations per refinement. Default 30; a warm start
    /// on a small motion takes 2-5.
    pub max_iterations: u32,
    /// Refinement stops (converged) when an update is shorter than this,
    /// voxels. Default 0.001.
    pub tolerance_voxels: f64,
    /// Least fraction of the reference's voxels that must be shared with the
    /// moving volume at the answer; below it the confidence is 0 and the
    /// refinement stops. Default 0.3.
    pub min_overlap_fraction: f64,
    /// When to run phase correlation. Default [`GlobalSearch::Auto`].
    pub global_search: GlobalSearch,
    /// Under [`GlobalSearch::Auto`], a warm-started answer with confidence
    /// below this triggers the global search. Default 0.7: good matches on
    /// realistic data score above 0.8, decorrelated ones below 0.5.
    pub global_search_below_confidence: f64,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            max_iterations: 30,
            tolerance_voxels: 1e-3,
            min_overlap_fraction: 0.3,
            global_search: GlobalSearch::Auto,
            global_search_below_confidence: 0.7,
        }
    }
}

/// One frame's answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Translation of the content from the reference to the moving volume, mm.
    pub displacement_mm: [f64; 3],
    /// Pearson correlation of the reference and the moving volume resampled
    /// at the answer, over the shared voxels, in [-1, 1]; 0 when the shared
    /// part is below [`RegisterParams::min_overlap_fraction`]. Above ~0.8: a good
    /// match; below 0.5: do not trust.
    pub confidence: f64,
    /// Fraction of the reference's (interior) voxels shared with the moving
    /// volume at the answer.
    pub overlap_fraction: f64,
    /// Gauss-Newton iterations of the refinement that produced the answer.
    pub iterations: u32,
    /// Whether that refinement met [`RegisterParams::tolerance_voxels`].
    pub converged: bool,
    /// Whether phase correlation ran during this call.
    pub used_global_search: bool,
}

/// Why a registration could not be set up or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegisterError {
    /// A volume's length is not `nx * ny * nz`.
    #[error("volume has {actual_voxels} voxels but dims {dims:?} need {expected_voxels}")]
    DimsMismatch { dims: [usize; 3], expected_voxels: usize, actual_voxels: usize },
    /// Some axis has fewer than [`MIN_DIM`] voxels.
    #[error("volume dims {dims:?} too small: each axis needs at least {min_per_axis} voxels")]
    TooSmall { dims: [usize; 3], min_per_axis: usize },
    /// The reference has no texture (constant, or constant along some axis):
    /// nothing to register against.
    #[error("reference volume has no texture to register against")]
    FlatReference,
    /// A voxel, spacing or warm start is NaN or infinite.
    #[error("{what} contains a non-finite value")]
    NonFinite { what: &'static str },
    /// A spacing is not positive.
    #[error("voxel spacing {spacing_mm:?} mm must be positive on every axis")]
    InvalidSpacing { spacing_mm: [f64; 3] },
    /// A [`RegisterParams`] (or [`SearchWindow`]) field is out of range.
    #[error("invalid parameters: {reason}")]
    InvalidParams { reason: &'static str },
    /// No candidate shift has enough overlap (brute-force reference only).
    #[error("no shift in the search window has enough overlap")]
    NoOverlap,
}

/// The length and size checks every entry point shares.
/// The checks every pairwise method makes of its inputs.
pub(crate) fn check_pair(reference: &[f32], moving: &[f32], dims: [usize; 3], spacing_mm: [f64; 3], initial_mm: [f64; 3]) -> Result<(), RegisterError> {
    check_volume(reference, dims)?;
    check_volume(moving, dims)?;
    if !spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(RegisterError::InvalidSpacing { spacing_mm });
    }
    if !initial_mm.iter().all(|v| v.is_finite()) {
        return Err(RegisterError::NonFinite { what: "initial displacement" });
    }
    Ok(())
}

pub(crate) fn check_volume(volume: &[f32], dims: [usize; 3]) -> Result<(), RegisterError> {
    if dims.iter().any(|&n| n < MIN_DIM) {
        return Err(RegisterError::TooSmall { dims, min_per_axis: MIN_DIM });
    }
    let expected_voxels = dims.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n));
    if expected_voxels != Some(volume.len()) {
        return Err(RegisterError::DimsMismatch { dims, expected_voxels: expected_voxels.unwrap_or(usize::MAX), actual_voxels: volume.len() });
    }
    Ok(())
}

pub(crate) fn check_spacing(spacing_mm: [f64; 3]) -> Result<(), RegisterError> {
    if spacing_mm.iter().any(|s| !s.is_finite()) {
        return Err(RegisterError::NonFinite { what: "spacing_mm" });
    }
    if spacing_mm.iter().any(|&s| s <= 0.0) {
        return Err(RegisterError::InvalidSpacing { spacing_mm });
    }
    Ok(())
}

fn check_params(p: &RegisterParams) -> Result<(), RegisterError> {
    let bad = |reason| Err(RegisterError::InvalidParams { reason });
    if p.max_iterations == 0 {
        return bad("max_iterations must be at least 1");
    }
    if !(p.tolerance_voxels > 0.0 && p.tolerance_voxels.is_finite()) {
        return bad("tolerance_voxels must be positive and finite");
    }
    if !(p.min_overlap_fraction > 0.0 && p.min_overlap_fraction <= 1.0) {
        return bad("min_overlap_fraction must be in (0, 1]");
    }
    if !(-1.0..=1.0).contains(&p.global_search_below_confidence) {
        return bad("global_search_below_confidence must be in [-1, 1]");
    }
    Ok(())
}

/// The registration plan for one reference volume.
#[derive(Debug)]
pub struct TranslationTracker {
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    params: RegisterParams,
    refine: GaussNewton,
    capture: PhaseCorrelator,
}

impl TranslationTracker {
    /// Build the plan for `reference`: its gradient, FFT plans and spectrum,
    /// and every buffer `estimate` needs.
    ///
    /// # Errors
    /// [`RegisterError::TooSmall`], [`RegisterError::DimsMismatch`],
    /// [`RegisterError::NonFinite`], [`RegisterError::InvalidSpacing`],
    /// [`RegisterError::InvalidParams`], and [`RegisterError::FlatReference`]
    /// when the reference has no usable texture.
    pub fn new(reference: &[f32], dims: [usize; 3], spacing_mm: [f64; 3], params: RegisterParams) -> Result<Self, RegisterError> {
        check_volume(reference, dims)?;
        check_spacing(spacing_mm)?;
        check_params(&params)?;
        if reference.iter().any(|v| !v.is_finite()) {
            return Err(RegisterError::NonFinite { what: "reference volume" });
        }
        let refine = GaussNewton::new(reference, dims);
        if !gauss_newton::hessian_is_usable(refine.full_hessian()) {
            return Err(RegisterError::FlatReference);
        }
        let capture = PhaseCorrelator::new(reference, dims);
        Ok(TranslationTracker { dims, spacing_mm, params, refine, capture })
    }

    /// The volume size this plan was built for.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// The voxel size this plan was built for, mm.
    pub fn spacing_mm(&self) -> [f64; 3] {
        self.spacing_mm
    }

    /// The parameters in force.
    pub fn params(&self) -> &RegisterParams {
        &self.params
    }

    /// When to run the global search from now on (e.g. `Always` for one
    /// frame whose refinement may have slipped into a wrong basin).
    pub fn set_global_search(&mut self, global_search: GlobalSearch) {
        self.params.global_search = global_search;
    }

    /// Estimate the displacement of `moving` relative to the reference.
    ///
    /// `initial_mm`: a warm start (the previous frame's answer, possibly plus
    /// predicted motion); `None` for a cold start. See the crate docs for
    /// the strategy. Never allocates.
    ///
    /// # Errors
    /// [`RegisterError::DimsMismatch`] for a wrongly sized `moving`;
    /// [`RegisterError::NonFinite`] for NaN/infinite voxels or warm start.
    pub fn estimate(&mut self, moving: &[f32], initial_mm: Option<[f64; 3]>) -> Result<Estimate, RegisterError> {
        check_volume(moving, self.dims)?;
        if moving.iter().any(|v| !v.is_finite()) {
            return Err(RegisterError::NonFinite { what: "moving volume" });
        }
        let warm_voxels = match initial_mm {
            Some(mm) if mm.iter().any(|v| !v.is_finite()) => {
                return Err(RegisterError::NonFinite { what: "initial_mm" });
            }
            Some(mm) => Some(self.to_voxels(mm)),
            None => None,
        };
        let p = self.params;

        let start = match (warm_voxels, p.global_search) {
            (Some(v), _) => Some(v),
            (None, GlobalSearch::Never) => Some([0.0; 3]),
            (None, _) => None,
        };
        let warm = start.map(|p0| self.refine_from(moving, p0));
        let run_global = match p.global_search {
            GlobalSearch::Always => true,
            GlobalSearch::Never => false,
            GlobalSearch::Auto => {
                warm.is_none_or(|w| !w.converged || w.confidence < p.global_search_below_confidence || w.overlap_fraction < p.min_overlap_fraction)
            }
        };
        let global = run_global.then(|| {
            let p0 = self.capture.estimate(moving);
            self.refine_from(moving, p0)
        });
        let kept = match (warm, global) {
            (Some(w), Some(g)) => {
                if (g.confidence, g.converged) > (w.confidence, w.converged) {
                    g
                } else {
                    w
                }
            }
            (Some(w), None) => w,
            (None, Some(g)) => g,
            (None, None) => unreachable!("either a start point or the global search exists"),
        };
        Ok(Estimate {
            displacement_mm: self.to_mm(kept.p_voxels),
            confidence: kept.confidence,
            overlap_fraction: kept.overlap_fraction,
            iterations: kept.iterations,
            converged: kept.converged,
            used_global_search: run_global,
        })
    }

    /// Phase correlation alone: the coarse displacement (mm), accurate to a
    /// fraction of a voxel. Never allocates.
    ///
    /// # Errors
    /// As [`TranslationTracker::estimate`].
    pub fn global_estimate(&mut self, moving: &[f32]) -> Result<[f64; 3], RegisterError> {
        check_volume(moving, self.dims)?;
        if moving.iter().any(|v| !v.is_finite()) {
            return Err(RegisterError::NonFinite { what: "moving volume" });
        }
        let p = self.capture.estimate(moving);
        Ok(self.to_mm(p))
    }

    /// The confidence (Pearson correlation over the shared voxels) and the
    /// overlap fraction that `displacement_mm` would get. Never allocates.
    ///
    /// # Errors
    /// As [`TranslationTracker::estimate`].
    pub fn confidence_at(&mut self, moving: &[f32], displacement_mm: [f64; 3]) -> Result<(f64, f64), RegisterError> {
        check_volume(moving, self.dims)?;
        if moving.iter().any(|v| !v.is_finite()) {
            return Err(RegisterError::NonFinite { what: "moving volume" });
        }
        if displacement_mm.iter().any(|v| !v.is_finite()) {
            return Err(RegisterError::NonFinite { what: "displacement_mm" });
        }
        let p = self.to_voxels(displacement_mm);
        Ok(self.refine.similarity(moving, p, self.params.min_overlap_fraction))
    }

    fn refine_from(&mut self, moving: &[f32], p0_voxels: [f64; 3]) -> Refined {
        let p = &self.params;
        self.refine.run(moving, p0_voxels, p.max_iterations, p.tolerance_voxels, p.min_overlap_fraction)
    }

    fn to_voxels(&self, mm: [f64; 3]) -> [f64; 3] {
        [mm[0] / self.spacing_mm[0], mm[1] / self.spacing_mm[1], mm[2] / self.spacing_mm[2]]
    }

    fn to_mm(&self, v: [f64; 3]) -> [f64; 3] {
        [v[0] * self.spacing_mm[0], v[1] * self.spacing_mm[1], v[2] * self.spacing_mm[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DIMS: [usize; 3] = [31, 31, 31];
    const SPACING: [f64; 3] = [0.4; 3];

    #[test]
    fn warm_start_skips_global_search_and_failed_warm_start_falls_back() {
        let scene = synth::ball_in_speckle(21, DIMS, SPACING, 5.0);
        let r = scene.render(DIMS, SPACING, [0.0; 3]);
        let truth = [3.2, 2.0, 0.0]; // 8 and 5 voxels
        let m = scene.render(DIMS, SPACING, truth);
        let mut t = TranslationTracker::new(&r, DIMS, SPACING, RegisterParams::default()).unwrap();

        let good = t.estimate(&m, Some([3.1, 2.1, 0.05])).unwrap();
        assert!(!good.used_global_search, "{good:?}");
        assert!(good.converged && good.confidence > 0.8, "{good:?}");

        // A warm start 8 voxels off: refinement fails, the global search saves it.
        let rescued = t.estimate(&m, Some([0.0; 3])).unwrap();
        assert!(rescued.used_global_search, "{rescued:?}");
        for (got, want) in rescued.displacement_mm.iter().zip(truth) {
            assert!((got - want).abs() < 0.04, "{rescued:?}");
        }
    }

    #[test]
    fn never_and_always_are_obeyed() {
        let scene = synth::ball_in_speckle(22, DIMS, SPACING, 2.0);
        let r = scene.render(DIMS, SPACING, [0.0; 3]);
        let m = scene.render(DIMS, SPACING, [0.1, -0.1, 0.2]);
        let never = RegisterParams { global_search: GlobalSearch::Never, ..RegisterParams::default() };
        let always = RegisterParams { global_search: GlobalSearch::Always, ..RegisterParams::default() };
        let e = TranslationTracker::new(&r, DIMS, SPACING, never).unwrap().estimate(&m, None).unwrap();
        assert!(!e.used_global_search && e.converged && (e.displacement_mm[2] - 0.2).abs() < 0.02);
        let e = TranslationTracker::new(&r, DIMS, SPACING, always).unwrap().estimate(&m, Some([0.1, -0.1, 0.2])).unwrap();
        assert!(e.used_global_search && e.converged && (e.displacement_mm[0] - 0.1).abs() < 0.02);
    }

    #[test]
    fn params_are_validated() {
        let scene = synth::ball_in_speckle(23, [8, 8, 8], SPACING, 0.0);
        let r = scene.render([8, 8, 8], SPACING, [0.0; 3]);
        for bad in [
            RegisterParams { max_iterations: 0, ..RegisterParams::default() },
            RegisterParams { tolerance_voxels: 0.0, ..RegisterParams::default() },
            RegisterParams { min_overlap_fraction: 1.5, ..RegisterParams::default() },
            RegisterParams { global_search_below_confidence: f64::NAN, ..RegisterParams::default() },
        ] {
            let e = TranslationTracker::new(&r, [8, 8, 8], SPACING, bad).unwrap_err();
            assert!(matches!(e, RegisterError::InvalidParams { .. }), "{e:?}");
        }
        let e = TranslationTracker::new(&r, [8, 8, 8], [0.4, 0.0, 0.4], RegisterParams::default()).unwrap_err();
        assert!(matches!(e, RegisterError::InvalidSpacing { .. }));
    }
}
