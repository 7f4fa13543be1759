//! What a plan is asked for: the parameters of a beamformer, each choice a
//! type. The engine a plan resolves its kernel to is [`Engine`]; the kernel
//! asked for stays a [`Kernel`] (`auto` among them).

use crate::error::BeamformError;
use wire::config::ReceiveAperture;

/// The choices a beamformer is asked for, defined once with the pipeline's
/// other options ([`wire::config`]): which inner loop ([`Kernel`]), what a
/// voxel's value is ([`Beamformer`]), how samples are read between samples
/// ([`Interpolation`]) and what the volumes show ([`Contrast`]).
pub use wire::config::{Beamformer, Contrast, Device, Interpolation, Kernel};

/// How many times the analytic signal is upsampled before it is read.
pub(crate) fn upsampling(interpolation: Interpolation) -> usize {
    match interpolation {
        Interpolation::Linear => 1,
        Interpolation::Sinc => 4,
    }
}

/// How to beamform.
#[derive(Debug, Clone, PartialEq)]
pub struct BeamformParams {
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
    /// The CPU's engines, the GPU's, or the GPU where a hardware one is
    /// found ([`Device`]); on the GPU, `kernel` and `threads` do not apply.
    pub device: Device,
}

impl Default for BeamformParams {
    fn default() -> Self {
        BeamformParams {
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
            device: Device::Cpu,
        }
    }
}

impl BeamformParams {
    /// The parameters a pipeline's `[beamform]` section names.
    pub fn from_config(b: &wire::config::Beamform) -> Result<BeamformParams, BeamformError> {
        Ok(BeamformParams {
            f_number: [b.f_number_lateral, b.f_number_elevational],
            kernel: b.kernel,
            threads: b.threads as usize,
            envelope_fwhm_mm: b.envelope_fwhm_mm,
            contrast: b.contrast,
            idle_workers: b.idle_workers,
            workers_nicer_by: 0,
            beamformer: b.beamformer,
            interpolation: b.interpolation,
            device: b.device,
            aperture: ReceiveAperture::parse(&b.aperture).map_err(|expected| BeamformError::Aperture(format!("{:?}: expected {expected}", b.aperture)))?,
            ..BeamformParams::default()
        })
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

/// The engine a plan runs, resolved from the [`Kernel`] asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// The column engine's plain-Rust kernel ([`crate::column`]).
    Portable,
    /// The column engine's AVX2 + FMA kernel.
    Avx2,
    /// The lattice engine ([`crate::lattice`]).
    Lattice,
    /// The GPU engine (`crate::gpu`, with the "gpu" feature).
    Gpu,
}

impl Engine {
    /// The name of the kernel that runs (as `beamform.kernel` spells it).
    pub fn name(self) -> &'static str {
        match self {
            Engine::Portable => "portable",
            Engine::Avx2 => "avx2",
            Engine::Lattice => "lattice",
            Engine::Gpu => "gpu",
        }
    }
}
