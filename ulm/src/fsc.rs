//! Fourier shell correlation between two maps (the density of the even and
//! of the odd tracks), and the resolution where it falls below the
//! half-bit threshold (van Heel and Schatz 2005).
//!
//! `FSC(r) = Re sum F1 F2* / sqrt(sum |F1|^2 sum |F2|^2)` over the Fourier
//! voxels whose spatial frequency lies in shell r; shells are as wide as
//! the coarsest frequency step of the grid. The half-bit threshold for a
//! shell of n voxels is `(0.2071 + 1.9102 / sqrt(n)) / (1.2071 + 0.9102 /
//! sqrt(n))`. The resolution is 1 / (the frequency of the first crossing),
//! linearly interpolated between shells; none when the curve stays above
//! the threshold up to the grid's Nyquist frequency (then the resolution
//! is at most two voxels). Both maps are tapered to zero at their faces
//! first (a raised cosine over an eighth of each axis): a structure cut by
//! the faces would otherwise add broadband content common to both halves
//! and overstate the resolution.

use rustfft::FftPlanner;
use rustfft::num_complex::Complex;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct Fsc {
    pub frequency_per_mm: Vec<f64>,
    pub fsc: Vec<f64>,
    pub threshold: Vec<f64>,
    pub voxels: Vec<usize>,
    /// 1 / the first crossing's frequency, um: the resolution, as the paper
    /// reports it.
    pub resolution_um: Option<f64>,
    /// 1 / the last crossing's frequency, um. The FSC of straight tubes
    /// swings with the tubes' own spectrum: a first crossing can be a zero
    /// of the phantom, and the curve climb back above the threshold after
    /// it; this is where it leaves for good (the same as the first when it
    /// crosses once).
    pub last_crossing_um: Option<f64>,
    /// Two voxels: the finest resolution the grid can show, um.
    pub nyquist_um: f64,
}

impl Fsc {
    /// The resolution in words, never empty: the first crossing, or, when
    /// the curve stays above the threshold, that the maps are finer than
    /// the grid can show.
    pub fn resolution_text(&self) -> String {
        match self.resolution_um {
            Some(r) if self.last_crossing_um.is_some_and(|l| l < 0.99 * r) => {
                format!("{r:.1} um (first crossing; it crosses again down to {:.1} um)", self.last_crossing_um.unwrap_or(r))
            }
            Some(r) => format!("{r:.1} um"),
            None => format!("finer than the map's Nyquist ({:.0} um): the curve never crosses; a finer map voxel would show more", self.nyquist_um),
        }
    }
}

/// In-place 3-D FFT of a z-fastest volume.
fn fft3(v: &mut [Complex<f64>], [nx, ny, nz]: [usize; 3]) {
    let mut planner = FftPlanner::new();
    let mut line = Vec::new();
    for (axis, n, stride) in [(2, nz, 1), (1, ny, nz), (0, nx, ny * nz)] {
        let fft = planner.plan_fft_forward(n);
        for base in 0..v.len() {
            let coord = match axis {
                2 => base % nz,
                1 => (base / nz) % ny,
                _ => base / (ny * nz),
            };
            if coord != 0 {
                continue;
            }
            line.clear();
            line.extend((0..n).map(|i| v[base + i * stride]));
            fft.process(&mut line);
            for (i, c) in line.iter().enumerate() {
                v[base + i * stride] = *c;
            }
        }
    }
}

/// The FSC of two volumes on the same grid of isotropic `spacing_mm`.
pub fn fsc(a: &[f32], b: &[f32], dims: [usize; 3], spacing_mm: f64) -> Fsc {
    let taper = |n: usize| -> Vec<f64> {
        let w = (n / 8).max(2) as f64;
        (0..n)
            .map(|i| {
                let d = (i as f64 + 0.5).min(n as f64 - i as f64 - 0.5);
                if d >= w { 1.0 } else { 0.5 - 0.5 * (std::f64::consts::PI * d / w).cos() }
            })
            .collect()
    };
    let (tx, ty, tz) = (taper(dims[0]), taper(dims[1]), taper(dims[2]));
    // Both real maps in one complex volume, a + i b, and one FFT: the
    // spectra part again by their symmetry (half the memory and time of
    // two transforms).
    let mut spectrum: Vec<Complex<f64>> = a
        .iter()
        .zip(b)
        .enumerate()
        .map(|(i, (&x, &y))| {
            let (ix, iy, iz) = (i / (dims[1] * dims[2]), (i / dims[2]) % dims[1], i % dims[2]);
            let w = tx[ix] * ty[iy] * tz[iz];
            Complex::new(x as f64 * w, y as f64 * w)
        })
        .collect();
    fft3(&mut spectrum, dims);
    let step = 1.0 / (*dims.iter().min().unwrap() as f64 * spacing_mm);
    let nyquist = 0.5 / spacing_mm;
    let shells = (nyquist / step).floor() as usize + 1;
    let (mut cross, mut pa, mut pb, mut count) = (vec![0f64; shells], vec![0f64; shells], vec![0f64; shells], vec![0usize; shells]);
    let [nx, ny, nz] = dims;
    let signed = |k: usize, n: usize| if k <= n / 2 { k as f64 } else { k as f64 - n as f64 };
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let f = [signed(x, nx) / (nx as f64 * spacing_mm), signed(y, ny) / (ny as f64 * spacing_mm), signed(z, nz) / (nz as f64 * spacing_mm)];
                let r = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
                let s = (r / step).round() as usize;
                if s >= shells {
                    continue;
                }
                // A(k) = (Z(k) + Z(-k)*) / 2, B(k) = (Z(k) - Z(-k)*) / 2i.
                let (zk, zm) = (spectrum[(x * ny + y) * nz + z], spectrum[(((nx - x) % nx) * ny + (ny - y) % ny) * nz + (nz - z) % nz].conj());
                let (fa, fb) = ((zk + zm) * 0.5, (zk - zm) * Complex::new(0.0, -0.5));
                cross[s] += (fa * fb.conj()).re;
                pa[s] += fa.norm_sqr();
                pb[s] += fb.norm_sqr();
                count[s] += 1;
            }
        }
    }
    let fsc: Vec<f64> = (0..shells).map(|s| if pa[s] > 0.0 && pb[s] > 0.0 { cross[s] / (pa[s] * pb[s]).sqrt() } else { 0.0 }).collect();
    let threshold: Vec<f64> = count
        .iter()
        .map(|&n| {
            let q = (n.max(1) as f64).sqrt();
            (0.2071 + 1.9102 / q) / (1.2071 + 0.9102 / q)
        })
        .collect();
    let frequency_per_mm: Vec<f64> = (0..shells).map(|s| s as f64 * step).collect();
    let (resolution_um, last_crossing_um) = crossings(&frequency_per_mm, &fsc, &threshold);
    Fsc { frequency_per_mm, fsc, threshold, voxels: count, resolution_um, last_crossing_um, nyquist_um: 2e3 * spacing_mm }
}

/// The first and the last downward crossing of the threshold, as 1 / the
/// frequency, um (linearly between shells). The search starts at the first
/// shell (the zero-frequency shell is one voxel, whose threshold is 1);
/// below the threshold there already, the halves share nothing finer than
/// the map itself. A curve that is above the threshold at Nyquist has not
/// left it: no last crossing.
fn crossings(frequency_per_mm: &[f64], fsc: &[f64], threshold: &[f64]) -> (Option<f64>, Option<f64>) {
    let shells = fsc.len();
    let mut found = Vec::new();
    for s in 1..shells {
        if fsc[s] < threshold[s] && (s == 1 || fsc[s - 1] >= threshold[s - 1]) {
            let f = if s == 1 {
                frequency_per_mm[1]
            } else {
                // Between shell s - 1 (above) and s (below).
                let (d0, d1) = (fsc[s - 1] - threshold[s - 1], fsc[s] - threshold[s]);
                frequency_per_mm[s - 1] + (d0 / (d0 - d1)).clamp(0.0, 1.0) * (frequency_per_mm[s] - frequency_per_mm[s - 1])
            };
            found.push(1e3 / f);
        }
    }
    let ends_above = shells > 1 && fsc[shells - 1] >= threshold[shells - 1];
    (found.first().copied(), if ends_above { None } else { found.last().copied() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points blurred by a Gaussian of `sigma` voxels, with independent noise.
    fn blurred_points(dims: [usize; 3], sigma: f64, seed: u32, noise: f32) -> Vec<f32> {
        let [nx, ny, nz] = dims;
        let mut v = vec![0f32; nx * ny * nz];
        let mut x = 99u32;
        let rnd = |s: &mut u32| {
            *s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            (*s >> 8) as f64 / (1u32 << 24) as f64
        };
        let points: Vec<[f64; 3]> = (0..60).map(|_| [rnd(&mut x) * nx as f64, rnd(&mut x) * ny as f64, rnd(&mut x) * nz as f64]).collect();
        // Independent noise per seed (splitmix64: nearby seeds of a plain
        // LCG give correlated sequences, which the FSC would see).
        let mut rng = wire::rng::SplitMix64::new(seed as u64);
        let mut noise_sample = move || rng.uniform();
        for i in 0..nx {
            for j in 0..ny {
                for k in 0..nz {
                    let mut s = 0.0;
                    for p in &points {
                        let d2 = (i as f64 - p[0]).powi(2) + (j as f64 - p[1]).powi(2) + (k as f64 - p[2]).powi(2);
                        s += (-0.5 * d2 / (sigma * sigma)).exp();
                    }
                    v[(i * ny + j) * nz + k] = s as f32 + noise * (noise_sample() as f32 - 0.5);
                }
            }
        }
        v
    }

    #[test]
    fn the_same_structure_correlates_until_its_blur_and_noise_meet() {
        let dims = [32, 32, 32];
        // Identical halves: correlated to Nyquist, no crossing.
        let a = blurred_points(dims, 1.0, 1, 0.0);
        let same = fsc(&a, &a, dims, 0.02);
        assert!(same.resolution_um.is_none() && (same.fsc[5] - 1.0).abs() < 1e-9);
        assert_eq!(same.nyquist_um, 40.0);
        assert_eq!(same.resolution_text(), "finer than the map's Nyquist (40 um): the curve never crosses; a finer map voxel would show more");
        // Two noisy halves of a structure blurred by 2 voxels: they part
        // where the blur has taken the signal below the noise, coarser than
        // a structure blurred by 1 voxel.
        let sharp = fsc(&blurred_points(dims, 1.0, 2, 0.3), &blurred_points(dims, 1.0, 3, 0.3), dims, 0.02);
        let soft = fsc(&blurred_points(dims, 2.0, 2, 0.3), &blurred_points(dims, 2.0, 3, 0.3), dims, 0.02);
        let (r1, r2) = (sharp.resolution_um.unwrap(), soft.resolution_um.unwrap());
        assert!(r2 > 1.3 * r1 && r1 > 40.0, "blur 1: {r1} um, blur 2: {r2} um");
        assert!(sharp.last_crossing_um.is_some_and(|l| l <= r1), "the last crossing is at or past the first");
        assert!(sharp.resolution_text().starts_with(&format!("{r1:.1} um")), "{}", sharp.resolution_text());
        // Unrelated halves: no finer than the map (32 voxels of 20 um).
        // (Its mirror image: other points, the same statistics.)
        let mirrored: Vec<f32> = a.iter().rev().cloned().collect();
        let apart = fsc(&a, &mirrored, dims, 0.02).resolution_um.unwrap();
        assert!(apart > 150.0 && apart <= 640.0, "{apart} um");
    }

    #[test]
    fn a_curve_that_swings_gives_its_first_crossing_and_where_it_leaves_for_good() {
        let frequency: Vec<f64> = (0..9).map(|s| s as f64).collect();
        let threshold = vec![0.5; 9];
        // Above, below at shell 3, above again, below from shell 7 on.
        let swings = [1.0, 0.9, 0.7, 0.3, 0.6, 0.8, 0.6, 0.2, 0.1];
        let (first, last) = crossings(&frequency, &swings, &threshold);
        // 0.7 -> 0.3 between shells 2 and 3: at 2.5 per mm; 0.6 -> 0.2 between 6 and 7: at 6.25.
        assert!((first.unwrap() - 400.0).abs() < 1e-9 && (last.unwrap() - 160.0).abs() < 1e-9, "{first:?} {last:?}");
        let c = Fsc {
            frequency_per_mm: frequency.clone(),
            fsc: swings.to_vec(),
            threshold: threshold.clone(),
            voxels: vec![100; 9],
            resolution_um: first,
            last_crossing_um: last,
            nyquist_um: 40.0,
        };
        assert_eq!(c.resolution_text(), "400.0 um (first crossing; it crosses again down to 160.0 um)");
        // Back above at Nyquist: it never left for good.
        let (first, last) = crossings(&frequency, &[1.0, 0.9, 0.7, 0.3, 0.6, 0.8, 0.6, 0.2, 0.6], &threshold);
        assert!(first.is_some() && last.is_none());
        // Never below: no crossing at all.
        assert_eq!(crossings(&frequency, &[1.0; 9], &threshold), (None, None));
    }

    #[test]
    fn both_halves_come_apart_from_one_transform_on_any_grid() {
        // Odd and even sizes: each frequency meets its mirror in the
        // unpacking. A half and itself correlate to 1, with its negative
        // to -1, and the order of the halves does not matter.
        let dims = [9, 10, 7];
        let n = dims.iter().product::<usize>();
        let a: Vec<f32> = (0..n).map(|i| ((i * 7919) % 101) as f32 / 101.0).collect();
        let b: Vec<f32> = (0..n).map(|i| ((i * 104729) % 97) as f32 / 97.0).collect();
        let negative: Vec<f32> = a.iter().map(|v| -v).collect();
        for s in 1..4 {
            assert!((fsc(&a, &a, dims, 0.02).fsc[s] - 1.0).abs() < 1e-9);
            assert!((fsc(&a, &negative, dims, 0.02).fsc[s] + 1.0).abs() < 1e-9);
            assert!((fsc(&a, &b, dims, 0.02).fsc[s] - fsc(&b, &a, dims, 0.02).fsc[s]).abs() < 1e-9);
        }
    }
}
