//! Motion correction: the tissue's translation in every frame against the
//! first, by Levenberg-Marquardt on the SSD of full-aperture B-mode at the
//! contrast grid's voxel (0.1 mm), each frame warm-started from the one
//! before. The B-mode is formed where there is something rigid to follow:
//! around the landmark by default, or a region given ([`motion_grid`]).
//!
//! The moving frame is beamformed on the reference grid carried along by
//! the previous frame's displacement (to the nearest voxel), so the
//! registration only ever measures a fraction of a voxel plus one frame's
//! motion, and the overlap stays whole however far the tissue goes. The
//! first frame of a chunk has no previous one: phase correlation against
//! the reference captures it (up to about 40 % of the grid on each axis)
//! and LM refines. The confidence is the Pearson correlation of the two
//! volumes at the answer (from `register`); below `min_confidence` the
//! frame is marked untrusted, and its bubbles are left out of the maps.

use crate::UlmError;
use crate::maps::gaussian_smooth;
use crate::plans::ShiftedPlans;
use acquire::recording::Recording;
use beamform::{Contrast, DasParams};
use register::TranslationTracker;
use register::lm::{self, LmParams};
use serde::{Deserialize, Serialize};
use wire::{Grid, ProbeMm};

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotionParams {
    /// Off: frames are used as acquired (probe frame).
    pub enabled: bool,
    /// Where the motion is measured, probe frame, mm (None: around the
    /// landmark, see [`motion_grid`]).
    pub region_mm: Option<[[f64; 2]; 3]>,
    /// Half the edge of the cube around the landmark, mm.
    pub landmark_half_mm: f64,
    pub min_confidence: f64,
    /// The envelope is clipped at this quantile of the reference's voxels
    /// before the log compression (1: not clipped), for a motion region of
    /// tissue with bubbles flowing through: far brighter than the tissue,
    /// they drag the registration along with them (measured on a still
    /// phantom's contrast slab: 0.06 mm along the flow within 40 frames
    /// unclipped, 0.02 mm clipped at 0.6).
    pub clip_quantile: f64,
    /// Both volumes are smoothed by a Gaussian of this FWHM first: on noisy
    /// speckle the trilinear interpolation lowers the SSD at fractional
    /// shifts (it averages noise), which pulls the answer towards half a
    /// voxel (measured 0.04 mm on every axis unsmoothed, under 0.01 mm
    /// at 0.4 mm).
    pub smooth_fwhm_mm: f64,
    #[serde(skip)]
    pub lm: LmParams,
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams { enabled: true, region_mm: None, landmark_half_mm: 1.5, min_confidence: 0.5, clip_quantile: 1.0, smooth_fwhm_mm: 0.4, lm: LmParams::default() }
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
    pub const NONE: FrameMotion = FrameMotion { displacement_mm: [0.0; 3], confidence: 1.0, iterations: 0, converged: true, cold_start: false };
}

pub struct Motion<'a> {
    plans: ShiftedPlans<'a>,
    reference: Vec<f32>,
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    capture: TranslationTracker,
    /// Where the cold starts look for the landmark (None: a motion region
    /// was given; phase correlation captures).
    view: Option<(View, [f64; 3])>,
    params: MotionParams,
    volume: Vec<f32>,
    /// The reference's median: the log compression's scale, every frame.
    scale: [f32; 2],
    compressed: Vec<f32>,
}

/// ln(1 + min(v, clip) / scale): speckle keeps its texture while the few
/// bright voxels (bubbles flowing through, the landmark) no longer outweigh
/// the tissue: on the envelope itself the SSD follows the flowing bubbles.
fn compress(v: &[f32], [scale, clip]: [f32; 2], out: &mut Vec<f32>) {
    out.clear();
    out.extend(v.iter().map(|&x| (x.clamp(0.0, clip) / scale).ln_1p()));
}

/// The grid the motion is measured on: `region_mm` when given; else a cube
/// of `landmark_half_mm` around the brightest structure of the reference
/// frame's full view (the landmark): in a weakly scattering phantom the
/// contrast region holds little tissue and the flowing bubbles dominate
/// its B-mode, while the landmark moves with the tissue and nothing else.
pub fn motion_grid(rec: &Recording, reference_frame: usize, voxel_mm: f64, params: &MotionParams, das: &DasParams) -> Result<Grid, UlmError> {
    if let Some(b) = params.region_mm {
        if b.iter().any(|r| !(r[0] < r[1])) || !(b[2][0] > 0.0) {
            return Err(UlmError::Input(format!("motion region {b:?} mm: each range from low to high, below the probe")));
        }
        return Ok(Grid::spanning(ProbeMm([b[0][0], b[1][0], b[2][0]]), ProbeMm([b[0][1], b[1][1], b[2][1]]), voxel_mm));
    }
    let centre = View::new(rec, das)?
        .landmark(rec.frame(reference_frame)?)?
        .ok_or_else(|| UlmError::Input("motion correction: no landmark in the first frame's full view; give --motion-region X0:X1,Y0:Y1,Z0:Z1 (tissue to register), or --no-motion-correction".into()))?;
    let snapped = ProbeMm(centre.map(|c| (c / voxel_mm).round() * voxel_mm));
    let n = (2.0 * params.landmark_half_mm / voxel_mm).round() as u32 + 1;
    Ok(Grid::centred(snapped, [voxel_mm; 3], [n; 3]))
}

/// The full view at the stage's coarse voxel, to find the landmark in.
struct View {
    plan: beamform::DasPlan,
    scratch: beamform::Scratch,
    volume: Vec<f32>,
}

impl View {
    fn new(rec: &Recording, das: &DasParams) -> Result<View, UlmError> {
        let seq = &rec.sequence;
        let cfg = wire::config::Beamform::default();
        let depth_mm = (seq.t0_s + seq.n_samples as f64 / seq.sampling_frequency_hz) * seq.speed_of_sound_m_s * 1e3 / 2.0;
        let view = beamform::grids::locate_view(seq, 0, &cfg, depth_mm);
        let plan = beamform::DasPlan::new(seq, view, &DasParams { contrast: Contrast::BMode, beamformer: beamform::das::Beamformer::Das, envelope_fwhm_mm: cfg.envelope_fwhm_mm, ..das.clone() })?;
        let scratch = plan.scratch();
        Ok(View { plan, scratch, volume: vec![0.0; view.len()] })
    }

    /// The landmark's centre, probe frame, mm (None: not in view).
    fn landmark(&mut self, rf: &[i16]) -> Result<Option<[f64; 3]>, UlmError> {
        self.plan.beamform(rf, &mut self.scratch, &mut self.volume)?;
        Ok(beamform::locate::find_landmark(&self.volume, self.plan.grid()).ok().map(|l| l.centre.0))
    }
}

impl<'a> Motion<'a> {
    /// Beamforms the reference frame (`reference_frame`, an index into the
    /// recording) on `grid` (see [`motion_grid`]).
    pub fn new(rec: &'a Recording, grid: Grid, reference_frame: usize, das: &DasParams, params: MotionParams) -> Result<Motion<'a>, UlmError> {
        let bmode = DasParams { contrast: Contrast::BMode, beamformer: beamform::das::Beamformer::Das, ..das.clone() };
        let mut plans = ShiftedPlans::new(&rec.sequence, grid, bmode, 24);
        let mut envelope = Vec::new();
        plans.beamform(rec.frame(reference_frame)?, [0; 3], &mut envelope)?;
        let mut sorted = envelope.clone();
        let mid = sorted.len() / 2;
        let scale = sorted.select_nth_unstable_by(mid, f32::total_cmp).1.max(f32::MIN_POSITIVE);
        let top = ((sorted.len() - 1) as f64 * params.clip_quantile.clamp(0.5, 1.0)) as usize;
        let clip = *sorted.select_nth_unstable_by(top, f32::total_cmp).1;
        let scale = [scale, clip];
        let mut reference = Vec::new();
        compress(&envelope, scale, &mut reference);
        if params.smooth_fwhm_mm > 0.0 {
            reference = gaussian_smooth(&reference, &grid, params.smooth_fwhm_mm);
        }
        let dims = grid.dims_usize();
        let capture = TranslationTracker::new(&reference, dims, grid.spacing_mm, register::Params::default()).map_err(|e| UlmError::Input(format!("motion correction's reference volume: {e}")))?;
        let view = match params.region_mm {
            Some(_) => None,
            None => {
                let mut v = View::new(rec, das)?;
                let centre = v.landmark(rec.frame(reference_frame)?)?.ok_or_else(|| UlmError::Input("motion correction: no landmark in the first frame's full view".into()))?;
                Some((v, centre))
            }
        };
        Ok(Motion { plans, reference, dims, spacing_mm: grid.spacing_mm, capture, view, params, volume: Vec::new(), scale, compressed: Vec::new() })
    }

    /// The B-mode grid (unshifted).
    pub fn grid(&self) -> &Grid {
        self.plans.base()
    }

    /// The frame's displacement, warm-started from `previous` (None: a cold
    /// start: the landmark found again in the full view, or phase
    /// correlation on the motion region); also the frame's B-mode volume
    /// and the grid it lies on. A cold start that finds no landmark gives a
    /// NaN displacement of confidence 0: the frame is untrusted.
    pub fn estimate(&mut self, rf: &[i16], previous: Option<[f64; 3]>) -> Result<(FrameMotion, &[f32], Grid), UlmError> {
        let fail = |e: register::RegisterError| UlmError::Input(format!("motion correction: {e}"));
        let (start, cold_start) = match (previous, &mut self.view) {
            (Some(p), _) => (p, false),
            (None, Some((view, reference))) => match view.landmark(rf)? {
                Some(c) => ([0, 1, 2].map(|a| c[a] - reference[a]), true),
                None => {
                    let lost = FrameMotion { displacement_mm: [f64::NAN; 3], confidence: 0.0, iterations: 0, converged: false, cold_start: true };
                    return Ok((lost, &self.volume, *self.plans.base()));
                }
            },
            (None, None) => {
                self.plans.beamform(rf, [0; 3], &mut self.volume)?;
                self.prepare();
                (self.capture.estimate(&self.compressed, None).map_err(fail)?.displacement_mm, true)
            }
        };
        let shift = self.plans.nearest_shift(start);
        let grid = self.plans.beamform(rf, shift, &mut self.volume)?;
        let offset = [0, 1, 2].map(|a| shift[a] as f64 * self.spacing_mm[a]);
        let initial = [0, 1, 2].map(|a| start[a] - offset[a]);
        self.prepare();
        let r = lm::register(&self.reference, &self.compressed, self.dims, self.spacing_mm, initial, &self.params.lm).map_err(fail)?;
        let (confidence, _) = self.capture.confidence_at(&self.compressed, r.displacement_mm).map_err(fail)?;
        let displacement_mm = [0, 1, 2].map(|a| offset[a] + r.displacement_mm[a]);
        Ok((FrameMotion { displacement_mm, confidence, iterations: r.iterations, converged: r.converged, cold_start }, &self.volume, grid))
    }

    /// The volume as registered: compressed, smoothed.
    fn prepare(&mut self) {
        compress(&self.volume, self.scale, &mut self.compressed);
        if self.params.smooth_fwhm_mm > 0.0 {
            self.compressed = gaussian_smooth(&self.compressed, self.plans.base(), self.params.smooth_fwhm_mm);
        }
    }
}
