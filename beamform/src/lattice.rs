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
//! The grid's lateral voxels must lie on the lattice (spacing = the pitch,
//! positions = element positions plus whole pitches); [`lattice_grid`] makes
//! such a grid. Its depths are free. Interpolating a lattice volume onto
//! another lateral spacing is not done here: at a 0.3 mm pitch the complex
//! lateral field is sampled near its Nyquist limit and bilinear
//! interpolation of I and Q errs by up to a sixth of the peak.

use crate::analytic::AnalyticFir;
use crate::das::DasParams;
use crate::das::taper;
use crate::error::BeamformError;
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

/// The lattice plan: built once per grid.
pub struct LatticePlan {
    grid: Grid,
    /// Element lattice: columns, rows, pitch (mm) and where lattice index 0 is.
    n_el: [usize; 2],
    pitch_mm: [f64; 2],
    origin_mm: [f64; 2],
    /// Lattice cell of each receive channel (None: not on this event).
    channel_cell: Vec<usize>,
    /// Lattice voxels formed: first index and count per axis.
    vox_lo: [i64; 2],
    vox_n: [usize; 2],
    nz: usize,
    /// Taps per (depth, dy, dx); offsets run dy in [dy_lo, dy_lo + n_dy).
    taps: Vec<Tap>,
    dx_lo: i64,
    n_dx: usize,
    dy_lo: i64,
    n_dy: usize,
    /// Per (depth, dy): the dx range inside the aperture, as indices into taps.
    dx_range: Vec<(u16, u16)>,
    window_lo: isize,
    window_len: usize,
    fir: AnalyticFir,
    n_samples: usize,
    n_channels: usize,
    event: usize,
    pool: rayon::ThreadPool,
}

/// Buffers of a lattice plan.
pub struct LatticeScratch {
    /// Per element row: the analytic signal of one channel, re then im.
    analytic: Vec<f32>,
    planes: Vec<f32>,
    iq: Vec<f32>,
}

/// The element lattice of an event, if its elements form one.
fn element_lattice(seq: &SequenceDescriptor, event: usize) -> Option<([usize; 2], [f64; 2], [f64; 2], Vec<usize>)> {
    let ev = &seq.events[event];
    let pos: Vec<[f64; 3]> = ev.rx_channel_elements.iter().map(|&e| seq.probe.element_positions_mm[e as usize].map(|v| v as f64)).collect();
    if pos.is_empty() || pos.iter().any(|p| p[2].abs() > 1e-6) {
        return None;
    }
    let mut pitch = [0.0; 2];
    let mut lo = [f64::MAX; 2];
    let mut hi = [f64::MIN; 2];
    for a in 0..2 {
        let mut v: Vec<f64> = pos.iter().map(|p| p[a]).collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|x, y| (*x - *y).abs() < 1e-4);
        lo[a] = v[0];
        hi[a] = *v.last().unwrap();
        // The smallest gap between distinct coordinates is the pitch.
        pitch[a] = v.windows(2).map(|w| w[1] - w[0]).fold(f64::MAX, f64::min);
        if v.len() == 1 {
            pitch[a] = 1.0;
        }
    }
    let n = [0, 1].map(|a| ((hi[a] - lo[a]) / pitch[a]).round() as usize + 1);
    let mut cells = Vec::with_capacity(pos.len());
    for p in &pos {
        let mut idx = [0usize; 2];
        for a in 0..2 {
            let f = (p[a] - lo[a]) / pitch[a];
            if (f - f.round()).abs() > 1e-3 {
                return None;
            }
            idx[a] = f.round() as usize;
        }
        cells.push(idx[1] * n[0] + idx[0]);
    }
    Some((n, pitch, lo, cells))
}

impl LatticePlan {
    /// Plans the grid, or says why the lattice does not apply (steered
    /// transmit, elements off a lattice).
    pub fn new(seq: &SequenceDescriptor, grid: Grid, params: &DasParams) -> Result<LatticePlan, BeamformError> {
        let (f_number, taper_fraction, threads, event) = (params.f_number, params.taper_fraction, params.threads, params.event);
        let ev = seq.events.get(event).ok_or(BeamformError::NoSuchEvent(event, seq.events.len()))?;
        if ev.plane_wave_angles_rad != [0.0, 0.0] {
            return Err(BeamformError::NotALattice("the transmit is steered"));
        }
        let (n_el, pitch_mm, origin_mm, channel_cell) = element_lattice(seq, event).ok_or(BeamformError::NotALattice("the elements are not on a regular lattice"))?;
        if grid.is_empty() {
            return Err(BeamformError::EmptyGrid);
        }
        if grid.origin_mm.0[2] - 0.5 * grid.spacing_mm[2] <= 0.0 {
            return Err(BeamformError::GridAboveProbe(grid.origin_mm.0[2]));
        }
        let [_, _, nz] = grid.dims_usize();
        // The grid's lateral voxels must be lattice points.
        let mut vox_lo = [0i64; 2];
        let mut vox_n = [0usize; 2];
        for a in 0..2 {
            let f = (grid.origin_mm.0[a] - origin_mm[a]) / pitch_mm[a];
            if (grid.spacing_mm[a] - pitch_mm[a]).abs() > 1e-6 * pitch_mm[a] || (f - f.round()).abs() > 1e-4 {
                return Err(BeamformError::NotALattice("the grid's lateral voxels are not on the element lattice (see lattice_grid)"));
            }
            vox_lo[a] = f.round() as i64;
            vox_n[a] = grid.dims[a] as usize;
        }
        let dx_lo = vox_lo[0] - (n_el[0] as i64 - 1);
        let n_dx = vox_n[0] + n_el[0] - 1;
        let dy_lo = vox_lo[1] - (n_el[1] as i64 - 1);
        let n_dy = vox_n[1] + n_el[1] - 1;

        let spm = seq.sampling_frequency_hz / (seq.speed_of_sound_m_s * 1e3);
        let t0 = seq.t0_s * seq.sampling_frequency_hz;
        let depths: Vec<f64> = (0..nz).map(|k| grid.position(0, 0, k).0[2]).collect();
        let tau = |dx: i64, dy: i64, z: f64| {
            let (x, y) = (dx as f64 * pitch_mm[0], dy as f64 * pitch_mm[1]);
            (z + (x * x + y * y + z * z).sqrt()) * spm - t0
        };
        let z_lo = depths[0];
        let z_hi = *depths.last().unwrap();
        let mut tau_min = f64::MAX;
        let mut tau_max = f64::MIN;
        for dy in [0, dy_lo, dy_lo + n_dy as i64 - 1] {
            for dx in [0, dx_lo, dx_lo + n_dx as i64 - 1] {
                let (dxc, dyc) = (dx.clamp(dx_lo, dx_lo + n_dx as i64 - 1), dy.clamp(dy_lo, dy_lo + n_dy as i64 - 1));
                for z in [z_lo, z_hi] {
                    tau_min = tau_min.min(tau(dxc, dyc, z));
                    tau_max = tau_max.max(tau(dxc, dyc, z));
                }
            }
        }
        let window_lo = tau_min.floor() as isize - 2;
        let window_len = (tau_max.ceil() as isize + 3 - window_lo) as usize;

        let mut taps = vec![Tap::default(); nz * n_dy * n_dx];
        let mut dx_range = vec![(0u16, 0u16); nz * n_dy];
        for (k, &z) in depths.iter().enumerate() {
            let (kx, ky) = (2.0 * f_number[0] / z, 2.0 * f_number[1] / z);
            for j in 0..n_dy {
                let dy = dy_lo + j as i64;
                let gy = taper((dy.abs() as f64 * pitch_mm[1] * ky) as f32, taper_fraction as f32);
                let (mut first, mut last) = (u16::MAX, 0u16);
                for i in 0..n_dx {
                    let dx = dx_lo + i as i64;
                    let g = gy * taper((dx.abs() as f64 * pitch_mm[0] * kx) as f32, taper_fraction as f32);
                    if g == 0.0 {
                        continue;
                    }
                    let t = tau(dx, dy, z) - window_lo as f64;
                    let s = t.floor();
                    let f = (t - s) as f32;
                    let row_len = 2 * (n_el[0] + 2 * PAD) as i64;
                    let offset = s as i64 * row_len + 2 * (PAD as i64 - i as i64);
                    taps[(k * n_dy + j) * n_dx + i] = Tap { offset: offset as i32, w0: g * (1.0 - f), w1: g * f };
                    first = first.min(i as u16);
                    last = last.max(i as u16 + 1);
                }
                dx_range[k * n_dy + j] = if first < last { (first, last) } else { (0, 0) };
            }
        }

        let pool = crate::das::worker_pool(threads, "das-lattice", params.idle_workers)?;
        Ok(LatticePlan {
            grid,
            n_el,
            pitch_mm,
            origin_mm,
            channel_cell,
            vox_lo,
            vox_n,
            nz,
            taps,
            dx_lo,
            n_dx,
            dy_lo,
            n_dy,
            dx_range,
            window_lo,
            window_len,
            fir: AnalyticFir::for_sequence(seq, params.envelope_fwhm_mm),
            n_samples: seq.n_samples as usize,
            n_channels: seq.n_channels as usize,
            event,
            pool,
        })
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

    /// Lattice voxels per depth row, rounded up to whole tiles.
    fn tiles(&self) -> usize {
        self.vox_n[0].div_ceil(TILE)
    }

    pub fn scratch(&self) -> LatticeScratch {
        LatticeScratch {
            analytic: vec![0.0; self.n_el[1] * 2 * self.window_len],
            planes: vec![0.0; self.n_el[1] * self.row_block()],
            iq: vec![0.0; self.nz * self.vox_n[1] * self.tiles() * TILE * 2],
        }
    }

    /// Beamforms one frame into `out` (envelope, grid order).
    /// First sample and length of the window of samples the plan reads.
    pub fn window(&self) -> (isize, usize) {
        (self.window_lo, self.window_len)
    }

    pub fn beamform(&self, rf: &[i16], scratch: &mut LatticeScratch, out: &mut [f32]) -> Result<(), BeamformError> {
        let per_event = self.n_channels * self.n_samples;
        if rf.len() % per_event != 0 || rf.len() / per_event <= self.event {
            return Err(BeamformError::FrameSize { got: rf.len(), per_event });
        }
        if out.len() != self.grid.len() {
            return Err(BeamformError::OutputSize { got: out.len(), needed: self.grid.len() });
        }
        let rf = &rf[self.event * per_event..(self.event + 1) * per_event];
        let ns = self.n_samples;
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
                    self.fir.analytic_window_f32(&rf[ch * ns..(ch + 1) * ns], self.window_lo, re, im);
                    let at = 2 * (PAD + cell % self.n_el[0]);
                    for t in 0..window {
                        rows[t * row_len + at] = re[t];
                        rows[t * row_len + at + 1] = im[t];
                    }
                }
            });
            let planes = &scratch.planes;
            let depth_len = self.vox_n[1] * self.tiles() * TILE * 2;
            scratch.iq.par_chunks_mut(depth_len).enumerate().for_each(|(k, iq)| sum_depth(self, planes, k, iq));
            let iq = &scratch.iq;
            let (nz, ny, row_len) = (self.nz, self.vox_n[1], self.tiles() * TILE * 2);
            out.par_chunks_mut(nz).enumerate().for_each(|(column, o)| {
                let (ix, iy) = (column / ny, column % ny);
                for (k, v) in o.iter_mut().enumerate() {
                    let i = (k * ny + iy) * row_len + 2 * ix;
                    *v = (iq[i] * iq[i] + iq[i + 1] * iq[i + 1]).sqrt();
                }
            });
        });
        Ok(())
    }
}

/// Every lattice voxel at depth `k` into `iq` (`[row][tile voxel][I, Q]`).
fn sum_depth(plan: &LatticePlan, planes: &[f32], k: usize, iq: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { sum_depth_avx2(plan, planes, k, iq) };
    }
    sum_depth_body(plan, planes, k, iq)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum_depth_avx2(plan: &LatticePlan, planes: &[f32], k: usize, iq: &mut [f32]) {
    sum_depth_body(plan, planes, k, iq)
}

/// Loop order: element row, then voxel row (so one offset row dy), then
/// tiles of eight voxels, then the offsets dx; the element row's samples
/// that one depth reaches stay in L1 throughout.
#[inline(always)]
fn sum_depth_body(plan: &LatticePlan, planes: &[f32], k: usize, iq: &mut [f32]) {
    iq.fill(0.0);
    let row_len = plan.row_len();
    let block = plan.row_block();
    let tiles = plan.tiles();
    let voxel_row = tiles * TILE * 2;
    let nx_e = plan.n_el[0] as i64;
    for ey in 0..plan.n_el[1] {
        let rows = &planes[ey * block..(ey + 1) * block];
        for v in 0..plan.vox_n[1] {
            let iy = plan.vox_lo[1] + v as i64;
            let j = (iy - ey as i64 - plan.dy_lo) as usize;
            let (first, last) = plan.dx_range[k * plan.n_dy + j];
            if first >= last {
                continue;
            }
            let taps = &plan.taps[(k * plan.n_dy + j) * plan.n_dx..][..plan.n_dx];
            for tile in 0..tiles {
                let ix0 = plan.vox_lo[0] + (tile * TILE) as i64;
                // Offsets for which some voxel of the tile meets an element.
                let lo = ((ix0 - nx_e + 1 - plan.dx_lo).max(0) as usize).max(first as usize);
                let hi = ((ix0 + TILE as i64 - plan.dx_lo) as usize).min(plan.n_dx).min(last as usize);
                let out: &mut [f32; 2 * TILE] = (&mut iq[v * voxel_row + tile * 2 * TILE..][..2 * TILE]).try_into().unwrap();
                // The element under the tile's first voxel for offset dx is
                // ix0 - dx (it may overhang into the zero pad): the tap's
                // offset already holds sample * row_len - 2 dx + 2 PAD.
                let base = 2 * (ix0 - plan.dx_lo) as isize;
                // Four independent sums (sample and next sample, even and odd
                // offsets) so that the multiply-adds do not wait on each other.
                let mut acc = [[0f32; 2 * TILE]; 4];
                // (A macro, not a closure: closures do not inherit the
                // caller's target features, and would call a library fma.)
                macro_rules! add {
                    ($i:expr, $set:expr) => {{
                        let tap = taps[$i];
                        let p0 = (tap.offset as isize + base) as usize;
                        debug_assert!(p0 + row_len + 2 * TILE <= rows.len());
                        // SAFETY: the plan's window and pad keep both rows inside
                        // this element row's block (see LatticePlan::new).
                        let (a, b) = unsafe { (&*(rows.as_ptr().add(p0) as *const [f32; 2 * TILE]), &*(rows.as_ptr().add(p0 + row_len) as *const [f32; 2 * TILE])) };
                        for n in 0..2 * TILE {
                            acc[$set][n] = tap.w0.mul_add(a[n], acc[$set][n]);
                            acc[$set + 1][n] = tap.w1.mul_add(b[n], acc[$set + 1][n]);
                        }
                    }};
                }
                let mut i = lo;
                while i + 1 < hi {
                    add!(i, 0);
                    add!(i + 1, 2);
                    i += 2;
                }
                if i < hi {
                    add!(i, 0);
                }
                for n in 0..2 * TILE {
                    out[n] += (acc[0][n] + acc[1][n]) + (acc[2][n] + acc[3][n]);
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
    let (_, pitch, origin, _) = element_lattice(seq, event)?;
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
