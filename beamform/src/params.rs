//! What a plan is asked for: the parameters of a beamformer, each choice a
//! type. The engine a plan resolves its kernel to is [`Engine`]; the kernel
//! asked for stays a [`Kernel`] (`auto` among them).

use crate::error::BeamformError;
use crate::receive::Contrast;
use wire::config::ReceiveAperture;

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
        }
    }
}

impl BeamformParams {
    /// The parameters a pipeline's `[beamform]` section names.
    pub fn from_config(b: &wire::config::Beamform) -> Result<BeamformParams, BeamformError> {
        Ok(BeamformParams {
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
            ..BeamformParams::default()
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

    pub(crate) fn upsample(self) -> usize {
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

/// The engine a plan runs, resolved from the [`Kernel`] asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// The column engine's plain-Rust kernel ([`crate::column`]).
    Portable,
    /// The column engine's AVX2 + FMA kernel.
    Avx2,
    /// The lattice engine ([`crate::lattice`]).
    Lattice,
}

impl Engine {
    /// The name of the kernel that runs (as `beamform.kernel` spells it).
    pub fn name(self) -> &'static str {
        match self {
            Engine::Portable => "portable",
            Engine::Avx2 => "avx2",
            Engine::Lattice => "lattice",
        }
    }
}
