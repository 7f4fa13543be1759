//! The arm and its safety: the robot's controller and its limits (level 2,
//! `[robot]`) and the supervisor's levels (`[safety]`).

use super::Checker;
use super::world::Motion;
use serde::{Deserialize, Serialize};

choice! {
    /// Where the arm is sent (`robot.predictor`).
    pub enum PredictorKind {
        /// Where the target was when its frame was acquired (the paper's law).
        None = "none",
        /// A constant-velocity filter with fixed gains.
        AlphaBeta = "alpha-beta",
        /// A constant-velocity Kalman filter.
        Kalman = "kalman",
    }
}

/// `[robot]`: the arm and its controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Robot {
    /// Controller address. Port 0: the simulated controller picks a free
    /// loopback port and writes it to `robot-sim.addr` in the run folder.
    /// Default "127.0.0.1:0".
    pub address: String,
    /// Probe position at the start, world frame, mm. Default [0, 0, 0].
    pub start_position_mm: [f64; 3],
    /// Tool rotation held during the run, degrees. Default [180, 0, 0].
    pub start_rotation_deg: [f64; 3],
    /// Cartesian speed limit of the controller, mm/s. Default 50.
    pub max_speed_mm_s: f64,
    /// Cartesian acceleration limit of the controller, mm/s^2. Default 250.
    pub max_accel_mm_s2: f64,
    /// Internal servo tick of the simulated controller, Hz. Default 1000.
    pub servo_rate_hz: f64,
    /// Seconds the robot stage waits for the controller. Default 10.
    pub connect_timeout_s: f64,
    /// Controller watchdog while tracking: no new target for this long and
    /// the arm makes a controlled stop. The robot stage re-sends its target
    /// at least every third of it. Default 500.
    pub watchdog_ms: f64,
    /// Where the arm is sent: "kalman" (a constant-velocity Kalman filter on
    /// the target's measured world position, extrapolated to when the
    /// command takes effect), "alpha-beta" (the same with fixed gains), or
    /// "none" (where the target was when its frame was acquired: the
    /// paper's law). Default "kalman".
    pub predictor: PredictorKind,
    /// Kalman: RMS acceleration of the target, mm/s^2: breathing-class
    /// motion (10 mm over 4 s peaks at 25 mm/s^2). Default 20.
    pub predictor_accel_noise_mm_s2: f64,
    /// Kalman: RMS error of one measured position, mm (the band-limited
    /// tracking volume registers to about 0.005 mm). Default 0.01.
    pub predictor_measurement_noise_mm: f64,
    /// Between estimates, send the predicted target this often, ms, so the
    /// arm follows a continuously moving target instead of jumping to a new
    /// point each frame and waiting there (not with predictor "none"). 0:
    /// only on estimates. Default 5.
    pub stream_interval_ms: f64,
    /// Simulated controller: time for a motion command to take effect (and
    /// be answered), ms. Default 2.
    pub command_latency_ms: f64,
    /// Simulated controller: extra, uniformly random, on top of the
    /// latency, ms. Default 1.
    pub command_jitter_ms: f64,
    /// The arm's braking on an emergency stop (category 1: brakes and
    /// motors at their hardware limit, far harder than any planned motion),
    /// mm/s^2. From 50 mm/s, 2500 stops in 20 ms. Default 2500.
    pub estop_decel_mm_s2: f64,
    /// Let the simulated controller listen on an address other than
    /// loopback (anyone on that network could then drive the arm). Default
    /// false.
    pub allow_remote_bind: bool,
    /// The arm's reach: the box around its start pose that the controller
    /// accepts as a safe space, half-extents in mm. Default [200, 200, 100].
    pub reach_half_mm: [f64; 3],
}

impl Default for Robot {
    fn default() -> Self {
        Robot {
            address: "127.0.0.1:0".into(),
            start_position_mm: [0.0, 0.0, 0.0],
            start_rotation_deg: [180.0, 0.0, 0.0],
            max_speed_mm_s: 50.0,
            max_accel_mm_s2: 250.0,
            servo_rate_hz: 1000.0,
            connect_timeout_s: 10.0,
            watchdog_ms: 500.0,
            predictor: PredictorKind::Kalman,
            predictor_accel_noise_mm_s2: 20.0,
            predictor_measurement_noise_mm: 0.01,
            stream_interval_ms: 5.0,
            command_latency_ms: 2.0,
            command_jitter_ms: 1.0,
            estop_decel_mm_s2: 2500.0,
            allow_remote_bind: false,
            reach_half_mm: [200.0, 200.0, 100.0],
        }
    }
}

/// `[safety]`: the four levels, owned by the supervisor. A pipeline file
/// must have this section (the supervisor refuses one without it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Safety {
    /// Level 1 (and 2): half-extent of the safe workspace around the arm's
    /// pose at the start of the acquisition: lateral, elevational, depth, mm.
    /// A command outside is never sent, and the controller refuses it too.
    /// Must lie within `robot.reach_half_mm`. Default [50, 50, 5].
    pub workspace_half_mm: [f64; 3],
    /// Level 2: the speed limit loaded into the controller at start, mm/s;
    /// at most the arm's own `robot.max_speed_mm_s`. Default 50.
    pub max_speed_mm_s: f64,
    /// Level 2: the acceleration limit loaded into the controller, mm/s^2;
    /// at most `robot.max_accel_mm_s2`. Default 250.
    pub max_accel_mm_s2: f64,
    /// The supervisor watches the arm's telemetry and the stages and triggers
    /// levels 3 and 4. Switching this off needs `allow_unmonitored = true`
    /// as well, and is logged as an event. Default true.
    pub monitor: bool,
    /// The explicit override that `monitor = false` needs. Default false.
    pub allow_unmonitored: bool,
    /// Level 3 to 4: after an e-stop, the arm must be at rest within this,
    /// ms; else its power is cut. Default 60 (a stop from full speed takes
    /// 20 ms at `robot.estop_decel_mm_s2`).
    pub estop_rest_within_ms: f64,
    /// Telemetry older than this while the arm is powered is a dead link to
    /// the controller: e-stop (its own channel), then power cut. Default 50.
    pub telemetry_timeout_ms: f64,
    /// This many level-1 refusals in a row and the robot stage is killed
    /// (it keeps asking for targets outside the workspace). Default 10.
    pub max_refusals_in_a_row: u32,
    /// Slack on the telemetry checks (workspace faces, speed limit) for the
    /// servo's one-tick steps, mm and mm/s. Default 0.05.
    pub telemetry_slack: f64,
}

impl Default for Safety {
    fn default() -> Self {
        Safety {
            workspace_half_mm: [50.0, 50.0, 5.0],
            max_speed_mm_s: 50.0,
            max_accel_mm_s2: 250.0,
            monitor: true,
            allow_unmonitored: false,
            estop_rest_within_ms: 60.0,
            telemetry_timeout_ms: 50.0,
            max_refusals_in_a_row: 10,
            telemetry_slack: 0.05,
        }
    }
}

impl Robot {
    /// Its ranges; the arm must be able to follow `motion` (its peaks).
    pub(super) fn check(&self, c: &mut Checker, motion: &Motion) {
        let rb = self;
        if rb.address.parse::<std::net::SocketAddr>().is_err() {
            c.fail("robot.address", "an address like \"127.0.0.1:10003\" (port 0: let the simulator pick)", format!("{:?}", rb.address));
        }
        c.range("robot.max_speed_mm_s", rb.max_speed_mm_s, 0.0, 1000.0, true, "a speed in mm/s");
        c.range("robot.max_accel_mm_s2", rb.max_accel_mm_s2, 0.0, 10000.0, true, "an acceleration in mm/s^2");
        c.range("robot.servo_rate_hz", rb.servo_rate_hz, 100.0, 10000.0, false, "a rate in Hz");
        c.range("robot.connect_timeout_s", rb.connect_timeout_s, 0.0, 120.0, true, "seconds");
        c.range("robot.watchdog_ms", rb.watchdog_ms, 20.0, 10000.0, false, "milliseconds");
        c.range("robot.predictor_accel_noise_mm_s2", rb.predictor_accel_noise_mm_s2, 0.0, 10000.0, true, "an acceleration in mm/s^2");
        c.range("robot.predictor_measurement_noise_mm", rb.predictor_measurement_noise_mm, 0.0, 10.0, true, "a distance in mm");
        c.range("robot.command_latency_ms", rb.command_latency_ms, 0.0, 1000.0, false, "milliseconds");
        if rb.stream_interval_ms != 0.0 {
            c.range("robot.stream_interval_ms", rb.stream_interval_ms, 1.0, 1000.0, false, "milliseconds (or 0: off)");
        }
        c.range("robot.command_jitter_ms", rb.command_jitter_ms, 0.0, 1000.0, false, "milliseconds");
        // A motion the arm cannot follow is refused before anything moves.
        let (peak_speed, peak_accel) = motion.peaks();
        if peak_speed >= rb.max_speed_mm_s {
            c.fail("robot.max_speed_mm_s", format!("more than the motion's peak speed, {peak_speed:.1} mm/s: the arm could not follow it"), rb.max_speed_mm_s);
        }
        if peak_accel >= rb.max_accel_mm_s2 {
            c.fail(
                "robot.max_accel_mm_s2",
                format!("more than the motion's peak acceleration, {peak_accel:.1} mm/s^2: the arm could not follow it"),
                rb.max_accel_mm_s2,
            );
        }
        if !rb.start_position_mm.iter().chain(&rb.start_rotation_deg).all(|v| v.is_finite()) {
            c.fail("robot.start_position_mm", "finite numbers", format!("{:?}", rb.start_position_mm));
        }
        for (i, v) in rb.reach_half_mm.iter().enumerate() {
            c.range(&format!("robot.reach_half_mm[{i}]"), *v, 0.0, 2000.0, true, "a half-extent in mm");
        }
        c.range(
            "robot.estop_decel_mm_s2",
            rb.estop_decel_mm_s2,
            rb.max_accel_mm_s2,
            100000.0,
            false,
            "a deceleration in mm/s^2, at least robot.max_accel_mm_s2",
        );
    }
}

impl Safety {
    /// Its ranges; the workspace and limits within the arm's own (`robot`).
    pub(super) fn check(&self, c: &mut Checker, robot: &Robot) {
        let (sf, rb) = (self, robot);
        for (i, v) in sf.workspace_half_mm.iter().enumerate() {
            c.range(
                &format!("safety.workspace_half_mm[{i}]"),
                *v,
                0.0,
                rb.reach_half_mm[i],
                true,
                "a half-extent in mm within the arm's reach (robot.reach_half_mm)",
            );
        }
        c.range("safety.max_speed_mm_s", sf.max_speed_mm_s, 0.0, rb.max_speed_mm_s, true, "a speed in mm/s at most the arm's own limit (robot.max_speed_mm_s)");
        c.range(
            "safety.max_accel_mm_s2",
            sf.max_accel_mm_s2,
            0.0,
            rb.max_accel_mm_s2,
            true,
            "an acceleration in mm/s^2 at most the arm's own limit (robot.max_accel_mm_s2)",
        );
        if !sf.monitor && !sf.allow_unmonitored {
            c.fail(
                "safety.monitor",
                "true, or false together with safety.allow_unmonitored = true (the arm then runs without the supervisor's levels 3 and 4)",
                false,
            );
        }
        c.range("safety.estop_rest_within_ms", sf.estop_rest_within_ms, 1.0, 5000.0, false, "milliseconds");
        // The bound must leave time for the stop itself.
        let stop_ms = 1e3 * sf.max_speed_mm_s / rb.estop_decel_mm_s2;
        if sf.estop_rest_within_ms < stop_ms {
            c.fail(
                "safety.estop_rest_within_ms",
                format!("at least the {stop_ms:.0} ms an e-stop from safety.max_speed_mm_s takes at robot.estop_decel_mm_s2"),
                sf.estop_rest_within_ms,
            );
        }
        c.range("safety.telemetry_timeout_ms", sf.telemetry_timeout_ms, 5.0, 5000.0, false, "milliseconds");
        c.range("safety.max_refusals_in_a_row", sf.max_refusals_in_a_row as f64, 1.0, 1e6, false, "a count");
        c.range("safety.telemetry_slack", sf.telemetry_slack, 0.0, 10.0, false, "mm (and mm/s)");
    }
}
