//! The processing: how the tracking volume is beamformed (`[beamform]`),
//! registered (`[register]`) and followed (`[tracking]`).

use super::Checker;
use super::world::{Sequence, SequenceKind};
use serde::{Deserialize, Serialize};

/// `[beamform]`: the tracking volume and how it is formed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Beamform {
    /// Voxel size of the tracking volume, mm. Default 0.4 (two wavelengths).
    pub voxel_mm: f64,
    /// Edge of the tracking cube, mm, centred on the landmark (laterally a
    /// whole number of the lattice kernel's 8-voxel tiles). Default 7.2: on
    /// the lattice 24 x 24 x 18 voxels, whose estimate errs as little as the
    /// paper's 12.4 mm cube's at a third of the work (docs/BENCHMARKS.md,
    /// the tracking-volume table); its registration captures motions of up
    /// to about 2.9 mm from the reference (phase correlation's reach, about
    /// 40 % of the volume).
    pub tracking_size_mm: f64,
    /// Extent of the first, larger volume in which the landmark is found:
    /// lateral, elevational, depth, mm. Default [20, 20, 45].
    pub locate_size_mm: [f64; 3],
    /// Shallowest depth of the locating volume, mm. Default 3.
    pub locate_min_depth_mm: f64,
    /// Length in depth (full width at half maximum) of the envelope of one
    /// scatterer in the tracking volume, mm: the channel data are
    /// band-limited to it so that the 0.4 mm depth step samples a smooth image
    /// (the full band's envelope is about 0.12 mm long, and a registration on
    /// it undersampled finds false optima a fraction of a voxel apart). 0:
    /// the full band. Default 0.4.
    pub envelope_fwhm_mm: f64,
    /// Receive f-number along x (lateral). Default 1.0.
    pub f_number_lateral: f64,
    /// Receive f-number along y (elevational). Default 1.0.
    pub f_number_elevational: f64,
    /// Worker threads; 0 uses every core. Default 2.
    pub threads: u32,
    /// Put the tracking volume's lateral voxels on the element lattice
    /// (spacing = the element pitch, 0.3 mm, finer than `voxel_mm`), where
    /// voxel-element pairs share delays and the lattice kernel runs several
    /// times faster. With `false`, the volume is `voxel_mm` in every
    /// direction. Depth spacing is `voxel_mm` either way. Default true.
    pub lattice: bool,
    /// "auto" (the lattice kernel when the grid is on the lattice, else the
    /// fastest column kernel the CPU runs), "lattice", "avx2" or "portable".
    /// Default "auto".
    pub kernel: Kernel,
    /// Name this beamformer signs its volumes with. Default "das".
    pub name: String,
    /// Run the beamforming threads under SCHED_IDLE (see
    /// `beamform::BeamformParams::idle_workers`): they then get only CPU time
    /// nothing else on the machine wants, so any other job starves them.
    /// Default false: the stage's niceness puts the loop below the scanner
    /// and above other work (`stages.beamform.nice`), and the tracking
    /// volume fits its budget (`beamform.aperture`).
    pub idle_workers: bool,
    /// What the volumes show: "bmode" (the full transmits: what tracking
    /// registers) or "am" (amplitude-modulation contrast, full - (half A +
    /// half B): the bubbles; needs sequence.kind = "am"). Default "bmode".
    pub contrast: Contrast,
    /// "das" (delay-and-sum: the envelope) or "cov" (the covariance-to-
    /// variance coherence beamformer: the envelope weighted by how coherent
    /// the delayed channels are; narrower points, darker clutter, about
    /// twice the time). Default "das".
    pub beamformer: Beamformer,
    /// How the channel data are read between samples: "linear" (at 4
    /// samples a period) or "sinc" (upsampled 4 times by a windowed sinc
    /// first: a 16-fold smaller interpolation error, a 4 times longer
    /// window of samples). Default "linear".
    pub interpolation: Interpolation,
    /// The receive aperture the tracking volume is summed over (see
    /// [`ReceiveAperture`]): "all" (every element), "block:CxR" (the C x R
    /// elements under the landmark), "sparse:N" (every Nth element along
    /// each axis, the volume's lateral voxels N pitches apart),
    /// "sub-aperture:K" (the elements of the multiplexer's sub-aperture K)
    /// or "auto": the whole aperture where one tracking volume costs at most
    /// a quarter of the machine's CPU per frame interval (timed on the first
    /// frame, on the stage's threads; a machine of 16 cores runs it at
    /// 85 Hz), else "block:16x16", whose estimate errs (p99) within 0.01 mm
    /// of the whole aperture's at a quarter of the work (docs/BENCHMARKS.md,
    /// the tracking-volume table). The landmark is always found with every
    /// element. Default "auto".
    pub aperture: String,
    /// Where the volumes are beamformed: "cpu" (the column and lattice
    /// kernels), "gpu" (the GPU engine on the first adapter the system
    /// offers, a software one such as Mesa's lavapipe included; `supervisor
    /// start` refuses the pipeline when there is none) or "auto" (a hardware GPU where
    /// one is found, else the CPU). The report and the stage's log name the
    /// adapter that ran. Default "cpu".
    pub device: Device,
}

choice! {
    /// Where a beamformer runs (`beamform.device`).
    pub enum Device {
        /// The CPU engines (column and lattice kernels).
        Cpu = "cpu",
        /// The GPU engine (wgpu: Vulkan, Metal or DX12), on any adapter.
        Gpu = "gpu",
        /// A hardware GPU where the system has one, else the CPU.
        Auto = "auto",
    }
}

choice! {
    /// Which inner loop a beamformer asks for (`beamform.kernel`).
    pub enum Kernel {
        /// The fastest that applies: the lattice kernel for an unsteered
        /// plane wave on a lattice probe and grid, else the best column
        /// kernel for this CPU.
        Auto = "auto",
        /// Voxels on the element lattice share each offset's delay.
        Lattice = "lattice",
        /// The column kernel for x86-64 AVX2 + FMA.
        Avx2 = "avx2",
        /// The column kernel in plain Rust, any CPU.
        Portable = "portable",
    }
}

choice! {
    /// What the volumes show (`beamform.contrast`).
    pub enum Contrast {
        /// Echo amplitude of the full-aperture transmits.
        BMode = "bmode",
        /// What amplitude modulation keeps: the nonlinear echoes (bubbles).
        AmplitudeModulation = "am",
    }
}

choice! {
    /// What a voxel's value is (`beamform.beamformer`).
    pub enum Beamformer {
        /// The magnitude of the delay-and-sum of the analytic signal.
        Das = "das",
        /// Covariance-to-variance: the DAS magnitude weighted by the ratio
        /// of the delayed channels' mean covariance (coherent power) to
        /// their variance (incoherent power); see `docs/BEAMFORMING.md`.
        Cov = "cov",
    }
}

choice! {
    /// How the analytic signal is read between its samples
    /// (`beamform.interpolation`).
    pub enum Interpolation {
        /// Linear, at 4 samples a period: phase within 4 degrees for one channel.
        Linear = "linear",
        /// The analytic signal upsampled 4 times by its band-limited
        /// (windowed sinc) interpolator, then linear: a 16-fold smaller
        /// delay error, for fine offline grids; the window of samples is 4
        /// times longer.
        Sinc = "sinc",
    }
}

/// Which elements a volume is summed over (`beamform.aperture`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReceiveAperture {
    /// Every element of the probe.
    All,
    /// Every `step`th element along each lattice axis: a sparse array of
    /// the whole aperture's extent, 1/step^2 of its elements.
    Sparse { step: u32 },
    /// The elements of the multiplexer's sub-aperture `k` (one receive
    /// event's channels).
    SubAperture(u32),
    /// The `columns` x `rows` block of elements under the volume's centre
    /// (the landmark).
    Block { columns: u32, rows: u32 },
    /// The whole aperture when it fits the stage's time, else the
    /// budgeted default ([`ReceiveAperture::BUDGET`]).
    Auto,
}

impl ReceiveAperture {
    /// What "auto" falls back to on a machine too slow for the whole
    /// aperture: the cheapest choice whose estimate errs (p99) within
    /// 0.01 mm of the whole aperture's on the same frames (the
    /// tracking-volume table of docs/BENCHMARKS.md).
    pub const BUDGET: ReceiveAperture = ReceiveAperture::Block { columns: 16, rows: 16 };

    /// The accepted spellings, for messages.
    pub const EXPECTED: &'static str = "\"auto\", \"all\", \"block:CxR\", \"sparse:N\" (N >= 2) or \"sub-aperture:K\"";

    /// Reads `beamform.aperture`'s value; the error says what is expected.
    pub fn parse(text: &str) -> Result<ReceiveAperture, String> {
        let expected = || Self::EXPECTED.to_string();
        let number = |v: &str| v.trim().parse::<u32>().map_err(|_| expected());
        match text.trim().split_once(':') {
            None if text.trim() == "all" => Ok(ReceiveAperture::All),
            None if text.trim() == "auto" => Ok(ReceiveAperture::Auto),
            Some(("sparse", n)) => match number(n)? {
                step @ 2.. => Ok(ReceiveAperture::Sparse { step }),
                _ => Err("\"sparse:N\" with N at least 2, every Nth element (\"all\" is every element)".into()),
            },
            Some(("sub-aperture", k)) => Ok(ReceiveAperture::SubAperture(number(k)?)),
            Some(("block", cr)) => {
                let (c, r) = cr.split_once('x').ok_or_else(expected)?;
                match (number(c)?, number(r)?) {
                    (columns @ 1.., rows @ 1..) => Ok(ReceiveAperture::Block { columns, rows }),
                    _ => Err("\"block:CxR\" with at least one element each way".into()),
                }
            }
            _ => Err(expected()),
        }
    }
}

impl std::fmt::Display for ReceiveAperture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReceiveAperture::All => write!(f, "all"),
            ReceiveAperture::Auto => write!(f, "auto"),
            ReceiveAperture::Sparse { step } => write!(f, "sparse:{step}"),
            ReceiveAperture::SubAperture(k) => write!(f, "sub-aperture:{k}"),
            ReceiveAperture::Block { columns, rows } => write!(f, "block:{columns}x{rows}"),
        }
    }
}

impl Default for Beamform {
    fn default() -> Self {
        Beamform {
            voxel_mm: 0.4,
            tracking_size_mm: 7.2,
            locate_size_mm: [20.0, 20.0, 45.0],
            locate_min_depth_mm: 3.0,
            envelope_fwhm_mm: 0.4,
            f_number_lateral: 1.0,
            f_number_elevational: 1.0,
            threads: 2,
            lattice: true,
            kernel: Kernel::Auto,
            name: "das".into(),
            contrast: Contrast::BMode,
            idle_workers: false,
            beamformer: Beamformer::Das,
            interpolation: Interpolation::Linear,
            aperture: "auto".into(),
            device: Device::Cpu,
        }
    }
}

/// `[register]`: the 3-DoF translation estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Register {
    /// Estimates below this confidence (normalised cross-correlation of the
    /// aligned volumes) are published as low-confidence. Default 0.5.
    pub min_confidence: f64,
    /// Gauss-Newton iterations at most. Default 30.
    pub max_iterations: u32,
    /// Convergence: stop when an update is below this, in voxels. Default 0.002.
    pub tolerance_voxels: f64,
}

impl Default for Register {
    fn default() -> Self {
        Register { min_confidence: 0.5, max_iterations: 30, tolerance_voxels: 0.002 }
    }
}

/// `[tracking]`: whether and how the arm follows the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tracking {
    /// Move the arm. With `false` everything runs and is recorded, but the
    /// arm holds. Default true.
    pub enabled: bool,
    /// Share of the measured displacement commanded each round. Default 1.0.
    pub gain: f64,
    /// The robot stage acts only on estimates at or above this confidence.
    /// Default 0.5.
    pub min_confidence: f64,
    /// Largest change of target between two commands, mm: larger jumps are
    /// physically impossible here and are rejected. Default 5.
    pub max_jump_mm: f64,
}

impl Default for Tracking {
    fn default() -> Self {
        Tracking { enabled: true, gain: 1.0, min_confidence: 0.5, max_jump_mm: 5.0 }
    }
}

impl Beamform {
    /// Its ranges; contrast volumes need an amplitude-modulation `sequence`.
    pub(super) fn check(&self, c: &mut Checker, sequence: &Sequence) {
        let b = self;
        c.range("beamform.voxel_mm", b.voxel_mm, 0.02, 2.0, false, "a voxel size in mm");
        c.range("beamform.tracking_size_mm", b.tracking_size_mm, 2.0, 40.0, false, "an edge in mm");
        for (i, v) in b.locate_size_mm.iter().enumerate() {
            c.range(&format!("beamform.locate_size_mm[{i}]"), *v, 1.0, 200.0, false, "an extent in mm");
        }
        c.range("beamform.locate_min_depth_mm", b.locate_min_depth_mm, 0.0, sequence.depth_mm, false, "a depth in mm");
        c.range("beamform.envelope_fwhm_mm", b.envelope_fwhm_mm, 0.0, 5.0, false, "a length in mm (0: the full band)");
        c.range("beamform.f_number_lateral", b.f_number_lateral, 0.1, 10.0, false, "an f-number");
        c.range("beamform.f_number_elevational", b.f_number_elevational, 0.1, 10.0, false, "an f-number");
        c.range("beamform.threads", b.threads as f64, 0.0, 256.0, false, "a thread count");
        if let Err(expected) = ReceiveAperture::parse(&b.aperture) {
            c.fail("beamform.aperture", expected, format!("{:?}", b.aperture));
        }
        if b.contrast == Contrast::AmplitudeModulation && sequence.kind != SequenceKind::AmplitudeModulation {
            c.fail("beamform.contrast", "\"bmode\": contrast volumes need sequence.kind = \"am\"", format!("{:?}", b.contrast.name()));
        }
        if b.name.is_empty() || b.name.len() > 32 {
            c.fail("beamform.name", "a name of 1 to 32 bytes", format!("{:?}", b.name));
        }
    }
}

impl Register {
    pub(super) fn check(&self, c: &mut Checker) {
        c.range("register.min_confidence", self.min_confidence, -1.0, 1.0, false, "a correlation");
        c.range("register.max_iterations", self.max_iterations as f64, 1.0, 1000.0, false, "a count");
        c.range("register.tolerance_voxels", self.tolerance_voxels, 0.0, 1.0, true, "a step in voxels");
    }
}

impl Tracking {
    pub(super) fn check(&self, c: &mut Checker) {
        c.range("tracking.gain", self.gain, 0.0, 1.5, true, "a gain");
        c.range("tracking.min_confidence", self.min_confidence, -1.0, 1.0, false, "a correlation");
        c.range("tracking.max_jump_mm", self.max_jump_mm, 0.0, 100.0, true, "a distance in mm");
    }
}
