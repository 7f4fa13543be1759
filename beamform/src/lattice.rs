//! Delay-and-sum on the element lattice, for unsteered plane waves.
//!
//! A matrix probe's elements sit on a regular lattice. For voxels on the
//! same lattice (laterally) the receive path from voxel to element depends
//! only on their offset `(dx, dy)` and the depth, and an unsteered plane
//! wave's transmit delay only on the depth. So one delay, one pair of
//! interpolation weights and one apodisation serve every voxel-element pair
//! with the same offset at a depth: no square root and no gather per pair.
//! With the channel data laid out as one plane of elements per time sample,
//! the pairs of one offset are a contiguous row of elements shifted onto a
//! contiguous row of voxels, summed with two vector multiply-adds per
//! eight floats.
//!
//! The grid's lateral spacing must be the pitch or a whole part of it
//! (up to [`MAX_SUBDIVISION`]); its positions and depths are free. A grid
//! at the pitch / m is m x m sub-lattices, each on the pitch and shifted
//! from the elements by the same fraction of it: within one, the offset of
//! a voxel-element pair is `dx * pitch + shift`, and the sharing above
//! holds. The sub-lattices read one set of planes (the channels are
//! filtered once) and are summed one after the other ([`Phase`]).
//! [`lattice_grid`] makes a grid on the elements themselves. Interpolating
//! a lattice volume onto another lateral spacing is not done here: at a
//! 0.3 mm pitch the complex lateral field is sampled near its Nyquist
//! limit and bilinear interpolation of I and Q errs by up to a sixth of
//! the peak.

use crate::aperture::ElementLattice;
use crate::error::BeamformError;
use crate::params::BeamformParams;
use crate::signal::{Channels, Cov, Rate, Signal, taper};
use rayon::prelude::*;
use wire::Grid;
use wire::sequence::SequenceDescriptor;

/// Voxels summed together along x: two 8-float vectors of (I, Q) pairs.
pub const TILE: usize = 8;
/// Zero columns either side of each plane row, so a tile may overhang the
/// aperture.
const PAD: usize = TILE;

/// One offset at one depth: the sample to read and its weights (the linear
/// interpolation weights times the apodisation).
#[derive(Debug, Clone, Copy, Default)]
struct Tap {
    /// Where the sample row starts for this offset, relative to the tile:
    /// `sample * row_len + 2 * (PAD - dx + dx_lo)` floats.
    offset: i32,
    w0: f32,
    w1: f32,
}

/// The same for delay-and-sum in fixed point: the weights of the sample
/// pair as two i16 (`w0 | w1 << 16`, in 1/`WEIGHT_ONE`), so that one i16
/// multiply-add interpolates eight voxels' samples at once.
#[derive(Debug, Clone, Copy, Default)]
struct PairTap {
    /// `sample * pair_row_len + 2 * (PAD - dx + dx_lo)` i16.
    offset: i32,
    weights: i32,
}

/// Fixed-point weight scale of [`PairTap`]: 12 bits (a weight pair sums to
/// at most 4097 after rounding).
const WEIGHT_ONE: f32 = 4096.0;
/// Taps summed in i32 before the sums move to f32: 15 x 32767 x 4097 <
/// 2^31, so full-scale samples cannot overflow.
const PAIR_RUN: usize = 15;

/// Finest lateral subdivision of the pitch the lattice kernel takes: a grid
/// whose lateral spacing is the pitch / m (m up to this) is m x m
/// sub-lattices, each on the pitch.
pub const MAX_SUBDIVISION: usize = 8;

/// The lattice plan: built once per grid.
pub struct LatticePlan {
    grid: Grid,
    /// Element lattice: columns, rows, pitch (mm) and where lattice index 0 is.
    n_el: [usize; 2],
    pitch_mm: [f64; 2],
    origin_mm: [f64; 2],
    /// Lattice cell of each receive channel (None: not on this event).
    channel_cell: Vec<usize>,
    /// The grid's lateral voxels per pitch (1 on the lattice itself).
    step: [usize; 2],
    /// The sub-lattices, `ix % step[0]` major, `iy % step[1]` minor.
    phases: Vec<Phase>,
    nz: usize,
    window_lo: isize,
    window_len: usize,
    n_samples: usize,
    pool: rayon::ThreadPool,
}

/// One sub-lattice of the grid: the voxels `step` apart from its first,
/// one pitch apart, all at the same lateral shift from the element lattice
/// (0 for a grid on the lattice). For a voxel and an element `dx` pitches
/// apart the lateral offset is `dx * pitch + shift`, the same for every
/// such pair: the lattice kernel's sharing holds within a sub-lattice.
struct Phase {
    /// Lattice index of the first voxel and voxels per axis.
    vox_lo: [i64; 2],
    vox_n: [usize; 2],
    /// Taps per (depth, dy, dx); offsets run dy in [dy_lo, dy_lo + n_dy).
    /// Only the beamformer's kind is built: `taps` for CoV (f32), `pair_taps`
    /// for delay-and-sum (fixed point); the other is empty.
    taps: Vec<Tap>,
    pair_taps: Vec<PairTap>,
    dx_lo: i64,
    n_dx: usize,
    dy_lo: i64,
    n_dy: usize,
    /// Per (depth, dy): the dx range inside the aperture, as indices into taps.
    dx_range: Vec<(u16, u16)>,
    /// Where its sums start in the scratch's `iq` and `power`.
    iq_at: usize,
}

impl Phase {
    /// Voxels per depth row, rounded up to whole tiles.
    fn tiles(&self) -> usize {
        self.vox_n[0].div_ceil(TILE)
    }

    /// Floats of `iq` per depth: (I, Q) of every tile's voxels, every row.
    fn depth_len(&self) -> usize {
        self.vox_n[1] * self.tiles() * TILE * 2
    }
}

/// What one sub-lattice's taps are made of, the same at every depth: the
/// lateral offsets of its voxel-element pairs (x per dx, y per dy, and
/// their squared distance), the aperture and the sample clock.
struct DepthRows<'a> {
    xs: &'a [f64],
    ys: &'a [f64],
    lateral_sq: &'a [f64],
    f_number: [f64; 2],
    taper_fraction: f64,
    /// Samples per mm of the round trip, the first sample's time (in
    /// samples) and the window's first sample.
    spm: f64,
    t0: f64,
    window_lo: f64,
}

impl DepthRows<'_> {
    /// One depth's taps: `put(index, sample, fraction, weight)` for each
    /// (dy, dx) inside the aperture, and the dx range of each dy. The delays
    /// of a row are computed in one plain loop (vectorised): a plan at a new
    /// sub-voxel offset every frame is ulm's motion correction.
    fn taps(&self, z: f64, dx_range: &mut [(u16, u16)], mut put: impl FnMut(usize, i64, f32, f32)) {
        let n_dx = self.xs.len();
        let (kx, ky) = (2.0 * self.f_number[0] / z, 2.0 * self.f_number[1] / z);
        let width = self.taper_fraction as f32;
        let gx: Vec<f32> = self.xs.iter().map(|x| taper((x.abs() * kx) as f32, width)).collect();
        let mut t = vec![0f64; n_dx];
        for (j, y) in self.ys.iter().enumerate() {
            let gy = taper((y.abs() * ky) as f32, width);
            for (t, r2) in t.iter_mut().zip(&self.lateral_sq[j * n_dx..][..n_dx]) {
                *t = round_trip(*r2, z, self.spm, self.t0) - self.window_lo;
            }
            let (mut first, mut last) = (u16::MAX, 0u16);
            for (i, (gx, &t)) in gx.iter().zip(&t).enumerate() {
                let g = gy * gx;
                if g == 0.0 {
                    continue;
                }
                // Past the window's start: positive, so truncation is the floor.
                let s = t as i64;
                put(j * n_dx + i, s, (t - s as f64) as f32, g);
                first = first.min(i as u16);
                last = last.max(i as u16 + 1);
            }
            dx_range[j] = if first < last { (first, last) } else { (0, 0) };
        }
    }
}

/// The round trip of an unsteered plane wave to depth `z` and back to an
/// element `lateral_sq` (squared, mm^2) away laterally, in samples from
/// the first: every delay of the lattice plan, its window's included.
fn round_trip(lateral_sq: f64, z: f64, spm: f64, t0: f64) -> f64 {
    (z + (lateral_sq + z * z).sqrt()) * spm - t0
}

/// `x.round()` for x >= 0, without the library call: exact in f64.
fn round_positive(x: f32) -> i32 {
    (x as f64 + 0.5) as i32
}

/// Buffers of a lattice plan.
pub struct LatticeScratch {
    /// Per element row: the analytic signal of one channel, re then im.
    analytic: Vec<f32>,
    /// CoV: per element row and sample, `(re, im)` of every padded column.
    planes: Vec<f32>,
    /// Delay-and-sum: per element row and sample, the i16 pairs (this
    /// sample, the next) of re for every padded column, then of im.
    pair_planes: Vec<i16>,
    /// Every sub-lattice's sums, one after the other.
    iq: Vec<f32>,
    /// CoV only: the sums of squares, laid out as `iq`.
    power: Vec<f32>,
}

/// The element lattice of an event's receive channels, if they form one.
fn element_lattice(seq: &SequenceDescriptor, event: usize) -> Option<ElementLattice> {
    ElementLattice::of(seq, &seq.events[event].rx_channel_elements)
}

impl LatticePlan {
    /// Plans the grid, or says why the lattice does not apply (steered
    /// transmit, elements off a lattice, a lateral spacing that is not the
    /// pitch or a whole part of it).
    pub fn new(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams) -> Result<LatticePlan, BeamformError> {
        let (f_number, taper_fraction, threads, event) = (params.f_number, params.taper_fraction, params.threads, params.event);
        let cov = params.beamformer == crate::params::Beamformer::Cov;
        let rate = Rate::of(seq, params);
        let ev = seq.events.get(event).ok_or(BeamformError::NoSuchEvent(event, seq.events.len()))?;
        if ev.plane_wave_angles_rad != [0.0, 0.0] {
            return Err(BeamformError::NotALattice("the transmit is steered"));
        }
        let ElementLattice { cells, size: n_el, pitch_mm, origin_mm } =
            element_lattice(seq, event).ok_or(BeamformError::NotALattice("the elements are not on a regular lattice"))?;
        // Each channel's cell, row-major (columns fastest).
        let channel_cell: Vec<usize> = cells.iter().map(|c| c[1] * n_el[0] + c[0]).collect();
        if grid.is_empty() {
            return Err(BeamformError::EmptyGrid);
        }
        if grid.origin_mm.0[2] - 0.5 * grid.spacing_mm[2] <= 0.0 {
            return Err(BeamformError::GridAboveProbe(grid.origin_mm.0[2]));
        }
        let [nx, ny, nz] = grid.dims_usize();
        // The grid's lateral spacing: the pitch, or a whole part of it.
        let mut step = [1usize; 2];
        for a in 0..2 {
            let m = (pitch_mm[a] / grid.spacing_mm[a]).round();
            if !(1.0..=MAX_SUBDIVISION as f64).contains(&m) || (grid.spacing_mm[a] * m - pitch_mm[a]).abs() > 1e-6 * pitch_mm[a] {
                return Err(BeamformError::NotALattice("the grid's lateral spacing is not the element pitch or a whole part of it (see lattice_grid)"));
            }
            step[a] = m as usize;
        }
        let spm = rate.samples_per_mm(seq);
        let t0 = seq.t0_s * rate.hz;
        let depths: Vec<f64> = (0..nz).map(|k| grid.position(0, 0, k).0[2]).collect();
        let (z_lo, z_hi) = (depths[0], *depths.last().unwrap());

        // Each sub-lattice's place on the element lattice: the lattice
        // index of its first voxel and the shift (mm, in [0, pitch)).
        struct Place {
            vox_lo: [i64; 2],
            vox_n: [usize; 2],
            shift_mm: [f64; 2],
        }
        let mut places = Vec::with_capacity(step[0] * step[1]);
        for rx in 0..step[0] {
            for ry in 0..step[1] {
                let (mut vox_lo, mut shift_mm) = ([0i64; 2], [0f64; 2]);
                for (a, r) in [(0, rx), (1, ry)] {
                    let f = (grid.origin_mm.0[a] + r as f64 * grid.spacing_mm[a] - origin_mm[a]) / pitch_mm[a];
                    // On the lattice to within rounding: no shift at all.
                    let on_lattice = (f - f.round()).abs() <= 1e-4;
                    let lo = if on_lattice { f.round() } else { f.floor() };
                    vox_lo[a] = lo as i64;
                    shift_mm[a] = if on_lattice { 0.0 } else { (f - lo) * pitch_mm[a] };
                }
                let vox_n = [(nx - rx).div_ceil(step[0]), (ny - ry).div_ceil(step[1])];
                places.push(Place { vox_lo, vox_n, shift_mm });
            }
        }
        let tau = |dx: i64, dy: i64, shift: [f64; 2], z: f64| {
            let (x, y) = (dx as f64 * pitch_mm[0] + shift[0], dy as f64 * pitch_mm[1] + shift[1]);
            round_trip(x * x + y * y, z, spm, t0)
        };
        // One window of samples for every sub-lattice: their planes are one.
        let mut tau_min = f64::MAX;
        let mut tau_max = f64::MIN;
        for p in places.iter().filter(|p| p.vox_n[0] > 0 && p.vox_n[1] > 0) {
            let (dx_lo, n_dx) = (p.vox_lo[0] - (n_el[0] as i64 - 1), p.vox_n[0] + n_el[0] - 1);
            let (dy_lo, n_dy) = (p.vox_lo[1] - (n_el[1] as i64 - 1), p.vox_n[1] + n_el[1] - 1);
            for dy in [0, -1, dy_lo, dy_lo + n_dy as i64 - 1] {
                for dx in [0, -1, dx_lo, dx_lo + n_dx as i64 - 1] {
                    let (dxc, dyc) = (dx.clamp(dx_lo, dx_lo + n_dx as i64 - 1), dy.clamp(dy_lo, dy_lo + n_dy as i64 - 1));
                    for z in [z_lo, z_hi] {
                        tau_min = tau_min.min(tau(dxc, dyc, p.shift_mm, z));
                        tau_max = tau_max.max(tau(dxc, dyc, p.shift_mm, z));
                    }
                }
            }
        }
        let window_lo = tau_min.floor() as isize - 2;
        let window_len = (tau_max.ceil() as isize + 3 - window_lo) as usize;

        // Built on the plan's own workers: ulm's motion correction plans a
        // grid at a new sub-voxel offset every frame.
        let pool = crate::workers::worker_pool(threads, "das-lattice", params.idle_workers, params.workers_nicer_by)?;
        let row_len = 2 * (n_el[0] + 2 * PAD) as i64;
        let mut phases = Vec::with_capacity(places.len());
        let mut iq_at = 0;
        for Place { vox_lo, vox_n, shift_mm } in places {
            let dx_lo = vox_lo[0] - (n_el[0] as i64 - 1);
            let n_dx = vox_n[0] + n_el[0] - 1;
            let dy_lo = vox_lo[1] - (n_el[1] as i64 - 1);
            let n_dy = vox_n[1] + n_el[1] - 1;
            // The lateral offsets and their squared distance, the same at every depth.
            let xs: Vec<f64> = (0..n_dx).map(|i| (dx_lo + i as i64) as f64 * pitch_mm[0] + shift_mm[0]).collect();
            let ys: Vec<f64> = (0..n_dy).map(|j| (dy_lo + j as i64) as f64 * pitch_mm[1] + shift_mm[1]).collect();
            let lateral_sq: Vec<f64> = ys.iter().flat_map(|y| xs.iter().map(move |x| x * x + y * y)).collect();
            // Only the taps the beamformer reads: f32 for CoV, fixed point for delay-and-sum.
            let mut taps = vec![Tap::default(); if cov { nz * n_dy * n_dx } else { 0 }];
            let mut pair_taps = vec![PairTap::default(); if cov { 0 } else { nz * n_dy * n_dx }];
            // A sub-lattice may hold no voxel (then no taps); chunks must not be empty.
            let per_depth = (n_dy * n_dx).max(1);
            let mut dx_range = vec![(0u16, 0u16); nz * n_dy];
            let rows = DepthRows { xs: &xs, ys: &ys, lateral_sq: &lateral_sq, f_number, taper_fraction, spm, t0, window_lo: window_lo as f64 };
            let column = |i: usize| 2 * (PAD as i64 - (i % n_dx) as i64);
            pool.install(|| {
                let depths = dx_range.par_chunks_mut(n_dy).zip(depths.par_iter());
                if cov {
                    taps.par_chunks_mut(per_depth).zip(depths).for_each(|(taps, (dx_range, &z))| {
                        rows.taps(z, dx_range, |at, s, f, g| {
                            taps[at] = Tap { offset: (s * row_len + column(at)) as i32, w0: g * (1.0 - f), w1: g * f };
                        })
                    });
                } else {
                    pair_taps.par_chunks_mut(per_depth).zip(depths).for_each(|(pair_taps, (dx_range, &z))| {
                        rows.taps(z, dx_range, |at, s, f, g| {
                            let (w0, w1) = (round_positive(g * (1.0 - f) * WEIGHT_ONE), round_positive(g * f * WEIGHT_ONE));
                            pair_taps[at] = PairTap { offset: (s * 2 * row_len + column(at)) as i32, weights: (w0 & 0xffff) | (w1 << 16) };
                        })
                    });
                }
            });
            let phase = Phase { vox_lo, vox_n, taps, pair_taps, dx_lo, n_dx, dy_lo, n_dy, dx_range, iq_at };
            iq_at += nz * phase.depth_len();
            phases.push(phase);
        }

        Ok(LatticePlan { grid, n_el, pitch_mm, origin_mm, channel_cell, step, phases, nz, window_lo, window_len, n_samples: seq.n_samples as usize, pool })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    fn row_width(&self) -> usize {
        self.n_el[0] + 2 * PAD
    }

    /// Floats per element row and sample: (re, im) for every padded column.
    fn row_len(&self) -> usize {
        2 * self.row_width()
    }

    /// Floats per element row over the whole window.
    fn row_block(&self) -> usize {
        self.row_len() * self.window_len
    }

    /// Floats of every sub-lattice's sums.
    fn iq_len(&self) -> usize {
        self.phases.iter().map(|p| self.nz * p.depth_len()).sum()
    }

    /// Where a column of the grid (`column = ix * ny + iy`) has its sums in
    /// `iq`: the index of its first depth's I in the f32 layout (I, Q
    /// interleaved) and in the pair layout (a tile's eight I, then its Q),
    /// and the step from one depth to the next.
    fn column_sums(&self, column: usize) -> (usize, usize, usize) {
        let ny = self.grid.dims[1] as usize;
        let (ix, iy) = (column / ny, column % ny);
        let p = &self.phases[(ix % self.step[0]) * self.step[1] + iy % self.step[1]];
        let (i, j) = (ix / self.step[0], iy / self.step[1]);
        let row = p.iq_at + j * p.tiles() * TILE * 2;
        (row + 2 * i, row + (i / TILE) * 2 * TILE + i % TILE, p.depth_len())
    }

    pub fn scratch(&self, cov: bool) -> LatticeScratch {
        let iq_len = self.iq_len();
        LatticeScratch {
            analytic: vec![0.0; self.n_el[1] * 2 * self.window_len],
            planes: if cov { vec![0.0; self.n_el[1] * self.row_block()] } else { Vec::new() },
            pair_planes: if cov { Vec::new() } else { vec![0; self.n_el[1] * 2 * self.row_block()] },
            iq: vec![0.0; iq_len],
            power: if cov { vec![0.0; iq_len] } else { Vec::new() },
        }
    }

    /// First sample and length of the window of samples the plan reads.
    pub fn window(&self) -> (isize, usize) {
        (self.window_lo, self.window_len)
    }

    /// Beamforms one event's channel data into `out` (grid order): the
    /// envelope, or with `cov` the CoV beamformer's value.
    pub(crate) fn beamform(
        &self,
        signal: &Signal,
        data: Channels,
        scratch: &mut LatticeScratch,
        out: &mut [f32],
        cov: Option<Cov>,
    ) -> Result<(), BeamformError> {
        if out.len() != self.grid.len() {
            return Err(BeamformError::OutputSize { got: out.len(), needed: self.grid.len() });
        }
        if cov.is_some() && scratch.power.len() != scratch.iq.len() {
            return Err(BeamformError::ScratchMismatch);
        }
        let ns = self.n_samples;
        // Delay-and-sum runs on i16 pairs; the f32 planes are CoV's.
        let Some(cov) = cov else { return self.beamform_pairs(signal, data, scratch, out) };
        self.pool.install(|| {
            // Per element row, one row of (re, im) per sample: the offsets of
            // one depth then read a few kilobytes of it, which stay in cache.
            let (row_len, block, window) = (self.row_len(), self.row_block(), self.window_len);
            scratch.planes.par_chunks_mut(block).zip(scratch.analytic.par_chunks_mut(2 * window)).enumerate().for_each(|(ey, (rows, tmp))| {
                let (re, im) = tmp.split_at_mut(window);
                for (ch, &cell) in self.channel_cell.iter().enumerate() {
                    if cell / self.n_el[0] != ey {
                        continue;
                    }
                    signal.window_f32(data, ch, ns, self.window_lo, re, im);
                    let at = 2 * (PAD + cell % self.n_el[0]);
                    for t in 0..window {
                        rows[t * row_len + at] = re[t];
                        rows[t * row_len + at + 1] = im[t];
                    }
                }
            });
        });
        self.sum_planes(scratch);
        let (iq, power, nz) = (&scratch.iq, &scratch.power, self.nz);
        self.pool.install(|| {
            out.par_chunks_mut(nz).enumerate().for_each(|(column, o)| {
                let (first, _, step) = self.column_sums(column);
                for (k, v) in o.iter_mut().enumerate() {
                    let i = first + k * step;
                    let s2 = iq[i] * iq[i] + iq[i + 1] * iq[i + 1];
                    *v = cov.value(s2, power[i] + power[i + 1], column * nz + k);
                }
            });
        });
        Ok(())
    }

    /// Delay-and-sum in fixed point: i16 sample pairs, one multiply-add per
    /// eight voxel-element pairs and part (half the loads of the f32 path,
    /// which the lattice kernel is bound by).
    fn beamform_pairs(&self, signal: &Signal, data: Channels, scratch: &mut LatticeScratch, out: &mut [f32]) -> Result<(), BeamformError> {
        let ns = self.n_samples;
        let gain = data.i16_gain();
        let (pair_row, block, window, width) = (2 * self.row_len(), 2 * self.row_block(), self.window_len, self.row_width());
        self.pool.install(|| {
            scratch.pair_planes.par_chunks_mut(block).zip(scratch.analytic.par_chunks_mut(2 * window)).enumerate().for_each(|(ey, (rows, tmp))| {
                let (re, im) = tmp.split_at_mut(window);
                for (ch, &cell) in self.channel_cell.iter().enumerate() {
                    if cell / self.n_el[0] != ey {
                        continue;
                    }
                    signal.window_f32(data, ch, ns, self.window_lo, re, im);
                    fill_pairs(re, im, gain, rows, 2 * (PAD + cell % self.n_el[0]), pair_row, width);
                }
            });
            let planes = &scratch.pair_planes;
            for phase in &self.phases {
                let (at, depth_len) = (phase.iq_at, phase.depth_len());
                scratch.iq[at..at + self.nz * depth_len].par_chunks_mut(depth_len).enumerate().for_each(|(k, iq)| sum_depth_pairs(self, phase, planes, k, iq));
            }
        });
        let (iq, nz) = (&scratch.iq, self.nz);
        let scale = 1.0 / (WEIGHT_ONE * gain);
        self.pool.install(|| {
            out.par_chunks_mut(nz).enumerate().for_each(|(column, o)| {
                // Per tile: the eight voxels' I, then their Q.
                let (_, first, step) = self.column_sums(column);
                for (k, v) in o.iter_mut().enumerate() {
                    let i = first + k * step;
                    *v = (iq[i] * iq[i] + iq[i + TILE] * iq[i + TILE]).sqrt() * scale;
                }
            });
        });
        Ok(())
    }

    /// Sums every depth of the planes in `scratch` into its `iq` and
    /// `power`, sub-lattice by sub-lattice.
    fn sum_planes(&self, scratch: &mut LatticeScratch) {
        let planes = &scratch.planes;
        self.pool.install(|| {
            for phase in &self.phases {
                let (at, depth_len) = (phase.iq_at, phase.depth_len());
                let end = at + self.nz * depth_len;
                scratch.iq[at..end]
                    .par_chunks_mut(depth_len)
                    .zip(scratch.power[at..end].par_chunks_mut(depth_len))
                    .enumerate()
                    .for_each(|(k, (iq, p))| sum_depth(self, phase, planes, k, iq, p));
            }
        });
    }

    /// Per voxel (grid order), the sum and the sum of squares of the
    /// apodisation over the elements that reach it: the sums of planes
    /// that are 1 at every element.
    pub(crate) fn apodisation_sums(&self) -> Vec<[f32; 2]> {
        let mut scratch = self.scratch(true);
        let (row_len, block) = (self.row_len(), self.row_block());
        for &cell in &self.channel_cell {
            let (ey, at) = (cell / self.n_el[0], 2 * (PAD + cell % self.n_el[0]));
            for t in 0..self.window_len {
                scratch.planes[ey * block + t * row_len + at] = 1.0;
            }
        }
        self.sum_planes(&mut scratch);
        let nz = self.nz;
        (0..self.grid.len())
            .map(|voxel| {
                let (first, _, step) = self.column_sums(voxel / nz);
                let i = first + (voxel % nz) * step;
                [scratch.iq[i], scratch.power[i]]
            })
            .collect()
    }
}

/// Every lattice voxel at depth `k` into `iq` (`[row][tile voxel][I, Q]`),
/// and the squared magnitudes of each interpolated, apodised sample into
/// `power` (same layout): CoV's sums (delay-and-sum alone runs on i16
/// pairs, [`sum_depth_pairs`]).
fn sum_depth(plan: &LatticePlan, phase: &Phase, planes: &[f32], k: usize, iq: &mut [f32], power: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { sum_depth_avx2(plan, phase, planes, k, iq, power) };
    }
    sum_depth_body(plan, phase, planes, k, iq, power)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum_depth_avx2(plan: &LatticePlan, phase: &Phase, planes: &[f32], k: usize, iq: &mut [f32], power: &mut [f32]) {
    sum_depth_body(plan, phase, planes, k, iq, power)
}

/// Loop order: element row, then voxel row (so one offset row dy), then
/// tiles of eight voxels, then the offsets dx; the element row's samples
/// that one depth reaches stay in L1 throughout.
#[inline(always)]
fn sum_depth_body(plan: &LatticePlan, phase: &Phase, planes: &[f32], k: usize, iq: &mut [f32], power: &mut [f32]) {
    iq.fill(0.0);
    power.fill(0.0);
    let row_len = plan.row_len();
    let block = plan.row_block();
    let tiles = phase.tiles();
    let voxel_row = tiles * TILE * 2;
    let nx_e = plan.n_el[0] as i64;
    for ey in 0..plan.n_el[1] {
        let rows = &planes[ey * block..(ey + 1) * block];
        for v in 0..phase.vox_n[1] {
            let iy = phase.vox_lo[1] + v as i64;
            let j = (iy - ey as i64 - phase.dy_lo) as usize;
            let (first, last) = phase.dx_range[k * phase.n_dy + j];
            if first >= last {
                continue;
            }
            let taps = &phase.taps[(k * phase.n_dy + j) * phase.n_dx..][..phase.n_dx];
            for tile in 0..tiles {
                let ix0 = phase.vox_lo[0] + (tile * TILE) as i64;
                // Offsets for which some voxel of the tile meets an element.
                let lo = ((ix0 - nx_e + 1 - phase.dx_lo).max(0) as usize).max(first as usize);
                let hi = ((ix0 + TILE as i64 - phase.dx_lo) as usize).min(phase.n_dx).min(last as usize);
                let out: &mut [f32; 2 * TILE] = (&mut iq[v * voxel_row + tile * 2 * TILE..][..2 * TILE]).try_into().unwrap();
                // The element under the tile's first voxel for offset dx is
                // ix0 - dx (it may overhang into the zero pad): the tap's
                // offset already holds sample * row_len - 2 dx + 2 PAD.
                let base = 2 * (ix0 - phase.dx_lo) as isize;
                // Two independent sums (even and odd offsets) so that the
                // multiply-adds do not wait on each other.
                let mut acc = [[0f32; 2 * TILE]; 2];
                let mut pow = [[0f32; 2 * TILE]; 2];
                // (A macro, not a closure: closures do not inherit the
                // caller's target features, and would call a library fma.)
                macro_rules! add {
                    ($i:expr, $set:expr) => {{
                        let tap = taps[$i];
                        let p0 = (tap.offset as isize + base) as usize;
                        debug_assert!(p0 + row_len + 2 * TILE <= rows.len());
                        // SAFETY: the plan's window and pad keep both rows inside
                        // this element row's block (see LatticePlan::new).
                        let (a, b) =
                            unsafe { (&*(rows.as_ptr().add(p0) as *const [f32; 2 * TILE]), &*(rows.as_ptr().add(p0 + row_len) as *const [f32; 2 * TILE])) };
                        // The interpolated sample itself, for its square.
                        for n in 0..2 * TILE {
                            let v = tap.w1.mul_add(b[n], tap.w0 * a[n]);
                            acc[$set][n] += v;
                            pow[$set][n] = v.mul_add(v, pow[$set][n]);
                        }
                    }};
                }
                let mut i = lo;
                while i + 1 < hi {
                    add!(i, 0);
                    add!(i + 1, 1);
                    i += 2;
                }
                if i < hi {
                    add!(i, 0);
                }
                for n in 0..2 * TILE {
                    out[n] += acc[0][n] + acc[1][n];
                }
                let p: &mut [f32; 2 * TILE] = (&mut power[v * voxel_row + tile * 2 * TILE..][..2 * TILE]).try_into().unwrap();
                for n in 0..2 * TILE {
                    p[n] += pow[0][n] + pow[1][n];
                }
            }
        }
    }
}

/// One channel's analytic signal into its column of the pair planes: at
/// each sample `t`, `(re[t], re[t + 1])` at `at` and the same of im
/// `2 * width` further, quantised by `gain`.
fn fill_pairs(re: &mut [f32], im: &mut [f32], gain: f32, rows: &mut [i16], at: usize, pair_row: usize, width: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { fill_pairs_avx2(re, im, gain, rows, at, pair_row, width) };
    }
    fill_pairs_body(re, im, gain, rows, at, pair_row, width)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fill_pairs_avx2(re: &mut [f32], im: &mut [f32], gain: f32, rows: &mut [i16], at: usize, pair_row: usize, width: usize) {
    fill_pairs_body(re, im, gain, rows, at, pair_row, width)
}

#[inline(always)]
fn fill_pairs_body(re: &mut [f32], im: &mut [f32], gain: f32, rows: &mut [i16], at: usize, pair_row: usize, width: usize) {
    let window = re.len().min(im.len());
    // Quantised in place first: plain vector loops (round_ties_even is one
    // instruction where AVX is enabled).
    for part in [&mut *re, &mut *im] {
        for v in part.iter_mut() {
            *v = (*v * gain).clamp(i16::MIN as f32, i16::MAX as f32).round_ties_even();
        }
    }
    assert!(rows.len() >= window * pair_row && at + 2 * width + 1 < pair_row);
    for t in 0..window {
        let (r1, i1) = if t + 1 < window { (re[t + 1], im[t + 1]) } else { (0.0, 0.0) };
        let pair = |a: f32, b: f32| (a as i16 as u16 as u32 | (b as i16 as u16 as u32) << 16) as i32;
        // SAFETY: asserted above: row t's pair slots are inside rows; i16
        // pairs are 4-byte aligned in a 4-byte aligned buffer is not
        // needed for unaligned writes.
        unsafe {
            let row = rows.as_mut_ptr().add(t * pair_row);
            (row.add(at) as *mut i32).write_unaligned(pair(re[t], r1));
            (row.add(2 * width + at) as *mut i32).write_unaligned(pair(im[t], i1));
        }
    }
}

/// Every lattice voxel at depth `k` into `iq` (`[row][tile][I x 8, Q x 8]`)
/// from the i16 pair planes.
fn sum_depth_pairs(plan: &LatticePlan, phase: &Phase, planes: &[i16], k: usize, iq: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { sum_depth_pairs_avx2(plan, phase, planes, k, iq) };
    }
    sum_depth_pairs_portable(plan, phase, planes, k, iq)
}

fn sum_depth_pairs_portable(plan: &LatticePlan, phase: &Phase, planes: &[i16], k: usize, iq: &mut [f32]) {
    sum_depth_pairs_body(plan, phase, planes, k, iq, |rows, p0, width, weights, acc_i, acc_q| {
        let (w0, w1) = ((weights << 16) >> 16, weights >> 16);
        for n in 0..TILE {
            acc_i[n] += rows[p0 + 2 * n] as i32 * w0 + rows[p0 + 2 * n + 1] as i32 * w1;
            acc_q[n] += rows[p0 + 2 * width + 2 * n] as i32 * w0 + rows[p0 + 2 * width + 2 * n + 1] as i32 * w1;
        }
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sum_depth_pairs_avx2(plan: &LatticePlan, phase: &Phase, planes: &[i16], k: usize, iq: &mut [f32]) {
    use std::arch::x86_64::*;
    sum_depth_pairs_body(plan, phase, planes, k, iq, |rows, p0, width, weights, acc_i, acc_q| {
        // SAFETY: the plan's window and pad keep both pair rows inside this
        // element row's block (see LatticePlan::new); unaligned loads.
        unsafe {
            let w = _mm256_set1_epi32(weights);
            let a = _mm256_loadu_si256(rows.as_ptr().add(p0) as *const __m256i);
            let b = _mm256_loadu_si256(rows.as_ptr().add(p0 + 2 * width) as *const __m256i);
            let ai = _mm256_loadu_si256(acc_i.as_ptr() as *const __m256i);
            let aq = _mm256_loadu_si256(acc_q.as_ptr() as *const __m256i);
            _mm256_storeu_si256(acc_i.as_mut_ptr() as *mut __m256i, _mm256_add_epi32(ai, _mm256_madd_epi16(a, w)));
            _mm256_storeu_si256(acc_q.as_mut_ptr() as *mut __m256i, _mm256_add_epi32(aq, _mm256_madd_epi16(b, w)));
        }
    })
}

/// The loops of [`sum_depth_body`] over i16 pair planes; `add(rows, p0,
/// width, weights, acc_i, acc_q)` adds one tap to a tile's eight I and Q.
#[inline(always)]
fn sum_depth_pairs_body(
    plan: &LatticePlan,
    phase: &Phase,
    planes: &[i16],
    k: usize,
    iq: &mut [f32],
    add: impl Fn(&[i16], usize, usize, i32, &mut [i32; TILE], &mut [i32; TILE]),
) {
    iq.fill(0.0);
    let block = 2 * plan.row_block();
    let width = plan.row_width();
    let tiles = phase.tiles();
    let voxel_row = tiles * TILE * 2;
    let nx_e = plan.n_el[0] as i64;
    for ey in 0..plan.n_el[1] {
        let rows = &planes[ey * block..(ey + 1) * block];
        for v in 0..phase.vox_n[1] {
            let iy = phase.vox_lo[1] + v as i64;
            let j = (iy - ey as i64 - phase.dy_lo) as usize;
            let (first, last) = phase.dx_range[k * phase.n_dy + j];
            if first >= last {
                continue;
            }
            let taps = &phase.pair_taps[(k * phase.n_dy + j) * phase.n_dx..][..phase.n_dx];
            for tile in 0..tiles {
                let ix0 = phase.vox_lo[0] + (tile * TILE) as i64;
                let lo = ((ix0 - nx_e + 1 - phase.dx_lo).max(0) as usize).max(first as usize);
                let hi = ((ix0 + TILE as i64 - phase.dx_lo) as usize).min(phase.n_dx).min(last as usize);
                let out: &mut [f32; 2 * TILE] = (&mut iq[v * voxel_row + tile * 2 * TILE..][..2 * TILE]).try_into().unwrap();
                let base = 2 * (ix0 - phase.dx_lo) as isize;
                let mut i = lo;
                while i < hi {
                    // Runs short enough that the i32 sums cannot overflow.
                    let (mut acc_i, mut acc_q) = ([0i32; TILE], [0i32; TILE]);
                    for tap in &taps[i..(i + PAIR_RUN).min(hi)] {
                        let p0 = (tap.offset as isize + base) as usize;
                        debug_assert!(p0 + 2 * width + 2 * TILE <= rows.len());
                        add(rows, p0, width, tap.weights, &mut acc_i, &mut acc_q);
                    }
                    for n in 0..TILE {
                        out[n] += acc_i[n] as f32;
                        out[TILE + n] += acc_q[n] as f32;
                    }
                    i += PAIR_RUN;
                }
            }
        }
    }
}

impl LatticePlan {
    /// Lattice geometry: element columns and rows, pitch, the position of
    /// lattice index 0.
    pub fn lattice(&self) -> ([usize; 2], [f64; 2], [f64; 2]) {
        (self.n_el, self.pitch_mm, self.origin_mm)
    }
}

/// A grid on the event's element lattice: lateral voxels at element
/// positions plus whole pitches, `extent_mm` wide around `centre` (rounded
/// to the nearest lattice point), depths at `depth_spacing_mm`. `None` when
/// the elements are not on a lattice.
pub fn lattice_grid(seq: &SequenceDescriptor, event: usize, centre: wire::ProbeMm, extent_mm: [f64; 3], depth_spacing_mm: f64) -> Option<Grid> {
    let ElementLattice { pitch_mm: pitch, origin_mm: origin, .. } = element_lattice(seq, event)?;
    let mut grid_origin = [0.0; 3];
    let mut dims = [0u32; 3];
    for a in 0..2 {
        let n = ((extent_mm[a] / pitch[a]).round() as i64).max(1);
        let first = ((centre.0[a] - 0.5 * (n - 1) as f64 * pitch[a] - origin[a]) / pitch[a]).round();
        grid_origin[a] = origin[a] + first * pitch[a];
        dims[a] = n as u32;
    }
    let nz = ((extent_mm[2] / depth_spacing_mm).round() as i64).max(1);
    grid_origin[2] = centre.0[2] - 0.5 * (nz - 1) as f64 * depth_spacing_mm;
    dims[2] = nz as u32;
    Some(Grid { origin_mm: wire::ProbeMm(grid_origin), spacing_mm: [pitch[0], pitch[1], depth_spacing_mm], dims, _reserved: 0 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::{Probe, Sequence};

    #[test]
    fn the_portable_pair_sums_equal_the_vector_ones() {
        let layout = acquire::probe::layout(&Probe::default(), 1024).unwrap();
        let seq = acquire::sequence::build(&layout, &Sequence { kind: wire::config::SequenceKind::BMode, ..Sequence::default() }, 1024);
        let grid = lattice_grid(&seq, 0, wire::ProbeMm([0.4, -0.3, 24.0]), [4.8, 3.0, 2.0], 0.4).unwrap();
        let plan = LatticePlan::new(&seq, grid, &BeamformParams::default()).unwrap();
        let mut scratch = plan.scratch(false);
        // Full-scale values: the i32 runs must not overflow either.
        let mut x = 12345u32;
        for v in scratch.pair_planes.iter_mut() {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            *v = if x >> 31 == 1 { i16::MAX } else { (x >> 16) as i16 };
        }
        let phase = &plan.phases[0];
        let depth_len = phase.depth_len();
        for k in 0..plan.nz {
            let (mut a, mut b) = (vec![0f32; depth_len], vec![0f32; depth_len]);
            sum_depth_pairs(&plan, phase, &scratch.pair_planes, k, &mut a);
            sum_depth_pairs_portable(&plan, phase, &scratch.pair_planes, k, &mut b);
            assert_eq!(a, b, "depth {k}");
            assert!(a.iter().any(|&v| v.abs() > 1e9), "full-scale sums reach past 1e9");
        }
    }
}
