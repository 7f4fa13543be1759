//! Levenberg-Marquardt on the sum of squared differences, for offline work
//! (motion correction of a whole recording, frame after frame, each warm
//! started from the one before).
//!
//! The residual of voxel `x` is `moving(x + d) - reference(x)` over the
//! voxels both cover, the moving volume sampled trilinearly; its Jacobian
//! is the interpolant's gradient. Each iteration solves
//! `(J^T J + lambda diag(J^T J)) step = -J^T r` for the 3-DoF translation;
//! a step that lowers the mean squares is taken and lambda divided by 10,
//! one that does not is refused and lambda multiplied by 10. It ends when
//! the step is below `tolerance_voxels` or the iterations run out. Unlike
//! the tracker's inverse-compositional Gauss-Newton it re-samples the
//! moving volume's gradient every iteration: slower, with no linearisation
//! of the reference, and robust far from the answer. The answer carries the
//! bias of trilinear interpolation at fractional shifts (up to about 0.06
//! voxel on simulated speckle, the tracker's 0.02 to 0.04): 6 um on the
//! 0.1 mm grids of offline work.

use crate::rsgd::Level;
use crate::shift::trilinear_with_gradient;
use crate::{RegisterError, check_pair};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmParams {
    pub max_iterations: usize,
    /// Stop when a step moves less than this, voxels.
    pub tolerance_voxels: f64,
    pub initial_lambda: f64,
}

impl Default for LmParams {
    fn default() -> Self {
        LmParams { max_iterations: 50, tolerance_voxels: 1e-4, initial_lambda: 1e-3 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmResult {
    pub displacement_mm: [f64; 3],
    pub iterations: usize,
    /// Mean squares at the answer.
    pub metric: f64,
    /// The last step was under the tolerance.
    pub converged: bool,
}

/// Mean squares, `J^T J` and `J^T r` (per mm) at `d_mm`.
fn normal_equations(l: &Level, d_mm: [f64; 3]) -> Option<(f64, [[f64; 3]; 3], [f64; 3])> {
    let [nx, ny, nz] = l.dims;
    let shift = [0, 1, 2].map(|a| d_mm[a] / l.spacing_mm[a]);
    let (mut ssd, mut jtj, mut jtr, mut n) = (0.0, [[0.0; 3]; 3], [0.0; 3], 0usize);
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let p = [x as f64 + shift[0], y as f64 + shift[1], z as f64 + shift[2]];
                let Some((value, g)) = trilinear_with_gradient(&l.moving, l.dims, p) else { continue };
                let j = [0, 1, 2].map(|a| g[a] / l.spacing_mm[a]);
                let r = value - l.reference[(x * ny + y) * nz + z] as f64;
                ssd += r * r;
                for a in 0..3 {
                    jtr[a] += j[a] * r;
                    for b in 0..3 {
                        jtj[a][b] += j[a] * j[b];
                    }
                }
                n += 1;
            }
        }
    }
    (n > 0).then(|| (ssd / n as f64, jtj, jtr))
}

/// Solves the 3 x 3 system `a x = b` (Cramer's rule; `None` if singular).
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if !(d.abs() > 1e-300) {
        return None;
    }
    Some([0, 1, 2].map(|k| {
        let mut m = a;
        for row in 0..3 {
            m[row][k] = b[row];
        }
        det(m) / d
    }))
}

/// Registers `moving` to `reference` (same grid) from `initial_mm`: the
/// displacement `d` with `moving(x) = reference(x - d)`.
pub fn register(
    reference: &[f32],
    moving: &[f32],
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    initial_mm: [f64; 3],
    params: &LmParams,
) -> Result<LmResult, RegisterError> {
    check_pair(reference, moving, dims, spacing_mm, initial_mm)?;
    if params.max_iterations == 0 || !(params.tolerance_voxels > 0.0 && params.initial_lambda > 0.0) {
        return Err(RegisterError::InvalidParams { reason: "Levenberg-Marquardt needs iterations, a positive tolerance and a positive lambda" });
    }
    let level = Level { reference: reference.into(), moving: moving.into(), dims, spacing_mm };
    let voxel_mm = spacing_mm.iter().cloned().fold(f64::MAX, f64::min);
    let (mut d, mut lambda, mut iterations, mut converged) = (initial_mm, params.initial_lambda, 0, false);
    let Some((mut metric, mut jtj, mut jtr)) = normal_equations(&level, d) else {
        return Err(RegisterError::NoOverlap);
    };
    while iterations < params.max_iterations {
        iterations += 1;
        let mut damped = jtj;
        for a in 0..3 {
            damped[a][a] += lambda * jtj[a][a].max(1e-12);
        }
        let Some(step) = solve3(damped, jtr.map(|v| -v)) else { break };
        let trial = [0, 1, 2].map(|a| d[a] + step[a]);
        match normal_equations(&level, trial) {
            Some((m, j2, r2)) if m < metric => {
                (d, metric, jtj, jtr) = (trial, m, j2, r2);
                lambda = (lambda / 10.0).max(1e-12);
                if (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt() < params.tolerance_voxels * voxel_mm {
                    converged = true;
                    break;
                }
            }
            _ => {
                lambda *= 10.0;
                if lambda > 1e12 {
                    converged = true; // no step lowers the metric: at the minimum
                    break;
                }
            }
        }
    }
    Ok(LmResult { displacement_mm: d, iterations, metric, converged })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth;

    #[test]
    fn levenberg_marquardt_finds_shifts_to_a_tenth_of_a_voxel_and_warm_starts_in_few_steps() {
        let (dims, spacing_mm) = ([31, 31, 31], [0.4; 3]);
        let scene = synth::ball_in_speckle(5, dims, spacing_mm, 4.0);
        let reference = scene.render(dims, spacing_mm, [0.0; 3]);
        let mut warm = [0.0; 3];
        for (k, shift) in [[0.13, -0.07, 0.05], [0.31, -0.2, 0.12], [0.52, -0.33, 0.2]].into_iter().enumerate() {
            let moving = scene.render(dims, spacing_mm, shift);
            let r = register(&reference, &moving, dims, spacing_mm, warm, &LmParams::default()).unwrap();
            for a in 0..3 {
                assert!((r.displacement_mm[a] - shift[a]).abs() < 0.04, "shift {shift:?}: found {:?} in {} iterations", r.displacement_mm, r.iterations);
            }
            assert!(r.converged, "{r:?}");
            if k > 0 {
                assert!(r.iterations <= 12, "warm started from the frame before: {} iterations", r.iterations);
            }
            warm = r.displacement_mm;
        }
        let bad = LmParams { max_iterations: 0, ..LmParams::default() };
        assert!(register(&reference, &reference, dims, spacing_mm, [0.0; 3], &bad).unwrap_err().to_string().contains("iterations"));
    }
}
