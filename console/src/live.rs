//! What the console knows of the run now: the newest volume's projections,
//! the newest estimate, the arm, the loop's latency, the supervisor's view
//! of the stages and the events, and a minute of history for the plots.
//! Filled by the stage's subscribers, read by the page and the OpenIGTLink
//! sender; nothing here waits for anything.

use crate::mip::{Projection, projections};
use serde_json::{Value, json};
use std::collections::VecDeque;
use wire::{ControllerState, Grid, MotionEstimate, MotionStatus, Pose, RobotCommand, RobotTelemetry, VolumeHeader};

/// History kept for the plots.
const HISTORY_S: f64 = 60.0;
/// At most this many history samples a second (the estimates come at the
/// volume rate; the plots need no more).
const HISTORY_HZ: f64 = 20.0;
const EVENTS_KEPT: usize = 200;
/// The projections' grey scale, dB below the brightest voxel.
pub const DYNAMIC_RANGE_DB: f64 = 40.0;

/// The newest tracking volume, as shown.
#[derive(Debug, Clone)]
pub struct Volume {
    pub frame: u64,
    pub t_acq_ns: u64,
    pub grid: Grid,
    pub probe_pose: Pose,
    pub projections: [Projection; 3],
    /// Voxels z fastest (tandem's layout), for OpenIGTLink.
    pub data: Vec<f32>,
}

/// One point of each plot.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Sample {
    /// Seconds since the console started.
    pub t_s: f64,
    pub displacement_mm: [f64; 3],
    /// The target's true position in the probe frame minus where it was in
    /// the first estimate seen (the report's residual); absent without truth.
    pub residual_mm: Option<[f64; 3]>,
    /// Acquisition to command, the newest command's.
    pub latency_ms: Option<f64>,
    /// Estimates a second over the last second.
    pub processed_hz: f64,
}

pub struct Live {
    start_ns: u64,
    pub volume: Option<Volume>,
    estimate: Option<MotionEstimate>,
    /// Where the target was, probe frame, in the first estimate with truth.
    truth_start: Option<[f64; 3]>,
    /// Whether this run has truth (a replay has none: zeros).
    truth_seen: bool,
    arm: Option<RobotTelemetry>,
    last_command: Option<RobotCommand>,
    estimate_times_ns: VecDeque<u64>,
    history: VecDeque<Sample>,
    next_sample_s: f64,
    events: VecDeque<Value>,
    events_seen: u64,
    /// The supervisor's `status` answer, newest.
    pub supervisor: Option<Value>,
    /// The OpenIGTLink server's counts.
    pub igtl: Option<crate::igtl_server::IgtlCounts>,
}

impl Live {
    pub fn new(start_ns: u64) -> Live {
        Live {
            start_ns,
            volume: None,
            estimate: None,
            truth_start: None,
            truth_seen: false,
            arm: None,
            last_command: None,
            estimate_times_ns: VecDeque::new(),
            history: VecDeque::new(),
            next_sample_s: 0.0,
            events: VecDeque::new(),
            events_seen: 0,
            supervisor: None,
            igtl: None,
        }
    }

    pub fn on_volume(&mut self, header: &VolumeHeader, data: &[f32]) {
        let dims = header.grid.dims_usize();
        if data.len() != dims.iter().product::<usize>() {
            return;
        }
        self.volume = Some(Volume {
            frame: header.frame,
            t_acq_ns: header.t_acq_ns,
            grid: header.grid,
            probe_pose: header.probe_pose,
            projections: projections(data, dims, header.grid.spacing_mm, DYNAMIC_RANGE_DB),
            data: data.to_vec(),
        });
    }

    pub fn on_estimate(&mut self, e: &MotionEstimate, now_ns: u64) {
        let truth = e.truth.target_probe.0;
        if truth != [0.0; 3] {
            self.truth_seen = true;
            self.truth_start.get_or_insert(truth);
        }
        self.estimate = Some(*e);
        self.estimate_times_ns.push_back(now_ns);
        while self.estimate_times_ns.front().is_some_and(|&t| now_ns.saturating_sub(t) > 1_000_000_000) {
            self.estimate_times_ns.pop_front();
        }
        let t_s = wire::clock::seconds_between(self.start_ns, now_ns);
        // Samples on a 20 Hz beat, not 50 ms after the last one (at 85 Hz
        // that would be every fifth estimate, 17 Hz).
        if t_s < self.next_sample_s {
            return;
        }
        self.next_sample_s = if t_s > self.next_sample_s + 1.0 / HISTORY_HZ { t_s + 1.0 / HISTORY_HZ } else { self.next_sample_s + 1.0 / HISTORY_HZ };
        let residual_mm = self.truth_start.filter(|_| self.truth_seen).map(|start| [truth[0] - start[0], truth[1] - start[1], truth[2] - start[2]]);
        self.history.push_back(Sample {
            t_s,
            displacement_mm: e.displacement.0,
            residual_mm,
            latency_ms: self.last_command.map(|c| wire::clock::seconds_between(c.t_acq_ns, c.t_command_ns) * 1e3),
            processed_hz: self.estimate_times_ns.len() as f64,
        });
        while self.history.front().is_some_and(|s| t_s - s.t_s > HISTORY_S) {
            self.history.pop_front();
        }
    }

    pub fn on_command(&mut self, c: &RobotCommand) {
        self.last_command = Some(*c);
    }

    pub fn on_telemetry(&mut self, t: &RobotTelemetry) {
        self.arm = Some(*t);
    }

    /// The arm's state now, where telemetry has come.
    pub fn arm_state(&self) -> Option<ControllerState> {
        self.arm.and_then(|t| ControllerState::from_code(t.state))
    }

    pub fn on_event(&mut self, event: Value) {
        self.events_seen += 1;
        self.events.push_back(event);
        while self.events.len() > EVENTS_KEPT {
            self.events.pop_front();
        }
    }

    fn estimate_json(&self) -> Value {
        let Some(e) = self.estimate else { return Value::Null };
        json!({
            "frame": e.frame,
            "displacement_mm": e.displacement.0,
            "confidence": e.confidence,
            "status": MotionStatus::from_code(e.status).map(|s| format!("{s:?}")),
            "t_acq_ns": e.t_acq_ns,
        })
    }

    fn arm_json(&self) -> Value {
        let Some(t) = self.arm else { return Value::Null };
        json!({
            "position_mm": t.actual.position.0,
            "commanded_mm": t.commanded.position.0,
            "velocity_mm_s": t.velocity_mm_s.0,
            "state": ControllerState::from_code(t.state).map(|s| format!("{s:?}")),
            "tick": t.tick,
        })
    }

    /// `GET /api/state`: everything but the images, with the whole history.
    pub fn state_json(&self) -> Value {
        json!({
            "estimate": self.estimate_json(),
            "arm": self.arm_json(),
            "volume": self.volume.as_ref().map(|v| json!({"frame": v.frame, "dims": v.grid.dims, "spacing_mm": v.grid.spacing_mm, "origin_mm": v.grid.origin_mm.0})),
            "supervisor": self.supervisor.clone().unwrap_or(Value::Null),
            "history": self.history,
            "events": self.events,
            "events_seen": self.events_seen,
            "has_truth": self.truth_seen,
            "igtl": self.igtl,
        })
    }

    /// One update of the live stream: the projections, the estimate marked
    /// in them, the newest numbers and the events after `events_after`.
    pub fn update_json(&self, events_after: u64, now_ns: u64) -> Value {
        let volume = self.volume.as_ref().map(|v| {
            // Where the landmark is in the volume: the grid is centred on it
            // when the stage plans it, and the estimate moves it.
            let centre = v.grid.centre().0;
            let d = self.estimate.map(|e| e.displacement.0).unwrap_or([0.0; 3]);
            let mark: Vec<f64> = (0..3).map(|a| (centre[a] + d[a] - v.grid.origin_mm.0[a]) / v.grid.spacing_mm[a]).collect();
            json!({
                "frame": v.frame,
                "age_ms": wire::clock::seconds_between(v.t_acq_ns, now_ns) * 1e3,
                "projections": v.projections,
                "estimate_voxel": mark,
            })
        });
        let new_events = (self.events_seen.saturating_sub(events_after) as usize).min(self.events.len());
        json!({
            "volume": volume,
            "estimate": self.estimate_json(),
            "arm": self.arm_json(),
            "sample": self.history.back(),
            "events": self.events.iter().skip(self.events.len() - new_events).collect::<Vec<_>>(),
            "events_seen": self.events_seen,
            "supervisor": self.supervisor.clone().unwrap_or(Value::Null),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::{ProbeMm, SimTruth, WorldMm};

    fn estimate(frame: u64, target: [f64; 3]) -> MotionEstimate {
        MotionEstimate {
            frame,
            displacement: ProbeMm([0.1 * frame as f64, 0.0, 0.0]),
            status: MotionStatus::Tracked as u32,
            truth: SimTruth { target_probe: ProbeMm(target), ..Default::default() },
            ..Default::default()
        }
    }

    #[test]
    fn the_residual_is_the_truth_relative_to_the_first_estimate() {
        let mut live = Live::new(0);
        live.on_estimate(&estimate(1, [0.0, 0.0, 40.0]), 0);
        live.on_estimate(&estimate(2, [0.05, 0.0, 40.0]), 100_000_000);
        let h = &live.state_json()["history"];
        assert_eq!(h[0]["residual_mm"], json!([0.0, 0.0, 0.0]));
        let r = h[1]["residual_mm"][0].as_f64().unwrap();
        assert!((r - 0.05).abs() < 1e-12);
        assert_eq!(live.state_json()["has_truth"], true);
    }

    #[test]
    fn a_run_without_truth_has_no_residual() {
        let mut live = Live::new(0);
        live.on_estimate(&estimate(1, [0.0; 3]), 0);
        assert_eq!(live.state_json()["history"][0]["residual_mm"], Value::Null);
        assert_eq!(live.state_json()["has_truth"], false);
    }

    #[test]
    fn history_is_decimated_to_its_rate_and_the_processed_rate_counts_a_second() {
        let mut live = Live::new(0);
        // 85 estimates a second for two seconds.
        for i in 0..170u64 {
            live.on_estimate(&estimate(i, [0.0, 0.0, 40.0]), i * 1_000_000_000 / 85);
        }
        let h = live.state_json()["history"].as_array().unwrap().len();
        assert!((38..=41).contains(&h), "{h} samples in 2 s at 20 Hz");
        let hz = live.state_json()["history"].as_array().unwrap().last().unwrap()["processed_hz"].as_f64().unwrap();
        assert!((84.0..=86.0).contains(&hz), "{hz}");
    }

    #[test]
    fn an_update_carries_the_events_after_the_cursor_only() {
        let mut live = Live::new(0);
        for i in 0..5 {
            live.on_event(json!({"cause": format!("e{i}")}));
        }
        let u = live.update_json(3, 0);
        assert_eq!(u["events"], json!([{"cause": "e3"}, {"cause": "e4"}]));
        assert_eq!(u["events_seen"], 5);
        assert_eq!(live.update_json(5, 0)["events"], json!([]));
    }

    #[test]
    fn the_estimate_is_marked_where_the_landmark_moved_to_in_the_volume() {
        let mut live = Live::new(0);
        let grid = Grid::centred(ProbeMm([0.0, 0.0, 40.0]), [0.3, 0.3, 0.4], [24, 24, 18]);
        let header = VolumeHeader { frame: 3, grid, probe_pose: Pose::at(WorldMm([0.0; 3])), ..Default::default() };
        live.on_volume(&header, &vec![1.0; 24 * 24 * 18]);
        live.on_estimate(&estimate(3, [0.0, 0.0, 40.0]), 0);
        let mark = &live.update_json(0, 0)["volume"]["estimate_voxel"];
        // 0.3 mm lateral on 0.3 mm voxels: one voxel right of the centre (11.5).
        assert!((mark[0].as_f64().unwrap() - 12.5).abs() < 1e-9, "{mark}");
        assert!((mark[2].as_f64().unwrap() - 8.5).abs() < 1e-9);
    }
}
