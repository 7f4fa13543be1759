//! The column engine: delay-and-sum on any grid, a column of depths at a
//! time.
//!
//! Plan once per grid ([`ColumnPlan::new`]): voxel and element positions in
//! units of samples, each depth's transmit delay, the f-number aperture, the
//! window of samples the grid can reach. Then, per frame: the analytic
//! signal of that window of each channel (see [`crate::analytic`]), and for
//! every voxel the sum over elements of the analytic signal at the voxel's
//! round-trip delay, linearly interpolated and apodised.
//!
//! Receive distances are computed on the fly (a delay table for the coarse
//! grid alone would be 120 MB, far outside any cache). Delays are fixed point
//! (1/16384 of a sample) so that one i16 multiply-add interpolates a sample
//! pair. The loop order keeps a block of channels' samples in cache while
//! every column of the grid is visited: columns (x, y) outer, split between
//! threads; blocks of elements; then each element; innermost the depths of
//! the column, eight lanes at a time. Two kernels run that loop: plain Rust
//! ([`portable`]) and AVX2 + FMA ([`avx2`]), with the same arithmetic.
//!
//! Linear interpolation of the analytic signal at four samples a period
//! keeps the phase within 4 degrees and the amplitude within [0.71, 1] of
//! the truth for one channel; summed over a thousand channels with spread
//! fractional delays the ripple averages out.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod portable;

use crate::error::BeamformError;
use crate::params::{BeamformParams, Kernel};
use crate::signal::{Channels, Cov, Rate, Signal};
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

/// The value the analytic rows hold when the plan measures its
/// apodisation sums.
const UNIT: i16 = 1000;

/// Which of the column engine's kernels runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColumnKernel {
    Portable,
    Avx2,
}

impl ColumnKernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> ColumnKernel {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return ColumnKernel::Avx2;
        }
        ColumnKernel::Portable
    }
}

/// The fastest column kernel this CPU runs, as the kernel to ask for.
pub fn best_column_kernel() -> Kernel {
    match ColumnKernel::best() {
        ColumnKernel::Avx2 => Kernel::Avx2,
        ColumnKernel::Portable => Kernel::Portable,
    }
}

/// The window of analytic samples (first, length) that any voxel of `grid`
/// and element of event `params.event` can reach: per voxel, the nearest
/// and farthest corner of the aperture's bounding box, with margins for
/// the interpolation. Every engine reads this window.
pub(crate) fn reach_window(seq: &SequenceDescriptor, grid: &Grid, params: &BeamformParams) -> (isize, usize) {
    let event = &seq.events[params.event];
    let rate = Rate::of(seq, params);
    let spm = rate.samples_per_mm(seq);
    let [nx, ny, nz] = grid.dims_usize();
    let n = crate::signal::plane_wave_direction(event.plane_wave_angles_rad);
    let t0 = seq.t0_s * rate.hz;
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
    (window_lo, window_len)
}

/// Everything about a grid that the column kernels read, frame after frame.
pub struct ColumnPlan {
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
    pub(crate) kernel: ColumnKernel,
    pool: rayon::ThreadPool,
}

/// The column engine's buffers for one frame.
pub struct ColumnScratch {
    /// Per element, the analytic window as (re, im) i16 pairs.
    analytic: Vec<i16>,
    acc: Vec<f32>,
    /// CoV only: the sums of squared magnitudes, laid out as `acc`.
    power: Vec<f32>,
}

impl ColumnPlan {
    /// The column tables of `grid` for event `event` of `seq` (checked by
    /// the caller: it exists, the grid is not empty and lies below the probe).
    pub(crate) fn new(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, kernel: Kernel) -> Result<ColumnPlan, BeamformError> {
        let event = &seq.events[params.event];
        let kernel = match kernel {
            // The AVX2 kernel's safety rests on this check.
            Kernel::Avx2 if ColumnKernel::best() == ColumnKernel::Avx2 => ColumnKernel::Avx2,
            Kernel::Avx2 => return Err(BeamformError::KernelUnavailable("avx2")),
            Kernel::Portable => ColumnKernel::Portable,
            Kernel::Auto | Kernel::Lattice => ColumnKernel::best(),
        };
        let rate = Rate::of(seq, params);
        let spm = rate.samples_per_mm(seq);
        let [nx, ny, nz] = grid.dims_usize();
        let elements: Vec<[f32; 2]> = event
            .rx_channel_elements
            .iter()
            .map(|&e| {
                let p = seq.probe.element_positions_mm[e as usize];
                [(p[0] as f64 * spm) as f32, (p[1] as f64 * spm) as f32]
            })
            .collect();

        // Plane-wave transmit: the wavefront reaches p at n . p / c.
        let n = crate::signal::plane_wave_direction(event.plane_wave_angles_rad);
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

        let (window_lo, window_len) = reach_window(seq, &grid, params);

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
        let pool = crate::workers::worker_pool(params.threads, "das", params.idle_workers, params.workers_nicer_by)?;
        Ok(ColumnPlan { nz, chunks, columns, column_tx, elements, z2, tx, kx, ky, taper: params.taper_fraction as f32, window_lo, window_len, kernel, pool })
    }

    /// Samples of each channel the grid reads, in output samples of the
    /// analytic signal.
    pub(crate) fn window(&self) -> (isize, usize) {
        (self.window_lo, self.window_len)
    }

    fn acc_len(&self) -> usize {
        self.columns.len() * self.chunks * ACC_PER_CHUNK
    }

    pub(crate) fn scratch(&self) -> ColumnScratch {
        ColumnScratch {
            analytic: vec![0; self.elements.len() * 2 * self.window_len],
            acc: vec![0.0; self.acc_len()],
            // Only a CoV plan writes it; the same size either way keeps the
            // workers' split simple (a few hundred kB for the tracking cube).
            power: vec![0.0; self.acc_len()],
        }
    }

    /// Each channel's analytic window into the scratch's i16 rows, scaled
    /// by `gain` (`n_samples` input samples per channel).
    fn analytic_rows(&self, signal: &Signal, data: Channels, n_samples: usize, gain: f32, scratch: &mut ColumnScratch) -> Result<(), BeamformError> {
        if scratch.analytic.len() != self.elements.len() * 2 * self.window_len || scratch.acc.len() != self.acc_len() || scratch.power.len() != self.acc_len() {
            return Err(BeamformError::ScratchMismatch);
        }
        let w2 = 2 * self.window_len;
        self.pool.install(|| {
            // One pair of row buffers per worker, not per channel.
            scratch.analytic.par_chunks_mut(w2).enumerate().for_each_init(
                || (vec![0f32; self.window_len], vec![0f32; self.window_len]),
                |(re, im), (ch, row)| {
                    re.fill(0.0);
                    im.fill(0.0);
                    signal.window_f32(data, ch, n_samples, self.window_lo, re, im);
                    for (k, pair) in row.chunks_exact_mut(2).enumerate() {
                        pair[0] = crate::analytic::saturate_f32(re[k] * gain);
                        pair[1] = crate::analytic::saturate_f32(im[k] * gain);
                    }
                },
            );
        });
        Ok(())
    }

    /// One event's voxel values (magnitudes, or CoV with `cov`), in the
    /// grid's order.
    pub(crate) fn beamform(
        &self,
        signal: &Signal,
        data: Channels,
        n_samples: usize,
        scratch: &mut ColumnScratch,
        cov: Option<&Cov>,
        out: &mut [f32],
    ) -> Result<(), BeamformError> {
        let gain = data.i16_gain();
        self.analytic_rows(signal, data, n_samples, gain, scratch)?;
        let scale = 1.0 / (FRAC_ONE as f32 * gain);
        self.sum_columns(scratch, out, cov.is_some(), |cols, acc, power, out| self.voxel_values(cols, acc, power, scale, cov, out));
        Ok(())
    }

    /// One event's complex sums `(I, Q)` per voxel, in the grid's order.
    pub(crate) fn beamform_complex(
        &self,
        signal: &Signal,
        data: Channels,
        n_samples: usize,
        scratch: &mut ColumnScratch,
        out: &mut [[f32; 2]],
    ) -> Result<(), BeamformError> {
        let gain = data.i16_gain();
        self.analytic_rows(signal, data, n_samples, gain, scratch)?;
        let scale = 1.0 / (FRAC_ONE as f32 * gain);
        let acc_per_col = self.chunks * ACC_PER_CHUNK;
        self.sum_columns(scratch, out, false, |cols, acc, _, out| {
            for k in 0..cols.len() {
                for iz in 0..self.nz {
                    let (i, q) = self.lane_iq(&acc[k * acc_per_col..(k + 1) * acc_per_col], iz);
                    out[k * self.nz + iz] = [i * scale, q * scale];
                }
            }
        });
        Ok(())
    }

    /// The kernels over the analytic rows in `scratch` (with the power sums
    /// when `cov`); then `finish(columns, sums, power sums, their part of
    /// out)` for each worker's columns (`out` holds `nz` values a column).
    fn sum_columns<T: Send>(
        &self,
        scratch: &mut ColumnScratch,
        out: &mut [T],
        cov: bool,
        finish: impl Fn(std::ops::Range<usize>, &[f32], Option<&[f32]>, &mut [T]) + Sync,
    ) {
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
                        // SAFETY: ColumnKernel::Avx2 is only chosen when the CPU has AVX2 and FMA.
                        ColumnKernel::Avx2 => unsafe { avx2::accumulate(self, analytic, cols.clone(), acc, power.as_deref_mut()) },
                        _ => portable::accumulate(self, analytic, cols.clone(), acc, power.as_deref_mut()),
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
    /// that of the apodisation's squares (`voxels` of them).
    pub(crate) fn apodisation_sums(&self, voxels: usize) -> Vec<[f32; 2]> {
        let mut scratch = self.scratch();
        for pair in scratch.analytic.chunks_exact_mut(2) {
            pair[0] = UNIT;
            pair[1] = 0;
        }
        let mut sums = vec![[0f32; 2]; voxels];
        let scale = 1.0 / (FRAC_ONE as f32 * UNIT as f32);
        let acc_per_col = self.chunks * ACC_PER_CHUNK;
        self.sum_columns(&mut scratch, &mut sums, true, |cols, acc, power, out| {
            let power = power.expect("the power sums are asked for");
            for k in 0..cols.len() {
                for iz in 0..self.nz {
                    let (a1, _) = self.lane_iq(&acc[k * acc_per_col..(k + 1) * acc_per_col], iz);
                    let (a2, _) = self.lane_iq(&power[k * acc_per_col..(k + 1) * acc_per_col], iz);
                    out[k * self.nz + iz] = [a1 * scale, a2 * scale * scale];
                }
            }
        });
        sums
    }

    /// Where lane `iz`'s I and Q sit in a column's accumulators: the AVX2
    /// kernel keeps them in the order its unpacks produce.
    fn lane_iq(&self, a: &[f32], iz: usize) -> (f32, f32) {
        let chunk = iz / CHUNK;
        let lane = iz % CHUNK;
        let base = chunk * ACC_PER_CHUNK;
        match self.kernel {
            ColumnKernel::Portable => (a[base + 2 * lane], a[base + 2 * lane + 1]),
            ColumnKernel::Avx2 => {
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
