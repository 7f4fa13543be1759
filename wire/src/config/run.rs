//! `[run]`, `[record]` and `[replay]`: how long a run lasts and where it
//! goes, what is recorded, and a recording played back instead of the
//! simulated world.

use super::Checker;
use serde::{Deserialize, Serialize};

/// `[record]`: every acquired frame to disk, during the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Record {
    /// Record the channel data (`rf.bin`, `rf-index.csv`) and the bubbles'
    /// truth (`truth-bubbles.csv`). Default true.
    pub enabled: bool,
    /// Stop recording after this many GB of channel data, as if the disk
    /// were full (everything recorded before stays intact and indexed; what
    /// happens next is `when_full`); 0: no cap. The supervisor warns at the
    /// start when the disk's free space will not hold the recording (this
    /// cap, or the sequence's data rate times the duration). Default 0.
    pub max_gb: f64,
    /// What a full disk (or `max_gb`) does to the run: "keep-tracking": the
    /// recording stops cleanly, acquisition and tracking go on unrecorded,
    /// and the event says from which frame; "end-run": the run ends cleanly
    /// (exit 0), the report says why. Default "keep-tracking".
    pub when_full: WhenFull,
}

impl Default for Record {
    fn default() -> Self {
        Record { enabled: true, max_gb: 0.0, when_full: WhenFull::KeepTracking }
    }
}

/// What a full recording disk does to the run (`record.when_full`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WhenFull {
    /// Acquisition and tracking go on, unrecorded.
    KeepTracking,
    /// The run ends cleanly.
    EndRun,
}

/// `[replay]`: publish a recording instead of simulating, so every later
/// stage runs on recorded data as on live data.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Replay {
    /// A run folder (or an `acquire export` folder) to replay; "":
    /// simulate. Default "".
    pub from: String,
    /// Frames per second; 0: the recorded rate. Default 0.
    pub rate_hz: f64,
}

/// `[run]`: how long, where to, which random draw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Run {
    /// Acquisition length in seconds; the run acquires exactly
    /// `duration_s * sequence.volume_rate_hz` frames. Default 20, example 70.
    pub duration_s: f64,
    /// Folder in which each run makes its own folder `<name>-<date>-<time>`
    /// (`supervisor start --out DIR` names the run folder itself).
    /// Default "runs".
    pub out_dir: String,
    /// Name of the run, used in its folder name. Default "run".
    pub name: String,
    /// Seed of every random draw of the simulation (scatterers, noise).
    /// Default 1.
    pub seed: u64,
    /// The simulated world runs this many times slower than the wall clock:
    /// the scanner acquires `sequence.volume_rate_hz / time_scale` frames
    /// per wall second, each simulated (stage, bubbles, pulses) and stamped
    /// (`t_s`) at its world time, so a recording holds the full volume rate
    /// of the world. The arm and the processing run in wall time and see the
    /// world move that much slower: tracking figures of such a run flatter
    /// the loop. What a machine too small for the data rate records every
    /// frame with. Default 1 (real time).
    pub time_scale: f64,
    /// Seconds a stage may take to report ready. Default 30.
    pub startup_timeout_s: f64,
    /// Seconds between SIGTERM and SIGKILL when stopping a stage. Default 3.
    pub stop_timeout_s: f64,
    /// iceoryx2 file prefix of the run. Empty: the supervisor makes one
    /// unique to the run and writes it into the resolved pipeline. Default "".
    pub iox_prefix: String,
    /// iceoryx2 root folder of the run. Empty: set by the supervisor, under
    /// the system's temporary folder. Default "".
    pub iox_root: String,
    /// Every stage sends a heartbeat this often, ms. Default 10.
    pub heartbeat_ms: f64,
    /// A running stage without a heartbeat for this long is hung (stopped,
    /// frozen): the supervisor kills it and its restart policy applies, ms.
    /// Default 100.
    pub hang_timeout_ms: f64,
    /// A ready stage whose loop handled nothing for this long while the
    /// stage before it did (a deadlock: heartbeats go on, work does not) is
    /// killed, and its restart policy applies, ms (before its first piece
    /// of work, which it may spend planning, `startup_timeout_s`). Default
    /// 1000.
    pub stall_timeout_ms: f64,
    /// A stage that is silent or stalled but waiting for a CPU (a thread
    /// runnable, none stopped, and it ran less than it waited or a quarter
    /// of the time: other work on the machine holds it back) is not taken
    /// for hung until it has waited this long, ms. Default 5000.
    pub starved_timeout_ms: f64,
}

impl Default for Run {
    fn default() -> Self {
        Run {
            duration_s: 20.0,
            out_dir: "runs".into(),
            name: "run".into(),
            seed: 1,
            time_scale: 1.0,
            startup_timeout_s: 30.0,
            stop_timeout_s: 3.0,
            iox_prefix: String::new(),
            iox_root: String::new(),
            heartbeat_ms: 10.0,
            hang_timeout_ms: 100.0,
            stall_timeout_ms: 1000.0,
            starved_timeout_ms: 5000.0,
        }
    }
}

impl Run {
    pub(super) fn check(&self, c: &mut Checker) {
        let r = self;
        c.range("run.duration_s", r.duration_s, 0.0, 3600.0, true, "seconds");
        c.range("run.time_scale", r.time_scale, 1.0, 100.0, false, "a slow-down of the world, 1 for real time");
        c.range("run.startup_timeout_s", r.startup_timeout_s, 0.0, 600.0, true, "seconds");
        c.range("run.stop_timeout_s", r.stop_timeout_s, 0.0, 60.0, true, "seconds");
        c.range("run.heartbeat_ms", r.heartbeat_ms, 1.0, 1000.0, false, "milliseconds");
        c.range("run.stall_timeout_ms", r.stall_timeout_ms, 100.0, 600000.0, false, "milliseconds");
        c.range("run.starved_timeout_ms", r.starved_timeout_ms, 0.0, 600000.0, false, "milliseconds");
        if r.hang_timeout_ms < 3.0 * r.heartbeat_ms {
            c.fail("run.hang_timeout_ms", format!("at least three heartbeats, {} ms", 3.0 * r.heartbeat_ms), r.hang_timeout_ms);
        }
        if r.out_dir.trim().is_empty() {
            c.fail("run.out_dir", "a folder name", "\"\"");
        }
        if r.name.is_empty() || !r.name.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)) {
            c.fail("run.name", "letters, digits, '-', '_' or '.'", format!("{:?}", r.name));
        }
        if !r.iox_prefix.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)) {
            c.fail("run.iox_prefix", "letters, digits, '-', '_' or '.' (or empty)", format!("{:?}", r.iox_prefix));
        }
    }
}

impl Record {
    pub(super) fn check(&self, c: &mut Checker) {
        c.range("record.max_gb", self.max_gb, 0.0, 1e6, false, "GB (0: no cap)");
    }
}

impl Replay {
    pub(super) fn check(&self, c: &mut Checker) {
        c.range("replay.rate_hz", self.rate_hz, 0.0, 2000.0, false, "a rate in Hz (0: the recorded rate)");
    }
}
