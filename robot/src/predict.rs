//! Where the target will be when the arm gets there.
//!
//! The paper's law commands where the target *was* when its frame was
//! acquired, so the arm always lags by the loop latency: at speed v and
//! latency tau the residual is about v tau. A predictor filters the
//! measured world positions of the target (each stamped with its frame's
//! acquisition time) and extrapolates to the moment the command takes
//! effect, which removes most of that lag.
//!
//! - [`PredictorKind::None`]: the last measurement (the paper's law).
//! - [`PredictorKind::AlphaBeta`]: a fixed-gain alpha-beta filter per axis.
//! - [`PredictorKind::Kalman`]: a constant-velocity Kalman filter per axis
//!   with white-noise acceleration; its gains adapt to the irregular spacing
//!   of the measurements (frames are processed when the beamformer is free).
//!
//! Velocity is always smoothed by the filter, never differenced from two
//! noisy positions, which would amplify the measurement noise.

use wire::WorldMm;

/// Which predictor runs (`robot.predictor`; defined with the other options in `wire`).
pub use wire::config::PredictorKind;

/// A predictor's tuning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorParams {
    pub kind: PredictorKind,
    /// Kalman: RMS of the target's acceleration, mm/s^2 (breathing of 10 mm
    /// over 4 s peaks at 25 mm/s^2).
    pub accel_noise_mm_s2: f64,
    /// Kalman: RMS error of one position measurement, mm.
    pub measurement_noise_mm: f64,
    /// Alpha-beta gains.
    pub alpha: f64,
    pub beta: f64,
    /// A gap between measurements longer than this restarts the filter (the
    /// target was lost and the old velocity means nothing), s.
    pub restart_after_s: f64,
}

impl Default for PredictorParams {
    fn default() -> Self {
        PredictorParams { kind: PredictorKind::Kalman, accel_noise_mm_s2: 20.0, measurement_noise_mm: 0.01, alpha: 0.5, beta: 0.15, restart_after_s: 0.5 }
    }
}

/// One axis: position and velocity with their covariance.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Axis {
    p: f64,
    v: f64,
    /// Covariance [[pp, pv], [pv, vv]].
    pp: f64,
    pv: f64,
    vv: f64,
}

/// The filter over the three world axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictor {
    params: PredictorParams,
    axes: [Axis; 3],
    /// Time of the last measurement, ns.
    t_ns: Option<u64>,
    measurements: u64,
}

impl Predictor {
    pub fn new(params: PredictorParams) -> Predictor {
        Predictor { params, axes: [Axis::default(); 3], t_ns: None, measurements: 0 }
    }

    pub fn kind(&self) -> PredictorKind {
        self.params.kind
    }

    /// Forgets everything (the next measurement starts afresh).
    pub fn reset(&mut self) {
        self.axes = [Axis::default(); 3];
        self.t_ns = None;
        self.measurements = 0;
    }

    /// Whether a measurement has been taken since the last reset.
    pub fn is_started(&self) -> bool {
        self.t_ns.is_some()
    }

    /// A gap between measurements longer than this restarts the filter, s.
    pub fn restart_after_s(&self) -> f64 {
        self.params.restart_after_s
    }

    /// Takes the target's measured world position at `t_ns` (its frame's
    /// acquisition time). Measurements must come in time order; an older one
    /// is ignored.
    pub fn update(&mut self, m: WorldMm, t_ns: u64) {
        let p = self.params;
        let dt = match self.t_ns {
            Some(t) if t_ns <= t => return,
            Some(t) => (t_ns - t) as f64 * 1e-9,
            None => f64::INFINITY,
        };
        if dt > p.restart_after_s {
            self.reset();
        }
        self.measurements += 1;
        let r = p.measurement_noise_mm.powi(2);
        for (a, &z) in self.axes.iter_mut().zip(&m.0) {
            if self.t_ns.is_none() {
                // First measurement: position known to the measurement noise,
                // velocity unknown (a few times the fastest motion expected).
                *a = Axis { p: z, v: 0.0, pp: r, pv: 0.0, vv: 50.0f64.powi(2) };
                continue;
            }
            match p.kind {
                PredictorKind::None => *a = Axis { p: z, ..Axis::default() },
                PredictorKind::AlphaBeta => {
                    let predicted = a.p + a.v * dt;
                    let residual = z - predicted;
                    a.p = predicted + p.alpha * residual;
                    a.v += p.beta * residual / dt;
                }
                PredictorKind::Kalman => {
                    // Predict: x = F x, P = F P F' + Q (white-noise acceleration).
                    let q = p.accel_noise_mm_s2.powi(2);
                    let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
                    let pp = a.pp + 2.0 * dt * a.pv + dt2 * a.vv + q * dt4 / 4.0;
                    let pv = a.pv + dt * a.vv + q * dt3 / 2.0;
                    let vv = a.vv + q * dt2;
                    let predicted = a.p + a.v * dt;
                    // Update with the position measurement.
                    let s = pp + r;
                    let (kp, kv) = (pp / s, pv / s);
                    let residual = z - predicted;
                    a.p = predicted + kp * residual;
                    a.v += kv * residual;
                    a.pp = (1.0 - kp) * pp;
                    a.pv = (1.0 - kp) * pv;
                    a.vv = vv - kv * pv;
                }
            }
        }
        self.t_ns = Some(t_ns);
    }

    /// Where the target will be at `t_ns`; `None` before the first measurement.
    pub fn predict(&self, t_ns: u64) -> Option<WorldMm> {
        let t = self.t_ns?;
        let dt = wire::clock::seconds_between(t, t_ns);
        Some(WorldMm(self.axes.map(|a| a.p + a.v * dt)))
    }

    /// The filtered velocity, mm/s (zero for `None`).
    pub fn velocity(&self) -> WorldMm {
        WorldMm(self.axes.map(|a| a.v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Feeds a trajectory sampled every `dt_s` (with seeded noise of RMS
    /// `noise_mm`), predicting `horizon_s` ahead each time; returns the
    /// worst and RMS prediction error after `settle_s`.
    fn run(kind: PredictorKind, truth: impl Fn(f64) -> f64, dt_s: f64, horizon_s: f64, noise_mm: f64, settle_s: f64) -> (f64, f64) {
        run_with(PredictorParams { kind, ..PredictorParams::default() }, truth, dt_s, horizon_s, noise_mm, settle_s)
    }

    fn run_with(params: PredictorParams, truth: impl Fn(f64) -> f64, dt_s: f64, horizon_s: f64, noise_mm: f64, settle_s: f64) -> (f64, f64) {
        let mut pr = Predictor::new(params);
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut noise = || {
            // Sum of uniforms: zero mean, unit variance, bounded.
            let mut s = 0.0;
            for _ in 0..12 {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                s += (seed >> 11) as f64 / (1u64 << 53) as f64;
            }
            s - 6.0
        };
        let (mut worst, mut sum2, mut n) = (0.0f64, 0.0, 0);
        let mut t = 0.0;
        while t < 10.0 {
            let t_ns = (t * 1e9) as u64;
            pr.update(WorldMm([truth(t) + noise_mm * noise(), 0.0, 0.0]), t_ns);
            let p = pr.predict(t_ns + (horizon_s * 1e9) as u64).unwrap().0[0];
            if t > settle_s {
                let e = p - truth(t + horizon_s);
                worst = worst.max(e.abs());
                sum2 += e * e;
                n += 1;
            }
            t += dt_s;
        }
        (worst, (sum2 / n as f64).sqrt())
    }

    #[test]
    fn a_ramp_is_predicted_without_lag() {
        let ramp = |t: f64| 5.0 * t;
        // The paper's law lags by v x horizon: 5 mm/s x 40 ms = 0.2 mm.
        let (none, _) = run(PredictorKind::None, ramp, 1.0 / 42.5, 0.04, 0.0, 1.0);
        assert!((none - 0.2).abs() < 0.01, "{none}");
        for kind in [PredictorKind::Kalman, PredictorKind::AlphaBeta] {
            let (worst, _) = run(kind, ramp, 1.0 / 42.5, 0.04, 0.0, 1.0);
            assert!(worst < 0.005, "{kind:?}: {worst}");
            // With 0.05 mm measurement noise (and the filter told so) the
            // error stays near the noise, not amplified by differencing.
            let told = PredictorParams { kind, measurement_noise_mm: 0.05, ..PredictorParams::default() };
            let (_, rms) = run_with(told, ramp, 1.0 / 42.5, 0.04, 0.05, 1.0);
            assert!(rms < 0.08, "{kind:?} noisy rms {rms}");
        }
    }

    #[test]
    fn breathing_is_predicted_within_its_analytic_bound() {
        // 10 mm amplitude, 4 s period: 15.7 mm/s and 24.7 mm/s^2 at most.
        let (a, w) = (10.0, 2.0 * std::f64::consts::PI / 4.0);
        let sine = |t: f64| a * (w * t).sin();
        let (dt, h) = (1.0 / 42.5, 0.04);
        let (none, _) = run(PredictorKind::None, sine, dt, h, 0.0, 2.0);
        // Without prediction the error reaches about A w h.
        assert!(none > 0.9 * a * w * h, "{none}");
        // A constant-velocity predictor errs by at most the acceleration over
        // the horizon plus the filter's lag: half of A w^2 (h + dt)^2, times
        // a margin of 3 for the lag of the velocity estimate.
        // Tuned for this motion (acceleration noise of the order of its peak
        // acceleration, 25 mm/s^2, doubled).
        let bound = 3.0 * 0.5 * a * w * w * (h + dt).powi(2);
        let tuned = PredictorParams { kind: PredictorKind::Kalman, accel_noise_mm_s2: 50.0, ..PredictorParams::default() };
        let (kalman, _) = run_with(tuned, sine, dt, h, 0.0, 2.0);
        assert!(kalman < bound && kalman < 0.25 * none, "kalman {kalman}, bound {bound}, none {none}");
        // The default tuning filters harder (for the loop's stability) and
        // lags more, but still beats no prediction.
        let (default, _) = run(PredictorKind::Kalman, sine, dt, h, 0.0, 2.0);
        assert!(default < 0.7 * none, "default {default}, none {none}");
    }

    #[test]
    fn a_long_gap_restarts_the_filter_and_old_measurements_are_ignored() {
        let mut p = Predictor::new(PredictorParams::default());
        for k in 0..50u64 {
            p.update(WorldMm([k as f64 * 0.1, 0.0, 0.0]), k * 20_000_000);
        }
        assert!(p.velocity().0[0] > 4.0);
        p.update(WorldMm([3.0, 0.0, 0.0]), 10 * 20_000_000);
        assert!((p.predict(49 * 20_000_000).unwrap().0[0] - 4.9).abs() < 0.05, "an older measurement was taken");
        p.update(WorldMm([20.0, 0.0, 0.0]), 49 * 20_000_000 + 2_000_000_000);
        assert_eq!(p.velocity().0[0], 0.0, "after a 2 s gap the velocity starts again from nothing");
        assert_eq!(p.predict(60 * 20_000_000 + 2_000_000_000).unwrap().0[0], 20.0);
    }
}
