//! Resampling a volume at `x + p` for one translation `p`.
//!
//! Under a pure translation every voxel's sample point has the same
//! fractional part, so trilinear interpolation is one 8-tap stencil with
//! constant weights, and the voxels whose sample point lies inside the volume
//! form a box. Both facts make the Gauss-Newton inner loop branch-free and
//! vectorisable. The per-voxel sampler [`sample_trilinear`] is the slow,
//! obvious version, used by the brute-force reference and to test the fast
//! one.
//!
//! "Inside" means `0 <= i + p < n - 1` on every axis (half-open), so a sample
//! and its upper neighbours are always in the volume.

/// Index of voxel `(ix, iy, iz)` in a z-fastest volume.
#[inline(always)]
pub(crate) fn index(dims: [usize; 3], ix: usize, iy: usize, iz: usize) -> usize {
    (ix * dims[1] + iy) * dims[2] + iz
}

/// The trilinear stencil for translation `p_voxels`, restricted to the
/// template voxels `[lo, hi)` whose sample point is inside the volume.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stencil {
    /// `floor(p)` per axis.
    pub offset: [isize; 3],
    /// `p - floor(p)` per axis, in `[0, 1)`.
    pub frac: [f32; 3],
    /// First valid template index per axis.
    pub lo: [usize; 3],
    /// One past the last valid template index per axis.
    pub hi: [usize; 3],
}

impl Stencil {
    /// The stencil for `p_voxels` over the template box `[domain_lo, domain_hi)`;
    /// `None` when no template voxel samples inside the volume (or `p` is not finite).
    pub fn new(p_voxels: [f64; 3], dims: [usize; 3], domain_lo: [usize; 3], domain_hi: [usize; 3]) -> Option<Stencil> {
        let mut s = Stencil { offset: [0; 3], frac: [0.0; 3], lo: [0; 3], hi: [0; 3] };
        for a in 0..3 {
            let p = p_voxels[a];
            // Past the volume size there is no overlap; also rejects NaN.
            if !p.is_finite() || p.abs() >= dims[a] as f64 {
                return None;
            }
            let o = p.floor();
            s.offset[a] = o as isize;
            s.frac[a] = (p - o) as f32;
            // 0 <= i + o  and  i + o <= n - 2
            let lo = (-s.offset[a]).max(domain_lo[a] as isize);
            let hi = (dims[a] as isize - 1 - s.offset[a]).min(domain_hi[a] as isize);
            if lo >= hi {
                return None;
            }
            s.lo[a] = lo as usize;
            s.hi[a] = hi as usize;
        }
        Some(s)
    }

    /// Number of valid template voxels.
    pub fn count(&self) -> usize {
        (0..3).map(|a| self.hi[a] - self.lo[a]).product()
    }

    /// Length of one valid z row.
    pub fn row_len(&self) -> usize {
        self.hi[2] - self.lo[2]
    }

    /// Resample the moving volume along the valid z row of template voxel
    /// `(ix, iy, lo_z..hi_z)` into `out[..row_len]`.
    #[inline(always)]
    pub fn sample_row(&self, moving: &[f32], dims: [usize; 3], ix: usize, iy: usize, out: &mut [f32]) {
        let len = self.row_len();
        let sx = (ix as isize + self.offset[0]) as usize;
        let sy = (iy as isize + self.offset[1]) as usize;
        let sz = (self.lo[2] as isize + self.offset[2]) as usize;
        let row = |x: usize, y: usize| &moving[index(dims, x, y, sz)..][..len + 1];
        let (r00, r01, r10, r11) = (row(sx, sy), row(sx, sy + 1), row(sx + 1, sy), row(sx + 1, sy + 1));
        let [fx, fy, fz] = self.frac;
        let lerp_z = |r: &[f32], k: usize| r[k] + fz * (r[k + 1] - r[k]);
        for (k, o) in out[..len].iter_mut().enumerate() {
            let (a, b, c, d) = (lerp_z(r00, k), lerp_z(r01, k), lerp_z(r10, k), lerp_z(r11, k));
            let ab = a + fy * (b - a);
            let cd = c + fy * (d - c);
            *o = ab + fx * (cd - ab);
        }
    }
}

/// The slow, obvious trilinear sample of `volume` at voxel coordinates
/// `pos`, or `None` when `pos` is outside `[0, n-1)` on some axis.
pub fn sample_trilinear(volume: &[f32], dims: [usize; 3], pos: [f64; 3]) -> Option<f64> {
    let mut i0 = [0usize; 3];
    let mut f = [0.0f64; 3];
    for a in 0..3 {
        if !(pos[a] >= 0.0 && pos[a] < dims[a] as f64 - 1.0) {
            return None;
        }
        let fl = pos[a].floor();
        i0[a] = fl as usize;
        f[a] = pos[a] - fl;
    }
    let mut v = 0.0;
    for (dx, wx) in [(0, 1.0 - f[0]), (1, f[0])] {
        for (dy, wy) in [(0, 1.0 - f[1]), (1, f[1])] {
            for (dz, wz) in [(0, 1.0 - f[2]), (1, f[2])] {
                let i = index(dims, i0[0] + dx, i0[1] + dy, i0[2] + dz);
                v += wx * wy * wz * volume[i] as f64;
            }
        }
    }
    Some(v)
}

/// The trilinear interpolant of `volume` at voxel coordinates `pos` and its
/// gradient (per voxel along each axis), or `None` outside `[0, n-1)`.
#[inline(always)]
pub(crate) fn trilinear_with_gradient(volume: &[f32], dims: [usize; 3], pos: [f64; 3]) -> Option<(f64, [f64; 3])> {
    if !(0..3).all(|a| pos[a] >= 0.0 && pos[a] < dims[a] as f64 - 1.0) {
        return None;
    }
    let i0 = pos.map(|v| v.floor() as usize);
    let f = [0, 1, 2].map(|a| pos[a] - i0[a] as f64);
    let c = |dx: usize, dy: usize, dz: usize| volume[index(dims, i0[0] + dx, i0[1] + dy, i0[2] + dz)] as f64;
    let (c000, c001, c010, c011, c100, c101, c110, c111) = (c(0, 0, 0), c(0, 0, 1), c(0, 1, 0), c(0, 1, 1), c(1, 0, 0), c(1, 0, 1), c(1, 1, 0), c(1, 1, 1));
    let lerp = |a: f64, b: f64, t: f64| a + t * (b - a);
    let (c00, c01, c10, c11) = (lerp(c000, c100, f[0]), lerp(c001, c101, f[0]), lerp(c010, c110, f[0]), lerp(c011, c111, f[0]));
    let (c0, c1) = (lerp(c00, c10, f[1]), lerp(c01, c11, f[1]));
    let gx = lerp(lerp(c100 - c000, c110 - c010, f[1]), lerp(c101 - c001, c111 - c011, f[1]), f[2]);
    Some((lerp(c0, c1, f[2]), [gx, lerp(c10 - c00, c11 - c01, f[2]), c1 - c0]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng;

    #[test]
    fn stencil_rows_match_per_voxel_sampler() {
        let dims = [9, 7, 11];
        let mut rng = rng(5);
        let vol: Vec<f32> = (0..dims.iter().product()).map(|_| rng.uniform() as f32).collect();
        let (lo, hi) = ([1, 1, 1], [8, 6, 10]);
        for _ in 0..50 {
            let p = [rng.range(-3.0, 3.0), rng.range(-3.0, 3.0), rng.range(-3.0, 3.0)];
            let s = Stencil::new(p, dims, lo, hi).expect("small shifts overlap");
            let mut fast = vec![0.0; 16];
            let mut checked = 0;
            for ix in 0..dims[0] {
                for iy in 0..dims[1] {
                    let in_box = (s.lo[0]..s.hi[0]).contains(&ix) && (s.lo[1]..s.hi[1]).contains(&iy);
                    if in_box {
                        s.sample_row(&vol, dims, ix, iy, &mut fast);
                    }
                    for iz in lo[2]..hi[2] {
                        let pos = [ix as f64 + p[0], iy as f64 + p[1], iz as f64 + p[2]];
                        let slow = sample_trilinear(&vol, dims, pos);
                        let in_template = (lo[0]..hi[0]).contains(&ix) && (lo[1]..hi[1]).contains(&iy);
                        let in_stencil = in_box && (s.lo[2]..s.hi[2]).contains(&iz);
                        if !in_template {
                            continue;
                        }
                        assert_eq!(slow.is_some(), in_stencil, "validity at {ix},{iy},{iz} p={p:?}");
                        if let Some(v) = slow {
                            assert!((fast[iz - s.lo[2]] as f64 - v).abs() < 1e-5);
                            checked += 1;
                        }
                    }
                }
            }
            assert_eq!(checked, s.count());
        }
    }

    #[test]
    fn no_overlap_gives_none() {
        assert!(Stencil::new([9.5, 0.0, 0.0], [10, 10, 10], [1; 3], [9; 3]).is_none());
        assert!(Stencil::new([f64::NAN, 0.0, 0.0], [10, 10, 10], [1; 3], [9; 3]).is_none());
    }
}
