//! Coarse, wide-capture translation by FFT phase correlation.
//!
//! Gauss-Newton only converges from within about a voxel or two of the
//! answer. Phase correlation finds shifts of up to ~40% of the volume size in
//! one shot: both volumes have their (window-weighted) mean removed, are
//! multiplied by a separable Hann window (so the volume edges do not
//! correlate), zero-padded to an FFT-friendly size, and transformed; the
//! normalised cross-power spectrum `F_m conj(F_r) / |F_m conj(F_r)|` is
//! transformed back, and its peak sits at the shift. A parabola through the
//! peak and its neighbours on each axis gives a sub-voxel position; indices
//! past half the padded size wrap to negative shifts.
//!
//! Plan once, run many: the FFT plans, the reference spectrum, the window and
//! every buffer are made in [`PhaseCorrelator::new`]; [`PhaseCorrelator::estimate`]
//! does not allocate. 3-D transforms are three batches of 1-D transforms along
//! the contiguous axis, each followed by a transpose that rotates the axes.

use std::sync::Arc;

use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

/// Regularisation of the cross-power normalisation, relative to the largest
/// cross-power magnitude: keeps near-empty frequencies from being amplified
/// to unit weight (pure noise).
const WHITENING_FLOOR: f32 = 1e-4;

/// The plan for one reference volume.
pub(crate) struct PhaseCorrelator {
    dims: [usize; 3],
    padded: [usize; 3],
    /// Hann window over the volume, z fastest.
    window: Vec<f32>,
    window_sum: f64,
    /// conj(FFT(windowed reference)), padded layout (z fastest).
    reference_conj: Vec<Complex32>,
    buffer: Vec<Complex32>,
    spare: Vec<Complex32>,
    scratch: Vec<Complex32>,
    /// Forward and inverse plans for the x, y, z axis lengths.
    forward: [Arc<dyn Fft<f32>>; 3],
    inverse: [Arc<dyn Fft<f32>>; 3],
}

impl std::fmt::Debug for PhaseCorrelator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhaseCorrelator").field("dims", &self.dims).field("padded", &self.padded).finish_non_exhaustive()
    }
}

/// Smallest `m >= n` whose only prime factors are 2, 3 and 5 (fast FFT sizes).
pub(crate) fn good_fft_size(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for f in [2, 3, 5] {
            while r.is_multiple_of(f) {
                r /= f;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// Symmetric Hann weights that vanish just outside the volume:
/// `sin^2(pi (i + 1) / (n + 1))`.
fn hann(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let s = (std::f64::consts::PI * (i + 1) as f64 / (n + 1) as f64).sin();
            (s * s) as f32
        })
        .collect()
}

impl PhaseCorrelator {
    /// Plan the transforms and precompute the reference spectrum.
    pub fn new(reference: &[f32], dims: [usize; 3]) -> PhaseCorrelator {
        let padded = dims.map(good_fft_size);
        let total = padded.iter().product();
        let mut planner = FftPlanner::<f32>::new();
        let forward = padded.map(|n| planner.plan_fft_forward(n));
        let inverse = padded.map(|n| planner.plan_fft_inverse(n));
        let scratch_len = forward.iter().chain(&inverse).map(|f| f.get_inplace_scratch_len()).max().unwrap_or(0);

        let w = [hann(dims[0]), hann(dims[1]), hann(dims[2])];
        let mut window = Vec::with_capacity(reference.len());
        for wx in &w[0] {
            for wy in &w[1] {
                for wz in &w[2] {
                    window.push(wx * wy * wz);
                }
            }
        }
        let window_sum = window.iter().map(|&v| v as f64).sum();

        let mut pc = PhaseCorrelator {
            dims,
            padded,
            window,
            window_sum,
            reference_conj: vec![Complex32::default(); total],
            buffer: vec![Complex32::default(); total],
            spare: vec![Complex32::default(); total],
            scratch: vec![Complex32::default(); scratch_len],
            forward,
            inverse,
        };
        pc.load_windowed(reference);
        pc.transform(true);
        for (r, b) in pc.reference_conj.iter_mut().zip(&pc.buffer) {
            *r = b.conj();
        }
        pc
    }

    /// The displacement (voxels) that best maps the reference onto `moving`,
    /// i.e. `moving(x) ~ reference(x - d)`. Never allocates.
    pub fn estimate(&mut self, moving: &[f32]) -> [f64; 3] {
        self.load_windowed(moving);
        self.transform(true);
        let mut largest = 0.0f32;
        for (b, r) in self.buffer.iter_mut().zip(&self.reference_conj) {
            *b *= *r;
            largest = largest.max(b.norm_sqr());
        }
        let floor = WHITENING_FLOOR * largest.sqrt();
        for b in self.buffer.iter_mut() {
            *b /= b.norm() + floor;
        }
        self.transform(false);
        self.peak()
    }

    /// Window-weighted mean removal, window, zero-pad into `buffer`.
    fn load_windowed(&mut self, volume: &[f32]) {
        let weighted: f64 = volume.iter().zip(&self.window).map(|(&v, &w)| (v * w) as f64).sum();
        let mean = (weighted / self.window_sum) as f32;
        self.buffer.fill(Complex32::default());
        let [_, ny, nz] = self.dims;
        let [_, py, pz] = self.padded;
        for ix in 0..self.dims[0] {
            for iy in 0..ny {
                let src = (ix * ny + iy) * nz;
                let dst = (ix * py + iy) * pz;
                for ((b, &v), &w) in self.buffer[dst..dst + nz].iter_mut().zip(&volume[src..src + nz]).zip(&self.window[src..src + nz]) {
                    *b = Complex32::new((v - mean) * w, 0.0);
                }
            }
        }
    }

    /// In-place 3-D FFT of `buffer` (z-fastest layout in and out).
    fn transform(&mut self, forward: bool) {
        let plans = if forward { &self.forward } else { &self.inverse };
        let [px, py, pz] = self.padded;
        // [x][y][z] -> FFT z -> [y][z][x] -> FFT x -> [z][x][y] -> FFT y -> [x][y][z]
        plans[2].process_with_scratch(&mut self.buffer, &mut self.scratch);
        transpose::transpose(&self.buffer, &mut self.spare, py * pz, px);
        plans[0].process_with_scratch(&mut self.spare, &mut self.scratch);
        transpose::transpose(&self.spare, &mut self.buffer, pz * px, py);
        plans[1].process_with_scratch(&mut self.buffer, &mut self.scratch);
        transpose::transpose(&self.buffer, &mut self.spare, px * py, pz);
        std::mem::swap(&mut self.buffer, &mut self.spare);
    }

    /// Peak of the correlation surface in `buffer`, sub-voxel, wrapped to signed.
    fn peak(&self) -> [f64; 3] {
        let [px, py, pz] = self.padded;
        let mut best = (0usize, f32::NEG_INFINITY);
        for (i, v) in self.buffer.iter().enumerate() {
            if v.re > best.1 {
                best = (i, v.re);
            }
        }
        let at = [best.0 / (py * pz), (best.0 / pz) % py, best.0 % pz];
        let value = |c: [usize; 3]| self.buffer[(c[0] * py + c[1]) * pz + c[2]].re as f64;
        let sizes = [px, py, pz];
        let mut shift = [0.0; 3];
        for a in 0..3 {
            let n = sizes[a];
            let mut lo = at;
            let mut hi = at;
            lo[a] = (at[a] + n - 1) % n;
            hi[a] = (at[a] + 1) % n;
            let (vm, v0, vp) = (value(lo), value(at), value(hi));
            let curvature = vm - 2.0 * v0 + vp;
            let delta = if curvature < 0.0 { (0.5 * (vm - vp) / curvature).clamp(-0.5, 0.5) } else { 0.0 };
            let signed = if at[a] > n / 2 { at[a] as f64 - n as f64 } else { at[a] as f64 };
            shift[a] = signed + delta;
        }
        shift
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The slow, obvious 3-D DFT.
    fn naive_dft(input: &[Complex32], n: [usize; 3], sign: f64) -> Vec<Complex32> {
        let mut out = vec![Complex32::default(); input.len()];
        for kx in 0..n[0] {
            for ky in 0..n[1] {
                for kz in 0..n[2] {
                    let mut acc = (0.0f64, 0.0f64);
                    for x in 0..n[0] {
                        for y in 0..n[1] {
                            for z in 0..n[2] {
                                let phase = sign
                                    * std::f64::consts::TAU
                                    * ((kx * x) as f64 / n[0] as f64 + (ky * y) as f64 / n[1] as f64 + (kz * z) as f64 / n[2] as f64);
                                let v = input[(x * n[1] + y) * n[2] + z];
                                acc.0 += v.re as f64 * phase.cos() - v.im as f64 * phase.sin();
                                acc.1 += v.re as f64 * phase.sin() + v.im as f64 * phase.cos();
                            }
                        }
                    }
                    out[(kx * n[1] + ky) * n[2] + kz] = Complex32::new(acc.0 as f32, acc.1 as f32);
                }
            }
        }
        out
    }

    #[test]
    fn transform_matches_naive_dft_on_odd_shapes() {
        // Padded sizes 5, 5, 8: one axis padded, the others not.
        let dims = [5, 5, 7];
        let vol: Vec<f32> = (0..175).map(|i| ((i * 37 % 11) as f32).sin()).collect();
        let mut pc = PhaseCorrelator::new(&vol, dims);
        assert_eq!(pc.padded, [5, 5, 8]);
        let n = pc.padded;
        let mut rng = crate::synth::rng(9);
        let input: Vec<Complex32> = (0..n.iter().product()).map(|_| Complex32::new(rng.normal() as f32, rng.normal() as f32)).collect();
        for forward in [true, false] {
            pc.buffer.copy_from_slice(&input);
            pc.transform(forward);
            let slow = naive_dft(&input, n, if forward { -1.0 } else { 1.0 });
            for (f, s) in pc.buffer.iter().zip(&slow) {
                assert!((f - s).norm() < 1e-3, "{f} vs {s}");
            }
        }
    }

    #[test]
    fn good_sizes() {
        assert_eq!(good_fft_size(31), 32);
        assert_eq!(good_fft_size(7), 8);
        assert_eq!(good_fft_size(11), 12);
        assert_eq!(good_fft_size(49), 50);
    }

    #[test]
    fn finds_negative_and_positive_whole_shifts() {
        let dims = [31, 31, 31];
        let sp = [0.4; 3];
        let scene = crate::synth::ball_in_speckle(4, dims, sp, 6.0);
        let r = scene.render(dims, sp, [0.0; 3]);
        let mut pc = PhaseCorrelator::new(&r, dims);
        for shift in [[-10.0, 4.0, 0.0], [3.0, -7.0, 11.0]] {
            let m = scene.render(dims, sp, [shift[0] * 0.4, shift[1] * 0.4, shift[2] * 0.4]);
            let d = pc.estimate(&m);
            for a in 0..3 {
                assert!((d[a] - shift[a]).abs() < 0.5, "axis {a}: {d:?} vs {shift:?}");
            }
        }
    }
}
