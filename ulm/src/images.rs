//! A reconstruction's volumes as files: NIfTI with the true spacing and
//! origin (for 3D Slicer, nibabel), and maximum-intensity projections as
//! PNG: X-Z (lateral across, depth down) and Y-Z (elevational across).
//! B-mode and power Doppler in dB (20 dB shown), density on a square-root
//! scale (a few tracks stay visible beside many).

use crate::UlmError;
use crate::fsc::Fsc;
use crate::maps::{Maps, ball_mean, gaussian_smooth};
use std::path::Path;
use wire::Grid;

/// The maximum along `axis` (0: x, 1: y) of a z-fastest volume, as an image
/// with depth down: (values row after row, width, height).
pub fn mip(v: &[f32], [nx, ny, nz]: [usize; 3], axis: usize) -> (Vec<f32>, usize, usize) {
    let across = if axis == 0 { ny } else { nx };
    let mut img = vec![f32::MIN; across * nz];
    for x in 0..nx {
        for y in 0..ny {
            let col = if axis == 0 { y } else { x };
            for z in 0..nz {
                let p = &mut img[z * across + col];
                *p = p.max(v[(x * ny + y) * nz + z]);
            }
        }
    }
    (img, across, nz)
}

/// The largest value of `v` (0 when none is above).
pub fn peak(v: &[f32]) -> f32 {
    v.iter().cloned().fold(0f32, f32::max)
}

/// Grey levels of `v` in dB below `top`, `range_db` shown.
pub fn levels_db(v: &[f32], top: f32, range_db: f64) -> Vec<u8> {
    v.iter()
        .map(|&x| {
            if !(top > 0.0) || !(x > 0.0) {
                return 0;
            }
            let db = 20.0 * (x as f64 / top as f64).log10();
            (255.0 * (1.0 + db / range_db).clamp(0.0, 1.0)).round() as u8
        })
        .collect()
}

/// Grey levels of the square root of `v` over that of `top`.
pub fn levels_sqrt(v: &[f32], top: f32) -> Vec<u8> {
    v.iter().map(|&x| if top > 0.0 { (255.0 * (x.max(0.0) / top).sqrt().min(1.0)).round() as u8 } else { 0 }).collect()
}

/// The X-Z and Y-Z projections of a volume as two panels.
pub fn projections(v: &[f32], grid: &Grid, what: &str, levels: &dyn Fn(&[f32]) -> Vec<u8>) -> Vec<plot::Panel> {
    let dims = grid.dims_usize();
    [(1, "X-Z"), (0, "Y-Z")]
        .into_iter()
        .map(|(axis, plane)| {
            let (img, width, height) = mip(v, dims, axis);
            plot::Panel {
                caption: format!(
                    "{what}, {plane} ({:.1} x {:.1} mm)",
                    width as f64 * grid.spacing_mm[if axis == 0 { 1 } else { 0 }],
                    height as f64 * grid.spacing_mm[2]
                ),
                width,
                height,
                levels: levels(&img),
            }
        })
        .collect()
}

fn write_fail(p: &Path, e: impl ToString) -> UlmError {
    UlmError::Write { path: p.display().to_string(), why: e.to_string() }
}

fn nifti(out: &Path, name: &str, grid: &Grid, data: Vec<f32>) -> Result<String, UlmError> {
    let path = out.join(name);
    let v = formats::Volume { data, dims: grid.dims_usize(), spacing_mm: grid.spacing_mm, origin_mm: grid.origin_mm.0 };
    formats::write_nifti(&path, &v).map_err(|e| write_fail(&path, e))?;
    Ok(name.into())
}

fn png(out: &Path, name: &str, title: &str, panels: &[plot::Panel]) -> Result<String, UlmError> {
    let path = out.join(name);
    plot::image_panels(&path, title, panels).map_err(|e| write_fail(&path, e))?;
    Ok(name.into())
}

/// Writes the maps, the temporal averages and their projections; returns
/// the files' names.
pub fn write_maps(out: &Path, maps: &Maps, mean_bmode: &[f32], region: &Grid, power_doppler: &[f32]) -> Result<Vec<String>, UlmError> {
    let g = &maps.grid;
    let speed = maps.speed();
    let density = maps.density();
    let smoothed = gaussian_smooth(&density, g, 0.04);
    let mut files = vec![
        nifti(out, "density.nii.gz", g, density.clone())?,
        nifti(out, "speed.nii.gz", g, speed.clone())?,
        nifti(out, "density-smoothed.nii.gz", g, smoothed.clone())?,
        nifti(out, "speed-smoothed.nii.gz", g, ball_mean(&speed, &density, g, 0.06))?,
        nifti(out, "mean-bmode.nii.gz", region, mean_bmode.to_vec())?,
        nifti(out, "power-doppler.nii.gz", region, power_doppler.to_vec())?,
    ];
    files.push(png(
        out,
        "density-mip.png",
        &format!("Track density ({} tracks, 40 um smoothing, square root)", maps.tracks),
        &projections(&smoothed, g, "density", &|v| levels_sqrt(v, peak(v))),
    )?);
    files.push(png(
        out,
        "bmode-mip.png",
        "Mean B-mode, maximum intensity (20 dB)",
        &projections(mean_bmode, region, "B-mode", &|v| levels_db(v, peak(v), 20.0)),
    )?);
    files.push(png(
        out,
        "power-doppler-mip.png",
        "Power Doppler (AM), maximum intensity (20 dB)",
        &projections(power_doppler, region, "power", &|v| levels_db(v, peak(v), 20.0)),
    )?);
    Ok(files)
}

/// `fsc.png`: the curve, its threshold, and the true tracks' curve when
/// there is one.
pub fn write_fsc(out: &Path, f: &Fsc, of_true_tracks: Option<&Fsc>) -> Result<String, UlmError> {
    let series = |name: &str, x: &[f64], y: &[f64], colour| plot::Series {
        name: name.into(),
        points: x.iter().zip(y).map(|(x, v)| (*x, *v)).collect(),
        colour,
        markers: false,
    };
    let mut curves = vec![
        series("FSC, even against odd tracks", &f.frequency_per_mm, &f.fsc, plot::COLOURS[0]),
        series("half-bit threshold", &f.frequency_per_mm, &f.threshold, plot::COLOURS[1]),
    ];
    if let Some(t) = of_true_tracks {
        curves.push(series("FSC of the true bubbles' tracks", &t.frequency_per_mm, &t.fsc, plot::COLOURS[2]));
    }
    let crossing = |f: &Fsc| f.resolution_um.map_or(format!("no crossing up to Nyquist ({:.0} um)", f.nyquist_um), |r| format!("{r:.1} um"));
    let title = match of_true_tracks {
        Some(t) => format!("Fourier shell correlation: {} (true tracks: {})", crossing(f), crossing(t)),
        None => format!("Fourier shell correlation: {}", crossing(f)),
    };
    let path = out.join("fsc.png");
    plot::line_plot(&path, &title, "spatial frequency (1/mm)", "correlation", &curves).map_err(|e| write_fail(&path, e))?;
    Ok("fsc.png".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    // Indices written out as (x * ny + y) * nz + z, zeros included.
    #[allow(clippy::erasing_op, clippy::identity_op)]
    fn projections_keep_the_brightest_voxel_of_each_ray_with_depth_down() {
        let dims = [3, 2, 4];
        let mut v = vec![0f32; 24];
        v[(2 * 2 + 1) * 4 + 3] = 5.0; // x 2, y 1, z 3
        v[(0 * 2) * 4 + 1] = 2.0; // x 0, y 0, z 1
        let (xz, w, h) = mip(&v, dims, 1);
        assert_eq!((w, h), (3, 4));
        assert_eq!(xz[3 * 3 + 2], 5.0);
        assert_eq!(xz[1 * 3], 2.0);
        let (yz, w, _) = mip(&v, dims, 0);
        assert_eq!(w, 2);
        assert_eq!(yz[3 * 2 + 1], 5.0);
        let l = levels_db(&[1.0, 0.1, 0.01, 0.0], 1.0, 20.0);
        assert_eq!(l, vec![255, 0, 0, 0]);
        // -10 dB: half way; against a brighter top, darker.
        assert!((127..=128).contains(&levels_db(&[1.0, 0.316_227_77], 1.0, 20.0)[1]));
        assert_eq!(levels_db(&[1.0], 10.0, 20.0), vec![0]);
        assert_eq!(levels_sqrt(&[0.25, 1.0, 4.0], 1.0), vec![128, 255, 255]);
    }
}
