//! A beamforming plan: planned once per grid and sequence, run once per
//! frame with caller-owned buffers ([`BeamformPlan::scratch`]), over one of
//! the engines.
//!
//! What every engine shares is planned here: the frame's composition into
//! one all-element event (multiplexed or AM sequences, [`crate::receive`]),
//! the analytic signal ([`crate::signal`]), and for the CoV beamformer each
//! voxel's apodisation sums. The engine does the delay-and-sum:
//! - the column engine ([`crate::column`]) on any grid;
//! - the lattice engine ([`crate::lattice`]) on a grid whose lateral voxels
//!   are element positions, for an unsteered plane wave;
//! - the GPU engine (`crate::gpu`) on any grid, when `device` asks for it;
//!   it reads the RF frame as it comes and composes AM itself.

use crate::column::{ColumnPlan, ColumnScratch};
use crate::error::BeamformError;
use crate::lattice::{LatticePlan, LatticeScratch};
use crate::params::{BeamformParams, Beamformer, Device, Engine, Input, Kernel};
use crate::receive::Receive;
use crate::signal::{Channels, Cov, Rate, Signal, check_finite};
use wire::Grid;
use wire::sequence::SequenceDescriptor;

/// Everything about a grid that does not change from frame to frame.
pub struct BeamformPlan {
    grid: Grid,
    engine: EnginePlan,
    /// The analytic window the engine reads: first output sample, length.
    window: (isize, usize),
    signal: Signal,
    /// Output samples of the analytic signal per input sample.
    per_input: usize,
    n_samples: usize,
    n_channels: usize,
    event: usize,
    input: Input,
    /// How the frame becomes one all-element event (None: it already is),
    /// and the input samples of it the plan reads.
    receive: Option<(Receive, std::ops::Range<usize>)>,
    beamformer: Beamformer,
    cov_floor: f32,
    /// CoV only: per voxel (grid order), the apodisation's sum and sum of
    /// squares over the channels that reach it.
    apodisation_sums: Vec<[f32; 2]>,
}

enum EnginePlan {
    Column(ColumnPlan),
    Lattice(LatticePlan),
    #[cfg(feature = "gpu")]
    Gpu(crate::gpu::GpuPlan),
}

/// What a GPU plan reads beside the one-event sequence: the frame as it
/// comes, and per virtual channel the frame rows it is composed from.
#[cfg(feature = "gpu")]
struct GpuFrame {
    gpu: GpuHandle,
    rows: Vec<i32>,
    rows_per_channel: usize,
    frame_len: usize,
}

#[cfg(feature = "gpu")]
type GpuHandle = std::sync::Arc<crate::gpu::Gpu>;
/// Without the GPU engine there is never a GPU.
#[cfg(not(feature = "gpu"))]
type GpuHandle = std::convert::Infallible;
#[cfg(not(feature = "gpu"))]
type GpuFrame = std::convert::Infallible;

/// The GPU `device` asks for, if any (None: the CPU's engines).
#[cfg(feature = "gpu")]
fn open_gpu(device: Device) -> Result<Option<GpuHandle>, BeamformError> {
    crate::gpu::open(device)
}

/// The adapter `device` would beamform on, without opening it (None: the
/// CPU); an error for `gpu` where there is none, or no GPU engine.
#[cfg(feature = "gpu")]
pub fn find_adapter(device: Device) -> Result<Option<String>, BeamformError> {
    crate::gpu::find(device)
}

#[cfg(not(feature = "gpu"))]
pub fn find_adapter(device: Device) -> Result<Option<String>, BeamformError> {
    open_gpu(device).map(|_| None)
}

#[cfg(not(feature = "gpu"))]
fn open_gpu(device: Device) -> Result<Option<GpuHandle>, BeamformError> {
    match device {
        Device::Gpu => Err(BeamformError::NoGpuEngine),
        Device::Cpu | Device::Auto => Ok(None),
    }
}

/// Caller-owned buffers for [`BeamformPlan::beamform`], so a frame
/// allocates nothing.
pub struct Scratch {
    engine: EngineScratch,
    composed: Vec<i16>,
    composed_iq: Vec<f32>,
}

enum EngineScratch {
    Column(ColumnScratch),
    Lattice(LatticeScratch),
    /// IQ only: the analytic rows made on the host, `(re, im)` per
    /// sample, and one channel's window of each on the way.
    #[cfg(feature = "gpu")]
    Gpu {
        rows: Vec<f32>,
        re: Vec<f32>,
        im: Vec<f32>,
    },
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

impl BeamformPlan {
    pub fn new(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams) -> Result<BeamformPlan, BeamformError> {
        BeamformPlan::new_with(seq, grid, params, open_gpu(params.device)?)
    }

    /// A plan on this GPU, whatever `params.device` says (a context of
    /// the caller's: tests that lose one, a tool choosing its adapter).
    #[cfg(feature = "gpu")]
    pub fn new_on(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, gpu: GpuHandle) -> Result<BeamformPlan, BeamformError> {
        BeamformPlan::new_with(seq, grid, params, Some(gpu))
    }

    fn new_with(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, gpu: Option<GpuHandle>) -> Result<BeamformPlan, BeamformError> {
        if !(params.cov_floor.is_finite() && params.cov_floor > 0.0) {
            return Err(BeamformError::BadParameter("cov_floor", params.cov_floor));
        }
        if let Input::Iq { demodulation_hz } = params.input
            && !(demodulation_hz.is_finite() && demodulation_hz >= 0.0 && demodulation_hz < seq.sampling_frequency_hz * 4.0)
        {
            return Err(BeamformError::BadParameter("demodulation_hz", demodulation_hz));
        }
        let receive = Receive::new(seq, params.contrast, params.aperture, params.aperture_centre_mm)?;
        #[cfg(feature = "gpu")]
        let gpu = gpu.map(|gpu| {
            let nc = seq.n_channels as usize;
            let (rows, rows_per_channel) = if receive.is_identity() { ((0..nc).map(|c| (params.event * nc + c) as i32).collect(), 1) } else { receive.rows() };
            GpuFrame { gpu, rows, rows_per_channel, frame_len: seq.frame_len() }
        });
        let mut plan = if receive.is_identity() {
            BeamformPlan::new_one_event(seq, grid, params, gpu)?
        } else {
            let mut plan = BeamformPlan::new_one_event(receive.sequence(), grid, &BeamformParams { event: 0, ..params.clone() }, gpu)?;
            // The input samples the kernels read: the window and the filter's reach.
            let (lo, len) = plan.window;
            let u = plan.per_input as isize;
            let reach = plan.signal.half_len() as isize + 2;
            let (first, last) = (lo.div_euclid(u) - reach, (lo + len as isize).div_euclid(u) + 1 + reach);
            let range = first.max(0) as usize..(last.max(0) as usize).min(plan.n_samples);
            plan.receive = Some((receive, range));
            plan
        };
        if plan.beamformer == Beamformer::Cov {
            plan.apodisation_sums = match &plan.engine {
                EnginePlan::Lattice(l) => l.apodisation_sums(),
                EnginePlan::Column(c) => c.apodisation_sums(plan.grid.len()),
                // Summed with the voxels, on the device.
                #[cfg(feature = "gpu")]
                EnginePlan::Gpu(_) => Vec::new(),
            };
        }
        Ok(plan)
    }

    #[cfg(feature = "gpu")]
    fn new_one_event(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, gpu: Option<GpuFrame>) -> Result<BeamformPlan, BeamformError> {
        BeamformPlan::checked(seq, grid, params)?;
        let Some(frame) = gpu else {
            return BeamformPlan::new_on_cpu(seq, grid, params);
        };
        let window = crate::column::reach_window(seq, &grid, params);
        let signal = Signal::new(seq, params, window);
        let rate = Rate::of(seq, params);
        let event = &seq.events[params.event];
        let spm = rate.samples_per_mm(seq);
        let taps = match &signal {
            Signal::Rf(fir) => fir.flat_taps(),
            // IQ rows are made on the host.
            Signal::Iq(_) => (vec![[0; 4]], vec![0], vec![0.0]),
        };
        let layout = crate::gpu::Layout {
            grid: &grid,
            elements: event
                .rx_channel_elements
                .iter()
                .map(|&e| {
                    let p = seq.probe.element_positions_mm[e as usize];
                    [(p[0] as f64 * spm) as f32, (p[1] as f64 * spm) as f32]
                })
                .collect(),
            rows: frame.rows,
            rows_per_channel: frame.rows_per_channel,
            frame_len: frame.frame_len,
            n_samples: seq.n_samples as usize,
            window,
            taps,
            upsample: rate.per_input,
            samples_per_mm: spm,
            direction: crate::signal::plane_wave_direction(event.plane_wave_angles_rad),
            t0_samples: seq.t0_s * rate.hz,
            f_number: params.f_number,
            taper: params.taper_fraction,
            cov_floor: params.cov_floor,
        };
        let engine = EnginePlan::Gpu(crate::gpu::GpuPlan::new(frame.gpu, layout)?);
        Ok(BeamformPlan::with_engine(seq, grid, params, engine, window))
    }

    #[cfg(not(feature = "gpu"))]
    fn new_one_event(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, _gpu: Option<GpuFrame>) -> Result<BeamformPlan, BeamformError> {
        BeamformPlan::checked(seq, grid, params)?;
        BeamformPlan::new_on_cpu(seq, grid, params)
    }

    /// What every engine needs of the sequence, grid and parameters.
    fn checked(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams) -> Result<(), BeamformError> {
        seq.events.get(params.event).ok_or(BeamformError::NoSuchEvent(params.event, seq.events.len()))?;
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
        if grid.origin_mm.0[2] - 0.5 * grid.spacing_mm[2] <= 0.0 {
            return Err(BeamformError::GridAboveProbe(grid.origin_mm.0[2]));
        }
        Ok(())
    }

    fn new_on_cpu(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams) -> Result<BeamformPlan, BeamformError> {
        // The kernel asked for, resolved: the lattice where it applies.
        let lattice = match params.kernel {
            Kernel::Lattice => Some(LatticePlan::new(seq, grid, params)?),
            Kernel::Auto => LatticePlan::new(seq, grid, params).ok(),
            Kernel::Portable | Kernel::Avx2 => None,
        };
        let (engine, window) = match lattice {
            Some(l) => {
                let window = l.window();
                (EnginePlan::Lattice(l), window)
            }
            None => {
                let c = ColumnPlan::new(seq, grid, params, params.kernel)?;
                let window = c.window();
                (EnginePlan::Column(c), window)
            }
        };
        Ok(BeamformPlan::with_engine(seq, grid, params, engine, window))
    }

    fn with_engine(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, engine: EnginePlan, window: (isize, usize)) -> BeamformPlan {
        BeamformPlan {
            grid,
            engine,
            window,
            signal: Signal::new(seq, params, window),
            per_input: Rate::of(seq, params).per_input,
            n_samples: seq.n_samples as usize,
            n_channels: seq.n_channels as usize,
            event: params.event,
            input: params.input,
            receive: None,
            beamformer: params.beamformer,
            cov_floor: params.cov_floor as f32,
            apodisation_sums: Vec::new(),
        }
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The engine that runs, resolved from the kernel asked for.
    pub fn engine(&self) -> Engine {
        match &self.engine {
            EnginePlan::Lattice(_) => Engine::Lattice,
            EnginePlan::Column(c) => match c.kernel {
                crate::column::ColumnKernel::Portable => Engine::Portable,
                crate::column::ColumnKernel::Avx2 => Engine::Avx2,
            },
            #[cfg(feature = "gpu")]
            EnginePlan::Gpu(_) => Engine::Gpu,
        }
    }

    /// The GPU plan, when the plan runs on one.
    #[cfg(feature = "gpu")]
    pub fn gpu(&self) -> Option<&crate::gpu::GpuPlan> {
        match &self.engine {
            EnginePlan::Gpu(g) => Some(g),
            _ => None,
        }
    }

    /// The adapter that beamforms, as reports name it: the GPU's, or "cpu".
    pub fn adapter(&self) -> String {
        #[cfg(feature = "gpu")]
        if let Some(g) = self.gpu() {
            return g.gpu().adapter();
        }
        "cpu".into()
    }

    /// Samples of each channel the grid reads (the analytic window), in
    /// output samples of the analytic signal.
    pub fn window(&self) -> (isize, usize) {
        self.window
    }

    pub fn scratch(&self) -> Scratch {
        let composed_len = self.receive.as_ref().map_or(0, |(r, _)| r.composed_len());
        let (composed, composed_iq) = match self.input {
            Input::Rf => (vec![0; composed_len], Vec::new()),
            Input::Iq { .. } => (Vec::new(), vec![0.0; 2 * composed_len]),
        };
        let engine = match &self.engine {
            EnginePlan::Lattice(l) => EngineScratch::Lattice(l.scratch(self.beamformer == Beamformer::Cov)),
            EnginePlan::Column(c) => EngineScratch::Column(c.scratch()),
            #[cfg(feature = "gpu")]
            EnginePlan::Gpu(g) => {
                let iq = matches!(self.input, Input::Iq { .. });
                let sized = |n: usize| if iq { vec![0.0; n] } else { Vec::new() };
                EngineScratch::Gpu { rows: sized(g.analytic_len()), re: sized(self.window.1), im: sized(self.window.1) }
            }
        };
        Scratch { engine, composed, composed_iq }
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
    /// column engine only (the lattice engine gives magnitudes).
    pub fn beamform_complex(&self, data: Channels, scratch: &mut Scratch, out: &mut [[f32; 2]]) -> Result<(), BeamformError> {
        match (data, self.input) {
            (Channels::Rf(_), Input::Iq { .. }) => return Err(BeamformError::InputMismatch { planned: "IQ", given: "RF" }),
            (Channels::Iq(_), Input::Rf) => return Err(BeamformError::InputMismatch { planned: "RF", given: "IQ" }),
            (Channels::Iq(iq), _) => check_finite(iq)?,
            (Channels::Rf(_), Input::Rf) => {}
        }
        if matches!(self.engine, EnginePlan::Lattice(_)) {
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
        // The GPU reads the RF frame as it comes, rows and all.
        #[cfg(feature = "gpu")]
        if let (EnginePlan::Gpu(g), Channels::Rf(rf)) = (&self.engine, data) {
            return self.beamform_on_gpu(g, crate::gpu::Rows::Frame(rf), out);
        }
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

    fn beamform_one_event(&self, data: Channels, scratch: &mut Scratch, out: Out) -> Result<(), BeamformError> {
        let per_event = self.n_channels * self.n_samples * data.per_sample();
        if !data.len().is_multiple_of(per_event) || data.len() / per_event <= self.event {
            return Err(BeamformError::FrameSize { got: data.len(), per_event });
        }
        let data = match data {
            Channels::Rf(rf) => Channels::Rf(&rf[self.event * per_event..(self.event + 1) * per_event]),
            Channels::Iq(iq) => Channels::Iq(&iq[self.event * per_event..(self.event + 1) * per_event]),
        };
        match (&self.engine, &mut scratch.engine, out) {
            (EnginePlan::Lattice(l), EngineScratch::Lattice(s), Out::Values(out)) => l.beamform(&self.signal, data, s, out, self.cov()),
            (EnginePlan::Column(c), EngineScratch::Column(s), out) => {
                if out.len() != self.grid.len() {
                    return Err(BeamformError::OutputSize { got: out.len(), needed: self.grid.len() });
                }
                match out {
                    Out::Values(out) => c.beamform(&self.signal, data, self.n_samples, s, self.cov().as_ref(), out),
                    Out::Complex(out) => c.beamform_complex(&self.signal, data, self.n_samples, s, out),
                }
            }
            #[cfg(feature = "gpu")]
            (EnginePlan::Gpu(g), EngineScratch::Gpu { rows, re, im }, out) => {
                // IQ: the analytic rows on the host, beamformed on the device.
                let (lo, len) = self.window;
                if re.len() != len || im.len() != len {
                    return Err(BeamformError::ScratchMismatch);
                }
                for (ch, row) in rows.chunks_exact_mut(2 * len).enumerate() {
                    re.fill(0.0);
                    im.fill(0.0);
                    self.signal.window_f32(data, ch, self.n_samples, lo, re, im);
                    for (k, pair) in row.chunks_exact_mut(2).enumerate() {
                        pair[0] = re[k];
                        pair[1] = im[k];
                    }
                }
                self.beamform_on_gpu(g, crate::gpu::Rows::Analytic(rows), out)
            }
            (EnginePlan::Lattice(_), _, Out::Complex(_)) => {
                Err(BeamformError::NotALattice("it gives magnitudes only; for complex voxels plan with kernel \"avx2\" or \"portable\""))
            }
            _ => Err(BeamformError::ScratchMismatch),
        }
    }

    #[cfg(feature = "gpu")]
    fn beamform_on_gpu(&self, g: &crate::gpu::GpuPlan, rows: crate::gpu::Rows, out: Out) -> Result<(), BeamformError> {
        use crate::gpu::Mode;
        match out {
            Out::Values(out) => g.beamform(rows, if self.beamformer == Beamformer::Cov { Mode::Cov } else { Mode::Magnitude }, out),
            Out::Complex(out) => g.beamform(rows, Mode::Complex, out.as_flattened_mut()),
        }
    }

    fn cov(&self) -> Option<Cov<'_>> {
        (self.beamformer == Beamformer::Cov).then_some(Cov { floor: self.cov_floor, apodisation_sums: &self.apodisation_sums })
    }
}
