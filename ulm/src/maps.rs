//! Super-resolution maps from bubble tracks, on a fine grid (the paper:
//! 20 um).
//!
//! Each track is drawn as the polyline through its points, sampled every
//! half voxel; a voxel it passes counts the track once. Density is the
//! number of tracks through a voxel, speed the mean of their mean speeds.
//! The even and odd tracks (by id) are counted apart, the two halves whose
//! Fourier shell correlation measures the resolution (see [`crate::fsc`]);
//! the density is their sum. (Shards are merged before the tracks, from their
//! localisations: a track may cross from one shard's frames to the next.)

use crate::UlmError;
use crate::tracks::Track;
use wire::Grid;

pub struct Maps {
    pub grid: Grid,
    /// Sum of the mean speeds of the tracks through each voxel, mm/s
    /// (empty in [`Maps::halves_only`]).
    pub speed_sum: Vec<f32>,
    /// Density of the even-numbered and the odd-numbered tracks.
    pub halves: [Vec<f32>; 2],
    pub tracks: u64,
    /// The last track (id + 1) that counted each voxel.
    last: Vec<u32>,
}

/// Largest map: four f32 and one u32 array of this many voxels.
const MAX_VOXELS: usize = 150_000_000;

impl Maps {
    /// Empty maps covering `region` at `voxel_mm`.
    pub fn new(region: &Grid, voxel_mm: f64) -> Result<Maps, UlmError> {
        if !(0.001..=1.0).contains(&voxel_mm) {
            return Err(UlmError::Input(format!("--map-voxel-mm {voxel_mm}: give a voxel from 0.001 to 1 mm")));
        }
        let lo = region.origin_mm.0;
        let hi = region.position(region.dims[0] as usize - 1, region.dims[1] as usize - 1, region.dims[2] as usize - 1).0;
        let grid = Grid::spanning(wire::ProbeMm(lo), wire::ProbeMm(hi), voxel_mm);
        if grid.len() > MAX_VOXELS {
            return Err(UlmError::Input(format!(
                "maps of {:?} voxels of {voxel_mm} mm are more than {MAX_VOXELS}: give a smaller --region or a coarser --map-voxel-mm",
                grid.dims
            )));
        }
        let n = grid.len();
        Ok(Maps { grid, speed_sum: vec![0.0; n], halves: [vec![0.0; n], vec![0.0; n]], tracks: 0, last: vec![0; n] })
    }

    /// The even and odd halves only (no speed), for an FSC: three arrays
    /// of the grid instead of four.
    pub fn halves_only(region: &Grid, voxel_mm: f64) -> Result<Maps, UlmError> {
        let mut maps = Maps::new(region, voxel_mm)?;
        maps.speed_sum = Vec::new();
        Ok(maps)
    }

    /// Tracks through each voxel: the two halves' sum.
    pub fn density(&self) -> Vec<f32> {
        self.halves[0].iter().zip(&self.halves[1]).map(|(a, b)| a + b).collect()
    }

    fn voxel(&self, p: &[f64; 3]) -> Option<usize> {
        let mut ijk = [0usize; 3];
        for a in 0..3 {
            let f = ((p[a] - self.grid.origin_mm.0[a]) / self.grid.spacing_mm[a]).round();
            if f < 0.0 || f >= self.grid.dims[a] as f64 {
                return None;
            }
            ijk[a] = f as usize;
        }
        Some(self.grid.index(ijk[0], ijk[1], ijk[2]))
    }

    /// Draws one track.
    pub fn add(&mut self, track: &Track) {
        let id = (track.id as u32).wrapping_add(1).max(1);
        let speed = track.speed_mm_s() as f32;
        let half = (track.id % 2) as usize;
        let step = 0.5 * self.grid.spacing_mm.iter().cloned().fold(f64::MAX, f64::min);
        let mark = |p: [f64; 3], m: &mut Maps| {
            if let Some(v) = m.voxel(&p)
                && m.last[v] != id
            {
                m.last[v] = id;
                if !m.speed_sum.is_empty() {
                    m.speed_sum[v] += speed;
                }
                m.halves[half][v] += 1.0;
            }
        };
        let pts = &track.points;
        mark(pts[0].mm, self);
        for w in pts.windows(2) {
            let (a, b) = (w[0].mm, w[1].mm);
            let len = (0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f64>().sqrt();
            let n = (len / step).ceil().max(1.0) as usize;
            for s in 1..=n {
                let t = s as f64 / n as f64;
                mark([0, 1, 2].map(|k| a[k] + t * (b[k] - a[k])), self);
            }
        }
        self.tracks += 1;
    }

    /// Mean track speed per voxel, mm/s (0 where no track passed).
    pub fn speed(&self) -> Vec<f32> {
        self.speed_sum.iter().zip(&self.density()).map(|(s, d)| if *d > 0.0 { s / d } else { 0.0 }).collect()
    }
}

/// `v` smoothed by a separable Gaussian of `fwhm_mm` (the paper's display
/// smoothing of the density: 40 um).
pub fn gaussian_smooth(v: &[f32], grid: &Grid, fwhm_mm: f64) -> Vec<f32> {
    let dims = grid.dims_usize();
    let strides = [dims[1] * dims[2], dims[2], 1];
    let mut a = v.to_vec();
    for axis in 0..3 {
        let sigma = fwhm_mm / (8.0 * std::f64::consts::LN_2).sqrt() / grid.spacing_mm[axis];
        let r = (3.0 * sigma).ceil() as isize;
        let k: Vec<f32> = (-r..=r).map(|i| (-0.5 * (i as f64 / sigma).powi(2)).exp() as f32).collect();
        let sum: f32 = k.iter().sum();
        let (n, s) = (dims[axis] as isize, strides[axis]);
        let mut b = vec![0f32; a.len()];
        for base in 0..a.len() {
            if (base / s) % dims[axis] != 0 {
                continue;
            }
            for i in 0..n {
                let mut acc = 0f32;
                for (j, w) in k.iter().enumerate() {
                    let at = i + j as isize - r;
                    if at >= 0 && at < n {
                        acc += w * a[base + at as usize * s];
                    }
                }
                b[base + i as usize * s] = acc / sum;
            }
        }
        a = b;
    }
    a
}

/// The mean of `v` over a ball of `diameter_mm` around each voxel, counting
/// only voxels where `mask` is non-zero (the paper's speed display: a 60 um
/// ball, over the voxels tracks passed).
pub fn ball_mean(v: &[f32], mask: &[f32], grid: &Grid, diameter_mm: f64) -> Vec<f32> {
    let [nx, ny, nz] = grid.dims_usize();
    let r = [0, 1, 2].map(|a| (0.5 * diameter_mm / grid.spacing_mm[a]).floor() as isize);
    let mut offsets = Vec::new();
    for i in -r[0]..=r[0] {
        for j in -r[1]..=r[1] {
            for k in -r[2]..=r[2] {
                let d2: f64 = [i, j, k].iter().zip(grid.spacing_mm).map(|(&c, s)| (c as f64 * s).powi(2)).sum();
                if d2 <= (0.5 * diameter_mm).powi(2) + 1e-12 {
                    offsets.push([i, j, k]);
                }
            }
        }
    }
    let mut out = vec![0f32; v.len()];
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let (mut s, mut n) = (0f32, 0);
                for o in &offsets {
                    let (i, j, k) = (x as isize + o[0], y as isize + o[1], z as isize + o[2]);
                    if i < 0 || j < 0 || k < 0 || i >= nx as isize || j >= ny as isize || k >= nz as isize {
                        continue;
                    }
                    let at = (i as usize * ny + j as usize) * nz + k as usize;
                    if mask[at] > 0.0 {
                        s += v[at];
                        n += 1;
                    }
                }
                if n > 0 && mask[(x * ny + y) * nz + z] > 0.0 {
                    out[(x * ny + y) * nz + z] = s / n as f32;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracks::Point;
    use wire::ProbeMm;

    fn track(id: u64, from: [f64; 3], to: [f64; 3], n: usize) -> Track {
        let points = (0..n)
            .map(|k| {
                let t = k as f64 / (n - 1) as f64;
                Point { frame: k as u64, push: k as u64, t_s: k as f64 * 0.01, mm: [0, 1, 2].map(|a| from[a] + t * (to[a] - from[a])), label: None }
            })
            .collect();
        Track { id, points, last_push: n as u64 - 1 }
    }

    #[test]
    fn tracks_are_counted_once_per_voxel() {
        let region = Grid::spanning(ProbeMm([-1.0, -1.0, 26.0]), ProbeMm([1.0, 1.0, 27.0]), 0.1);
        let mut whole = Maps::new(&region, 0.02).unwrap();
        let a = track(0, [-0.5, 0.0, 26.5], [0.5, 0.0, 26.5], 10);
        let b = track(1, [0.0, -0.5, 26.5], [0.0, 0.5, 26.5], 5);
        whole.add(&a);
        whole.add(&b);
        // 1 mm at 20 um: 51 voxels each, the crossing counted by both.
        let density = whole.density();
        let lit = density.iter().filter(|&&d| d > 0.0).count();
        assert_eq!(lit, 51 + 51 - 1);
        assert_eq!(density.iter().cloned().fold(0f32, f32::max), 2.0);
        let speed = whole.speed();
        let at = whole.voxel(&[0.3, 0.0, 26.5]).unwrap();
        assert!((speed[at] as f64 - a.speed_mm_s()).abs() < 1e-3, "{} against {}", speed[at], a.speed_mm_s());
        // Track a (id 0) in the even half, b in the odd one.
        assert_eq!((whole.halves[0].iter().sum::<f32>(), whole.halves[1].iter().sum::<f32>()), (51.0, 51.0));
        // Smoothing keeps the total.
        let s = gaussian_smooth(&density, &whole.grid, 0.04);
        let (t0, t1): (f32, f32) = (density.iter().sum(), s.iter().sum());
        assert!((t0 - t1).abs() < 1e-3 * t0);
        let ball = ball_mean(&speed, &density, &whole.grid, 0.06);
        assert!((ball[at] - speed[at]).abs() < 1e-3);
        // The halves alone are the same halves.
        let mut halves = Maps::halves_only(&region, 0.02).unwrap();
        halves.add(&a);
        halves.add(&b);
        assert!(halves.speed_sum.is_empty());
        assert_eq!((halves.halves, halves.tracks), (whole.halves, whole.tracks));
    }
}
