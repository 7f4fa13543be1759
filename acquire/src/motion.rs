//! Translation-stage motion: the phantom's displacement as a function of time.
//!
//! A profile is a list of straight legs, each a trapezoidal (or, when too
//! short to cruise, triangular) velocity ramp at the profile's acceleration.
//! The displacement is exact at any time, so the simulator's truth has no
//! integration error.

use wire::WorldMm;
use wire::config::{Motion, MotionProfile};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MotionError {
    #[error("motion.csv {path}: {why}")]
    Csv { path: String, why: String },
    #[error(
        "motion.csv {path}: the trace reaches {found:.1} {unit} at t = {t_s:.3} s, above the stage's {limit} {unit} ({key}): slow the trace or raise the limit"
    )]
    OverLimit { path: String, found: f64, unit: &'static str, t_s: f64, limit: f64, key: &'static str },
    #[error("direction {0} is not a known name or a non-zero vector")]
    BadDirection(String),
    #[error("{what} must be positive and finite, got {value}")]
    NotPositive { what: &'static str, value: f64 },
}

/// One straight move from rest to rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    pub start_s: f64,
    /// Signed travel along the profile's direction, mm.
    pub distance_mm: f64,
    pub cruise_mm_s: f64,
    pub accel_mm_s2: f64,
}

impl Leg {
    /// Peak speed actually reached (lower than cruise on a triangular leg).
    fn peak_mm_s(&self) -> f64 {
        self.cruise_mm_s.min((self.accel_mm_s2 * self.distance_mm.abs()).sqrt())
    }

    pub fn duration_s(&self) -> f64 {
        let v = self.peak_mm_s();
        let d = self.distance_mm.abs();
        // Ramp up, cruise the rest, ramp down.
        2.0 * v / self.accel_mm_s2 + (d - v * v / self.accel_mm_s2) / v
    }

    /// Travel (unsigned) and speed `tau` seconds into the leg.
    fn state(&self, tau: f64) -> (f64, f64) {
        let a = self.accel_mm_s2;
        let v = self.peak_mm_s();
        let d = self.distance_mm.abs();
        let t_ramp = v / a;
        let t_total = self.duration_s();
        if tau <= 0.0 {
            (0.0, 0.0)
        } else if tau < t_ramp {
            (0.5 * a * tau * tau, a * tau)
        } else if tau < t_total - t_ramp {
            (0.5 * a * t_ramp * t_ramp + v * (tau - t_ramp), v)
        } else if tau < t_total {
            let r = t_total - tau;
            (d - 0.5 * a * r * r, a * r)
        } else {
            (d, 0.0)
        }
    }
}

/// Breathing-like motion: `amplitude (1 - cos(w t))` from rest, so it starts
/// with zero velocity, swings over twice the amplitude and peaks at
/// `amplitude w` (10 mm over 4 s: 15.7 mm/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sine {
    pub start_s: f64,
    pub amplitude_mm: f64,
    pub period_s: f64,
    /// Whole periods; 0: until the run ends.
    pub cycles: u32,
}

impl Sine {
    fn end_s(&self) -> f64 {
        if self.cycles == 0 { f64::INFINITY } else { self.start_s + self.cycles as f64 * self.period_s }
    }
}

/// A recorded trace (`t_s, x_mm, y_mm, z_mm`), interpolated by cubic
/// Hermite segments whose slopes are the neighbours' differences (one-sided
/// at the ends), so the velocity is continuous and a trace that starts or
/// ends in motion keeps its own velocity there. The stage starts at rest:
/// it ramps up to the first row's velocity (at `motion.accel_mm_s2`) and
/// then plays the trace; after the last row it brakes at the same rate and
/// holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    pub start_s: f64,
    t_s: Vec<f64>,
    xyz_mm: Vec<[f64; 3]>,
    slope_mm_s: Vec<[f64; 3]>,
    ramp_mm_s2: f64,
}

impl Trace {
    /// Reads a CSV trace; displacement is relative to its first row. Its
    /// ramps in and out are at `ramp_mm_s2`.
    pub fn read(path: &str, start_s: f64, ramp_mm_s2: f64) -> Result<Trace, MotionError> {
        let bad = |why: String| MotionError::Csv { path: path.into(), why };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let header: Vec<String> = lines.next().ok_or_else(|| bad("empty file".into()))?.1.split(',').map(|h| h.trim().to_string()).collect();
        let column =
            |name: &str| header.iter().position(|h| h == name).ok_or_else(|| bad(format!("no column {name:?}: the header must name t_s, x_mm, y_mm, z_mm")));
        let cols = [column("t_s")?, column("x_mm")?, column("y_mm")?, column("z_mm")?];
        let (mut t_s, mut xyz_mm) = (Vec::new(), Vec::new());
        for (n, line) in lines {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let value = |c: usize| -> Result<f64, MotionError> {
                let f = fields.get(c).ok_or_else(|| bad(format!("line {}: {} fields, the header has {}", n + 1, fields.len(), header.len())))?;
                f.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| bad(format!("line {}: {f:?} is not a number", n + 1)))
            };
            let t = value(cols[0])?;
            if let Some(&last) = t_s.last()
                && t <= last
            {
                return Err(bad(format!("line {}: t_s = {t} does not increase (previous {last})", n + 1)));
            }
            t_s.push(t);
            xyz_mm.push([value(cols[1])?, value(cols[2])?, value(cols[3])?]);
        }
        if t_s.len() < 2 {
            return Err(bad("at least two rows are needed".into()));
        }
        let first = xyz_mm[0];
        for p in &mut xyz_mm {
            *p = [0, 1, 2].map(|i| p[i] - first[i]);
        }
        let n = t_s.len();
        let slope_mm_s = (0..n)
            .map(|k| {
                let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
                [0, 1, 2].map(|i| (xyz_mm[b][i] - xyz_mm[a][i]) / (t_s[b] - t_s[a]))
            })
            .collect();
        Ok(Trace { start_s, t_s, xyz_mm, slope_mm_s, ramp_mm_s2 })
    }

    /// How long a ramp between rest and `v` takes, s.
    fn ramp_s(&self, v: [f64; 3]) -> f64 {
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() / self.ramp_mm_s2
    }

    /// When the trace's first and last rows play, s after the acquisition
    /// start: the span judged against the stage's limits.
    pub fn played_s(&self) -> (f64, f64) {
        let n = self.t_s.len();
        let first = self.start_s + self.ramp_s(self.slope_mm_s[0]);
        (first, first + self.t_s[n - 1] - self.t_s[0])
    }

    fn end_s(&self) -> f64 {
        self.played_s().1 + self.ramp_s(self.slope_mm_s[self.t_s.len() - 1])
    }

    /// Displacement and velocity at `t` after the acquisition start.
    fn state(&self, t: f64) -> ([f64; 3], [f64; 3]) {
        let n = self.t_s.len();
        let (v_first, v_last) = (self.slope_mm_s[0], self.slope_mm_s[n - 1]);
        let (first_s, last_s) = self.played_s();
        // Constant acceleration from `v0` over `ramp` s, `dt` s into it.
        let ramp = |v0: [f64; 3], v1: [f64; 3], ramp: f64, dt: f64| {
            let u = if ramp > 0.0 { (dt / ramp).min(1.0) } else { 1.0 };
            let p = [0, 1, 2].map(|i| ramp * u * (v0[i] + 0.5 * u * (v1[i] - v0[i])));
            (p, [0, 1, 2].map(|i| v0[i] + u * (v1[i] - v0[i])))
        };
        if t <= self.start_s {
            return ([0.0; 3], [0.0; 3]);
        }
        let (lead_in, _) = ramp([0.0; 3], v_first, first_s - self.start_s, first_s - self.start_s);
        if t < first_s {
            return ramp([0.0; 3], v_first, first_s - self.start_s, t - self.start_s);
        }
        let last = [0, 1, 2].map(|i| self.xyz_mm[n - 1][i] + lead_in[i]);
        if t >= last_s {
            let (p, v) = ramp(v_last, [0.0; 3], self.ramp_s(v_last), t - last_s);
            return ([0, 1, 2].map(|i| last[i] + p[i]), v);
        }
        let tau = t - first_s + self.t_s[0];
        let k = self.t_s.partition_point(|&x| x <= tau) - 1;
        let h = self.t_s[k + 1] - self.t_s[k];
        let u = (tau - self.t_s[k]) / h;
        let (h00, h10, h01, h11) = (2.0 * u.powi(3) - 3.0 * u * u + 1.0, u.powi(3) - 2.0 * u * u + u, -2.0 * u.powi(3) + 3.0 * u * u, u.powi(3) - u * u);
        let (d00, d10, d01, d11) = (6.0 * u * u - 6.0 * u, 3.0 * u * u - 4.0 * u + 1.0, -6.0 * u * u + 6.0 * u, 3.0 * u * u - 2.0 * u);
        let (p0, p1, m0, m1) = (self.xyz_mm[k], self.xyz_mm[k + 1], self.slope_mm_s[k], self.slope_mm_s[k + 1]);
        let p = [0, 1, 2].map(|i| lead_in[i] + h00 * p0[i] + h10 * h * m0[i] + h01 * p1[i] + h11 * h * m1[i]);
        let v = [0, 1, 2].map(|i| (d00 * p0[i] + d10 * h * m0[i] + d01 * p1[i] + d11 * h * m1[i]) / h);
        (p, v)
    }
}

/// The stage's motion: legs (or a sine) along one direction from the start
/// position, or a recorded trace.
#[derive(Debug, Clone, PartialEq)]
pub struct StageMotion {
    pub direction: [f64; 3],
    pub legs: Vec<Leg>,
    pub sine: Option<Sine>,
    pub trace: Option<Trace>,
}

impl StageMotion {
    pub fn from_config(m: &Motion) -> Result<StageMotion, MotionError> {
        let direction = m.direction.unit().ok_or_else(|| MotionError::BadDirection(format!("{:?}", m.direction)))?;
        for (what, value) in [("motion.range_mm", m.range_mm), ("motion.accel_mm_s2", m.accel_mm_s2)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(MotionError::NotPositive { what, value });
            }
        }
        let speeds: Vec<f64> = match m.profile {
            MotionProfile::Csv => {
                let trace = Trace::read(&m.csv, m.start_delay_s, m.accel_mm_s2.min(m.max_accel_mm_s2))?;
                let motion = StageMotion { direction, legs: Vec::new(), sine: None, trace: Some(trace) };
                motion.check_limits(m)?;
                return Ok(motion);
            }
            MotionProfile::Sine => {
                for (what, value) in [("motion.amplitude_mm", m.amplitude_mm), ("motion.period_s", m.period_s)] {
                    if !(value.is_finite() && value > 0.0) {
                        return Err(MotionError::NotPositive { what, value });
                    }
                }
                let sine = Sine { start_s: m.start_delay_s, amplitude_mm: m.amplitude_mm, period_s: m.period_s, cycles: m.cycles };
                return Ok(StageMotion { direction, legs: Vec::new(), sine: Some(sine), trace: None });
            }
            MotionProfile::None => Vec::new(),
            MotionProfile::Constant => {
                if !(m.speed_mm_s.is_finite() && m.speed_mm_s > 0.0) {
                    return Err(MotionError::NotPositive { what: "motion.speed_mm_s", value: m.speed_mm_s });
                }
                vec![m.speed_mm_s; m.round_trips as usize]
            }
            // The paper's protocol: five round trips, one at each speed.
            MotionProfile::Steps => vec![1.0, 2.0, 3.0, 4.0, 5.0],
            // Round trips whose speed varies between 4 and 2 mm/s.
            MotionProfile::Mix => (0..m.round_trips.max(1)).map(|k| if k % 2 == 0 { 4.0 } else { 2.0 }).collect(),
        };
        let mut legs = Vec::new();
        let mut t = m.start_delay_s;
        for v in speeds {
            for distance_mm in [m.range_mm, -m.range_mm] {
                let leg = Leg { start_s: t, distance_mm, cruise_mm_s: v, accel_mm_s2: m.accel_mm_s2 };
                t += leg.duration_s();
                legs.push(leg);
            }
        }
        Ok(StageMotion { direction, legs, sine: None, trace: None })
    }

    /// Refuses a trace faster or harder than the stage (sampled every ms
    /// over the rows it plays; its ramps in and out are within the limits
    /// by construction).
    fn check_limits(&self, m: &Motion) -> Result<(), MotionError> {
        let path = m.csv.clone();
        let Some(trace) = &self.trace else { return Ok(()) };
        let (first_s, last_s) = trace.played_s();
        let dt = 1e-3;
        let (mut t, mut last_v) = (first_s, self.velocity(first_s).0);
        while t <= last_s {
            let v = self.velocity(t).0;
            let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if speed > m.max_speed_mm_s {
                return Err(MotionError::OverLimit { path, found: speed, unit: "mm/s", t_s: t, limit: m.max_speed_mm_s, key: "motion.max_speed_mm_s" });
            }
            let a = (0..3).map(|i| ((v[i] - last_v[i]) / dt).powi(2)).sum::<f64>().sqrt();
            if a > m.max_accel_mm_s2 {
                return Err(MotionError::OverLimit { path, found: a, unit: "mm/s^2", t_s: t, limit: m.max_accel_mm_s2, key: "motion.max_accel_mm_s2" });
            }
            last_v = v;
            t += dt;
        }
        Ok(())
    }

    /// How far the stage takes the phantom from its start along each world
    /// axis, mm (sampled every 10 ms; a sine that runs until the end of the
    /// acquisition, over one period).
    pub fn reach_mm(&self) -> [f64; 3] {
        let end = if self.end_s().is_finite() { self.end_s() } else { self.sine.map_or(0.0, |s| s.start_s + s.period_s) };
        let (mut t, mut reach) = (0.0, [0.0f64; 3]);
        while t <= end + 0.01 {
            let d = self.displacement(t).0;
            for a in 0..3 {
                reach[a] = reach[a].max(d[a].abs());
            }
            t += 0.01;
        }
        reach
    }

    /// Peak speed (mm/s) and acceleration (mm/s^2) of the profile, sampled
    /// every ms: what the arm must be able to follow.
    pub fn peaks(&self) -> (f64, f64) {
        let dt = 1e-3;
        let (mut t, mut last_v, mut peak_v, mut peak_a) = (0.0, [0.0; 3], 0.0f64, 0.0f64);
        let end = if self.end_s().is_finite() { self.end_s() } else { self.sine.map_or(0.0, |s| s.start_s + s.period_s) };
        while t <= end + dt {
            let v = self.velocity(t).0;
            peak_v = peak_v.max((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt());
            peak_a = peak_a.max((0..3).map(|i| ((v[i] - last_v[i]) / dt).powi(2)).sum::<f64>().sqrt());
            last_v = v;
            t += dt;
        }
        (peak_v, peak_a)
    }

    /// Signed travel along the direction and its rate at `t_s`.
    fn travel(&self, t_s: f64) -> (f64, f64) {
        if let Some(w) = &self.sine {
            let tau = (t_s.min(w.end_s()) - w.start_s).max(0.0);
            let omega = 2.0 * std::f64::consts::PI / w.period_s;
            let moving = t_s > w.start_s && t_s < w.end_s();
            return (w.amplitude_mm * (1.0 - (omega * tau).cos()), if moving { w.amplitude_mm * omega * (omega * tau).sin() } else { 0.0 });
        }
        let mut s = 0.0;
        for leg in &self.legs {
            if t_s < leg.start_s {
                break;
            }
            let (d, v) = leg.state(t_s - leg.start_s);
            let sign = leg.distance_mm.signum();
            if t_s < leg.start_s + leg.duration_s() {
                return (s + sign * d, sign * v);
            }
            s += leg.distance_mm;
        }
        (s, 0.0)
    }

    /// Stage displacement from its start, world frame.
    pub fn displacement(&self, t_s: f64) -> WorldMm {
        if let Some(trace) = &self.trace {
            return WorldMm(trace.state(t_s).0);
        }
        WorldMm(self.direction) * self.travel(t_s).0
    }

    /// Stage velocity, world frame, mm/s.
    pub fn velocity(&self, t_s: f64) -> WorldMm {
        if let Some(trace) = &self.trace {
            return WorldMm(trace.state(t_s).1);
        }
        WorldMm(self.direction) * self.travel(t_s).1
    }

    /// The cruise speed of the leg under way at `t_s` (the speed level the
    /// paper reports residuals by), or `None` at rest. A sine has none.
    pub fn cruise_mm_s(&self, t_s: f64) -> Option<f64> {
        self.legs.iter().find(|l| t_s > l.start_s && t_s < l.start_s + l.duration_s()).map(|l| l.cruise_mm_s)
    }

    /// Whether the stage is between the start and the end of a leg.
    pub fn is_moving(&self, t_s: f64) -> bool {
        if let Some(trace) = &self.trace {
            return t_s > trace.start_s && t_s < trace.end_s();
        }
        if let Some(w) = &self.sine {
            return t_s > w.start_s && t_s < w.end_s();
        }
        self.legs.iter().any(|l| t_s > l.start_s && t_s < l.start_s + l.duration_s())
    }

    /// When the last leg ends (the start delay if there is none).
    pub fn end_s(&self) -> f64 {
        if let Some(trace) = &self.trace {
            return trace.end_s();
        }
        if let Some(w) = &self.sine {
            return w.end_s();
        }
        self.legs.last().map_or(0.0, |l| l.start_s + l.duration_s())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Direction;

    fn constant(speed: f64) -> Motion {
        Motion { speed_mm_s: speed, ..Motion::default() }
    }

    #[test]
    fn round_trip_returns_home_and_peaks_at_range() {
        let s = StageMotion::from_config(&constant(5.0)).unwrap();
        assert_eq!(s.legs.len(), 2);
        // 20 mm at 5 mm/s with 3 mm/s^2 ramps: 20/5 + 5/3 s a leg.
        let leg_s = 4.0 + 5.0 / 3.0;
        assert!((s.legs[0].duration_s() - leg_s).abs() < 1e-9);
        assert!((s.displacement(1.0 + leg_s).0[0] - 20.0).abs() < 1e-9);
        assert!(s.displacement(1.0 + 2.0 * leg_s + 0.1).norm() < 1e-9);
        assert!(!s.is_moving(0.5) && s.is_moving(1.5) && !s.is_moving(s.end_s() + 0.1));
        assert!((s.velocity(1.0 + leg_s / 2.0).0[0] - 5.0).abs() < 1e-9);
    }

    #[test]
    fn ramps_respect_the_acceleration_and_velocity_is_continuous() {
        let s = StageMotion::from_config(&Motion { profile: wire::config::MotionProfile::Steps, ..Motion::default() }).unwrap();
        assert_eq!(s.legs.len(), 10);
        let dt = 1e-3;
        let mut t = 0.0;
        let mut last_v = 0.0;
        while t < s.end_s() + 1.0 {
            let v = s.velocity(t).0[0];
            assert!(((v - last_v) / dt).abs() <= 3.0 + 1e-6, "accel at t={t}");
            assert!(v.abs() <= 5.0 + 1e-9);
            // Position is the integral of velocity.
            let p0 = s.displacement(t).0[0];
            let p1 = s.displacement(t + dt).0[0];
            assert!((p1 - p0 - 0.5 * (v + s.velocity(t + dt).0[0]) * dt).abs() < 1e-6);
            last_v = v;
            t += dt;
        }
    }

    #[test]
    fn short_legs_are_triangular_and_directions_apply() {
        let m = Motion { range_mm: 1.0, speed_mm_s: 5.0, direction: Direction::Vector([0.0, 3.0, 4.0]), ..Motion::default() };
        let s = StageMotion::from_config(&m).unwrap();
        // Triangular: t = 2 sqrt(d / a).
        assert!((s.legs[0].duration_s() - 2.0 * (1.0f64 / 3.0).sqrt()).abs() < 1e-9);
        let p = s.displacement(1.0 + s.legs[0].duration_s());
        assert!((p.0[1] - 0.6).abs() < 1e-9 && (p.0[2] - 0.8).abs() < 1e-9);
    }

    #[test]
    fn a_sine_starts_at_rest_and_peaks_at_amplitude_omega() {
        let m = Motion { profile: wire::config::MotionProfile::Sine, amplitude_mm: 10.0, period_s: 4.0, cycles: 2, ..Motion::default() };
        let s = StageMotion::from_config(&m).unwrap();
        assert_eq!(s.displacement(1.0).norm(), 0.0);
        assert!(s.velocity(1.0 + 1e-6).norm() < 1e-3);
        // A quarter period in: at the amplitude, at full speed.
        assert!((s.displacement(2.0).0[0] - 10.0).abs() < 1e-9);
        assert!((s.velocity(2.0).0[0] - 10.0 * std::f64::consts::PI / 2.0).abs() < 1e-9);
        assert!((s.displacement(3.0).0[0] - 20.0).abs() < 1e-9);
        assert!(s.is_moving(8.9) && !s.is_moving(9.1) && s.displacement(9.5).norm() < 1e-9);
    }

    #[test]
    fn mix_alternates_4_and_2_mm_s_and_legs_report_their_speed() {
        let s = StageMotion::from_config(&Motion { profile: wire::config::MotionProfile::Mix, round_trips: 3, ..Motion::default() }).unwrap();
        let speeds: Vec<f64> = s.legs.iter().map(|l| l.cruise_mm_s).collect();
        assert_eq!(speeds, [4.0, 4.0, 2.0, 2.0, 4.0, 4.0]);
        assert_eq!(s.cruise_mm_s(0.5), None);
        assert_eq!(s.cruise_mm_s(s.legs[2].start_s + 1.0), Some(2.0));
    }

    #[test]
    fn a_csv_trace_is_interpolated_smoothly_and_one_too_fast_is_refused() {
        let dir = std::env::temp_dir().join(format!("tandem-motion-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("breath.csv");
        // A breathing-like trace sampled at 10 Hz, starting off zero.
        let mut text = String::from("t_s,x_mm,y_mm,z_mm\n");
        for k in 0..=80 {
            let t = k as f64 * 0.1;
            text += &format!("{t},{},{},0.5\n", 3.0 + 5.0 * (1.0 - (std::f64::consts::PI * t / 2.0).cos()), 0.0);
        }
        std::fs::write(&path, &text).unwrap();
        let m = Motion { profile: wire::config::MotionProfile::Csv, csv: path.display().to_string(), ..Motion::default() };
        let s = StageMotion::from_config(&m).unwrap();
        // At rest until the start delay, then a ramp up to the first rows'
        // speed (0.62 mm/s at 3 mm/s^2), then the trace relative to its
        // first row, shifted by that ramp.
        let (first_s, last_s) = s.trace.as_ref().unwrap().played_s();
        let (v_first, lead_in_s) = (5.0 * (1.0 - (std::f64::consts::PI * 0.05).cos()) / 0.1, first_s - 1.0);
        assert!((lead_in_s - v_first / 3.0).abs() < 1e-9, "{lead_in_s}");
        assert!((last_s - first_s - 8.0).abs() < 1e-9);
        let lead_in_mm = s.displacement(first_s).0[0];
        assert!(s.displacement(1.0).norm() < 1e-12 && s.displacement(0.5).norm() < 1e-12);
        assert!((lead_in_mm - 0.5 * v_first * lead_in_s).abs() < 1e-9, "{lead_in_mm}");
        assert!((s.displacement(first_s + 2.0).0[0] - lead_in_mm - 10.0).abs() < 0.01, "{:?}", s.displacement(first_s + 2.0));
        assert!((s.displacement(first_s + 1.05).0[0] - lead_in_mm - 5.0 * (1.0 - (std::f64::consts::PI * 1.05 / 2.0).cos())).abs() < 0.01);
        assert!(s.is_moving(2.0) && !s.is_moving(9.5));
        let (v, _) = s.peaks();
        assert!((v - 5.0 * std::f64::consts::PI / 2.0).abs() < 0.1, "{v}");
        // Speed in the trace, 3x: over the 30 mm/s stage.
        let fast = dir.join("fast.csv");
        std::fs::write(&fast, "t_s,x_mm,y_mm,z_mm\n0,0,0,0\n0.5,20,0,0\n1,0,0,0\n").unwrap();
        let e = StageMotion::from_config(&Motion { csv: fast.display().to_string(), ..m.clone() }).unwrap_err().to_string();
        assert!(e.contains("motion.max_speed_mm_s") || e.contains("motion.max_accel_mm_s2"), "{e}");
        std::fs::write(&fast, "t_s,x_mm\n0,1\n").unwrap();
        let e = StageMotion::from_config(&Motion { csv: fast.display().to_string(), ..m }).unwrap_err().to_string();
        assert!(e.contains("no column \"y_mm\""), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_trace_that_ends_in_motion_brakes_within_the_limits_and_holds() {
        let dir = std::env::temp_dir().join(format!("tandem-motion-end-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cut.csv");
        // A trace cut mid-motion: it starts and ends moving at 3 mm/s along
        // (1, 2, 2) / 3, sampled at 20 Hz.
        let mut text = String::from("t_s,x_mm,y_mm,z_mm\n");
        for k in 0..=100 {
            let t = k as f64 * 0.05;
            let s = 3.0 * t;
            text += &format!("{t},{},{},{}\n", s / 3.0, 2.0 * s / 3.0, 2.0 * s / 3.0);
        }
        std::fs::write(&path, &text).unwrap();
        let m = Motion { profile: wire::config::MotionProfile::Csv, csv: path.display().to_string(), accel_mm_s2: 20.0, ..Motion::default() };
        let s = StageMotion::from_config(&m).expect("a trace ending at 3 mm/s is within a 100 mm/s^2 stage");
        let (first_s, last_s) = s.trace.as_ref().unwrap().played_s();
        // Ramps of 3 / 20 s at each end; the trace's own speed in between.
        assert!((first_s - 1.15).abs() < 1e-9 && (s.end_s() - last_s - 0.15).abs() < 1e-9, "{first_s} {last_s} {}", s.end_s());
        assert!((s.velocity(first_s + 2.5).norm() - 3.0).abs() < 1e-6);
        assert!((s.velocity(last_s).norm() - 3.0).abs() < 1e-6, "{:?}", s.velocity(last_s));
        let (peak_v, peak_a) = s.peaks();
        assert!((peak_v - 3.0).abs() < 1e-3 && peak_a <= 20.0 + 1e-6, "{peak_v} {peak_a}");
        // At rest after braking: 15 mm of trace, 0.225 mm of each ramp.
        let rest = s.displacement(s.end_s() + 1.0);
        assert!(s.velocity(s.end_s() + 0.01).norm() == 0.0 && !s.is_moving(s.end_s() + 0.01));
        assert!((rest.norm() - 15.45).abs() < 1e-6 && (rest - s.displacement(s.end_s() + 5.0)).norm() < 1e-12, "{rest:?}");
        // The trace itself is still judged: the same cut at 40 mm/s is over
        // the stage's 30 mm/s, wherever its ramps are.
        let fast = dir.join("fast.csv");
        std::fs::write(&fast, "t_s,x_mm,y_mm,z_mm\n0,0,0,0\n1,40,0,0\n2,80,0,0\n").unwrap();
        let e = StageMotion::from_config(&Motion { csv: fast.display().to_string(), ..m }).unwrap_err().to_string();
        assert!(e.contains("motion.max_speed_mm_s"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
