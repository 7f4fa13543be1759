//! The chain from a recording to super-resolution maps: bubbles localised
//! in every contrast volume ([`crate::bubbles`]), linked into tracks
//! ([`crate::tracks`]), drawn into density and speed maps on a fine grid
//! ([`crate::maps`]), and the resolution measured by the Fourier shell
//! correlation of the maps of the even and the odd tracks ([`crate::fsc`]).
//! Tracks are drawn as they close, so memory holds the bubbles in view and
//! the maps, not the recording.
//!
//! Not yet in the chain: motion correction and Lagrangian contrast volumes
//! (frames are used as acquired, in the probe frame; with tracking on the
//! residual motion is tens of um, see [`crate::residual`]).

use crate::UlmError;
use crate::bubbles::{self, Summary};
use crate::fsc::{Fsc, fsc};
use crate::localise::Found;
use crate::maps::Maps;
use crate::tracks::{Track, TrackParams, Tracker};
use crate::truth::BubbleTruth;
use acquire::recording::Recording;
use std::collections::HashMap;

#[derive(Debug, Clone)]
pub struct Params {
    pub localise: bubbles::Params,
    pub tracks: TrackParams,
    /// Voxel of the maps, mm (the paper: 0.02).
    pub map_voxel_mm: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params { localise: bubbles::Params::default(), tracks: TrackParams::default(), map_voxel_mm: 0.02 }
    }
}

pub struct Reconstruction {
    pub localisation: Summary,
    pub tracks_kept: u64,
    pub tracks_dropped: usize,
    /// Share of kept tracks whose every point pairs (within lambda/2) with
    /// one and the same true bubble; None without truth.
    pub tracks_following_one_bubble: Option<f64>,
    pub maps: Maps,
    pub fsc: Fsc,
}

/// Runs the chain; `on_frame` sees each frame's localisations as they come.
pub fn reconstruct(rec: &Recording, truth: Option<&BubbleTruth>, params: &Params, on_frame: &mut dyn FnMut(u64, &[Found]) -> Result<(), UlmError>, progress: &dyn Fn(usize, usize)) -> Result<Reconstruction, UlmError> {
    let grid = bubbles::region_grid(rec, &params.localise)?;
    let mut maps = Maps::new(&grid, params.map_voxel_mm)?;
    let mut tracker = Tracker::new(params.tracks);
    let times: HashMap<u64, f64> = rec.frames.iter().map(|e| (e.frame, e.t_acq_ns as f64 * 1e-9)).collect();
    let half_lambda = 0.5 * rec.sequence.wavelength_mm();
    let (mut pure, mut judged) = (0u64, 0u64);
    let mut judge = |t: &Track| {
        let Some(truth) = truth else { return };
        let ids: Vec<Option<u64>> = t
            .points
            .iter()
            .map(|p| {
                truth.frames.get(&p.frame).and_then(|bs| {
                    bs.iter()
                        .map(|b| (b.id, (0..3).map(|a| (b.probe_mm[a] - p.mm[a]).powi(2)).sum::<f64>().sqrt()))
                        .filter(|(_, d)| *d <= half_lambda)
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .map(|(id, _)| id)
                })
            })
            .collect();
        judged += 1;
        if ids[0].is_some() && ids.iter().all(|i| *i == ids[0]) {
            pure += 1;
        }
    };
    let mut link = |frame: u64, found: &[Found]| -> Result<(), UlmError> {
        on_frame(frame, found)?;
        let pts: Vec<[f64; 3]> = found.iter().map(|f| f.probe_mm).collect();
        tracker.push(frame, times.get(&frame).copied().unwrap_or(0.0), &pts);
        for t in tracker.take_closed() {
            judge(&t);
            maps.add(&t);
        }
        Ok(())
    };
    let (localisation, _) = bubbles::run(rec, truth, &params.localise, &mut link, progress)?;
    let (rest, dropped) = tracker.finish();
    for t in &rest {
        judge(t);
        maps.add(t);
    }
    let fsc = fsc(&maps.halves[0], &maps.halves[1], maps.grid.dims_usize(), params.map_voxel_mm);
    Ok(Reconstruction {
        localisation,
        tracks_kept: maps.tracks,
        tracks_dropped: dropped,
        tracks_following_one_bubble: (truth.is_some() && judged > 0).then(|| pure as f64 / judged as f64),
        maps,
        fsc,
    })
}

/// Writes the maps as NIfTI (density, speed, and their display-smoothed
/// forms), the FSC curve as a PNG, and `report.json`.
pub fn write(r: &Reconstruction, out: &std::path::Path) -> Result<serde_json::Value, UlmError> {
    let fail = |p: &std::path::Path, e: String| UlmError::Write { path: p.display().to_string(), why: e };
    std::fs::create_dir_all(out).map_err(|e| fail(out, e.to_string()))?;
    let g = &r.maps.grid;
    let nifti = |name: &str, data: Vec<f32>| -> Result<(), UlmError> {
        let path = out.join(name);
        let v = formats::Volume { data, dims: g.dims_usize(), spacing_mm: g.spacing_mm, origin_mm: g.origin_mm.0 };
        formats::write_nifti(&path, &v).map_err(|e| fail(&path, e.to_string()))
    };
    let speed = r.maps.speed();
    nifti("density.nii.gz", r.maps.density.clone())?;
    nifti("speed.nii.gz", speed.clone())?;
    nifti("density-smoothed.nii.gz", crate::maps::gaussian_smooth(&r.maps.density, g, 0.04))?;
    nifti("speed-smoothed.nii.gz", crate::maps::ball_mean(&speed, &r.maps.density, g, 0.06))?;
    let curve = plot::Series { name: "FSC, even against odd tracks".into(), points: r.fsc.frequency_per_mm.iter().zip(&r.fsc.fsc).map(|(f, v)| (*f, *v)).collect(), colour: plot::COLOURS[0], markers: false };
    let threshold = plot::Series { name: "half-bit threshold".into(), points: r.fsc.frequency_per_mm.iter().zip(&r.fsc.threshold).map(|(f, v)| (*f, *v)).collect(), colour: plot::COLOURS[1], markers: false };
    let title = match r.fsc.resolution_um {
        Some(res) => format!("Fourier shell correlation: {res:.1} um"),
        None => format!("Fourier shell correlation: no crossing up to Nyquist ({:.0} um)", r.fsc.nyquist_um),
    };
    let png = out.join("fsc.png");
    plot::line_plot(&png, &title, "spatial frequency (1/mm)", "correlation", &[curve, threshold]).map_err(|e| fail(&png, e.to_string()))?;
    let report = serde_json::json!({
        "localisation": r.localisation,
        "tracks_kept": r.tracks_kept,
        "tracks_dropped_short": r.tracks_dropped,
        "tracks_following_one_bubble": r.tracks_following_one_bubble,
        "map_dims": g.dims,
        "map_voxel_mm": g.spacing_mm[0],
        "map_origin_mm": g.origin_mm.0,
        "fsc_resolution_um": r.fsc.resolution_um,
        "fsc_nyquist_um": r.fsc.nyquist_um,
        "fsc": r.fsc,
        "motion_correction": "not yet: frames are used as acquired, in the probe frame",
    });
    let path = out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report).expect("serialises")).map_err(|e| fail(&path, e.to_string()))?;
    Ok(report)
}
