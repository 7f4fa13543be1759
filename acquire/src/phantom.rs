//! The phantom: point scatterers in the phantom's own frame.
//!
//! A hyperechoic ball (the landmark that is tracked) in a box of weak
//! background scatterers. At the start the phantom frame coincides with the
//! probe frame; the stage then moves it. The box is large enough that the
//! probe sees scatterers wherever the motion takes it.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use wire::ProbeMm;
use wire::config::{Motion, Phantom as PhantomConfig};
use wire::sequence::ProbeGeometry;

/// Point scatterers; the first `n_landmark` form the ball.
#[derive(Debug, Clone)]
pub struct Phantom {
    pub landmark_centre_mm: ProbeMm,
    pub landmark_radius_mm: f64,
    pub positions_mm: Vec<[f32; 3]>,
    pub reflectivity: Vec<f32>,
    pub n_landmark: usize,
}

/// Margin beyond the aperture in which background scatterers still echo.
const MARGIN_MM: f64 = 4.0;

impl Phantom {
    pub fn generate(cfg: &PhantomConfig, probe: &ProbeGeometry, motion: &Motion, depth_mm: f64, seed: u64) -> Phantom {
        let mut rng = SmallRng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let centre = ProbeMm(cfg.landmark_position_mm);
        let radius = 0.5 * cfg.landmark_diameter_mm;
        let mut positions = Vec::new();
        let mut reflectivity = Vec::new();
        while positions.len() < cfg.landmark_scatterers as usize {
            let u: [f64; 3] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            if u[0] * u[0] + u[1] * u[1] + u[2] * u[2] <= 1.0 {
                positions.push([(centre.0[0] + radius * u[0]) as f32, (centre.0[1] + radius * u[1]) as f32, (centre.0[2] + radius * u[2]) as f32]);
                reflectivity.push(rng.random_range(0.5..1.0));
            }
        }
        let n_landmark = positions.len();

        // The box covers the aperture plus the full travel either way along
        // each axis the motion uses (the probe may follow or stay behind).
        let aperture = crate::probe::aperture_mm(probe);
        let dir = motion.direction.unit().unwrap_or([0.0; 3]);
        let travel = if motion.profile == "sine" { 2.0 * motion.amplitude_mm } else { motion.range_mm }.max(0.0);
        let half = [
            0.5 * aperture[0] + MARGIN_MM + travel * dir[0].abs(),
            0.5 * aperture[1] + MARGIN_MM + travel * dir[1].abs(),
        ];
        let z_lo = 1.0;
        let z_hi = depth_mm + travel * dir[2].abs();
        let volume = 4.0 * half[0] * half[1] * (z_hi - z_lo);
        let n_speckle = (volume * cfg.speckle_per_mm3).round() as usize;
        for _ in 0..n_speckle {
            let p = [rng.random_range(-half[0]..half[0]), rng.random_range(-half[1]..half[1]), rng.random_range(z_lo..z_hi)];
            let d = ProbeMm(p) - centre;
            if d.norm() <= radius {
                continue; // the ball is solid
            }
            let g: f64 = StandardNormal.sample(&mut rng);
            positions.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            reflectivity.push((cfg.speckle_amplitude * g) as f32);
        }
        Phantom { landmark_centre_mm: centre, landmark_radius_mm: radius, positions_mm: positions, reflectivity, n_landmark }
    }

    pub fn len(&self) -> usize {
        self.positions_mm.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions_mm.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Probe;

    #[test]
    fn ball_scatterers_lie_in_the_ball_and_the_draw_is_seeded() {
        let probe = crate::probe::matrix(&Probe::default());
        let cfg = PhantomConfig::default();
        let a = Phantom::generate(&cfg, &probe, &Motion::default(), 45.0, 7);
        let b = Phantom::generate(&cfg, &probe, &Motion::default(), 45.0, 7);
        assert_eq!(a.positions_mm, b.positions_mm);
        assert_eq!(a.n_landmark, 120);
        for p in &a.positions_mm[..a.n_landmark] {
            let d = ProbeMm([p[0] as f64, p[1] as f64, p[2] as f64]) - a.landmark_centre_mm;
            assert!(d.norm() <= 0.5 + 1e-5);
        }
        // Lateral motion widens the box laterally only.
        let xs = a.positions_mm[a.n_landmark..].iter().map(|p| p[0].abs()).fold(0.0f32, f32::max);
        let ys = a.positions_mm[a.n_landmark..].iter().map(|p| p[1].abs()).fold(0.0f32, f32::max);
        assert!(xs > 25.0 && ys < 10.0, "{xs} {ys}");
        let c = Phantom::generate(&cfg, &probe, &Motion::default(), 45.0, 8);
        assert_ne!(a.positions_mm, c.positions_mm);
    }
}
