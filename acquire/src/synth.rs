//! RF synthesis from point scatterers.
//!
//! Each scatterer's echo on each element is a band-limited two-way pulse
//! (Gaussian-windowed cosine at the centre frequency, the probe's fractional
//! bandwidth) delayed by the plane wave's arrival at the scatterer plus the
//! return path to the element, weighted by the transmit field (the plane wave
//! exists under the aperture and fades outside it), the element's obliquity,
//! 1/r spreading and attenuation. Pulses are read from a table at 1/256 of a
//! sample so that no trigonometry runs per echo. Thermal noise is white and
//! Gaussian, added before quantisation to i16.

use crate::phantom::Phantom;
use rand::rngs::SmallRng;
use rayon::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use wire::ProbeMm;
use wire::config::{Phantom as PhantomConfig, Scanner as ScannerConfig};
use wire::sequence::SequenceDescriptor;

/// Pulse taps either side of the delay; 16 in all.
const TAPS: usize = 16;
const TAPS_BEFORE: i64 = 7;
/// Fractional-delay resolution of the pulse table.
const PHASES: usize = 256;
const NOISE_LEN: usize = 1 << 20;

/// The scatterers of one frame as every element sees them, before each
/// element's own path: structure of arrays, for vector loads.
#[derive(Default)]
struct Echoes {
    x: Vec<f32>,
    y: Vec<f32>,
    z2: Vec<f32>,
    /// Reflectivity x transmit field x attenuation x depth (for z / r).
    weight: Vec<f32>,
    tx_samples: Vec<f32>,
}

impl Echoes {
    fn clear(&mut self) {
        for v in [&mut self.x, &mut self.y, &mut self.z2, &mut self.weight, &mut self.tx_samples] {
            v.clear();
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }
}

/// The planned synthesiser: tables built once, buffers reused every frame.
pub struct Synthesiser {
    elements_mm: Vec<[f32; 3]>,
    n_samples: usize,
    samples_per_mm: f64,
    t0_samples: f64,
    depth_limit_mm: f64,
    pulse: Vec<f32>,
    /// Aperture half-extents and the edge width of the transmit field.
    half_aperture_mm: [f64; 2],
    wavelength_mm: f64,
    /// Amplitude attenuation per mm of path, nepers.
    attenuation_np_mm: f64,
    accumulator: Vec<f32>,
    echoes: Echoes,
    noise: Vec<i16>,
    noise_offsets: Vec<usize>,
    peak_fraction: f64,
    gain: Option<f32>,
    seed: u64,
}

impl Synthesiser {
    pub fn plan(seq: &SequenceDescriptor, scanner: &ScannerConfig, phantom: &PhantomConfig, seed: u64) -> Synthesiser {
        let fs = seq.sampling_frequency_hz;
        let fc = seq.probe.centre_frequency_hz;
        // Gaussian envelope whose spectrum is fractional_bandwidth wide at -6 dB.
        let bandwidth_hz = seq.probe.fractional_bandwidth * fc;
        let sigma_s = (2.0 * std::f64::consts::LN_2).sqrt() / (std::f64::consts::PI * bandwidth_hz);
        let mut pulse = vec![0f32; PHASES * TAPS];
        for ph in 0..PHASES {
            let frac = ph as f64 / PHASES as f64;
            for k in 0..TAPS {
                let t = (k as f64 - TAPS_BEFORE as f64 - frac) / fs;
                pulse[ph * TAPS + k] = ((-0.5 * (t / sigma_s).powi(2)).exp() * (2.0 * std::f64::consts::PI * fc * t).cos()) as f32;
            }
        }
        let aperture = crate::probe::aperture_mm(&seq.probe);
        let n = seq.n_channels as usize * seq.n_samples as usize * seq.events.len();
        let c_mm_s = seq.speed_of_sound_m_s * 1e3;
        let samples_per_mm = fs / c_mm_s;
        // Deepest scatterer whose pulse still fits in the record.
        let depth_limit_mm = 0.5 * (seq.n_samples as f64 - TAPS as f64) / samples_per_mm;
        // White Gaussian noise, drawn once; each frame reads it from random places.
        let rms = scanner.peak_fraction_of_full_scale * i16::MAX as f64 * 10f64.powf(scanner.channel_noise_db / 20.0);
        let mut rng = SmallRng::seed_from_u64(seed ^ 0x5eed_0f_4015e);
        let noise = (0..NOISE_LEN)
            .map(|_| {
                let g: f64 = StandardNormal.sample(&mut rng);
                (g * rms).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
            })
            .collect();
        Synthesiser {
            elements_mm: seq.probe.element_positions_mm.clone(),
            n_samples: seq.n_samples as usize,
            samples_per_mm,
            t0_samples: seq.t0_s * fs,
            depth_limit_mm,
            pulse,
            half_aperture_mm: [0.5 * aperture[0], 0.5 * aperture[1]],
            wavelength_mm: seq.wavelength_mm(),
            attenuation_np_mm: phantom.attenuation_db_mhz_cm * fc * 1e-6 / 10.0 / 20.0 * std::f64::consts::LN_10,
            accumulator: vec![0.0; n],
            echoes: Echoes::default(),
            noise,
            noise_offsets: Vec::new(),
            peak_fraction: scanner.peak_fraction_of_full_scale,
            gain: None,
            seed,
        }
    }

    /// The plane wave's amplitude at a point: full under the aperture,
    /// fading over a diffraction-widened edge outside it.
    fn transmit_field(&self, x: f64, y: f64, z: f64) -> f64 {
        let edge = |u: f64, half: f64, width: f64| {
            let s = 0.5 * self.wavelength_mm.max(z * self.wavelength_mm / width);
            1.0 / (1.0 + ((u.abs() - half) / s).exp())
        };
        let [hx, hy] = self.half_aperture_mm;
        edge(x, hx, 2.0 * hx) * edge(y, hy, 2.0 * hy)
    }

    /// The echoes of every scatterer the plane wave reaches, summed per
    /// channel into the accumulator.
    fn echo_sum(&mut self, phantom: &Phantom, offset: ProbeMm) {
        self.accumulator.fill(0.0);
        let ns = self.n_samples;
        let [ox, oy, oz] = offset.0;
        // The scatterers the plane wave reaches, with what does not depend on
        // the element computed once.
        self.echoes.clear();
        for (p, &refl) in phantom.positions_mm.iter().zip(&phantom.reflectivity) {
            let (x, y, z) = (p[0] as f64 + ox, p[1] as f64 + oy, p[2] as f64 + oz);
            if z < 0.5 || z > self.depth_limit_mm {
                continue;
            }
            let tx = self.transmit_field(x, y, z);
            if tx < 1e-2 {
                continue;
            }
            // Attenuation over the path down and back (2 z to within the
            // aperture's size: a fraction of a dB).
            let a = refl as f64 * tx * (-2.0 * z * self.attenuation_np_mm).exp();
            let e = &mut self.echoes;
            e.x.push(x as f32);
            e.y.push(y as f32);
            e.z2.push((z * z) as f32);
            e.weight.push((a * z) as f32);
            e.tx_samples.push((z * self.samples_per_mm - self.t0_samples) as f32);
        }
        // Rows are independent: split the elements between the workers.
        let rows_per_task = self.elements_mm.len().div_ceil(rayon::current_num_threads() * 4).max(1);
        let (echoes, pulse, spm) = (&self.echoes, &self.pulse, self.samples_per_mm as f32);
        self.elements_mm
            .par_chunks(rows_per_task)
            .zip(self.accumulator.par_chunks_mut(rows_per_task * ns))
            .for_each(|(elements, acc)| add_echoes(elements, echoes, pulse, spm, ns, acc));
    }

    /// Sets the receive gain from the echoes at `offset` (the start: the
    /// strongest echo goes to the configured share of full scale) and touches
    /// every buffer, so that the first real frame costs what any frame costs.
    /// Without it, the first frame synthesised sets the gain.
    pub fn calibrate(&mut self, phantom: &Phantom, offset: ProbeMm) {
        self.echo_sum(phantom, offset);
        self.gain = Some(peak_gain(&self.accumulator, self.peak_fraction));
    }

    /// Synthesises one frame into `rf` with the phantom shifted by `offset`
    /// (phantom frame to probe frame).
    pub fn synthesise(&mut self, phantom: &Phantom, offset: ProbeMm, frame: u64, rf: &mut [i16]) {
        self.echo_sum(phantom, offset);
        let ns = self.n_samples;
        let gain = *self.gain.get_or_insert_with(|| peak_gain(&self.accumulator, self.peak_fraction));
        // Each channel reads the noise table from a random place each frame,
        // so noise is independent between channels and frames.
        let mut rng = SmallRng::seed_from_u64(self.seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ frame);
        let mask = NOISE_LEN - 1;
        self.noise_offsets.clear();
        self.noise_offsets.extend((0..rf.len() / ns).map(|_| rng.random::<u32>() as usize & mask));
        let rows_per_task = (rf.len() / ns).div_ceil(rayon::current_num_threads() * 4).max(1);
        let (noise, offsets, acc) = (&self.noise, &self.noise_offsets, &self.accumulator);
        rf.par_chunks_mut(rows_per_task * ns)
            .zip(acc.par_chunks(rows_per_task * ns))
            .zip(offsets.par_chunks(rows_per_task))
            .for_each(|((rf, acc), offsets)| quantise(acc, noise, offsets, gain, ns, rf));
    }

    /// Scatterers the last frame synthesised.
    pub fn echoes_last_frame(&self) -> usize {
        self.echoes.len()
    }

    /// Samples per mm of path (fs / c).
    pub fn samples_per_mm(&self) -> f64 {
        self.samples_per_mm
    }
}

/// The gain that puts the strongest echo at `peak_fraction` of i16 full scale.
fn peak_gain(acc: &[f32], peak_fraction: f64) -> f32 {
    let peak = acc.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    (peak_fraction * i16::MAX as f64 / peak as f64) as f32
}

/// Adds every echo to every channel row. Element outer, scatterer inner:
/// one channel row stays in L1 while every echo is added to it. Echoes go in
/// blocks: first the block's delays and weights, eight lanes at a time, then
/// its 16-tap multiply-adds into the row.
fn add_echoes(elements: &[[f32; 3]], echoes: &Echoes, pulse: &[f32], spm: f32, ns: usize, acc: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::add_echoes(elements, echoes, pulse, spm, ns, acc) };
    }
    add_echoes_portable(elements, echoes, pulse, spm, ns, acc)
}

/// Where one echo lands on one element: first sample, pulse phase, weight.
/// Echoes whose pulse would not fit the record get no weight.
#[inline(always)]
fn landing(x: f32, y: f32, z2: f32, weight: f32, tx: f32, el: &[f32; 3], spm: f32, last_start: f32) -> (usize, usize, f32) {
    let (dx, dy) = (x - el[0], y - el[1]);
    let r2 = dx * dx + dy * dy + z2;
    let first = tx + r2.sqrt() * spm - TAPS_BEFORE as f32;
    let w = if (0.0..=last_start).contains(&first) { weight / r2 } else { 0.0 };
    let first = first.clamp(0.0, last_start);
    let n0 = first as usize;
    (n0, (((first - n0 as f32) * PHASES as f32) as usize).min(PHASES - 1), w)
}

fn add_echoes_portable(elements: &[[f32; 3]], e: &Echoes, pulse: &[f32], spm: f32, ns: usize, acc: &mut [f32]) {
    let last_start = (ns - TAPS) as f32;
    for (el, row) in elements.iter().zip(acc.chunks_exact_mut(ns)) {
        for i in 0..e.len() {
            let (n0, ph, w) = landing(e.x[i], e.y[i], e.z2[i], e.weight[i], e.tx_samples[i], el, spm, last_start);
            let taps = &pulse[ph * TAPS..ph * TAPS + TAPS];
            for (d, t) in row[n0..n0 + TAPS].iter_mut().zip(taps) {
                *d += w * t;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Echoes, PHASES, TAPS, TAPS_BEFORE, landing};
    use std::arch::x86_64::*;

    const BLOCK: usize = 64;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn add_echoes(elements: &[[f32; 3]], e: &Echoes, pulse: &[f32], spm: f32, ns: usize, acc: &mut [f32]) {
        let mut start = [0i32; BLOCK];
        let mut phase = [0i32; BLOCK];
        let mut weight = [0f32; BLOCK];
        let last_start = (ns - TAPS) as f32;
        let n = e.len();
        for (el, row) in elements.iter().zip(acc.chunks_exact_mut(ns)) {
            let mut b0 = 0;
            while b0 < n {
                let len = BLOCK.min(n - b0);
                let mut i = 0;
                // SAFETY: every load reads [b0 + i, b0 + i + 8) < n of arrays
                // of length n; stores go to the block arrays at i + 8 <= BLOCK.
                unsafe {
                    while i + 8 <= len {
                        let k = b0 + i;
                        let dx = _mm256_sub_ps(_mm256_loadu_ps(e.x.as_ptr().add(k)), _mm256_set1_ps(el[0]));
                        let dy = _mm256_sub_ps(_mm256_loadu_ps(e.y.as_ptr().add(k)), _mm256_set1_ps(el[1]));
                        let r2 = _mm256_fmadd_ps(dx, dx, _mm256_fmadd_ps(dy, dy, _mm256_loadu_ps(e.z2.as_ptr().add(k))));
                        // 1/r by rsqrt and one Newton step (22 bits: 1/4000
                        // of a sample at 45 mm).
                        let rs0 = _mm256_rsqrt_ps(r2);
                        let t = _mm256_mul_ps(_mm256_mul_ps(r2, rs0), rs0);
                        let rs = _mm256_mul_ps(rs0, _mm256_fnmadd_ps(_mm256_set1_ps(0.5), t, _mm256_set1_ps(1.5)));
                        let first = _mm256_fmadd_ps(
                            _mm256_mul_ps(r2, rs),
                            _mm256_set1_ps(spm),
                            _mm256_sub_ps(_mm256_loadu_ps(e.tx_samples.as_ptr().add(k)), _mm256_set1_ps(TAPS_BEFORE as f32)),
                        );
                        let inside = _mm256_and_ps(
                            _mm256_cmp_ps::<_CMP_GE_OQ>(first, _mm256_setzero_ps()),
                            _mm256_cmp_ps::<_CMP_LE_OQ>(first, _mm256_set1_ps(last_start)),
                        );
                        let f = _mm256_min_ps(_mm256_max_ps(first, _mm256_setzero_ps()), _mm256_set1_ps(last_start));
                        let n0 = _mm256_cvttps_epi32(f);
                        let frac = _mm256_sub_ps(f, _mm256_cvtepi32_ps(n0));
                        let ph = _mm256_min_epi32(
                            _mm256_cvttps_epi32(_mm256_mul_ps(frac, _mm256_set1_ps(PHASES as f32))),
                            _mm256_set1_epi32(PHASES as i32 - 1),
                        );
                        let w = _mm256_mul_ps(_mm256_mul_ps(_mm256_loadu_ps(e.weight.as_ptr().add(k)), rs), rs);
                        _mm256_storeu_si256(start.as_mut_ptr().add(i) as *mut __m256i, n0);
                        _mm256_storeu_si256(phase.as_mut_ptr().add(i) as *mut __m256i, ph);
                        _mm256_storeu_ps(weight.as_mut_ptr().add(i), _mm256_and_ps(w, inside));
                        i += 8;
                    }
                }
                for j in i..len {
                    let k = b0 + j;
                    let (n0, ph, w) = landing(e.x[k], e.y[k], e.z2[k], e.weight[k], e.tx_samples[k], el, spm, last_start);
                    (start[j], phase[j], weight[j]) = (n0 as i32, ph as i32, w);
                }
                for j in 0..len {
                    // SAFETY: start is clamped to [0, ns - TAPS] and phase to
                    // [0, PHASES), so both 16-float windows are in bounds.
                    unsafe {
                        let p = row.as_mut_ptr().add(start[j] as usize);
                        let t = pulse.as_ptr().add(phase[j] as usize * TAPS);
                        let w = _mm256_set1_ps(weight[j]);
                        _mm256_storeu_ps(p, _mm256_fmadd_ps(w, _mm256_loadu_ps(t), _mm256_loadu_ps(p)));
                        _mm256_storeu_ps(p.add(8), _mm256_fmadd_ps(w, _mm256_loadu_ps(t.add(8)), _mm256_loadu_ps(p.add(8))));
                    }
                }
                b0 += len;
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn quantise(acc: &[f32], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
        let mask = noise.len() - 1;
        let g = _mm256_set1_ps(gain);
        for ((out, acc), &start) in rf.chunks_exact_mut(ns).zip(acc.chunks_exact(ns)).zip(offsets) {
            let mut i = 0;
            // Sixteen samples at a time where the noise table does not wrap;
            // cvtps rounds to nearest even and packs saturates to i16.
            while i + 16 <= ns {
                let s = (start + i) & mask;
                if s + 16 > noise.len() {
                    break;
                }
                // SAFETY: i + 16 <= ns bounds acc and out; s + 16 <= noise.len().
                unsafe {
                    let z = _mm256_loadu_si256(noise.as_ptr().add(s) as *const __m256i);
                    let z_lo = _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm256_castsi256_si128(z)));
                    let z_hi = _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm256_extracti128_si256::<1>(z)));
                    let lo = _mm256_cvtps_epi32(_mm256_fmadd_ps(_mm256_loadu_ps(acc.as_ptr().add(i)), g, z_lo));
                    let hi = _mm256_cvtps_epi32(_mm256_fmadd_ps(_mm256_loadu_ps(acc.as_ptr().add(i + 8)), g, z_hi));
                    // packs works per 128-bit lane: put the halves back in order.
                    let packed = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(lo, hi));
                    _mm256_storeu_si256(out.as_mut_ptr().add(i) as *mut __m256i, packed);
                }
                i += 16;
            }
            super::quantise_row(&acc[i..], noise, start + i, gain, &mut out[i..]);
        }
    }
}

/// Gain, noise, rounding to i16. Each channel reads the noise table from its
/// own offset.
fn quantise(acc: &[f32], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::quantise(acc, noise, offsets, gain, ns, rf) };
    }
    quantise_portable(acc, noise, offsets, gain, ns, rf)
}

fn quantise_portable(acc: &[f32], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
    for ((out, acc), &start) in rf.chunks_exact_mut(ns).zip(acc.chunks_exact(ns)).zip(offsets) {
        quantise_row(acc, noise, start, gain, out);
    }
}

/// One row (or the tail of one), reading noise from `start` on, wrapping.
fn quantise_row(acc: &[f32], noise: &[i16], start: usize, gain: f32, out: &mut [i16]) {
    let mask = noise.len() - 1;
    for (i, (o, a)) in out.iter_mut().zip(acc).enumerate() {
        let v = a * gain + noise[(start + i) & mask] as f32;
        *o = v.clamp(i16::MIN as f32, i16::MAX as f32).round_ties_even() as i16;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::Phantom;
    use wire::config::{Pipeline, Probe, Sequence};

    fn one_point(at: [f32; 3]) -> Phantom {
        Phantom {
            landmark_centre_mm: ProbeMm([at[0] as f64, at[1] as f64, at[2] as f64]),
            landmark_radius_mm: 0.0,
            positions_mm: vec![at],
            reflectivity: vec![1.0],
            n_landmark: 1,
        }
    }

    #[test]
    fn a_point_echo_arrives_at_its_time_of_flight_on_every_element() {
        let cfg = Pipeline::default();
        let seq = crate::sequence::plane_wave(&crate::probe::matrix(&Probe::default()), &Sequence::default());
        let scanner = ScannerConfig { channel_noise_db: -120.0, ..ScannerConfig::default() };
        let mut s = Synthesiser::plan(&seq, &scanner, &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        let p = [1.0f32, -0.5, 20.0];
        s.synthesise(&one_point(p), ProbeMm::ZERO, 0, &mut rf);
        let ns = seq.n_samples as usize;
        for e in [0usize, 500, 1023] {
            let el = seq.probe.element_positions_mm[e];
            let r = (((p[0] - el[0]).powi(2) + (p[1] - el[1]).powi(2) + p[2].powi(2)) as f64).sqrt();
            let expected = (p[2] as f64 + r) * s.samples_per_mm();
            let row = &rf[e * ns..(e + 1) * ns];
            let (peak, _) = row.iter().enumerate().max_by_key(|(_, v)| v.unsigned_abs()).unwrap();
            assert!((peak as f64 - expected).abs() <= 1.0, "element {e}: peak {peak}, expected {expected}");
        }
        // The receive gain puts the strongest echo at the chosen share of full scale.
        let max = rf.iter().map(|v| v.unsigned_abs()).max().unwrap() as f64;
        assert!((max / 32767.0 - 0.25).abs() < 0.01, "{max}");
    }

    #[test]
    fn the_vector_kernel_matches_the_portable_one() {
        let cfg = Pipeline::default();
        let seq = crate::sequence::plane_wave(&crate::probe::matrix(&Probe::default()), &Sequence::default());
        let probe = crate::probe::matrix(&Probe::default());
        let phantom = Phantom::generate(&cfg.phantom, &probe, &cfg.motion, 45.0, 3);
        let mut s = Synthesiser::plan(&seq, &cfg.scanner, &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        s.synthesise(&phantom, ProbeMm([0.3, -0.2, 0.1]), 0, &mut rf);
        let ns = seq.n_samples as usize;
        let mut reference = vec![0f32; s.accumulator.len()];
        add_echoes_portable(&s.elements_mm, &s.echoes, &s.pulse, s.samples_per_mm as f32, ns, &mut reference);
        let peak = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = reference.iter().zip(&s.accumulator).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(s.echoes.len() > 200, "{}", s.echoes.len());
        // Within one step of the 1/256-sample pulse table (the rsqrt path can
        // round a delay into the neighbouring step): 0.5% of the peak.
        assert!(worst <= 5e-3 * peak, "worst difference {worst} of peak {peak}");
    }

    #[test]
    fn vector_and_portable_quantisation_agree() {
        let ns = 1856;
        let acc: Vec<f32> = (0..4 * ns).map(|i| ((i as f32) * 0.37).sin() * 40000.0).collect();
        let noise: Vec<i16> = (0..1024).map(|i| ((i * 7919) % 2001) as i16 - 1000).collect();
        let offsets = [0, 1000, 1023, 17];
        let mut a = vec![0i16; 4 * ns];
        let mut b = vec![0i16; 4 * ns];
        quantise(&acc, &noise, &offsets, 0.9, ns, &mut a);
        quantise_portable(&acc, &noise, &offsets, 0.9, ns, &mut b);
        assert_eq!(a, b);
        assert!(a.contains(&i16::MAX) && a.contains(&i16::MIN), "saturation is exercised");
    }

    #[test]
    fn noise_has_the_configured_level() {
        let cfg = Pipeline::default();
        let seq = crate::sequence::plane_wave(&crate::probe::matrix(&Probe::default()), &Sequence::default());
        let scanner = ScannerConfig { channel_noise_db: -20.0, ..ScannerConfig::default() };
        let mut s = Synthesiser::plan(&seq, &scanner, &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        s.synthesise(&one_point([0.0, 0.0, 20.0]), ProbeMm::ZERO, 0, &mut rf);
        // Samples before the echo hold noise only.
        let ns = seq.n_samples as usize;
        let quiet: Vec<f64> = (0..1024).flat_map(|e| rf[e * ns..e * ns + 300].iter().map(|&v| v as f64)).collect();
        let rms = (quiet.iter().map(|v| v * v).sum::<f64>() / quiet.len() as f64).sqrt();
        let expected = 0.25 * 32767.0 * 0.1;
        assert!((rms / expected - 1.0).abs() < 0.05, "rms {rms} expected {expected}");
        // A second frame draws different noise.
        let mut rf2 = vec![0i16; seq.frame_len()];
        s.synthesise(&one_point([0.0, 0.0, 20.0]), ProbeMm::ZERO, 1, &mut rf2);
        assert_ne!(rf[..300], rf2[..300]);
    }
}
