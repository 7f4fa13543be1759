//! Helpers for the end-to-end tests: find the built binaries, run the
//! supervisor on a pipeline, read what the run left.
//!
//! The stage binaries are built by the same `cargo test` (each stage crate
//! has integration tests, which makes cargo build its binaries), into the
//! profile folder beside this test's own executable.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

/// Pipeline runs take both cores; one at a time keeps their timing honest.
pub static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

/// The folder holding the workspace's binaries for this profile.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test>-<hash>
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>").to_path_buf();
    for bin in ["supervisor", "acquire", "beamform", "register", "robot", "robot-sim"] {
        assert!(dir.join(bin).is_file(), "{} is missing: run the tests with `cargo test --release --workspace`, which builds every stage", dir.join(bin).display());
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
        let text = std::fs::read_to_string(self.run_dir.join("report.json")).unwrap_or_else(|e| panic!("no report.json in {}: {e}\n{}", self.run_dir.display(), self.stderr));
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
