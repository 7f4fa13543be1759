//! Motion correction: the tissue's translation in every frame against the
//! first, by Levenberg-Marquardt on the SSD of full-aperture B-mode at the
//! contrast grid's voxel (0.1 mm), each frame warm-started from the one
//! before. The B-mode is formed where there is something rigid to follow:
//! around the landmark by default, or a region given ([`site`]).
//!
//! The moving frame is beamformed on the reference grid carried along by
//! the previous frame's displacement (to the nearest voxel), so the
//! registration only ever measures a fraction of a voxel plus one frame's
//! motion, and the overlap stays whole however far the tissue goes. The
//! first frame of a chunk has no previous one: the landmark is found again
//! in the full view (on a given motion region, `register`'s phase
//! correlation captures it instead), and LM refines. The confidence is the Pearson correlation of the two
//! volumes at the answer (from `register`); below `min_confidence`, or
//! with the landmark's echo gone from the volume (it left the view), the
//! frame is marked untrusted, its bubbles are left out of the maps, and the
//! next frame looks for the landmark again in the full view.

use crate::UlmError;
use crate::maps::gaussian_smooth;
use crate::plans::{FullView, ShiftedPlans};
use acquire::recording::Recording;
use beamform::{BeamformParams, Contrast};
use register::TranslationTracker;
use register::lm::{self, LmParams};
use serde::{Deserialize, Serialize};
use wire::{Grid, ProbeMm};

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotionParams {
    /// Off: frames are used as acquired (probe frame).
    pub enabled: bool,
    /// Where the motion is measured, probe frame, mm (None: around the
    /// landmark, see [`site`]).
    pub region_mm: Option<[[f64; 2]; 3]>,
    /// Half the edge of the cube around the landmark, mm.
    pub landmark_half_mm: f64,
    /// The correlation below which a frame registered on the landmark
    /// (the default site) is not trusted ([`MIN_CONFIDENCE`]),
    pub min_confidence: f64,
    /// and on a tissue region given (`region_mm`), whose matches are lower
    /// (0.66 to 0.74 on this phantom's contrast slab: `bench/ulm_motion_still.sh`).
    pub min_region_confidence: f64,
    /// The landmark's echo against the reference's below which it has left
    /// the view (the frame is untrusted): `ulm residual`'s rule for in view.
    pub min_landmark_peak_fraction: f64,
    /// The envelope is clipped at this quantile of the reference's voxels
    /// before the log compression (1: not clipped), for a motion region of
    /// tissue with bubbles flowing through: far brighter than the tissue,
    /// they drag the registration along with them. On this phantom's
    /// contrast slab it helps only with the smoothing (error 26, 21, 8 um
    /// against 57, 33, 31 um; clipped alone the match is lost), and the
    /// landmark is better still: `bench/ulm_motion_still.sh`.
    pub clip_quantile: f64,
    /// Both volumes are smoothed by a Gaussian of this FWHM first: on noisy
    /// speckle the trilinear interpolation lowers the SSD at fractional
    /// shifts (it averages noise), which pulls the answer towards half a
    /// voxel. Around the landmark of a still phantom: error 2.7, 2.0,
    /// 1.1 um smoothed, 3.8, 5.5, 5.2 um not (`bench/ulm_motion_still.sh`).
    pub smooth_fwhm_mm: f64,
    /// The simulator's true motion of the landmark instead of a measured
    /// one: a diagnosis (what a perfect motion correction would give the
    /// maps, beside `motion_error_rms_um`); a recording with truth only.
    /// Left out of a run's identity when off, so earlier outputs resume.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub from_truth: bool,
    #[serde(skip)]
    pub lm: LmParams,
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams {
            enabled: true,
            region_mm: None,
            landmark_half_mm: 1.5,
            min_confidence: MIN_CONFIDENCE,
            min_region_confidence: 0.5,
            min_landmark_peak_fraction: crate::residual::LANDMARK_PEAK_FRACTION,
            clip_quantile: 1.0,
            smooth_fwhm_mm: 0.4,
            from_truth: false,
            lm: LmParams::default(),
        }
    }
}

/// One frame's motion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameMotion {
    /// The tissue's displacement from the reference frame, probe frame, mm
    /// (NaN, null in JSON, when lost).
    #[serde(deserialize_with = "nan_for_null")]
    pub displacement_mm: [f64; 3],
    /// Pearson correlation with the reference at the answer.
    pub confidence: f64,
    /// The brightest voxel of the frame's volume at the answer against the
    /// reference's: the landmark's echo (None: a motion region was given,
    /// no landmark). Gone from the view, the registration can still
    /// correlate well with speckle (0.78 where 0.99 is usual); the
    /// landmark's echo cannot.
    pub landmark_peak_fraction: Option<f64>,
    /// Its bubbles go into the maps: `confidence` at least
    /// `min_confidence` and the landmark in view (`landmark_peak_fraction` at
    /// least `min_landmark_peak_fraction`). An untrusted frame starts the next
    /// one cold.
    pub trusted: bool,
    pub iterations: usize,
    pub converged: bool,
    /// Captured by phase correlation (no previous frame to start from).
    pub cold_start: bool,
}

fn nan_for_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    let v: [Option<f64>; 3] = Deserialize::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

impl FrameMotion {
    pub const NONE: FrameMotion = FrameMotion {
        displacement_mm: [0.0; 3],
        confidence: 1.0,
        landmark_peak_fraction: None,
        trusted: true,
        iterations: 0,
        converged: true,
        cold_start: false,
    };

    /// A cold start that found no landmark.
    pub const LOST: FrameMotion = FrameMotion {
        displacement_mm: [f64::NAN; 3],
        confidence: 0.0,
        landmark_peak_fraction: None,
        trusted: false,
        iterations: 0,
        converged: false,
        cold_start: true,
    };
}

pub struct Motion<'a> {
    plans: ShiftedPlans<'a>,
    reference: Vec<f32>,
    capture: TranslationTracker,
    /// Where the cold starts look for the landmark (None: a motion region
    /// was given; phase correlation captures).
    view: Option<(FullView, [f64; 3])>,
    params: MotionParams,
    /// The reference's brightest voxel, when the site is the landmark's.
    reference_peak: Option<f32>,
    volume: Vec<f32>,
    /// The reference's median: the log compression's scale, every frame.
    scale: [f32; 2],
    compressed: Vec<f32>,
}

/// The log compression's `[scale, clip]` for a reference volume: its
/// median (the speckle's level), and its voxel at `clip_quantile` (0.5 to
/// 1; None: nothing clipped).
pub(crate) fn compression_scale(v: &[f32], clip_quantile: Option<f64>) -> [f32; 2] {
    let mut sorted = v.to_vec();
    let mid = sorted.len() / 2;
    let scale = sorted.select_nth_unstable_by(mid, f32::total_cmp).1.max(f32::MIN_POSITIVE);
    let clip = clip_quantile.map_or(f32::MAX, |q| {
        let top = ((sorted.len() - 1) as f64 * q.clamp(0.5, 1.0)) as usize;
        *sorted.select_nth_unstable_by(top, f32::total_cmp).1
    });
    [scale, clip]
}

/// ln(1 + min(v, clip) / scale): speckle keeps its texture while the few
/// bright voxels (bubbles flowing through, the landmark) no longer outweigh
/// the tissue: on the envelope itself the SSD follows the flowing bubbles.
pub(crate) fn compress(v: &[f32], [scale, clip]: [f32; 2], out: &mut Vec<f32>) {
    out.clear();
    out.extend(v.iter().map(|&x| (x.clamp(0.0, clip) / scale).ln_1p()));
}

/// Where the motion is measured: the grid, and the landmark's centre in
/// the reference frame when the grid is around it (cold starts find it
/// again in the full view).
#[derive(Debug, Clone, Copy)]
pub struct Site {
    pub grid: Grid,
    pub landmark_mm: Option<[f64; 3]>,
}

/// The site: `region_mm` when given; else a cube of `landmark_half_mm`
/// around the brightest structure of the reference frame's full view (the
/// landmark): in a weakly scattering phantom the contrast region holds
/// little tissue and the flowing bubbles dominate its B-mode, while the
/// landmark moves with the tissue and nothing else.
pub fn site(rec: &Recording, reference_frame: usize, voxel_mm: f64, params: &MotionParams, das: &BeamformParams) -> Result<Site, UlmError> {
    if let Some(b) = params.region_mm {
        if b.iter().any(|r| !(r[0] < r[1])) || !(b[2][0] > 0.0) {
            return Err(UlmError::Input(format!("motion region {b:?} mm: each range from low to high, below the probe")));
        }
        return Ok(Site { grid: Grid::spanning(ProbeMm([b[0][0], b[1][0], b[2][0]]), ProbeMm([b[0][1], b[1][1], b[2][1]]), voxel_mm), landmark_mm: None });
    }
    let centre = FullView::new(&rec.sequence, das)?
        .landmark(&rec.frame(reference_frame)?)?
        .ok_or_else(|| UlmError::Input("motion correction: no landmark in the first frame's full view; give --motion-region X0:X1,Y0:Y1,Z0:Z1 (tissue to register), or --no-motion-correction".into()))?;
    let snapped = ProbeMm(centre.map(|c| (c / voxel_mm).round() * voxel_mm));
    let n = (2.0 * params.landmark_half_mm / voxel_mm).round() as u32 + 1;
    Ok(Site { grid: Grid::centred(snapped, [voxel_mm; 3], [n; 3]), landmark_mm: Some(centre) })
}

/// The correlation below which a frame's motion on the landmark is not
/// trusted. A frame registered on its landmark correlates 0.985 or more
/// with the reference (70 s at 1e6 bubbles per mL, tracking on and off:
/// the 3608 frames of the two recordings whose motion came within 50 um of
/// the truth; `bench/ulm_trust.py`); one whose landmark has left the
/// footprint, registered on the ball's smeared edge-wave image, a median
/// 0.83 (of the 1309 frames with tracking off whose motion erred more:
/// 49 still pass 0.95, near the footprint's edge).
pub const MIN_CONFIDENCE: f64 = 0.95;

/// Registrations on a volume formed exactly at the answer so far (see
/// [`Motion::estimate`]).
const REFINEMENTS: usize = 1;

impl<'a> Motion<'a> {
    /// Beamforms the reference frame (`reference_frame`, an index into the
    /// recording) on the site's grid (see [`site`]).
    pub fn new(rec: &'a Recording, site: &Site, reference_frame: usize, das: &BeamformParams, params: MotionParams) -> Result<Motion<'a>, UlmError> {
        let grid = site.grid;
        let bmode = BeamformParams { contrast: Contrast::BMode, beamformer: beamform::Beamformer::Das, ..das.clone() };
        let mut plans = ShiftedPlans::new(&rec.sequence, grid, bmode, 24);
        let mut envelope = Vec::new();
        plans.beamform(&rec.frame(reference_frame)?, [0; 3], &mut envelope)?;
        let reference_peak = site.landmark_mm.map(|_| envelope.iter().copied().fold(0f32, f32::max));
        let scale = compression_scale(&envelope, Some(params.clip_quantile));
        let mut reference = Vec::new();
        compress(&envelope, scale, &mut reference);
        if params.smooth_fwhm_mm > 0.0 {
            reference = gaussian_smooth(&reference, &grid, params.smooth_fwhm_mm);
        }
        let capture = TranslationTracker::new(&reference, grid.dims_usize(), grid.spacing_mm, register::RegisterParams::default())
            .map_err(|e| UlmError::Input(format!("motion correction's reference volume: {e}")))?;
        let view = site.landmark_mm.map(|c| FullView::new(&rec.sequence, das).map(|v| (v, c))).transpose()?;
        Ok(Motion { plans, reference, capture, view, params, reference_peak, volume: Vec::new(), scale, compressed: Vec::new() })
    }

    /// The frame's displacement, warm-started from `previous` (None: a cold
    /// start: the landmark found again in the full view, or phase
    /// correlation on the motion region). A cold start that finds no
    /// landmark gives a NaN displacement of confidence 0: the frame is
    /// untrusted.
    pub fn estimate(&mut self, rf: &[i16], previous: Option<[f64; 3]>) -> Result<FrameMotion, UlmError> {
        let fail = |e: register::RegisterError| UlmError::Input(format!("motion correction: {e}"));
        let (start, cold_start) = match (previous, &mut self.view) {
            (Some(p), _) => (p, false),
            (None, Some((view, reference))) => match view.landmark(rf)? {
                Some(c) => ([0, 1, 2].map(|a| c[a] - reference[a]), true),
                None => return Ok(FrameMotion::LOST),
            },
            (None, None) => {
                self.plans.beamform(rf, [0; 3], &mut self.volume)?;
                self.prepare();
                (self.capture.estimate(&self.compressed, None).map_err(fail)?.displacement_mm, true)
            }
        };
        let shift = self.plans.nearest_shift(start);
        let grid = self.plans.beamform(rf, shift, &mut self.volume)?;
        let offset = [0, 1, 2].map(|a| shift[a] as f64 * grid.spacing_mm[a]);
        let initial = [0, 1, 2].map(|a| start[a] - offset[a]);
        self.prepare();
        let r = lm::register(&self.reference, &self.compressed, grid.dims_usize(), grid.spacing_mm, initial, &self.params.lm).map_err(fail)?;
        // The moving volume is interpolated, which smooths it most half-way
        // between voxels, so the answer is pulled towards the whole-voxel
        // shift it was formed at (towards the frame before: a lag). Once
        // more on a volume formed exactly at that answer, where what is
        // left to measure is near zero and so is the pull.
        let (mut at, mut last, mut iterations) = ([0, 1, 2].map(|a| offset[a] + r.displacement_mm[a]), r, r.iterations);
        for _ in 0..REFINEMENTS {
            self.plans.beamform_at(rf, at, &mut self.volume)?;
            self.prepare();
            last = lm::register(&self.reference, &self.compressed, grid.dims_usize(), grid.spacing_mm, [0.0; 3], &self.params.lm).map_err(fail)?;
            iterations += last.iterations;
            at = [0, 1, 2].map(|a| at[a] + last.displacement_mm[a]);
        }
        let (confidence, _) = self.capture.confidence_at(&self.compressed, last.displacement_mm).map_err(fail)?;
        let landmark_peak_fraction = self.reference_peak.map(|p| self.volume.iter().copied().fold(0f32, f32::max) as f64 / p.max(f32::MIN_POSITIVE) as f64);
        let trusted = match landmark_peak_fraction {
            Some(f) => confidence >= self.params.min_confidence && f >= self.params.min_landmark_peak_fraction,
            None => confidence >= self.params.min_region_confidence,
        };
        Ok(FrameMotion { displacement_mm: at, confidence, landmark_peak_fraction, trusted, iterations, converged: last.converged, cold_start })
    }

    /// The volume as registered: compressed, smoothed.
    fn prepare(&mut self) {
        compress(&self.volume, self.scale, &mut self.compressed);
        if self.params.smooth_fwhm_mm > 0.0 {
            self.compressed = gaussian_smooth(&self.compressed, self.plans.base(), self.params.smooth_fwhm_mm);
        }
    }
}
