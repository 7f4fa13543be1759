//! The bubbles of a recording: contrast volumes (amplitude-modulation
//! channel data through the CoV beamformer at 0.1 mm), denoised, the PSF
//! estimated from isolated bubbles, every bubble localised, and each frame
//! scored against the simulator's truth (see [`crate::score`]).
//!
//! Frames are taken as acquired, in the probe frame (with tracking on the
//! residual motion is tens of um, see [`crate::residual`]); the
//! reconstruction ([`crate::reconstruct`]) corrects the motion and forms
//! the volumes in Lagrangian coordinates.

use crate::UlmError;
use crate::localise::{Denoise, Found, Localiser, Psf, denoise, estimate_psf, localise};
use crate::score::{Figures, Scores, Zone, score, truth_reach_mm};
use crate::truth::{BubbleTruth, TrueBubble};
use acquire::recording::Recording;
use beamform::Beamformer;
use beamform::{BeamformParams, BeamformPlan, Contrast};
use serde::Serialize;
use std::ops::Range;
use wire::{Grid, ProbeMm};

#[derive(Debug, Clone)]
pub struct LocaliseParams {
    /// Bounds of the volume, probe frame, mm: [[x0, x1], [y0, y1], [z0, z1]]
    /// (None: the probe's aperture over the recorded depths).
    pub region_mm: Option<[[f64; 2]; 3]>,
    pub voxel_mm: f64,
    /// Envelope length in depth, mm (see `beamform::analytic`; 0: full band).
    pub envelope_fwhm_mm: f64,
    pub beamformer: Beamformer,
    pub localiser: Localiser,
    /// Normalised cross-correlation a peak must reach (the paper: 0.5).
    pub min_ncc: f32,
    pub denoise: Denoise,
    /// Frames whose isolated bubbles make the PSF.
    pub psf_frames: usize,
    /// PSF half size, voxels.
    pub psf_half: usize,
    pub frames: Option<Range<u64>>,
    pub every: usize,
    pub threads: usize,
    /// Where the contrast volumes are beamformed (`beamform.device`'s choices).
    pub device: beamform::Device,
}

impl Default for LocaliseParams {
    fn default() -> Self {
        LocaliseParams {
            region_mm: None,
            voxel_mm: 0.1,
            envelope_fwhm_mm: 0.2,
            beamformer: Beamformer::Cov,
            localiser: Localiser::NccCubic,
            min_ncc: 0.5,
            denoise: Denoise::default(),
            psf_frames: 20,
            psf_half: 4,
            frames: None,
            every: 1,
            threads: 0,
            device: beamform::Device::Cpu,
        }
    }
}

/// One frame's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct FrameBubbles {
    pub frame: u64,
    pub found: usize,
    pub score: Option<Scores>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub frames_evaluated: usize,
    pub frames_skipped_bad_checksum: Vec<u64>,
    pub localisations: usize,
    pub grid_dims: [u32; 3],
    pub grid_origin_mm: [f64; 3],
    pub voxel_mm: f64,
    pub beamformer: String,
    pub localiser: String,
    pub psf_samples: usize,
    pub wavelength_mm: f64,
    /// Over every frame, against the truth (left out without truth).
    #[serde(flatten)]
    pub scores: Option<Figures>,
    /// The same for the true bubbles with another within the crowding
    /// ellipsoid (semi-axes `crowding_mm`) and for the others (see
    /// [`crate::score`]; None for a class with nothing in it).
    pub crowded: Option<Figures>,
    pub isolated: Option<Figures>,
    pub crowding_mm: [f64; 3],
    pub truth_note: Option<String>,
    pub seconds: f64,
    pub frames_per_s: f64,
}

/// The region's grid: `region_mm`, or the probe's aperture over the depths
/// the record holds.
pub fn region_grid(rec: &Recording, params: &LocaliseParams) -> Result<Grid, UlmError> {
    let seq = &rec.sequence;
    let mm = seq.speed_of_sound_m_s * 1e3 / 2.0;
    let recorded = [seq.t0_s * mm, (seq.t0_s + seq.n_samples as f64 / seq.sampling_frequency_hz) * mm];
    let b = params.region_mm.unwrap_or_else(|| {
        let el = &seq.probe.element_positions_mm;
        let (lo, hi) = el.iter().fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
            ([lo[0].min(p[0] as f64), lo[1].min(p[1] as f64)], [hi[0].max(p[0] as f64), hi[1].max(p[1] as f64)])
        });
        [[lo[0], hi[0]], [lo[1], hi[1]], [recorded[0] + 1.0, recorded[1] - 1.0]]
    });
    // Outside the receive window there is nothing to beamform: zeros, and
    // a PSF that cannot be found, said far from the cause.
    if let Some(r) = params.region_mm
        && !(r[2][0] >= recorded[0] && r[2][1] <= recorded[1])
    {
        return Err(UlmError::Input(format!(
            "region depths {}-{} mm: the recording holds {:.1}-{:.1} mm (its sequence's receive window): give a --region inside them",
            r[2][0], r[2][1], recorded[0], recorded[1]
        )));
    }
    grid_of(b, params.voxel_mm)
}

/// The grid of `bounds_mm` (X0:X1, Y0:Y1, Z0:Z1, probe frame) at
/// `voxel_mm`, checked.
pub fn grid_of(b: [[f64; 2]; 3], voxel_mm: f64) -> Result<Grid, UlmError> {
    if b.iter().any(|r| !(r[0] < r[1])) || !(b[2][0] > 0.0) || !(0.01..=1.0).contains(&voxel_mm) {
        return Err(UlmError::Input(format!("region {b:?} mm at {voxel_mm} mm voxels: each range from low to high, below the probe, voxels in [0.01, 1] mm")));
    }
    let g = Grid::spanning(ProbeMm([b[0][0], b[1][0], b[2][0]]), ProbeMm([b[0][1], b[1][1], b[2][1]]), voxel_mm);
    if g.len() > 50_000_000 {
        return Err(UlmError::Input(format!("region {b:?} mm is {} voxels at {voxel_mm} mm: more than 5e7; give a smaller --region", g.len())));
    }
    Ok(g)
}

/// Contrast volumes need the AM halves in the recording.
pub fn require_amplitude_modulation(rec: &Recording) -> Result<(), UlmError> {
    if rec.sequence.has_amplitude_modulation() {
        return Ok(());
    }
    Err(UlmError::Input("the recording's sequence fires no amplitude-modulation halves: contrast volumes need sequence.kind = \"am\" (B-mode analyses such as `ulm residual` still run)".into()))
}

/// The PSF from the isolated bubbles of `volumes` (raw, denoised).
pub fn psf_of(volumes: &[(Vec<f32>, Vec<f32>)], grid: &Grid, params: &LocaliseParams) -> Result<Psf, UlmError> {
    estimate_psf(volumes, grid, params.psf_half, 1.0, 200).ok_or_else(|| {
        UlmError::Input(format!("no isolated bubble in the first {} frames to estimate the PSF from: is there contrast in the region?", volumes.len()))
    })
}

/// Where bubbles can be localised on `grid`: clear of the NCC's window (a
/// PSF of `psf_half` voxels and two more) at its faces. Only this is
/// scored.
pub fn zone_of(grid: &Grid, psf_half: usize) -> Zone {
    let margin = (psf_half + 2) as f64 * grid.spacing_mm[0];
    let lo = grid.origin_mm.0;
    let hi = [0, 1, 2].map(|a| lo[a] + (grid.dims[a] as f64 - 1.0) * grid.spacing_mm[a]);
    Zone { lo_mm: lo.map(|v| v + margin), hi_mm: hi.map(|v| v - margin) }
}

/// Bubbles nearer each other than this many FWHM of the PSF (along each
/// axis: an ellipsoid) are crowded: each one's peak in the image moves
/// (`bench/ulm_misses.py` measures how much, `bench/ulm_density.sh` what it
/// costs the scores).
pub const CROWDING_FWHM: f64 = 1.5;

/// The crowding ellipsoid of `psf` on `grid`: its semi-axes, mm
/// ([`CROWDING_FWHM`] times the FWHM along each axis).
pub fn crowding_mm(psf: &Psf, grid: &Grid) -> [f64; 3] {
    [0, 1, 2].map(|a| CROWDING_FWHM * psf.fwhm_voxels[a] * grid.spacing_mm[a])
}

/// The true bubbles of a frame (`truth`) within `reach` mm of `zone`
/// (those a localisation in the zone can pair with), probe frame.
pub fn truth_near(truth: &[TrueBubble], zone: &Zone, reach: f64) -> Vec<TrueBubble> {
    let near = zone.grown(reach);
    truth.iter().filter(|b| near.contains(&b.probe_mm)).copied().collect()
}

/// What receives each frame's localisations as they come.
pub type OnFrame<'a> = dyn FnMut(u64, &[Found]) -> Result<(), UlmError> + 'a;

/// Localises the bubbles of every selected frame. `on_frame(frame, found)`
/// receives each frame's localisations (to write them out as they come);
/// `progress(done, total)` after each.
pub fn run(
    rec: &Recording,
    truth: Option<&BubbleTruth>,
    params: &LocaliseParams,
    on_frame: &mut OnFrame,
    progress: &dyn Fn(usize, usize),
) -> Result<(Summary, Vec<FrameBubbles>), UlmError> {
    let started = std::time::Instant::now();
    let seq = &rec.sequence;
    require_amplitude_modulation(rec)?;
    if params.every == 0 {
        return Err(UlmError::Input("--every must be at least 1".into()));
    }
    let grid = region_grid(rec, params)?;
    let das = BeamformParams {
        contrast: Contrast::AmplitudeModulation,
        beamformer: params.beamformer,
        envelope_fwhm_mm: params.envelope_fwhm_mm,
        threads: params.threads,
        device: params.device,
        ..BeamformParams::default()
    };
    let plan = BeamformPlan::new(seq, grid, &das)?;
    let mut scratch = plan.scratch();
    let selected = crate::select_frames(rec, params.frames.as_ref(), params.every);
    let (good, bad): (Vec<usize>, Vec<usize>) = selected.iter().partition(|&&i| rec.check(i));
    let skipped: Vec<u64> = bad.iter().map(|&i| rec.frames[i].frame).collect();
    if good.is_empty() {
        return Err(UlmError::Input(format!("no frames to localise: {} selected, {} with bad checksums", selected.len(), skipped.len())));
    }
    let mut volume = |i: usize| -> Result<(Vec<f32>, Vec<f32>), UlmError> {
        let mut raw = vec![0f32; grid.len()];
        plan.beamform(&rec.frame(i)?, &mut scratch, &mut raw)?;
        let mut clean = Vec::new();
        denoise(&raw, &grid, &params.denoise, &mut clean);
        Ok((raw, clean))
    };
    // The PSF from the first frames' isolated bubbles.
    // (Their volumes are kept and localised first, not formed twice.)
    let mut psf_set: Vec<(Vec<f32>, Vec<f32>)> = good.iter().take(params.psf_frames.max(1)).map(|&i| volume(i)).collect::<Result<_, _>>()?;
    let psf = psf_of(&psf_set, &grid, params)?;
    psf_set.reverse();

    let wavelength = seq.wavelength_mm();
    let zone = zone_of(&grid, psf.half);
    let crowding = crowding_mm(&psf, &grid);
    let mut total = Scores::default();
    let mut per_frame = Vec::with_capacity(good.len());
    let mut localisations = 0;
    for (k, &i) in good.iter().enumerate() {
        let frame = rec.frames[i].frame;
        let (raw, clean) = match psf_set.pop() {
            Some(v) => v,
            None => volume(i)?,
        };
        let found = localise(&raw, &clean, &grid, &psf, params.localiser, params.min_ncc);
        localisations += found.len();
        on_frame(frame, &found)?;
        let truth_here = truth
            .map(|t| t.frame(frame))
            .transpose()?
            .map(|all| truth_near(&all, &zone, truth_reach_mm(wavelength, crowding)).iter().map(|b| b.probe_mm).collect::<Vec<_>>());
        let s = truth_here.as_ref().map(|t| {
            let f: Vec<[f64; 3]> = found.iter().map(|f| f.probe_mm).collect();
            score(&f, t, wavelength, &zone, crowding)
        });
        if let Some(s) = &s {
            total.add(s);
        }
        per_frame.push(FrameBubbles { frame, found: found.len(), score: s });
        progress(k + 1, good.len());
    }
    let seconds = started.elapsed().as_secs_f64();
    let scored = truth.is_some();
    let (all, crowded, isolated) = total.figures();
    Ok((
        Summary {
            frames_evaluated: good.len(),
            frames_skipped_bad_checksum: skipped,
            localisations,
            grid_dims: grid.dims,
            grid_origin_mm: grid.origin_mm.0,
            voxel_mm: params.voxel_mm,
            beamformer: params.beamformer.name().to_string(),
            localiser: params.localiser.name().into(),
            psf_samples: psf.samples,
            wavelength_mm: wavelength,
            scores: scored.then_some(all),
            crowded: crowded.filter(|_| scored),
            isolated: isolated.filter(|_| scored),
            crowding_mm: crowding,
            truth_note: (!scored)
                .then(|| format!("no simulator truth ({} not in the run folder, as for a real recording): the scores are left out", crate::truth::BUBBLES_CSV)),
            seconds,
            frames_per_s: good.len() as f64 / seconds.max(1e-9),
        },
        per_frame,
    ))
}
