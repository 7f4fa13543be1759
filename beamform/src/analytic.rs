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

fn saturate(v: f64) -> i16 {
    v.round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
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
