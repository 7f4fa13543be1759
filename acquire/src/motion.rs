//! Translation-stage motion: the phantom's displacement as a function of time.
//!
//! A profile is a list of straight legs, each a trapezoidal (or, when too
//! short to cruise, triangular) velocity ramp at the profile's acceleration.
//! The displacement is exact at any time, so the simulator's truth has no
//! integration error.

use wire::WorldMm;
use wire::config::Motion;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MotionError {
    #[error("unknown profile {0:?}: use \"constant\", \"steps\", \"mix\", \"sine\" or \"none\"")]
    UnknownProfile(String),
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

/// The stage's motion: legs (or a sine) along one direction from the start
/// position.
#[derive(Debug, Clone, PartialEq)]
pub struct StageMotion {
    pub direction: [f64; 3],
    pub legs: Vec<Leg>,
    pub sine: Option<Sine>,
}

impl StageMotion {
    pub fn from_config(m: &Motion) -> Result<StageMotion, MotionError> {
        let direction = m.direction.unit().ok_or_else(|| MotionError::BadDirection(format!("{:?}", m.direction)))?;
        for (what, value) in [("motion.range_mm", m.range_mm), ("motion.accel_mm_s2", m.accel_mm_s2)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(MotionError::NotPositive { what, value });
            }
        }
        if m.profile == "sine" {
            for (what, value) in [("motion.amplitude_mm", m.amplitude_mm), ("motion.period_s", m.period_s)] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(MotionError::NotPositive { what, value });
                }
            }
            let sine = Sine { start_s: m.start_delay_s, amplitude_mm: m.amplitude_mm, period_s: m.period_s, cycles: m.cycles };
            return Ok(StageMotion { direction, legs: Vec::new(), sine: Some(sine) });
        }
        let speeds: Vec<f64> = match m.profile.as_str() {
            "none" => Vec::new(),
            "constant" => {
                if !(m.speed_mm_s.is_finite() && m.speed_mm_s > 0.0) {
                    return Err(MotionError::NotPositive { what: "motion.speed_mm_s", value: m.speed_mm_s });
                }
                vec![m.speed_mm_s; m.round_trips as usize]
            }
            // The paper's protocol: five round trips, one at each speed.
            "steps" => vec![1.0, 2.0, 3.0, 4.0, 5.0],
            // Round trips whose speed varies between 4 and 2 mm/s.
            "mix" => (0..m.round_trips.max(1)).map(|k| if k % 2 == 0 { 4.0 } else { 2.0 }).collect(),
            other => return Err(MotionError::UnknownProfile(other.into())),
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
        Ok(StageMotion { direction, legs, sine: None })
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
        WorldMm(self.direction) * self.travel(t_s).0
    }

    /// Stage velocity, world frame, mm/s.
    pub fn velocity(&self, t_s: f64) -> WorldMm {
        WorldMm(self.direction) * self.travel(t_s).1
    }

    /// The cruise speed of the leg under way at `t_s` (the speed level the
    /// paper reports residuals by), or `None` at rest. A sine has none.
    pub fn cruise_mm_s(&self, t_s: f64) -> Option<f64> {
        self.legs.iter().find(|l| t_s > l.start_s && t_s < l.start_s + l.duration_s()).map(|l| l.cruise_mm_s)
    }

    /// Whether the stage is between the start and the end of a leg.
    pub fn is_moving(&self, t_s: f64) -> bool {
        if let Some(w) = &self.sine {
            return t_s > w.start_s && t_s < w.end_s();
        }
        self.legs.iter().any(|l| t_s > l.start_s && t_s < l.start_s + l.duration_s())
    }

    /// When the last leg ends (the start delay if there is none).
    pub fn end_s(&self) -> f64 {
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
        let s = StageMotion::from_config(&Motion { profile: "steps".into(), ..Motion::default() }).unwrap();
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
        let m = Motion { profile: "sine".into(), amplitude_mm: 10.0, period_s: 4.0, cycles: 2, ..Motion::default() };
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
        let s = StageMotion::from_config(&Motion { profile: "mix".into(), round_trips: 3, ..Motion::default() }).unwrap();
        let speeds: Vec<f64> = s.legs.iter().map(|l| l.cruise_mm_s).collect();
        assert_eq!(speeds, [4.0, 4.0, 2.0, 2.0, 4.0, 4.0]);
        assert_eq!(s.cruise_mm_s(0.5), None);
        assert_eq!(s.cruise_mm_s(s.legs[2].start_s + 1.0), Some(2.0));
    }

    #[test]
    fn bad_profiles_are_refused() {
        let m = Motion { profile: "zigzag".into(), ..Motion::default() };
        assert_eq!(StageMotion::from_config(&m), Err(MotionError::UnknownProfile("zigzag".into())));
    }
}
