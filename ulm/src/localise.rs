//! From contrast volumes to bubble positions.
//!
//! - [`denoise`]: voxels below the noise floor or below `local_factor`
//!   times their neighbourhood's mean are zeroed: what is left are
//!   candidate bubbles. The floor is `noise_peak_factor` times the median
//!   height of the volume's local maxima: nearly all of those are noise
//!   (bubbles are a few among thousands), so the median is the noise's
//!   typical peak whatever the number of bubbles. (A median-and-MAD floor
//!   fails on CoV volumes, which are zero over most voxels.)
//! - [`estimate_psf`]: the point-spread function, averaged from the
//!   brightest isolated single-bubble images of each volume (a maximum with
//!   nothing above a tenth of it within 1 mm), each normalised to its peak.
//! - [`localise`]: each remaining local maximum is scored by the normalised
//!   cross-correlation (NCC) of the volume with the PSF around it; those
//!   over `min_ncc` (the paper: 0.5) are placed by one of two localisers:
//!   the paper's 5x cubic interpolation of the NCC around its peak
//!   ([`Localiser::NccCubic`]), or a Gaussian (a quadratic in the log,
//!   cross terms included) fitted to the 27 voxels around the volume's peak
//!   ([`Localiser::Gaussian`]).

use wire::Grid;

/// How candidates are found.
#[derive(Debug, Clone, Copy)]
pub struct Denoise {
    /// Noise floor: this times the median height of the local maxima.
    pub noise_peak_factor: f32,
    /// A voxel must exceed this times the mean of the cube of `window`
    /// voxels around it.
    pub local_factor: f32,
    pub window: usize,
}

impl Default for Denoise {
    fn default() -> Self {
        Denoise { noise_peak_factor: 8.0, local_factor: 2.0, window: 15 }
    }
}

/// Zeroes what is not a candidate bubble (see the module); returns the floor.
pub fn denoise(volume: &[f32], grid: &Grid, d: &Denoise, out: &mut Vec<f32>) -> f32 {
    let dims = grid.dims_usize();
    let [_, ny, nz] = dims;
    let mut peaks: Vec<f32> = maxima(volume, dims, 1).iter().map(|p| volume[(p[0] * ny + p[1]) * nz + p[2]]).collect();
    let floor = if peaks.is_empty() {
        f32::MAX
    } else {
        let mid = peaks.len() / 2;
        d.noise_peak_factor * *peaks.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let local = box_mean(volume, dims, d.window);
    out.clear();
    out.extend(volume.iter().zip(&local).map(|(&v, &m)| if v > floor && v > d.local_factor * m { v } else { 0.0 }));
    floor
}

/// Mean over a cube of `w` voxels (odd) around each voxel, clipped at the
/// edges; three separable running sums.
fn box_mean(v: &[f32], [nx, ny, nz]: [usize; 3], w: usize) -> Vec<f32> {
    let h = (w / 2) as isize;
    let mut a = v.to_vec();
    let mut b = vec![0f32; v.len()];
    let strides = [ny * nz, nz, 1];
    let dims = [nx, ny, nz];
    for axis in 0..3 {
        let (n, s) = (dims[axis] as isize, strides[axis]);
        for base in 0..v.len() {
            // Each line once, from its first voxel.
            if (base / s) % dims[axis] != 0 {
                continue;
            }
            let mut prefix = vec![0f64; n as usize + 1];
            for i in 0..n as usize {
                prefix[i + 1] = prefix[i] + a[base + i * s] as f64;
            }
            for i in 0..n {
                let (lo, hi) = ((i - h).max(0) as usize, ((i + h + 1).min(n)) as usize);
                b[base + i as usize * s] = ((prefix[hi] - prefix[lo]) / (hi - lo) as f64) as f32;
            }
        }
        std::mem::swap(&mut a, &mut b);
    }
    a
}

/// The point-spread function: a cube of `2 half + 1` voxels a side, zero
/// mean and unit norm (for NCC), and how many bubble images made it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Psf {
    pub half: usize,
    pub data: Vec<f32>,
    pub samples: usize,
    /// Where the averaged bubble peaks from the cube's centre, voxels:
    /// crops aligned on whole voxels centre it only to within half a voxel,
    /// and an NCC peak is off by the same amount.
    pub centre_offset_voxels: [f64; 3],
    /// Full width at half maximum along each axis, voxels: two maxima
    /// closer than this are one bubble (or two that cannot be told apart).
    pub fwhm_voxels: [f64; 3],
}

/// Local maxima of `v` (each above zero and at least its 26 neighbours),
/// at least `margin` voxels from every face.
fn maxima(v: &[f32], [nx, ny, nz]: [usize; 3], margin: usize) -> Vec<[usize; 3]> {
    let at = |x: usize, y: usize, z: usize| v[(x * ny + y) * nz + z];
    let mut out = Vec::new();
    let m = margin.max(1);
    for x in m..nx.saturating_sub(m) {
        for y in m..ny.saturating_sub(m) {
            for z in m..nz.saturating_sub(m) {
                let c = at(x, y, z);
                if c <= 0.0 {
                    continue;
                }
                let mut top = true;
                'n: for i in x - 1..=x + 1 {
                    for j in y - 1..=y + 1 {
                        for k in z - 1..=z + 1 {
                            if (i, j, k) != (x, y, z) && at(i, j, k) > c {
                                top = false;
                                break 'n;
                            }
                        }
                    }
                }
                if top {
                    out.push([x, y, z]);
                }
            }
        }
    }
    out
}

/// A crop must correlate this well with the first average to be kept for
/// the second: what is left is bubbles, not tissue residue or noise peaks.
pub const PSF_MIN_LIKENESS: f64 = 0.5;

/// Averages isolated bubble images from `volumes` (each: raw, denoised):
/// the isolated maxima's crops are summed as they are (so the brightest,
/// the bubbles, make the shape: a noise-free volume has as many faint
/// maxima of tissue residue as it has bubbles), then the crops within
/// [`PSF_MIN_LIKENESS`] of that sum, each normalised to its peak, are
/// averaged.
pub fn estimate_psf(volumes: &[(Vec<f32>, Vec<f32>)], grid: &Grid, half: usize, isolation_mm: f64, max_samples: usize) -> Option<Psf> {
    let dims = grid.dims_usize();
    let [_, ny, nz] = dims;
    let side = 2 * half + 1;
    let mut crops: Vec<(f64, Vec<f64>)> = Vec::new();
    let reach = [0, 1, 2].map(|a| (isolation_mm / grid.spacing_mm[a]).ceil() as isize);
    'volumes: for (raw, clean) in volumes {
        // The brightest first: bubbles, not the faint residue of tissue.
        let mut peaks = maxima(clean, dims, half);
        peaks.sort_by(|a, b| clean[(b[0] * ny + b[1]) * nz + b[2]].total_cmp(&clean[(a[0] * ny + a[1]) * nz + a[2]]));
        let per_volume = max_samples.div_ceil(volumes.len()).max(1);
        let mut taken = 0;
        for p in &peaks {
            if taken >= per_volume {
                break;
            }
            let c = clean[(p[0] * ny + p[1]) * nz + p[2]];
            let isolated = peaks
                .iter()
                .all(|q| q == p || (0..3).any(|a| (q[a] as isize - p[a] as isize).abs() > reach[a]) || clean[(q[0] * ny + q[1]) * nz + q[2]] < 0.1 * c);
            if !isolated {
                continue;
            }
            let peak = raw[(p[0] * ny + p[1]) * nz + p[2]];
            crops.push((
                peak as f64,
                (0..side * side * side)
                    .map(|n| {
                        let (i, j, k) = (n / (side * side), (n / side) % side, n % side);
                        (raw[((p[0] + i - half) * ny + p[1] + j - half) * nz + p[2] + k - half] / peak) as f64
                    })
                    .collect::<Vec<f64>>(),
            ));
            taken += 1;
            if crops.len() >= max_samples {
                break 'volumes;
            }
        }
    }
    let sum_of = |crops: &mut dyn Iterator<Item = (f64, &Vec<f64>)>| -> Vec<f64> {
        let mut sum = vec![0f64; side * side * side];
        for (weight, c) in crops {
            for (s, v) in sum.iter_mut().zip(c.iter()) {
                *s += weight * v;
            }
        }
        sum
    };
    let first = sum_of(&mut crops.iter().map(|(peak, c)| (*peak, c)));
    let alike: Vec<&Vec<f64>> = crops.iter().map(|(_, c)| c).filter(|c| correlation(c, &first) >= PSF_MIN_LIKENESS).collect();
    if alike.is_empty() {
        return None;
    }
    let (sum, samples) = (sum_of(&mut alike.iter().map(|c| (1.0, *c))), alike.len());
    // Where the averaged bubble peaks, found as the Gaussian localiser
    // finds a bubble's peak: the NCC then places bubbles where that does.
    let sum_f32: Vec<f32> = sum.iter().map(|&v| v as f32).collect();
    let centre_offset_voxels = gaussian_fit(&sum_f32, [side; 3], [half; 3]);
    // Widths through the centre, by linear interpolation at half the peak.
    let centre_value = sum[(half * side + half) * side + half];
    let fwhm_voxels = [0, 1, 2].map(|a| {
        let at = |i: usize| {
            let mut ijk = [half; 3];
            ijk[a] = i;
            sum[(ijk[0] * side + ijk[1]) * side + ijk[2]]
        };
        let half_max = 0.5 * centre_value;
        let edge = |dir: isize| {
            let mut i = half as isize;
            while i + dir >= 0 && i + dir < side as isize && at((i + dir) as usize) > half_max {
                i += dir;
            }
            let (a0, a1) = (at(i as usize), if i + dir >= 0 && i + dir < side as isize { at((i + dir) as usize) } else { 0.0 });
            (i - half as isize) as f64 + dir as f64 * ((a0 - half_max) / (a0 - a1).max(1e-30)).clamp(0.0, 1.0)
        };
        edge(1) - edge(-1)
    });
    let mean = sum.iter().sum::<f64>() / sum.len() as f64;
    let centred: Vec<f64> = sum.iter().map(|s| s - mean).collect();
    let norm = centred.iter().map(|v| v * v).sum::<f64>().sqrt();
    (norm > 0.0).then(|| Psf { half, data: centred.iter().map(|v| (v / norm) as f32).collect(), samples, centre_offset_voxels, fwhm_voxels })
}

/// Pearson correlation of two equal-length samples (0 when either is flat).
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma) * (x - ma);
        bb += (y - mb) * (y - mb);
    }
    if aa > 0.0 && bb > 0.0 { ab / (aa * bb).sqrt() } else { 0.0 }
}

/// Which sub-voxel localiser runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Localiser {
    /// The paper's: the NCC interpolated 5 times (tricubic, Catmull-Rom)
    /// around its peak, the maximum taken.
    NccCubic,
    /// A Gaussian fitted to the volume's peak and its 26 neighbours (see
    /// [`gaussian_fit`]).
    Gaussian,
}

impl Localiser {
    pub fn from_name(name: &str) -> Result<Localiser, String> {
        match name {
            "ncc-cubic" => Ok(Localiser::NccCubic),
            "gaussian" => Ok(Localiser::Gaussian),
            other => Err(format!("unknown localiser {other:?}: use \"ncc-cubic\" or \"gaussian\"")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Localiser::NccCubic => "ncc-cubic",
            Localiser::Gaussian => "gaussian",
        }
    }
}

/// One localised bubble.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Found {
    pub probe_mm: [f64; 3],
    pub ncc: f32,
    pub amplitude: f32,
}

/// NCC of the volume with the PSF centred on voxel `c` (the window must fit).
fn ncc_at(raw: &[f32], [_, ny, nz]: [usize; 3], psf: &Psf, c: [usize; 3]) -> f32 {
    let (h, side) = (psf.half, 2 * psf.half + 1);
    let (mut s, mut s2, mut sp) = (0f64, 0f64, 0f64);
    let mut n = 0;
    for i in 0..side {
        for j in 0..side {
            let row = ((c[0] + i - h) * ny + (c[1] + j - h)) * nz + c[2] - h;
            let w = &raw[row..row + side];
            let p = &psf.data[(i * side + j) * side..][..side];
            for (a, b) in w.iter().zip(p) {
                let a = *a as f64;
                s += a;
                s2 += a * a;
                sp += a * *b as f64;
                n += 1;
            }
        }
    }
    // The PSF is zero mean, so sum (w - mean) p = sum w p.
    let var = s2 - s * s / n as f64;
    if var > 0.0 { (sp / var.sqrt()) as f32 } else { 0.0 }
}

/// The local maxima that can be bubbles, brightest first: a maximum within
/// the PSF's half-maximum ellipsoid of a brighter one is part of it (one
/// bubble, or two that cannot be told apart), and one below
/// [`SIDELOBE_RATIO`] of a brighter one within [`SIDELOBE_REACH_MM`] is a
/// side lobe of it (the Vermon probe's blank rows put lobes about 1.6 mm
/// away in elevation).
fn distinct_maxima(clean: &[f32], grid: &Grid, psf: &Psf) -> Vec<[usize; 3]> {
    let dims = grid.dims_usize();
    let [_, ny, nz] = dims;
    let value = |p: &[usize; 3]| clean[(p[0] * ny + p[1]) * nz + p[2]];
    let mut peaks = maxima(clean, dims, 1);
    peaks.sort_by(|a, b| value(b).total_cmp(&value(a)));
    let mut kept: Vec<[usize; 3]> = Vec::new();
    'peaks: for p in peaks {
        for k in &kept {
            let d_mm = [0, 1, 2].map(|a| (p[a] as f64 - k[a] as f64) * grid.spacing_mm[a]);
            let in_psf = (0..3).map(|a| (d_mm[a] / (psf.fwhm_voxels[a].max(1.0) * grid.spacing_mm[a])).powi(2)).sum::<f64>() < 1.0;
            let near = d_mm.iter().map(|d| d * d).sum::<f64>() < SIDELOBE_REACH_MM * SIDELOBE_REACH_MM;
            if in_psf || (near && value(&p) < SIDELOBE_RATIO * value(k)) {
                continue 'peaks;
            }
        }
        kept.push(p);
    }
    kept
}

/// A maximum this far from a brighter one, and dimmer than
/// [`SIDELOBE_RATIO`] of it, is taken for its side lobe.
pub const SIDELOBE_REACH_MM: f64 = 3.0;
pub const SIDELOBE_RATIO: f32 = 0.05;

/// Catmull-Rom weights for the four samples around `t` in [0, 1).
fn catmull_rom(t: f64) -> [f64; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1.0, -1.5 * t3 + 2.0 * t2 + 0.5 * t, 0.5 * t3 - 0.5 * t2]
}

/// Where a Gaussian through the 27 voxels around the maximum `c` peaks,
/// voxels from `c`: a quadratic in every direction, cross terms included,
/// fitted to the log of the volume by least squares weighted by the
/// squared value (Guo 2011: the faint voxels' logs are mostly noise). The
/// cross terms matter: an off-axis PSF is tilted, and a fit along each axis
/// through the peak voxel then errs by the tilt times the peak voxel's
/// offset on the other axes. Falls back to the three-point fit on each axis
/// where the quadratic is not a peak within a voxel.
fn gaussian_fit(raw: &[f32], [_, ny, nz]: [usize; 3], c: [usize; 3]) -> [f64; 3] {
    let at = |d: [isize; 3]| raw[((c[0] as isize + d[0]) as usize * ny + (c[1] as isize + d[1]) as usize) * nz + (c[2] as isize + d[2]) as usize] as f64;
    let peak = at([0; 3]).max(1e-30);
    let (mut normal, mut rhs) = (nalgebra::SMatrix::<f64, 10, 10>::zeros(), nalgebra::SVector::<f64, 10>::zeros());
    for n in 0..27 {
        let d = [n / 9, (n / 3) % 3, n % 3].map(|v| v as isize - 1);
        let v = at(d);
        if v <= 0.0 {
            continue;
        }
        let [x, y, z] = d.map(|v| v as f64);
        let basis = nalgebra::SVector::<f64, 10>::from([1.0, x, y, z, x * x, y * y, z * z, x * y, x * z, y * z]);
        let w = (v / peak).powi(2);
        normal += w * basis * basis.transpose();
        rhs += w * (v / peak).ln() * basis;
    }
    let three_point = || {
        let fit = |m: f64, o: f64, p: f64| {
            let den = m - 2.0 * o + p;
            if den < 0.0 { (0.5 * (m - p) / den).clamp(-1.0, 1.0) } else { 0.0 }
        };
        let ln = |d: [isize; 3]| at(d).max(1e-30).ln();
        let o = ln([0; 3]);
        [0, 1, 2].map(|a| {
            let mut d = [0isize; 3];
            d[a] = -1;
            let m = ln(d);
            d[a] = 1;
            fit(m, o, ln(d))
        })
    };
    let Some(beta) = normal.cholesky().map(|ch| ch.solve(&rhs)) else { return three_point() };
    let g = nalgebra::Vector3::new(beta[1], beta[2], beta[3]);
    let h = nalgebra::Matrix3::new(2.0 * beta[4], beta[7], beta[8], beta[7], 2.0 * beta[5], beta[9], beta[8], beta[9], 2.0 * beta[6]);
    // A peak: -H positive definite; the stationary point -H^-1 g.
    match (-h).cholesky() {
        Some(ch) => {
            let offset = ch.solve(&g);
            if offset.iter().all(|v| v.abs() <= 1.0) { [offset[0], offset[1], offset[2]] } else { three_point() }
        }
        None => three_point(),
    }
}

/// Finds and places the bubbles of one frame: `raw` the contrast volume,
/// `clean` its denoised copy.
pub fn localise(raw: &[f32], clean: &[f32], grid: &Grid, psf: &Psf, localiser: Localiser, min_ncc: f32) -> Vec<Found> {
    let dims = grid.dims_usize();
    let [_, ny, nz] = dims;
    // NCC windows around a peak and its +-2 neighbours must fit.
    let margin = psf.half + 2;
    let mut out = Vec::new();
    for c in distinct_maxima(clean, grid, psf) {
        if (0..3).any(|a| c[a] < margin || c[a] + margin >= dims[a]) {
            continue;
        }
        // The NCC on the 5^3 block around the candidate; its peak.
        let mut block = [0f32; 125];
        for (n, b) in block.iter_mut().enumerate() {
            let (i, j, k) = (n / 25, (n / 5) % 5, n % 5);
            *b = ncc_at(raw, dims, psf, [c[0] + i - 2, c[1] + j - 2, c[2] + k - 2]);
        }
        let centre = block[62];
        if centre < min_ncc {
            continue;
        }
        let offset = match localiser {
            Localiser::NccCubic => {
                // 5 points a voxel over [-1, 0.8] on each axis, tricubic
                // from the block (its stencils stay inside it).
                let (mut best, mut at) = (f64::MIN, [0.0; 3]);
                let steps: Vec<f64> = (0..10).map(|s| -1.0 + 0.2 * s as f64).collect();
                for &dx in &steps {
                    for &dy in &steps {
                        for &dz in &steps {
                            let d = [dx, dy, dz];
                            let base = d.map(|v| v.floor() as isize);
                            let w = [0, 1, 2].map(|a| catmull_rom(d[a] - base[a] as f64));
                            let mut v = 0.0;
                            for (a, wa) in w[0].iter().enumerate() {
                                for (b, wb) in w[1].iter().enumerate() {
                                    for (cc, wc) in w[2].iter().enumerate() {
                                        let (i, j, k) =
                                            ((base[0] + a as isize + 1) as usize, (base[1] + b as isize + 1) as usize, (base[2] + cc as isize + 1) as usize);
                                        v += wa * wb * wc * block[i * 25 + j * 5 + k] as f64;
                                    }
                                }
                            }
                            if v > best {
                                (best, at) = (v, d);
                            }
                        }
                    }
                }
                [0, 1, 2].map(|a| at[a] + psf.centre_offset_voxels[a])
            }
            Localiser::Gaussian => gaussian_fit(raw, dims, c),
        };
        let p = grid.position(c[0], c[1], c[2]).0;
        out.push(Found { probe_mm: [0, 1, 2].map(|a| p[a] + offset[a] * grid.spacing_mm[a]), ncc: centre, amplitude: raw[(c[0] * ny + c[1]) * nz + c[2]] });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::ProbeMm;

    /// Gaussian blobs (an anisotropic PSF) at sub-voxel positions in noise.
    fn scene(centres: &[[f64; 3]], grid: &Grid, seed: u32) -> Vec<f32> {
        let [nx, ny, nz] = grid.dims_usize();
        let mut x = seed;
        let mut v = vec![0f32; grid.len()];
        for i in 0..nx {
            for j in 0..ny {
                for k in 0..nz {
                    let p = grid.position(i, j, k).0;
                    let mut s = 0.0;
                    for c in centres {
                        let r = [(p[0] - c[0]) / 0.12, (p[1] - c[1]) / 0.15, (p[2] - c[2]) / 0.08];
                        s += (-0.5 * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])).exp();
                    }
                    x = x.wrapping_mul(1664525).wrapping_add(1013904223);
                    v[grid.index(i, j, k)] = s as f32 + 0.01 * (x >> 8) as f32 / (1 << 24) as f32;
                }
            }
        }
        v
    }

    #[test]
    fn bubbles_are_found_where_they_are_to_a_fraction_of_a_voxel() {
        let grid = Grid::centred(ProbeMm([0.0, 0.0, 27.0]), [0.1; 3], [60, 60, 30]);
        let truth = [[-1.23, 0.77, 26.96], [1.05, -1.41, 27.33], [0.31, 1.52, 26.71], [-1.6, -1.2, 27.11]];
        let mut raw = scene(&truth, &grid, 3);
        // Faint one-voxel maxima, as many as the bubbles (tissue residue
        // in a noise-free volume): not bubbles, so not in the PSF.
        for p in [[2.2, 2.2, 27.0], [-2.2, 2.2, 26.5], [2.2, 0.3, 27.3], [-0.3, -2.3, 26.6]] {
            let ijk = [0, 1, 2].map(|a| ((p[a] - grid.origin_mm.0[a]) / 0.1).round() as usize);
            raw[grid.index(ijk[0], ijk[1], ijk[2])] += 0.3;
        }
        let mut clean = Vec::new();
        let floor = denoise(&raw, &grid, &Denoise::default(), &mut clean);
        assert!(floor > 0.0 && floor < 0.1, "floor {floor}");
        let psf = estimate_psf(&[(raw.clone(), clean.clone())], &grid, 4, 1.0, 10).unwrap();
        assert_eq!(psf.samples, 4);
        for localiser in [Localiser::NccCubic, Localiser::Gaussian] {
            let found = localise(&raw, &clean, &grid, &psf, localiser, 0.5);
            assert_eq!(found.len(), 4, "{localiser:?}: {found:?}");
            for t in &truth {
                let best = found.iter().map(|f| (0..3).map(|a| (f.probe_mm[a] - t[a]).powi(2)).sum::<f64>().sqrt()).fold(f64::MAX, f64::min);

                // The NCC's 5x interpolation steps a fifth of a voxel, and a
                // PSF this short in depth (0.8 voxel sigma) peaks sharply.
                let limit = if localiser == Localiser::Gaussian { 0.01 } else { 0.03 };
                assert!(best < limit, "{localiser:?}: {t:?} found {best} mm away");
            }
        }
        // Noise alone: nothing passes.
        let noise = scene(&[], &grid, 5);
        denoise(&noise, &grid, &Denoise::default(), &mut clean);
        assert!(localise(&noise, &clean, &grid, &psf, Localiser::NccCubic, 0.5).is_empty());
    }
}
