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

use crate::analytic::AnalyticFir;
use crate::error::BeamformError;
use crate::lattice::{LatticePlan, LatticeScratch};
use crate::receive::{Contrast, Receive};
use rayon::prelude::*;
use wire::Grid;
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
            other => Err(BeamformError::UnknownKernel(other.into())),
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
    /// Length of the envelope in depth (full width at half maximum), mm:
    /// the analytic signal is band-limited so that a grid sampling depth at
    /// about this step samples a smooth image (see [`crate::analytic`]). 0
    /// keeps the full band (the finest axial resolution, for fine grids).
    pub envelope_fwhm_mm: f64,
}

impl Default for DasParams {
    fn default() -> Self {
        DasParams { f_number: [1.0, 1.0], taper_fraction: 0.25, kernel: Kernel::Auto, threads: 0, event: 0, contrast: Contrast::BMode, idle_workers: false, envelope_fwhm_mm: 0.0 }
    }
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
    fir: AnalyticFir,
    n_samples: usize,
    n_channels: usize,
    event: usize,
    pub(crate) kernel: Kernel,
    pool: rayon::ThreadPool,
    lattice: Option<LatticePlan>,
    /// How the frame becomes one all-element event (None: it already is),
    /// and the samples of it the plan reads.
    receive: Option<(Receive, std::ops::Range<usize>)>,
}

/// Caller-owned buffers for [`DasPlan::beamform`], so a frame allocates nothing.
pub struct Scratch {
    pub(crate) analytic: Vec<i16>,
    pub(crate) acc: Vec<f32>,
    lattice: Option<LatticeScratch>,
    composed: Vec<i16>,
}

impl DasPlan {
    pub fn new(seq: &SequenceDescriptor, grid: Grid, params: &DasParams) -> Result<DasPlan, BeamformError> {
        let receive = Receive::new(seq, params.contrast)?;
        if receive.is_identity() {
            return DasPlan::new_one_event(seq, grid, params);
        }
        let mut plan = DasPlan::new_one_event(receive.sequence(), grid, &DasParams { event: 0, ..params.clone() })?;
        // The samples the kernels read: the window and the FIR's reach.
        let (lo, len) = match &plan.lattice {
            Some(l) => l.window(),
            None => (plan.window_lo, plan.window_len),
        };
        let reach = plan.fir.half_len() as isize + 2;
        let range = (lo - reach).max(0) as usize..((lo + len as isize + reach).max(0) as usize).min(plan.n_samples);
        plan.receive = Some((receive, range));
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
        let spm = seq.sampling_frequency_hz / (seq.speed_of_sound_m_s * 1e3);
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
        // Plane-wave transmit: the wavefront reaches p at n . p / c.
        let [ax, ay] = event.plane_wave_angles_rad;
        let n = [ax.sin(), ay.sin(), (1.0 - ax.sin().powi(2) - ay.sin().powi(2)).max(0.0).sqrt()];
        let t0 = seq.t0_s * seq.sampling_frequency_hz;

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
        let lattice = match params.kernel {
            Kernel::Lattice => Some(LatticePlan::new(seq, grid, params)?),
            Kernel::Auto => LatticePlan::new(seq, grid, params).ok(),
            _ => None,
        };
        let kernel = match (params.kernel, &lattice) {
            (_, Some(_)) => Kernel::Lattice,
            (Kernel::Auto, None) => Kernel::best(),
            (k, None) => k,
        };
        if lattice.is_some() {
            // The column tables are not needed: keep the plan small.
            return Ok(DasPlan {
                grid,
                nz,
                chunks: 0,
                columns: Vec::new(),
                column_tx: Vec::new(),
                elements,
                z2: Vec::new(),
                tx: Vec::new(),
                kx: Vec::new(),
                ky: Vec::new(),
                taper: params.taper_fraction as f32,
                window_lo: 0,
                window_len: 0,
                fir: AnalyticFir::for_sequence(seq, params.envelope_fwhm_mm),
                n_samples: seq.n_samples as usize,
                n_channels: seq.n_channels as usize,
                event: params.event,
                kernel,
                pool: rayon::ThreadPoolBuilder::new().num_threads(1).build().map_err(|e| BeamformError::Threads(e.to_string()))?,
                lattice,
                receive: None,
            });
        }
        let pool = worker_pool(params.threads, "das", params.idle_workers)?;
        Ok(DasPlan {
            grid,
            nz,
            chunks,
            columns,
            column_tx,
            elements,
            z2,
            tx,
            kx,
            ky,
            taper: params.taper_fraction as f32,
            window_lo,
            window_len,
            fir: AnalyticFir::for_sequence(seq, params.envelope_fwhm_mm),
            n_samples: seq.n_samples as usize,
            n_channels: seq.n_channels as usize,
            event: params.event,
            kernel,
            pool,
            lattice: None,
            receive: None,
        })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Samples of each channel the grid reads (the analytic window).
    pub fn window(&self) -> (isize, usize) {
        (self.window_lo, self.window_len)
    }

    pub fn scratch(&self) -> Scratch {
        let composed = self.receive.as_ref().map_or(Vec::new(), |(r, _)| vec![0; r.composed_len()]);
        if let Some(l) = &self.lattice {
            return Scratch { analytic: Vec::new(), acc: Vec::new(), lattice: Some(l.scratch()), composed };
        }
        Scratch {
            analytic: vec![0; self.elements.len() * 2 * self.window_len],
            acc: vec![0.0; self.columns.len() * self.chunks * ACC_PER_CHUNK],
            lattice: None,
            composed,
        }
    }

    /// Beamforms one frame (`[event][channel][sample]` i16, as its sequence
    /// lays it out) into `out`, the envelope in the grid's order.
    pub fn beamform(&self, rf: &[i16], scratch: &mut Scratch, out: &mut [f32]) -> Result<(), BeamformError> {
        if let Some((receive, range)) = &self.receive {
            let mut composed = std::mem::take(&mut scratch.composed);
            let result = receive.compose(rf, range.clone(), &mut composed).and_then(|()| self.beamform_one_event(&composed, scratch, out));
            scratch.composed = composed;
            return result;
        }
        self.beamform_one_event(rf, scratch, out)
    }

    fn beamform_one_event(&self, rf: &[i16], scratch: &mut Scratch, out: &mut [f32]) -> Result<(), BeamformError> {
        if let Some(l) = &self.lattice {
            let s = scratch.lattice.as_mut().ok_or(BeamformError::ScratchMismatch)?;
            return l.beamform(rf, s, out);
        }
        let per_event = self.n_channels * self.n_samples;
        if rf.len() % per_event != 0 || rf.len() / per_event <= self.event {
            return Err(BeamformError::FrameSize { got: rf.len(), per_event });
        }
        if out.len() != self.grid.len() {
            return Err(BeamformError::OutputSize { got: out.len(), needed: self.grid.len() });
        }
        if scratch.analytic.len() != self.elements.len() * 2 * self.window_len || scratch.acc.len() != self.columns.len() * self.chunks * ACC_PER_CHUNK {
            return Err(BeamformError::ScratchMismatch);
        }
        let rf = &rf[self.event * per_event..(self.event + 1) * per_event];
        let ns = self.n_samples;
        let w2 = 2 * self.window_len;
        self.pool.install(|| {
            scratch
                .analytic
                .par_chunks_mut(w2)
                .zip(rf.par_chunks(ns))
                .for_each(|(out, channel)| self.fir.analytic_window(channel, self.window_lo, out));

            // Columns split between workers; each owns its accumulators and
            // its part of the output (columns are contiguous in z-fastest order).
            let tasks = (rayon::current_num_threads() * 4).max(1);
            let cols_per_task = self.columns.len().div_ceil(tasks);
            let acc_per_col = self.chunks * ACC_PER_CHUNK;
            let analytic = &scratch.analytic;
            scratch
                .acc
                .par_chunks_mut(cols_per_task * acc_per_col)
                .zip(out.par_chunks_mut(cols_per_task * self.nz))
                .enumerate()
                .for_each(|(t, (acc, out))| {
                    let first = t * cols_per_task;
                    let cols = first..(first + cols_per_task).min(self.columns.len());
                    acc.fill(0.0);
                    match self.kernel {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: Kernel::Avx2 is only chosen when the CPU has AVX2 and FMA.
                        Kernel::Avx2 => unsafe { crate::kernel_avx2::accumulate(self, analytic, cols.clone(), acc) },
                        _ => crate::kernel_portable::accumulate(self, analytic, cols.clone(), acc),
                    }
                    self.envelope(cols, acc, out);
                });
        });
        Ok(())
    }

    /// Magnitude of the accumulated analytic sums, in the grid's order.
    fn envelope(&self, cols: std::ops::Range<usize>, acc: &[f32], out: &mut [f32]) {
        let acc_per_col = self.chunks * ACC_PER_CHUNK;
        let scale = 1.0 / FRAC_ONE as f32;
        for (k, _) in cols.enumerate() {
            let a = &acc[k * acc_per_col..(k + 1) * acc_per_col];
            let o = &mut out[k * self.nz..(k + 1) * self.nz];
            for (iz, v) in o.iter_mut().enumerate() {
                let (i, q) = self.lane_iq(a, iz);
                *v = (i * i + q * q).sqrt() * scale;
            }
        }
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

/// The plan's worker threads (`threads` 0: one per core).
pub(crate) fn worker_pool(threads: usize, name: &'static str, idle: bool) -> Result<rayon::ThreadPool, BeamformError> {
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
