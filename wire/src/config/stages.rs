//! `[stages.<id>]`: the processes of a pipeline, how each is started and
//! what the supervisor does when one ends.

use super::Checker;
use serde::{Deserialize, Serialize};

/// What the supervisor does when a stage ends by itself (dora-rs's words).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// The run ends (every stage stopped, records kept).
    Never,
    /// Restarted when it fails (a non-zero exit or a signal); a clean exit
    /// ends it for the run.
    OnFailure,
    /// Restarted whenever it ends.
    Always,
}

/// What the arm does while a stage is missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WhileMissing {
    /// Keep the last target: the robot stage holds (for beamform and
    /// register); for the robot stage itself the controller's watchdog
    /// brings the arm to a controlled stop.
    Hold,
    /// A controlled stop, through the supervisor's own channel to the
    /// controller; tracking resumes when the stage is back.
    Stop,
}

/// One stage process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// Executable: a bare name is looked up beside the supervisor's own
    /// executable, then on PATH; a path is used as given.
    pub exec: String,
    /// Extra arguments, after the ones the supervisor passes
    /// (`--run-dir DIR`). Default none.
    #[serde(default)]
    pub args: Vec<String>,
    /// Scheduling niceness of the process (-20 to 19). Default: the
    /// pipeline's priorities (docs/ARCHITECTURE.md): -10 for the scanner
    /// (`acquire`) and the arm's controller (`robot-sim`), which stand for
    /// hardware that keeps its own time; -5 for the loop (`beamform`,
    /// `register`, `robot`), ahead of anything else on the machine. Without
    /// the right to lower niceness (root, or RLIMIT_NICE) every stage is
    /// shifted up by the same amount, so the order among them holds, and
    /// the run says so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nice: Option<i32>,
    /// Run the whole process under SCHED_IDLE: only on CPU time no other
    /// process wants, its heartbeat too (so a busy machine can make it look
    /// hung). Default false; `beamform.idle_workers` idles only the
    /// beamformer's compute threads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idle: Option<bool>,
    /// Real-time priority (SCHED_FIFO, 1 to 99) of the process's threads;
    /// 0 runs it under the normal scheduler at its niceness. Default: 20
    /// for the arm's controller (`robot-sim`), 10 for the scanner
    /// (`acquire`), 0 for the rest: the devices that keep their own time
    /// come before the loop outright, not by a share (by niceness alone the
    /// loop took a quarter of the scanner's core while the AM synthesis ran,
    /// and the scanner fell behind). Their helper threads (the recording's
    /// writer, CSV writers, heartbeats) leave it. Where the user may not
    /// (not root, no RLIMIT_RTPRIO) they run at their niceness, and the run
    /// says so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime: Option<u32>,
    /// "never", "on-failure" or "always". Default "on-failure" for
    /// beamform, register and robot; "never" for acquire (a new scanner
    /// process would restart the sequence) and robot-sim (the arm's
    /// controller: its loss is a power cut, and a person brings it back).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart: Option<Restart>,
    /// At most this many restarts within `restart_window_s`; one more and
    /// the stage stays down (for beamform, register, robot the acquisition
    /// goes on; for the others the run ends). Default 5.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Default 60.
    #[serde(default = "default_restart_window_s")]
    pub restart_window_s: f64,
    /// Wait before a restart, doubled for each restart in the window, ms.
    /// Default 50.
    #[serde(default = "default_restart_backoff_ms")]
    pub restart_backoff_ms: f64,
    /// What the arm does while this stage is missing: "hold" or "stop".
    /// Default "hold".
    #[serde(default = "default_while_missing")]
    pub while_missing: WhileMissing,
}

fn default_max_restarts() -> u32 {
    5
}
fn default_restart_window_s() -> f64 {
    60.0
}
fn default_restart_backoff_ms() -> f64 {
    50.0
}
fn default_while_missing() -> WhileMissing {
    WhileMissing::Hold
}

impl StageSpec {
    fn named(exec: &str) -> StageSpec {
        StageSpec {
            exec: exec.into(),
            args: Vec::new(),
            nice: None,
            idle: None,
            realtime: None,
            restart: None,
            max_restarts: default_max_restarts(),
            restart_window_s: default_restart_window_s(),
            restart_backoff_ms: default_restart_backoff_ms(),
            while_missing: default_while_missing(),
        }
    }

    /// The restart policy of stage `id`.
    pub fn restart_for(&self, id: &str) -> Restart {
        self.restart.unwrap_or_else(|| StageDefaults::of(id).restart)
    }

    /// The niceness to run stage `id` at.
    pub fn nice_for(&self, id: &str) -> i32 {
        self.nice.unwrap_or_else(|| StageDefaults::of(id).nice)
    }

    /// The real-time (SCHED_FIFO) priority to run stage `id` at; 0: none.
    pub fn realtime_for(&self, id: &str) -> u32 {
        self.realtime.unwrap_or_else(|| StageDefaults::of(id).realtime)
    }

    /// Whether the stage runs under SCHED_IDLE.
    pub fn idle_for(&self) -> bool {
        self.idle.unwrap_or(false)
    }
}

/// What a stage is by default: how it is restarted and how it is scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageDefaults {
    pub restart: Restart,
    pub nice: i32,
    /// SCHED_FIFO priority; 0: the normal scheduler.
    pub realtime: u32,
}

impl StageDefaults {
    /// The defaults of stage `id` (one of [`STAGE_IDS`]); an unknown id
    /// gets a loop stage's.
    pub fn of(id: &str) -> StageDefaults {
        STAGES.iter().find(|(i, _)| *i == id).map_or(LOOP_STAGE, |(_, d)| *d)
    }
}

/// A stage of the loop: restarted on failure, ahead of anything else on the
/// machine but behind the devices.
const LOOP_STAGE: StageDefaults = StageDefaults { restart: Restart::OnFailure, nice: -5, realtime: 0 };

/// Declares the stages once: the `[stages]` section's fields, its default,
/// [`STAGE_IDS`] and [`Stages::get`] all come from this list. Adding a stage
/// is one line here (and its binary).
macro_rules! stages {
    ($($(#[doc = $doc:literal])* $id:literal => $field:ident: $defaults:expr),+ $(,)?) => {
        /// `[stages.<id>]`: the processes of the pipeline. The ids are fixed; an
        /// unknown id is refused.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct Stages {
            $($(#[doc = $doc])* #[serde(rename = $id)] pub $field: StageSpec),+
        }

        impl Default for Stages {
            fn default() -> Self {
                Stages { $($field: StageSpec::named($id)),+ }
            }
        }

        /// The stage ids, in start order (the controller first, the scanner
        /// last); the supervisor stops them in the reverse order.
        pub const STAGE_IDS: [&str; [$($id),+].len()] = [$($id),+];

        /// Each stage's defaults, in start order.
        const STAGES: [(&str, StageDefaults); [$($id),+].len()] = [$(($id, $defaults)),+];

        impl Stages {
            pub fn get(&self, id: &str) -> Option<&StageSpec> {
                match id {
                    $($id => Some(&self.$field),)+
                    _ => None,
                }
            }
        }
    };
}

stages! {
    /// The arm's controller (simulated): hardware that keeps its own time,
    /// first of all; its loss is a power cut, and a person brings it back.
    "robot-sim" => robot_sim: StageDefaults { restart: Restart::Never, nice: -10, realtime: 20 },
    /// The operator's console (`[console]`): beside the loop, never on its
    /// path, below it in priority; started only when `console.enabled`.
    "console" => console: StageDefaults { restart: Restart::OnFailure, nice: 10, realtime: 0 },
    /// The control stage: estimates to arm targets.
    "robot" => robot: LOOP_STAGE,
    /// The 3-DoF translation estimate.
    "register" => register: LOOP_STAGE,
    /// The tracking volume.
    "beamform" => beamform: LOOP_STAGE,
    /// The scanner (simulated): a new process would start the sequence and
    /// the recording again, so it is never restarted.
    "acquire" => acquire: StageDefaults { restart: Restart::Never, nice: -10, realtime: 10 },
}

impl Stages {
    pub(super) fn check(&self, c: &mut Checker) {
        for id in STAGE_IDS {
            let Some(s) = self.get(id) else { continue };
            if s.exec.trim().is_empty() {
                c.fail(&format!("stages.{id}.exec"), "an executable name or path", "\"\"");
            }
            if let Some(n) = s.nice {
                c.range(&format!("stages.{id}.nice"), n as f64, -20.0, 19.0, false, "a niceness");
            }
            if let Some(p) = s.realtime {
                c.range(&format!("stages.{id}.realtime"), p as f64, 0.0, 99.0, false, "a SCHED_FIFO priority (0: none)");
            }
            c.range(&format!("stages.{id}.max_restarts"), s.max_restarts as f64, 0.0, 1000.0, false, "a count");
            c.range(&format!("stages.{id}.restart_window_s"), s.restart_window_s, 0.0, 86400.0, true, "seconds");
            c.range(&format!("stages.{id}.restart_backoff_ms"), s.restart_backoff_ms, 0.0, 60000.0, false, "milliseconds");
            if id == "acquire" && s.restart_for(id) != Restart::Never {
                c.fail(
                    "stages.acquire.restart",
                    "\"never\": a new scanner process would start the sequence and the recording again",
                    format!("{:?}", s.restart_for(id)),
                );
            }
        }
    }
}
