//! The run's figures, from what the stages recorded.
//!
//! `acquire` records every frame with the simulator's truth; `register`
//! every estimate; `robot` every decision with its time. This module joins
//! them by frame index into `frames.csv` and computes `report.json`:
//!
//! - residual motion: the target's true position in the probe frame minus its
//!   position at the first frame, over the frames during which the stage
//!   moves (the paper's definition); mean and SD of the absolute value per
//!   axis, and of the norm;
//! - loop latency: from a frame's acquisition to the arm command computed
//!   from it;
//! - `in_fov_fraction`: the share of frames in which the whole landmark lies
//!   inside the imaged (tracking) volume;
//! - the estimate's own error against the truth, which only a simulator can
//!   measure.

use crate::csv::{CsvError, Table};
use serde_json::{Value, json};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use wire::config::Pipeline;
use wire::{Grid, ProbeMm};

/// The run's report in its folder.
pub const REPORT_FILE: &str = "report.json";
/// Space reserved for the report when the run starts (it is a few tens of
/// kB): it is written even when the recording has filled the disk.
pub const RESERVED_BYTES: u64 = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error("{path}: {why}")]
    Bad { path: String, why: String },
    #[error("writing the report: {0}")]
    Write(#[from] std::io::Error),
}

/// Mean, SD and extremes of a set of values.
fn stats(v: &[f64]) -> Value {
    if v.is_empty() {
        return json!({"mean": null, "sd": null, "max": null, "n": 0});
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let max = v.iter().cloned().fold(f64::MIN, f64::max);
    json!({"mean": mean, "sd": sd, "max": max, "n": v.len()})
}

fn percentiles(v: &[f64]) -> Value {
    match wire::stats::Percentiles::of(v) {
        Some(p) => json!(p),
        None => json!({"p50": null, "p99": null, "max": null, "n": 0}),
    }
}

fn num(row: &[String], i: usize) -> f64 {
    row[i].parse().unwrap_or(f64::NAN)
}

fn read_json(path: &Path) -> Option<Value> {
    std::fs::read_to_string(path).ok().and_then(|t| serde_json::from_str(&t).ok())
}

/// Each beamformer process that tracked, in order: the device asked for,
/// the engine and the adapter that ran (`beamform-engines.jsonl`).
fn beamformers(run_dir: &Path) -> Value {
    let text = std::fs::read_to_string(run_dir.join("beamform-engines.jsonl")).unwrap_or_default();
    Value::Array(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
}

/// The tracking grid the beamformer recorded, if it got that far.
fn tracking_grid(run_dir: &Path) -> Option<Grid> {
    let v = read_json(&run_dir.join("tracking-grid.json"))?;
    let g = v.get("tracking_grid")?;
    let arr = |k: &str| -> Option<Vec<f64>> { g.get(k)?.as_array()?.iter().map(|x| x.as_f64()).collect() };
    let (o, s, d) = (arr("origin_mm")?, arr("spacing_mm")?, arr("dims")?);
    Some(Grid { origin_mm: ProbeMm([o[0], o[1], o[2]]), spacing_mm: [s[0], s[1], s[2]], dims: [d[0] as u32, d[1] as u32, d[2] as u32], _reserved: 0 })
}

/// Writes `frames.csv` and `report.json` into `run_dir` and returns the report.
/// `extra` is merged into the report (outcome, stage exits, cleanup).
/// The run's `events.jsonl` counted by level and by cause ("events began",
/// so a hold that began and ended counts once).
pub fn event_counts(run_dir: &Path) -> Value {
    let events = match wire::events::read(run_dir) {
        Ok(e) => e,
        Err(e) => return json!({"error": e.to_string()}),
    };
    let mut by_level: std::collections::BTreeMap<String, u64> = Default::default();
    let mut by_cause: std::collections::BTreeMap<String, u64> = Default::default();
    for e in events.iter().filter(|e| e.action != "resume") {
        *by_level.entry(serde_json::to_value(e.level).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()).or_default() += 1;
        *by_cause.entry(e.cause.clone()).or_default() += 1;
    }
    json!({"total": events.len(), "by_level": by_level, "by_cause": by_cause, "file": wire::events::EVENTS_FILE})
}

/// `cpu`, the run's CPU account, gives `report.json`'s `cpu` (per stage,
/// per acquired frame; [`crate::cpu`]).
pub fn write(run_dir: &Path, cfg: &Pipeline, extra: Value, cpu: Option<&crate::cpu::CpuAccount>) -> Result<Value, ReportError> {
    let frames_path = run_dir.join("acquire-frames.csv");
    let frames = Table::read(&frames_path)?;
    let col = |name: &str| frames.column(name, &frames_path);
    let (c_frame, c_t) = (col("frame")?, col("t_s")?);
    let c_stage = [col("stage_x")?, col("stage_y")?, col("stage_z")?];
    let c_probe = [col("probe_x")?, col("probe_y")?, col("probe_z")?];
    let c_target = [col("target_x")?, col("target_y")?, col("target_z")?];
    let c_moving = col("stage_moving")?;
    // Older recordings have no cruise-speed column.
    let c_cruise = frames.column("stage_cruise_mm_s", &frames_path).ok();

    // Estimates by frame (absent file: the stage never ran; treat as none).
    let est_path = run_dir.join("register-estimates.csv");
    let mut estimates: HashMap<u64, ([f64; 3], f64, u32)> = HashMap::new();
    if let Ok(t) = Table::read(&est_path) {
        let (f, s, c) = (t.column("frame", &est_path)?, t.column("status", &est_path)?, t.column("confidence", &est_path)?);
        let d = [t.column("dx_mm", &est_path)?, t.column("dy_mm", &est_path)?, t.column("dz_mm", &est_path)?];
        for r in &t.rows {
            let frame = num(r, f) as u64;
            estimates.insert(frame, ([num(r, d[0]), num(r, d[1]), num(r, d[2])], num(r, c), num(r, s) as u32));
        }
    }

    // Decisions: latency from acquisition to the command computed.
    let cmd_path = run_dir.join("robot-commands.csv");
    let mut latency_ms = Vec::new();
    let (mut sent, mut held, mut refused) = (0u64, 0u64, 0u64);
    if let Ok(t) = Table::read(&cmd_path) {
        let (a, c, o) = (t.column("t_acq_ns", &cmd_path)?, t.column("t_command_ns", &cmd_path)?, t.column("outcome", &cmd_path)?);
        for r in &t.rows {
            let (t_acq, t_cmd): (u64, u64) = (r[a].parse().unwrap_or(0), r[c].parse().unwrap_or(0));
            if t_cmd >= t_acq && t_acq > 0 {
                latency_ms.push((t_cmd - t_acq) as f64 * 1e-6);
            }
            match r[o].parse().ok().and_then(wire::CommandOutcome::from_code) {
                Some(wire::CommandOutcome::Sent) => sent += 1,
                Some(wire::CommandOutcome::Held) => held += 1,
                _ => refused += 1,
            }
        }
    }

    let grid = tracking_grid(run_dir);
    let radius = 0.5 * cfg.phantom.landmark_diameter_mm;
    let mut out = std::io::BufWriter::new(std::fs::File::create(run_dir.join("frames.csv"))?);
    writeln!(out, "frame,t_s,stage_x,stage_y,stage_z,probe_x,probe_y,probe_z,target_x,target_y,target_z,est_x,est_y,est_z,confidence,stage_moving,in_fov")?;
    let mut first_target: Option<[f64; 3]> = None;
    let (mut residual, mut residual_norm) = ([Vec::new(), Vec::new(), Vec::new()], Vec::new());
    let mut estimate_error = Vec::new();
    // Residual (relative target position) per frame, and per cruise speed.
    let mut over_time: Vec<(f64, [f64; 3])> = Vec::with_capacity(frames.rows.len());
    let mut by_speed: std::collections::BTreeMap<u64, Vec<[f64; 3]>> = Default::default();
    let (mut in_fov, mut t_first, mut t_last) = (0usize, f64::NAN, f64::NAN);
    for r in &frames.rows {
        let frame = num(r, c_frame) as u64;
        let t_s = num(r, c_t);
        if t_first.is_nan() {
            t_first = t_s;
        }
        t_last = t_s;
        let target = c_target.map(|i| num(r, i));
        let first = *first_target.get_or_insert(target);
        let rel = [target[0] - first[0], target[1] - first[1], target[2] - first[2]];
        let moving = r[c_moving] == "1";
        over_time.push((t_s, rel));
        if let Some(speed) = c_cruise.map(|c| num(r, c)).filter(|s| *s > 0.0 && moving) {
            by_speed.entry((speed * 1000.0).round() as u64).or_default().push(rel);
        }
        if moving {
            for a in 0..3 {
                residual[a].push(rel[a].abs());
            }
            residual_norm.push((rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt());
        }
        let fov = grid.is_some_and(|g| g.contains_ball(ProbeMm(target), radius));
        in_fov += fov as usize;
        let (est, conf) = match estimates.get(&frame) {
            Some((d, c, status)) if d.iter().all(|v| v.is_finite()) => {
                if *status == wire::MotionStatus::Tracked as u32 {
                    let e = ((d[0] - rel[0]).powi(2) + (d[1] - rel[1]).powi(2) + (d[2] - rel[2]).powi(2)).sqrt();
                    estimate_error.push(e);
                }
                (format!("{:.5},{:.5},{:.5}", d[0], d[1], d[2]), format!("{c:.4}"))
            }
            _ => (",,".to_string(), String::new()),
        };
        let f = |c: [usize; 3]| format!("{},{},{}", r[c[0]], r[c[1]], r[c[2]]);
        writeln!(out, "{frame},{t_s:.6},{},{},{},{est},{conf},{},{}", f(c_stage), f(c_probe), f(c_target), moving as u8, fov as u8)?;
    }
    out.flush()?;

    let n = frames.rows.len();
    let summary = read_json(&run_dir.join("acquire-summary.json")).unwrap_or(Value::Null);
    let skipped = summary.get("frames_skipped").and_then(|v| v.as_u64()).unwrap_or(0);
    let planned = cfg.frames();
    // Deadlines the scanner missed; frames a run that ended early never reached
    // are counted apart.
    // The scanner's own count; acquire-frames.csv may lack rows its disk
    // would not take (the figures below are over the rows it holds).
    let acquired = summary.get("frames_acquired").and_then(|v| v.as_u64()).unwrap_or(n as u64);
    let missing = planned.saturating_sub(acquired + skipped);
    let rate = if n > 1 { (n - 1) as f64 / (t_last - t_first) } else { f64::NAN };
    let processed = estimates.values().filter(|(_, _, s)| *s != wire::MotionStatus::Failed as u32).count();
    let axis = |a: usize| {
        let s = stats(&residual[a]);
        json!({"mean": s["mean"], "sd": s["sd"]})
    };
    let speeds: Vec<Value> = by_speed
        .iter()
        .map(|(&k, rels)| {
            let axis = |a: usize| {
                let s = stats(&rels.iter().map(|r| r[a].abs()).collect::<Vec<_>>());
                json!({"mean": s["mean"], "sd": s["sd"]})
            };
            let norm = stats(&rels.iter().map(|r| (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt()).collect::<Vec<_>>());
            json!({"speed_mm_s": k as f64 / 1000.0, "lateral": axis(0), "elevational": axis(1), "axial": axis(2), "norm": norm})
        })
        .collect();
    let arm = arm_limits(run_dir, cfg);
    let events = event_counts(run_dir);
    let plot_error = residual_plot(run_dir, &over_time, cfg).err().map(|e| e.to_string());
    let mut report = json!({
        "frames_acquired": acquired,
        "frames_without_row": acquired.saturating_sub(n as u64),
        "frames_dropped": skipped,
        "frames_not_reached": missing,
        "frames_late": summary.get("frames_late").cloned().unwrap_or(Value::Null),
        "frames_planned": planned,
        "volume_rate_hz": rate,
        "time_scale": cfg.run.time_scale,
        "tracking": cfg.tracking.enabled,
        "predictor": cfg.robot.predictor,
        "frames_processed": processed,
        "processed_fraction": if acquired > 0 { processed as f64 / acquired as f64 } else { 0.0 },
        "loop_latency_ms": percentiles(&latency_ms),
        "residual_mm": {
            "lateral": axis(0),
            "elevational": axis(1),
            "axial": axis(2),
            "norm": stats(&residual_norm),
            "frames_moving": residual_norm.len(),
        },
        "residual_by_speed": speeds,
        "arm": arm,
        "in_fov_fraction": if grid.is_some() && n > 0 { json!(in_fov as f64 / n as f64) } else { Value::Null },
        "estimate_error_mm": percentiles(&estimate_error),
        "commands": {"sent": sent, "held": held, "refused": refused},
        "events": events,
        "motion": {"profile": cfg.motion.profile, "direction": cfg.motion.direction, "speed_mm_s": cfg.motion.speed_mm_s, "range_mm": cfg.motion.range_mm},
        "acquire": summary,
        "cpu": cpu.map(|c| c.report(n as u64)),
    });
    if let Some(e) = plot_error {
        report["plot_error"] = json!(e);
    }
    report["beamformers"] = beamformers(run_dir);
    // A clean early end (record.when_full = end-run), and why.
    if let Some(why) = summary.get("ended_early").filter(|v| v.is_string()) {
        report["ended_early"] = why.clone();
    }
    // A replayed recording without the simulator's truth (an export, a real
    // scanner's data): the figures measured against the truth mean nothing.
    if summary.get("truth").and_then(Value::as_bool) == Some(false) {
        for key in ["residual_mm", "residual_by_speed", "in_fov_fraction", "estimate_error_mm"] {
            report[key] = Value::Null;
        }
        report["truth_note"] = json!("no ground truth in the replayed recording: residual, field-of-view and estimate-error figures are left out");
    }
    if let (Some(r), Some(e)) = (report.as_object_mut(), extra.as_object()) {
        for (k, v) in e {
            r.insert(k.clone(), v.clone());
        }
    }
    wire::records::write_reserved(&run_dir.join(REPORT_FILE), (serde_json::to_string_pretty(&report).expect("json") + "\n").as_bytes())?;
    Ok(report)
}

/// The arm's path against its limits, from `robot.csv` (the controller's
/// telemetry at its servo rate): the fastest speed and the largest
/// acceleration it reached, and whether both stayed within the configured
/// limits (a hair of tolerance for the discrete servo).
fn arm_limits(run_dir: &Path, cfg: &Pipeline) -> Value {
    let path = run_dir.join("robot.csv");
    let Ok(t) = Table::read(&path) else { return Value::Null };
    let (Ok(ct), Ok(vx), Ok(vy), Ok(vz)) = (t.column("t_ns", &path), t.column("vel_x", &path), t.column("vel_y", &path), t.column("vel_z", &path)) else {
        return Value::Null;
    };
    let (mut speed, mut accel) = (0.0f64, 0.0f64);
    let mut last: Option<(f64, [f64; 3])> = None;
    for r in &t.rows {
        let time = num(r, ct) * 1e-9;
        let v = [num(r, vx), num(r, vy), num(r, vz)];
        speed = speed.max((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt());
        if let Some((t0, v0)) = last {
            let dt = time - t0;
            if dt > 1e-6 {
                let dv = ((v[0] - v0[0]).powi(2) + (v[1] - v0[1]).powi(2) + (v[2] - v0[2]).powi(2)).sqrt();
                accel = accel.max(dv / dt);
            }
        }
        last = Some((time, v));
    }
    let (vmax, amax) = (cfg.robot.max_speed_mm_s, cfg.robot.max_accel_mm_s2);
    json!({
        "max_speed_mm_s": speed,
        "max_accel_mm_s2": accel,
        "speed_limit_mm_s": vmax,
        "accel_limit_mm_s2": amax,
        "within_limits": speed <= vmax * 1.001 && accel <= amax * 1.01,
        "samples": t.rows.len(),
    })
}

/// `residual.png`: the target's position in the probe frame relative to the
/// first frame, per axis, over the run (the paper's residual-motion figure).
fn residual_plot(run_dir: &Path, over_time: &[(f64, [f64; 3])], cfg: &Pipeline) -> Result<(), plot::PlotError> {
    use plot::{COLOURS, Series, line_plot};
    let axis =
        |a: usize, name: &str| Series { name: name.into(), points: over_time.iter().map(|(t, r)| (*t, r[a])).collect(), colour: COLOURS[a], markers: false };
    let title = format!(
        "Residual motion: {} {} at {} mm/s, tracking {}, predictor {}",
        cfg.motion.profile,
        match &cfg.motion.direction {
            wire::config::Direction::Named(n) => n.clone(),
            wire::config::Direction::Vector(v) => format!("{v:?}"),
        },
        cfg.motion.speed_mm_s,
        if cfg.tracking.enabled { "on" } else { "off" },
        cfg.robot.predictor
    );
    line_plot(
        &run_dir.join("residual.png"),
        &title,
        "time (s)",
        "target in the probe frame, from frame 0 (mm)",
        &[axis(0, "lateral"), axis(1, "elevational"), axis(2, "axial")],
    )
}
