//! The paper's registration, for comparison: regular-step gradient descent
//! on mean squares over a 3-level pyramid (MATLAB `imregtform` with
//! `RegularStepGradientDescent` and `MeanSquares`; SimpleITK's
//! `RegularStepGradientDescentOptimizerv4` with `MeanSquares` is the same
//! method).
//!
//! Per level, coarse to fine (each coarser level halves every axis by 2 x 2
//! x 2 averaging): the metric is the mean over the voxels both volumes cover
//! of `(moving(x + d) - reference(x))^2`, the moving volume sampled
//! trilinearly; its gradient in `d` comes from the interpolant's own
//! gradient. Each iteration steps a fixed length along the negative
//! gradient; when the gradient turns back (its dot product with the last
//! one is negative) the step is halved (the relaxation factor). A level
//! ends when the step falls under its minimum, the gradient vanishes or
//! the iterations run out; the next level starts from its answer.
//!
//! It is slow and its capture range is what the steps reach: it is here so
//! that the tracker ([`crate::TranslationTracker`]) can be compared with
//! what the paper used, on the same volumes.

use crate::shift::{index, trilinear_with_gradient};
use crate::{RegisterError, check_pair};

/// The optimiser's settings. Lengths are in voxels of the full-resolution
/// volume (a coarser level's voxel is 2^level of them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RsgdParams {
    pub levels: usize,
    /// First step of every level, in that level's voxels.
    pub initial_step_voxels: f64,
    /// A level ends when its step falls below this (full-resolution voxels).
    pub min_step_voxels: f64,
    /// The step is multiplied by this when the gradient turns back.
    pub relaxation: f64,
    pub max_iterations_per_level: usize,
    /// A level ends when the gradient's norm falls below this share of its
    /// first norm.
    pub gradient_tolerance: f64,
}

impl Default for RsgdParams {
    fn default() -> Self {
        RsgdParams { levels: 3, initial_step_voxels: 1.0, min_step_voxels: 1e-3, relaxation: 0.5, max_iterations_per_level: 100, gradient_tolerance: 1e-4 }
    }
}

/// What the descent found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RsgdResult {
    pub displacement_mm: [f64; 3],
    /// Iterations over all levels.
    pub iterations: usize,
    /// Mean squares at the answer, full resolution.
    pub metric: f64,
}

/// One level of the pyramid.
pub(crate) struct Level<'a> {
    pub(crate) reference: std::borrow::Cow<'a, [f32]>,
    pub(crate) moving: std::borrow::Cow<'a, [f32]>,
    pub(crate) dims: [usize; 3],
    pub(crate) spacing_mm: [f64; 3],
}

/// Halves every axis by averaging 2 x 2 x 2 blocks.
fn halve(v: &[f32], dims: [usize; 3]) -> (Vec<f32>, [usize; 3]) {
    let d = dims.map(|n| (n / 2).max(1));
    let mut out = vec![0f32; d[0] * d[1] * d[2]];
    for x in 0..d[0] {
        for y in 0..d[1] {
            for z in 0..d[2] {
                let mut sum = 0.0;
                let mut n = 0.0;
                for (dx, dy, dz) in (0..8).map(|k| (k >> 2 & 1, k >> 1 & 1, k & 1)) {
                    let (i, j, k) = (2 * x + dx, 2 * y + dy, 2 * z + dz);
                    if i < dims[0] && j < dims[1] && k < dims[2] {
                        sum += v[index(dims, i, j, k)];
                        n += 1.0;
                    }
                }
                out[index(d, x, y, z)] = sum / n;
            }
        }
    }
    (out, d)
}

/// Mean squares and its gradient (per mm of displacement) at `d_mm`.
fn metric_and_gradient(l: &Level, d_mm: [f64; 3]) -> Option<(f64, [f64; 3])> {
    let [nx, ny, nz] = l.dims;
    let shift = [0, 1, 2].map(|a| d_mm[a] / l.spacing_mm[a]);
    let (mut sum, mut grad, mut n) = (0.0, [0.0; 3], 0usize);
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                let p = [x as f64 + shift[0], y as f64 + shift[1], z as f64 + shift[2]];
                let Some((value, [gx, gy, gz])) = trilinear_with_gradient(&l.moving, l.dims, p) else { continue };
                let r = value - l.reference[index(l.dims, x, y, z)] as f64;
                sum += r * r;
                for (a, g) in [gx, gy, gz].into_iter().enumerate() {
                    grad[a] += 2.0 * r * g / l.spacing_mm[a];
                }
                n += 1;
            }
        }
    }
    (n > 0).then(|| (sum / n as f64, grad.map(|g| g / n as f64)))
}

/// Registers `moving` to `reference` (same grid): the displacement `d`, mm,
/// with `moving(x) = reference(x - d)`, from `initial_mm`.
pub fn register(
    reference: &[f32],
    moving: &[f32],
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    initial_mm: [f64; 3],
    params: &RsgdParams,
) -> Result<RsgdResult, RegisterError> {
    check_pair(reference, moving, dims, spacing_mm, initial_mm)?;
    if params.levels == 0 || !(params.relaxation > 0.0 && params.relaxation < 1.0) || !(params.initial_step_voxels > 0.0 && params.min_step_voxels > 0.0) {
        return Err(RegisterError::InvalidParams { reason: "RSGD needs at least one level, a relaxation in (0, 1) and positive steps" });
    }
    // The finest level borrows the volumes; the coarser ones own theirs.
    let mut pyramid = vec![Level { reference: reference.into(), moving: moving.into(), dims, spacing_mm }];
    while pyramid.len() < params.levels && pyramid.last().is_some_and(|l| l.dims.iter().all(|&n| n >= 8)) {
        let l = pyramid.last().expect("one level at least");
        let (r, d) = halve(&l.reference, l.dims);
        let (m, _) = halve(&l.moving, l.dims);
        let s = l.spacing_mm.map(|v| 2.0 * v);
        pyramid.push(Level { reference: r.into(), moving: m.into(), dims: d, spacing_mm: s });
    }
    // The step is a length in mm: one voxel of the full volume is its
    // smallest spacing.
    let voxel_mm = spacing_mm.iter().cloned().fold(f64::MAX, f64::min);
    let mut d = initial_mm;
    let mut iterations = 0;
    for (level, l) in pyramid.iter().enumerate().rev() {
        let mut step = params.initial_step_voxels * voxel_mm * (1 << level) as f64;
        let mut last: Option<[f64; 3]> = None;
        let mut first_norm = None;
        for _ in 0..params.max_iterations_per_level {
            let Some((_, g)) = metric_and_gradient(l, d) else { break };
            iterations += 1;
            let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            let reference_norm = *first_norm.get_or_insert(norm);
            if norm <= params.gradient_tolerance * reference_norm || norm == 0.0 {
                break;
            }
            if let Some(p) = last
                && p[0] * g[0] + p[1] * g[1] + p[2] * g[2] < 0.0
            {
                step *= params.relaxation;
            }
            if step < params.min_step_voxels * voxel_mm {
                break;
            }
            for a in 0..3 {
                d[a] -= step * g[a] / norm;
            }
            last = Some(g);
        }
    }
    let metric = metric_and_gradient(&pyramid[0], d).map_or(f64::NAN, |(m, _)| m);
    Ok(RsgdResult { displacement_mm: d, iterations, metric })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth;

    #[test]
    fn the_papers_descent_finds_a_shift_in_speckle_to_a_tenth_of_a_voxel() {
        let (dims, spacing_mm) = ([31, 31, 31], [0.4; 3]);
        let scene = synth::ball_in_speckle(3, dims, spacing_mm, 4.0);
        let reference = scene.render(dims, spacing_mm, [0.0; 3]);
        for shift in [[1.3, -0.7, 0.25], [-0.42, 0.9, -0.6], [2.0, 1.2, 0.8]] {
            let moving = scene.render(dims, spacing_mm, shift);
            let r = register(&reference, &moving, dims, spacing_mm, [0.0; 3], &RsgdParams::default()).unwrap();
            for a in 0..3 {
                assert!((r.displacement_mm[a] - shift[a]).abs() < 0.04, "shift {shift:?}: found {:?} in {} iterations", r.displacement_mm, r.iterations);
            }
            assert!(r.iterations > 3 && r.metric.is_finite());
        }
        let e = register(&reference, &reference[1..], dims, spacing_mm, [0.0; 3], &RsgdParams::default()).unwrap_err();
        assert!(e.to_string().contains("voxels"), "{e}");
    }
}
