//! Helpers for the end-to-end tests: find the built binaries, run the
//! supervisor on a pipeline, read what the run left.
//!
//! The stage binaries are built into the profile folder beside this test's
//! own executable. `cargo test --workspace` builds them (each stage crate
//! has integration tests, which makes cargo build its binaries); run alone
//! (`cargo test -p tests`), the first test to need them builds them with
//! the same cargo and profile, so a test never runs a stale stage.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

/// Pipeline runs take both cores; one at a time keeps their timing honest.
pub static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

/// The binaries the tests start.
const STAGE_BINARIES: [&str; 8] = ["supervisor", "acquire", "beamform", "register", "robot", "robot-sim", "console", "ulm"];

/// The folder holding the workspace's binaries for this profile, brought up
/// to date with the sources once per test process.
pub fn bin_dir() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT.get_or_init(build_binaries).clone()
}

/// `cargo build --bins` for the profile this test was built with (a no-op
/// of a second when `cargo test --workspace` has just built them).
fn build_binaries() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test>-<hash>
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>").to_path_buf();
    let profile = dir.file_name().and_then(|n| n.to_str()).unwrap_or("debug").to_string();
    let target = dir.parent().expect("target/").to_path_buf();
    // Cargo sets CARGO for what it runs; a test run by hand has none, and
    // then the binaries must be there already.
    if let Some(cargo) = std::env::var_os("CARGO") {
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--quiet", "--workspace", "--bins", "--manifest-path"]).arg(repo().join("Cargo.toml")).env("CARGO_TARGET_DIR", &target);
        match profile.as_str() {
            "debug" => {}
            "release" => {
                cmd.arg("--release");
            }
            other => {
                cmd.args(["--profile", other]);
            }
        }
        let status = cmd.status().expect("run cargo build for the stage binaries");
        assert!(status.success(), "cargo build --bins ({profile}) failed: the stages do not build");
    }
    for bin in STAGE_BINARIES {
        assert!(dir.join(bin).is_file(), "{} is missing: build it with `cargo build --release --bins`", dir.join(bin).display());
    }
    dir
}

/// The repository's root (for pipelines/).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// A fresh folder for one test's runs, removed by the caller when it passes.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tandem-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// What one `supervisor start` did.
pub struct Run {
    pub code: i32,
    pub stderr: String,
    pub run_dir: PathBuf,
}

impl Run {
    pub fn report(&self) -> serde_json::Value {
        let text = std::fs::read_to_string(self.run_dir.join("report.json"))
            .unwrap_or_else(|e| panic!("no report.json in {}: {e}\n{}", self.run_dir.display(), self.stderr));
        serde_json::from_str(&text).unwrap()
    }

    /// Files this run left in /dev/shm (its prefix is in the resolved pipeline).
    pub fn shm_leftovers(&self) -> Vec<String> {
        let text = std::fs::read_to_string(self.run_dir.join("pipeline.toml")).unwrap_or_default();
        let prefix = text.lines().find_map(|l| l.strip_prefix("iox_prefix = ")).map(|v| v.trim_matches('"').to_string());
        let Some(prefix) = prefix.filter(|p| !p.is_empty()) else { return Vec::new() };
        std::fs::read_dir("/dev/shm")
            .map(|d| d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&prefix)).collect())
            .unwrap_or_default()
    }
}

/// Runs `supervisor start <pipeline> --out <run_dir> [--set ...]`.
pub fn start(pipeline: &Path, run_dir: &Path, sets: &[&str]) -> Run {
    let mut cmd = Command::new(bin_dir().join("supervisor"));
    cmd.arg("start").arg(pipeline).arg("--out").arg(run_dir).arg("--quiet");
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    let out = cmd.output().expect("supervisor runs");
    Run { code: out.status.code().unwrap_or(-1), stderr: String::from_utf8_lossy(&out.stderr).into_owned(), run_dir: run_dir.to_path_buf() }
}

/// Whether any process of ours still runs the given executable name.
pub fn still_running(exe: &str, run_dir: &Path) -> bool {
    let Ok(procs) = std::fs::read_dir("/proc") else { return false };
    let needle = run_dir.to_string_lossy().into_owned();
    procs.flatten().any(|p| {
        let cmdline = std::fs::read(p.path().join("cmdline")).unwrap_or_default();
        let s = String::from_utf8_lossy(&cmdline);
        s.contains(exe) && s.contains(&needle)
    })
}

/// A `supervisor start` running in the background, for tests that act on
/// the run while it goes.
pub struct Running {
    pub child: std::process::Child,
    pub run_dir: PathBuf,
}

/// Starts `supervisor start` without waiting for it; see [`Running::ready`].
pub fn spawn_start(pipeline: &Path, run_dir: &Path, sets: &[&str]) -> Running {
    let mut cmd = Command::new(bin_dir().join("supervisor"));
    cmd.arg("start").arg(pipeline).arg("--out").arg(run_dir).arg("--quiet").stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    Running { child: cmd.spawn().expect("supervisor starts"), run_dir: run_dir.to_path_buf() }
}

/// The demo in a scratch folder of its own (`name`), with `sets` then
/// `extra` applied, once it is going (see [`Running::ready`]).
pub fn started_demo(name: &str, sets: &[&str], extra: &[&str]) -> Running {
    let dir = scratch_dir(name);
    let sets: Vec<&str> = sets.iter().chain(extra).copied().collect();
    let run = spawn_start(&repo().join("pipelines/demo.toml"), &dir.join("run"), &sets);
    run.ready();
    run
}

impl Running {
    /// The run's status through its control socket (`supervisor status`).
    pub fn status(&self) -> Option<serde_json::Value> {
        let out = Command::new(bin_dir().join("supervisor")).arg("status").arg(&self.run_dir).output().ok()?;
        out.status.success().then(|| serde_json::from_slice(&out.stdout).ok()).flatten()
    }

    /// Waits until every stage is ready and frames flow (at most 30 s).
    pub fn ready(&self) {
        let until = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while std::time::Instant::now() < until {
            if let Some(s) = self.status() {
                let all = s["stages"].as_array().is_some_and(|a| a.iter().all(|st| st["ready"] == true));
                if all && s["frames"]["last_commanded"].is_u64() {
                    return;
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        panic!("the run in {} did not get going", self.run_dir.display());
    }

    /// The pid of a stage, from the status.
    pub fn pid(&self, stage: &str) -> u32 {
        let s = self.status().expect("the run answers");
        let st = s["stages"].as_array().unwrap().iter().find(|st| st["stage"] == stage).unwrap().clone();
        st["pid"].as_u64().unwrap_or_else(|| panic!("{stage} has no pid: {st}")) as u32
    }

    /// Sends `signal` to a stage's process.
    pub fn signal(&self, stage: &str, signal: i32) {
        let pid = self.pid(stage);
        // SAFETY: signalling a process of this test's own run.
        assert_eq!(unsafe { libc::kill(pid as libc::pid_t, signal) }, 0, "kill {stage}");
    }

    /// Waits for the supervisor to end; the run as [`start`] returns it.
    pub fn finish(self) -> Run {
        let out = self.child.wait_with_output().expect("supervisor ends");
        Run { code: out.status.code().unwrap_or(-1), stderr: String::from_utf8_lossy(&out.stderr).into_owned(), run_dir: self.run_dir }
    }
}

/// One row of `robot.csv`: the controller's telemetry.
#[derive(Debug, Clone, Copy)]
pub struct ArmSample {
    pub t_ns: u64,
    pub state: u32,
    pub actual_mm: [f64; 3],
    pub velocity_mm_s: [f64; 3],
}

impl ArmSample {
    pub fn speed(&self) -> f64 {
        self.velocity_mm_s.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// Every telemetry row the controller recorded.
pub fn arm_samples(run_dir: &Path) -> Vec<ArmSample> {
    let text = std::fs::read_to_string(run_dir.join("robot.csv")).expect("robot.csv");
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let f = |i: usize| v.get(i)?.parse::<f64>().ok();
            Some(ArmSample {
                t_ns: v.first()?.parse().ok()?,
                state: v.get(1)?.parse().ok()?,
                actual_mm: [f(5)?, f(6)?, f(7)?],
                velocity_mm_s: [f(8)?, f(9)?, f(10)?],
            })
        })
        .collect()
}

/// The run's events.
pub fn events(run_dir: &Path) -> Vec<wire::events::Event> {
    wire::events::read(run_dir).expect("events.jsonl parses")
}

/// The frames whose decision sent a target to the arm, from
/// `robot-commands.csv` (its columns found by name; those before `reason`,
/// which may hold commas).
pub fn sent_frames(run_dir: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run_dir.join("robot-commands.csv")).expect("robot-commands.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    let (frame, outcome) = (column("frame"), column("outcome"));
    let sent = (wire::CommandOutcome::Sent as u32).to_string();
    lines
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v.get(outcome) == Some(&sent.as_str())).then(|| v[frame].parse().ok()).flatten()
        })
        .collect()
}

/// CPU-bound work at niceness 0 on every core, for as long as it lives:
/// another user's job on the machine.
pub struct CompetingJob {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<u64>>,
}

impl CompetingJob {
    pub fn on_every_core() -> CompetingJob {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        let threads = (0..cores)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut spins = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        spins = std::hint::black_box(spins.wrapping_add(1));
                    }
                    spins
                })
            })
            .collect();
        CompetingJob { stop, threads }
    }
}

impl Drop for CompetingJob {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The Python the peers run under: `TANDEM_PEERS_PYTHON`, else the venv
/// `.ci/run` makes (target/peers-venv, from tests/peers/requirements.txt).
pub fn peers_python() -> std::path::PathBuf {
    let python = std::env::var_os("TANDEM_PEERS_PYTHON").map(std::path::PathBuf::from).unwrap_or_else(|| repo().join("target/peers-venv/bin/python"));
    assert!(
        python.is_file(),
        "{} is missing: the tests' peers (pyigtl, nibabel, headless Chromium) need it. Make it with \
         `python3 -m venv target/peers-venv && target/peers-venv/bin/pip install -r tests/peers/requirements.txt` \
         and `apt-get install chromium` (as .ci/run does), or point TANDEM_PEERS_PYTHON at a Python that has them",
        python.display()
    );
    python
}
