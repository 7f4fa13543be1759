//! Faults injected into real pipelines, each outcome judged from the run
//! folder: the arm never leaves its safe workspace, what must stop comes to
//! rest within its bound, no acquired frame is lost while `acquire` lives,
//! restarted stages resume tracking, and nothing is left behind.

use std::time::{Duration, Instant};
use tests::{CompetingJob, ONE_RUN_AT_A_TIME, Running, arm_samples, events, still_running};

/// 10 s at 85 Hz: two round trips of 10 mm at 5 mm/s.
/// The recording has its own tests (tests/recording.rs); these runs keep
/// the disk out of the timing of the faults.
const RUN: [&str; 7] = [
    "run.duration_s=10",
    "motion.range_mm=10",
    "motion.speed_mm_s=5",
    "motion.start_delay_s=0.3",
    "motion.round_trips=2",
    "run.seed=5",
    "record.enabled=false",
];

/// A moment within `[0, spread_ms)`, different on every test run (the
/// faults land at a random point of the loop, not a chosen one).
fn jitter(spread_ms: u64) -> Duration {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos() as u64;
    Duration::from_millis((nanos ^ (nanos >> 7)) % spread_ms)
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64
}

/// Milliseconds from `since_unix_ms` to the first event of `cause` whose
/// outcome starts with `outcome`: how long the supervisor took to notice.
fn detected_after(ev: &[wire::events::Event], cause: &str, outcome: &str, since_unix_ms: u64) -> u64 {
    let e = ev
        .iter()
        .find(|e| e.cause == cause && e.outcome.starts_with(outcome) && e.unix_ms + 1 >= since_unix_ms)
        .unwrap_or_else(|| panic!("no {cause} event: {ev:?}"));
    e.unix_ms.saturating_sub(since_unix_ms)
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The frame the loop had reached, from the run's status.
fn frame_now(run: &Running) -> u64 {
    run.status().and_then(|s| s["frames"]["last_commanded"].as_u64()).expect("a frame count")
}

/// The first frame after `after` for which the robot stage sent a target.
fn first_sent_after(run_dir: &std::path::Path, after: u64) -> Option<u64> {
    tests::sent_frames(run_dir).into_iter().filter(|&f| f > after).min()
}

/// Every telemetry sample inside the safe workspace (centred on the first).
fn assert_arm_within_workspace(run_dir: &std::path::Path) {
    let samples = arm_samples(run_dir);
    assert!(samples.len() > 1000, "telemetry recorded");
    let c = samples[0].actual_mm;
    let half = [50.0, 50.0, 5.0];
    for s in &samples {
        for a in 0..3 {
            assert!((s.actual_mm[a] - c[a]).abs() <= half[a], "the arm left the workspace: {s:?}");
        }
    }
}

/// A fresh run of `RUN` plus `extra`, going (every stage ready).
fn started(name: &str, extra: &[&str]) -> Running {
    tests::started_demo(name, &RUN, extra)
}

/// What every fault must leave: the arm inside its workspace all along,
/// nothing running, nothing in /dev/shm; then the test's folder goes.
fn assert_safe_and_clean(run: &tests::Run) {
    assert_arm_within_workspace(&run.run_dir);
    assert_nothing_left(run);
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

fn assert_nothing_left(run: &tests::Run) {
    assert!(run.shm_leftovers().is_empty(), "shared memory left: {:?}", run.shm_leftovers());
    assert!(!still_running("target/", &run.run_dir), "a stage outlived its run");
    assert!(!run.run_dir.join("control.sock").exists(), "the control socket is removed");
}

/// Signals each stage at its moment (seconds after the run got going, plus
/// up to 0.7 s at random); then, from the run folder: every frame acquired,
/// each stage restarted once after the supervisor noticed (`cause`) within
/// `notice_ms`, tracking back within `back_frames`. Returns the report.
fn signal_stages(name: &str, signal: i32, plan: &[(&'static str, f64)], cause: &str, notice_ms: u64, back_frames: u64) -> serde_json::Value {
    let run = started(name, &[]);
    let t0 = Instant::now();
    let mut faults = Vec::new();
    for &(stage, at_s) in plan {
        let at = Duration::from_secs_f64(at_s) + jitter(700);
        std::thread::sleep(at.saturating_sub(t0.elapsed()));
        let frame = frame_now(&run);
        let at_ms = unix_ms();
        run.signal(stage, signal);
        faults.push((stage, frame, at_ms));
    }
    // Where the CPU goes, live: the scanner's share of the machine.
    let live = run.status().expect("the run's status");
    assert!(num(&live["cpu"]["cores"]) >= 1.0 && num(&live["cpu"]["stages"]["acquire"]["share"]) > 0.0, "{}", live["cpu"]);
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(r["outcome"], "completed");
    assert_eq!(num(&r["frames_acquired"]), 850.0, "every frame acquired: {}", r["acquire"]);
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    let ev = events(&run.run_dir);
    for (stage, frame, at_ms) in &faults {
        assert_eq!(r["stage_restarts"][stage], 1, "{stage} restarted once: {}", r["stage_restarts"]);
        let detect_ms = detected_after(&ev, cause, stage, *at_ms);
        assert!(detect_ms < notice_ms, "{stage}: noticed after {detect_ms} ms");
        let back = first_sent_after(&run.run_dir, *frame).unwrap_or_else(|| panic!("tracking never resumed after {stage} at frame {frame}"));
        eprintln!(
            "fault: signal {signal} to {stage} at frame {frame}: detected after {detect_ms} ms; tracking again at frame {back} ({} frames)",
            back - frame
        );
        assert!(back - frame <= back_frames, "{stage}: tracking back {} frames after the fault", back - frame);
    }
    assert!(num(&r["in_fov_fraction"]) >= 0.99, "the landmark stayed in view: {}", r["in_fov_fraction"]);
    assert_eq!(num(&r["safety"]["samples_outside_workspace"]), 0.0);
    assert_safe_and_clean(&run);
    r
}

#[test]
fn killed_processing_stages_are_restarted_and_tracking_resumes_without_losing_a_frame() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    signal_stages("kill-stages", libc::SIGKILL, &[("beamform", 1.5), ("register", 3.5), ("robot", 5.5)], "stage-exited", 250, 40);
}

#[test]
fn hung_processing_stages_are_found_killed_and_restarted() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // 100 ms (9 frames) of the time to tracking is the hang timeout itself.
    let r = signal_stages("hang-stages", libc::SIGSTOP, &[("beamform", 1.5), ("register", 4.5)], "stage-hung", 400, 60);
    assert_eq!(r["stage_hangs"], 2, "{r}");
}

#[test]
fn a_stage_paused_briefly_and_continued_goes_on_without_a_restart() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // SIGSTOP then SIGCONT within the hang timeout (a debugger's break, a
    // job-control pause): the interrupted wait is not a request to end.
    let run = started("pause-stages", &[]);
    for stage in ["beamform", "register", "robot", "acquire", "robot-sim", "console"] {
        std::thread::sleep(Duration::from_millis(1100) + jitter(300));
        run.signal(stage, libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(30));
        run.signal(stage, libc::SIGCONT);
    }
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(
        r["stage_restarts"],
        serde_json::json!({"acquire": 0, "beamform": 0, "console": 0, "register": 0, "robot": 0, "robot-sim": 0}),
        "{}",
        r["stage_restarts"]
    );
    assert_eq!((num(&r["frames_acquired"]), num(&r["frames_dropped"])), (850.0, 0.0));
    let ev = events(&run.run_dir);
    assert!(!ev.iter().any(|e| e.cause.starts_with("stage-")), "no stage ended, hung or stalled: {ev:?}");
    assert_eq!(num(&r["safety"]["estops"]), 0.0, "{}", r["safety"]);
    assert_safe_and_clean(&run);
}

#[test]
fn behind_a_competing_job_on_every_core_only_the_stopped_stage_is_taken_for_hung() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The stages run above the job (the scanner first, then the loop); where
    // they may not, they run below it, starved now and then: a starved
    // stage is waited for, a stopped one is killed and restarted.
    let job = CompetingJob::on_every_core();
    let r = signal_stages("loaded", libc::SIGSTOP, &[("beamform", 2.5)], "stage-hung", 400, 60);
    drop(job);
    assert_eq!(r["stage_hangs"], 1, "only the stopped beamformer: {r}");
    assert_eq!(r["stage_restarts"]["register"], 0, "{}", r["stage_restarts"]);
    assert_eq!(r["stage_restarts"]["robot"], 0, "{}", r["stage_restarts"]);
    let other = num(&r["cpu"]["other"]["share"]);
    eprintln!("competing job: {:.2} of the machine; priorities {}", other, r["priorities"]);
    assert!(other > 0.05, "the job ran beside the stages: {}", r["cpu"]);
}

#[test]
fn a_stage_whose_loop_deadlocks_while_its_heartbeat_goes_on_is_found_and_restarted() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("stall", &["stages.register.args=[\"--stall-after\", \"2\"]"]).finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    assert_eq!(r["stage_stalls"], 1, "{r}");
    assert_eq!(r["stage_hangs"], 0, "its heartbeat went on: not a hang");
    assert_eq!(r["stage_restarts"]["register"], 1);
    let ev = events(&run.run_dir);
    let e = ev.iter().find(|e| e.cause == "stage-stalled").unwrap_or_else(|| panic!("{ev:?}"));
    eprintln!("fault: register loop deadlocked: {}", e.outcome);
    // The new register measures against the same reference as the old one,
    // so the arm brings the target back to where it was held before.
    let log = std::fs::read_to_string(run.run_dir.join("logs/register.log")).unwrap();
    assert!(log.contains("taken over from register-reference.f32"), "{log}");
    assert!(num(&r["estimate_error_mm"]["p50"]) < 0.05, "{}", r["estimate_error_mm"]);
    assert!(num(&r["in_fov_fraction"]) >= 0.9, "{}", r["in_fov_fraction"]);
    assert_safe_and_clean(&run);
}

#[test]
fn a_stage_slow_to_exit_once_its_work_is_done_has_the_stop_timeout_and_not_the_hang_timeout() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Its heartbeats stop on the way out and the process lingers, as an exit
    // held by a slow disk does (seen: the scanner's last log lines, 100 ms
    // after its last beat): 5 hang timeouts, well within run.stop_timeout_s.
    let run = started("slow-exit", &["run.duration_s=3", "stages.acquire.args=[\"--slow-exit\", \"0.5\"]"]).finish();
    assert_eq!(run.code, 0, "{}\nevents: {:#?}", run.stderr, events(&run.run_dir));
    let r = run.report();
    assert_eq!(r["outcome"], "completed", "{r}");
    assert_eq!((r["stage_hangs"].as_u64(), r["stage_exit_codes"]["acquire"].as_i64()), (Some(0), Some(0)), "{r}");
    assert_eq!((num(&r["frames_acquired"]), num(&r["frames_dropped"])), (255.0, 0.0), "{}", r["acquire"]);
    assert_safe_and_clean(&run);

    // One that does not end within run.stop_timeout_s of saying so is hung:
    // killed, and the run says so; what it recorded is kept.
    let run = started("no-exit", &["run.duration_s=3", "run.stop_timeout_s=1", "stages.acquire.args=[\"--slow-exit\", \"20\"]"]).finish();
    assert_ne!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert!(r["outcome"].as_str().is_some_and(|o| o.starts_with("failed: acquire exited with code 137")), "{r}");
    assert_eq!(r["stage_hangs"], 1, "{r}");
    let ev = events(&run.run_dir);
    let hung = ev.iter().find(|e| e.cause == "stage-hung").unwrap_or_else(|| panic!("{ev:?}"));
    assert!(hung.outcome.starts_with("acquire") && hung.outcome.contains("has not exited (run.stop_timeout_s)"), "{hung:?}");
    let waited_ms: f64 = hung.outcome.split(" ms ago").next().and_then(|h| h.rsplit(' ').next()).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    assert!((1000.0..2000.0).contains(&waited_ms), "killed {waited_ms} ms after it said its work was done: {hung:?}");
    assert_eq!(num(&r["frames_acquired"]), 255.0, "{}", r["acquire"]);
    assert_safe_and_clean(&run);
}

#[test]
fn a_beamformer_swapped_during_tracking_takes_over_without_a_gap() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("swap", &[]);
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let old_pid = run.pid("beamform");
    let frame = frame_now(&run);
    let supervisor = |args: &[&str]| std::process::Command::new(tests::bin_dir().join("supervisor")).args(args).arg(&run.run_dir).output().unwrap();
    let swap = |extra: &[&str]| {
        let mut c = std::process::Command::new(tests::bin_dir().join("supervisor"));
        c.arg("swap").arg(&run.run_dir).args(extra);
        c.output().unwrap()
    };
    let out = swap(&["beamform"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(reply["outcome"], "done", "{reply}");
    let new_pid = run.pid("beamform");
    assert_ne!(new_pid, old_pid);
    // What cannot be swapped is refused, and says why.
    let refused = swap(&["robot"]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("two control stages would drive one arm"));
    let missing = swap(&["register", "--exec", "no-such-registration"]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no such executable"));
    assert!(supervisor(&["status"]).status.success());
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0);
    assert_eq!(num(&r["frames_dropped"]), 0.0, "the acquisition drops no frame");
    assert!(num(&r["in_fov_fraction"]) >= 0.99);
    // Tracking goes on through the handover: no long gap between targets sent.
    let sent = tests::sent_frames(&run.run_dir);
    let longest = |from: u64, to: u64| sent.windows(2).filter(|w| w[1] > from && w[0] < to).map(|w| w[1] - w[0]).max().unwrap_or(0);
    let (gap, usual) = (longest(frame, frame + 85), longest(frame.saturating_sub(85), frame));
    eprintln!("fault: beamformer swap at frame {frame}: longest gap between targets in the second after it, {gap} frames (in the second before, {usual})");
    // The cadence of targets is the beamformer's (slower on a loaded
    // machine); the handover may add the new process's take-over of the
    // grid (under 100 ms), no more.
    assert!(gap <= usual.max(4) + 8, "tracking paused {gap} frames during the swap, against {usual} before it");
    assert!(events(&run.run_dir).iter().any(|e| e.cause == "stage-swapped"));
    assert_safe_and_clean(&run);
}

/// A run whose robot stage commits `fault` 2 s after it starts.
fn run_with_robot_fault(name: &str, fault: &str) -> tests::Run {
    let args = format!("stages.robot.args=[\"--inject-fault\", \"{fault}@2\"]");
    let run = started(name, &[&args]).finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    run
}

#[test]
fn a_robot_stage_whose_targets_level_1_keeps_refusing_is_killed_and_restarted() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = run_with_robot_fault("refused", "refused-targets");
    let r = run.report();
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    assert_eq!(num(&r["safety"]["robot_kills"]), 1.0, "{}", r["safety"]);
    assert_eq!(r["stage_restarts"]["robot"], 1);
    let ev = events(&run.run_dir);
    assert!(ev.iter().any(|e| e.safety_level == 1 && e.cause == "robot-refused-repeatedly"), "{ev:?}");
    // Every refusal the supervisor counted is in the records, the last
    // one included (written before it was published).
    assert!(num(&r["commands"]["refused"]) >= 10.0, "{}", r["commands"]);
    // The restarted stage tracks again, and nothing refused reached the arm.
    assert!(num(&r["in_fov_fraction"]) >= 0.95, "{}", r["in_fov_fraction"]);
    assert_safe_and_clean(&run);
}

#[test]
fn a_target_past_level_1_is_refused_by_the_controller_which_stops_the_arm() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = run_with_robot_fault("out-of-bounds", "out-of-bounds");
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0, "acquisition goes on");
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    // Level 2 refused the target and stopped the arm; it stays stopped
    // (out of safe space, a person resets it), inside the workspace.
    let samples = arm_samples(&run.run_dir);
    let last = samples.last().unwrap();
    assert_eq!(last.state, 20, "the controller latched its safe-space stop: {last:?}");
    assert_eq!(last.speed(), 0.0);
    assert_arm_within_workspace(&run.run_dir);
    let log = std::fs::read_to_string(run.run_dir.join("logs/robot.log")).unwrap();
    assert!(log.contains("20020"), "the controller's refusal is in the robot stage's log");
    assert_nothing_left(&run);
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

#[test]
fn a_nan_target_and_a_cut_motion_connection_end_in_a_restart_and_tracking() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    for fault in ["nan", "drop-connection"] {
        let run = run_with_robot_fault(fault, fault);
        let r = run.report();
        assert_eq!(num(&r["frames_dropped"]), 0.0, "{fault}");
        assert_eq!(r["stage_restarts"]["robot"], 1, "{fault}: {}", r["stage_restarts"]);
        assert!(num(&r["in_fov_fraction"]) >= 0.95, "{fault}: {}", r["in_fov_fraction"]);
        let exited = events(&run.run_dir).into_iter().find(|e| e.cause == "stage-exited" && e.outcome.starts_with("robot ")).expect("the robot stage ended");
        eprintln!("fault: {fault}: {}", exited.outcome);
        assert_safe_and_clean(&run);
    }
}

#[test]
fn a_killed_scanner_ends_the_run_with_its_records_and_the_arm_at_rest() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("kill-acquire", &[]);
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let frame = frame_now(&run);
    run.signal("acquire", libc::SIGKILL);
    let run = run.finish();
    assert_eq!(run.code, 1, "{}", run.stderr);
    let r = run.report();
    assert!(r["outcome"].as_str().unwrap().starts_with("failed: acquire exited with code 137"), "{}", r["outcome"]);
    // What was acquired up to the kill is recorded, line by line.
    let frames = std::fs::read_to_string(run.run_dir.join("acquire-frames.csv")).unwrap();
    let recorded = frames.lines().count() as u64 - 1;
    assert!(recorded >= frame && recorded < 850, "{recorded} frames recorded, the loop had reached {frame}");
    assert_eq!(num(&r["frames_acquired"]), recorded as f64);
    let samples = arm_samples(&run.run_dir);
    assert_eq!(samples.last().unwrap().speed(), 0.0, "the arm is at rest when the run ends");
    assert_safe_and_clean(&run);
}

#[test]
fn a_missing_stage_whose_policy_is_stop_stops_the_arm_and_tracking_resumes_when_it_is_back() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("while-missing", &["stages.register.while_missing=stop", "stages.register.restart_backoff_ms=500"]);
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let frame = frame_now(&run);
    run.signal("register", libc::SIGKILL);
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    let ev = events(&run.run_dir);
    assert!(ev.iter().any(|e| e.cause == "stage-missing" && e.outcome.contains("controlled stop")), "{ev:?}");
    assert!(ev.iter().any(|e| e.cause == "tracking-reentered" && e.stage == "robot"), "{ev:?}");
    // The arm stood still while the stage was missing (half a second of
    // back-off), then followed again.
    let samples = arm_samples(&run.run_dir);
    let still = samples.windows(2).filter(|w| w[0].speed() == 0.0 && w[0].state == 33).count();
    assert!(still > 200, "the arm rested at standby while register was missing ({still} ms)");
    let back = first_sent_after(&run.run_dir, frame).expect("tracking resumed");
    eprintln!("fault: SIGKILL register with while_missing = stop at frame {frame}: tracking again at frame {back}");
    assert!(num(&r["in_fov_fraction"]) >= 0.95, "{}", r["in_fov_fraction"]);
    assert_safe_and_clean(&run);
}

#[test]
fn an_estop_during_a_move_brings_the_arm_to_rest_within_its_bound_and_acquisition_goes_on() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("estop", &[]);
    // The run's control socket, shared memory and iceoryx2 folder are the user's alone.
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: &std::path::Path| std::fs::metadata(p).map(|m| m.permissions().mode() & 0o777).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(mode(&run.run_dir.join("control.sock")), 0o600);
    let cfg = std::fs::read_to_string(run.run_dir.join("pipeline.toml")).unwrap();
    let field = |k: &str| cfg.lines().find_map(|l| l.strip_prefix(&format!("{k} = "))).unwrap().trim_matches('"').to_string();
    assert_eq!(mode(std::path::Path::new(&field("iox_root"))), 0o700);
    let prefix = field("iox_prefix");
    let shm: Vec<_> = std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&prefix)).collect();
    assert!(!shm.is_empty());
    for f in &shm {
        assert_eq!(mode(&f.path()) & 0o077, 0, "{} is open to others", f.path().display());
    }
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let at_ms = unix_ms();
    let out = std::process::Command::new(tests::bin_dir().join("supervisor")).arg("estop").arg(&run.run_dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0, "acquisition goes on through an e-stop");
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    assert_eq!(num(&r["safety"]["estops"]), 1.0);
    let rest_ms = num(&r["safety"]["longest_estop_to_rest_ms"]);
    assert!(rest_ms > 0.0 && rest_ms <= 60.0, "at rest {rest_ms} ms after the e-stop (bound 60 ms)");
    let ev = events(&run.run_dir);
    let detect_ms = detected_after(&ev, "estop-requested", "", at_ms);
    eprintln!("fault: supervisor estop during the move: e-stop sent {detect_ms} ms after the request; at rest {rest_ms:.1} ms after it");
    // From the controller's own record: once at rest in the e-stop, it never moves again.
    let samples = arm_samples(&run.run_dir);
    let first = samples.iter().position(|s| s.state == 5).expect("the e-stop is in the telemetry");
    let rest = samples[first..].iter().position(|s| s.speed() == 0.0).expect("comes to rest") + first;
    let still = samples[rest].actual_mm;
    assert!(samples[rest..].iter().all(|s| s.actual_mm == still && s.state == 5), "the arm stays put, latched");
    assert!(ev.iter().any(|e| e.safety_level == 3 && e.cause == "estop-requested"), "{ev:?}");
    assert!(ev.iter().any(|e| e.cause == "arm-unavailable" && e.stage == "robot"), "the robot stage holds, it does not die: {ev:?}");
    // Its records say the targets after the e-stop were held, not sent.
    let commands = std::fs::read_to_string(run.run_dir.join("robot-commands.csv")).unwrap();
    let held_by_arm = commands.lines().filter(|l| l.contains("ArmUnavailable")).count();
    assert!(held_by_arm > 50, "{held_by_arm} decisions recorded as held by the e-stopped arm");
    assert_eq!(r["stage_restarts"]["robot"], 0, "{}", r["stage_restarts"]);
    assert_safe_and_clean(&run);
}

#[test]
fn a_killed_controller_leaves_the_probe_where_it_was_and_acquisition_goes_on() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("kill-controller", &[]);
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let at_ms = unix_ms();
    run.signal("robot-sim", libc::SIGKILL);
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(num(&r["frames_acquired"]), 850.0, "{}", r["acquire"]);
    assert_eq!(num(&r["frames_dropped"]), 0.0);
    let ev = events(&run.run_dir);
    assert!(ev.iter().any(|e| e.safety_level == 4 && e.cause == "controller-ended"), "{ev:?}");
    let detect_ms = detected_after(&ev, "controller-ended", "", at_ms);
    assert!(detect_ms < 250, "the controller's end noticed after {detect_ms} ms");
    eprintln!("fault: SIGKILL robot-sim: detected after {detect_ms} ms; the arm stopped at once (no power)");
    // The probe stays where the arm was: the scanner's pose freezes.
    let text = std::fs::read_to_string(run.run_dir.join("acquire-frames.csv")).unwrap();
    let probe: Vec<[f64; 3]> = text
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').skip(6).take(3).map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2]]
        })
        .collect();
    let last = *probe.last().unwrap();
    let frozen = probe.iter().rev().take_while(|p| **p == last).count();
    assert!(frozen > 300, "the probe stays put after the controller ended ({frozen} frames)");
    assert_safe_and_clean(&run);
}

#[test]
fn when_the_supervisor_and_the_robot_stage_die_the_watchdog_stops_the_arm_and_nothing_is_left() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("kill-supervisor", &[]);
    std::thread::sleep(Duration::from_millis(2000) + jitter(1000));
    let run_dir = run.run_dir.clone();
    // The robot stage dies with it: nothing stops the arm but the
    // controller's own watchdog.
    let killed_ns = wire::clock::now_ns();
    run.signal("robot", libc::SIGKILL);
    let mut child = run.child;
    child.kill().unwrap();
    child.wait().unwrap();
    let until = Instant::now() + Duration::from_secs(8);
    while still_running("target/", &run_dir) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(!still_running("target/", &run_dir), "the stages end with their supervisor");
    let samples = arm_samples(&run_dir);
    let last = samples.last().unwrap();
    assert_eq!(last.speed(), 0.0, "the controller ended only with the arm at rest: {last:?}");
    let log = std::fs::read_to_string(run_dir.join("logs/robot-sim.log")).unwrap();
    assert!(log.contains(" 1 watchdog stops"), "the watchdog stopped the arm:\n{log}");
    let moving_until = samples.iter().rev().find(|s| s.speed() > 0.0).map_or(killed_ns, |s| s.t_ns);
    eprintln!(
        "fault: SIGKILL robot and supervisor: the arm at rest {:.0} ms later (watchdog {} ms)",
        moving_until.saturating_sub(killed_ns) as f64 * 1e-6,
        500
    );
    assert_arm_within_workspace(&run_dir);
    // The scanner's record is whole up to its end (one line per frame).
    let frames = std::fs::read_to_string(run_dir.join("acquire-frames.csv")).unwrap();
    assert!(frames.lines().count() > 170, "frames recorded until the end");
    // The stages clean up after the dead supervisor as they end.
    let leftovers = tests::Run { code: 0, stderr: String::new(), run_dir: run_dir.clone() }.shm_leftovers();
    assert!(leftovers.is_empty(), "shared memory left: {leftovers:?}");
    let _ = std::fs::remove_dir_all(run_dir.parent().unwrap());
}
