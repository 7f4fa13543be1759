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

/// A complex FIR turning real channel data into an analytic signal,
/// optionally at `upsample` times the data's rate: output sample
/// `i = upsample * n + p` is `sum_k x[n - k] h(k + p / upsample)` for the
/// filter's continuous kernel `h`. At `upsample` 1 this is the plain FIR.
#[derive(Debug, Clone)]
pub struct AnalyticFir {
    /// Per output phase p: `(k, weight)` taps of the real and imaginary parts.
    phases: Vec<Phase>,
    /// Largest |k| over the phases, in input samples.
    half_len: usize,
    upsample: usize,
}

#[derive(Debug, Clone, Default)]
struct Phase {
    re_taps: Vec<(isize, f32)>,
    im_taps: Vec<(isize, f32)>,
}

/// The Gaussian envelope sigma, in samples, of a two-way pulse with the given
/// -6 dB fractional bandwidth at `fc`, sampled at `fs`.
pub fn pulse_sigma_samples(fractional_bandwidth: f64, fc: f64, fs: f64) -> f64 {
    (2.0 * std::f64::consts::LN_2).sqrt() / (std::f64::consts::PI * fractional_bandwidth * fc) * fs
}

/// The Gaussian (sigma, seconds) that, convolved with the sequence's pulse,
/// makes one scatterer's envelope `fwhm_mm` long in depth; None for the
/// full band (0, or a pulse already that long).
pub fn band_limit_sigma_s(seq: &wire::sequence::SequenceDescriptor, fwhm_mm: f64) -> Option<f64> {
    if !(fwhm_mm > 0.0) {
        return None;
    }
    // One mm of depth is two mm of path, there and back.
    let target = fwhm_mm * 2.0 / (seq.speed_of_sound_m_s * 1e3) / (8.0 * std::f64::consts::LN_2).sqrt();
    let pulse = pulse_sigma_samples(seq.probe.fractional_bandwidth, seq.probe.centre_frequency_hz, 1.0);
    (target > pulse).then(|| (target * target - pulse * pulse).sqrt())
}

/// Full-band half-length of the Hilbert filter, input samples.
const HILBERT_HALF_LEN: usize = 15;

impl AnalyticFir {
    /// Samples the continuous kernel `h(t) -> (re, im)` (zero for |t| >
    /// `half_len`) into `upsample` phases; weights below 1e-7 are dropped
    /// (the zeros of a sinc).
    fn from_kernel(half_len: usize, upsample: usize, h: impl Fn(f64) -> (f64, f64)) -> AnalyticFir {
        let m = half_len as isize;
        let phases = (0..upsample)
            .map(|p| {
                let mut phase = Phase::default();
                for k in -m - 1..=m + 1 {
                    let t = k as f64 + p as f64 / upsample as f64;
                    if t.abs() > half_len as f64 {
                        continue;
                    }
                    let (re, im) = h(t);
                    if re.abs() > 1e-7 {
                        phase.re_taps.push((k, re as f32));
                    }
                    if im.abs() > 1e-7 {
                        phase.im_taps.push((k, im as f32));
                    }
                }
                phase
            })
            .collect::<Vec<_>>();
        let half_len = phases.iter().flat_map(|p| p.re_taps.iter().chain(&p.im_taps)).map(|&(k, _)| k.unsigned_abs()).max().unwrap_or(0);
        AnalyticFir { phases, half_len, upsample }
    }

    /// The full-band analytic signal: the band-limited (sinc) interpolator
    /// plus j times its Hilbert transform, `sinc(t) + j (1 - cos pi t) / (pi
    /// t)`, Hamming windowed over `half_len` samples. At whole samples this
    /// is the signal itself plus j times `2 / (pi n)` at odd `n`.
    pub fn hilbert(half_len: usize) -> AnalyticFir {
        AnalyticFir::hilbert_upsampled(half_len, 1)
    }

    fn hilbert_upsampled(half_len: usize, upsample: usize) -> AnalyticFir {
        let m = half_len as f64;
        AnalyticFir::from_kernel(half_len, upsample, |t| {
            let window = 0.54 + 0.46 * (std::f64::consts::PI * t / (m + 1.0)).cos();
            if t == 0.0 {
                return (1.0, 0.0);
            }
            let pt = std::f64::consts::PI * t;
            (window * pt.sin() / pt, window * (1.0 - pt.cos()) / pt)
        })
    }

    /// The analytic signal of the band around fs / 4 passed by a Gaussian of
    /// `sigma` samples in time (zero: [`AnalyticFir::hilbert`]): the kernel
    /// `2 g(t) exp(j pi t / 2)`, at whole samples `2 g[k] j^k`. Unit gain at
    /// the centre frequency; only valid at fs = 4 fc.
    pub fn band_limited(sigma: f64) -> AnalyticFir {
        AnalyticFir::band_limited_upsampled(sigma, 1)
    }

    fn band_limited_upsampled(sigma: f64, upsample: usize) -> AnalyticFir {
        if !(sigma.is_finite() && sigma > 0.5) {
            return AnalyticFir::hilbert_upsampled(HILBERT_HALF_LEN, upsample);
        }
        let m = (3.5 * sigma).ceil() as isize;
        let g = |t: f64| (-0.5 * (t / sigma).powi(2)).exp();
        let sum: f64 = (-m..=m).map(|k| g(k as f64)).sum();
        AnalyticFir::from_kernel(m as usize, upsample, |t| {
            let (s, c) = (std::f64::consts::FRAC_PI_2 * t).sin_cos();
            let w = 2.0 * g(t) / sum;
            (w * c, w * s)
        })
    }

    /// The band-limited filter whose envelope, for a pulse of
    /// `pulse_sigma` samples, lasts `fwhm_samples` (at half maximum); the
    /// full band when the pulse is already that long.
    pub fn for_envelope(fwhm_samples: f64, pulse_sigma: f64) -> AnalyticFir {
        AnalyticFir::for_envelope_upsampled(fwhm_samples, pulse_sigma, 1)
    }

    fn for_envelope_upsampled(fwhm_samples: f64, pulse_sigma: f64, upsample: usize) -> AnalyticFir {
        let target = fwhm_samples / (8.0 * std::f64::consts::LN_2).sqrt();
        if target <= pulse_sigma {
            AnalyticFir::hilbert_upsampled(HILBERT_HALF_LEN, upsample)
        } else {
            AnalyticFir::band_limited_upsampled((target * target - pulse_sigma * pulse_sigma).sqrt(), upsample)
        }
    }

    /// The filter for a sequence and a wanted envelope length in depth
    /// (`fwhm_mm`, 0 for the full band), its output at `upsample` times the
    /// sequence's rate. The band-limited filter needs fs = 4 fc; other
    /// sampling rates get the full band.
    pub fn for_sequence(seq: &wire::sequence::SequenceDescriptor, fwhm_mm: f64, upsample: usize) -> AnalyticFir {
        let (fs, fc) = (seq.sampling_frequency_hz, seq.probe.centre_frequency_hz);
        match band_limit_sigma_s(seq, fwhm_mm) {
            Some(sigma_s) if ((fs / fc) - 4.0).abs() < 1e-6 => AnalyticFir::band_limited_upsampled(sigma_s * fs, upsample),
            _ => AnalyticFir::hilbert_upsampled(HILBERT_HALF_LEN, upsample),
        }
    }

    /// Largest tap offset, in input samples.
    pub fn half_len(&self) -> usize {
        self.half_len
    }

    /// Output samples per input sample.
    pub fn upsample(&self) -> usize {
        self.upsample
    }

    /// The taps as flat tables, for an engine that runs the filter itself
    /// (the GPU's): per phase `[re first, re count, im first, im count]`
    /// into the offsets and weights.
    #[cfg(feature = "gpu")]
    pub(crate) fn flat_taps(&self) -> (Vec<[u32; 4]>, Vec<i32>, Vec<f32>) {
        let (mut phases, mut offsets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
        for phase in &self.phases {
            let mut entry = [0u32; 4];
            for (half, taps) in [&phase.re_taps, &phase.im_taps].into_iter().enumerate() {
                entry[2 * half] = offsets.len() as u32;
                entry[2 * half + 1] = taps.len() as u32;
                for &(k, w) in taps {
                    offsets.push(k as i32);
                    weights.push(w);
                }
            }
            phases.push(entry);
        }
        (phases, offsets, weights)
    }

    /// The analytic signal of `x` at output sample `i` (zero outside `x`), in f64.
    pub fn at(&self, x: &[i16], i: isize) -> (f64, f64) {
        let u = self.upsample as isize;
        let (n, phase) = (i.div_euclid(u), &self.phases[i.rem_euclid(u) as usize]);
        let get = |j: isize| if j >= 0 && (j as usize) < x.len() { x[j as usize] as f64 } else { 0.0 };
        let sum = |taps: &[(isize, f32)]| taps.iter().map(|&(k, w)| w as f64 * get(n - k)).sum::<f64>();
        (sum(&phase.re_taps), sum(&phase.im_taps))
    }

    /// Writes the analytic signal of `x` for output samples `lo..lo +
    /// out.len() / 2` (`lo` may be negative and the window may pass the end:
    /// zero there) as interleaved, saturated `(re, im)` i16 pairs into `out`.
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
        let u = self.upsample as isize;
        let n = x.len() as isize;
        let margin = self.half_len as isize;
        for (p, phase) in self.phases.iter().enumerate() {
            // This phase's outputs: j = first, first + u, ...; output j reads
            // around input sample (lo + j - p) / u.
            let first = (p as isize - lo).rem_euclid(u) as usize;
            if first >= len {
                continue;
            }
            let count = (len - first).div_ceil(self.upsample);
            let n0 = (lo + first as isize - p as isize) / u;
            // Outputs whose whole FIR support lies inside x take the fast path.
            let fast_lo = (margin - n0).clamp(0, count as isize) as usize;
            let fast_hi = (n - margin - n0).clamp(fast_lo as isize, count as isize) as usize;
            for c in (0..fast_lo).chain(fast_hi..count) {
                let (r, i) = self.at(x, lo + (first + c * self.upsample) as isize);
                re[first + c * self.upsample] = r as f32;
                im[first + c * self.upsample] = i as f32;
            }
            if fast_hi <= fast_lo {
                continue;
            }
            let base = (n0 + fast_lo as isize) as usize;
            let m = self.half_len;
            // The span of x the fast part reads; tap by tap over the whole
            // row, so each pass is a plain vector loop when not upsampled.
            // Converted to f32 once, not once per tap.
            let span: Vec<f32> = x[base - m..base + (fast_hi - fast_lo) + m].iter().map(|&v| v as f32).collect();
            let start = first + fast_lo * self.upsample;
            for (taps, out) in [(&phase.re_taps, &mut re[..len]), (&phase.im_taps, &mut im[..len])] {
                let out = &mut out[start..];
                let outputs = fast_hi - fast_lo;
                if self.upsample == 1 {
                    let out = &mut out[..outputs];
                    out.fill(0.0);
                    for &(t, w) in taps.iter() {
                        let shifted = &span[(m as isize - t) as usize..];
                        for (o, &s) in out.iter_mut().zip(shifted) {
                            *o += w * s;
                        }
                    }
                } else {
                    for o in out.iter_mut().step_by(self.upsample).take(outputs) {
                        *o = 0.0;
                    }
                    for &(t, w) in taps.iter() {
                        let shifted = &span[(m as isize - t) as usize..];
                        for (o, &s) in out.iter_mut().step_by(self.upsample).take(outputs).zip(shifted) {
                            *o += w * s;
                        }
                    }
                }
            }
        }
    }
}

/// The analytic signal from complex baseband (IQ) channel data, at
/// `upsample` times the IQ rate: the baseband is interpolated by a Lanczos
/// kernel (a windowed sinc, 8 samples either side), then rotated back up by
/// the demodulation frequency, `a(t) = iq(t) exp(j 2 pi f_demod t)`, with
/// t counted from the first sample (as PyMUST's `rf2iq` and most scanners
/// demodulate). Interpolating the smooth baseband and rotating after is
/// what keeps the phase right: interpolating the rotated samples at the IQ
/// rate (often one sample a period) would not.
#[derive(Debug, Clone)]
pub struct IqInterpolator {
    /// Per output phase: real kernel taps `(k, weight)` on iq[n - k].
    phases: Vec<Vec<(isize, f32)>>,
    half_len: usize,
    upsample: usize,
    /// Demodulation frequency in cycles per output sample.
    cycles_per_sample: f64,
    /// `exp(j 2 pi f t)` over the plan's window, so frames compute no sines.
    rotation: Vec<[f32; 2]>,
    rotation_lo: isize,
}

/// Lanczos lobes of the baseband interpolator.
const LANCZOS_A: usize = 8;

impl IqInterpolator {
    /// `demodulation_hz` and `iq_rate_hz` from the data; output at
    /// `upsample` x the IQ rate; `window` (first output sample, length) is
    /// where the rotation is tabulated. With `band_limit_sigma_s` the
    /// baseband is smoothed by that Gaussian instead (the same band limit
    /// the RF path's band-limited filter applies around fc; a Gaussian of a
    /// sample or more is itself an exact-enough interpolator).
    pub fn new(demodulation_hz: f64, iq_rate_hz: f64, upsample: usize, window: (isize, usize), band_limit_sigma_s: Option<f64>) -> IqInterpolator {
        let a = LANCZOS_A as f64;
        let sinc = |t: f64| if t == 0.0 { 1.0 } else { (std::f64::consts::PI * t).sin() / (std::f64::consts::PI * t) };
        let sigma = band_limit_sigma_s.map(|s| (s * iq_rate_hz).max(1.0));
        let m = match sigma {
            Some(s) => (3.5 * s).ceil() as isize,
            None => LANCZOS_A as isize,
        };
        let kernel = |t: f64| match sigma {
            Some(s) => (-0.5 * (t / s).powi(2)).exp(),
            None if t.abs() < a => sinc(t) * sinc(t / a),
            None => 0.0,
        };
        let phases = (0..upsample)
            .map(|p| {
                let taps: Vec<(isize, f64)> = (-m..=m).map(|k| (k, kernel(k as f64 + p as f64 / upsample as f64))).collect();
                // Unit gain at every phase (exact for the Lanczos kernel up
                // to rounding; the Gaussian's normalisation).
                let sum: f64 = taps.iter().map(|t| t.1).sum();
                taps.into_iter().filter(|t| t.1.abs() > 1e-7 * sum.abs()).map(|(k, w)| (k, (w / sum) as f32)).collect()
            })
            .collect();
        let cycles_per_sample = demodulation_hz / (iq_rate_hz * upsample as f64);
        let rotation = (0..window.1).map(|k| rotation_at(cycles_per_sample, window.0 + k as isize)).collect();
        IqInterpolator { phases, half_len: m as usize, upsample, cycles_per_sample, rotation, rotation_lo: window.0 }
    }

    pub fn half_len(&self) -> usize {
        self.half_len
    }

    /// The analytic signal at output sample `i` of interleaved `(re, im)`
    /// baseband `iq` (zero outside it), in f64.
    pub fn at(&self, iq: &[f32], i: isize) -> (f64, f64) {
        let u = self.upsample as isize;
        let (n, taps) = (i.div_euclid(u), &self.phases[i.rem_euclid(u) as usize]);
        let len = (iq.len() / 2) as isize;
        let (mut re, mut im) = (0.0, 0.0);
        for &(k, w) in taps {
            let j = n - k;
            if j >= 0 && j < len {
                re += w as f64 * iq[2 * j as usize] as f64;
                im += w as f64 * iq[2 * j as usize + 1] as f64;
            }
        }
        let [c, s] = rotation_at(self.cycles_per_sample, i).map(f64::from);
        (re * c - im * s, re * s + im * c)
    }

    /// Output samples `lo..lo + re.len()` into `re` and `im`.
    pub fn analytic_window_f32(&self, iq: &[f32], lo: isize, re: &mut [f32], im: &mut [f32]) {
        let len = re.len().min(im.len());
        let u = self.upsample as isize;
        let n_in = (iq.len() / 2) as isize;
        let m = self.half_len as isize;
        for k in 0..len {
            let i = lo + k as isize;
            let n = i.div_euclid(u);
            let (mut br, mut bi) = (0f32, 0f32);
            let taps = &self.phases[i.rem_euclid(u) as usize];
            if n - m >= 0 && n + m < n_in {
                for &(t, w) in taps {
                    let j = (n - t) as usize;
                    br += w * iq[2 * j];
                    bi += w * iq[2 * j + 1];
                }
            } else {
                for &(t, w) in taps {
                    let j = n - t;
                    if j >= 0 && j < n_in {
                        br += w * iq[2 * j as usize];
                        bi += w * iq[2 * j as usize + 1];
                    }
                }
            }
            let at = i - self.rotation_lo;
            let [c, s] = if at >= 0 && (at as usize) < self.rotation.len() { self.rotation[at as usize] } else { rotation_at(self.cycles_per_sample, i) };
            re[k] = br * c - bi * s;
            im[k] = br * s + bi * c;
        }
    }
}

fn rotation_at(cycles_per_sample: f64, i: isize) -> [f32; 2] {
    // The fractional cycle first, so that late samples keep their precision.
    let cycles = (cycles_per_sample * i as f64).rem_euclid(1.0);
    let (s, c) = (2.0 * std::f64::consts::PI * cycles).sin_cos();
    [c as f32, s as f32]
}

/// Demodulates an RF frame (`[event][channel][sample]`) to complex
/// baseband at `demodulation_hz`, low-passed and kept every `decimation`-th
/// sample, as a scanner or PyMUST's `rf2iq` would: `iq[m] = 2 lowpass(x(t)
/// exp(-j 2 pi f t))` at `t = m decimation / fs`. Returns the IQ sequence
/// (same events, the IQ rate and sample count) and the `(re, im)` pairs.
/// The low-pass is a Hamming-windowed sinc at 0.45 of the IQ rate, so the
/// decimated baseband does not alias for bands up to 90 % of it.
pub fn demodulate(
    seq: &wire::sequence::SequenceDescriptor,
    rf: &[i16],
    demodulation_hz: f64,
    decimation: usize,
) -> (wire::sequence::SequenceDescriptor, Vec<f32>) {
    let decimation = decimation.max(1);
    let ns = seq.n_samples as usize;
    let n_out = ns.div_ceil(decimation);
    let cutoff = 0.45 / decimation as f64;
    let half = 8 * decimation as isize;
    let taps: Vec<f64> = (-half..=half)
        .map(|k| {
            let t = k as f64;
            let sinc = if k == 0 { 2.0 * cutoff } else { (2.0 * std::f64::consts::PI * cutoff * t).sin() / (std::f64::consts::PI * t) };
            sinc * (0.54 + 0.46 * (std::f64::consts::PI * t / (half + 1) as f64).cos())
        })
        .collect();
    let gain = 2.0 / taps.iter().sum::<f64>();
    let w = 2.0 * std::f64::consts::PI * demodulation_hz / seq.sampling_frequency_hz;
    let mut iq = vec![0f32; rf.len() / ns * n_out * 2];
    for (row, out) in rf.chunks_exact(ns).zip(iq.chunks_exact_mut(2 * n_out)) {
        for m in 0..n_out {
            let centre = (m * decimation) as isize;
            let (mut re, mut im) = (0.0, 0.0);
            for (j, &h) in taps.iter().enumerate() {
                let n = centre + j as isize - half;
                if n < 0 || n >= ns as isize {
                    continue;
                }
                let x = row[n as usize] as f64 * h;
                let (s, c) = (w * n as f64).sin_cos();
                re += x * c;
                im -= x * s;
            }
            out[2 * m] = (re * gain) as f32;
            out[2 * m + 1] = (im * gain) as f32;
        }
    }
    let mut iq_seq = seq.clone();
    iq_seq.sampling_frequency_hz = seq.sampling_frequency_hz / decimation as f64;
    iq_seq.n_samples = n_out as u32;
    (iq_seq.sealed(), iq)
}

/// Rounds half away from zero and saturates to i16, without a libm call
/// (`round` is not inlined where SSE4.1 is not enabled, and costs a call
/// per sample).
#[inline]
pub(crate) fn saturate_f32(v: f32) -> i16 {
    let r = if v >= 0.0 { v + 0.5 } else { v - 0.5 };
    r.clamp(i16::MIN as f32, i16::MAX as f32) as i16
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
    fn upsampling_reads_between_samples_far_better_than_linear_interpolation() {
        // A tone near the top of the probe's band (1.3 fc at fs = 4 fc).
        let f = 0.325;
        let x = tone(f, 800);
        let exact = |t: f64| {
            let ph = 2.0 * std::f64::consts::PI * f * t;
            (10000.0 * ph.cos(), 10000.0 * ph.sin())
        };
        let mut worst = [0f64; 2];
        for (slot, fir) in [AnalyticFir::hilbert(15), AnalyticFir::hilbert_upsampled(15, 4)].into_iter().enumerate() {
            let u = fir.upsample();
            let (mut re, mut im) = (vec![0f32; 400 * u], vec![0f32; 400 * u]);
            fir.analytic_window_f32(&x, 200 * u as isize, &mut re, &mut im);
            for k in 0..1000 {
                // Linear interpolation at t = 300.37 + 0.0731 k input samples.
                let t = 300.37 + 0.0731 * k as f64;
                let pos = (t - 200.0) * u as f64;
                let (i, w) = (pos.floor() as usize, pos - pos.floor());
                let (r, q) = (re[i] as f64 * (1.0 - w) + re[i + 1] as f64 * w, im[i] as f64 * (1.0 - w) + im[i + 1] as f64 * w);
                let (er, eq) = exact(t);
                worst[slot] = worst[slot].max(((r - er).powi(2) + (q - eq).powi(2)).sqrt() / 10000.0);
            }
            // The phases agree with the slow path, edges included.
            for k in [0, 1, 2, 3, 401, 1598, 1599] {
                let i = k as isize - 2;
                let mut r = vec![0f32; 1];
                let mut q = vec![0f32; 1];
                fir.analytic_window_f32(&x, i, &mut r, &mut q);
                let (sr, sq) = fir.at(&x, i);
                assert!((r[0] as f64 - sr).abs() < 0.5 && (q[0] as f64 - sq).abs() < 0.5, "upsample {u}, sample {i}");
            }
        }
        assert!(worst[0] > 0.1, "linear at 4 samples a period errs by {:.3} of the amplitude", worst[0]);
        // Linear interpolation errs by about 1 - cos(phase step / 2): a
        // quarter of the step squared, 16 times less at 4 times the rate.
        assert!(worst[1] < worst[0] / 10.0 && worst[1] < 0.04, "upsampled: {:.4}, linear: {:.4}", worst[1], worst[0]);
    }

    #[test]
    fn iq_interpolation_gives_back_the_analytic_signal() {
        // Demodulated at fc and kept at fc (one sample a period), then
        // brought back to 4 fc: the tone's analytic signal again.
        let fs = 4.0;
        for f in [0.25, 0.2, 0.3] {
            let x = tone(f, 1200);
            let seq = wire::sequence::SequenceDescriptor {
                id: 0,
                probe: wire::sequence::ProbeGeometry {
                    name: "one".into(),
                    element_positions_mm: vec![[0.0; 3]],
                    element_size_mm: [0.3, 0.3],
                    centre_frequency_hz: 1.0,
                    fractional_bandwidth: 0.7,
                },
                sampling_frequency_hz: fs,
                speed_of_sound_m_s: 1540.0,
                t0_s: 0.0,
                n_samples: 1200,
                n_channels: 1,
                events: Vec::new(),
                volume_rate_hz: 1.0,
                pulse_interval_s: 1.0,
            };
            let (iq_seq, iq) = demodulate(&seq, &x, 1.0, 4);
            assert_eq!((iq_seq.n_samples, iq_seq.sampling_frequency_hz), (300, 1.0));
            let interp = IqInterpolator::new(1.0, 1.0, 4, (400, 400), None);
            let (mut re, mut im) = (vec![0f32; 400], vec![0f32; 400]);
            interp.analytic_window_f32(&iq, 400, &mut re, &mut im);
            for k in 0..400 {
                let ph = 2.0 * std::f64::consts::PI * f * (400 + k) as f64;
                let (er, eq) = (10000.0 * ph.cos(), 10000.0 * ph.sin());
                let err = ((re[k] as f64 - er).powi(2) + (im[k] as f64 - eq).powi(2)).sqrt();
                assert!(err < 150.0, "f {f} sample {k}: ({}, {}) against ({er:.0}, {eq:.0})", re[k], im[k]);
                let (sr, sq) = interp.at(&iq, 400 + k as isize);
                assert!((sr - re[k] as f64).abs() < 0.5 && (sq - im[k] as f64).abs() < 0.5);
            }
        }
    }

    #[test]
    fn the_band_limited_envelope_lasts_what_was_asked() {
        // A Gaussian pulse of sigma 2.14 samples (70 % bandwidth at fs = 4 fc),
        // its envelope widened to a FWHM of 16 samples.
        let fir = AnalyticFir::for_envelope(16.0, 2.14);
        let x: Vec<i16> = (0..400)
            .map(|i| {
                let t = i as f64 - 200.0;
                (20000.0 * (-0.5 * (t / 2.14).powi(2)).exp() * (std::f64::consts::FRAC_PI_2 * t).cos()) as i16
            })
            .collect();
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
