//! The shared vocabulary of every engine: one frame of channel data, its
//! analytic signal at the rate the delays are counted in, the receive
//! apodisation's taper and the CoV beamformer's weight.

use crate::analytic::{AnalyticFir, IqInterpolator};
use crate::error::BeamformError;
use crate::params::{BeamformParams, Input};
use wire::sequence::SequenceDescriptor;

/// IQ channel data that can be beamformed: no NaN or infinite value.
pub(crate) fn check_finite(iq: &[f32]) -> Result<(), BeamformError> {
    match iq.iter().position(|v| !v.is_finite()) {
        Some(at) => Err(BeamformError::NotFinite(if iq[at].is_nan() { "NaN" } else { "infinite" }, at / 2)),
        None => Ok(()),
    }
}

/// One frame of channel data, as [`Input`] describes it.
#[derive(Debug, Clone, Copy)]
pub enum Channels<'a> {
    Rf(&'a [i16]),
    Iq(&'a [f32]),
}

impl Channels<'_> {
    /// The kernels' rows are i16: RF comes as i16 already (gain 1); IQ of
    /// any scale is brought to a peak of 8000 (headroom for the
    /// interpolator's overshoot).
    pub(crate) fn i16_gain(&self) -> f32 {
        match self {
            Channels::Rf(_) => 1.0,
            Channels::Iq(iq) => {
                let peak = iq.iter().fold(0f32, |m, v| m.max(v.abs()));
                if peak > 0.0 { 8000.0 / peak } else { 1.0 }
            }
        }
    }

    /// Values per sample: 1 for RF, 2 for IQ.
    pub(crate) fn per_sample(&self) -> usize {
        match self {
            Channels::Rf(_) => 1,
            Channels::Iq(_) => 2,
        }
    }

    pub(crate) fn len(&self) -> usize {
        match self {
            Channels::Rf(v) => v.len(),
            Channels::Iq(v) => v.len(),
        }
    }
}

/// The analytic signal of one channel at the plan's rate, from RF or IQ.
#[derive(Debug, Clone)]
pub(crate) enum Signal {
    Rf(AnalyticFir),
    Iq(IqInterpolator),
}

impl Signal {
    /// Builds the signal for a sequence and the window (in output samples)
    /// a plan reads.
    pub(crate) fn new(seq: &SequenceDescriptor, params: &BeamformParams, window: (isize, usize)) -> Signal {
        let rate = Rate::of(seq, params);
        match params.input {
            Input::Rf => Signal::Rf(AnalyticFir::for_sequence(seq, params.envelope_fwhm_mm, rate.per_input)),
            Input::Iq { demodulation_hz } => Signal::Iq(IqInterpolator::new(
                demodulation_hz,
                seq.sampling_frequency_hz,
                rate.per_input,
                window,
                crate::analytic::band_limit_sigma_s(seq, params.envelope_fwhm_mm),
            )),
        }
    }

    /// Input samples either side of an output sample that it reads.
    pub(crate) fn half_len(&self) -> usize {
        match self {
            Signal::Rf(f) => f.half_len(),
            Signal::Iq(i) => i.half_len(),
        }
    }

    /// Channel `ch` of one event's data (`n_samples` per channel), output
    /// samples `lo..lo + re.len()`.
    pub(crate) fn window_f32(&self, data: Channels, ch: usize, n_samples: usize, lo: isize, re: &mut [f32], im: &mut [f32]) {
        match (self, data) {
            (Signal::Rf(f), Channels::Rf(rf)) => f.analytic_window_f32(&rf[ch * n_samples..(ch + 1) * n_samples], lo, re, im),
            (Signal::Iq(i), Channels::Iq(iq)) => i.analytic_window_f32(&iq[2 * ch * n_samples..2 * (ch + 1) * n_samples], lo, re, im),
            _ => unreachable!("the plan checks the input's form before beamforming"),
        }
    }

    /// The analytic signal at output sample `i` of one channel's data, f64.
    pub(crate) fn at(&self, data: Channels, ch: usize, n_samples: usize, i: isize) -> (f64, f64) {
        match (self, data) {
            (Signal::Rf(f), Channels::Rf(rf)) => f.at(&rf[ch * n_samples..(ch + 1) * n_samples], i),
            (Signal::Iq(q), Channels::Iq(iq)) => q.at(&iq[2 * ch * n_samples..2 * (ch + 1) * n_samples], i),
            _ => unreachable!("the reference checks the input's form"),
        }
    }
}

/// The sampling the delays are counted in: the analytic signal's output
/// rate, `per_input` output samples per input sample.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rate {
    pub per_input: usize,
    pub hz: f64,
}

impl Rate {
    pub(crate) fn of(seq: &SequenceDescriptor, params: &BeamformParams) -> Rate {
        let up = crate::params::upsampling(params.interpolation);
        let per_input = match params.input {
            Input::Rf => up,
            // Baseband at, say, fc is brought to at least 4 fc first, the
            // rate at which linear interpolation of the analytic signal holds.
            Input::Iq { .. } => {
                let ratio = 4.0 * seq.probe.centre_frequency_hz / seq.sampling_frequency_hz;
                ((ratio - 1e-9).ceil().max(1.0) as usize) * up
            }
        };
        Rate { per_input, hz: seq.sampling_frequency_hz * per_input as f64 }
    }

    /// Output samples per mm of path.
    pub(crate) fn samples_per_mm(&self, seq: &SequenceDescriptor) -> f64 {
        self.hz / (seq.speed_of_sound_m_s * 1e3)
    }
}

/// The CoV beamformer's value of one voxel from its sums: `s2 = |sum s|^2`,
/// `q = sum |s|^2` over the apodised channels, and the apodisation's
/// `[sum a, sum a^2]` there. See `docs/BEAMFORMING.md` for the derivation.
#[inline]
pub(crate) fn cov_value(s2: f32, q: f32, [a1, a2]: [f32; 2], floor: f32) -> f32 {
    let pairs = a1 * a1 - a2;
    if !(pairs > 1e-6 * a2) {
        // One channel: no pairs to measure a covariance on.
        return s2.sqrt();
    }
    let power = q / a2;
    let coherent = (s2 - q) / pairs;
    if !(coherent > 0.0) {
        return 0.0;
    }
    let incoherent = (power - coherent).max(0.0);
    s2.sqrt() * coherent / (incoherent + floor * power)
}

/// What the CoV beamformer needs beside the sums.
pub(crate) struct Cov<'a> {
    pub floor: f32,
    pub apodisation_sums: &'a [[f32; 2]],
}

impl Cov<'_> {
    #[inline]
    pub(crate) fn value(&self, s2: f32, q: f32, voxel: usize) -> f32 {
        cov_value(s2, q, self.apodisation_sums[voxel], self.floor)
    }
}

/// The unit direction a plane wave steered by `[ax, ay]` (rad) travels
/// in: its wavefront reaches `p` at `n . p / c`.
pub(crate) fn plane_wave_direction([ax, ay]: [f64; 2]) -> [f64; 3] {
    [ax.sin(), ay.sin(), (1.0 - ax.sin().powi(2) - ay.sin().powi(2)).max(0.0).sqrt()]
}

/// Smoothstep taper of the receive aperture: 1 inside, falling to 0 at u = 1.
#[inline(always)]
pub(crate) fn taper(u: f32, width: f32) -> f32 {
    if width <= 0.0 {
        return if u < 1.0 { 1.0 } else { 0.0 };
    }
    let t = ((1.0 - u) / width).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}
