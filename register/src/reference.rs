//! The slow, obvious registration that the fast path is tested against.
//!
//! Exhaustive search of the mean squared difference (SSD per valid voxel)
//! between the reference and the moving volume resampled at `x + p`: first
//! every whole-voxel shift in a window, then successively finer grids
//! (3 points per axis, step halving from 0.5 voxel each round) around the
//! best point, with
//! the per-voxel trilinear sampler. It uses the same template (the reference
//! interior) and the same rule for which voxels count (sample point inside
//! the moving volume) as [`crate::TranslationTracker`], but none of its code
//! paths, so agreement between the two means something.
//!
//! It costs thousands of full-volume evaluations; use small volumes.

use crate::RegisterError;
use crate::shift::{index, sample_trilinear};

/// Where the brute-force search looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchWindow {
    /// Whole-voxel shifts in `[-radius, radius]` on every axis are tried.
    /// Example: `3`.
    pub radius_voxels: u32,
    /// The fine grid is refined until its step is at most this, voxels.
    /// Example: `0.005`.
    pub final_step_voxels: f64,
    /// Shifts whose valid overlap is below this fraction of the template are
    /// skipped. Example: `0.3`.
    pub min_overlap_fraction: f64,
}

impl Default for SearchWindow {
    fn default() -> Self {
        SearchWindow { radius_voxels: 3, final_step_voxels: 0.005, min_overlap_fraction: 0.3 }
    }
}

/// Mean squared difference `moving(x + p) - reference(x)` over the template
/// voxels whose sample point is inside `moving`, and how many there were;
/// `None` if there were none.
pub fn mean_ssd(reference: &[f32], moving: &[f32], dims: [usize; 3], p_voxels: [f64; 3]) -> Option<(f64, usize)> {
    let mut sum = 0.0;
    let mut count = 0;
    for ix in 1..dims[0] - 1 {
        for iy in 1..dims[1] - 1 {
            for iz in 1..dims[2] - 1 {
                let pos = [ix as f64 + p_voxels[0], iy as f64 + p_voxels[1], iz as f64 + p_voxels[2]];
                if let Some(v) = sample_trilinear(moving, dims, pos) {
                    let r = v - reference[index(dims, ix, iy, iz)] as f64;
                    sum += r * r;
                    count += 1;
                }
            }
        }
    }
    (count > 0).then(|| (sum / count as f64, count))
}

/// The displacement (mm) minimising the mean SSD, found by brute force:
/// `moving(x) ~ reference(x - d)`.
///
/// # Errors
/// [`RegisterError::DimsMismatch`] or [`RegisterError::TooSmall`] as for
/// [`crate::TranslationTracker::new`]; [`RegisterError::InvalidParams`] for a
/// non-positive final step; [`RegisterError::NoOverlap`] when no shift in the
/// window has enough overlap.
pub fn brute_force_ssd(reference: &[f32], moving: &[f32], dims: [usize; 3], spacing_mm: [f64; 3], window: SearchWindow) -> Result<[f64; 3], RegisterError> {
    crate::check_volume(reference, dims)?;
    crate::check_volume(moving, dims)?;
    crate::check_spacing(spacing_mm)?;
    let positive = window.final_step_voxels > 0.0; // false for NaN too
    if !positive {
        return Err(RegisterError::InvalidParams { reason: "final_step_voxels must be positive" });
    }
    let template: usize = dims.iter().map(|n| n - 2).product();
    let min_count = window.min_overlap_fraction * template as f64;
    let score = |p: [f64; 3]| match mean_ssd(reference, moving, dims, p) {
        Some((ssd, count)) if count as f64 >= min_count => ssd,
        _ => f64::INFINITY,
    };

    let r = window.radius_voxels as i64;
    let mut best = ([0.0; 3], f64::INFINITY);
    for sx in -r..=r {
        for sy in -r..=r {
            for sz in -r..=r {
                let p = [sx as f64, sy as f64, sz as f64];
                let s = score(p);
                if s < best.1 {
                    best = (p, s);
                }
            }
        }
    }
    if !best.1.is_finite() {
        return Err(RegisterError::NoOverlap);
    }

    let mut step = 0.5;
    loop {
        let centre = best.0;
        for i in -1..=1 {
            for j in -1..=1 {
                for k in -1..=1 {
                    let p = [centre[0] + i as f64 * step, centre[1] + j as f64 * step, centre[2] + k as f64 * step];
                    let s = score(p);
                    if s < best.1 {
                        best = (p, s);
                    }
                }
            }
        }
        if step <= window.final_step_voxels {
            break;
        }
        step *= 0.5;
    }
    Ok([best.0[0] * spacing_mm[0], best.0[1] * spacing_mm[1], best.0[2] * spacing_mm[2]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth;

    #[test]
    fn finds_a_whole_voxel_shift_exactly() {
        let dims = [14, 12, 13];
        let sp = [0.4, 0.5, 0.3];
        let scene = synth::band_limited_speckle(8, dims, sp, 2.0);
        let r = scene.render(dims, sp, [0.0; 3]);
        let m = scene.render(dims, sp, [0.8, -0.5, 0.3]);
        let window = SearchWindow { radius_voxels: 2, final_step_voxels: 0.1, min_overlap_fraction: 0.3 };
        let d = brute_force_ssd(&r, &m, dims, sp, window).unwrap();
        let want = [0.8, -0.5, 0.3];
        for a in 0..3 {
            assert!((d[a] - want[a]).abs() < 1e-9, "{d:?}");
        }
        assert!(mean_ssd(&r, &m, dims, [2.0, -1.0, 1.0]).unwrap().0 < 1e-10);
    }
}
