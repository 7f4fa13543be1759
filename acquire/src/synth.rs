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
//!
//! Each event is synthesised at its own firing time: the phantom (and every
//! bubble in its flow) moves between the pulses, which is what spoils the
//! cancellation of tissue by amplitude modulation at speed. A half-aperture
//! transmit reaches each point at half the pressure: a linear scatterer
//! echoes half as much, a bubble's quadratic part a quarter, so
//! full - (A + B) keeps half of the bubble's quadratic echo and nothing of
//! the tissue at rest. The transmits of one receive sub-aperture share
//! their geometry and are summed in one pass over its elements.
//!
//! Tissue is linear, and the two interleaved halves together are the full
//! aperture, so the full transmit's tissue echo is the sum of the halves'
//! (`scanner.full_transmit_from_halves`, the default): each half is
//! synthesised at its own firing time and the full event's tissue is their
//! sum, two thirds of the work; only the bubbles, which are not linear, are
//! synthesised for all three transmits. What this leaves out is the
//! tissue's own motion during the full transmit, to second order: the
//! halves fire a pulse interval either side of it, so their sum lands where
//! the full transmit's echo would to within (2 pi 2 v dt / lambda)^2 / 2 of
//! its amplitude (-51 dB at 5 mm/s, 20 dB under the default channel noise).

use crate::phantom::{Bubble, Phantom};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use wire::ProbeMm;
use wire::config::{Phantom as PhantomConfig, Scanner as ScannerConfig};
use wire::sequence::{SequenceDescriptor, TransmitRole};

/// Pulse taps either side of the delay; 16 in all.
const TAPS: usize = 16;
const TAPS_BEFORE: i64 = 7;
/// Fractional-delay resolution of the pulse table.
const PHASES: usize = 256;
const NOISE_LEN: usize = 1 << 20;
/// ln 99: where the transmit field's logistic edge falls to 1e-2.
const LN_99: f64 = 4.59511985013459;
/// Transmits of one sub-aperture synthesised together (half A, full, half B).
const MAX_SLOTS: usize = 3;

/// The scatterers of one sub-aperture's transmits as every element sees
/// them, before each element's own path: structure of arrays, for vector
/// loads.
#[derive(Default)]
struct Echoes {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    z2: Vec<f32>,
    /// Reflectivity x transmit field x attenuation x depth (for z / r),
    /// under the full aperture's transmit and under one half's.
    weight_full: Vec<f32>,
    weight_half: Vec<f32>,
    tx_samples: Vec<f32>,
    /// Velocity in the probe frame, mm/s: moves the echo between transmits.
    vx: Vec<f32>,
    vy: Vec<f32>,
    vz: Vec<f32>,
}

/// One sub-aperture's echoes: tissue (linear) and bubbles (not).
#[derive(Default)]
struct GroupEchoes {
    tissue: Echoes,
    bubbles: Echoes,
}

impl Echoes {
    fn clear(&mut self) {
        for v in [
            &mut self.x,
            &mut self.y,
            &mut self.z,
            &mut self.z2,
            &mut self.weight_full,
            &mut self.weight_half,
            &mut self.tx_samples,
            &mut self.vx,
            &mut self.vy,
            &mut self.vz,
        ] {
            v.clear();
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }
}

/// Where the phantom is in the probe frame during one volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMotion {
    /// Phantom frame to probe frame when the volume's first transmit fires.
    pub offset: ProbeMm,
    /// Rate of change of the offset (stage minus probe velocity), mm/s.
    pub velocity_mm_s: [f64; 3],
    /// The first transmit's time after the acquisition start, s (the
    /// bubbles' clock).
    pub t_s: f64,
}

impl FrameMotion {
    pub fn at_rest(offset: ProbeMm) -> FrameMotion {
        FrameMotion { offset, velocity_mm_s: [0.0; 3], t_s: 0.0 }
    }
}

/// The transmits of one receive sub-aperture, synthesised in one pass over
/// its elements: they differ only by transmit amplitude and by the motion
/// between pulses.
struct Group {
    /// Receive elements, channel order.
    elements_mm: Vec<[f32; 3]>,
    /// Time of the group's full transmit after the volume's first, s.
    t_ref_s: f64,
    /// Per slot: time after the full transmit (s) and whether it is a half.
    /// With `full_from_halves` the two halves come first and the full
    /// transmit last.
    slots: Vec<(f32, bool)>,
    /// The full transmit's tissue echo is the sum of the halves' (slot 2 =
    /// slot 0 + slot 1); the bubbles get all three.
    full_from_halves: bool,
}

/// The planned synthesiser: tables built once, buffers reused every frame.
pub struct Synthesiser {
    groups: Vec<Group>,
    n_channels: usize,
    n_slots: usize,
    /// Per group and slot: the event it is (its rows in the frame).
    slot_event: Vec<Vec<usize>>,
    n_samples: usize,
    samples_per_mm: f64,
    t0_samples: f64,
    depth_range_mm: (f64, f64),
    pulse: Vec<f32>,
    /// Aperture half-extents and the edge width of the transmit field.
    half_aperture_mm: [f64; 2],
    wavelength_mm: f64,
    /// Amplitude attenuation per mm of path, nepers.
    attenuation_np_mm: f64,
    /// Per group (sub-aperture): its echoes this frame.
    echoes: Vec<GroupEchoes>,
    bubbles: Vec<Bubble>,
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
        // Group the events by sub-aperture; each group's slots in firing
        // order, except that a sub-aperture fired as half A, half B and full
        // on the same elements has them as A, B, full: its full transmit's
        // tissue is made from the halves.
        let nc = seq.n_channels as usize;
        let mut slot_event: Vec<Vec<usize>> = Vec::new();
        let mut sub_apertures: Vec<u32> = Vec::new();
        for (e, ev) in seq.events.iter().enumerate() {
            match sub_apertures.iter().position(|&k| k == ev.sub_aperture) {
                Some(g) => slot_event[g].push(e),
                None => {
                    sub_apertures.push(ev.sub_aperture);
                    slot_event.push(vec![e]);
                }
            }
        }
        let n_slots = slot_event.iter().map(Vec::len).max().unwrap_or(1);
        assert!(n_slots <= MAX_SLOTS, "a sub-aperture fires at most {MAX_SLOTS} transmits per volume");
        let role = |e: usize| seq.events[e].role;
        let halves_then_full = |e: usize| match role(e) {
            TransmitRole::HalfA => 0,
            TransmitRole::HalfB => 1,
            TransmitRole::Full => 2,
        };
        let from_halves: Vec<bool> = slot_event
            .iter_mut()
            .map(|evs| {
                let same_elements = evs.iter().all(|&e| seq.events[e].rx_channel_elements == seq.events[evs[0]].rx_channel_elements);
                let mut order: Vec<u32> = evs.iter().map(|&e| halves_then_full(e)).collect();
                order.sort();
                let yes = scanner.full_transmit_from_halves && same_elements && order == [0, 1, 2];
                if yes {
                    evs.sort_by_key(|&e| halves_then_full(e));
                }
                yes
            })
            .collect();
        let groups: Vec<Group> = slot_event
            .iter()
            .zip(from_halves)
            .map(|(evs, full_from_halves)| {
                let reference = evs.iter().copied().find(|&e| role(e) == TransmitRole::Full).unwrap_or(evs[0]);
                let t_ref = seq.events[reference].tx_time_s;
                Group {
                    elements_mm: seq.events[reference].rx_channel_elements.iter().map(|&e| seq.probe.element_positions_mm[e as usize]).collect(),
                    t_ref_s: t_ref,
                    slots: evs.iter().map(|&e| ((seq.events[e].tx_time_s - t_ref) as f32, role(e) != TransmitRole::Full)).collect(),
                    full_from_halves,
                }
            })
            .collect();
        let aperture = crate::probe::aperture_mm(&seq.probe);
        let ns = seq.n_samples as usize;
        let c_mm_s = seq.speed_of_sound_m_s * 1e3;
        let samples_per_mm = fs / c_mm_s;
        let t0_samples = seq.t0_s * fs;
        // Scatterers whose echo can land in the record: from half the
        // record's start path to its end path.
        let depth_range_mm =
            ((t0_samples - TAPS as f64) / samples_per_mm * 0.5 - aperture[0].max(aperture[1]), 0.5 * (t0_samples + ns as f64 - TAPS as f64) / samples_per_mm);
        // White Gaussian noise, drawn once; each frame reads it from random places.
        let rms = scanner.peak_fraction_of_full_scale * i16::MAX as f64 * 10f64.powf(scanner.channel_noise_db / 20.0);
        let mut rng = SmallRng::seed_from_u64(seed ^ 0x05ee_d0f4_015e);
        let noise = (0..NOISE_LEN)
            .map(|_| {
                let g: f64 = StandardNormal.sample(&mut rng);
                (g * rms).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
            })
            .collect();
        Synthesiser {
            groups,
            n_channels: nc,
            n_slots,
            slot_event,
            n_samples: ns,
            samples_per_mm,
            t0_samples,
            depth_range_mm,
            pulse,
            half_aperture_mm: [0.5 * aperture[0], 0.5 * aperture[1]],
            wavelength_mm: seq.wavelength_mm(),
            attenuation_np_mm: phantom.attenuation_db_mhz_cm * fc * 1e-6 / 10.0 / 20.0 * std::f64::consts::LN_10,
            echoes: Vec::new(),
            bubbles: Vec::new(),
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
        let [hx, hy] = self.half_aperture_mm;
        let arg = |u: f64, half: f64| (u.abs() - half) / (0.5 * self.wavelength_mm.max(z * self.wavelength_mm / (2.0 * half)));
        let (ax, ay) = (arg(x, hx), arg(y, hy));
        // Past ln 99 on either axis the field is under 1e-2 there, so under
        // the cut in push_echo: most of a wide phantom, without an exp.
        if ax.max(ay) > LN_99 {
            return 0.0;
        }
        1.0 / ((1.0 + ax.exp()) * (1.0 + ay.exp()))
    }

    /// Adds one scatterer to the echo list if the plane wave reaches it and
    /// its echo lands in the record. `linear` and `quadratic` are its
    /// responses at full transmit pressure; a half transmit is half the
    /// pressure (the interleaved halves each make the same plane wave at
    /// half amplitude).
    fn push_echo(&mut self, g: usize, p: [f64; 3], v: [f64; 3], linear: f64, quadratic: f64) {
        let bubble = quadratic != 0.0;
        let (x, y, z) = (p[0], p[1], p[2]);
        if z < 0.5 || z < self.depth_range_mm.0 || z > self.depth_range_mm.1 {
            return;
        }
        // Its echo must land in the record on some element: the path down
        // and back to the nearest and the farthest point of the aperture
        // bound where (with two samples for the motion between pulses).
        let [hx, hy] = self.half_aperture_mm;
        let path = |dx: f64, dy: f64| (z + (dx * dx + dy * dy + z * z).sqrt()) * self.samples_per_mm - self.t0_samples - TAPS_BEFORE as f64;
        let (soonest, latest) = (path((x.abs() - hx).max(0.0), (y.abs() - hy).max(0.0)), path(x.abs() + hx, y.abs() + hy));
        if latest < -2.0 || soonest > (self.n_samples - TAPS) as f64 + 2.0 {
            return;
        }
        let tx = self.transmit_field(x, y, z);
        if tx < 1e-2 {
            return;
        }
        // Attenuation over the path down and back (2 z to within the
        // aperture's size: a fraction of a dB).
        let a = tx * (-2.0 * z * self.attenuation_np_mm).exp() * z;
        let group = &mut self.echoes[g];
        let e = if bubble { &mut group.bubbles } else { &mut group.tissue };
        e.x.push(x as f32);
        e.y.push(y as f32);
        e.z.push(z as f32);
        e.z2.push((z * z) as f32);
        e.weight_full.push((a * (linear + quadratic)) as f32);
        e.weight_half.push((a * (0.5 * linear + 0.25 * quadratic)) as f32);
        e.tx_samples.push((z * self.samples_per_mm - self.t0_samples) as f32);
        e.vx.push(v[0] as f32);
        e.vy.push(v[1] as f32);
        e.vz.push(v[2] as f32);
    }

    /// The echoes of one sub-aperture's transmits, phantom at `motion`.
    fn gather_echoes(&mut self, phantom: &Phantom, motion: FrameMotion, g: usize) {
        let v = motion.velocity_mm_s;
        let t_ref = self.groups[g].t_ref_s;
        let o = [0, 1, 2].map(|i| motion.offset.0[i] + v[i] * t_ref);
        self.echoes[g].tissue.clear();
        self.echoes[g].bubbles.clear();
        for i in 0..phantom.positions_mm.len() {
            let p = phantom.positions_mm[i];
            self.push_echo(g, [p[0] as f64 + o[0], p[1] as f64 + o[1], p[2] as f64 + o[2]], v, phantom.reflectivity[i] as f64, 0.0);
        }
        for b in 0..self.bubbles.len() {
            let Bubble { position_mm: p, velocity_mm_s: u, .. } = self.bubbles[b];
            let at = [0, 1, 2].map(|i| p[i] + u[i] * t_ref + o[i]);
            self.push_echo(g, at, [0, 1, 2].map(|i| v[i] + u[i]), phantom.bubble_amplitude, phantom.bubble_amplitude * phantom.bubble_nonlinearity);
        }
    }

    /// Every transmit's echoes, channel by channel: summed into a few
    /// channel rows that stay in cache, then (with `rf`) quantised straight
    /// into the frame; without `rf`, only the peak is measured. Returns the
    /// largest accumulated magnitude.
    fn synthesise_into(&mut self, phantom: &Phantom, motion: FrameMotion, frame: u64, mut rf: Option<&mut [i16]>) -> f32 {
        phantom.bubbles_at(motion.t_s, &mut self.bubbles);
        let (ns, nc, n_slots) = (self.n_samples, self.n_channels, self.n_slots);
        // Each channel reads the noise table from a random place each frame,
        // so noise is independent between channels and frames.
        let mut rng = SmallRng::seed_from_u64(self.seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ frame);
        let mask = NOISE_LEN - 1;
        let n_rows = self.slot_event.iter().map(Vec::len).sum::<usize>() * nc;
        self.noise_offsets.clear();
        self.noise_offsets.extend((0..n_rows).map(|_| rng.random::<u32>() as usize & mask));
        let gain = self.gain.unwrap_or(0.0);
        let out = rf.as_mut().map(|rf| FrameRows(rf.as_mut_ptr(), rf.len()));
        self.echoes.resize_with(self.groups.len(), GroupEchoes::default);
        for g in 0..self.groups.len() {
            self.gather_echoes(phantom, motion, g);
        }
        // Every channel of every sub-aperture is independent: one parallel
        // pass over all of them in small tasks, so that a worker the other
        // stages hold up is made up for by the rest (no barrier per
        // sub-aperture).
        let per_task = nc.div_ceil(rayon::current_num_threads() * 8).max(1);
        let tasks_per_group = nc.div_ceil(per_task);
        let (groups, slot_event, echoes, pulse, spm, noise, offsets) =
            (&self.groups, &self.slot_event, &self.echoes, &self.pulse, self.samples_per_mm as f32, &self.noise, &self.noise_offsets);
        (0..groups.len() * tasks_per_group)
            .into_par_iter()
            .map_init(
                || vec![0f32; n_slots * ns],
                |rows, task| {
                    let (g, t) = (task / tasks_per_group, task % tasks_per_group);
                    let (group, events, echoes) = (&groups[g], &slot_event[g], &echoes[g]);
                    let mut peak = 0f32;
                    for c in t * per_task..((t + 1) * per_task).min(nc) {
                        // The noise this channel's rows will read, from random
                        // places of a table larger than L2: asked for now,
                        // it is in cache by the time the echoes are summed.
                        for &e in events {
                            prefetch_noise(noise, offsets[e * nc + c], ns);
                        }
                        rows.fill(0.0);
                        if let Some(el) = group.elements_mm.get(c) {
                            let el = std::slice::from_ref(el);
                            if group.full_from_halves {
                                // Tissue in the halves (rows 0 and 1), the
                                // full transmit's as their sum (row 2).
                                add_echoes(el, &echoes.tissue, pulse, spm, &group.slots[..2], ns, rows);
                                let (halves, full) = rows.split_at_mut(2 * ns);
                                let (a, b) = halves.split_at(ns);
                                for ((f, a), b) in full[..ns].iter_mut().zip(a).zip(b) {
                                    *f = a + b;
                                }
                            } else {
                                add_echoes(el, &echoes.tissue, pulse, spm, &group.slots, ns, rows);
                            }
                            add_echoes(el, &echoes.bubbles, pulse, spm, &group.slots, ns, rows);
                        }
                        match &out {
                            Some(out) => {
                                for (slot, &e) in events.iter().enumerate() {
                                    let r = e * nc + c;
                                    // SAFETY: row r (event e, channel c) is written by this task alone.
                                    let dest = unsafe { out.row(r, ns) };
                                    quantise(&rows[slot * ns..(slot + 1) * ns], &[0], noise, &offsets[r..r + 1], gain, ns, dest);
                                }
                            }
                            None => peak = rows.iter().fold(peak, |m, v| m.max(v.abs())),
                        }
                    }
                    peak
                },
            )
            .reduce(|| 0f32, f32::max)
    }

    /// Sets the receive gain from the echoes of `motion` (the start: the
    /// strongest echo goes to the configured share of full scale) and
    /// touches every buffer, so that the first real frame costs what any
    /// frame costs. Without it, the first frame synthesised sets the gain.
    pub fn calibrate(&mut self, phantom: &Phantom, motion: FrameMotion) {
        let peak = self.synthesise_into(phantom, motion, 0, None).max(1e-30);
        self.gain = Some((self.peak_fraction * i16::MAX as f64 / peak as f64) as f32);
    }

    /// Synthesises one frame (`[event][channel][sample]`) into `rf`.
    pub fn synthesise(&mut self, phantom: &Phantom, motion: FrameMotion, frame: u64, rf: &mut [i16]) {
        if self.gain.is_none() {
            self.calibrate(phantom, motion);
        }
        self.synthesise_into(phantom, motion, frame, Some(rf));
    }

    /// Scatterers the last sub-aperture of the last frame synthesised.
    pub fn echoes_last_frame(&self) -> usize {
        self.echoes.last().map_or(0, |g| g.tissue.len() + g.bubbles.len())
    }

    /// The bubbles of the last frame, phantom frame, at its first transmit.
    pub fn bubbles_last_frame(&self) -> &[Bubble] {
        &self.bubbles
    }

    /// Samples per mm of path (fs / c).
    pub fn samples_per_mm(&self) -> f64 {
        self.samples_per_mm
    }
}

/// The frame's rows, written by several workers at once, each row by one.
#[derive(Clone, Copy)]
struct FrameRows(*mut i16, usize);

// SAFETY: workers write disjoint rows (see `row`).
unsafe impl Send for FrameRows {}
unsafe impl Sync for FrameRows {}

impl FrameRows {
    /// Row `r` of `ns` samples.
    ///
    /// # Safety
    /// No other live reference may touch the same row.
    #[allow(clippy::mut_from_ref)]
    unsafe fn row(&self, r: usize, ns: usize) -> &mut [i16] {
        assert!((r + 1) * ns <= self.1, "row {r} is outside the frame");
        // SAFETY: in bounds (checked above); exclusive per the caller.
        unsafe { std::slice::from_raw_parts_mut(self.0.add(r * ns), ns) }
    }
}

/// Adds every echo to every channel's slot rows (`[channel][slot][sample]`).
/// Element outer, scatterer inner: one channel's rows stay in cache while
/// every echo is added to them. Echoes go in blocks: first the block's
/// delays and weights, eight lanes at a time, then its 16-tap multiply-adds.
/// A slot `dt` seconds after the full transmit sees each echo moved by its
/// velocity: the delay changes by `dt` times its rate (transmit path plus
/// receive path), to first order, which at these speeds errs by under a
/// nanometre.
fn add_echoes(elements: &[[f32; 3]], echoes: &Echoes, pulse: &[f32], spm: f32, slots: &[(f32, bool)], ns: usize, acc: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::add_echoes(elements, echoes, pulse, spm, slots, ns, acc) };
    }
    add_echoes_portable(elements, echoes, pulse, spm, slots, ns, acc)
}

/// Where echo `i` lands on element `el` in a slot `dt` after the full
/// transmit: first sample, pulse phase, weight. Echoes whose pulse would not
/// fit the record get no weight.
#[inline(always)]
fn landing(e: &Echoes, i: usize, el: &[f32; 3], spm: f32, dt: f32, half: bool, last_start: f32) -> (usize, usize, f32) {
    let (dx, dy) = (e.x[i] - el[0], e.y[i] - el[1]);
    let r2 = dx * dx + dy * dy + e.z2[i];
    let r = r2.sqrt();
    let rate = (e.vz[i] + (dx * e.vx[i] + dy * e.vy[i] + e.z[i] * e.vz[i]) / r) * spm;
    let first = e.tx_samples[i] + r * spm - TAPS_BEFORE as f32 + dt * rate;
    let weight = if half { e.weight_half[i] } else { e.weight_full[i] };
    let w = if (0.0..=last_start).contains(&first) { weight / r2 } else { 0.0 };
    let first = first.clamp(0.0, last_start);
    let n0 = first as usize;
    (n0, (((first - n0 as f32) * PHASES as f32) as usize).min(PHASES - 1), w)
}

fn add_echoes_portable(elements: &[[f32; 3]], e: &Echoes, pulse: &[f32], spm: f32, slots: &[(f32, bool)], ns: usize, acc: &mut [f32]) {
    let last_start = (ns - TAPS) as f32;
    let n_slots = acc.len() / ns / elements.len().max(1);
    for (el, rows) in elements.iter().zip(acc.chunks_exact_mut(n_slots * ns)) {
        for (s, &(dt, half)) in slots.iter().enumerate() {
            let row = &mut rows[s * ns..(s + 1) * ns];
            for i in 0..e.len() {
                let (n0, ph, w) = landing(e, i, el, spm, dt, half, last_start);
                let taps = &pulse[ph * TAPS..ph * TAPS + TAPS];
                for (d, t) in row[n0..n0 + TAPS].iter_mut().zip(taps) {
                    *d += w * t;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Echoes, MAX_SLOTS, PHASES, TAPS, TAPS_BEFORE, landing};
    use std::arch::x86_64::*;

    const BLOCK: usize = 64;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn add_echoes(elements: &[[f32; 3]], e: &Echoes, pulse: &[f32], spm: f32, slots: &[(f32, bool)], ns: usize, acc: &mut [f32]) {
        let mut start = [[0i32; BLOCK]; MAX_SLOTS];
        let mut phase = [[0i32; BLOCK]; MAX_SLOTS];
        let mut weight = [[0f32; BLOCK]; MAX_SLOTS];
        let last_start = (ns - TAPS) as f32;
        let n = e.len();
        let n_slots = acc.len() / ns / elements.len().max(1);
        for (el, rows) in elements.iter().zip(acc.chunks_exact_mut(n_slots * ns)) {
            let mut b0 = 0;
            while b0 < n {
                let len = BLOCK.min(n - b0);
                let mut i = 0;
                // SAFETY: every load reads [b0 + i, b0 + i + 8) < n of arrays
                // of length n; stores go to the block arrays at i + 8 <= BLOCK.
                unsafe {
                    let load = |v: &Vec<f32>, k: usize| _mm256_loadu_ps(v.as_ptr().add(k));
                    while i + 8 <= len {
                        let k = b0 + i;
                        let dx = _mm256_sub_ps(load(&e.x, k), _mm256_set1_ps(el[0]));
                        let dy = _mm256_sub_ps(load(&e.y, k), _mm256_set1_ps(el[1]));
                        let r2 = _mm256_fmadd_ps(dx, dx, _mm256_fmadd_ps(dy, dy, load(&e.z2, k)));
                        // 1/r by rsqrt and one Newton step (22 bits: 1/4000
                        // of a sample at 45 mm).
                        let rs0 = _mm256_rsqrt_ps(r2);
                        let t = _mm256_mul_ps(_mm256_mul_ps(r2, rs0), rs0);
                        let rs = _mm256_mul_ps(rs0, _mm256_fnmadd_ps(_mm256_set1_ps(0.5), t, _mm256_set1_ps(1.5)));
                        let spm_v = _mm256_set1_ps(spm);
                        let first = _mm256_fmadd_ps(_mm256_mul_ps(r2, rs), spm_v, _mm256_sub_ps(load(&e.tx_samples, k), _mm256_set1_ps(TAPS_BEFORE as f32)));
                        // Rate of the delay: transmit path (vz) plus receive path (r . v / r).
                        let vz = load(&e.vz, k);
                        let dot = _mm256_fmadd_ps(dx, load(&e.vx, k), _mm256_fmadd_ps(dy, load(&e.vy, k), _mm256_mul_ps(load(&e.z, k), vz)));
                        let rate = _mm256_mul_ps(_mm256_fmadd_ps(dot, rs, vz), spm_v);
                        let spread = _mm256_mul_ps(rs, rs);
                        for (s, &(dt, half)) in slots.iter().enumerate() {
                            let first = _mm256_fmadd_ps(rate, _mm256_set1_ps(dt), first);
                            let inside = _mm256_and_ps(
                                _mm256_cmp_ps::<_CMP_GE_OQ>(first, _mm256_setzero_ps()),
                                _mm256_cmp_ps::<_CMP_LE_OQ>(first, _mm256_set1_ps(last_start)),
                            );
                            let f = _mm256_min_ps(_mm256_max_ps(first, _mm256_setzero_ps()), _mm256_set1_ps(last_start));
                            let n0 = _mm256_cvttps_epi32(f);
                            let frac = _mm256_sub_ps(f, _mm256_cvtepi32_ps(n0));
                            let ph =
                                _mm256_min_epi32(_mm256_cvttps_epi32(_mm256_mul_ps(frac, _mm256_set1_ps(PHASES as f32))), _mm256_set1_epi32(PHASES as i32 - 1));
                            let w = _mm256_mul_ps(load(if half { &e.weight_half } else { &e.weight_full }, k), spread);
                            _mm256_storeu_si256(start[s].as_mut_ptr().add(i) as *mut __m256i, n0);
                            _mm256_storeu_si256(phase[s].as_mut_ptr().add(i) as *mut __m256i, ph);
                            _mm256_storeu_ps(weight[s].as_mut_ptr().add(i), _mm256_and_ps(w, inside));
                        }
                        i += 8;
                    }
                }
                for j in i..len {
                    for (s, &(dt, half)) in slots.iter().enumerate() {
                        let (n0, ph, w) = landing(e, b0 + j, el, spm, dt, half, last_start);
                        (start[s][j], phase[s][j], weight[s][j]) = (n0 as i32, ph as i32, w);
                    }
                }
                for s in 0..slots.len() {
                    let row = &mut rows[s * ns..(s + 1) * ns];
                    for j in 0..len {
                        // SAFETY: start is clamped to [0, ns - TAPS] and phase to
                        // [0, PHASES), so both 16-float windows are in bounds.
                        unsafe {
                            let p = row.as_mut_ptr().add(start[s][j] as usize);
                            let t = pulse.as_ptr().add(phase[s][j] as usize * TAPS);
                            let w = _mm256_set1_ps(weight[s][j]);
                            _mm256_storeu_ps(p, _mm256_fmadd_ps(w, _mm256_loadu_ps(t), _mm256_loadu_ps(p)));
                            _mm256_storeu_ps(p.add(8), _mm256_fmadd_ps(w, _mm256_loadu_ps(t.add(8)), _mm256_loadu_ps(p.add(8))));
                        }
                    }
                }
                b0 += len;
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn quantise(acc: &[f32], rows: &[usize], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
        let mask = noise.len() - 1;
        let g = _mm256_set1_ps(gain);
        for ((out, &row), &start) in rf.chunks_exact_mut(ns).zip(rows).zip(offsets) {
            let acc = &acc[row * ns..(row + 1) * ns];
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

/// Asks for `len` samples of the noise table from `start` on (wrapping)
/// to be brought into the L2 cache.
fn prefetch_noise(noise: &[i16], start: usize, len: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T1, _mm_prefetch};
        let mask = noise.len() - 1;
        // One request per 64-byte line: 32 samples.
        for i in (0..len + 32).step_by(32) {
            // SAFETY: the index is masked into the table; a prefetch never faults.
            unsafe { _mm_prefetch::<_MM_HINT_T1>(noise.as_ptr().add((start + i) & mask) as *const i8) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (noise, start, len);
}

/// Gain, noise, rounding to i16. RF row `k` reads accumulator row `rows[k]`
/// and the noise table from its own offset.
fn quantise(acc: &[f32], rows: &[usize], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::quantise(acc, rows, noise, offsets, gain, ns, rf) };
    }
    quantise_portable(acc, rows, noise, offsets, gain, ns, rf)
}

fn quantise_portable(acc: &[f32], rows: &[usize], noise: &[i16], offsets: &[usize], gain: f32, ns: usize, rf: &mut [i16]) {
    for ((out, &row), &start) in rf.chunks_exact_mut(ns).zip(rows).zip(offsets) {
        quantise_row(&acc[row * ns..(row + 1) * ns], noise, start, gain, out);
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
        Phantom::points(&[at])
    }

    fn vermon() -> crate::probe::ProbeLayout {
        crate::probe::layout(&Probe::default(), 256).unwrap()
    }

    fn sequence(kind: &str) -> SequenceDescriptor {
        crate::sequence::build(&vermon(), &Sequence { kind: kind.parse().unwrap(), ..Sequence::default() }, 256)
    }

    fn quiet() -> ScannerConfig {
        ScannerConfig { channel_noise_db: -120.0, ..ScannerConfig::default() }
    }

    /// Every transmit's tissue at its own firing time.
    fn exact() -> ScannerConfig {
        ScannerConfig { full_transmit_from_halves: false, ..quiet() }
    }

    #[test]
    fn a_point_echo_arrives_at_its_time_of_flight_on_every_channel() {
        let cfg = Pipeline::default();
        let seq = sequence("am");
        let mut s = Synthesiser::plan(&seq, &quiet(), &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        let p = [1.0f32, -0.5, 20.0];
        s.synthesise(&one_point(p), FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
        let (ns, nc) = (seq.n_samples as usize, seq.n_channels as usize);
        for (e, c) in [(0usize, 0usize), (4, 100), (10, 255)] {
            let el = seq.probe.element_positions_mm[seq.events[e].rx_channel_elements[c] as usize];
            let r = (((p[0] - el[0]).powi(2) + (p[1] - el[1]).powi(2) + p[2].powi(2)) as f64).sqrt();
            let expected = (p[2] as f64 + r) * s.samples_per_mm();
            let row = &rf[(e * nc + c) * ns..(e * nc + c + 1) * ns];
            let (peak, _) = row.iter().enumerate().max_by_key(|(_, v)| v.unsigned_abs()).unwrap();
            assert!((peak as f64 - expected).abs() <= 1.0, "event {e} channel {c}: peak {peak}, expected {expected}");
        }
        // The receive gain puts the strongest echo at the chosen share of full scale.
        let max = rf.iter().map(|v| v.unsigned_abs()).max().unwrap() as f64;
        assert!((max / 32767.0 - 0.25).abs() < 0.01, "{max}");
        // A record that starts at 15 mm holds the same echo 15 mm earlier.
        let window = crate::sequence::build(&vermon(), &Sequence { receive_start_mm: 15.0, ..Sequence::default() }, 256);
        let mut s = Synthesiser::plan(&window, &quiet(), &cfg.phantom, 1);
        let mut rf = vec![0i16; window.frame_len()];
        s.synthesise(&one_point(p), FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
        let el = window.probe.element_positions_mm[window.events[4].rx_channel_elements[100] as usize];
        let r = (((p[0] - el[0]).powi(2) + (p[1] - el[1]).powi(2) + p[2].powi(2)) as f64).sqrt();
        let expected = (p[2] as f64 + r) * s.samples_per_mm() - window.t0_s * window.sampling_frequency_hz;
        let ns = window.n_samples as usize;
        let row = &rf[(4 * 256 + 100) * ns..(4 * 256 + 101) * ns];
        let (peak, _) = row.iter().enumerate().max_by_key(|(_, v)| v.unsigned_abs()).unwrap();
        assert!((peak as f64 - expected).abs() <= 1.0, "peak {peak}, expected {expected}");
    }

    /// Energy of full - (A + B) over the energy of full, on every channel.
    fn am_residual(seq: &SequenceDescriptor, rf: &[i16]) -> f64 {
        let (ns, nc) = (seq.n_samples as usize, seq.n_channels as usize);
        let row = |e: usize, c: usize| &rf[(e * nc + c) * ns..(e * nc + c + 1) * ns];
        let (mut residual, mut full) = (0.0, 0.0);
        for k in 0..4 {
            for c in 0..nc {
                let (a, f, b) = (row(3 * k, c), row(3 * k + 1, c), row(3 * k + 2, c));
                for i in 0..ns {
                    residual += (f[i] as f64 - a[i] as f64 - b[i] as f64).powi(2);
                    full += (f[i] as f64).powi(2);
                }
            }
        }
        residual / full
    }

    #[test]
    fn amplitude_modulation_cancels_tissue_at_rest_keeps_bubbles_and_motion_spoils_it_with_every_transmit_at_its_own_time() {
        let cfg = Pipeline::default();
        let seq = sequence("am");
        let mut s = Synthesiser::plan(&seq, &exact(), &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        let tissue = one_point([0.5, 0.3, 22.0]);
        s.synthesise(&tissue, FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
        let at_rest = am_residual(&seq, &rf);
        // Only the i16 rounding is left: below -40 dB.
        assert!(at_rest < 1e-4, "tissue at rest leaves {at_rest:e}");
        // The same point moving axially at 30 mm/s between pulses 234 us
        // apart: a tenth of a sample each way, clearly visible.
        let moving = FrameMotion { velocity_mm_s: [0.0, 0.0, 30.0], ..FrameMotion::at_rest(ProbeMm::ZERO) };
        s.synthesise(&tissue, moving, 0, &mut rf);
        let fast = am_residual(&seq, &rf);
        assert!(fast > 100.0 * at_rest && fast > 1e-3, "moving tissue leaves {fast:e}");
        // A bubble keeps half its quadratic echo: with equal linear and
        // quadratic parts, (1 + 1 - 2 (0.5 + 0.25))^2 / 2^2 = 1/16.
        let mut bubble = one_point([0.0, 0.0, 1.0]);
        bubble.reflectivity = vec![0.0];
        bubble.channels = Phantom::generate(&PhantomConfig { bubbles_per_ml: 3e4, ..PhantomConfig::default() }, &seq.probe, [20.0, 0.0, 0.0], 45.0, 5).channels;
        bubble.bubble_amplitude = 1.0;
        bubble.bubble_nonlinearity = 1.0;
        let mut s = Synthesiser::plan(&seq, &exact(), &cfg.phantom, 1);
        s.synthesise(&bubble, FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
        assert!(!s.bubbles_last_frame().is_empty());
        let kept = am_residual(&seq, &rf);
        assert!((kept - 1.0 / 16.0).abs() < 0.01, "bubbles keep {kept}");
    }

    /// Channels (only bubbles) as one phantom.
    fn bubbles_only(seq: &SequenceDescriptor) -> Phantom {
        let mut bubbles = one_point([0.0, 0.0, 1.0]);
        bubbles.reflectivity = vec![0.0];
        bubbles.channels =
            Phantom::generate(&PhantomConfig { bubbles_per_ml: 3e4, ..PhantomConfig::default() }, &seq.probe, [20.0, 0.0, 0.0], 45.0, 5).channels;
        bubbles.bubble_amplitude = 1.0;
        bubbles.bubble_nonlinearity = 1.0;
        bubbles
    }

    /// `full - (A + B)` of every sub-aperture, on every channel.
    fn contrast(seq: &SequenceDescriptor, rf: &[i16]) -> Vec<i32> {
        let (ns, nc) = (seq.n_samples as usize, seq.n_channels as usize);
        let row = |e: usize, c: usize| &rf[(e * nc + c) * ns..(e * nc + c + 1) * ns];
        (0..4)
            .flat_map(|k| (0..nc).flat_map(move |c| (0..ns).map(move |i| row(3 * k + 1, c)[i] as i32 - row(3 * k, c)[i] as i32 - row(3 * k + 2, c)[i] as i32)))
            .collect()
    }

    #[test]
    fn the_full_transmit_made_from_the_halves_cancels_tissue_in_motion_and_keeps_the_bubbles_and_the_halves_as_they_were() {
        let cfg = Pipeline::default();
        let seq = sequence("am");
        let (mut halves, mut own_time) = (Synthesiser::plan(&seq, &quiet(), &cfg.phantom, 1), Synthesiser::plan(&seq, &exact(), &cfg.phantom, 1));
        let (mut a, mut b) = (vec![0i16; seq.frame_len()], vec![0i16; seq.frame_len()]);
        // Tissue moving at 30 mm/s, where each transmit at its own time
        // leaves a clear residual: the halves' sum leaves only i16 rounding.
        let tissue = one_point([0.5, 0.3, 22.0]);
        let moving = FrameMotion { velocity_mm_s: [4.0, -3.0, 30.0], ..FrameMotion::at_rest(ProbeMm::ZERO) };
        // The receive gain set at rest, as the scanner does.
        halves.calibrate(&tissue, FrameMotion::at_rest(ProbeMm::ZERO));
        own_time.calibrate(&tissue, FrameMotion::at_rest(ProbeMm::ZERO));
        halves.synthesise(&tissue, moving, 0, &mut a);
        own_time.synthesise(&tissue, moving, 0, &mut b);
        let (left, exact_left) = (am_residual(&seq, &a), am_residual(&seq, &b));
        assert!(left < 1e-4 && exact_left > 1e-3, "the halves' sum leaves {left:e}, each transmit at its own time {exact_left:e}");
        // The halves themselves are synthesised as before (to a unit of i16
        // rounding), at their own firing times.
        let (ns, nc) = (seq.n_samples as usize, seq.n_channels as usize);
        for k in 0..4 {
            for e in [3 * k, 3 * k + 2] {
                let rows = e * nc * ns..(e + 1) * nc * ns;
                let worst = a[rows.clone()].iter().zip(&b[rows]).map(|(x, y)| (*x as i32 - *y as i32).abs()).max().unwrap();
                assert!(worst <= 1, "event {e} differs by {worst}");
            }
        }
        // Bubbles flowing while the probe moves: the same contrast, sample
        // for sample, as when every transmit is synthesised at its own time.
        let bubbles = bubbles_only(&seq);
        let (mut halves, mut own_time) = (Synthesiser::plan(&seq, &quiet(), &cfg.phantom, 1), Synthesiser::plan(&seq, &exact(), &cfg.phantom, 1));
        let flowing = FrameMotion { velocity_mm_s: [5.0, 0.0, 1.0], t_s: 2.0, ..FrameMotion::at_rest(ProbeMm::ZERO) };
        halves.calibrate(&bubbles, FrameMotion::at_rest(ProbeMm::ZERO));
        own_time.calibrate(&bubbles, FrameMotion::at_rest(ProbeMm::ZERO));
        halves.synthesise(&bubbles, flowing, 3, &mut a);
        own_time.synthesise(&bubbles, flowing, 3, &mut b);
        let (ca, cb) = (contrast(&seq, &a), contrast(&seq, &b));
        let peak = cb.iter().map(|v| v.abs()).max().unwrap();
        let worst = ca.iter().zip(&cb).map(|(x, y)| (x - y).abs()).max().unwrap();
        assert!(peak > 1000 && worst <= 2, "bubble contrast peak {peak}, differs by {worst}");
        let kept = am_residual(&seq, &a);
        assert!((kept - 1.0 / 16.0).abs() < 0.01, "bubbles keep {kept}");
    }

    #[test]
    fn the_vector_kernel_matches_the_portable_one() {
        let cfg = Pipeline::default();
        let seq = sequence("am");
        let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 3);
        let mut s = Synthesiser::plan(&seq, &cfg.scanner, &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        let motion = FrameMotion { offset: ProbeMm([0.3, -0.2, 0.1]), velocity_mm_s: [5.0, -2.0, 3.0], t_s: 4.0 };
        s.synthesise(&phantom, motion, 0, &mut rf);
        // The last sub-aperture's echoes on a few of its channels, by both paths.
        let ns = seq.n_samples as usize;
        let last = s.groups.len() - 1;
        let (group, echoes) = (&s.groups[last], &s.echoes[last].tissue);
        let elements = &group.elements_mm[100..116];
        let mut fast = vec![0f32; elements.len() * s.n_slots * ns];
        let mut reference = fast.clone();
        add_echoes(elements, echoes, &s.pulse, s.samples_per_mm as f32, &group.slots, ns, &mut fast);
        add_echoes_portable(elements, echoes, &s.pulse, s.samples_per_mm as f32, &group.slots, ns, &mut reference);
        let peak = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = reference.iter().zip(&fast).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(echoes.len() > 200, "{}", echoes.len());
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
        let rows = [2, 0, 3, 1];
        let mut a = vec![0i16; 4 * ns];
        let mut b = vec![0i16; 4 * ns];
        quantise(&acc, &rows, &noise, &offsets, 0.9, ns, &mut a);
        quantise_portable(&acc, &rows, &noise, &offsets, 0.9, ns, &mut b);
        assert_eq!(a, b);
        assert!(a.contains(&i16::MAX) && a.contains(&i16::MIN), "saturation is exercised");
    }

    #[test]
    fn noise_has_the_configured_level() {
        let cfg = Pipeline::default();
        let seq = sequence("bmode");
        let scanner = ScannerConfig { channel_noise_db: -20.0, ..ScannerConfig::default() };
        let mut s = Synthesiser::plan(&seq, &scanner, &cfg.phantom, 1);
        let mut rf = vec![0i16; seq.frame_len()];
        s.synthesise(&one_point([0.0, 0.0, 20.0]), FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
        // Samples before the echo hold noise only.
        let ns = seq.n_samples as usize;
        let quiet: Vec<f64> = (0..1024).flat_map(|e| rf[e * ns..e * ns + 300].iter().map(|&v| v as f64)).collect();
        let rms = (quiet.iter().map(|v| v * v).sum::<f64>() / quiet.len() as f64).sqrt();
        let expected = 0.25 * 32767.0 * 0.1;
        assert!((rms / expected - 1.0).abs() < 0.05, "rms {rms} expected {expected}");
        // A second frame draws different noise.
        let mut rf2 = vec![0i16; seq.frame_len()];
        s.synthesise(&one_point([0.0, 0.0, 20.0]), FrameMotion::at_rest(ProbeMm::ZERO), 1, &mut rf2);
        assert_ne!(rf[..300], rf2[..300]);
    }
}
