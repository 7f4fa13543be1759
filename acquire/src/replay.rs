//! Replay: a recording published as the scanner would publish it.
//!
//! Frames leave at the recorded spacing (or `replay.rate_hz`) from absolute
//! deadlines, `scanner.transfer_ms` after their acquisition time as a live
//! scanner's do: each frame is read, checked and copied ahead of that time
//! (by the longest this took lately, [`acquire::schedule::Lead`]), so the
//! disk's and the copy's time is not loop latency. They carry the probe
//! pose they were acquired with and, when the
//! source folder has it, the simulator's truth; a frame whose checksum
//! fails is skipped and counted, never published. Every later stage runs on
//! them exactly as on live data.

use acquire::recording::Recording;
use iceoryx2::port::update_connections::UpdateConnections;
use std::collections::HashMap;
use std::path::Path;
use wire::clock::{now_ns, sleep_until_ns};
use wire::run::RunContext;
use wire::{ProbeMm, RfHeader, SimTruth, WorldMm};

/// The truth columns of a source's `acquire-frames.csv`, by frame.
fn recorded_truth(dir: &Path) -> HashMap<u64, SimTruth> {
    let Ok(text) = std::fs::read_to_string(dir.join("acquire-frames.csv")) else { return HashMap::new() };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n);
    let cols: Option<Vec<usize>> =
        ["frame", "stage_x", "stage_y", "stage_z", "target_x", "target_y", "target_z", "stage_moving"].iter().map(|n| col(n)).collect();
    let Some(cols) = cols else { return HashMap::new() };
    lines
        .filter_map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let v: Vec<f64> = cols.iter().map(|&c| f.get(c)?.parse().ok()).collect::<Option<_>>()?;
            let truth = SimTruth { stage_mm: WorldMm([v[1], v[2], v[3]]), target_probe: ProbeMm([v[4], v[5], v[6]]), stage_moving: v[7] as u32, _reserved: 0 };
            Some((v[0] as u64, truth))
        })
        .collect()
}

pub fn run(ctx: &RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config;
    let from = Path::new(&cfg.replay.from);
    let recording = Recording::open(from)?;
    if recording.is_empty() {
        return Err(format!("{}: the recording holds no frames", from.display()).into());
    }
    let truth = recorded_truth(from);
    let seq = recording.sequence.clone();
    let frame_len = seq.frame_len();
    std::fs::write(ctx.path("sequence.json"), serde_json::to_string_pretty(&seq)?)?;

    let node = ctx.transport.node("acquire")?;
    let crate::ScannerPorts { rf, notify, sequence } = crate::ScannerPorts::open(&node, &seq)?;
    let mut csv = ctx.append_csv("acquire-frames.csv", crate::FRAMES_HEADER)?;
    ctx.ready()?;

    // The recorded spacing, or the asked rate.
    let first_ns = recording.frames[0].t_acq_ns;
    let offset_ns =
        |i: usize| -> u64 { if cfg.replay.rate_hz > 0.0 { (i as f64 * 1e9 / cfg.replay.rate_hz) as u64 } else { recording.frames[i].t_acq_ns - first_ns } };
    let t0 = now_ns() + 300_000_000;
    let transfer_ns = (cfg.scanner.transfer_ms * 1e6) as u64;
    let period_ns = if recording.len() > 1 { offset_ns(recording.len() - 1) as f64 / (recording.len() - 1) as f64 } else { 1e9 / seq.volume_rate_hz };
    // The first frames' reads start a whole interval ahead; then as long
    // ahead as they took lately.
    let mut lead = acquire::schedule::Lead::new(period_ns / 1.5, period_ns);
    ctx.log(format!("replaying {} frames of {} ({:.1} MB each)", recording.len(), from.display(), frame_len as f64 * 2e-6));
    let (mut published, mut bad, mut stopped) = (0u64, Vec::new(), false);
    for i in 0..recording.len() {
        let entry = recording.frames[i];
        let t_acq = t0 + offset_ns(i);
        let t_publish = t_acq + transfer_ns;
        sleep_until_ns(t_publish.saturating_sub(lead.lead_ns()));
        if wire::iox::asked_to_stop(&node) {
            stopped = true;
            break;
        }
        let start = now_ns();
        if !recording.check(i) {
            bad.push(entry.frame);
            continue;
        }
        let data = recording.frame(i)?;
        let mut sample = rf.loan_slice_uninit(frame_len)?;
        let truth =
            truth.get(&entry.frame).copied().unwrap_or(SimTruth { stage_mm: WorldMm::ZERO, target_probe: ProbeMm::ZERO, stage_moving: 0, _reserved: 0 });
        *sample.user_header_mut() = RfHeader {
            frame: entry.frame,
            t_acq_ns: t_acq,
            t_published_ns: 0,
            sequence_id: seq.id,
            n_events: seq.events.len() as u32,
            n_channels: seq.n_channels,
            n_samples: seq.n_samples,
            skipped_deadlines: bad.len() as u32,
            probe_pose: entry.probe_pose,
            truth,
        };
        let mut sample = sample.write_from_slice(&data);
        lead.took((now_ns() - start) as f64);
        sleep_until_ns(t_publish);
        sample.user_header_mut().t_published_ns = now_ns();
        sample.send()?;
        notify.notify()?;
        // A stage that starts late gets the descriptor from history.
        sequence.update_connections()?;
        published += 1;
        // A replayed frame is not synthesised, and the stage's cruise speed
        // is not in the recording: both 0.
        crate::FrameLine {
            frame: entry.frame,
            t_acq_ns: t_acq,
            t_s: offset_ns(i) as f64 * 1e-9,
            pose: entry.probe_pose,
            truth,
            stage_cruise_mm_s: 0.0,
            synth_ms: 0.0,
            late_ms: now_ns().saturating_sub(t_publish) as f64 * 1e-6,
        }
        .write_to(&mut csv);
        wire::run::progressed();
    }
    drop(csv);
    let summary = serde_json::json!({
        "replayed_from": from.display().to_string(),
        "frames_planned": recording.len(),
        "frames_acquired": published,
        "frames_skipped": bad.len(),
        "bad_frames": bad,
        "frames_late": 0,
        "stopped_early": stopped,
        "t0_ns": t0,
        "volume_rate_hz": if cfg.replay.rate_hz > 0.0 { cfg.replay.rate_hz } else { seq.volume_rate_hz },
        "rf_bytes_per_frame": frame_len * 2,
        "truth": !truth.is_empty(),
    });
    std::fs::write(ctx.path("acquire-summary.json"), serde_json::to_string_pretty(&summary)?)?;
    ctx.log(format!("{published} frames replayed, {} skipped for a bad checksum", bad.len()));
    Ok(())
}
