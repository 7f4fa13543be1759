//! Seeded synthetic volumes whose true shift is known exactly.
//!
//! Registration tests need pairs of volumes that differ by a known
//! translation. Resampling a volume to shift it would bake an interpolation
//! error into the "truth", so here the scene is a continuous field defined in
//! millimetres, and a volume is that field *evaluated* on the voxel grid at
//! `x - shift_mm`. The moving volume is then exactly `reference(x - shift_mm)`.
//!
//! The field is the sum of
//! - band-limited speckle: point scatterers at random positions with random
//!   complex amplitudes, each blurred by the same Gaussian point-spread
//!   function; the envelope (magnitude) is taken, as a B-mode scanner would,
//!   so it is non-negative with Rayleigh statistics;
//! - optionally a bright Gaussian ball (the tracked target).
//!
//! Voxel `(ix, iy, iz)` of a `dims`-sized grid sits at
//! `((ix - (nx-1)/2) * sx, (iy - (ny-1)/2) * sy, (iz - (nz-1)/2) * sz)` mm: the
//! scene's origin is the centre of the volume. Storage is z fastest, as in the
//! rest of the crate. Everything is seeded; the same seed gives the same scene.

pub use wire::rng::SplitMix64;

/// The scenes' generator for `seed`: SplitMix64, its seed offset as the
/// scenes were first drawn (the same seed gives the same scene as before).
pub fn rng(seed: u64) -> SplitMix64 {
    SplitMix64::new(seed ^ 0x5DEE_CE66_D1CE_4E5B)
}

/// Band-limited speckle: Gaussian-blurred random scatterers, envelope-detected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Speckle {
    /// Standard deviation of the Gaussian point-spread function per axis, mm.
    /// Sets the speckle grain (band limit). Example: `[0.5, 0.5, 0.35]`.
    pub psf_sigma_mm: [f64; 3],
    /// Scatterers per cubic millimetre. Several per resolution cell give
    /// fully developed speckle. Example: `5.0`.
    pub scatterers_per_mm3: f64,
    /// RMS of the speckle envelope (the scene's brightness units). Example:
    /// `0.05` for weak speckle under a ball of peak 1.
    pub rms: f64,
    /// Half-size of the box (centred on the origin) that holds scatterers, mm.
    /// Must cover the volume plus the largest shift you will render, or the
    /// field goes dark past it.
    pub half_extent_mm: [f64; 3],
}

/// A bright Gaussian ball: the target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ball {
    /// Centre in the reference scene, mm (origin = volume centre).
    pub centre_mm: [f64; 3],
    /// Gaussian standard deviation, mm. A 1 mm ball imaged by a ~0.5 mm PSF
    /// looks like sigma about 0.5 mm.
    pub sigma_mm: f64,
    /// Peak brightness.
    pub peak: f64,
}

#[derive(Debug, Clone, Copy)]
struct Scatterer {
    position_mm: [f64; 3],
    amplitude: [f64; 2], // complex (re, im)
}

/// A continuous scene that can be rendered at any shift.
#[derive(Debug, Clone)]
pub struct Scene {
    speckle: Option<Speckle>,
    scatterers: Vec<Scatterer>,
    ball: Option<Ball>,
}

/// PSF truncation radius in standard deviations (exp(-3.5^2/2) ~ 0.2 %).
const PSF_CUTOFF_SIGMAS: f64 = 3.5;

impl Scene {
    /// An empty (black) scene.
    pub fn empty() -> Scene {
        Scene { speckle: None, scatterers: Vec::new(), ball: None }
    }

    /// Speckle only, seeded.
    pub fn speckle(seed: u64, speckle: Speckle) -> Scene {
        let mut rng = rng(seed);
        let e = speckle.half_extent_mm;
        let volume_mm3 = 8.0 * e[0] * e[1] * e[2];
        let count = (volume_mm3 * speckle.scatterers_per_mm3).round().max(0.0) as usize;
        // E|field|^2 = density * prod(sqrt(pi) sigma) * E|a|^2; E|a|^2 = 1 here,
        // so this scale makes the envelope's RMS equal `speckle.rms`.
        let s = speckle.psf_sigma_mm;
        let psf_energy = std::f64::consts::PI.powf(1.5) * s[0] * s[1] * s[2];
        let scale = speckle.rms / (speckle.scatterers_per_mm3 * psf_energy).sqrt();
        let scatterers = (0..count)
            .map(|_| Scatterer {
                position_mm: [rng.range(-e[0], e[0]), rng.range(-e[1], e[1]), rng.range(-e[2], e[2])],
                amplitude: [scale * rng.normal() * std::f64::consts::FRAC_1_SQRT_2, scale * rng.normal() * std::f64::consts::FRAC_1_SQRT_2],
            })
            .collect();
        Scene { speckle: Some(speckle), scatterers, ball: None }
    }

    /// This scene with a ball added.
    pub fn with_ball(mut self, ball: Ball) -> Scene {
        self.ball = Some(ball);
        self
    }

    /// The ball, if any.
    pub fn ball(&self) -> Option<Ball> {
        self.ball
    }

    /// Render the scene moved by `shift_mm` (so `rendered(x) = scene(x - shift_mm)`).
    pub fn render(&self, dims: [usize; 3], spacing_mm: [f64; 3], shift_mm: [f64; 3]) -> Vec<f32> {
        let mut out = vec![0.0; dims[0] * dims[1] * dims[2]];
        self.render_into(dims, spacing_mm, shift_mm, &mut out);
        out
    }

    /// As [`Scene::render`], into a caller-owned buffer of `nx*ny*nz` voxels
    /// (test-data generation, not the hot path: it allocates its own scratch).
    ///
    /// # Panics
    /// If `out` has the wrong length.
    pub fn render_into(&self, dims: [usize; 3], spacing_mm: [f64; 3], shift_mm: [f64; 3], out: &mut [f32]) {
        let n = dims[0] * dims[1] * dims[2];
        assert_eq!(out.len(), n, "render_into: buffer length must be nx*ny*nz");
        let centre = |a: usize| 0.5 * (dims[a] as f64 - 1.0);
        let pos = |a: usize, i: usize| (i as f64 - centre(a)) * spacing_mm[a];

        // Speckle: splat each scatterer (at its shifted position) onto the
        // voxels within the PSF cutoff; separable Gaussian factors per axis.
        let mut field = vec![[0.0f64; 2]; if self.speckle.is_some() { n } else { 0 }];
        if let Some(sp) = self.speckle {
            let s = sp.psf_sigma_mm;
            let mut factors: [Vec<f64>; 3] = Default::default();
            let mut first = [0usize; 3];
            'scatterers: for sc in &self.scatterers {
                for a in 0..3 {
                    let q = sc.position_mm[a] + shift_mm[a];
                    let reach = PSF_CUTOFF_SIGMAS * s[a];
                    let lo = ((q - reach) / spacing_mm[a] + centre(a)).ceil().max(0.0);
                    let hi = ((q + reach) / spacing_mm[a] + centre(a)).floor();
                    if hi < 0.0 || lo > dims[a] as f64 - 1.0 || lo > hi {
                        continue 'scatterers;
                    }
                    let (lo, hi) = (lo as usize, (hi as usize).min(dims[a] - 1));
                    first[a] = lo;
                    factors[a].clear();
                    factors[a].extend((lo..=hi).map(|i| {
                        let d = (pos(a, i) - q) / s[a];
                        (-0.5 * d * d).exp()
                    }));
                }
                for (jx, fx) in factors[0].iter().enumerate() {
                    for (jy, fy) in factors[1].iter().enumerate() {
                        let fxy = fx * fy;
                        let row = ((first[0] + jx) * dims[1] + first[1] + jy) * dims[2] + first[2];
                        for (v, fz) in field[row..row + factors[2].len()].iter_mut().zip(&factors[2]) {
                            let w = fxy * fz;
                            v[0] += w * sc.amplitude[0];
                            v[1] += w * sc.amplitude[1];
                        }
                    }
                }
            }
        }

        for ix in 0..dims[0] {
            for iy in 0..dims[1] {
                for iz in 0..dims[2] {
                    let i = (ix * dims[1] + iy) * dims[2] + iz;
                    let mut v = 0.0;
                    if let Some(f) = field.get(i) {
                        v += (f[0] * f[0] + f[1] * f[1]).sqrt();
                    }
                    if let Some(b) = self.ball {
                        let x = [pos(0, ix), pos(1, iy), pos(2, iz)];
                        let mut r2 = 0.0;
                        for a in 0..3 {
                            let d = x[a] - shift_mm[a] - b.centre_mm[a];
                            r2 += d * d;
                        }
                        v += b.peak * (-0.5 * r2 / (b.sigma_mm * b.sigma_mm)).exp();
                    }
                    out[i] = v as f32;
                }
            }
        }
    }
}

/// The typical speckle for a volume of `dims` at `spacing_mm`: PSF sigma
/// `[0.5, 0.5, 0.35]` mm, 5 scatterers per mm^3, envelope RMS `rms`, and
/// scatterers filling the volume plus `margin_mm` on every side (make the
/// margin at least the largest shift you will render).
pub fn typical_speckle(dims: [usize; 3], spacing_mm: [f64; 3], rms: f64, margin_mm: f64) -> Speckle {
    let psf_sigma_mm = [0.5, 0.5, 0.35];
    let mut half_extent_mm = [0.0; 3];
    for a in 0..3 {
        half_extent_mm[a] = 0.5 * (dims[a] as f64 - 1.0) * spacing_mm[a] + margin_mm + PSF_CUTOFF_SIGMAS * psf_sigma_mm[a];
    }
    Speckle { psf_sigma_mm, scatterers_per_mm3: 5.0, rms, half_extent_mm }
}

/// The project's typical target: a 1 mm bright ball (Gaussian sigma 0.5 mm,
/// peak 1) at the volume centre in weak speckle (envelope RMS 0.05), with
/// scatterers extending `margin_mm` past the volume.
pub fn ball_in_speckle(seed: u64, dims: [usize; 3], spacing_mm: [f64; 3], margin_mm: f64) -> Scene {
    Scene::speckle(seed, typical_speckle(dims, spacing_mm, 0.05, margin_mm)).with_ball(Ball { centre_mm: [0.0; 3], sigma_mm: 0.5, peak: 1.0 })
}

/// Band-limited speckle alone (envelope RMS 1), scatterers extending
/// `margin_mm` past the volume.
pub fn band_limited_speckle(seed: u64, dims: [usize; 3], spacing_mm: [f64; 3], margin_mm: f64) -> Scene {
    Scene::speckle(seed, typical_speckle(dims, spacing_mm, 1.0, margin_mm))
}

#[cfg(test)]
mod tests {
    use super::*;

    const DIMS: [usize; 3] = [20, 18, 16];
    const SPACING: [f64; 3] = [0.4, 0.4, 0.4];

    #[test]
    fn whole_voxel_shift_equals_index_shift() {
        // Rendering at a one-voxel shift must equal the unshifted render moved
        // by one index: the shift is exact, not interpolated.
        let scene = ball_in_speckle(7, DIMS, SPACING, 2.0);
        let a = scene.render(DIMS, SPACING, [0.0; 3]);
        let b = scene.render(DIMS, SPACING, [0.4, 0.0, -0.4]);
        let idx = |x: usize, y: usize, z: usize| (x * DIMS[1] + y) * DIMS[2] + z;
        let mut worst = 0.0f32;
        for x in 1..DIMS[0] {
            for y in 0..DIMS[1] {
                for z in 0..DIMS[2] - 1 {
                    worst = worst.max((b[idx(x, y, z)] - a[idx(x - 1, y, z + 1)]).abs());
                }
            }
        }
        assert!(worst < 1e-5, "worst difference {worst}");
    }

    #[test]
    fn speckle_rms_and_ball_peak_as_asked() {
        let dims = [24, 24, 24];
        let scene = Scene::speckle(3, typical_speckle(dims, SPACING, 2.0, 0.0));
        let v = scene.render(dims, SPACING, [0.0; 3]);
        let rms = (v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        assert!((rms - 2.0).abs() < 0.3, "rms {rms}");
        assert!(v.iter().all(|&x| x >= 0.0));

        let ball = Scene::empty().with_ball(Ball { centre_mm: [0.0; 3], sigma_mm: 0.5, peak: 1.0 });
        let odd = [21, 21, 21];
        let v = ball.render(odd, SPACING, [0.0; 3]);
        let max = v.iter().cloned().fold(0.0f32, f32::max);
        assert!((max - 1.0).abs() < 1e-6, "centre voxel is the peak: {max}");
    }

    #[test]
    fn rng_is_seeded_and_roughly_normal() {
        let mut a = rng(11);
        let mut b = rng(11);
        assert_eq!(a.next_u64(), b.next_u64());
        let xs: Vec<f64> = (0..20000).map(|_| a.normal()).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "mean {mean} var {var}");
    }
}
