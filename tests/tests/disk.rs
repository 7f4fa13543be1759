//! The machine under the pipeline: a disk that fills up or slows down is a
//! recording event, never a reason for the arm's controller, the loop or
//! the safety record to stop (docs/SAFETY.md, "The disk").
//!
//! These tests make real small or slow filesystems, so they run as root (CI
//! does): a tmpfs of a few hundred MB to fill, a loop device throttled by
//! the block layer to slow.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tests::{ONE_RUN_AT_A_TIME, arm_samples, events, repo, scratch_dir, spawn_start, still_running};

/// 8 s at 85 Hz of the demo (its frames are 1.4 MB): 0.96 GB if all were recorded.
const RUN: [&str; 6] = ["run.duration_s=8", "motion.range_mm=10", "motion.speed_mm_s=5", "motion.start_delay_s=0.3", "motion.round_trips=2", "run.seed=11"];

/// A filesystem mounted for one test, unmounted when dropped.
struct Mounted {
    dir: PathBuf,
    loop_device: Option<LoopDevice>,
}

/// A loop device on an image file, its writes throttled.
struct LoopDevice {
    path: String,
    /// "MAJ:MIN", for the throttle rule.
    number: String,
    image: PathBuf,
    /// The device's dirty-page settings to restore: strict_limit, max_ratio_fine.
    bdi_saved: (String, String),
}

const BLKIO_WRITE_BPS: &str = "/sys/fs/cgroup/blkio/blkio.throttle.write_bps_device";

fn sh(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

impl Mounted {
    /// A tmpfs of `mb` MB at `dir`: a disk that really fills.
    fn tmpfs(dir: &Path, mb: u64) -> Mounted {
        std::fs::create_dir_all(dir).unwrap();
        mount("tmpfs", dir, "tmpfs", &format!("size={mb}m,mode=0755"));
        Mounted { dir: dir.to_path_buf(), loop_device: None }
    }

    /// ext4 on a loop device at `dir` whose writes the block layer holds
    /// to `bytes_per_s` (a cgroup-v1 blkio rule), and which may hold at
    /// most `dirty_mb` of unwritten pages (its backing device's own
    /// strict limit): past that, every writer to it waits for the disk, as
    /// on a disk that degrades or that a neighbour saturates. Without the
    /// second limit the kernel's global dirty limits (gigabytes) would
    /// hide the slow disk from a short run.
    fn slow_ext4(dir: &Path, image: &Path, bytes_per_s: u64, dirty_mb: u64) -> Mounted {
        std::fs::create_dir_all(dir).unwrap();
        sh(std::process::Command::new("truncate").arg("-s").arg("8G").arg(image));
        sh(std::process::Command::new("mkfs.ext4").args(["-q", "-F"]).arg(image));
        let path = sh(std::process::Command::new("losetup").args(["-f", "--show", "--direct-io=on"]).arg(image));
        let name = path.trim_start_matches("/dev/");
        let number = std::fs::read_to_string(format!("/sys/block/{name}/dev")).unwrap().trim().to_string();
        let bdi = format!("/sys/class/bdi/{number}");
        let read = |f: &str| std::fs::read_to_string(format!("{bdi}/{f}")).unwrap_or_else(|e| panic!("{bdi}/{f}: {e}")).trim().to_string();
        let bdi_saved = (read("strict_limit"), read("max_ratio_fine"));
        let mounted = Mounted {
            dir: dir.to_path_buf(),
            loop_device: Some(LoopDevice { path: path.clone(), number: number.clone(), image: image.to_path_buf(), bdi_saved }),
        };
        mount(&path, dir, "ext4", "");
        std::fs::write(format!("{bdi}/strict_limit"), "1").unwrap();
        std::fs::write(format!("{bdi}/max_bytes"), (dirty_mb << 20).to_string()).unwrap();
        std::fs::write(BLKIO_WRITE_BPS, format!("{number} {bytes_per_s}"))
            .unwrap_or_else(|e| panic!("{BLKIO_WRITE_BPS}: {e}: this test throttles a loop device with cgroup v1's blkio controller"));
        mounted
    }
}

impl Drop for Mounted {
    fn drop(&mut self) {
        if let Some(dev) = &self.loop_device {
            // Full speed again first, so what is still dirty drains in a moment.
            let _ = std::fs::write(BLKIO_WRITE_BPS, format!("{} 0", dev.number));
            let bdi = format!("/sys/class/bdi/{}", dev.number);
            let _ = std::fs::write(format!("{bdi}/strict_limit"), &dev.bdi_saved.0);
            let _ = std::fs::write(format!("{bdi}/max_ratio_fine"), &dev.bdi_saved.1);
        }
        let c = std::ffi::CString::new(self.dir.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a plain syscall with a NUL-terminated path. Lazily, so a
        // failed test's stragglers never keep it mounted.
        unsafe { libc::umount2(c.as_ptr(), libc::MNT_DETACH) };
        if let Some(dev) = &self.loop_device {
            let _ = std::process::Command::new("losetup").arg("-d").arg(&dev.path).status();
            let _ = std::fs::remove_file(&dev.image);
        }
    }
}

fn mount(source: &str, dir: &Path, fstype: &str, options: &str) {
    let c = |s: &[u8]| std::ffi::CString::new(s).unwrap();
    let (src, target, fs, opts) = (c(source.as_bytes()), c(dir.as_os_str().as_encoded_bytes()), c(fstype.as_bytes()), c(options.as_bytes()));
    // SAFETY: plain syscall, NUL-terminated strings that outlive it.
    let rc = unsafe { libc::mount(src.as_ptr(), target.as_ptr(), fs.as_ptr(), 0, opts.as_ptr().cast()) };
    assert_eq!(
        rc,
        0,
        "mounting a {fstype} at {} ({}): these tests make a small or slow filesystem, which needs root (or CAP_SYS_ADMIN); run them as root, as CI does",
        dir.display(),
        std::io::Error::last_os_error()
    );
}

/// Writes `path` until the filesystem refuses (ENOSPC): a full disk.
fn fill(path: &Path) -> u64 {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let block = vec![0x5au8; 1 << 20];
    let mut written = 0u64;
    loop {
        match f.write(&block) {
            Ok(0) => break,
            Ok(n) => written += n as u64,
            Err(e) if e.raw_os_error() == Some(libc::ENOSPC) => break,
            Err(e) => panic!("filling {}: {e}", path.display()),
        }
    }
    let _ = f.sync_all();
    written
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn a_disk_that_fills_stops_the_recording_only_and_every_safety_record_survives_it() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("disk-full");
    let disk = Mounted::tmpfs(&dir.join("disk"), 300);
    let run = spawn_start(&repo().join("pipelines/demo.toml"), &disk.dir.join("run"), &RUN);
    run.ready();
    // The recording fills the disk to its floor and stops; then something
    // else takes the rest, as another job on the machine would.
    let until = Instant::now() + Duration::from_secs(8);
    while !events(&run.run_dir).iter().any(|e| e.cause == "recording-stopped") {
        assert!(Instant::now() < until, "the recording never stopped on a 300 MB disk");
        std::thread::sleep(Duration::from_millis(50));
    }
    let commanded = |run: &tests::Running| run.status().and_then(|s| s["frames"]["last_commanded"].as_u64()).expect("the run answers");
    let filler = disk.dir.join("filler");
    let filled = fill(&filler);
    let full_since = Instant::now();
    let frame_at_full = commanded(&run);
    // Long enough for every stage to try its records many times.
    std::thread::sleep(Duration::from_millis(1500));
    let status = run.status().expect("the run answers while its disk is full");
    let lost_live = status["records_lost"].clone();
    let frames_while_full = status["frames"]["last_commanded"].as_u64().unwrap() - frame_at_full;
    // Space comes back: the records go on by themselves.
    std::fs::remove_file(&filler).unwrap();
    let freed_ns = wire::clock::now_ns();
    let full_for = full_since.elapsed();
    let run = run.finish();
    eprintln!(
        "disk full: {:.0} MB filled for {:.1} s; {frames_while_full} frames commanded meanwhile; lines lost while full {lost_live}",
        filled as f64 / 1e6,
        full_for.as_secs_f64()
    );

    assert_eq!(run.code, 0, "a full disk is not a failed run: {}", run.stderr);
    let r = run.report();
    assert_eq!(r["outcome"], "completed");
    assert_eq!((num(&r["frames_acquired"]), num(&r["frames_dropped"])), (680.0, 0.0), "acquisition went on: {}", r["acquire"]);
    // Tracking went on while nothing could be written (counted from the
    // loop's own messages: its CSV rows of that time are the lost lines).
    assert!(frames_while_full > 100, "the loop commanded {frames_while_full} frames in 1.5 s of a full disk");
    assert!(num(&r["in_fov_fraction"]) >= 0.99, "the landmark stayed in view: {}", r["in_fov_fraction"]);
    // The controller kept its servo and its power; no stage died of it.
    assert_eq!(
        r["stage_restarts"],
        serde_json::json!({"acquire": 0, "beamform": 0, "console": 0, "register": 0, "robot": 0, "robot-sim": 0}),
        "{}",
        r["stage_restarts"]
    );
    assert_eq!((num(&r["safety"]["power_cuts"]), num(&r["safety"]["estops"])), (0.0, 0.0), "{}", r["safety"]);
    // Its telemetry lines that found the disk full are counted, said once
    // live and once in the report, and writing resumed once there was room.
    assert!(lost_live["robot-sim"].as_u64().unwrap_or(0) > 100, "the controller's lost telemetry is counted live: {lost_live}");
    assert!(num(&r["records_lost"]["robot-sim"]) >= num(&lost_live["robot-sim"]), "{}", r["records_lost"]);
    assert_eq!(num(&r["records_lost"]["supervisor_events_unwritten"]), 0.0, "{}", r["records_lost"]);
    let samples = arm_samples(&run.run_dir);
    let resumed = samples.iter().filter(|s| s.t_ns > freed_ns + 100_000_000).count();
    assert!(resumed > 500, "the controller's telemetry is recorded again once there is room: {resumed} rows after");
    let ev = events(&run.run_dir);
    let said = |cause: &str, stage: &str| ev.iter().filter(|e| e.cause == cause && e.stage == stage).count();
    assert_eq!(said("recording-stopped", "acquire"), 1, "{ev:?}");
    assert_eq!(said("records-lost", "supervisor"), ev.iter().filter(|e| e.cause == "records-lost").count());
    assert!(ev.iter().any(|e| e.cause == "records-lost" && e.outcome.starts_with("robot-sim")), "said once for the controller: {ev:?}");
    assert!(!ev.iter().any(|e| e.cause == "controller-ended"), "{ev:?}");
    // The safety record was written while the disk was full: the event
    // about the lost records came while the filler held every free byte.
    let lost_event = ev.iter().find(|e| e.cause == "records-lost").unwrap();
    assert!(lost_event.t_ns < freed_ns, "{lost_event:?}");
    // Every frame recorded before the disk filled is whole and indexed.
    let out = std::process::Command::new(tests::bin_dir().join("acquire")).arg("inspect").arg(&run.run_dir).output().unwrap();
    let i: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(i["checksums_ok"], true, "{i}");
    assert_eq!(i["frames"], r["acquire"]["recording"]["frames"], "{i}");
    assert!(num(&i["frames"]) > 100.0, "{i}");
    // The arm stayed inside its workspace all along.
    let c = samples[0].actual_mm;
    assert!(samples.iter().all(|s| (0..3).all(|a| (s.actual_mm[a] - c[a]).abs() <= [50.0, 50.0, 5.0][a])));
    assert!(run.shm_leftovers().is_empty(), "{:?}", run.shm_leftovers());
    assert!(!still_running("target/", &run.run_dir));
    drop(disk);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_disk_too_slow_for_the_data_rate_drops_frames_from_the_recording_only_and_delays_no_deadline() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("disk-slow");
    // 30 MiB/s against the demo's 120 MB/s; 256 MiB of dirty pages fill in
    // about 3 s, then every write waits for the disk.
    let disk = Mounted::slow_ext4(&dir.join("disk"), &dir.join("disk.img"), 30 << 20, 256);
    let run = spawn_start(&repo().join("pipelines/demo.toml"), &disk.dir.join("run"), &RUN).finish();
    let run_dir = run.run_dir.clone();
    assert_eq!(run.code, 0, "{}\nevents: {:#?}", run.stderr, wire::events::read(&run_dir).unwrap_or_default());
    let r = run.report();
    let rec = &r["acquire"]["recording"];
    let (recorded, dropped) = (num(&rec["frames"]), num(&rec["frames_dropped_slow_disk"]));
    eprintln!(
        "slow disk: {recorded} frames recorded, {dropped} dropped from the recording; scanner skipped {} late {}; loop latency p99 {} ms; in view {}",
        r["frames_dropped"], r["acquire"]["frames_late"], r["loop_latency_ms"]["p99"], r["in_fov_fraction"]
    );
    // The scanner kept every deadline: no frame lost; publishes more than
    // half a period late no more often than on a fast disk of this 2-core
    // machine (up to 2 % there, when other work shares it).
    assert_eq!((num(&r["frames_acquired"]), num(&r["frames_dropped"])), (680.0, 0.0), "{}", r["acquire"]);
    assert!(num(&r["acquire"]["frames_late"]) <= 34.0, "frames published more than half a period late: {}", r["acquire"]["frames_late"]);
    // The disk took about a quarter of the frames once it was full of
    // dirty pages: the rest were dropped from the recording, each listed.
    assert!(dropped >= 100.0, "{rec}");
    assert_eq!(recorded + dropped, 680.0, "every frame recorded or listed as dropped: {rec}");
    let out = std::process::Command::new(tests::bin_dir().join("acquire")).arg("inspect").arg(&run_dir).output().unwrap();
    let i: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((i["frames"].as_f64(), i["frames_dropped"].as_f64(), i["frames_missing"].as_u64()), (Some(recorded), Some(dropped), Some(0)), "{i}");
    assert_eq!(i["checksums_ok"], true, "{i}");
    let ev = events(&run_dir);
    assert!(ev.iter().any(|e| e.cause == "recording-behind" && e.stage == "acquire"), "{ev:?}");
    // The loop and the arm went on as on a fast disk.
    assert!(num(&r["in_fov_fraction"]) >= 0.99, "{}", r["in_fov_fraction"]);
    assert_eq!((num(&r["safety"]["power_cuts"]), num(&r["safety"]["estops"])), (0.0, 0.0), "{}", r["safety"]);
    // The mean residual (the peak is the start, before the landmark is found):
    // 0.03 mm on a fast disk; 0.19-0.22 mm before the recorder stopped
    // holding the scanner on this disk (docs/SAFETY.md, "The disk").
    assert!(num(&r["residual_mm"]["norm"]["mean"]) < 0.1, "{}", r["residual_mm"]);
    assert_eq!(r["stage_restarts"], serde_json::json!({"acquire": 0, "beamform": 0, "console": 0, "register": 0, "robot": 0, "robot-sim": 0}));
    assert!(run.shm_leftovers().is_empty(), "{:?}", run.shm_leftovers());
    assert!(!still_running("target/", &run_dir));
    drop(disk);
    let _ = std::fs::remove_dir_all(&dir);
}
