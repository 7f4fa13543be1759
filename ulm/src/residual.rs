//! The paper's residual-motion evaluation, on a whole recording.
//!
//! Every frame is beamformed (B-mode, linear interpolation) on a fine grid
//! (0.1 mm) around the landmark, and the landmark's position is
//! the weighted centroid of the voxels above half its peak within 1 mm of
//! it (weights: value minus half the peak). The grid follows the landmark:
//! it is centred on the previous frame's centroid, and re-centred when the
//! centroid comes near its faces; when the landmark is lost (its peak
//! below a quarter of the first frame's) it is looked for again in the
//! full view once a second. The displacement is measured from the first
//! frame; motion starts where it first exceeds 0.1 mm (the paper's onset)
//! and the statistics cover the frames from there to the end. The channel
//! data are band-limited to a 0.2 mm envelope first: the full band's is
//! undersampled by 0.1 mm voxels, and its centroid errs by about 20 um. Against the simulator's truth (the landmark's true position
//! in the probe frame, `acquire-frames.csv`) the same statistics are given,
//! and the centroid method's own error (measured minus true displacement).

use crate::UlmError;
use crate::plans::{FullView, ShiftedPlans};
use crate::stats::{ErrorSummary, Summary, errors, summary};
use crate::truth::Truth;
use acquire::recording::Recording;
use beamform::{BeamformParams, Kernel};
use register::{RegisterParams, TranslationTracker};
use serde::Serialize;
use std::ops::Range;
use wire::{Grid, ProbeMm};

/// How the evaluation runs.
#[derive(Debug, Clone)]
pub struct ResidualParams {
    /// Voxel of the fine grid, mm. The paper: 0.1.
    pub voxel_mm: f64,
    /// Half the edge of the fine cube around the landmark, mm.
    pub half_size_mm: f64,
    /// Displacement that marks the motion's onset, mm. The paper: 0.1.
    pub onset_mm: f64,
    /// A frame shows the landmark when its peak is at least this share of
    /// the first frame's,
    pub in_view_fraction: f64,
    /// and its image correlates at least this well with the first frame's
    /// in which it was found
    /// (Pearson, on the fine cube): beyond the probe's footprint the plane
    /// wave's edge still lights the ball, and its image, bright but
    /// smeared and pulled inwards, would otherwise count as in view.
    pub in_view_match: f64,
    /// Frame numbers to evaluate (all: None).
    pub frames: Option<Range<u64>>,
    /// Evaluate every n-th frame.
    pub every: usize,
    /// Beamforming threads (0: every core).
    pub threads: usize,
    /// Length of one scatterer's envelope in depth, mm: the channel data
    /// are band-limited to it (see `beamform::analytic`). The full band's
    /// envelope (about 0.12 mm) is undersampled by 0.1 mm voxels and its
    /// centroid errs by about 20 um; at 0.2 mm the error falls to a few um.
    pub envelope_fwhm_mm: f64,
}

impl Default for ResidualParams {
    fn default() -> Self {
        ResidualParams {
            voxel_mm: 0.1,
            half_size_mm: 1.5,
            onset_mm: 0.1,
            in_view_fraction: LANDMARK_PEAK_FRACTION,
            in_view_match: IN_VIEW_MATCH,
            frames: None,
            every: 1,
            threads: 0,
            envelope_fwhm_mm: 0.2,
        }
    }
}

/// See [`ResidualParams::in_view_fraction`].
pub const LANDMARK_PEAK_FRACTION: f64 = 0.25;

/// See [`ResidualParams::in_view_match`]. Over 70 s at 1e6 bubbles per mL
/// with tracking off (5661 frames; `bench/ulm_trust.py`): the ball within
/// 4.5 mm of the centre matches a median 0.992, beyond it 0.779 (0.938 at
/// the 99th percentile); at 0.95, 1155 of the 1244 frames within count as
/// in view and 12 of the 4417 beyond, all within 5.02 mm (the footprint's
/// edge: 4.8 mm). The motion correction's threshold, the same idea.
pub const IN_VIEW_MATCH: f64 = crate::motion::MIN_CONFIDENCE;
/// The smoothing before the match, FWHM mm (the motion correction's).
const MATCH_SMOOTH_FWHM_MM: f64 = 0.4;

/// Radius around the peak within which the centroid is taken, mm: the
/// 1 mm ball and its point-spread.
const CENTROID_RADIUS_MM: f64 = 1.0;
/// How near the grid's faces the centroid may come before the grid moves, mm.
const EDGE_MARGIN_MM: f64 = 0.5;

/// One evaluated frame.
#[derive(Debug, Clone, Serialize)]
pub struct FrameResult {
    pub frame: u64,
    pub t_s: f64,
    pub in_view: bool,
    /// The landmark's weighted centroid in the probe frame, mm (NaN when
    /// not in view).
    pub centroid_mm: [f64; 3],
    /// From the first frame's centroid, mm.
    pub displacement_mm: [f64; 3],
    /// The truth's displacement over the same frames, mm.
    pub truth_displacement_mm: Option<[f64; 3]>,
    pub stage_moving: Option<bool>,
    /// Peak of the fine volume, relative to the first frame's.
    pub peak_relative: f64,
    /// Pearson correlation of the fine volume with the first frame's.
    pub reference_correlation: f64,
}

/// Mean and SD of the absolute displacement on each axis and of its norm.
#[derive(Debug, Clone, Serialize)]
pub struct Axes<T> {
    pub lateral: Option<T>,
    pub elevational: Option<T>,
    pub axial: Option<T>,
    pub norm: Option<T>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MeasuredAndTrue {
    pub measured: Axes<Summary>,
    pub truth: Axes<Summary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Residual {
    pub frames_in_recording: usize,
    pub frames_evaluated: usize,
    /// Frames whose checksum failed: skipped, never used.
    pub frames_skipped_bad_checksum: Vec<u64>,
    pub frames_out_of_view: usize,
    /// First frame of the motion (displacement over the onset threshold),
    /// and the last frame evaluated: the statistics cover these. With no
    /// onset (the displacement never passed the threshold) they cover every
    /// frame, and `window_note` says so.
    pub onset_frame: Option<u64>,
    pub end_frame: Option<u64>,
    pub window_note: Option<String>,
    /// The centroid's displacement during the motion, mm.
    pub measured_mm: Axes<Summary>,
    /// The truth's over the same frames, mm.
    pub truth_mm: Option<Axes<Summary>>,
    /// Measured minus true displacement, every frame in view, mm.
    pub method_error_mm: Option<Axes<ErrorSummary>>,
    /// With the truth: the same statistics over the frames in which the
    /// stage really moved (the onset rule needs the residual to pass 0.1
    /// mm, which a good tracker may seldom let it do).
    pub while_stage_moves_mm: Option<MeasuredAndTrue>,
    pub truth_note: Option<String>,
    pub voxel_mm: f64,
    pub half_size_mm: f64,
    pub onset_mm: f64,
    pub seconds: f64,
    pub frames_per_s: f64,
    #[serde(skip)]
    pub per_frame: Vec<FrameResult>,
}

/// The landmark's weighted centroid and the volume's peak: the voxels above
/// half the peak within `radius_mm` of the peak voxel, weighted by how far
/// above half the peak they are. None for an empty or flat volume.
pub fn weighted_centroid(volume: &[f32], grid: &Grid, radius_mm: f64) -> Option<(ProbeMm, f32)> {
    let (best, &peak) = volume.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if !(peak > 0.0) {
        return None;
    }
    let [_, ny, nz] = grid.dims_usize();
    let at = grid.position(best / (ny * nz), (best / nz) % ny, best % nz).0;
    let threshold = 0.5 * peak;
    let (mut w, mut c) = (0.0f64, [0.0f64; 3]);
    for (i, &v) in volume.iter().enumerate() {
        if v <= threshold {
            continue;
        }
        let p = grid.position(i / (ny * nz), (i / nz) % ny, i % nz).0;
        if (0..3).map(|a| (p[a] - at[a]).powi(2)).sum::<f64>() > radius_mm * radius_mm {
            continue;
        }
        let weight = (v - threshold) as f64;
        w += weight;
        for a in 0..3 {
            c[a] += weight * p[a];
        }
    }
    (w > 0.0).then(|| (ProbeMm(c.map(|v| v / w)), peak))
}

/// Runs the evaluation; `progress(done, total)` after every frame.
pub fn evaluate(rec: &Recording, truth: Option<&Truth>, params: &ResidualParams, progress: &dyn Fn(usize, usize)) -> Result<Residual, UlmError> {
    if !(0.02..=1.0).contains(&params.voxel_mm) || !(5.0 * params.voxel_mm..=10.0).contains(&params.half_size_mm) || params.every == 0 {
        return Err(UlmError::Input(format!(
            "voxel {} mm (0.02 to 1), half size {} mm (5 voxels to 10 mm), every {}: out of range",
            params.voxel_mm, params.half_size_mm, params.every
        )));
    }
    let started = std::time::Instant::now();
    let seq = &rec.sequence;
    let das = BeamformParams { threads: params.threads, kernel: Kernel::Auto, envelope_fwhm_mm: params.envelope_fwhm_mm, ..BeamformParams::default() };
    let selected = crate::select_frames(rec, params.frames.as_ref(), params.every);
    if selected.is_empty() {
        return Err(UlmError::Input(format!("no frames to evaluate: the recording holds {} frames ({:?} asked)", rec.len(), params.frames)));
    }
    let (good, bad): (Vec<usize>, Vec<usize>) = selected.iter().partition(|&&i| rec.check(i));
    let skipped: Vec<u64> = bad.iter().map(|&i| rec.frames[i].frame).collect();
    let first = *good.first().ok_or_else(|| UlmError::Input(format!("every selected frame ({}) failed its checksum", selected.len())))?;

    // The landmark in the full view of the first good frame.
    let mut view = FullView::new(seq, &das)?;
    let mut centre = view
        .landmark(&rec.frame(first)?)?
        .map(ProbeMm)
        .ok_or_else(|| UlmError::Input("no landmark in the first frame's full view: is there a bright target?".into()))?;

    let n = (2.0 * params.half_size_mm / params.voxel_mm).round() as u32 + 1;
    // The fine cube, centred on the voxel nearest the landmark.
    let cube = Grid::centred(ProbeMm([0.0; 3]), [params.voxel_mm; 3], [n; 3]);
    let mut fine = ShiftedPlans::new(seq, cube, das, 16);
    let mut volume = Vec::new();
    let (mut reference_peak, mut reference_centroid, mut reference_truth) = (None::<f32>, None::<[f64; 3]>, None::<[f64; 3]>);
    let mut found_volume = Vec::new();
    let (mut reference_match, mut reference_scale, mut compressed) = (None::<(TranslationTracker, [f64; 3])>, None::<[f32; 2]>, Vec::new());
    let mut per_frame = Vec::with_capacity(good.len());
    // Once a second of recording, in frames evaluated.
    let search_every = ((seq.volume_rate_hz / params.every as f64).round() as usize).max(1);
    let mut lost_since = 0usize;
    for (k, &i) in good.iter().enumerate() {
        let entry = &rec.frames[i];
        let rf = rec.frame(i)?;
        let mut found = None;
        // The cube the landmark was found in (a later look may find none).
        let mut cube_origin = [0.0; 3];
        for _ in 0..4 {
            let shift = fine.nearest_shift(centre.0);
            let grid = fine.beamform(&rf, shift, &mut volume)?;
            let Some((c, peak)) = weighted_centroid(&volume, &grid, CENTROID_RADIUS_MM) else { break };
            let grid_centre = grid.position(n as usize / 2, n as usize / 2, n as usize / 2).0;
            let off_centre = (0..3).map(|a| (c.0[a] - grid_centre[a]).abs()).fold(0.0, f64::max);
            found = Some((c, peak));
            cube_origin = grid.origin_mm.0;
            found_volume.clone_from(&volume);
            if off_centre <= params.half_size_mm - EDGE_MARGIN_MM {
                break;
            }
            // Near a face: move the grid onto it and look again.
            centre = c;
        }
        let reference = *reference_peak.get_or_insert(found.map_or(0.0, |f| f.1));
        // Against the first frame in which the landmark was found, as the
        // motion correction compares volumes: log-compressed at that
        // frame's median, smoothed (robust to the ball's image changing
        // shape across the aperture, unlike the envelope), and aligned to
        // the part of a voxel the centroids differ by.
        let reference_correlation = match found {
            Some((c, _)) => {
                let scale = *reference_scale.get_or_insert_with(|| crate::motion::compression_scale(&found_volume, None));
                crate::motion::compress(&found_volume, scale, &mut compressed);
                let smoothed = crate::maps::gaussian_smooth(&compressed, &cube, MATCH_SMOOTH_FWHM_MM);
                let in_cube = [0, 1, 2].map(|a| c.0[a] - cube_origin[a]);
                if reference_match.is_none() {
                    let tracker = TranslationTracker::new(&smoothed, cube.dims_usize(), cube.spacing_mm, RegisterParams::default())
                        .map_err(|e| UlmError::Input(format!("the landmark's reference cube: {e}")))?;
                    reference_match = Some((tracker, in_cube));
                }
                let (tracker, reference_in_cube) = reference_match.as_mut().expect("set above");
                let moved = [0, 1, 2].map(|a| in_cube[a] - reference_in_cube[a]);
                tracker.confidence_at(&smoothed, moved).map_err(|e| UlmError::Input(format!("the landmark's match: {e}")))?.0
            }
            None => 0.0,
        };
        let in_view = found.is_some_and(|(_, p)| reference > 0.0 && p as f64 >= params.in_view_fraction * reference as f64)
            && reference_correlation >= params.in_view_match;
        let frame_truth = truth.and_then(|t| t.frames.get(&entry.frame));
        let (centroid, displacement) = match (in_view, found) {
            (true, Some((c, _))) => {
                centre = c;
                lost_since = 0;
                let r = *reference_centroid.get_or_insert(c.0);
                (c.0, [0, 1, 2].map(|a| c.0[a] - r[a]))
            }
            _ => {
                lost_since += 1;
                // Once a second, look for it in the whole view.
                if (lost_since - 1).is_multiple_of(search_every)
                    && let Some(c) = view.landmark(&rf)?.map(ProbeMm)
                {
                    centre = c;
                }
                ([f64::NAN; 3], [f64::NAN; 3])
            }
        };
        let truth_displacement = frame_truth.map(|t| {
            let r = *reference_truth.get_or_insert(t.target_probe_mm);
            [0, 1, 2].map(|a| t.target_probe_mm[a] - r[a])
        });
        per_frame.push(FrameResult {
            frame: entry.frame,
            t_s: frame_truth.map_or(crate::acquisition_time_s(rec, entry), |t| t.t_s),
            in_view,
            centroid_mm: centroid,
            displacement_mm: displacement,
            truth_displacement_mm: truth_displacement,
            stage_moving: frame_truth.map(|t| t.stage_moving),
            peak_relative: found.map_or(0.0, |f| f.1 as f64 / reference.max(1e-30) as f64),
            reference_correlation,
        });
        progress(k + 1, good.len());
    }

    // The motion: from the onset (the first frame past the threshold) to
    // the end of the recording, as the paper's stages moved until the end.
    let norm = |d: &[f64; 3]| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let onset = (0..per_frame.len()).find(|&k| per_frame[k].in_view && norm(&per_frame[k].displacement_mm) > params.onset_mm);
    // Never past it (a tracker that holds the landmark within 0.1 mm): every frame.
    let window: Vec<&FrameResult> = per_frame[onset.unwrap_or(0)..].iter().filter(|f| f.in_view).collect();
    let axes_over = |window: &[&FrameResult], values: &dyn Fn(&FrameResult) -> Option<[f64; 3]>| -> Axes<Summary> {
        let rows: Vec<[f64; 3]> = window.iter().filter_map(|f| values(f)).collect();
        let axis = |a: usize| summary(&rows.iter().map(|d| d[a].abs()).collect::<Vec<_>>());
        Axes { lateral: axis(0), elevational: axis(1), axial: axis(2), norm: summary(&rows.iter().map(norm).collect::<Vec<_>>()) }
    };
    let measured_mm = axes_over(&window, &|f| Some(f.displacement_mm));
    let has_truth = per_frame.iter().any(|f| f.truth_displacement_mm.is_some());
    let truth_mm = has_truth.then(|| axes_over(&window, &|f| f.truth_displacement_mm));
    let stage_moves: Vec<&FrameResult> = per_frame.iter().filter(|f| f.in_view && f.stage_moving == Some(true)).collect();
    let while_stage_moves_mm = has_truth.then(|| MeasuredAndTrue {
        measured: axes_over(&stage_moves, &|f| Some(f.displacement_mm)),
        truth: axes_over(&stage_moves, &|f| f.truth_displacement_mm),
    });
    let method_error_mm = has_truth.then(|| {
        let e: Vec<[f64; 3]> =
            per_frame.iter().filter(|f| f.in_view).filter_map(|f| f.truth_displacement_mm.map(|t| [0, 1, 2].map(|a| f.displacement_mm[a] - t[a]))).collect();
        let axis = |a: usize| errors(&e.iter().map(|d| d[a]).collect::<Vec<_>>());
        Axes { lateral: axis(0), elevational: axis(1), axial: axis(2), norm: errors(&e.iter().map(norm).collect::<Vec<_>>()) }
    });
    let seconds = started.elapsed().as_secs_f64();
    Ok(Residual {
        frames_in_recording: rec.len(),
        frames_evaluated: per_frame.len(),
        frames_skipped_bad_checksum: skipped,
        frames_out_of_view: per_frame.iter().filter(|f| !f.in_view).count(),
        onset_frame: onset.map(|k| per_frame[k].frame),
        end_frame: per_frame.last().map(|f| f.frame),
        window_note: onset
            .is_none()
            .then(|| format!("the displacement never passed {} mm: no onset, the statistics cover every frame in view", params.onset_mm)),
        measured_mm,
        truth_mm,
        method_error_mm,
        while_stage_moves_mm,
        truth_note: (!has_truth).then(|| {
            format!("no simulator truth ({} not in the run folder, as for a real recording): truth and method error are left out", crate::truth::FRAMES_CSV)
        }),
        voxel_mm: params.voxel_mm,
        half_size_mm: params.half_size_mm,
        onset_mm: params.onset_mm,
        seconds,
        frames_per_s: per_frame.len() as f64 / seconds.max(1e-9),
        per_frame,
    })
}

/// Writes `residual.json`, `residual.md`, `residual.csv` and `residual.png` into `out`.
pub fn write(res: &Residual, out: &std::path::Path, title: &str) -> Result<(), UlmError> {
    let fail = |path: &std::path::Path, e: String| UlmError::Write { path: path.display().to_string(), why: e };
    std::fs::create_dir_all(out).map_err(|e| fail(out, e.to_string()))?;
    let json = out.join("residual.json");
    std::fs::write(&json, serde_json::to_string_pretty(res).expect("serialises")).map_err(|e| fail(&json, e.to_string()))?;

    let mut csv = String::from(
        "frame,t_s,in_view,x_mm,y_mm,z_mm,dx_mm,dy_mm,dz_mm,truth_dx_mm,truth_dy_mm,truth_dz_mm,stage_moving,peak_relative,reference_correlation\n",
    );
    for f in &res.per_frame {
        let t = f.truth_displacement_mm.map_or(",,".to_string(), |t| format!("{:.5},{:.5},{:.5}", t[0], t[1], t[2]));
        let c = &f.centroid_mm;
        let d = &f.displacement_mm;
        csv.push_str(&format!(
            "{},{:.6},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{t},{},{:.4},{:.4}\n",
            f.frame,
            f.t_s,
            f.in_view,
            c[0],
            c[1],
            c[2],
            d[0],
            d[1],
            d[2],
            f.stage_moving.map_or(String::new(), |m| m.to_string()),
            f.peak_relative,
            f.reference_correlation
        ));
    }
    let csv_path = out.join("residual.csv");
    std::fs::write(&csv_path, csv).map_err(|e| fail(&csv_path, e.to_string()))?;

    let cell = |s: &Option<Summary>| s.map_or("-".into(), |s| format!("{:.3} +- {:.3}", s.mean, s.sd));
    let err = |s: Option<&Option<ErrorSummary>>| s.and_then(|s| *s).map_or("-".into(), |s| format!("{:.3} ({:+.3})", s.rms, s.bias));
    let mut md = format!(
        "# Residual motion: {title}\n\nLandmark centroid in B-mode at {} mm voxels; displacement from the first frame; motion from frame {} (over {} mm) to frame {}. {} frames evaluated, {} out of view, {} skipped for bad checksums.\n\n| axis | measured, mm (mean +- SD of abs.) | truth, mm | centroid error, mm: RMS (bias) |\n| --- | --- | --- | --- |\n",
        res.voxel_mm,
        res.onset_frame.map_or("-".into(), |f| f.to_string()),
        res.onset_mm,
        res.end_frame.map_or("-".into(), |f| f.to_string()),
        res.frames_evaluated,
        res.frames_out_of_view,
        res.frames_skipped_bad_checksum.len()
    );
    for (name, m, t, e) in [
        ("lateral", &res.measured_mm.lateral, res.truth_mm.as_ref().map(|t| &t.lateral), res.method_error_mm.as_ref().map(|e| &e.lateral)),
        ("elevational", &res.measured_mm.elevational, res.truth_mm.as_ref().map(|t| &t.elevational), res.method_error_mm.as_ref().map(|e| &e.elevational)),
        ("axial", &res.measured_mm.axial, res.truth_mm.as_ref().map(|t| &t.axial), res.method_error_mm.as_ref().map(|e| &e.axial)),
        ("norm", &res.measured_mm.norm, res.truth_mm.as_ref().map(|t| &t.norm), res.method_error_mm.as_ref().map(|e| &e.norm)),
    ] {
        md.push_str(&format!("| {name} | {} | {} | {} |\n", cell(m), t.map_or("-".into(), cell), err(e)));
    }
    if let Some(note) = &res.window_note {
        md.push_str(&format!("\nNote: {note}.\n"));
    }
    if let Some(w) = &res.while_stage_moves_mm {
        md.push_str(&format!(
            "\nWhile the stage really moved ({} frames in view): lateral {} (truth {}), elevational {} (truth {}), axial {} (truth {}) mm.\n",
            w.measured.norm.map_or(0, |s| s.n),
            cell(&w.measured.lateral),
            cell(&w.truth.lateral),
            cell(&w.measured.elevational),
            cell(&w.truth.elevational),
            cell(&w.measured.axial),
            cell(&w.truth.axial)
        ));
    }
    if let Some(note) = &res.truth_note {
        md.push_str(&format!("\n{note}.\n"));
    }
    if !res.frames_skipped_bad_checksum.is_empty() {
        md.push_str(&format!("\nSkipped (checksum failed): {:?}\n", res.frames_skipped_bad_checksum));
    }
    let md_path = out.join("residual.md");
    std::fs::write(&md_path, md).map_err(|e| fail(&md_path, e.to_string()))?;

    let mut series = Vec::new();
    for (a, name) in ["lateral", "elevational", "axial"].iter().enumerate() {
        let pts = res.per_frame.iter().filter(|f| f.in_view).map(|f| (f.t_s, f.displacement_mm[a])).collect();
        series.push(plot::Series { name: format!("{name}, centroid"), points: pts, colour: plot::COLOURS[a], markers: false });
    }
    for (a, name) in ["lateral", "elevational", "axial"].iter().enumerate() {
        let pts: Vec<(f64, f64)> = res.per_frame.iter().filter_map(|f| f.truth_displacement_mm.map(|t| (f.t_s, t[a]))).collect();
        if !pts.is_empty() {
            series.push(plot::Series { name: format!("{name}, truth"), points: pts, colour: plot::lighter(plot::COLOURS[a]), markers: false });
        }
    }
    let png = out.join("residual.png");
    plot::line_plot(&png, &format!("Residual motion: {title}"), "time (s)", "landmark displacement from frame 1 (mm)", &series)
        .map_err(|e| fail(&png, e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weighted_centroid_of_a_blob_is_its_centre() {
        let grid = Grid::centred(ProbeMm([0.3, -0.2, 25.0]), [0.1; 3], [31, 31, 31]);
        for centre in [[0.31, -0.17, 25.04], [0.0, 0.0, 24.6], [0.77, -0.6, 25.3]] {
            let [nx, ny, nz] = grid.dims_usize();
            let mut v = vec![0.02f32; grid.len()];
            for x in 0..nx {
                for y in 0..ny {
                    for z in 0..nz {
                        let p = grid.position(x, y, z).0;
                        let r2: f64 = (0..3).map(|a| (p[a] - centre[a]).powi(2)).sum();
                        v[grid.index(x, y, z)] += (-r2 / (2.0 * 0.25f64.powi(2))).exp() as f32;
                    }
                }
            }
            // A bright speckle far from it is not the landmark.
            v[grid.index(1, 1, 1)] = 0.9;
            let (c, peak) = weighted_centroid(&v, &grid, 1.0).unwrap();
            for a in 0..3 {
                assert!((c.0[a] - centre[a]).abs() < 0.005, "axis {a}: {:?} against {centre:?}", c.0);
            }
            assert!(peak > 0.95);
        }
        assert!(weighted_centroid(&vec![0.0; grid.len()], &grid, 1.0).is_none());
    }
}
