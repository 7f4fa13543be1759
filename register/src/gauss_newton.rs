//! Sub-voxel refinement: inverse-compositional Gauss-Newton on SSD.
//!
//! Baker and Matthews (2004), specialised to a pure translation `p` (voxels):
//! find `p` with `moving(x + p) ~ reference(x)`. The inverse-compositional
//! form linearises the *reference*, so its gradient is computed once per
//! reference (central differences), and each iteration is
//! one resample of the moving volume at `x + p`, the residual
//! `r = moving(x + p) - reference(x)`, `b = sum grad(ref) r`,
//! `H = sum grad(ref) grad(ref)^T`, a 3x3 solve `H dp = b`, and `p -= dp`.
//!
//! Voxels whose sample point leaves the moving volume are excluded, so `H` is
//! summed over the valid voxels in the same pass (6 numbers). The template is
//! the reference interior (one voxel in from each face), where central
//! differences exist.
//!
//! Sums run in f32 lanes of [`LANES`] (which the compiler vectorises) and are
//! folded into f64 once per x plane, so precision holds at any volume size.

use crate::shift::{Stencil, index};

/// Width of the f32 accumulator lanes.
const LANES: usize = 8;

/// Consecutive SSD increases after which a run is declared diverging.
const MAX_SSD_INCREASES: u32 = 3;

/// Largest update per iteration, voxels (per axis): guards against wild steps
/// when the linearisation is poor (large residual, little overlap).
pub(crate) const MAX_STEP_VOXELS: f64 = 2.0;

/// The outcome of one Gauss-Newton run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Refined {
    pub p_voxels: [f64; 3],
    pub confidence: f64,
    pub overlap_fraction: f64,
    pub iterations: u32,
    pub converged: bool,
}

/// The plan: reference, its gradient, and the row buffer, built once.
#[derive(Debug, Clone)]
pub(crate) struct GaussNewton {
    dims: [usize; 3],
    reference: Vec<f32>,
    /// Reference gradient per axis (voxel units), zero outside the template.
    gradient: [Vec<f32>; 3],
    domain_lo: [usize; 3],
    domain_hi: [usize; 3],
    domain_count: usize,
    /// One resampled z row.
    row: Vec<f32>,
}

/// Sums over the valid voxels for one iteration.
#[derive(Debug, Default, Clone, Copy)]
struct StepSums {
    b: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    h: [f64; 6],
    ssd: f64,
}

/// Sums over the valid voxels for the similarity at a fixed `p`.
#[derive(Debug, Default, Clone, Copy)]
struct MatchSums {
    t: f64,
    tt: f64,
    m: f64,
    mm: f64,
    tm: f64,
}

impl GaussNewton {
    /// Precompute the reference gradient. `dims` must be at least 3 per axis
    /// and `reference.len()` must match (the caller checks).
    pub fn new(reference: &[f32], dims: [usize; 3]) -> GaussNewton {
        let n = reference.len();
        let domain_lo = [1, 1, 1];
        let domain_hi = [dims[0] - 1, dims[1] - 1, dims[2] - 1];
        let mut gradient = [vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]];
        let step = [dims[1] * dims[2], dims[2], 1];
        for ix in 1..dims[0] - 1 {
            for iy in 1..dims[1] - 1 {
                for iz in 1..dims[2] - 1 {
                    let i = index(dims, ix, iy, iz);
                    for a in 0..3 {
                        gradient[a][i] = 0.5 * (reference[i + step[a]] - reference[i - step[a]]);
                    }
                }
            }
        }
        let domain_count = (0..3).map(|a| domain_hi[a] - domain_lo[a]).product();
        GaussNewton { dims, reference: reference.to_vec(), gradient, domain_lo, domain_hi, domain_count, row: vec![0.0; dims[2] + LANES] }
    }

    /// The Hessian `sum grad grad^T` over the whole template (xx, xy, xz, yy, yz, zz).
    pub fn full_hessian(&self) -> [f64; 6] {
        let mut h = [0.0f64; 6];
        for ((gx, gy), gz) in self.gradient[0].iter().zip(&self.gradient[1]).zip(&self.gradient[2]) {
            let (gx, gy, gz) = (*gx as f64, *gy as f64, *gz as f64);
            h[0] += gx * gx;
            h[1] += gx * gy;
            h[2] += gx * gz;
            h[3] += gy * gy;
            h[4] += gy * gz;
            h[5] += gz * gz;
        }
        h
    }

    /// Refine from `p0_voxels`. Never allocates.
    pub fn run(&mut self, moving: &[f32], p0_voxels: [f64; 3], max_iterations: u32, tolerance_voxels: f64, min_overlap_fraction: f64) -> Refined {
        let min_count = (min_overlap_fraction * self.domain_count as f64).ceil().max(1.0) as usize;
        let mut p = p0_voxels;
        let mut best_p = p;
        let mut best_mean_ssd = f64::INFINITY;
        let mut increases = 0;
        let mut last_step = f64::INFINITY;
        let mut iterations = 0;
        let mut converged = false;

        while iterations < max_iterations {
            let Some(stencil) = self.stencil(p) else {
                break;
            };
            let count = stencil.count();
            if count < min_count {
                break;
            }
            let sums = self.step_sums(moving, &stencil);
            let mean_ssd = sums.ssd / count as f64;
            let Some(mut dp) = solve_sym3(sums.h, sums.b) else {
                break;
            };
            let largest = dp.iter().fold(0.0f64, |m, d| m.max(d.abs()));
            if largest > MAX_STEP_VOXELS {
                dp.iter_mut().for_each(|d| *d *= MAX_STEP_VOXELS / largest);
            }
            let step = (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]).sqrt();
            if mean_ssd < best_mean_ssd {
                best_mean_ssd = mean_ssd;
                best_p = p;
                increases = 0;
            } else if step > 0.5 * last_step {
                // Worse and not settling. (Near the answer the SSD may rise a
                // little while steps shrink fast: the inverse-compositional
                // fixed point is not exactly the SSD minimum under trilinear
                // interpolation. That is convergence, not divergence.)
                increases += 1;
                if increases >= MAX_SSD_INCREASES {
                    break;
                }
            }
            last_step = step;
            for a in 0..3 {
                p[a] -= dp[a];
            }
            iterations += 1;
            if step < tolerance_voxels {
                converged = true;
                break;
            }
        }
        if !converged && best_mean_ssd.is_finite() {
            // Not settled: report the best point seen rather than the last step.
            p = best_p;
        }
        let (confidence, overlap_fraction) = self.similarity(moving, p, min_overlap_fraction);
        Refined { p_voxels: p, confidence, overlap_fraction, iterations, converged }
    }

    /// Pearson correlation between the reference and `moving` resampled at
    /// `p_voxels` over the valid overlap, and the overlap fraction of the
    /// template. The correlation is 0 when the overlap is below
    /// `min_overlap_fraction` or either side is flat there.
    pub fn similarity(&mut self, moving: &[f32], p_voxels: [f64; 3], min_overlap_fraction: f64) -> (f64, f64) {
        let Some(stencil) = self.stencil(p_voxels) else {
            return (0.0, 0.0);
        };
        let count = stencil.count();
        let overlap = count as f64 / self.domain_count as f64;
        if overlap < min_overlap_fraction {
            return (0.0, overlap);
        }
        let s = self.match_sums(moving, &stencil);
        let n = count as f64;
        let var_t = s.tt - s.t * s.t / n;
        let var_m = s.mm - s.m * s.m / n;
        let cov = s.tm - s.t * s.m / n;
        // Relative floor: a flat side has no meaningful correlation.
        let floor = 1e-12 * (s.tt + s.mm).max(f64::MIN_POSITIVE);
        if var_t <= floor || var_m <= floor {
            return (0.0, overlap);
        }
        ((cov / (var_t * var_m).sqrt()).clamp(-1.0, 1.0), overlap)
    }

    fn stencil(&self, p: [f64; 3]) -> Option<Stencil> {
        Stencil::new(p, self.dims, self.domain_lo, self.domain_hi)
    }

    fn step_sums(&mut self, moving: &[f32], s: &Stencil) -> StepSums {
        let dims = self.dims;
        let len = s.row_len();
        let mut out = StepSums::default();
        for ix in s.lo[0]..s.hi[0] {
            let mut acc = StepLanes::default();
            for iy in s.lo[1]..s.hi[1] {
                s.sample_row(moving, dims, ix, iy, &mut self.row);
                let start = index(dims, ix, iy, s.lo[2]);
                let v = &self.row[..len];
                let t = &self.reference[start..start + len];
                let gx = &self.gradient[0][start..start + len];
                let gy = &self.gradient[1][start..start + len];
                let gz = &self.gradient[2][start..start + len];
                let full = len - len % LANES;
                for c in (0..full).step_by(LANES) {
                    let lanes = |x: &[f32]| -> [f32; LANES] { x[c..c + LANES].try_into().unwrap() };
                    let (v, t) = (lanes(v), lanes(t));
                    let mut r = [0.0f32; LANES];
                    for l in 0..LANES {
                        r[l] = v[l] - t[l];
                    }
                    acc.add(&lanes(gx), &lanes(gy), &lanes(gz), &r);
                }
                // The row's tail, zero-padded to a whole lane.
                let (mut r, mut x, mut y, mut z) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
                for (l, k) in (full..len).enumerate() {
                    r[l] = v[k] - t[k];
                    (x[l], y[l], z[l]) = (gx[k], gy[k], gz[k]);
                }
                acc.add(&x, &y, &z, &r);
            }
            for a in 0..3 {
                out.b[a] += fold(&acc.b[a]);
            }
            for k in 0..6 {
                out.h[k] += fold(&acc.h[k]);
            }
            out.ssd += fold(&acc.ssd);
        }
        out
    }

    fn match_sums(&mut self, moving: &[f32], s: &Stencil) -> MatchSums {
        let dims = self.dims;
        let len = s.row_len();
        let mut out = MatchSums::default();
        for ix in s.lo[0]..s.hi[0] {
            let mut acc = [[0.0f32; LANES]; 5];
            let mut add = |t: &[f32; LANES], m: &[f32; LANES]| {
                for l in 0..LANES {
                    acc[0][l] += t[l];
                    acc[1][l] += t[l] * t[l];
                    acc[2][l] += m[l];
                    acc[3][l] += m[l] * m[l];
                    acc[4][l] += t[l] * m[l];
                }
            };
            for iy in s.lo[1]..s.hi[1] {
                s.sample_row(moving, dims, ix, iy, &mut self.row);
                let start = index(dims, ix, iy, s.lo[2]);
                let m = &self.row[..len];
                let t = &self.reference[start..start + len];
                let full = len - len % LANES;
                for c in (0..full).step_by(LANES) {
                    add(t[c..c + LANES].try_into().unwrap(), m[c..c + LANES].try_into().unwrap());
                }
                let (mut tt, mut mm) = ([0.0f32; LANES], [0.0f32; LANES]);
                tt[..len - full].copy_from_slice(&t[full..]);
                mm[..len - full].copy_from_slice(&m[full..]);
                add(&tt, &mm);
            }
            out.t += fold(&acc[0]);
            out.tt += fold(&acc[1]);
            out.m += fold(&acc[2]);
            out.mm += fold(&acc[3]);
            out.tm += fold(&acc[4]);
        }
        out
    }
}

/// Per-lane partial sums of one iteration (f32, one x plane at a time).
#[derive(Default)]
struct StepLanes {
    b: [[f32; LANES]; 3],
    h: [[f32; LANES]; 6],
    ssd: [f32; LANES],
}

impl StepLanes {
    #[inline(always)]
    fn add(&mut self, gx: &[f32; LANES], gy: &[f32; LANES], gz: &[f32; LANES], r: &[f32; LANES]) {
        for l in 0..LANES {
            let (x, y, z, rl) = (gx[l], gy[l], gz[l], r[l]);
            self.b[0][l] += x * rl;
            self.b[1][l] += y * rl;
            self.b[2][l] += z * rl;
            self.h[0][l] += x * x;
            self.h[1][l] += x * y;
            self.h[2][l] += x * z;
            self.h[3][l] += y * y;
            self.h[4][l] += y * z;
            self.h[5][l] += z * z;
            self.ssd[l] += rl * rl;
        }
    }
}

#[inline(always)]
fn fold(lanes: &[f32; LANES]) -> f64 {
    lanes.iter().map(|&v| v as f64).sum()
}

/// Solve `H x = b` for symmetric `H` given as (xx, xy, xz, yy, yz, zz), by
/// Cramer's rule; `None` when `H` is (numerically) singular.
pub(crate) fn solve_sym3(h: [f64; 6], b: [f64; 3]) -> Option<[f64; 3]> {
    let [a, d, e, bb, f, c] = h;
    // Cofactors of [[a d e] [d bb f] [e f c]].
    let c00 = bb * c - f * f;
    let c01 = e * f - d * c;
    let c02 = d * f - bb * e;
    let c11 = a * c - e * e;
    let c12 = d * e - a * f;
    let c22 = a * bb - d * d;
    let det = a * c00 + d * c01 + e * c02;
    let scale = (a.abs() + bb.abs() + c.abs()) / 3.0;
    let invertible = det.abs() > 1e-12 * scale * scale * scale; // false for NaN too
    if !invertible {
        return None;
    }
    Some([(c00 * b[0] + c01 * b[1] + c02 * b[2]) / det, (c01 * b[0] + c11 * b[1] + c12 * b[2]) / det, (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det])
}

/// A well-conditioned gradient Hessian? `false` when the reference has no
/// texture at all or none along some axis (condition test on the
/// determinant relative to the mean diagonal).
pub(crate) fn hessian_is_usable(h: [f64; 6]) -> bool {
    solve_sym3_condition(h) > 1e-6
}

/// `det(H) / (trace/3)^3`: 1 for an isotropic Hessian, 0 for a singular one.
fn solve_sym3_condition(h: [f64; 6]) -> f64 {
    let [a, d, e, bb, f, c] = h;
    let det = a * (bb * c - f * f) - d * (d * c - f * e) + e * (d * f - bb * e);
    let m = (a + bb + c) / 3.0;
    if !m.is_finite() || m <= 0.0 {
        return 0.0;
    }
    det / (m * m * m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shift::sample_trilinear;
    use crate::synth;

    #[test]
    fn solve_sym3_inverts() {
        let h = [4.0, 1.0, 0.5, 3.0, -0.2, 2.0];
        let x = [0.3, -1.2, 2.5];
        let b = [h[0] * x[0] + h[1] * x[1] + h[2] * x[2], h[1] * x[0] + h[3] * x[1] + h[4] * x[2], h[2] * x[0] + h[4] * x[1] + h[5] * x[2]];
        let got = solve_sym3(h, b).unwrap();
        for a in 0..3 {
            assert!((got[a] - x[a]).abs() < 1e-12);
        }
        assert!(solve_sym3([1.0, 1.0, 0.0, 1.0, 0.0, 1.0], b).is_none());
        assert!(!hessian_is_usable([0.0; 6]));
        assert!(hessian_is_usable([1.0, 0.0, 0.0, 1.0, 0.0, 1.0]));
    }

    #[test]
    fn similarity_matches_direct_pearson() {
        let dims = [12, 10, 14];
        let sp = [0.4; 3];
        let scene = synth::band_limited_speckle(2, dims, sp, 1.0);
        let r = scene.render(dims, sp, [0.0; 3]);
        let m = scene.render(dims, sp, [0.2, -0.1, 0.3]);
        let mut gn = GaussNewton::new(&r, dims);
        let p = [0.6, -0.3, 0.8];
        let (fast, overlap) = gn.similarity(&m, p, 0.0);

        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for ix in 1..dims[0] - 1 {
            for iy in 1..dims[1] - 1 {
                for iz in 1..dims[2] - 1 {
                    let pos = [ix as f64 + p[0], iy as f64 + p[1], iz as f64 + p[2]];
                    if let Some(v) = sample_trilinear(&m, dims, pos) {
                        xs.push(r[index(dims, ix, iy, iz)] as f64);
                        ys.push(v);
                    }
                }
            }
        }
        let n = xs.len() as f64;
        let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
        let cov: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
        let vx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
        let vy: f64 = ys.iter().map(|y| (y - my).powi(2)).sum();
        let slow = cov / (vx * vy).sqrt();
        assert!((fast - slow).abs() < 1e-4, "fast {fast} slow {slow}");
        assert!((overlap - n / (10.0 * 8.0 * 12.0)).abs() < 1e-12);
    }
}
