//! The GPU beamformer as the pipeline's stage, on whatever adapter the
//! machine has (in CI Mesa's lavapipe, a Vulkan device in software: slow,
//! so few frames are processed, but none may be dropped or wrong): a run
//! with `beamform.device = "gpu"`, a live swap from the CPU to the GPU, and
//! a GPU lost mid-run, after which the restarted beamformer is the CPU's.

use std::time::Duration;
use tests::{ONE_RUN_AT_A_TIME, events, started_demo};

const RUN: [&str; 7] = [
    "run.duration_s=10",
    "motion.range_mm=10",
    "motion.speed_mm_s=5",
    "motion.start_delay_s=0.3",
    "motion.round_trips=2",
    "run.seed=7",
    "record.enabled=false",
];

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The report's beamformers, as (engine, adapter).
fn beamformers(r: &serde_json::Value) -> Vec<(String, String)> {
    let list = r["beamformers"].as_array().unwrap_or_else(|| panic!("no beamformers in the report: {r}"));
    list.iter().map(|b| (b["engine"].as_str().unwrap_or("").to_string(), b["adapter"].as_str().unwrap_or("").to_string())).collect()
}

#[test]
fn a_run_on_the_gpu_tracks_and_drops_nothing() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started_demo("gpu-run", &RUN, &["beamform.device=gpu"]).finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0);
    assert_eq!(num(&r["frames_dropped"]), 0.0, "the acquisition drops no frame");
    let engines = beamformers(&r);
    assert_eq!(engines.len(), 1, "{engines:?}");
    assert_eq!(engines[0].0, "gpu", "{engines:?}");
    // A software device forms few volumes (each core's time shared with
    // the scanner); what it forms is tracked on.
    let processed = num(&r["frames_processed"]);
    assert!(processed >= 20.0, "{processed} frames processed on {}", engines[0].1);
    assert!(num(&r["in_fov_fraction"]) >= 0.95, "{}", r["in_fov_fraction"]);
    assert_eq!(r["stage_restarts"]["beamform"], 0, "{}", r["stage_restarts"]);
    assert!(run.shm_leftovers().is_empty(), "shared memory left: {:?}", run.shm_leftovers());
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

#[test]
fn a_swap_to_the_gpu_whose_device_is_then_lost_comes_back_on_the_cpu() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started_demo("gpu-swap", &RUN, &[]);
    std::thread::sleep(Duration::from_millis(1500));
    let frame = run.status().and_then(|s| s["frames"]["last_commanded"].as_u64()).expect("a frame count");
    // The GPU beamformer replaces the CPU's while the run goes, and loses
    // its device 3 s later.
    let out = std::process::Command::new(tests::bin_dir().join("supervisor"))
        .arg("swap")
        .arg(&run.run_dir)
        .args(["beamform", "--", "--set", "beamform.device=gpu", "--inject-fault", "gpu-lost@3"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(reply["outcome"], "done", "{reply}");
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0);
    assert_eq!(num(&r["frames_dropped"]), 0.0, "the acquisition drops no frame");
    let engines = beamformers(&r);
    let names: Vec<&str> = engines.iter().map(|(e, _)| e.as_str()).collect();
    assert_eq!(names.len(), 3, "the CPU's, the GPU's, the CPU's again: {engines:?}");
    assert_ne!(names[0], "gpu");
    assert_eq!(names[1], "gpu", "{engines:?}");
    assert_ne!(names[2], "gpu", "after the loss the restart policy brings back a CPU beamformer: {engines:?}");
    assert_eq!(r["stage_restarts"]["beamform"], 1, "{}", r["stage_restarts"]);
    // The handover's gap, as tests/faults.rs measures the CPU's (the GPU
    // compiles its shaders after it takes over; on lavapipe its cadence is
    // its own).
    let sent = tests::sent_frames(&run.run_dir);
    let longest = |from: u64, to: u64| sent.windows(2).filter(|w| w[1] > from && w[0] < to).map(|w| w[1] - w[0]).max().unwrap_or(0);
    eprintln!(
        "swap to the GPU at frame {frame}: longest gap between targets in the second after it, {} frames (in the second before, {})",
        longest(frame, frame + 85),
        longest(frame.saturating_sub(85), frame)
    );
    let ev = events(&run.run_dir);
    assert!(ev.iter().any(|e| e.cause == "stage-swapped"), "{ev:?}");
    let log = std::fs::read_to_string(run.run_dir.join("logs/beamform.log")).unwrap();
    assert!(log.contains("losing the GPU") && log.contains("the device was lost"), "the stage says why it ended:\n{log}");
    assert!(log.contains("beamforming on the CPU"), "{log}");
    assert!(run.run_dir.join("beamform-gpu-failed.json").exists());
    // The arm held and tracking came back.
    assert!(num(&r["in_fov_fraction"]) >= 0.95, "{}", r["in_fov_fraction"]);
    assert!(run.shm_leftovers().is_empty(), "shared memory left: {:?}", run.shm_leftovers());
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

/// `supervisor start` on a machine whose Vulkan loader finds no driver (the
/// loader told to read a list of none).
fn start_without_a_gpu(name: &str, device: &str, duration_s: &str) -> tests::Run {
    let dir = tests::scratch_dir(name);
    let run_dir = dir.join("run");
    let out = std::process::Command::new(tests::bin_dir().join("supervisor"))
        .arg("start")
        .arg(tests::repo().join("pipelines/demo.toml"))
        .arg("--out")
        .arg(&run_dir)
        .arg("--quiet")
        .args(["--set", &format!("beamform.device={device}"), "--set", &format!("run.duration_s={duration_s}"), "--set", "record.enabled=false"])
        .env("VK_ICD_FILENAMES", dir.join("no-drivers.json"))
        .env("VK_DRIVER_FILES", dir.join("no-drivers.json"))
        .output()
        .unwrap();
    tests::Run { code: out.status.code().unwrap_or(-1), stderr: String::from_utf8_lossy(&out.stderr).into_owned(), run_dir }
}

#[test]
fn asking_for_the_gpu_where_there_is_none_is_refused_at_start_and_auto_runs_on_the_cpu() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let refused = start_without_a_gpu("gpu-none", "gpu", "3");
    assert_ne!(refused.code, 0, "started without a GPU: {}", refused.stderr);
    assert!(
        refused.stderr.contains("beamform.device = \"gpu\"") && refused.stderr.contains("no GPU adapter found (Vulkan, Metal or DX12)"),
        "the refusal says what was looked for: {}",
        refused.stderr
    );
    assert!(!refused.run_dir.join("logs/beamform.log").exists(), "no stage was started");
    let _ = std::fs::remove_dir_all(refused.run_dir.parent().unwrap());

    let auto = start_without_a_gpu("gpu-auto", "auto", "3");
    assert_eq!(auto.code, 0, "{}", auto.stderr);
    let r = auto.report();
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    assert_eq!(beamformers(&r).iter().map(|(_, adapter)| adapter.as_str()).collect::<Vec<_>>(), ["cpu"]);
    let log = std::fs::read_to_string(auto.run_dir.join("logs/beamform.log")).unwrap();
    assert!(log.contains("auto: no hardware GPU found"), "auto says it fell back:\n{log}");
    assert!(auto.shm_leftovers().is_empty(), "shared memory left: {:?}", auto.shm_leftovers());
    let _ = std::fs::remove_dir_all(auto.run_dir.parent().unwrap());
}
