//! The analytic signal of channel data, over the depth window a grid needs.
//!
//! A volume at 0.4 mm voxels samples the RF carrier (a quarter wavelength in
//! depth per sample at 4 x fc) far too coarsely to detect its envelope after
//! beamforming, so the beamformer sums the analytic signal instead: the
//! channel data plus j times their Hilbert transform. Summed coherently and
//! taken in magnitude, it gives the envelope at any voxel size.
//!
//! Two filters make it:
//! - [`AnalyticFir::hilbert`]: the full-band analytic signal (the channel
//!   data themselves, plus j times a windowed Hilbert FIR).
//! - [`AnalyticFir::band_limited`]: a complex Gaussian band-pass at the
//!   centre frequency, `2 g[k] j^k` at fs = 4 fc, which gives the analytic
//!   signal of a narrower band at once. Its purpose is anti-aliasing: the
//!   envelope of a 70 % bandwidth pulse is about 0.12 mm long in depth, and a
//!   grid sampling depth every 0.4 mm catches an arbitrary part of it, so the
//!   sampled image changes unpredictably with sub-voxel shifts and a
//!   registration on it has false optima a fraction of a voxel apart.
//!   Limiting the band so that the envelope is about as long as the depth
//!   step makes the volume a faithful sampling of a smooth image.
//!
//! Either is a short real FIR for the real part and one for the imaginary
//! part, a few to a few tens of multiply-adds per sample, run only over the
//! window of samples the grid reaches.

/// A complex FIR turning real channel data into an analytic signal:
/// `re[n] = sum w_re[k] x[n - k]`, `im[n] = sum w_im[k] x[n - k]`.
#[derive(Debug, Clone)]
pub struct AnalyticFir {
    re_taps: Vec<(isize, f32)>,
    im_taps: Vec<(isize, f32)>,
    /// Largest |k|.
    half_len: usize,
}

/// The Gaussian envelope sigma, in samples, of a two-way pulse with the given
/// -6 dB fractional bandwidth at `fc`, sampled at `fs`.
pub fn pulse_sigma_samples(fractional_bandwidth: f64, fc: f64, fs: f64) -> f64 {
    (2.0 * std::f64::consts::LN_2).sqrt() / (std::f64::consts::PI * fractional_bandwidth * fc) * fs
}

impl AnalyticFir {
    /// The full-band analytic signal: `h[n] = 2 / (pi n)` for odd `n`,
    /// Hamming windowed, `2 * half_len + 1` taps.
    pub fn hilbert(half_len: usize) -> AnalyticFir {
        let m = half_len as f64;
        let mut im_taps = Vec::new();
        for n in (1..=half_len).step_by(2) {
            let window = 0.54 + 0.46 * (std::f64::consts::PI * n as f64 / (m + 1.0)).cos();
            let h = (2.0 / (std::f64::consts::PI * n as f64) * window) as f32;
            // im[i] = sum over odd n of h (x[i - n] - x[i + n]).
            im_taps.push((n as isize, h));
            im_taps.push((-(n as isize), -h));
        }
        AnalyticFir { re_taps: vec![(0, 1.0)], im_taps, half_len }
    }

    /// The analytic signal of the band around fs / 4 passed by a Gaussian of
    /// `sigma` samples in time (zero: [`AnalyticFir::hilbert`]). Unit gain at
    /// the centre frequency; only valid at fs = 4 fc.
    pub fn band_limited(sigma: f64) -> AnalyticFir {
        if !(sigma.is_finite() && sigma > 0.5) {
            return AnalyticFir::hilbert(15);
        }
        let m = (3.5 * sigma).ceil() as isize;
        let g: Vec<f64> = (-m..=m).map(|k| (-0.5 * (k as f64 / sigma).powi(2)).exp()).collect();
        let sum: f64 = g.iter().sum();
        let (mut re_taps, mut im_taps) = (Vec::new(), Vec::new());
        for (i, k) in (-m..=m).enumerate() {
            // 2 g[k] j^k: j^k cycles 1, j, -1, -j.
            let w = (2.0 * g[i] / sum) as f32;
            match k.rem_euclid(4) {
                0 => re_taps.push((k, w)),
                1 => im_taps.push((k, w)),
                2 => re_taps.push((k, -w)),
                _ => im_taps.push((k, -w)),
            }
        }
        AnalyticFir { re_taps, im_taps, half_len: m as usize }
    }

    /// The band-limited filter whose envelope, for a pulse of
    /// `pulse_sigma` samples, lasts `fwhm_samples` (at half maximum); the
    /// full band when the pulse is already that long.
    pub fn for_envelope(fwhm_samples: f64, pulse_sigma: f64) -> AnalyticFir {
        let target = fwhm_samples / (8.0 * std::f64::consts::LN_2).sqrt();
        if target <= pulse_sigma {
            AnalyticFir::hilbert(15)
        } else {
            AnalyticFir::band_limited((target * target - pulse_sigma * pulse_sigma).sqrt())
        }
    }

    /// The filter for a sequence and a wanted envelope length in depth
    /// (`fwhm_mm`, 0 for the full band). The band-limited filter needs
    /// fs = 4 fc; other sampling rates get the full band.
    pub fn for_sequence(seq: &wire::sequence::SequenceDescriptor, fwhm_mm: f64) -> AnalyticFir {
        let (fs, fc) = (seq.sampling_frequency_hz, seq.probe.centre_frequency_hz);
        if !(fwhm_mm > 0.0) || ((fs / fc) - 4.0).abs() > 1e-6 {
            return AnalyticFir::hilbert(15);
        }
        // One mm of depth is two mm of path, there and back.
        let samples_per_depth_mm = 2.0 * fs / (seq.speed_of_sound_m_s * 1e3);
        AnalyticFir::for_envelope(fwhm_mm * samples_per_depth_mm, pulse_sigma_samples(seq.probe.fractional_bandwidth, fc, fs))
    }

    pub fn half_len(&self) -> usize {
        self.half_len
    }

    /// The analytic signal of `x` at sample `i` (zero outside `x`), in f64.
    pub fn at(&self, x: &[i16], i: isize) -> (f64, f64) {
        let get = |j: isize| if j >= 0 && (j as usize) < x.len() { x[j as usize] as f64 } else { 0.0 };
        let sum = |taps: &[(isize, f32)]| taps.iter().map(|&(k, w)| w as f64 * get(i - k)).sum::<f64>();
        (sum(&self.re_taps), sum(&self.im_taps))
    }

    /// Writes the analytic signal of `x` for samples `lo..lo + out.len() / 2`
    /// (`lo` may be negative and the window may pass the end: zero there) as
    /// interleaved, saturated `(re, im)` i16 pairs into `out`.
    pub fn analytic_window(&self, x: &[i16], lo: isize, out: &mut [i16]) {
        let len = out.len() / 2;
        let (mut re, mut im) = (vec![0f32; len], vec![0f32; len]);
        self.analytic_window_f32(x, lo, &mut re, &mut im);
        for k in 0..len {
            out[2 * k] = saturate(re[k] as f64);
            out[2 * k + 1] = saturate(im[k] as f64);
        }
    }

    /// The analytic signal in f32, real and imaginary parts in separate
    /// slices of the same length.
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
        // Samples whose whole FIR support lies inside x take the fast path.
        let fast_lo = (margin - lo).clamp(0, len as isize) as usize;
        let fast_hi = (n - margin - lo).clamp(fast_lo as isize, len as isize) as usize;
        for k in (0..fast_lo).chain(fast_hi..len) {
            let (r, i) = self.at(x, lo + k as isize);
            re[k] = r as f32;
            im[k] = i as f32;
        }
        if fast_hi <= fast_lo {
            return;
        }
        let base = (lo + fast_lo as isize) as usize;
        let m = self.half_len;
        // The span of x the fast part reads; tap by tap over the whole row,
        // so each pass is a plain vector loop.
        let span = &x[base - m..base + (fast_hi - fast_lo) + m];
        for (taps, out) in [(&self.re_taps, &mut re[fast_lo..fast_hi]), (&self.im_taps, &mut im[fast_lo..fast_hi])] {
            out.fill(0.0);
            for &(t, w) in taps.iter() {
                let shifted = &span[(m as isize - t) as usize..];
                for (o, &s) in out.iter_mut().zip(shifted) {
                    *o += w * s as f32;
                }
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

    fn tone(f: f64, n: usize) -> Vec<i16> {
        (0..n).map(|i| (10000.0 * (2.0 * std::f64::consts::PI * f * i as f64).cos()) as i16).collect()
    }

    #[test]
    fn the_analytic_signal_of_a_cosine_is_the_complex_exponential() {
        for fir in [AnalyticFir::hilbert(15), AnalyticFir::band_limited(4.0)] {
            // Tones at fs / 4 and inside the probe's band.
            for f in [0.25, 0.23, 0.27] {
                let x = tone(f, 600);
                let mut out = vec![0i16; 2 * 200];
                fir.analytic_window(&x, 200, &mut out);
                // The band-limited filter passes off-centre tones a little weaker.
                let gain = if fir.half_len() == 15 { 1.0 } else { (-0.5 * (2.0 * std::f64::consts::PI * (f - 0.25) * 4.0f64).powi(2)).exp() };
                for k in 0..200 {
                    let ph = 2.0 * std::f64::consts::PI * f * (200 + k) as f64;
                    let (re, im) = (out[2 * k] as f64, out[2 * k + 1] as f64);
                    assert!((re - 10000.0 * gain * ph.cos()).abs() < 300.0 && (im - 10000.0 * gain * ph.sin()).abs() < 300.0, "f {f} k {k}: {re} {im}");
                }
            }
        }
    }

    #[test]
    fn the_band_limited_envelope_lasts_what_was_asked() {
        // A Gaussian pulse of sigma 2.14 samples (70 % bandwidth at fs = 4 fc),
        // its envelope widened to a FWHM of 16 samples.
        let fir = AnalyticFir::for_envelope(16.0, 2.14);
        let x: Vec<i16> = (0..400).map(|i| {
            let t = i as f64 - 200.0;
            (20000.0 * (-0.5 * (t / 2.14).powi(2)).exp() * (std::f64::consts::FRAC_PI_2 * t).cos()) as i16
        }).collect();
        let (mut re, mut im) = (vec![0f32; 400], vec![0f32; 400]);
        fir.analytic_window_f32(&x, 0, &mut re, &mut im);
        let env: Vec<f64> = re.iter().zip(&im).map(|(a, b)| ((a * a + b * b) as f64).sqrt()).collect();
        let peak = env.iter().cloned().fold(0.0, f64::max);
        let above = env.iter().filter(|&&e| e >= 0.5 * peak).count() as f64;
        assert!((above - 16.0).abs() <= 1.5, "FWHM {above} samples");
    }

    #[test]
    fn the_f32_and_i16_paths_and_the_slow_path_agree_at_the_edges() {
        for fir in [AnalyticFir::hilbert(15), AnalyticFir::band_limited(3.0)] {
            let x: Vec<i16> = (0..64).map(|i| ((i * 37) % 200) as i16 - 100).collect();
            let mut out = vec![0i16; 2 * 100];
            fir.analytic_window(&x, -20, &mut out);
            for k in 0..100 {
                let (re, im) = fir.at(&x, k as isize - 20);
                assert!((out[2 * k] as f64 - re).abs() <= 1.0 && (out[2 * k + 1] as f64 - im).abs() <= 1.0);
            }
        }
    }
}
