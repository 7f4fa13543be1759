//! The recording of a whole run: every frame on disk with a good checksum,
//! readable after the scanner is killed, ended cleanly by a full disk, and
//! replayed through the pipeline as if it were live.

use std::process::Command;
use tests::*;

const RUN: [&str; 5] = ["run.duration_s=4", "motion.range_mm=5", "motion.speed_mm_s=5", "motion.start_delay_s=0.3", "run.seed=7"];

fn inspect(dir: &std::path::Path) -> serde_json::Value {
    let out = Command::new(bin_dir().join("acquire")).arg("inspect").arg(dir).output().unwrap();
    assert!(out.status.success(), "inspect failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn summary(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("acquire-summary.json")).unwrap()).unwrap()
}

#[test]
fn every_frame_is_recorded_with_the_truth_and_replays_through_the_pipeline() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("recording");
    // The paper's AM sequence (12 events a volume), in a narrow receive
    // window, the world 1.5 times slower than the wall clock.
    let am = ["sequence.kind=am", "sequence.receive_start_mm=19", "sequence.depth_mm=31", "run.time_scale=1.5"];
    let run = start(&repo().join("pipelines/demo.toml"), &dir.join("live"), &[&RUN[..], &am].concat());
    assert_eq!(run.code, 0, "{}", run.stderr);
    let s = summary(&run.run_dir);
    let acquired = s["frames_acquired"].as_u64().unwrap();
    let skipped = s["frames_skipped"].as_u64().unwrap();
    assert_eq!(acquired + skipped, 340, "{s}");
    assert!(acquired >= 320, "two cores keep up with AM in this window: {s}");
    // Every frame acquired is recorded; the only gaps are the counted skips.
    let i = inspect(&run.run_dir);
    assert_eq!(i["frames"].as_u64(), Some(acquired), "{i}");
    assert_eq!(i["checksums_ok"], true, "{i}");
    assert_eq!(i["frames_missing"].as_u64(), Some(skipped), "{i}");
    assert_eq!(i["sequence"]["events"].as_u64(), Some(12), "{i}");
    // World time at 85 Hz, wall time 1.5 times slower.
    let frames = std::fs::read_to_string(run.run_dir.join("acquire-frames.csv")).unwrap();
    let rows: Vec<Vec<f64>> = frames.lines().skip(1).map(|l| l.split(',').take(3).map(|v| v.parse().unwrap()).collect()).collect();
    let (a, b) = (&rows[0], &rows[rows.len() - 1]);
    let world_hz = (b[0] - a[0]) / (b[2] - a[2]);
    let wall_hz = (b[0] - a[0]) / ((b[1] - a[1]) * 1e-9);
    assert!((world_hz - 85.0).abs() < 0.01 && (wall_hz - 85.0 / 1.5).abs() < 0.5, "world {world_hz} Hz, wall {wall_hz} Hz");
    // Every bubble's truth, every frame.
    let truth = std::fs::read_to_string(run.run_dir.join("truth-bubbles.csv")).unwrap();
    let bubbles = s["bubbles"].as_u64().unwrap();
    assert!(bubbles > 20);
    assert_eq!(truth.lines().count() as u64 - 1, bubbles * acquired);

    // Exported to NumPy, then replayed through the same pipeline: the
    // later stages see the recorded frames and the truth they carry.
    let export = dir.join("export");
    let out = Command::new(bin_dir().join("acquire")).args(["export"]).arg(&run.run_dir).args(["--frames", "10..20", "--out"]).arg(&export).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (_, shape) = formats::read_npy_i16(&export.join("rf.npy")).unwrap();
    assert_eq!(shape.len(), 4);
    assert_eq!(shape[1..], [12, i["sequence"]["channels"].as_u64().unwrap() as usize, i["sequence"]["samples"].as_u64().unwrap() as usize]);
    assert!(shape[0] <= 10 && shape[0] >= 8, "frames 10..20 that were acquired: {shape:?}");
    let replay = start(&repo().join("pipelines/demo.toml"), &dir.join("replay"), &["run.duration_s=4", &format!("replay.from={}", run.run_dir.display())]);
    assert_eq!(replay.code, 0, "{}", replay.stderr);
    let r = summary(&replay.run_dir);
    assert_eq!(r["frames_acquired"].as_u64(), Some(acquired), "{r}");
    assert_eq!(r["frames_skipped"].as_u64(), Some(0));
    assert_eq!(r["truth"], true);
    let report = replay.report();
    assert!(report["frames_processed"].as_u64().unwrap() > 20, "the later stages ran on the recording: {report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_killed_scanner_leaves_a_readable_recording_and_a_full_disk_stops_only_the_recording() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("recording-faults");
    // kill -9 in the middle of the acquisition.
    let run = spawn_start(&repo().join("pipelines/demo.toml"), &dir.join("killed"), &RUN);
    run.ready();
    std::thread::sleep(std::time::Duration::from_millis(1200));
    run.signal("acquire", libc::SIGKILL);
    let killed = run.finish();
    assert_ne!(killed.code, 0, "a run whose scanner died fails");
    let i = inspect(&killed.run_dir);
    let frames = i["frames"].as_u64().unwrap();
    assert!(frames > 40 && frames < 340, "{i}");
    assert_eq!(i["checksums_ok"], true, "every indexed frame is whole: {i}");

    // A cap of 0.2 GB stands for a disk that fills: by default the
    // recording stops and acquisition and tracking go on.
    let full = start(&repo().join("pipelines/demo.toml"), &dir.join("full"), &[&RUN[..], &["record.max_gb=0.2"]].concat());
    assert_eq!(full.code, 0, "a full recording is not a failed run: {}", full.stderr);
    let i = inspect(&full.run_dir);
    let bytes = i["bytes"].as_u64().unwrap();
    assert!(bytes <= 200_000_000 && bytes > 150_000_000, "{i}");
    assert_eq!(i["checksums_ok"], true, "{i}");
    let s = summary(&full.run_dir);
    let recorded = i["frames"].as_u64().unwrap();
    assert_eq!(s["recording"]["frames"].as_u64(), Some(recorded), "{s}");
    assert_eq!(s["recording"]["stopped_at_frame"].as_u64(), Some(recorded), "{s}");
    assert!(s["recording"]["stopped"].as_str().unwrap().contains("record.max_gb"), "says why: {s}");
    let r = full.report();
    assert_eq!((r["outcome"].as_str(), r["frames_acquired"].as_u64()), (Some("completed"), Some(340)), "acquisition went on");
    let tracked_after = sent_frames(&full.run_dir).into_iter().filter(|&f| f > recorded).count();
    assert!(tracked_after > 100, "tracking went on after the recording stopped at frame {recorded}: {tracked_after} targets sent");
    let ev = events(&full.run_dir);
    let stop = ev.iter().find(|e| e.cause == "recording-stopped").unwrap_or_else(|| panic!("no recording-stopped event: {ev:?}"));
    assert_eq!((stop.frame, stop.action.as_str()), (Some(recorded), "keep tracking, unrecorded"));
    // The bubbles' truth stops with the recording: it covers every frame
    // recorded, and at most the half second of frames (42) that were on
    // their way to the disk when it stopped.
    let truth = std::fs::read_to_string(full.run_dir.join("truth-bubbles.csv")).unwrap();
    let truth_frames = (truth.lines().count() as u64 - 1) / s["bubbles"].as_u64().unwrap();
    assert!(truth_frames >= recorded && truth_frames <= recorded + 42, "the bubbles' truth of {truth_frames} frames, {recorded} recorded");

    // record.when_full = end-run: a clean stop, exit 0, the report says why.
    let ended = start(&repo().join("pipelines/demo.toml"), &dir.join("end-run"), &[&RUN[..], &["record.max_gb=0.2", "record.when_full=end-run"]].concat());
    assert_eq!(ended.code, 0, "{}", ended.stderr);
    assert!(ended.stderr.contains("ended early") && ended.stderr.contains("record.max_gb"), "says why it ended: {}", ended.stderr);
    let r = ended.report();
    let acquired = r["frames_acquired"].as_u64().unwrap();
    assert!(r["ended_early"].as_str().is_some_and(|w| w.contains("end-run")), "{}", r["ended_early"]);
    assert!(acquired < 340 && acquired >= inspect(&ended.run_dir)["frames"].as_u64().unwrap(), "{acquired} frames acquired");
    assert_eq!(inspect(&ended.run_dir)["checksums_ok"], true);

    // A cap that holds no frame is refused before anything starts.
    let refused = start(&repo().join("pipelines/demo.toml"), &dir.join("tiny"), &[&RUN[..], &["record.max_gb=0.0001"]].concat());
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert!(refused.stderr.contains("record.max_gb") && refused.stderr.contains("at least one frame"), "{}", refused.stderr);
    assert!(!dir.join("tiny").join("rf.bin").exists());
    let refused = start(&repo().join("pipelines/demo.toml"), &dir.join("bad"), &[&RUN[..], &["record.when_full=overwrite"]].concat());
    assert_eq!(refused.code, 2, "{}", refused.stderr);
    assert!(refused.stderr.contains("when_full") && refused.stderr.contains("keep-tracking"), "{}", refused.stderr);
    std::fs::remove_dir_all(&dir).ok();
}
