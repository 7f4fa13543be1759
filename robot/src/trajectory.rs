//! Online trajectory generation in Cartesian space: how the simulated arm
//! moves its tool point toward a target that may change every servo tick.
//!
//! Each tick re-plans from the current state. The speed wanted along the
//! error vector is the largest from which a stop at the maximum deceleration
//! still ends on the target (a stopping-distance law, written for the
//! discrete tick so that it never overshoots); velocity across the error is
//! braked. The velocity then changes by at most `a_max * dt` per tick (so it
//! is continuous and |a| <= a_max) and its length never exceeds `v_max`.
//! Within a tick the acceleration is constant, so positions are integrated
//! exactly. When the target is within what one tick can resolve, the state
//! snaps onto it and stops.
//!
//! From rest this gives the textbook profiles: triangular below
//! `v_max^2 / a_max` (t = 2 sqrt(d / a)), trapezoidal above
//! (t = d / v + v / a); see [`MotionLimits::point_to_point_time_s`].

use wire::WorldMm;

/// Cartesian limits of the tool point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionLimits {
    pub max_speed_mm_s: f64,
    pub max_accel_mm_s2: f64,
}

impl MotionLimits {
    /// Both limits finite and positive.
    pub fn is_valid(&self) -> bool {
        self.max_speed_mm_s.is_finite() && self.max_speed_mm_s > 0.0 && self.max_accel_mm_s2.is_finite() && self.max_accel_mm_s2 > 0.0
    }

    /// The time-optimal rest-to-rest time over `distance_mm` (continuous
    /// time): triangular when the top speed is not reached, else trapezoidal.
    pub fn point_to_point_time_s(&self, distance_mm: f64) -> f64 {
        let (v, a) = (self.max_speed_mm_s, self.max_accel_mm_s2);
        if distance_mm <= v * v / a { 2.0 * (distance_mm / a).sqrt() } else { distance_mm / v + v / a }
    }
}

/// The tool point's motion state in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory {
    position: WorldMm,
    velocity: WorldMm,
    limits: MotionLimits,
}

/// `v` shortened to at most `max` long.
fn limit_length(v: WorldMm, max: f64) -> WorldMm {
    let n = v.norm();
    if n > max && n > 0.0 { v * (max / n) } else { v }
}

impl Trajectory {
    pub fn at_rest(position: WorldMm, limits: MotionLimits) -> Trajectory {
        Trajectory { position, velocity: WorldMm::ZERO, limits }
    }

    pub fn position(&self) -> WorldMm {
        self.position
    }

    pub fn velocity(&self) -> WorldMm {
        self.velocity
    }

    pub fn speed_mm_s(&self) -> f64 {
        self.velocity.norm()
    }

    pub fn limits(&self) -> MotionLimits {
        self.limits
    }

    /// New limits. If the arm is faster than the new top speed, the following
    /// ticks slow it down at the (new) maximum deceleration.
    pub fn set_limits(&mut self, limits: MotionLimits) {
        self.limits = limits;
    }

    pub fn is_at_rest(&self) -> bool {
        self.velocity == WorldMm::ZERO
    }

    /// Velocity to zero at once: the brakes of a powered-off arm.
    pub fn halt(&mut self) {
        self.velocity = WorldMm::ZERO;
    }

    /// One tick of `dt_s` toward `target`. Returns true when the state is at
    /// rest on the target.
    pub fn step(&mut self, dt_s: f64, target: WorldMm) -> bool {
        let (v_max, a) = (self.limits.max_speed_mm_s, self.limits.max_accel_mm_s2);
        let dv_max = a * dt_s;
        let v = self.velocity;
        let error = target - self.position;
        let d = error.norm();
        // Within what one tick can resolve: stopping takes at most dv_max and
        // the position moves by less than half a tick at full acceleration.
        if d <= 0.5 * a * dt_s * dt_s && v.norm() <= dv_max {
            self.position = target;
            self.velocity = WorldMm::ZERO;
            return true;
        }
        let mut v_new = if d == 0.0 {
            // On the target but too fast to stop this tick: brake.
            v - limit_length(v, dv_max)
        } else {
            let u = error * (1.0 / d);
            let s = v.dot(u);
            let v_across = v - u * s;
            // End-of-tick speed along u from which braking at `a` still stops
            // on the target: this tick covers (s + s_new) dt / 2, braking
            // afterwards s_new^2 / (2 a). Solve for s_new.
            let disc = 0.25 * dv_max * dv_max + 2.0 * a * d - a * s * dt_s;
            let s_stop = if disc > 0.0 { disc.sqrt() - 0.5 * dv_max } else { f64::NEG_INFINITY };
            let want_along = s_stop.min(v_max) - s;
            let (along, across) = if want_along < 0.0 {
                // Braking along the error is what prevents overshoot: it gets
                // the acceleration budget first.
                let along = want_along.max(-dv_max);
                let left = (dv_max * dv_max - along * along).max(0.0).sqrt();
                (along, limit_length(v_across * -1.0, left))
            } else {
                // Speeding up can wait: straighten the path first.
                let across = limit_length(v_across * -1.0, dv_max);
                let left = (dv_max * dv_max - across.dot(across)).max(0.0).sqrt();
                (want_along.min(left), across)
            };
            v + u * along + across
        };
        let speed_new = v_new.norm();
        if speed_new > v_max {
            let speed = v.norm();
            v_new = if speed <= v_max {
                // Projection onto the ball |v| <= v_max never moves v_new
                // further from v (v is inside), so |dv| stays <= dv_max.
                v_new * (v_max / speed_new)
            } else {
                // Above a lowered limit: slow down along the current velocity.
                v * ((speed - dv_max).max(v_max) / speed)
            };
        }
        self.position = self.position + (v + v_new) * (0.5 * dt_s);
        self.velocity = v_new;
        false
    }

    /// One tick of a controlled stop at the maximum deceleration along the
    /// current velocity. Returns true once at rest.
    pub fn brake(&mut self, dt_s: f64) -> bool {
        self.brake_at(dt_s, self.limits.max_accel_mm_s2)
    }

    /// Holds the position inside the box `[min, max]`: a coordinate past a
    /// face is put back on it and its outward velocity dropped, as a
    /// controller's Cartesian limit saturates the servo. Returns whether it
    /// had to.
    pub fn clamp_into(&mut self, min: WorldMm, max: WorldMm) -> bool {
        let mut clamped = false;
        for a in 0..3 {
            let p = self.position.0[a];
            if p < min.0[a] || p > max.0[a] {
                self.position.0[a] = p.clamp(min.0[a], max.0[a]);
                self.velocity.0[a] = 0.0;
                clamped = true;
            }
        }
        clamped
    }

    /// [`Trajectory::brake`] at a given deceleration (an emergency stop uses
    /// the controller's built-in limit, not a lowered one).
    pub fn brake_at(&mut self, dt_s: f64, decel_mm_s2: f64) -> bool {
        let v = self.velocity;
        let v_new = v - limit_length(v, decel_mm_s2 * dt_s);
        self.position = self.position + (v + v_new) * (0.5 * dt_s);
        self.velocity = v_new;
        v_new == WorldMm::ZERO
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) use wire::rng::SplitMix64 as Rng;

    /// A random direction (uniform on the sphere).
    pub(crate) fn unit(rng: &mut Rng) -> WorldMm {
        loop {
            let v = WorldMm([rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)]);
            let n = v.norm();
            if n > 0.1 && n <= 1.0 {
                return v * (1.0 / n);
            }
        }
    }

    const LIMITS: MotionLimits = MotionLimits { max_speed_mm_s: 50.0, max_accel_mm_s2: 250.0 };
    const DT: f64 = 1e-3;
    /// Relative float tolerance on the limits.
    const TOL: f64 = 1e-9;

    /// Steps with `target(t)` for `n` ticks, asserting the limits every tick.
    /// Returns the states after each tick.
    fn run_checked(tr: &mut Trajectory, dt: f64, n: usize, mut target: impl FnMut(f64) -> WorldMm) -> Vec<(WorldMm, WorldMm, bool)> {
        let l = tr.limits();
        let mut out = Vec::with_capacity(n);
        for k in 0..n {
            let v0 = tr.velocity();
            let arrived = tr.step(dt, target((k + 1) as f64 * dt));
            let dv = (tr.velocity() - v0).norm();
            assert!(tr.speed_mm_s() <= l.max_speed_mm_s * (1.0 + TOL), "tick {k}: speed {}", tr.speed_mm_s());
            assert!(dv / dt <= l.max_accel_mm_s2 * (1.0 + TOL), "tick {k}: accel {}", dv / dt);
            assert!(tr.position().is_finite());
            out.push((tr.position(), tr.velocity(), arrived));
        }
        out
    }

    /// A point-to-point move from rest: limits, no overshoot, arrival time.
    /// Returns the arrival time.
    fn point_to_point(limits: MotionLimits, dt: f64, start: WorldMm, target: WorldMm) -> f64 {
        let mut tr = Trajectory::at_rest(start, limits);
        let d = (target - start).norm();
        let u = (target - start) * (1.0 / d);
        let expected = limits.point_to_point_time_s(d);
        let n = ((expected * 1.5 + 0.05) / dt) as usize;
        let states = run_checked(&mut tr, dt, n, |_| target);
        let mut arrival = None;
        for (k, (p, _, arrived)) in states.iter().enumerate() {
            let along = (*p - start).dot(u);
            let off_line = ((*p - start) - u * along).norm();
            assert!(along <= d + 1e-9, "overshoot at tick {k}: {} past {d}", along - d);
            assert!(off_line <= 1e-9 * (1.0 + d), "left the line by {off_line}");
            if *arrived && arrival.is_none() {
                arrival = Some((k + 1) as f64 * dt);
            }
            if arrival.is_some() {
                assert_eq!(*p, target, "moved after arriving");
            }
        }
        arrival.unwrap_or_else(|| panic!("no arrival over {d} mm within {} s", n as f64 * dt))
    }

    #[test]
    fn analytic_times_match_the_note() {
        assert!((LIMITS.point_to_point_time_s(0.1) - 0.040).abs() < 1e-12);
        assert!((LIMITS.point_to_point_time_s(10.0) - 0.4).abs() < 1e-12);
        assert!((LIMITS.point_to_point_time_s(20.0) - 0.6).abs() < 1e-12);
    }

    #[test]
    fn point_to_point_moves_arrive_on_the_analytic_time() {
        let o = WorldMm([1.0, -2.0, 3.0]);
        for (d, dir) in [(0.05, [1.0, 0.0, 0.0]), (0.1, [0.0, 1.0, 0.0]), (2.0, [0.0, 0.0, -1.0]), (10.0, [0.6, 0.8, 0.0]), (30.0, [0.0, -0.6, 0.8])] {
            let t = point_to_point(LIMITS, DT, o, o + WorldMm(dir) * d);
            let expected = LIMITS.point_to_point_time_s(d);
            assert!((t - expected).abs() <= 3.0 * DT + 0.01 * expected, "{d} mm: {t} s, expected {expected} s");
        }
    }

    #[test]
    fn seeded_random_point_to_point_moves_respect_limits_and_time() {
        let mut rng = Rng::new(7);
        for _ in 0..60 {
            let limits = MotionLimits { max_speed_mm_s: rng.range(5.0, 100.0), max_accel_mm_s2: rng.range(50.0, 1000.0) };
            let dt = [1e-3, 2e-3, 5e-4][(rng.uniform() * 3.0) as usize % 3];
            let d = 10f64.powf(rng.range(-2.0, 1.6));
            let start = WorldMm([rng.range(-50.0, 50.0), rng.range(-50.0, 50.0), rng.range(-5.0, 5.0)]);
            let target = start + unit(&mut rng) * d;
            let t = point_to_point(limits, dt, start, target);
            let expected = limits.point_to_point_time_s(d);
            assert!((t - expected).abs() <= 3.0 * dt + 0.01 * expected, "{d} mm at {limits:?}: {t} s vs {expected} s");
        }
    }

    #[test]
    fn targets_changing_mid_move_respect_limits_and_settle() {
        let mut rng = Rng::new(11);
        for _ in 0..20 {
            let mut tr = Trajectory::at_rest(WorldMm::ZERO, LIMITS);
            // A new random target every 20 to 200 ms, the arm never at rest.
            let mut targets = Vec::new();
            for _ in 0..8 {
                targets.push((rng.range(0.02, 0.2), unit(&mut rng) * rng.range(0.0, 20.0)));
            }
            let mut t_switch = 0.0;
            for (hold_s, target) in &targets {
                let n = (hold_s / DT) as usize;
                run_checked(&mut tr, DT, n, |_| *target);
                t_switch += hold_s;
            }
            let last = targets.last().unwrap().1;
            // From any state within the limits, rest on the last target comes
            // within a braking time plus the move time.
            let bound = LIMITS.max_speed_mm_s / LIMITS.max_accel_mm_s2 + LIMITS.point_to_point_time_s(45.0);
            let states = run_checked(&mut tr, DT, (bound / DT) as usize, |_| last);
            assert!(states.last().unwrap().2, "not settled {bound} s after {t_switch} s");
        }
    }

    #[test]
    fn moving_targets_are_followed_within_limits() {
        let w = 2.0 * std::f64::consts::PI / 4.0;
        // name, target(t), peak target speed (mm/s)
        type Profile = (&'static str, Box<dyn Fn(f64) -> WorldMm>, f64);
        let profiles: Vec<Profile> = vec![
            ("ramp 5 mm/s", Box::new(|t| WorldMm([5.0 * t, 0.0, 0.0])), 5.0),
            ("diagonal ramp 20 mm/s", Box::new(|t| WorldMm([12.0 * t, -16.0 * t, 0.0])), 20.0),
            ("sinusoid 10 mm, 4 s", Box::new(move |t| WorldMm([0.0, 10.0 * (w * t).sin(), 2.0 * (w * t).cos()])), 10.2 * w),
            ("circle 5 mm, 4 s", Box::new(move |t| WorldMm([5.0 * (w * t).cos(), 5.0 * (w * t).sin(), 0.0])), 5.0 * w),
        ];
        for (name, target, v_peak) in profiles {
            let mut tr = Trajectory::at_rest(target(0.0), LIMITS);
            let states = run_checked(&mut tr, DT, 4000, &target);
            let worst = states.iter().enumerate().skip(1000).map(|(k, (p, _, _))| (*p - target((k + 1) as f64 * DT)).norm()).fold(0.0, f64::max);
            // The stopping-distance law lags a target moving at v by about
            // v^2 / (2 a) + v dt: the distance it needs to stop.
            let lag = v_peak * v_peak / (2.0 * LIMITS.max_accel_mm_s2) + v_peak * DT;
            assert!(worst <= 1.1 * lag + 0.005, "{name}: error up to {worst} mm, lag bound {lag} mm");
        }
    }

    #[test]
    fn steps_every_half_second_settle_before_the_next() {
        // 3 mm steps take 2 sqrt(3 / 250) = 0.22 s: each is settled exactly
        // on its target before the next one.
        let step = |t: f64| WorldMm([if ((t * 2.0) as u64).is_multiple_of(2) { 0.0 } else { 3.0 }, 0.0, 0.0]);
        let mut tr = Trajectory::at_rest(WorldMm::ZERO, LIMITS);
        let states = run_checked(&mut tr, DT, 3000, step);
        for k in [499, 999, 1499, 1999, 2499] {
            assert_eq!(states[k - 1].0, step(k as f64 * DT), "tick {k}");
            assert!(states[k - 1].2);
        }
    }

    #[test]
    fn a_target_moving_faster_than_the_arm_is_chased_at_top_speed() {
        let mut tr = Trajectory::at_rest(WorldMm::ZERO, LIMITS);
        let states = run_checked(&mut tr, DT, 1500, |t| WorldMm([80.0 * t, 0.0, 0.0]));
        let (_, v, _) = states.last().unwrap();
        assert!((v.norm() - 50.0).abs() < 1e-9, "{v:?}");
    }

    #[test]
    fn velocity_across_the_error_is_braked() {
        // Moving sideways at full speed when a target appears straight ahead.
        let mut tr = Trajectory { position: WorldMm::ZERO, velocity: WorldMm([0.0, 50.0, 0.0]), limits: LIMITS };
        let target = WorldMm([20.0, 0.0, 0.0]);
        let states = run_checked(&mut tr, DT, 2000, |_| target);
        assert!(states.last().unwrap().2, "did not settle");
        // The sideways excursion is about the braking distance v^2 / 2a =
        // 5 mm (a little more: as the error turns, part of the sideways
        // velocity counts as along it). Unbraked, it would be 20 mm or more.
        let max_y = states.iter().map(|(p, _, _)| p.0[1]).fold(0.0, f64::max);
        assert!(max_y <= 5.25, "sideways {max_y} mm");
    }

    #[test]
    fn brake_stops_at_max_decel_along_the_velocity() {
        let mut tr = Trajectory { position: WorldMm::ZERO, velocity: WorldMm([30.0, 40.0, 0.0]), limits: LIMITS };
        let mut ticks = 0;
        while !tr.brake(DT) {
            ticks += 1;
            assert!(ticks < 1000);
        }
        // 50 mm/s at 250 mm/s^2: 0.2 s and 5 mm, along (0.6, 0.8, 0).
        assert!((ticks as f64 * DT - 0.2).abs() <= 2.0 * DT, "{ticks} ticks");
        let p = tr.position();
        assert!((p.norm() - 5.0).abs() < 0.03, "{p:?}");
        assert!((p.0[0] * 0.8 - p.0[1] * 0.6).abs() < 1e-9);
        assert!(tr.is_at_rest());
    }

    #[test]
    fn lowered_limits_slow_a_fast_arm_within_the_accel_limit() {
        let mut tr = Trajectory { position: WorldMm::ZERO, velocity: WorldMm([50.0, 0.0, 0.0]), limits: LIMITS };
        tr.set_limits(MotionLimits { max_speed_mm_s: 10.0, max_accel_mm_s2: 250.0 });
        let mut prev = tr.velocity();
        for _ in 0..400 {
            tr.step(DT, WorldMm([1000.0, 0.0, 0.0]));
            assert!((tr.velocity() - prev).norm() <= 250.0 * DT * (1.0 + TOL));
            prev = tr.velocity();
        }
        assert!((tr.speed_mm_s() - 10.0).abs() < 1e-9);
    }
}
