//! Delay-and-sum of plane-wave channel data into an envelope volume.
//!
//! Plan once per grid ([`DasPlan::new`]): voxel and element positions in
//! units of samples, each depth's transmit delay, the f-number aperture, the
//! window of samples the grid can reach. Then, per frame
//! ([`DasPlan::beamform`]): the analytic signal of that window of each channel
//! (see [`crate::analytic`]), and for every voxel the sum over elements of
//! the analytic signal at the voxel's round-trip delay, linearly interpolated
//! and apodised; the output is its magnitude.
//!
//! Receive distances are computed on the fly (a delay table for the coarse
//! grid alone would be 120 MB, far outside any cache). Delays are fixed point
//! (1/16384 of a sample) so that one i16 multiply-add interpolates a sample
//! pair. The loop order keeps a block of channels' samples in cache while
//! every column of the grid is visited: columns (x, y) outer, split between
//! threads; blocks of elements; then each element; innermost the depths of
//! the column, eight lanes at a time.
//!
//! Linear interpolation of the analytic signal at four samples a period
//! keeps the phase within 4 degrees and the amplitude within [0.71, 1] of
//! the truth for one channel; summed over a thousand channels with spread
//! fractional delays the ripple averages out.

use crate::analytic::{AnalyticFir, IqInterpolator};
use crate::error::BeamformError;
use crate::lattice::{LatticePlan, LatticeScratch};
use crate::receive::{Contrast, Receive};
use rayon::prelude::*;
use wire::Grid;
use wire::config::ReceiveAperture;
use wire::sequence::SequenceDescriptor;

/// Fixed-point delay: this many steps per sample.
pub(crate) const FRAC_ONE: i32 = 16384;
pub(crate) const FRAC_BITS: i32 = 14;
/// Depth lanes handled together per column: four vectors of eight.
pub(crate) const CHUNK: usize = 32;
/// Elements whose channel rows stay in cache while every column is visited.
pub(crate) const ELEMENT_BLOCK: usize = 8;
/// Accumulator floats per chunk: I and Q for every lane.
pub(crate) const ACC_PER_CHUNK: usize = 2 * CHUNK;

/// Which inner loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The fastest that applies: [`Kernel::Lattice`] for an unsteered plane
    /// wave on a lattice probe, else the best column kernel for this CPU.
    Auto,
    /// Plain Rust, any CPU.
    Portable,
    /// x86-64 AVX2 + FMA: per-voxel distances, sample pairs loaded and
    /// interpolated with i16 multiply-adds.
    Avx2,
    /// Voxels on the element lattice share each offset's delay (see
    /// [`crate::lattice`]); vectorised for any CPU, AVX2 when present.
    Lattice,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Kernel::Avx2;
        }
        Kernel::Portable
    }

    /// `"auto"`, `"lattice"`, `"avx2"` or `"portable"`; `avx2` on a CPU
    /// without it is an error.
    pub fn from_name(name: &str) -> Result<Kernel, BeamformError> {
        match name {
            "auto" => Ok(Kernel::Auto),
            "lattice" => Ok(Kernel::Lattice),
            "portable" => Ok(Kernel::Portable),
            "avx2" if Kernel::best() == Kernel::Avx2 => Ok(Kernel::Avx2),
            "avx2" => Err(BeamformError::KernelUnavailable("avx2")),
            other => Err(BeamformError::UnknownName("kernel", other.into(), "\"auto\", \"lattice\", \"avx2\" or \"portable\"")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Auto => "auto",
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
            Kernel::Lattice => "lattice",
        }
    }
}

/// How to beamform.
#[derive(Debug, Clone, PartialEq)]
pub struct DasParams {
    /// Receive f-number along x (lateral) and y (elevational): at depth z an
    /// element contributes if it is within z / (2 F) of the voxel on both axes.
    pub f_number: [f64; 2],
    /// Share of the aperture's half-width over which the apodisation tapers
    /// (smoothstep) to zero at its edge.
    pub taper_fraction: f64,
    pub kernel: Kernel,
    /// Worker threads (0: every core).
    pub threads: usize,
    /// Which transmit event of a one-event sequence to beamform. A
    /// multiplexed or amplitude-modulation sequence is composed into one
    /// virtual event first (see [`crate::receive`]) and this is ignored.
    pub event: usize,
    /// B-mode (the full transmits) or amplitude-modulation contrast.
    pub contrast: Contrast,
    /// Run the worker threads under SCHED_IDLE: they use only CPU time
    /// nothing else wants (the stage's own thread and heartbeat stay
    /// normal), so a beamformer that takes every frame it can never slows
    /// the scanner on a machine with few cores.
    pub idle_workers: bool,
    /// Run the worker threads this many steps nicer than the stage (0: as
    /// the stage). Unlike SCHED_IDLE they still get their share beside
    /// other jobs on the machine.
    pub workers_nicer_by: i32,
    /// Length of the envelope in depth (full width at half maximum), mm:
    /// the analytic signal is band-limited so that a grid sampling depth at
    /// about this step samples a smooth image (see [`crate::analytic`]). 0
    /// keeps the full band (the finest axial resolution, for fine grids).
    pub envelope_fwhm_mm: f64,
    /// Delay-and-sum, or the covariance-to-variance coherence beamformer.
    pub beamformer: Beamformer,
    /// CoV only: the incoherent power never counts as less than this share
    /// of the mean channel power, so a noise-free point does not divide by
    /// zero (the weight is at most 1 / floor).
    pub cov_floor: f64,
    /// How a sample between samples is read.
    pub interpolation: Interpolation,
    /// RF or complex baseband channel data.
    pub input: Input,
    /// The elements summed ([`crate::aperture`]); `Auto` sums them all
    /// (the tracking plan resolves it, [`crate::tracking`]).
    pub aperture: ReceiveAperture,
    /// Where a block aperture is centred: lateral and elevational, mm (the
    /// tracking volume's centre).
    pub aperture_centre_mm: [f64; 2],
}

impl Default for DasParams {
    fn default() -> Self {
        DasParams {
            f_number: [1.0, 1.0],
            taper_fraction: 0.25,
            kernel: Kernel::Auto,
            threads: 0,
            event: 0,
            contrast: Contrast::BMode,
            idle_workers: false,
            workers_nicer_by: 0,
            envelope_fwhm_mm: 0.0,
            beamformer: Beamformer::Das,
            cov_floor: 0.01,
            interpolation: Interpolation::Linear,
            input: Input::Rf,
            aperture: ReceiveAperture::All,
            aperture_centre_mm: [0.0; 2],
        }
    }
}

impl DasParams {
    /// The parameters a pipeline's `[beamform]` section names.
    pub fn from_config(b: &wire::config::Beamform) -> Result<DasParams, BeamformError> {
        Ok(DasParams {
            f_number: [b.f_number_lateral, b.f_number_elevational],
            kernel: Kernel::from_name(&b.kernel)?,
            threads: b.threads as usize,
            envelope_fwhm_mm: b.envelope_fwhm_mm,
            contrast: Contrast::from_name(&b.contrast)?,
            idle_workers: b.idle_workers,
            workers_nicer_by: 0,
            beamformer: Beamformer::from_name(&b.beamformer)?,
            interpolation: Interpolation::from_name(&b.interpolation)?,
            aperture: ReceiveAperture::parse(&b.aperture).map_err(|expected| BeamformError::Aperture(format!("{:?}: expected {expected}", b.aperture)))?,
            ..DasParams::default()
        })
    }
}

/// What a voxel's value is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beamformer {
    /// The magnitude of the delay-and-sum of the analytic signal.
    Das,
    /// Covariance-to-variance: the DAS magnitude weighted by the ratio of
    /// the delayed channels' mean covariance (coherent power) to their
    /// variance (incoherent power); see `docs/BEAMFORMING.md`.
    Cov,
}

impl Beamformer {
    /// `"das"` or `"cov"`.
    pub fn from_name(name: &str) -> Result<Beamformer, BeamformError> {
        match name {
            "das" => Ok(Beamformer::Das),
            "cov" => Ok(Beamformer::Cov),
            other => Err(BeamformError::UnknownName("beamformer", other.into(), "\"das\" or \"cov\"")),
        }
    }
}

/// How the analytic signal is read between its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interpolation {
    /// Linear, at 4 samples a period: phase within 4 degrees for one channel.
    Linear,
    /// The analytic signal upsampled 4 times by its band-limited (windowed
    /// sinc) interpolator, then linear: a 16-fold smaller delay error, for
    /// fine offline grids; the window of samples is 4 times longer.
    Sinc,
}

impl Interpolation {
    /// `"linear"` or `"sinc"`.
    pub fn from_name(name: &str) -> Result<Interpolation, BeamformError> {
        match name {
            "linear" => Ok(Interpolation::Linear),
            "sinc" => Ok(Interpolation::Sinc),
            other => Err(BeamformError::UnknownName("interpolation", other.into(), "\"linear\" or \"sinc\"")),
        }
    }

    fn upsample(self) -> usize {
        match self {
            Interpolation::Linear => 1,
            Interpolation::Sinc => 4,
        }
    }
}

/// The form of the channel data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// Real RF samples, i16, `[event][channel][sample]` (the scanner's frames).
    Rf,
    /// Complex baseband, f32 `(re, im)` pairs, `[event][channel][sample][2]`,
    /// demodulated at this frequency; the sequence's sampling frequency is
    /// the IQ rate.
    Iq { demodulation_hz: f64 },
}

/// IQ channel data that can be beamformed: no NaN or infinite value.
fn check_finite(iq: &[f32]) -> Result<(), BeamformError> {
    match iq.iter().position(|v| !v.is_finite()) {
        Some(at) => Err(BeamformError::NotFinite(if iq[at].is_nan() { "NaN" } else { "infinite" }, at / 2)),
        None => Ok(()),
    }
}

/// Where a frame's voxels go: their values (magnitude, CoV), or the
/// complex sums.
enum Out<'a> {
    Values(&'a mut [f32]),
    Complex(&'a mut [[f32; 2]]),
}

impl Out<'_> {
    fn len(&self) -> usize {
        match self {
            Out::Values(v) => v.len(),
            Out::Complex(v) => v.len(),
        }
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
    fn per_sample(&self) -> usize {
        match self {
            Channels::Rf(_) => 1,
            Channels::Iq(_) => 2,
        }
    }

    fn len(&self) -> usize {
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
    pub(crate) fn new(seq: &SequenceDescriptor, params: &DasParams, window: (isize, usize)) -> Signal {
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
    pub(crate) fn of(seq: &SequenceDescriptor, params: &DasParams) -> Rate {
        let up = params.interpolation.upsample();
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

/// Everything about a grid that does not change from frame to frame.
pub struct DasPlan {
    pub(crate) grid: Grid,
    pub(crate) nz: usize,
    pub(crate) chunks: usize,
    /// Column (x, y) positions, samples.
    pub(crate) columns: Vec<[f32; 2]>,
    /// Transmit delay of each column's (x, y) (zero unless steered), samples.
    pub(crate) column_tx: Vec<f32>,
    /// Element (x, y) per receive channel, samples.
    pub(crate) elements: Vec<[f32; 2]>,
    /// Per depth lane (chunks x CHUNK, padded with the last depth): z^2,
    /// transmit delay from the window start, and 2F/z on each axis.
    pub(crate) z2: Vec<f32>,
    pub(crate) tx: Vec<f32>,
    pub(crate) kx: Vec<f32>,
    pub(crate) ky: Vec<f32>,
    pub(crate) taper: f32,
    pub(crate) window_lo: isize,
    pub(crate) window_len: usize,
    signal: Signal,
    /// Output samples of the analytic signal per input sample.
    per_input: usize,
    n_samples: usize,
    n_channels: usize,
    event: usize,
    input: Input,
    pub(crate) kernel: Kernel,
    pool: rayon::ThreadPool,
    lattice: Option<LatticePlan>,
    /// How the frame becomes one all-element event (None: it already is),
    /// and the input samples of it the plan reads.
    receive: Option<(Receive, std::ops::Range<usize>)>,
    beamformer: Beamformer,
    cov_floor: f32,
    /// CoV only: per voxel (grid order), the apodisation's sum and sum of
    /// squares over the channels that reach it.
    apodisation_sums: Vec<[f32; 2]>,
}

/// Caller-owned buffers for [`DasPlan::beamform`], so a frame allocates nothing.
pub struct Scratch {
    pub(crate) analytic: Vec<i16>,
    pub(crate) acc: Vec<f32>,
    /// CoV only: the sums of squared magnitudes, laid out as `acc`.
    pub(crate) power: Vec<f32>,
    lattice: Option<LatticeScratch>,
    composed: Vec<i16>,
    composed_iq: Vec<f32>,
}

/// The value the column kernels' analytic rows hold when the plan measures
/// its apodisation sums.
const UNIT: i16 = 1000;

impl DasPlan {
    pub fn new(seq: &SequenceDescriptor, grid: Grid, params: &DasParams) -> Result<DasPlan, BeamformError> {
        if !(params.cov_floor.is_finite() && params.cov_floor > 0.0) {
            return Err(BeamformError::BadParameter("cov_floor", params.cov_floor));
        }
        if let Input::Iq { demodulation_hz } = params.input
            && !(demodulation_hz.is_finite() && demodulation_hz >= 0.0 && demodulation_hz < seq.sampling_frequency_hz * 4.0)
        {
            return Err(BeamformError::BadParameter("demodulation_hz", demodulation_hz));
        }
        let receive = Receive::new(seq, params.contrast, params.aperture, params.aperture_centre_mm)?;
        let mut plan = if receive.is_identity() {
            DasPlan::new_one_event(seq, grid, params)?
        } else {
            let mut plan = DasPlan::new_one_event(receive.sequence(), grid, &DasParams { event: 0, ..params.clone() })?;
            // The input samples the kernels read: the window and the filter's reach.
            let (lo, len) = match &plan.lattice {
                Some(l) => l.window(),
                None => (plan.window_lo, plan.window_len),
            };
            let u = plan.per_input as isize;
            let reach = plan.signal.half_len() as isize + 2;
            let (first, last) = (lo.div_euclid(u) - reach, (lo + len as isize).div_euclid(u) + 1 + reach);
            let range = first.max(0) as usize..(last.max(0) as usize).min(plan.n_samples);
            plan.receive = Some((receive, range));
            plan
        };
        if plan.beamformer == Beamformer::Cov {
            plan.apodisation_sums = plan.measure_apodisation()?;
        }
        Ok(plan)
    }

    fn new_one_event(seq: &SequenceDescriptor, grid: Grid, params: &DasParams) -> Result<DasPlan, BeamformError> {
        let event = seq.events.get(params.event).ok_or(BeamformError::NoSuchEvent(params.event, seq.events.len()))?;
        if grid.is_empty() {
            return Err(BeamformError::EmptyGrid);
        }
        for f in params.f_number {
            if !(f.is_finite() && f > 0.0) {
                return Err(BeamformError::BadParameter("f_number", f));
            }
        }
        if !(0.0..=1.0).contains(&params.taper_fraction) {
            return Err(BeamformError::BadParameter("taper_fraction", params.taper_fraction));
        }
        let rate = Rate::of(seq, params);
        let spm = rate.samples_per_mm(seq);
        let [nx, ny, nz] = grid.dims_usize();
        if grid.origin_mm.0[2] - 0.5 * grid.spacing_mm[2] <= 0.0 {
            return Err(BeamformError::GridAboveProbe(grid.origin_mm.0[2]));
        }
        let elements: Vec<[f32; 2]> = event
            .rx_channel_elements
            .iter()
            .map(|&e| {
                let p = seq.probe.element_positions_mm[e as usize];
                [(p[0] as f64 * spm) as f32, (p[1] as f64 * spm) as f32]
            })
            .collect();
        let common = |lattice, kernel, pool, window: (isize, usize)| DasPlan {
            grid,
            nz,
            chunks: 0,
            columns: Vec::new(),
            column_tx: Vec::new(),
            elements: elements.clone(),
            z2: Vec::new(),
            tx: Vec::new(),
            kx: Vec::new(),
            ky: Vec::new(),
            taper: params.taper_fraction as f32,
            window_lo: window.0,
            window_len: window.1,
            signal: Signal::new(seq, params, window),
            per_input: rate.per_input,
            n_samples: seq.n_samples as usize,
            n_channels: seq.n_channels as usize,
            event: params.event,
            input: params.input,
            kernel,
            pool,
            lattice,
            receive: None,
            beamformer: params.beamformer,
            cov_floor: params.cov_floor as f32,
            apodisation_sums: Vec::new(),
        };
        let lattice = match params.kernel {
            Kernel::Lattice => Some(LatticePlan::new(seq, grid, params)?),
            Kernel::Auto => LatticePlan::new(seq, grid, params).ok(),
            _ => None,
        };
        if let Some(lattice) = lattice {
            // The column tables are not needed: keep the plan small.
            let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().map_err(|e| BeamformError::Threads(e.to_string()))?;
            let window = lattice.window();
            return Ok(common(Some(lattice), Kernel::Lattice, pool, window));
        }
        let kernel = if params.kernel == Kernel::Auto { Kernel::best() } else { params.kernel };

        // Plane-wave transmit: the wavefront reaches p at n . p / c.
        let [ax, ay] = event.plane_wave_angles_rad;
        let n = [ax.sin(), ay.sin(), (1.0 - ax.sin().powi(2) - ay.sin().powi(2)).max(0.0).sqrt()];
        let t0 = seq.t0_s * rate.hz;

        let mut columns = Vec::with_capacity(nx * ny);
        let mut column_tx = Vec::with_capacity(nx * ny);
        for ix in 0..nx {
            for iy in 0..ny {
                let p = grid.position(ix, iy, 0).0;
                columns.push([(p[0] * spm) as f32, (p[1] * spm) as f32]);
                column_tx.push(((n[0] * p[0] + n[1] * p[1]) * spm) as f32);
            }
        }

        // The window of samples any voxel-element pair can reach: nearest
        // and farthest element of the aperture's bounding box per voxel.
        let (mut ex_lo, mut ex_hi, mut ey_lo, mut ey_hi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for e in &event.rx_channel_elements {
            let p = seq.probe.element_positions_mm[*e as usize];
            ex_lo = ex_lo.min(p[0] as f64);
            ex_hi = ex_hi.max(p[0] as f64);
            ey_lo = ey_lo.min(p[1] as f64);
            ey_hi = ey_hi.max(p[1] as f64);
        }
        let (mut tau_min, mut tau_max) = (f64::MAX, f64::MIN);
        for ix in 0..nx {
            for iy in 0..ny {
                for iz in [0, nz - 1] {
                    let p = grid.position(ix, iy, iz).0;
                    let tx = (n[0] * p[0] + n[1] * p[1] + n[2] * p[2]) * spm - t0;
                    let near_x = p[0].clamp(ex_lo, ex_hi) - p[0];
                    let near_y = p[1].clamp(ey_lo, ey_hi) - p[1];
                    let far_x = (p[0] - ex_lo).abs().max((p[0] - ex_hi).abs());
                    let far_y = (p[1] - ey_lo).abs().max((p[1] - ey_hi).abs());
                    let r_min = (near_x * near_x + near_y * near_y + p[2] * p[2]).sqrt() * spm;
                    let r_max = (far_x * far_x + far_y * far_y + p[2] * p[2]).sqrt() * spm;
                    tau_min = tau_min.min(tx + r_min);
                    tau_max = tau_max.max(tx + r_max);
                }
            }
        }
        let window_lo = tau_min.floor() as isize - 2;
        let window_len = (tau_max.ceil() as isize + 3 - window_lo) as usize;

        let chunks = nz.div_ceil(CHUNK);
        let lanes = chunks * CHUNK;
        let (mut z2, mut tx, mut kx, mut ky) = (vec![0.0; lanes], vec![0.0; lanes], vec![0.0; lanes], vec![0.0; lanes]);
        for lane in 0..lanes {
            let iz = lane.min(nz - 1);
            let z_mm = grid.position(0, 0, iz).0[2];
            let z = z_mm * spm;
            z2[lane] = (z * z) as f32;
            tx[lane] = (n[2] * z - t0 - window_lo as f64) as f32;
            kx[lane] = (2.0 * params.f_number[0] / z) as f32;
            ky[lane] = (2.0 * params.f_number[1] / z) as f32;
        }
        let pool = worker_pool(params.threads, "das", params.idle_workers, params.workers_nicer_by)?;
        Ok(DasPlan { chunks, columns, column_tx, z2, tx, kx, ky, ..common(None, kernel, pool, (window_lo, window_len)) })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Samples of each channel the grid reads (the analytic window), in
    /// output samples of the analytic signal.
    pub fn window(&self) -> (isize, usize) {
        (self.window_lo, self.window_len)
    }

    pub fn scratch(&self) -> Scratch {
        let composed_len = self.receive.as_ref().map_or(0, |(r, _)| r.composed_len());
        let (composed, composed_iq) = match self.input {
            Input::Rf => (vec![0; composed_len], Vec::new()),
            Input::Iq { .. } => (Vec::new(), vec![0.0; 2 * composed_len]),
        };
        let cov = self.beamformer == Beamformer::Cov;
        if let Some(l) = &self.lattice {
            return Scratch { analytic: Vec::new(), acc: Vec::new(), power: Vec::new(), lattice: Some(l.scratch(cov)), composed, composed_iq };
        }
        let acc_len = self.columns.len() * self.chunks * ACC_PER_CHUNK;
        Scratch {
            analytic: vec![0; self.elements.len() * 2 * self.window_len],
            acc: vec![0.0; acc_len],
            // Only a CoV plan writes it; the same size either way keeps the
            // workers' split simple (a few hundred kB for the tracking cube).
            power: vec![0.0; acc_len],
            lattice: None,
            composed,
            composed_iq,
        }
    }

    /// Beamforms one RF frame (`[event][channel][sample]` i16, as its
    /// sequence lays it out) into `out`, in the grid's order.
    pub fn beamform(&self, rf: &[i16], scratch: &mut Scratch, out: &mut [f32]) -> Result<(), BeamformError> {
        if self.input != Input::Rf {
            return Err(BeamformError::InputMismatch { planned: "IQ", given: "RF" });
        }
        self.beamform_channels(Channels::Rf(rf), scratch, Out::Values(out))
    }

    /// The complex delay-and-sum of one frame (RF or IQ, as planned),
    /// `(I, Q)` per voxel, in the grid's order, before any magnitude or
    /// coherence weight (the CoV weight applies to magnitudes only): the
    /// image in which the echoes of nearby scatterers add linearly. The
    /// column kernels only (a plan on the lattice gives magnitudes).
    pub fn beamform_complex(&self, data: Channels, scratch: &mut Scratch, out: &mut [[f32; 2]]) -> Result<(), BeamformError> {
        match (data, self.input) {
            (Channels::Rf(_), Input::Iq { .. }) => return Err(BeamformError::InputMismatch { planned: "IQ", given: "RF" }),
            (Channels::Iq(_), Input::Rf) => return Err(BeamformError::InputMismatch { planned: "RF", given: "IQ" }),
            (Channels::Iq(iq), _) => check_finite(iq)?,
            (Channels::Rf(_), Input::Rf) => {}
        }
        if self.lattice.is_some() {
            return Err(BeamformError::NotALattice("it gives magnitudes only; for complex voxels plan with kernel \"avx2\" or \"portable\""));
        }
        self.beamform_channels(data, scratch, Out::Complex(out))
    }

    /// Beamforms one frame of complex baseband channel data
    /// (`[event][channel][sample]` of `(re, im)` f32 pairs).
    pub fn beamform_iq(&self, iq: &[f32], scratch: &mut Scratch, out: &mut [f32]) -> Result<(), BeamformError> {
        if self.input == Input::Rf {
            return Err(BeamformError::InputMismatch { planned: "RF", given: "IQ" });
        }
        check_finite(iq)?;
        self.beamform_channels(Channels::Iq(iq), scratch, Out::Values(out))
    }

    fn beamform_channels(&self, data: Channels, scratch: &mut Scratch, out: Out) -> Result<(), BeamformError> {
        let Some((receive, range)) = &self.receive else {
            return self.beamform_one_event(data, scratch, out);
        };
        match data {
            Channels::Rf(rf) => {
                let mut composed = std::mem::take(&mut scratch.composed);
                let result = receive.compose(rf, range.clone(), 1, &mut composed).and_then(|()| self.beamform_one_event(Channels::Rf(&composed), scratch, out));
                scratch.composed = composed;
                result
            }
            Channels::Iq(iq) => {
                let mut composed = std::mem::take(&mut scratch.composed_iq);
                let result = receive.compose(iq, range.clone(), 2, &mut composed).and_then(|()| self.beamform_one_event(Channels::Iq(&composed), scratch, out));
                scratch.composed_iq = composed;
                result
            }
        }
    }

    fn beamform_one_event(&self, data: Channels, scratch: &mut Scratch, mut out: Out) -> Result<(), BeamformError> {
        let per_event = self.n_channels * self.n_samples * data.per_sample();
        if !data.len().is_multiple_of(per_event) || data.len() / per_event <= self.event {
            return Err(BeamformError::FrameSize { got: data.len(), per_event });
        }
        let data = match data {
            Channels::Rf(rf) => Channels::Rf(&rf[self.event * per_event..(self.event + 1) * per_event]),
            Channels::Iq(iq) => Channels::Iq(&iq[self.event * per_event..(self.event + 1) * per_event]),
        };
        if let (Some(l), Out::Values(out)) = (&self.lattice, &mut out) {
            let s = scratch.lattice.as_mut().ok_or(BeamformError::ScratchMismatch)?;
            return l.beamform(&self.signal, data, s, out, self.cov());
        }
        if out.len() != self.grid.len() {
            return Err(BeamformError::OutputSize { got: out.len(), needed: self.grid.len() });
        }
        let acc_len = self.columns.len() * self.chunks * ACC_PER_CHUNK;
        if scratch.analytic.len() != self.elements.len() * 2 * self.window_len || scratch.acc.len() != acc_len || scratch.power.len() != acc_len {
            return Err(BeamformError::ScratchMismatch);
        }
        let ns = self.n_samples;
        let w2 = 2 * self.window_len;
        let gain = data.i16_gain();
        self.pool.install(|| {
            // One pair of row buffers per worker, not per channel.
            scratch.analytic.par_chunks_mut(w2).enumerate().for_each_init(
                || (vec![0f32; self.window_len], vec![0f32; self.window_len]),
                |(re, im), (ch, row)| {
                    re.fill(0.0);
                    im.fill(0.0);
                    self.signal.window_f32(data, ch, ns, self.window_lo, re, im);
                    for (k, pair) in row.chunks_exact_mut(2).enumerate() {
                        pair[0] = crate::analytic::saturate_f32(re[k] * gain);
                        pair[1] = crate::analytic::saturate_f32(im[k] * gain);
                    }
                },
            );
        });
        let (scale, cov) = (1.0 / (FRAC_ONE as f32 * gain), self.cov());
        match out {
            Out::Values(out) => self.sum_columns(scratch, out, |cols, acc, power, out| self.voxel_values(cols, acc, power, scale, cov.as_ref(), out)),
            Out::Complex(out) => {
                let acc_per_col = self.chunks * ACC_PER_CHUNK;
                self.sum_columns(scratch, out, |cols, acc, _, out| {
                    for k in 0..cols.len() {
                        for iz in 0..self.nz {
                            let (i, q) = self.lane_iq(&acc[k * acc_per_col..(k + 1) * acc_per_col], iz);
                            out[k * self.nz + iz] = [i * scale, q * scale];
                        }
                    }
                })
            }
        }
        Ok(())
    }

    fn cov(&self) -> Option<Cov<'_>> {
        (self.beamformer == Beamformer::Cov).then_some(Cov { floor: self.cov_floor, apodisation_sums: &self.apodisation_sums })
    }

    /// The column kernels over the analytic rows in `scratch`; then
    /// `finish(columns, sums, power sums, their part of out)` for each
    /// worker's columns (`out` holds `nz` values a column).
    fn sum_columns<T: Send>(&self, scratch: &mut Scratch, out: &mut [T], finish: impl Fn(std::ops::Range<usize>, &[f32], Option<&[f32]>, &mut [T]) + Sync) {
        let cov = self.beamformer == Beamformer::Cov;
        self.pool.install(|| {
            // Columns split between workers; each owns its accumulators and
            // its part of the output (columns are contiguous in z-fastest order).
            let tasks = (rayon::current_num_threads() * 4).max(1);
            let cols_per_task = self.columns.len().div_ceil(tasks);
            let acc_per_col = self.chunks * ACC_PER_CHUNK;
            let analytic = &scratch.analytic;
            scratch
                .acc
                .par_chunks_mut(cols_per_task * acc_per_col)
                .zip(scratch.power.par_chunks_mut(cols_per_task * acc_per_col))
                .zip(out.par_chunks_mut(cols_per_task * self.nz))
                .enumerate()
                .for_each(|(t, ((acc, power), out))| {
                    let first = t * cols_per_task;
                    let cols = first..(first + cols_per_task).min(self.columns.len());
                    acc.fill(0.0);
                    let mut power = cov.then_some(power);
                    if let Some(p) = power.as_deref_mut() {
                        p.fill(0.0);
                    }
                    match self.kernel {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: Kernel::Avx2 is only chosen when the CPU has AVX2 and FMA.
                        Kernel::Avx2 => unsafe { crate::kernel_avx2::accumulate(self, analytic, cols.clone(), acc, power.as_deref_mut()) },
                        _ => crate::kernel_portable::accumulate(self, analytic, cols.clone(), acc, power.as_deref_mut()),
                    }
                    finish(cols, acc, power.as_deref(), out);
                });
        });
    }

    /// Each voxel's value from its column's sums, in the grid's order.
    fn voxel_values(&self, cols: std::ops::Range<usize>, acc: &[f32], power: Option<&[f32]>, scale: f32, cov: Option<&Cov>, out: &mut [f32]) {
        let acc_per_col = self.chunks * ACC_PER_CHUNK;
        for (k, c) in cols.enumerate() {
            let a = &acc[k * acc_per_col..(k + 1) * acc_per_col];
            let o = &mut out[k * self.nz..(k + 1) * self.nz];
            for (iz, v) in o.iter_mut().enumerate() {
                let (i, q) = self.lane_iq(a, iz);
                let (i, q) = (i * scale, q * scale);
                *v = match (cov, power) {
                    (Some(cov), Some(p)) => {
                        let (pi, pq) = self.lane_iq(&p[k * acc_per_col..(k + 1) * acc_per_col], iz);
                        cov.value(i * i + q * q, (pi + pq) * scale * scale, c * self.nz + iz)
                    }
                    _ => (i * i + q * q).sqrt(),
                };
            }
        }
    }

    /// Runs the kernels on channels that are all 1 (after the filter):
    /// each voxel's sum is then that of its apodisation, and its power sum
    /// that of the apodisation's squares.
    fn measure_apodisation(&self) -> Result<Vec<[f32; 2]>, BeamformError> {
        if let Some(l) = &self.lattice {
            return Ok(l.apodisation_sums());
        }
        let mut scratch = self.scratch();
        for pair in scratch.analytic.chunks_exact_mut(2) {
            pair[0] = UNIT;
            pair[1] = 0;
        }
        let mut sums = vec![[0f32; 2]; self.grid.len()];
        let scale = 1.0 / (FRAC_ONE as f32 * UNIT as f32);
        let acc_per_col = self.chunks * ACC_PER_CHUNK;
        self.sum_columns(&mut scratch, &mut sums, |cols, acc, power, out| {
            let power = power.expect("a CoV plan sums powers");
            for k in 0..cols.len() {
                for iz in 0..self.nz {
                    let (a1, _) = self.lane_iq(&acc[k * acc_per_col..(k + 1) * acc_per_col], iz);
                    let (a2, _) = self.lane_iq(&power[k * acc_per_col..(k + 1) * acc_per_col], iz);
                    out[k * self.nz + iz] = [a1 * scale, a2 * scale * scale];
                }
            }
        });
        Ok(sums)
    }

    /// Where lane `iz`'s I and Q sit in a column's accumulators: the AVX2
    /// kernel keeps them in the order its unpacks produce.
    fn lane_iq(&self, a: &[f32], iz: usize) -> (f32, f32) {
        let chunk = iz / CHUNK;
        let lane = iz % CHUNK;
        let base = chunk * ACC_PER_CHUNK;
        match self.kernel {
            Kernel::Portable | Kernel::Auto | Kernel::Lattice => (a[base + 2 * lane], a[base + 2 * lane + 1]),
            Kernel::Avx2 => {
                // Per vector of 8 lanes: A holds lanes 0,1,4,5 and B 2,3,6,7,
                // each as (I, Q) pairs.
                let (vector, l) = (lane / 8, lane % 8);
                let (half, pos) = match l {
                    0 => (0, 0),
                    1 => (0, 1),
                    4 => (0, 2),
                    5 => (0, 3),
                    2 => (1, 0),
                    3 => (1, 1),
                    6 => (1, 2),
                    _ => (1, 3),
                };
                let at = base + vector * 16 + half * 8 + pos * 2;
                (a[at], a[at + 1])
            }
        }
    }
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

/// The plan's worker threads (`threads` 0: one per core), under SCHED_IDLE
/// (`idle`) or `nicer_by` steps nicer than the stage.
pub(crate) fn worker_pool(threads: usize, name: &'static str, idle: bool, nicer_by: i32) -> Result<rayon::ThreadPool, BeamformError> {
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("{name}-{i}"))
        .start_handler(move |_| {
            #[cfg(target_os = "linux")]
            if idle {
                let param = libc::sched_param { sched_priority: 0 };
                // SAFETY: a plain syscall on the calling thread (0: itself).
                unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
            }
            #[cfg(target_os = "linux")]
            if nicer_by > 0 {
                // SAFETY: plain syscalls on the calling thread (0: itself);
                // raising one's own niceness is always allowed.
                unsafe {
                    let own = libc::getpriority(libc::PRIO_PROCESS, 0);
                    libc::setpriority(libc::PRIO_PROCESS, 0, (own + nicer_by).min(19));
                }
            }
        })
        .build()
        .map_err(|e| BeamformError::Threads(e.to_string()))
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
