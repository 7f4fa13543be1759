//! Finding the landmark in a first, larger volume.
//!
//! The landmark is the brightest compact object: the volume is smoothed over
//! 3 x 3 x 3 voxels (so a single bright speckle cannot win), the maximum is
//! taken, and its position refined by the intensity-weighted centroid of the
//! voxels above half the peak around it. A peak that does not stand well
//! clear of the median is refused rather than tracked.

use crate::error::BeamformError;
use wire::{Grid, ProbeMm};

/// How far above the median envelope the landmark must stand.
pub const MIN_CONTRAST_DB: f64 = 20.0;

/// Where the landmark is, and how clearly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    pub centre: ProbeMm,
    pub contrast_db: f64,
}

pub fn find_landmark(volume: &[f32], grid: &Grid) -> Result<Landmark, BeamformError> {
    let [nx, ny, nz] = grid.dims_usize();
    let at = |x: usize, y: usize, z: usize| volume[grid.index(x, y, z)];
    let mut best = (f32::MIN, [0usize; 3]);
    for x in 1..nx.saturating_sub(1) {
        for y in 1..ny.saturating_sub(1) {
            for z in 1..nz.saturating_sub(1) {
                let mut s = 0.0;
                for i in x - 1..=x + 1 {
                    for j in y - 1..=y + 1 {
                        for k in z - 1..=z + 1 {
                            s += at(i, j, k);
                        }
                    }
                }
                if s > best.0 {
                    best = (s, [x, y, z]);
                }
            }
        }
    }
    let mut sorted: Vec<f32> = volume.to_vec();
    let mid = sorted.len() / 2;
    let median = *sorted.select_nth_unstable_by(mid, f32::total_cmp).1;
    let [bx, by, bz] = best.1;
    let peak = at(bx, by, bz);
    let contrast_db = 20.0 * (best.0 as f64 / 27.0 / median.max(1e-30) as f64).log10();
    if !(contrast_db >= MIN_CONTRAST_DB) {
        return Err(BeamformError::NoLandmark { contrast_db, needed_db: MIN_CONTRAST_DB });
    }
    // Centroid of the voxels above half the peak within 1.5 mm.
    let reach = [0, 1, 2].map(|a| (1.5 / grid.spacing_mm[a]).ceil() as usize);
    let (mut w, mut c) = (0.0, [0.0; 3]);
    for x in bx.saturating_sub(reach[0])..(bx + reach[0] + 1).min(nx) {
        for y in by.saturating_sub(reach[1])..(by + reach[1] + 1).min(ny) {
            for z in bz.saturating_sub(reach[2])..(bz + reach[2] + 1).min(nz) {
                let v = at(x, y, z);
                if v >= 0.5 * peak {
                    let p = grid.position(x, y, z).0;
                    w += v as f64;
                    for a in 0..3 {
                        c[a] += v as f64 * p[a];
                    }
                }
            }
        }
    }
    Ok(Landmark { centre: ProbeMm(c.map(|v| v / w)), contrast_db })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bright_blob_is_found_at_its_centroid_and_flat_noise_is_refused() {
        let grid = Grid::centred(ProbeMm([0.0, 0.0, 20.0]), [0.4; 3], [21, 21, 21]);
        let centre = [0.3, -0.5, 21.1];
        let mut v = vec![0.01f32; grid.len()];
        for x in 0..21 {
            for y in 0..21 {
                for z in 0..21 {
                    let p = grid.position(x, y, z).0;
                    let d2: f64 = (0..3).map(|a| (p[a] - centre[a]).powi(2)).sum();
                    v[grid.index(x, y, z)] += (-d2 / (2.0 * 0.3f64.powi(2))).exp() as f32;
                }
            }
        }
        let l = find_landmark(&v, &grid).unwrap();
        for a in 0..3 {
            assert!((l.centre.0[a] - centre[a]).abs() < 0.1, "axis {a}: {:?}", l.centre);
        }
        assert!(l.contrast_db > 25.0, "{}", l.contrast_db);
        let flat: Vec<f32> = (0..grid.len()).map(|i| 1.0 + ((i * 7919) % 13) as f32 * 0.01).collect();
        assert!(matches!(find_landmark(&flat, &grid), Err(BeamformError::NoLandmark { .. })));
    }
}
