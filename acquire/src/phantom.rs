//! The phantom: point scatterers and flowing microbubbles in the phantom's
//! own frame.
//!
//! A hyperechoic ball (the landmark that is tracked) on a thin printed
//! support, in a box of weak background scatterers (hydrogel); for the
//! "crossed-channels" preset, wall-less channels in which microbubbles flow
//! with a Poiseuille profile. At the start the phantom frame coincides with
//! the probe frame; the stage then moves it. The box is large enough that
//! the probe sees scatterers wherever the motion takes it.
//!
//! Bubble positions are a closed-form function of time, so the truth at any
//! time is exact. A bubble keeps its radial place and speed along one
//! passage; when it leaves at the channel's end it re-enters at its start,
//! under a new id, on a streamline of its own drawn from the bubble and the
//! passage. (Re-entering on the same streamline would put one line in the
//! maps of both the even and the odd tracks, and the FSC between them would
//! reach the grid's limit on any long recording.)

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use wire::ProbeMm;
use wire::config::{Phantom as PhantomConfig, PhantomPreset};
use wire::sequence::ProbeGeometry;

/// Point scatterers; the first `n_landmark` form the ball.
#[derive(Debug, Clone)]
pub struct Phantom {
    pub landmark_centre_mm: ProbeMm,
    pub landmark_radius_mm: f64,
    pub positions_mm: Vec<[f32; 3]>,
    pub reflectivity: Vec<f32>,
    pub n_landmark: usize,
    pub channels: Vec<ChannelFlow>,
    /// Linear echo of one bubble, and its quadratic part at full pressure.
    pub bubble_amplitude: f64,
    pub bubble_nonlinearity: f64,
}

/// The bubbles of one channel.
#[derive(Debug, Clone)]
pub struct ChannelFlow {
    /// Where the channel starts (upstream end), phantom frame, mm.
    pub start_mm: [f64; 3],
    /// Unit vector along the flow, and two across it.
    pub axis: [f64; 3],
    across: [[f64; 3]; 2],
    pub length_mm: f64,
    pub radius_mm: f64,
    mean_mm_s: f64,
    /// Per bubble: distance along the axis at t = 0 and the streamline of
    /// its first passage.
    bubbles: Vec<(f64, Streamline)>,
    /// Seeds the streamlines of later passages.
    passage_seed: u64,
}

/// A place in the channel's cross-section and the Poiseuille speed there.
#[derive(Debug, Clone, Copy)]
struct Streamline {
    /// Radial offset across the axis, mm, in the `across` basis.
    offset_mm: [f64; 2],
    speed_mm_s: f64,
}

impl Streamline {
    /// From two uniform numbers in [0, 1): uniform over the cross-section
    /// (r = R sqrt(u)).
    fn at(u: [f64; 2], radius_mm: f64, mean_mm_s: f64) -> Streamline {
        let r = radius_mm * u[0].sqrt();
        let phi = std::f64::consts::TAU * u[1];
        Streamline { offset_mm: [r * phi.cos(), r * phi.sin()], speed_mm_s: 2.0 * mean_mm_s * (1.0 - (r / radius_mm).powi(2)) }
    }
}

// Independent numbers from consecutive keys.
use wire::rng::mix;

fn unit_interval(z: u64) -> f64 {
    (z >> 11) as f64 / (1u64 << 53) as f64
}

impl ChannelFlow {
    /// Bubble `k`'s streamline on passage `passage` (the first is drawn
    /// with the phantom).
    fn streamline(&self, k: usize, passage: u64) -> Streamline {
        if passage == 0 {
            return self.bubbles[k].1;
        }
        let key = mix(self.passage_seed ^ mix(((k as u64) << 24) | passage));
        Streamline::at([unit_interval(mix(key)), unit_interval(mix(key ^ 1))], self.radius_mm, self.mean_mm_s)
    }

    /// Bubble `k` at `t_s`: its passage, streamline and distance along the
    /// axis.
    fn place(&self, k: usize, t_s: f64) -> (u64, Streamline, f64) {
        let (mut passage, mut line, mut entered_s, mut from_mm) = (0, self.streamline(k, 0), 0.0, self.bubbles[k].0);
        loop {
            let leaves_s = entered_s + (self.length_mm - from_mm) / line.speed_mm_s;
            if t_s < leaves_s || passage == 0xff_ffff {
                return (passage, line, from_mm + line.speed_mm_s * (t_s - entered_s));
            }
            passage += 1;
            (line, entered_s, from_mm) = (self.streamline(k, passage), leaves_s, 0.0);
        }
    }
}

/// One bubble at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bubble {
    /// Unique over the run: channel, bubble and passage through the channel.
    pub id: u64,
    pub position_mm: [f64; 3],
    pub velocity_mm_s: [f64; 3],
}

/// Why a phantom cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PhantomError {
    #[error("phantom file {path}: {why}")]
    File { path: String, why: String },
}

/// Margin beyond the aperture in which background scatterers still echo.
const MARGIN_MM: f64 = 4.0;
/// The support: a post this wide under the ball, this echoic.
const SUPPORT_RADIUS_MM: f64 = 0.2;
const SUPPORT_REFLECTIVITY: f32 = 0.15;
const SUPPORT_SCATTERERS_PER_MM: f64 = 12.0;

/// The phantom the pipeline names: its file if set (checked like the
/// section itself), else the section.
pub fn resolve(cfg: &PhantomConfig) -> Result<PhantomConfig, PhantomError> {
    if cfg.file.is_empty() {
        return Ok(cfg.clone());
    }
    let path = cfg.file.clone();
    let bad = |why: String| PhantomError::File { path: path.clone(), why };
    let mut file: PhantomConfig = crate::read_toml_or_json(&path).map_err(bad)?;
    if !file.file.is_empty() {
        return Err(bad("a phantom file may not name another phantom file".into()));
    }
    let mut problems = Vec::new();
    file.check_geometry(&mut |key, expected, found| problems.push(format!("{key} = {found}: expected {expected}")));
    if !problems.is_empty() {
        return Err(bad(problems.join("; ")));
    }
    file.file = path;
    Ok(file)
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

impl ChannelFlow {
    fn plan(ch: &wire::config::FlowChannel, bubbles_per_ml: f64, rng: &mut SmallRng) -> ChannelFlow {
        let axis = unit(ch.direction);
        // Any vector not along the axis gives the cross-section's basis.
        let helper = if axis[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
        let a = unit(cross(axis, helper));
        let b = cross(axis, a);
        let radius = 0.5 * ch.diameter_mm;
        let area_mm2 = std::f64::consts::PI * radius * radius;
        let mean_mm_s = ch.flow_ul_min / 60.0 / area_mm2;
        // mm^3 to mL: 1e-3.
        let count = (bubbles_per_ml * area_mm2 * ch.length_mm * 1e-3).round() as usize;
        let bubbles = (0..count)
            .map(|_| {
                let u = [rng.random(), rng.random_range(0.0..std::f64::consts::TAU) / std::f64::consts::TAU];
                let line = Streamline::at(u, radius, mean_mm_s);
                (rng.random_range(0.0..ch.length_mm), line)
            })
            .collect();
        let start = [0, 1, 2].map(|i| ch.centre_mm[i] - 0.5 * ch.length_mm * axis[i]);
        ChannelFlow { start_mm: start, axis, across: [a, b], length_mm: ch.length_mm, radius_mm: radius, mean_mm_s, bubbles, passage_seed: 0 }
    }
}

impl Phantom {
    /// `reach_mm`: how far the stage takes the phantom along each axis
    /// ([`crate::motion::StageMotion::reach_mm`]).
    pub fn generate(cfg: &PhantomConfig, probe: &ProbeGeometry, reach_mm: [f64; 3], depth_mm: f64, seed: u64) -> Phantom {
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
        // The printed post the ball sits on, below it.
        let n_support = (cfg.support_height_mm * SUPPORT_SCATTERERS_PER_MM).round() as usize;
        for _ in 0..n_support {
            let phi = rng.random_range(0.0..std::f64::consts::TAU);
            let r = SUPPORT_RADIUS_MM * rng.random::<f64>().sqrt();
            let z = centre.0[2] + radius + rng.random_range(0.0..cfg.support_height_mm);
            positions.push([(centre.0[0] + r * phi.cos()) as f32, (centre.0[1] + r * phi.sin()) as f32, z as f32]);
            reflectivity.push(SUPPORT_REFLECTIVITY);
        }
        for p in &cfg.points {
            positions.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            reflectivity.push(p[3] as f32);
        }

        // The box covers the aperture plus the full travel either way along
        // each axis the motion uses (the probe may follow or stay behind).
        let aperture = crate::probe::aperture_mm(probe);
        let half = [0.5 * aperture[0] + MARGIN_MM + reach_mm[0], 0.5 * aperture[1] + MARGIN_MM + reach_mm[1]];
        let z_lo = 1.0;
        let z_hi = depth_mm + reach_mm[2];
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
        let mut channels: Vec<ChannelFlow> = if cfg.preset == PhantomPreset::Landmark {
            Vec::new()
        } else {
            cfg.channels.iter().map(|ch| ChannelFlow::plan(ch, cfg.bubbles_per_ml, &mut rng)).collect()
        };
        // Drawn last, so that the first passages are those of the same seed before.
        for ch in &mut channels {
            ch.passage_seed = rng.random();
        }
        Phantom {
            landmark_centre_mm: centre,
            landmark_radius_mm: radius,
            positions_mm: positions,
            reflectivity,
            n_landmark,
            channels,
            bubble_amplitude: cfg.bubble_amplitude,
            bubble_nonlinearity: cfg.bubble_nonlinearity,
        }
    }

    /// Point scatterers of unit reflectivity and nothing else (no speckle,
    /// no bubbles): for tests and calibration targets.
    pub fn points(at: &[[f32; 3]]) -> Phantom {
        Phantom {
            landmark_centre_mm: ProbeMm(at.first().map_or([0.0; 3], |p| p.map(|v| v as f64))),
            landmark_radius_mm: 0.0,
            positions_mm: at.to_vec(),
            reflectivity: vec![1.0; at.len()],
            n_landmark: at.len(),
            channels: Vec::new(),
            bubble_amplitude: 0.0,
            bubble_nonlinearity: 0.0,
        }
    }

    /// Every bubble at `t_s` after the start, phantom frame, into `out`.
    pub fn bubbles_at(&self, t_s: f64, out: &mut Vec<Bubble>) {
        out.clear();
        for (c, ch) in self.channels.iter().enumerate() {
            for k in 0..ch.bubbles.len() {
                let (passage, line, s) = ch.place(k, t_s);
                let [a, b] = line.offset_mm;
                let position_mm = [0, 1, 2].map(|i| ch.start_mm[i] + s * ch.axis[i] + a * ch.across[0][i] + b * ch.across[1][i]);
                out.push(Bubble { id: ((c as u64) << 48) | ((k as u64) << 24) | passage, position_mm, velocity_mm_s: ch.axis.map(|v| v * line.speed_mm_s) });
            }
        }
    }

    /// Bubbles in the phantom (the same at any time).
    pub fn bubble_count(&self) -> usize {
        self.channels.iter().map(|c| c.bubbles.len()).sum()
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

    /// The default motion's: 20 mm lateral.
    const DEMO_REACH_MM: [f64; 3] = [20.0, 0.0, 0.0];

    fn probe() -> ProbeGeometry {
        crate::probe::layout(&Probe::default(), 256).unwrap().geometry
    }

    #[test]
    fn ball_scatterers_lie_in_the_ball_and_the_draw_is_seeded() {
        let cfg = PhantomConfig::default();
        let a = Phantom::generate(&cfg, &probe(), DEMO_REACH_MM, 45.0, 7);
        let b = Phantom::generate(&cfg, &probe(), DEMO_REACH_MM, 45.0, 7);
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
        let c = Phantom::generate(&cfg, &probe(), DEMO_REACH_MM, 45.0, 8);
        assert_ne!(a.positions_mm, c.positions_mm);
    }

    #[test]
    fn bubbles_flow_inside_their_channels_with_a_poiseuille_profile() {
        let cfg = PhantomConfig::default();
        let p = Phantom::generate(&cfg, &probe(), DEMO_REACH_MM, 45.0, 3);
        // 5e4 per mL in 2 x 30 mm of 180 um channel: about 38 each.
        assert!((70..=80).contains(&p.bubble_count()), "{}", p.bubble_count());
        let (mut now, mut later) = (Vec::new(), Vec::new());
        p.bubbles_at(10.0, &mut now);
        p.bubbles_at(10.0 + 1.0 / 85.0, &mut later);
        let mean_mm_s = 1.5 / 60.0 / (std::f64::consts::PI * 0.09f64.powi(2));
        let mut fastest: f64 = 0.0;
        for (a, b) in now.iter().zip(&later) {
            let ch = &p.channels[(a.id >> 48) as usize];
            // Within the channel's radius of its axis.
            let rel = [0, 1, 2].map(|i| a.position_mm[i] - ch.start_mm[i]);
            let along: f64 = (0..3).map(|i| rel[i] * ch.axis[i]).sum();
            let off = (0..3).map(|i| (rel[i] - along * ch.axis[i]).powi(2)).sum::<f64>().sqrt();
            assert!(off <= 0.09 + 1e-9 && (0.0..=30.0).contains(&along), "{off} {along}");
            let speed = (0..3).map(|i| a.velocity_mm_s[i].powi(2)).sum::<f64>().sqrt();
            assert!(speed <= 2.0 * mean_mm_s + 1e-9);
            fastest = fastest.max(speed);
            // Same bubble a frame later: moved by its velocity (or re-entered under a new id).
            if a.id == b.id {
                let step: f64 = (0..3).map(|i| (b.position_mm[i] - a.position_mm[i] - a.velocity_mm_s[i] / 85.0).powi(2)).sum::<f64>().sqrt();
                assert!(step < 1e-9);
            }
        }
        assert!(fastest > mean_mm_s, "the centre of the channel runs at up to twice the mean");
        let none = Phantom::generate(&PhantomConfig { preset: wire::config::PhantomPreset::Landmark, ..cfg }, &probe(), DEMO_REACH_MM, 45.0, 3);
        assert_eq!(none.bubble_count(), 0);
    }

    #[test]
    fn a_bubble_re_enters_under_a_new_id_on_a_streamline_of_its_own() {
        let p = Phantom::generate(&PhantomConfig::default(), &probe(), DEMO_REACH_MM, 45.0, 3);
        let ch = &p.channels[0];
        // Every bubble of the first channel over 120 s, every 50 ms: each
        // passage's offset from the axis, and its speed.
        let mut passages: std::collections::HashMap<u64, ([f64; 3], f64)> = std::collections::HashMap::new();
        let mut now = Vec::new();
        for step in 0..2400 {
            p.bubbles_at(step as f64 * 0.05, &mut now);
            for b in now.iter().filter(|b| b.id >> 48 == 0) {
                let rel = [0, 1, 2].map(|i| b.position_mm[i] - ch.start_mm[i]);
                let along: f64 = (0..3).map(|i| rel[i] * ch.axis[i]).sum();
                assert!((0.0..=30.0).contains(&along), "{along}");
                let off = [0, 1, 2].map(|i| rel[i] - along * ch.axis[i]);
                let speed = b.velocity_mm_s.iter().map(|v| v * v).sum::<f64>().sqrt();
                let seen = passages.entry(b.id).or_insert((off, speed));
                // One streamline along a passage.
                assert!((0..3).all(|i| (seen.0[i] - off[i]).abs() < 1e-9) && (seen.1 - speed).abs() < 1e-12);
            }
        }
        // 38 bubbles at 1 to 2 mm/s near the axis lap the 30 mm several
        // times in 120 s; no two passages of one bubble share a streamline.
        let mut later = 0;
        for (&id, &(off, _)) in &passages {
            if id & 0xff_ffff == 0 {
                continue;
            }
            later += 1;
            let before = passages[&(id - 1)].0;
            let moved = (0..3).map(|i| (off[i] - before[i]).powi(2)).sum::<f64>().sqrt();
            assert!(moved > 1e-6, "passage {} of bubble {} on its last streamline", id & 0xff_ffff, (id >> 24) & 0xff_ffff);
            assert!(off.iter().map(|v| v * v).sum::<f64>().sqrt() <= 0.09 + 1e-9);
        }
        assert!(later > 38, "{later} later passages");
    }

    #[test]
    fn a_phantom_file_is_read_and_an_impossible_one_names_its_field() {
        let dir = std::env::temp_dir().join(format!("tandem-phantom-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("p.toml");
        std::fs::write(&good, "landmark_position_mm = [1.0, 0.0, 20.0]\nbubbles_per_ml = 1e5\n").unwrap();
        let cfg = resolve(&PhantomConfig { file: good.display().to_string(), ..PhantomConfig::default() }).unwrap();
        assert_eq!(cfg.landmark_position_mm, [1.0, 0.0, 20.0]);
        assert_eq!(cfg.channels.len(), 2, "unset keys keep their defaults");
        let bad = dir.join("bad.json");
        std::fs::write(&bad, r#"{"points": [[0, 0, -1, 1]], "channels": [{"centre_mm": [0, 0, 1], "direction": [0, 0, 1], "length_mm": 10, "diameter_mm": 0.2, "flow_ul_min": 1}]}"#).unwrap();
        let e = resolve(&PhantomConfig { file: bad.display().to_string(), ..PhantomConfig::default() }).unwrap_err().to_string();
        assert!(e.contains("bad.json") && e.contains("channels[0]") && e.contains("points[0]"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
