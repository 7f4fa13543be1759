//! The analytic signal of channel data, over the depth window a grid needs.
//!
//! A volume at 0.4 mm voxels samples the RF carrier (a quarter wavelength in
//! depth per sample at 4 x fc) far too coarsely to detect its envelope after
//! beamforming, so the beamformer sums the analytic signal instead: the
//! channel data plus j times their Hilbert transform. Summed coherently and
//! taken in magnitude, it gives the envelope at any voxel size.
//!
//! The Hilbert transform is a windowed FIR (odd taps only, antisymmetric), so
//! it costs a few multiply-adds per sample. The result is stored as i16 pairs
//! `(re, im)` per sample: the beamformer reads two neighbouring samples of
//! both parts with one 64-bit load.

/// A Hilbert-transform FIR: `h[n] = 2 / (pi n)` for odd `n`, Hamming windowed.
#[derive(Debug, Clone)]
pub struct HilbertFir {
    /// `(n, h[n])` for odd `n > 0`; `h[-n] = -h[n]`.
    taps: Vec<(usize, f32)>,
    half_len: usize,
}

impl HilbertFir {
    /// A FIR of `2 * half_len + 1` taps.
    pub fn new(half_len: usize) -> HilbertFir {
        let m = half_len as f64;
        let taps = (1..=half_len)
            .step_by(2)
            .map(|n| {
                let window = 0.54 + 0.46 * (std::f64::consts::PI * n as f64 / (m + 1.0)).cos();
                (n, (2.0 / (std::f64::consts::PI * n as f64) * window) as f32)
            })
            .collect();
        HilbertFir { taps, half_len }
    }

    pub fn half_len(&self) -> usize {
        self.half_len
    }

    /// The Hilbert transform of `x` at sample `i` (zero outside `x`).
    pub fn at(&self, x: &[i16], i: isize) -> f64 {
        let get = |j: isize| if j >= 0 && (j as usize) < x.len() { x[j as usize] as f64 } else { 0.0 };
        self.taps.iter().map(|&(n, h)| h as f64 * (get(i - n as isize) - get(i + n as isize))).sum()
    }

    /// Writes the analytic signal of `x` for samples `lo..lo + out.len() / 2`
    /// (`lo` may be negative and the window may pass the end: zero there) as
    /// interleaved `(re, im)` into `out`.
    pub fn analytic_window(&self, x: &[i16], lo: isize, out: &mut [i16]) {
        let len = out.len() / 2;
        let n = x.len() as isize;
        let margin = self.half_len as isize;
        // Samples whose whole FIR support lies inside x take the fast path.
        let fast_lo = (margin - lo).clamp(0, len as isize) as usize;
        let fast_hi = (n - margin - lo).clamp(fast_lo as isize, len as isize) as usize;
        for k in (0..fast_lo).chain(fast_hi..len) {
            let i = lo + k as isize;
            let re = if i >= 0 && i < n { x[i as usize] as f64 } else { 0.0 };
            out[2 * k] = saturate(re);
            out[2 * k + 1] = saturate(self.at(x, i));
        }
        let base = (lo + fast_lo as isize) as usize;
        let pairs = &mut out[2 * fast_lo..2 * fast_hi];
        for (k, pair) in pairs.chunks_exact_mut(2).enumerate() {
            let i = base + k;
            let mut im = 0f32;
            for &(t, h) in &self.taps {
                im += h * (x[i - t] as f32 - x[i + t] as f32);
            }
            pair[0] = x[i];
            pair[1] = saturate(im as f64);
        }
    }
}

impl HilbertFir {
    /// As [`HilbertFir::analytic_window`], in f32 without rounding, real and
    /// imaginary parts in separate slices of the same length.
    pub fn analytic_window_f32(&self, x: &[i16], lo: isize, re: &mut [f32], im: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { self.analytic_f32_avx2(x, lo, re, im) };
        }
        self.analytic_f32_body(x, lo, re, im)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn analytic_f32_avx2(&self, x: &[i16], lo: isize, re: &mut [f32], im: &mut [f32]) {
        self.analytic_f32_body(x, lo, re, im)
    }

    #[inline(always)]
    fn analytic_f32_body(&self, x: &[i16], lo: isize, re: &mut [f32], im: &mut [f32]) {
        let len = re.len().min(im.len());
        let n = x.len() as isize;
        let margin = self.half_len as isize;
        let fast_lo = (margin - lo).clamp(0, len as isize) as usize;
        let fast_hi = (n - margin - lo).clamp(fast_lo as isize, len as isize) as usize;
        for k in (0..fast_lo).chain(fast_hi..len) {
            let i = lo + k as isize;
            re[k] = if i >= 0 && i < n { x[i as usize] as f32 } else { 0.0 };
            im[k] = self.at(x, i) as f32;
        }
        let base = (lo + fast_lo as isize) as usize;
        let m = self.half_len;
        // The span of x the fast part reads, as f32 once (vectorisable).
        let span = &x[base - m..base + (fast_hi - fast_lo) + m];
        let (re_fast, im_fast) = (&mut re[fast_lo..fast_hi], &mut im[fast_lo..fast_hi]);
        for (k, r) in re_fast.iter_mut().enumerate() {
            *r = span[k + m] as f32;
        }
        im_fast.fill(0.0);
        // Tap by tap over the whole row, so each pass is a plain vector loop.
        for &(t, h) in &self.taps {
            for (k, v) in im_fast.iter_mut().enumerate() {
                *v += h * (span[k + m - t] as f32 - span[k + m + t] as f32);
            }
        }
    }
}

/// Rounds half away from zero and saturates to i16, without a libm call.
fn saturate(v: f64) -> i16 {
    let r = if v >= 0.0 { v + 0.5 } else { v - 0.5 };
    r.clamp(i16::MIN as f64, i16::MAX as f64) as i16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hilbert_transform_of_a_cosine_is_a_sine() {
        let fir = HilbertFir::new(15);
        // A tone at fs / 4 and one at 0.35 fs, inside the probe's band.
        for f in [0.25, 0.35, 0.16] {
            let x: Vec<i16> = (0..400).map(|i| (10000.0 * (2.0 * std::f64::consts::PI * f * i as f64).cos()) as i16).collect();
            let mut out = vec![0i16; 2 * 200];
            fir.analytic_window(&x, 100, &mut out);
            for k in 0..200 {
                let i = (100 + k) as f64;
                let expect = 10000.0 * (2.0 * std::f64::consts::PI * f * i).sin();
                assert!((out[2 * k + 1] as f64 - expect).abs() < 250.0, "f {f} k {k}: {} vs {expect}", out[2 * k + 1]);
                assert_eq!(out[2 * k], x[100 + k]);
            }
        }
    }

    #[test]
    fn the_f32_path_matches_the_i16_path() {
        let fir = HilbertFir::new(15);
        let x: Vec<i16> = (0..500).map(|i| ((i * 7919) % 4001) as i16 - 2000).collect();
        let mut pairs = vec![0i16; 2 * 300];
        let (mut re, mut im) = (vec![0f32; 300], vec![0f32; 300]);
        fir.analytic_window(&x, -10, &mut pairs);
        fir.analytic_window_f32(&x, -10, &mut re, &mut im);
        for k in 0..300 {
            assert_eq!(re[k], pairs[2 * k] as f32);
            assert!((im[k] - pairs[2 * k + 1] as f32).abs() <= 0.6, "k {k}: {} vs {}", im[k], pairs[2 * k + 1]);
        }
    }

    #[test]
    fn windows_past_either_end_are_zero_padded_and_match_the_slow_path() {
        let fir = HilbertFir::new(15);
        let x: Vec<i16> = (0..64).map(|i| ((i * 37) % 200) as i16 - 100).collect();
        let mut out = vec![0i16; 2 * 100];
        fir.analytic_window(&x, -20, &mut out);
        for k in 0..100 {
            let i = k as isize - 20;
            let re = if (0..64).contains(&i) { x[i as usize] } else { 0 };
            assert_eq!(out[2 * k], re);
            assert!((out[2 * k + 1] as f64 - fir.at(&x, i)).abs() <= 1.0);
        }
    }
}
