//! One run of a pipeline, from its file to its report.
//!
//! What happens, in order:
//! 1. load and validate the pipeline, find every stage's executable: any
//!    problem is reported before anything starts;
//! 2. make the run folder (never reusing one that holds a run), write the
//!    resolved pipeline with a run-unique iceoryx2 prefix into it;
//! 3. start the stages one by one, controller first and scanner last, each
//!    waited for until it says it is ready;
//! 4. watch them: the run is complete when `acquire` has acquired every
//!    frame; any other stage that ends is a failure that ends the run;
//! 5. stop every stage that is still running, in order scanner first and
//!    controller last (request with SIGTERM, SIGKILL after
//!    `run.stop_timeout_s`), reap them all;
//! 6. remove the run's shared memory, then write `frames.csv` and
//!    `report.json` from what the stages recorded (also after a failure).

use crate::arm::ArmLink;
use crate::control::{self, ControlSocket};
use crate::pipeline::{self, LoadError, Override};
use crate::restart::{AfterExit, RestartTracker};
use crate::safety::{Action, ArmWatch};
use serde_json::json;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use wire::clock::now_ns;
use wire::config::{Pipeline, STAGE_IDS, WhileMissing};
use wire::events::{EventLog, Level};
use wire::iox::Transport;
use wire::run::{PIPELINE_FILE, ready_file};

/// What `supervisor start` was asked to do.
#[derive(Debug, Clone)]
pub struct StartOptions {
    pub pipeline: PathBuf,
    pub overrides: Vec<Override>,
    /// The run folder itself (else one is made under `run.out_dir`).
    pub out: Option<PathBuf>,
    /// Print progress on stderr.
    pub verbose: bool,
}

/// Problems found before anything started.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Config(#[from] LoadError),
    #[error("stages.{stage}.exec = {exec:?}: no such executable (looked in {searched}); build it with `cargo build --release` or give a path")]
    Executable { stage: String, exec: String, searched: String },
    #[error("run folder {0} already holds a run: choose another --out, or move it away (nothing of it was changed)")]
    RunFolderInUse(PathBuf),
    #[error("cannot create run folder {path}: {source}")]
    RunFolder { path: PathBuf, source: std::io::Error },
    #[error("cannot install the signal handler: {0}")]
    Signals(String),
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Completed,
    /// `supervisor stop` ended it.
    Stopped,
    Failed(String),
    Interrupted,
}

/// The finished run.
#[derive(Debug)]
pub struct RunResult {
    pub run_dir: PathBuf,
    pub outcome: Outcome,
    pub report: Option<serde_json::Value>,
    pub report_error: Option<String>,
    pub leftover_shm: usize,
}

/// One stage process and its history in this run.
struct Stage {
    id: &'static str,
    exe: PathBuf,
    args: Vec<String>,
    /// Niceness and SCHED_IDLE.
    /// Niceness, SCHED_IDLE, SCHED_FIFO priority (0: none).
    nice: (i32, bool, u32),
    child: Option<Child>,
    /// The last exit code (a signal is 128 + its number).
    exit: Option<i32>,
    restarts: RestartTracker,
    /// A restart is due at this time.
    restart_at_ns: Option<u64>,
    /// Started, and not yet ready (its ready file not there yet).
    starting_since_ns: Option<u64>,
    /// Ended for good in this run (no restart).
    down: bool,
    /// When the running process became ready.
    ready_at_ns: Option<u64>,
    while_missing: WhileMissing,
}

/// Finds a stage's executable: a path as given; a bare name beside this
/// executable, then on PATH.
pub fn find_executable(exec: &str) -> Result<PathBuf, String> {
    if exec.contains('/') {
        let p = PathBuf::from(exec);
        return if p.is_file() { Ok(p) } else { Err(p.display().to_string()) };
    }
    let mut searched = Vec::new();
    if let Some(dir) = std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)) {
        let p = dir.join(exec);
        if p.is_file() {
            return Ok(p);
        }
        searched.push(dir.display().to_string());
    }
    for dir in std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()) {
        let p = dir.join(exec);
        if p.is_file() {
            return Ok(p);
        }
    }
    searched.push("PATH".into());
    Err(searched.join(", "))
}

pub fn timestamp() -> String {
    // UTC, from the civil-from-days algorithm (no time zone database needed).
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

fn make_run_dir(cfg: &Pipeline, out: Option<&Path>) -> Result<PathBuf, StartError> {
    let dir = match out {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from(&cfg.run.out_dir).join(format!("{}-{}", cfg.run.name, timestamp())),
    };
    if dir.exists() && std::fs::read_dir(&dir).map_or(true, |mut d| d.next().is_some()) {
        return Err(StartError::RunFolderInUse(dir));
    }
    std::fs::create_dir_all(dir.join("logs")).map_err(|source| StartError::RunFolder { path: dir.clone(), source })?;
    Ok(dir)
}

/// `start` is what the process is told of its place (`TANDEM_START`): "0"
/// for the first start, the restart count after, "swap" for a replacement.
fn spawn(id: &'static str, exe: &Path, args: &[String], (nice, idle, realtime): (i32, bool, u32), run_dir: &Path, start: &str) -> std::io::Result<Child> {
    // Appended to: a restarted stage's log follows its predecessor's.
    let log = std::fs::OpenOptions::new().create(true).append(true).open(run_dir.join("logs").join(format!("{id}.log")))?;
    let mut cmd = Command::new(exe);
    cmd.arg("--run-dir").arg(run_dir).args(args).env(wire::run::START_ENV, start).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // Own process group: a Ctrl-C at the terminal reaches the
            // supervisor, which then stops the stages in order.
            libc::setpgid(0, 0);
            // If the supervisor dies, its stages are told to stop.
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            libc::setpriority(libc::PRIO_PROCESS, 0, nice);
            if idle {
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
            } else if realtime > 0 {
                // Refused (no right to it): the stage runs at its niceness.
                let param = libc::sched_param { sched_priority: realtime as i32 };
                libc::sched_setscheduler(0, libc::SCHED_FIFO, &param);
            }
            Ok(())
        });
    }
    cmd.spawn()
}

/// The line of a stage's log that says why it ended: its own failure line
/// if there is one (not a backtrace frame), else the last line.
fn log_tail(run_dir: &Path, id: &str) -> String {
    let text = std::fs::read_to_string(run_dir.join("logs").join(format!("{id}.log"))).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines
        .iter()
        .rev()
        .find(|l| l.contains(": failed: ") || l.contains(": cannot start: ") || l.contains("panicked at"))
        .or(lines.last())
        .map_or("(no output)".to_string(), |l| l.trim().to_string())
}

fn exit_code(status: std::process::ExitStatus) -> i32 {
    status.code().unwrap_or_else(|| 128 + std::os::unix::process::ExitStatusExt::signal(&status).unwrap_or(0))
}

impl Stage {
    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    fn is_running(&self) -> bool {
        self.child.is_some()
    }

    /// Reaps the process if it ended; returns its exit code then, once.
    fn reap(&mut self) -> Option<i32> {
        let status = self.child.as_mut()?.try_wait().ok()??;
        self.child = None;
        self.ready_at_ns = None;
        self.starting_since_ns = None;
        let code = exit_code(status);
        self.exit = Some(code);
        Some(code)
    }

    fn start(&mut self, run_dir: &Path) -> std::io::Result<()> {
        let _ = std::fs::remove_file(ready_file(run_dir, self.id));
        self.child = Some(spawn(self.id, &self.exe, &self.args, self.nice, run_dir, &self.restarts.total.to_string())?);
        self.starting_since_ns = Some(now_ns());
        self.restart_at_ns = None;
        Ok(())
    }

    fn signal(&self, signal: libc::c_int) {
        if let Some(pid) = self.pid() {
            // SAFETY: signalling our own child, not yet reaped.
            unsafe { libc::kill(pid as libc::pid_t, signal) };
        }
    }

    /// SIGTERM, then SIGKILL after the timeout; always reaps.
    fn stop(&mut self, timeout: Duration) {
        self.restart_at_ns = None;
        if self.child.is_none() || self.reap().is_some() {
            return;
        }
        self.signal(libc::SIGTERM);
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.reap().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            if let Ok(status) = child.wait() {
                self.exit = Some(exit_code(status));
            }
        }
    }
}

fn say(verbose: bool, message: impl std::fmt::Display) {
    if verbose {
        eprintln!("supervisor: {message}");
    }
}

/// Loads, starts, runs and stops a pipeline; writes its report.
pub fn start(opts: &StartOptions) -> Result<RunResult, StartError> {
    let (mut cfg, sequence) = pipeline::load_with_sequence(&opts.pipeline, &opts.overrides)?;
    let mut executables = Vec::new();
    for id in STAGE_IDS {
        if id == "console" && !cfg.console.enabled {
            continue;
        }
        let spec = cfg.stages.get(id).expect("every id has a spec");
        let exe = find_executable(&spec.exec).map_err(|searched| StartError::Executable { stage: id.into(), exec: spec.exec.clone(), searched })?;
        executables.push((id, exe, spec.args.clone(), (spec.nice_for(id), spec.idle_for(), spec.realtime_for(id))));
    }
    let mut priorities = Priorities::for_stages(executables.iter().map(|(id, _, _, (nice, _, _))| (*id, *nice)));
    let highest = executables.iter().map(|(_, _, _, (_, _, rt))| *rt).max().unwrap_or(0);
    priorities.realtime_refused = highest > 0 && !may_set_fifo(highest);
    for (id, _, _, (nice, idle, realtime)) in executables.iter_mut() {
        *nice = priorities.applied(id);
        if *idle || priorities.realtime_refused {
            *realtime = 0;
        }
        priorities.realtime.push((*id, *realtime));
    }
    // The supervisor watches the arm and the stages: it runs with the loop,
    // above other work, or a busy machine makes it late for its own polls
    // (a late poll reads as a silent stage or lost telemetry). Threads it
    // starts from now on (the event log's writer) inherit it; the stages
    // set their own niceness when they start.
    let watcher_nice = priorities.applied("robot");
    // SAFETY: a plain syscall on the calling thread (on Linux niceness is per thread).
    priorities.supervisor = (unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, watcher_nice) } == 0).then_some(watcher_nice);
    let run_dir = make_run_dir(&cfg, opts.out.as_deref())?;
    let transport = if cfg.run.iox_prefix.is_empty() {
        Transport::unique("td", &std::env::temp_dir().join("tandem-iox"))
    } else {
        Transport { prefix: cfg.run.iox_prefix.clone(), root: std::env::temp_dir().join("tandem-iox").join(&cfg.run.iox_prefix) }
    };
    // The run's iceoryx2 folder is the user's alone (iceoryx2 makes its
    // shared-memory files 0600 itself).
    {
        use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
        let _ = std::fs::DirBuilder::new().recursive(true).mode(0o700).create(&transport.root);
        let _ = std::fs::set_permissions(&transport.root, std::fs::Permissions::from_mode(0o700));
    }
    cfg.run.iox_prefix = transport.prefix.clone();
    cfg.run.iox_root = transport.root.display().to_string();
    let write = |p: PathBuf, t: String| std::fs::write(&p, t).map_err(|source| StartError::RunFolder { path: p, source });
    write(run_dir.join(PIPELINE_FILE), cfg.to_toml())?;
    write(run_dir.join("pipeline.source.toml"), std::fs::read_to_string(&opts.pipeline).unwrap_or_default())?;
    let events = EventLog::open(&run_dir, "supervisor").map_err(|source| StartError::RunFolder { path: run_dir.join(wire::events::EVENTS_FILE), source })?;
    let control = ControlSocket::bind(&run_dir).map_err(|source| StartError::RunFolder { path: run_dir.join(crate::control::SOCKET_FILE), source })?;
    // The safety record and the report are written even on a disk the
    // recording fills: their space is taken now.
    let mut disk_notes = Vec::new();
    for (name, bytes) in [(wire::events::EVENTS_FILE, wire::events::RESERVED_BYTES), (crate::report::REPORT_FILE, crate::report::RESERVED_BYTES)] {
        if let Err(e) = wire::records::reserve(&run_dir.join(name), bytes) {
            disk_notes.push(format!("cannot reserve {} MB for {name} ({e}): on a full disk it may not be written", bytes >> 20));
        }
    }
    disk_notes.extend(recording_will_not_fit(&cfg, sequence.frame_len() as u64 * 2, &run_dir));

    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        // Installing twice (a second run in one process) is refused by ctrlc; the first handler stays.
        match ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)) {
            Ok(()) | Err(ctrlc::Error::MultipleHandlers) => {}
            Err(e) => return Err(StartError::Signals(e.to_string())),
        }
    }
    say(opts.verbose, format!("run folder {}", run_dir.display()));
    if !cfg.safety.monitor {
        say(opts.verbose, "WARNING: safety.monitor = false (allowed by safety.allow_unmonitored): the arm runs without levels 3 and 4");
    }

    let stages = executables
        .into_iter()
        .map(|(id, exe, args, nice)| {
            let spec = cfg.stages.get(id).expect("every id has a spec");
            Stage {
                id,
                exe,
                args,
                nice,
                child: None,
                exit: None,
                restarts: RestartTracker::new(id, spec),
                restart_at_ns: None,
                starting_since_ns: None,
                down: false,
                ready_at_ns: None,
                while_missing: spec.while_missing,
            }
        })
        .collect();
    let mut sup = Supervision {
        cfg: &cfg,
        run_dir: &run_dir,
        transport: &transport,
        stages,
        events,
        verbose: opts.verbose,
        arm: None,
        watch: None,
        controller_gone: false,
        stop_requested: false,
        last_estimated: None,
        last_commanded: None,
        liveness: Default::default(),
        stalls: 0,
        longest_beat_gap_ns: Default::default(),
        hangs: 0,
        swap: None,
        retiring: Vec::new(),
        last_swap: None,
        cpu: crate::cpu::CpuAccount::new(now_ns()),
        cpu_sampled_ns: 0,
        starving: Default::default(),
        starved: 0,
        records_lost: Default::default(),
    };
    if !cfg.safety.monitor {
        sup.event(
            Level::Stage,
            "safety-monitor-off",
            "none",
            "safety.monitor = false with safety.allow_unmonitored = true: levels 3 and 4 are not triggered by the supervisor",
        );
    }
    if priorities.realtime_refused {
        sup.event(Level::Stage, "realtime-refused", "none", "this user may not run real-time (SCHED_FIFO) threads (run as root, or raise RLIMIT_RTPRIO: `ulimit -r`): the scanner and the arm's controller run at their niceness, and on a small machine the loop then slows the scanner");
    }
    for note in disk_notes {
        // Said whatever the verbosity: the person starting the run can still act on it.
        say(true, format!("WARNING: {note}"));
        sup.event(Level::Stage, "disk-space", "none", note);
    }
    if priorities.shift != 0 {
        sup.event(Level::Stage, "priorities-shifted", "none", format!("this user may not lower a process's niceness (run as root, or raise RLIMIT_NICE: `ulimit -e`): every stage runs {} steps nicer than asked, so the scanner still comes before the loop, but other jobs on the machine at niceness 0 now compete with the scanner", priorities.shift));
    }
    let outcome = sup.run(&interrupted, &control);
    // The CPU the run took, read before the stages stop (their cleanup is
    // not per-frame work).
    sup.sample_cpu(now_ns());
    drop(control);
    if let Some(mut swap) = sup.swap.take() {
        let _ = swap.child.kill();
        let _ = swap.child.wait();
    }
    for (_, mut child, _) in sup.retiring.drain(..) {
        let _ = child.kill();
        let _ = child.wait();
    }

    // Stop whatever still runs: the scanner first, the controller last, so
    // the robot stage can still bring the arm to rest.
    let timeout = Duration::from_secs_f64(cfg.run.stop_timeout_s);
    for id in STAGE_IDS.iter().rev() {
        if let Some(s) = sup.stages.iter_mut().find(|s| s.id == *id) {
            s.stop(timeout);
        }
    }
    let _ = transport.remove_leftovers();
    let leftover_shm = transport.leftovers().len();
    for id in STAGE_IDS {
        let _ = std::fs::remove_file(ready_file(&run_dir, id));
    }

    let outcome_text = match &outcome {
        Outcome::Completed => "completed".to_string(),
        Outcome::Stopped => "stopped on request".to_string(),
        Outcome::Failed(why) => format!("failed: {why}"),
        Outcome::Interrupted => "interrupted".to_string(),
    };
    if let Outcome::Failed(why) = &outcome {
        sup.event(Level::Stage, "run-failed", "every stage stopped; records kept", why);
    }
    let exits: serde_json::Map<String, serde_json::Value> = sup.stages.iter().map(|s| (s.id.to_string(), json!(s.exit))).collect();
    let restarts: serde_json::Map<String, serde_json::Value> = sup.stages.iter().map(|s| (s.id.to_string(), json!(s.restarts.total))).collect();
    let extra = json!({
        "outcome": outcome_text,
        "stage_exit_codes": exits,
        "stage_restarts": restarts,
        "stage_hangs": sup.hangs,
        "stage_stalls": sup.stalls,
        "stage_starved": sup.starved,
        "priorities": priorities.json(),
        "longest_heartbeat_gap_ms": sup.longest_beat_gap_ns.iter().map(|(k, v)| (k.to_string(), json!(*v as f64 * 1e-6))).collect::<serde_json::Map<_, _>>(),
        "safety": sup.safety_json(),
        "leftover_shm_files": leftover_shm,
        "run_dir": run_dir.display().to_string(),
    });
    // Every event on the disk before the report counts them; the ones the
    // disk would not take go where the person running it sees them.
    for line in sup.events.close() {
        eprint!("supervisor: EVENT NOT WRITTEN TO events.jsonl: {line}");
    }
    let mut extra = extra;
    extra["records_lost"] = sup.records_lost_json();
    let (report, report_error) = match crate::report::write(&run_dir, &cfg, extra.clone(), Some(&sup.cpu)) {
        Ok(r) => {
            // The page is for people; the report it shows is already safe on the disk.
            if let Err(e) = crate::report_page::write(&run_dir, &r) {
                eprintln!("supervisor: cannot write {}: {e} (report.json has every figure)", crate::report_page::PAGE_FILE);
            }
            (Some(r), None)
        }
        Err(e) => {
            let mut short = extra;
            short["report_error"] = json!(e.to_string());
            short["events"] = crate::report::event_counts(&run_dir);
            let text = serde_json::to_string_pretty(&short).unwrap_or_default() + "\n";
            if let Err(why) = wire::records::write_reserved(&run_dir.join(crate::report::REPORT_FILE), text.as_bytes()) {
                eprintln!("supervisor: cannot write {} ({why}); the report:\n{text}", crate::report::REPORT_FILE);
            }
            (None, Some(e.to_string()))
        }
    };
    Ok(RunResult { run_dir, outcome, report, report_error, leftover_shm })
}

/// A warning when the disk holding `run_dir` has less free space than the
/// recording will take (`record.max_gb`, or every frame of the run).
fn recording_will_not_fit(cfg: &Pipeline, frame_bytes: u64, run_dir: &Path) -> Option<String> {
    if !cfg.record.enabled || !cfg.replay.from.is_empty() || frame_bytes == 0 {
        return None;
    }
    let every_frame = cfg.frames() * frame_bytes;
    let need = if cfg.record.max_gb > 0.0 { every_frame.min((cfg.record.max_gb * 1e9) as u64) } else { every_frame };
    let free = wire::records::free_bytes(run_dir)?;
    if need <= free {
        return None;
    }
    let then = match cfg.record.when_full {
        wire::config::WhenFull::KeepTracking => "then acquisition and tracking go on unrecorded (record.when_full = keep-tracking)",
        wire::config::WhenFull::EndRun => "then the run ends (record.when_full = end-run)",
    };
    Some(format!(
        "the disk holding {} has {:.2} GB free, and the recording needs {:.2} GB ({} frames of {:.1} MB): it will stop after about {} frames, {then}; free space, set record.max_gb, or --out a folder on a larger disk",
        run_dir.display(),
        free as f64 / 1e9,
        need as f64 / 1e9,
        need / frame_bytes,
        frame_bytes as f64 / 1e6,
        free / frame_bytes
    ))
}

/// iceoryx2 makes its global management segment readable and writable by
/// everyone; the run's shared memory is the user's alone.
fn owner_only(transport: &Transport) {
    use std::os::unix::fs::PermissionsExt;
    let Ok(dir) = std::fs::read_dir("/dev/shm") else { return };
    for e in dir.flatten() {
        if e.file_name().to_string_lossy().starts_with(&transport.prefix)
            && let Ok(m) = e.metadata()
        {
            let mode = m.permissions().mode();
            if mode & 0o077 != 0 {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(mode & 0o700));
            }
        }
    }
}

/// How often the supervisor looks at its stages, the arm and its socket.
const POLL: Duration = Duration::from_millis(5);

/// The niceness each stage runs at: as asked, or, where this user may not
/// lower niceness, all shifted up by the same amount so that the order
/// among the stages holds.
struct Priorities {
    asked: Vec<(&'static str, i32)>,
    shift: i32,
    /// Each stage's SCHED_FIFO priority as run (0: none).
    realtime: Vec<(&'static str, u32)>,
    /// Whether this user may not run real-time threads.
    realtime_refused: bool,
    /// The niceness the supervisor's watching runs at, where it could set it.
    supervisor: Option<i32>,
}

impl Priorities {
    fn for_stages(asked: impl IntoIterator<Item = (&'static str, i32)>) -> Priorities {
        let asked: Vec<_> = asked.into_iter().collect();
        let lowest = asked.iter().map(|&(_, n)| n).min().unwrap_or(0);
        // SAFETY: a plain query of this process's niceness.
        let own = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
        let shift = if lowest >= own || may_set_nice(lowest) { 0 } else { own - lowest };
        Priorities { asked, shift, realtime: Vec::new(), realtime_refused: false, supervisor: None }
    }

    fn applied(&self, id: &str) -> i32 {
        self.asked.iter().find(|(s, _)| *s == id).map_or(0, |&(_, n)| (n + self.shift).min(19))
    }

    fn json(&self) -> serde_json::Value {
        let nice: serde_json::Map<String, serde_json::Value> = self.asked.iter().map(|&(id, _)| (id.to_string(), json!(self.applied(id)))).collect();
        let realtime: serde_json::Map<String, serde_json::Value> = self.realtime.iter().map(|&(id, p)| (id.to_string(), json!(p))).collect();
        json!({"nice": nice, "shifted_by": self.shift, "realtime": realtime, "realtime_refused": self.realtime_refused, "supervisor_nice": self.supervisor})
    }
}

/// Whether this process may set a thread's niceness to `nice`: tried on a
/// short-lived thread of its own (on Linux a thread's niceness is its own).
fn may_set_nice(nice: i32) -> bool {
    // SAFETY: a plain syscall on the probing thread, which then ends.
    std::thread::spawn(move || unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) == 0 }).join().unwrap_or(false)
}

/// Whether this process may run a thread under SCHED_FIFO at `priority`:
/// tried on a short-lived thread of its own.
fn may_set_fifo(priority: u32) -> bool {
    // SAFETY: a plain syscall on the probing thread, which then ends.
    std::thread::spawn(move || unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &libc::sched_param { sched_priority: priority as i32 }) == 0 })
        .join()
        .unwrap_or(false)
}

/// How often every stage's CPU is read from /proc.
const CPU_SAMPLE_NS: u64 = 250_000_000;

/// A run in progress: the stages, the arm's watch, the event log.
struct Supervision<'a> {
    cfg: &'a Pipeline,
    run_dir: &'a Path,
    transport: &'a Transport,
    stages: Vec<Stage>,
    events: EventLog,
    verbose: bool,
    /// The supervisor's own channel to the controller (the e-stop line).
    arm: Option<ArmLink>,
    watch: Option<ArmWatch>,
    /// The controller has ended (power cut, or it died): the arm holds its
    /// pose on the brakes and nothing can move it.
    controller_gone: bool,
    stop_requested: bool,
    last_estimated: Option<u64>,
    last_commanded: Option<u64>,
    /// What each process's heartbeats said, by pid.
    liveness: std::collections::HashMap<u32, Liveness>,
    stalls: u32,
    /// The longest gap between two heartbeats of each stage, ns.
    longest_beat_gap_ns: std::collections::BTreeMap<&'static str, u64>,
    hangs: u32,
    /// A replacement starting beside the stage it replaces.
    swap: Option<Swap>,
    /// Replaced processes on their way out.
    retiring: Vec<(&'static str, Child, Instant)>,
    /// How the last swap went, for `supervisor status`.
    last_swap: Option<serde_json::Value>,
    /// Every stage's CPU, from /proc.
    cpu: crate::cpu::CpuAccount,
    cpu_sampled_ns: u64,
    /// Silent or stalled processes found waiting for a CPU, since when.
    starving: std::collections::HashMap<u32, u64>,
    starved: u32,
    /// Lines of their records each process could not write (from its
    /// heartbeats), by pid: its stage and the count.
    records_lost: std::collections::BTreeMap<u32, (&'static str, u64)>,
}

/// One process's heartbeats, on the supervisor's clock.
struct Liveness {
    last_beat_ns: u64,
    progress: u64,
    progress_changed_ns: u64,
    /// Whether it has handled any work yet (before that it may be planning:
    /// the beamformer locates the landmark on its first frame).
    worked: bool,
    /// Working, writing out what it holds, or done and ending.
    phase: wire::StagePhase,
    /// When its first heartbeat said it was ending.
    exiting_since_ns: Option<u64>,
}

/// A swap in progress: the new process, until it is ready.
struct Swap {
    stage: &'static str,
    child: Child,
    exe: PathBuf,
    args: Vec<String>,
    since_ns: u64,
}

impl Supervision<'_> {
    fn event(&mut self, level: Level, cause: &str, action: &str, outcome: impl Into<String>) {
        self.event_from(None, level, cause, action, outcome)
    }

    /// An event an operator's request caused: `source` says who asked.
    fn event_from(&mut self, source: Option<&str>, level: Level, cause: &str, action: &str, outcome: impl Into<String>) {
        let outcome = outcome.into();
        say(self.verbose, format!("{cause}: {action}: {outcome}"));
        self.events.record_from(source, level, cause, action, outcome, None);
    }

    fn stage(&mut self, id: &str) -> &mut Stage {
        self.stages.iter_mut().find(|s| s.id == id).expect("a known stage")
    }

    /// Starts `id` and waits until it is ready (start-up only).
    fn start_and_wait(&mut self, id: &'static str, interrupted: &AtomicBool) -> Result<(), Outcome> {
        let run_dir = self.run_dir;
        let startup = Duration::from_secs_f64(self.cfg.run.startup_timeout_s);
        let s = self.stage(id);
        if let Err(e) = s.start(run_dir) {
            return Err(Outcome::Failed(format!("cannot start {id} ({}): {e}", s.exe.display())));
        }
        let since = Instant::now();
        while !ready_file(run_dir, id).exists() {
            if interrupted.load(Ordering::SeqCst) {
                return Err(Outcome::Interrupted);
            }
            for s in self.stages.iter_mut() {
                if let Some(code) = s.reap() {
                    return Err(Outcome::Failed(format!("{} exited with code {code} while starting: {} (logs/{}.log)", s.id, log_tail(run_dir, s.id), s.id)));
                }
            }
            if since.elapsed() > startup {
                return Err(Outcome::Failed(format!("{id} did not become ready within {} s (logs/{id}.log)", startup.as_secs_f64())));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let s = self.stage(id);
        s.starting_since_ns = None;
        s.ready_at_ns = Some(now_ns());
        say(self.verbose, format!("{id} ready"));
        Ok(())
    }

    /// The console is no part of the loop: a console that cannot start is
    /// an event, and the run goes on without it. Its URL is printed.
    fn start_console(&mut self, interrupted: &AtomicBool) -> Result<(), Outcome> {
        match self.start_and_wait("console", interrupted) {
            Ok(()) => {
                let file = std::fs::read_to_string(self.run_dir.join("console.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
                match file.as_ref().and_then(|v| Some((v["url"].as_str()?.to_string(), v["igtl_port"].as_u64()?))) {
                    Some((url, igtl_port)) => {
                        eprintln!("console: {url}  (3D Slicer: OpenIGTLinkIF, client, {}, port {igtl_port})", self.cfg.console.listen);
                        if self.cfg.console.listen_address().is_ok_and(|a| !a.is_loopback()) {
                            eprintln!(
                                "WARNING: console.listen = {:?}: the console's page and images can be reached from other machines (each request still needs the token)",
                                self.cfg.console.listen
                            );
                        }
                    }
                    None => eprintln!("console: started, but its console.json cannot be read"),
                }
                Ok(())
            }
            Err(Outcome::Interrupted) => Err(Outcome::Interrupted),
            Err(why) => {
                let why = match why {
                    Outcome::Failed(w) => w,
                    _ => "did not start".into(),
                };
                if let Some(s) = self.stages.iter_mut().find(|s| s.id == "console") {
                    s.stop(Duration::from_millis(500));
                    s.down = true;
                }
                self.event(Level::Stage, "console-not-started", "run goes on without it", why);
                Ok(())
            }
        }
    }

    fn run(&mut self, interrupted: &AtomicBool, control: &ControlSocket) -> Outcome {
        match self.start_all(interrupted) {
            Ok(()) => self.watch_loop(interrupted, control),
            Err(o) => o,
        }
    }

    /// The controller, then the arm prepared (level 2, the workspace), then
    /// the other stages, consumers before producers.
    fn start_all(&mut self, interrupted: &AtomicBool) -> Result<(), Outcome> {
        self.start_and_wait("robot-sim", interrupted)?;
        let mut arm = ArmLink::connect(self.cfg, self.run_dir).map_err(|e| Outcome::Failed(format!("connecting to the arm's controller: {e}")))?;
        let workspace = arm.prepare(self.cfg, self.run_dir).map_err(|e| Outcome::Failed(format!("preparing the arm (level 2): {e}")))?;
        say(
            self.verbose,
            format!("arm at standby; safe workspace centred on {:?}, half-extents {:?} mm; level 2 loaded", workspace.centre.0, workspace.half_mm),
        );
        self.arm = Some(arm);
        self.watch = Some(ArmWatch::new(&self.cfg.safety, workspace));
        if self.cfg.console.enabled {
            self.start_console(interrupted)?;
        }
        for id in ["robot", "register", "beamform", "acquire"] {
            self.start_and_wait(id, interrupted)?;
        }
        owner_only(self.transport);
        Ok(())
    }

    fn watch_loop(&mut self, interrupted: &AtomicBool, control: &ControlSocket) -> Outcome {
        let node = match self.transport.node("supervisor") {
            Ok(n) => n,
            Err(e) => return Outcome::Failed(format!("supervisor's iceoryx2 node: {e}")),
        };
        let subscribers = (|| -> Result<_, Box<dyn std::error::Error>> {
            Ok((
                wire::iox::telemetry_service(&node)?.subscriber_builder().create()?,
                wire::iox::robot_command_service(&node)?.subscriber_builder().create()?,
                wire::iox::motion_service(&node)?.subscriber_builder().create()?,
                wire::iox::health_service(&node)?.subscriber_builder().create()?,
            ))
        })();
        let (telemetry, commands, motion, health) = match subscribers {
            Ok(s) => s,
            Err(e) => return Outcome::Failed(format!("supervisor's subscriptions: {e}")),
        };
        say(self.verbose, format!("acquiring {} frames at {} Hz", self.cfg.frames(), self.cfg.sequence.volume_rate_hz));
        let deadline = Instant::now() + Duration::from_secs_f64(self.cfg.wall_duration_s() * 1.5 + 30.0);
        let monitor = self.cfg.safety.monitor;
        loop {
            if interrupted.load(Ordering::SeqCst) {
                return Outcome::Interrupted;
            }
            control.serve(|r| self.answer(r));
            if self.stop_requested {
                self.event(Level::Stage, "stop-requested", "stop the run", "supervisor stop from the control socket");
                return Outcome::Stopped;
            }
            let now = now_ns();
            let mut actions = Vec::new();
            if let Some(watch) = self.watch.as_mut() {
                while let Ok(Some(t)) = telemetry.receive() {
                    actions.extend(watch.on_telemetry(t.payload(), now));
                }
                while let Ok(Some(c)) = commands.receive() {
                    self.last_commanded = Some(c.payload().frame);
                    actions.extend(watch.on_command(c.payload()));
                }
                if !self.controller_gone {
                    actions.extend(watch.on_tick(now));
                }
            }
            while let Ok(Some(m)) = motion.receive() {
                self.last_estimated = Some(m.payload().frame);
            }
            while let Ok(Some(b)) = health.receive() {
                self.on_heartbeat(b.payload(), now);
            }
            if now.saturating_sub(self.cpu_sampled_ns) >= CPU_SAMPLE_NS {
                self.sample_cpu(now);
            }
            self.find_hangs(now);
            self.find_stalls(now);
            for a in actions {
                // Without the monitor, only the robot stage's own misbehaviour
                // is acted on; levels 3 and 4 are not triggered.
                if monitor || matches!(a, Action::KillRobot { .. } | Action::Note { .. }) {
                    self.act(a);
                }
            }
            if let Some(outcome) = self.look_after_stages() {
                return outcome;
            }
            self.look_after_swap();
            if Instant::now() > deadline {
                return Outcome::Failed(format!("acquire did not finish {} s of acquisition in time", self.cfg.run.duration_s));
            }
            std::thread::sleep(POLL);
        }
    }

    fn on_heartbeat(&mut self, beat: &wire::Heartbeat, now: u64) {
        let (pid, progress) = (beat.pid, beat.progress);
        let Some(id) = self.stages.iter().find(|s| s.pid() == Some(pid)).map(|s| s.id) else { return };
        self.note_records_lost(id, pid, beat.records_lost as u64);
        let l = self.liveness.entry(pid).or_insert(Liveness {
            last_beat_ns: now,
            progress,
            progress_changed_ns: now,
            worked: false,
            phase: wire::StagePhase::Working,
            exiting_since_ns: None,
        });
        l.phase = wire::StagePhase::from_code(beat.phase);
        if l.phase == wire::StagePhase::Exiting {
            l.exiting_since_ns.get_or_insert(now);
        }
        let gap = self.longest_beat_gap_ns.entry(id).or_default();
        *gap = (*gap).max(now.saturating_sub(l.last_beat_ns));
        l.last_beat_ns = now;
        if l.progress != progress {
            l.progress = progress;
            l.progress_changed_ns = now;
            l.worked = true;
            self.starving.remove(&pid);
        }
    }

    /// A stage's count of lines it could not write: said once per stage,
    /// when the first is lost (the stage goes on; its lines are counted).
    fn note_records_lost(&mut self, id: &'static str, pid: u32, lost: u64) {
        let before = self.stage_records_lost(id);
        self.records_lost.insert(pid, (id, lost));
        if before == 0 && lost > 0 {
            self.event(Level::Stage, "records-lost", "none: the stage goes on", format!("{id} could not write {lost} lines of its records (a full or failing disk, or one too slow for them; logs/{id}.log names the file); it goes on and counts them (report.json records_lost)"));
        }
    }

    fn stage_records_lost(&self, id: &str) -> u64 {
        self.records_lost.values().filter(|(s, _)| *s == id).map(|(_, n)| n).sum()
    }

    /// Lines of records not written, per stage and the supervisor's own events.
    fn records_lost_json(&self) -> serde_json::Value {
        let mut m: serde_json::Map<String, serde_json::Value> = self.stages.iter().map(|s| (s.id.to_string(), json!(self.stage_records_lost(s.id)))).collect();
        m.insert("supervisor_events_unwritten".into(), json!(self.events.unwritten()));
        serde_json::Value::Object(m)
    }

    /// Reads every stage process's CPU (a replacement starting and the
    /// ones retiring count for their stage).
    fn sample_cpu(&mut self, now: u64) {
        let mut processes: Vec<(&'static str, u32)> = self.stages.iter().filter_map(|s| Some((s.id, s.pid()?))).collect();
        processes.extend(self.swap.as_ref().map(|s| (s.stage, s.child.id())));
        processes.extend(self.retiring.iter().map(|(id, c, _)| (*id, c.id())));
        self.cpu.sample(now, processes);
        self.cpu_sampled_ns = now;
    }

    /// Whether a silent or stalled stage is waiting for a CPU rather than
    /// hung, and still within `run.starved_timeout_ms` of its wait: the
    /// first time, the wait is recorded as an event.
    fn spare_if_starved(&mut self, id: &'static str, pid: u32, quiet_ns: u64, now: u64) -> bool {
        let limit = (self.cfg.run.starved_timeout_ms * 1e6) as u64;
        if quiet_ns > limit || !self.cpu.starved(id, pid, now) {
            return false;
        }
        if let std::collections::hash_map::Entry::Vacant(e) = self.starving.entry(pid) {
            e.insert(now);
            self.starved += 1;
            self.event(Level::Stage, "stage-starved", "wait", format!("{id} (pid {pid}) quiet for {:.0} ms but runnable, waiting for a CPU (other work holds the machine): not taken for hung for up to run.starved_timeout_ms = {:.0} ms", quiet_ns as f64 * 1e-6, self.cfg.run.starved_timeout_ms));
        }
        true
    }

    /// Kills a stage its heartbeats say is not working; its restart policy
    /// then applies, as for any stage that ended.
    fn kill_unresponsive(&mut self, id: &'static str, pid: u32, cause: &str, why: String) {
        self.liveness.remove(&pid);
        self.stage(id).signal(libc::SIGKILL);
        self.event(Level::Stage, cause, "killed", format!("{id} (pid {pid}) {why}; killed, its restart policy applies"));
    }

    /// A running, ready stage whose heartbeats stopped is hung (SIGSTOP, a
    /// frozen machine, a deadlock that took the whole process). One whose
    /// heartbeat said its work was done is ending, and has
    /// `run.stop_timeout_s` from then to exit (a slow disk can hold its
    /// last writes for longer than the hang timeout).
    /// The controller is watched through its telemetry instead (levels 3
    /// and 4).
    fn find_hangs(&mut self, now: u64) {
        let timeout = (self.cfg.run.hang_timeout_ms * 1e6) as u64;
        let exit_timeout = (self.cfg.run.stop_timeout_s * 1e9) as u64;
        let hung: Vec<(&'static str, u32, u64, bool)> = self
            .stages
            .iter()
            .filter(|s| s.id != "robot-sim" && s.starting_since_ns.is_none())
            .filter_map(|s| {
                let pid = s.pid()?;
                let l = self.liveness.get(&pid)?;
                let (quiet, limit) = match l.exiting_since_ns {
                    Some(since) => (now.saturating_sub(since), exit_timeout),
                    None => (now.saturating_sub(l.last_beat_ns), timeout),
                };
                (quiet > limit).then_some((s.id, pid, quiet, l.exiting_since_ns.is_some()))
            })
            .collect();
        for (id, pid, quiet, exiting) in hung {
            if self.spare_if_starved(id, pid, quiet, now) {
                continue;
            }
            self.hangs += 1;
            let why = if exiting {
                format!("said its work was done {:.0} ms ago and has not exited (run.stop_timeout_s)", quiet as f64 * 1e-6)
            } else {
                format!("sent no heartbeat for {:.0} ms", quiet as f64 * 1e-6)
            };
            self.kill_unresponsive(id, pid, "stage-hung", why);
        }
    }

    /// A ready stage whose loop stopped handling work while the stage that
    /// feeds it kept working is stalled (a deadlock the heartbeat thread
    /// does not see).
    fn find_stalls(&mut self, now: u64) {
        let timeout = (self.cfg.run.stall_timeout_ms * 1e6) as u64;
        let stage = |id: &str| self.stages.iter().find(|s| s.id == id).expect("a known stage");
        let last_change = |id: &str| stage(id).pid().and_then(|pid| self.liveness.get(&pid)).map(|l| l.progress_changed_ns);
        // When the stage before it last handled something: only once it has
        // worked (a heartbeat that arrives from a process just killed makes a
        // fresh entry, which is no sign of input for the next stage).
        let last_work = |id: &str| stage(id).pid().and_then(|pid| self.liveness.get(&pid)).filter(|l| l.worked).map(|l| l.progress_changed_ns);
        let phase = |id: &str| stage(id).pid().and_then(|pid| self.liveness.get(&pid)).map_or(wire::StagePhase::Working, |l| l.phase);
        // Until its first piece of work a stage may be planning it (the
        // beamformer locating the landmark, slow on a busy machine): it
        // has the startup's time for that.
        let first_work = (self.cfg.run.startup_timeout_s * 1e9) as u64;
        let allowed = |id: &str| match stage(id).pid().and_then(|pid| self.liveness.get(&pid)) {
            Some(l) if !l.worked => first_work.max(timeout),
            _ => timeout,
        };
        // Ready for a whole timeout.
        let settled = |id: &str| stage(id).ready_at_ns.is_some_and(|t| now.saturating_sub(t) > timeout);
        let mut stalled = Vec::new();
        for (id, upstream) in [("acquire", None), ("beamform", Some("acquire")), ("register", Some("beamform")), ("robot", Some("register"))] {
            let (Some(pid), Some(changed)) = (stage(id).pid(), last_change(id)) else { continue };
            // Fed: the stage before it has been up all along and kept working
            // on input for it (a downstream stage waiting for a restarted
            // one, or for a scanner that only writes out its recording, is
            // not stalled).
            let fed = upstream
                .is_none_or(|u| settled(u) && phase(u) == wire::StagePhase::Working && last_work(u).is_some_and(|t| now.saturating_sub(t) < timeout / 2));
            // A stage whose work is done handles nothing more, rightly.
            let ending = phase(id) == wire::StagePhase::Exiting;
            if settled(id) && now.saturating_sub(changed) > allowed(id) && fed && !ending {
                stalled.push((id, pid, now - changed));
            }
        }
        for (id, pid, idle) in stalled {
            if self.spare_if_starved(id, pid, idle, now) {
                continue;
            }
            self.stalls += 1;
            self.kill_unresponsive(
                id,
                pid,
                "stage-stalled",
                format!("handled nothing for {:.0} ms while its input kept coming (its heartbeat went on)", idle as f64 * 1e-6),
            );
        }
    }

    /// Carries out one of the watch's actions and records it.
    fn act(&mut self, action: Action) {
        match action {
            Action::EStop { cause, detail } => self.estop(cause, &detail),
            Action::PowerCut { cause, detail } => self.power_cut(cause, &detail),
            Action::KillRobot { cause, detail } => {
                self.stage("robot").signal(libc::SIGKILL);
                self.event(Level::CommandBounds, cause, "robot stage killed", detail);
            }
            Action::Note { level, cause, detail } => self.event(level, cause, "none", detail),
        }
    }

    /// Level 3, through the supervisor's own channel; a controller that does
    /// not take it has its power cut at once.
    fn estop(&mut self, cause: &str, detail: &str) {
        self.estop_from(None, cause, detail)
    }

    /// As [`Self::estop`], for an operator's request: the event says who asked.
    fn estop_from(&mut self, source: Option<&str>, cause: &str, detail: &str) {
        if self.controller_gone {
            return;
        }
        let sent = self.arm.as_mut().map(|a| a.estop());
        match sent {
            Some(Ok(())) => {
                if let Some(w) = self.watch.as_mut() {
                    w.estop_sent(now_ns());
                }
                self.event_from(source, Level::EStop, cause, "e-stop", format!("{detail}; e-stop sent"));
            }
            Some(Err(e)) => {
                self.event_from(source, Level::EStop, cause, "e-stop", format!("{detail}; the e-stop was not taken: {e}"));
                self.power_cut("estop-not-taken", "the controller did not answer the e-stop");
            }
            None => self.power_cut(cause, detail),
        }
    }

    /// Level 4: the arm's power off and its controller ended; the probe
    /// stays where it is, on the brakes.
    fn power_cut(&mut self, cause: &str, detail: &str) {
        if self.controller_gone {
            return;
        }
        let told = self.arm.as_mut().map(|a| a.power_cut());
        let sim = self.stage("robot-sim");
        sim.signal(libc::SIGKILL);
        sim.down = true;
        self.controller_gone = true;
        self.arm = None;
        if let Some(w) = self.watch.as_mut() {
            w.power_cut_done();
        }
        let how = match told {
            Some(Ok(())) => "power cut, then the controller ended",
            _ => "the controller ended (it did not take the power cut)",
        };
        self.event(Level::PowerCut, cause, "power cut", format!("{detail}; {how}; the arm holds its pose on the brakes"));
    }

    /// Reaps what ended, restarts what its policy restarts, decides whether
    /// the run goes on. `Some` ends the run.
    fn look_after_stages(&mut self) -> Option<Outcome> {
        let now = now_ns();
        let mut ended = Vec::new();
        for s in self.stages.iter_mut() {
            if let Some(code) = s.reap() {
                ended.push((s.id, code));
            }
            if s.starting_since_ns.is_some_and(|_| ready_file(self.run_dir, s.id).exists()) {
                let took_ms = (now - s.starting_since_ns.unwrap_or(now)) as f64 * 1e-6;
                s.starting_since_ns = None;
                s.ready_at_ns = Some(now);
                let id = s.id;
                say(self.verbose, format!("{id} ready again after {took_ms:.0} ms"));
                self.events.record(Level::Stage, "stage-ready", "none", format!("{id} ready {took_ms:.0} ms after its restart"), None);
            }
        }
        for (id, code) in ended {
            if let Some(o) = self.on_exit(id, code, now) {
                return Some(o);
            }
        }
        // Restarts that are due.
        let due: Vec<&'static str> = self.stages.iter().filter(|s| s.restart_at_ns.is_some_and(|t| now >= t)).map(|s| s.id).collect();
        for id in due {
            if id == "robot" && self.controller_gone {
                let s = self.stage(id);
                s.restart_at_ns = None;
                s.down = true;
                self.event(Level::Stage, "stage-not-restarted", "stays down", "robot: the arm's controller has ended; nothing to drive");
                continue;
            }
            let run_dir = self.run_dir;
            let s = self.stage(id);
            let attempt = s.restarts.total;
            match s.start(run_dir) {
                Ok(()) => {
                    let pid = s.pid().unwrap_or(0);
                    self.event(Level::Stage, "stage-restarted", "restart", format!("{id} started again (restart {attempt}, pid {pid})"));
                }
                Err(e) => {
                    s.down = true;
                    self.event(Level::Stage, "stage-restart-failed", "stays down", format!("{id}: {e}"));
                }
            }
        }
        None
    }

    /// `supervisor reset`: only an arm latched in an e-stop, and at rest.
    fn reset_estop(&mut self) -> Result<(), String> {
        if self.controller_gone {
            return Err("the arm's controller has ended: there is nothing to reset".into());
        }
        let last = self.watch.as_ref().and_then(|w| w.last());
        if last.is_none_or(|t| t.state != wire::ControllerState::EmergencyStop as u32) {
            return Err(format!(
                "the arm is not in an e-stop (controller state {}): nothing to reset",
                last.map_or("unknown".to_string(), |t| t.state.to_string())
            ));
        }
        if last.is_some_and(|t| t.velocity_mm_s != wire::WorldMm::ZERO) {
            return Err("the arm is still braking: reset once it is at rest".into());
        }
        let arm = self.arm.as_mut().ok_or("the supervisor has no connection to the controller")?;
        match arm.reset_estop() {
            Ok(()) => {
                self.event(
                    Level::EStop,
                    "estop-reset",
                    "arm to standby",
                    "supervisor reset from the control socket: e-stop released, the arm at standby; tracking resumes with the next estimate",
                );
                Ok(())
            }
            Err(e) => {
                let why = format!("the controller refused the reset: {e}");
                self.event(Level::EStop, "estop-reset", "none", why.clone());
                Err(why)
            }
        }
    }

    fn on_exit(&mut self, id: &'static str, code: i32, now: u64) -> Option<Outcome> {
        let tail = log_tail(self.run_dir, id);
        match id {
            "acquire" if code == 0 => {
                // Let the last frames through the loop before stopping.
                std::thread::sleep(Duration::from_millis(300));
                return Some(Outcome::Completed);
            }
            "acquire" => return Some(Outcome::Failed(format!("acquire exited with code {code}: {tail} (logs/acquire.log)"))),
            "robot-sim" if self.controller_gone => return None,
            "robot-sim" => {
                // The controller ending is the arm losing power: it holds
                // its pose on the brakes. The acquisition goes on.
                self.controller_gone = true;
                self.arm = None;
                if let Some(w) = self.watch.as_mut() {
                    w.power_cut_done();
                }
                self.stage(id).down = true;
                self.event(
                    Level::PowerCut,
                    "controller-ended",
                    "none: the arm has no power",
                    format!("robot-sim exited with code {code}: {tail}; the arm holds its pose on the brakes; acquisition goes on"),
                );
                return None;
            }
            _ => {}
        }
        let removed = self.transport.remove_dead_nodes().unwrap_or_default();
        let cleaned = if removed.is_empty() { String::new() } else { format!("; stale resources of {} removed", removed.join(", ")) };
        let s = self.stage(id);
        let decision = s.restarts.on_exit(code, now);
        let while_missing = s.while_missing;
        let outcome = match decision {
            AfterExit::RestartAt { at_ns, attempt } => {
                s.restart_at_ns = Some(at_ns);
                format!("restart {attempt} in {:.0} ms", (at_ns - now) as f64 * 1e-6)
            }
            AfterExit::NotRestarted => {
                s.down = true;
                format!("not restarted (restart = {:?})", s.restarts.policy())
            }
            AfterExit::GaveUp { restarts } => {
                s.down = true;
                format!("not restarted: {restarts} restarts already within stages.{id}.restart_window_s")
            }
        };
        let stays_down = self.stage(id).down;
        self.event(
            Level::Stage,
            "stage-exited",
            if stays_down { "stays down" } else { "restart" },
            format!("{id} exited with code {code}: {tail}{cleaned}; {outcome}"),
        );
        if while_missing == WhileMissing::Stop && !self.controller_gone {
            let stopped = self.arm.as_mut().map(|a| a.controlled_stop());
            let how = match stopped {
                Some(Ok(())) => "controlled stop".to_string(),
                Some(Err(e)) => format!("controlled stop refused: {e}"),
                None => "no channel to the controller".to_string(),
            };
            self.event(Level::Stage, "stage-missing", "controlled stop", format!("{id} is missing and stages.{id}.while_missing = \"stop\": {how}"));
        }
        None
    }

    /// A control-socket request.
    fn answer(&mut self, r: control::Request) -> serde_json::Value {
        match r {
            control::Request::Status => json!({"ok": true, "status": self.status_json()}),
            control::Request::EStop { source } => {
                if self.controller_gone {
                    return json!({"ok": false, "error": "the arm's controller has ended: the arm has no power already"});
                }
                let source = source.unwrap_or_else(|| "control socket".into());
                self.estop_from(Some(&source), "estop-requested", &format!("e-stop asked for from the {source}"));
                json!({"ok": true, "estop": "sent"})
            }
            control::Request::Reset => match self.reset_estop() {
                Ok(()) => json!({"ok": true, "reset": "the e-stop is released and the arm is at standby; the robot stage tracks again with its next estimate"}),
                Err(e) => json!({"ok": false, "error": e}),
            },
            control::Request::Stop { source } => {
                let source = source.unwrap_or_else(|| "control socket".into());
                self.event_from(Some(&source), Level::Stage, "stop-requested", "every stage stopped", format!("stop asked for from the {source}"));
                self.stop_requested = true;
                json!({"ok": true, "stop": "stopping every stage"})
            }
            control::Request::Swap { stage, exec, args } => match self.start_swap(&stage, exec, args) {
                Ok(pid) => json!({"ok": true, "swap": "started", "stage": stage, "pid": pid}),
                Err(e) => json!({"ok": false, "error": e}),
            },
        }
    }

    /// Starts the replacement of `id` beside it; it takes over once ready.
    fn start_swap(&mut self, id: &str, exec: Option<String>, args: Option<Vec<String>>) -> Result<u32, String> {
        let stage: &'static str =
            match id {
                "beamform" => "beamform",
                "register" => "register",
                "acquire" => return Err("acquire cannot be swapped: a new scanner process would start the sequence and the recording again".into()),
                "robot" => return Err(
                    "robot cannot be swapped: two control stages would drive one arm; stop the run, or kill it and let its restart policy start the new one"
                        .into(),
                ),
                "robot-sim" => return Err("robot-sim is the arm's controller: it cannot be swapped while the arm is powered".into()),
                other => return Err(format!("no stage {other:?}: swap beamform or register")),
            };
        if self.swap.is_some() {
            return Err("a swap is already in progress".into());
        }
        let s = self.stages.iter().find(|s| s.id == stage).expect("a known stage");
        if !s.is_running() || s.starting_since_ns.is_some() {
            return Err(format!("{stage} is not running and ready now"));
        }
        let exe = match exec {
            Some(e) => find_executable(&e).map_err(|searched| format!("--exec {e:?}: no such executable (looked in {searched})"))?,
            None => s.exe.clone(),
        };
        let args = args.unwrap_or_else(|| s.args.clone());
        let child = spawn(stage, &exe, &args, s.nice, self.run_dir, "swap").map_err(|e| format!("cannot start {} for {stage}: {e}", exe.display()))?;
        let pid = child.id();
        self.event(
            Level::Stage,
            "swap-started",
            "start the replacement",
            format!("{stage}: {} (pid {pid}) starting beside pid {}", exe.display(), s.pid().unwrap_or(0)),
        );
        self.last_swap = Some(json!({"stage": stage, "pid": pid, "outcome": "pending"}));
        self.swap = Some(Swap { stage, child, exe, args, since_ns: now_ns() });
        Ok(pid)
    }

    /// Hands over once the replacement is ready (its pid in the ready file);
    /// a replacement that ends first leaves the old stage as it was.
    fn look_after_swap(&mut self) {
        let timeout = Duration::from_secs_f64(self.cfg.run.stop_timeout_s);
        self.retiring.retain_mut(|(_, child, since)| {
            if matches!(child.try_wait(), Ok(Some(_))) {
                return false;
            }
            if since.elapsed() > timeout {
                let _ = child.kill();
                let _ = child.wait();
                return false;
            }
            true
        });
        let Some(mut swap) = self.swap.take() else { return };
        let stage = swap.stage;
        if let Ok(Some(status)) = swap.child.try_wait() {
            self.last_swap = Some(json!({"stage": stage, "pid": swap.child.id(), "outcome": format!("failed: exited with code {}", exit_code(status))}));
            self.event(
                Level::Stage,
                "swap-failed",
                "keep the old one",
                format!("{stage}: the replacement exited with code {} before it was ready (logs/{stage}.log)", exit_code(status)),
            );
            return;
        }
        let pid = swap.child.id();
        let ready = std::fs::read_to_string(ready_file(self.run_dir, stage)).ok().and_then(|t| t.trim().parse::<u32>().ok()) == Some(pid);
        if !ready {
            if now_ns().saturating_sub(swap.since_ns) > (self.cfg.run.startup_timeout_s * 1e9) as u64 {
                let _ = swap.child.kill();
                let _ = swap.child.wait();
                self.last_swap = Some(json!({"stage": stage, "pid": pid, "outcome": "failed: not ready in time"}));
                self.event(Level::Stage, "swap-failed", "keep the old one", format!("{stage}: the replacement was not ready within run.startup_timeout_s"));
            } else {
                self.swap = Some(swap);
            }
            return;
        }
        let took_ms = now_ns().saturating_sub(swap.since_ns) as f64 * 1e-6;
        let s = self.stage(stage);
        let old = s.child.replace(swap.child);
        s.exe = swap.exe;
        s.args = swap.args;
        s.starting_since_ns = None;
        s.ready_at_ns = Some(now_ns());
        let old_pid = old.as_ref().map_or(0, Child::id);
        if let Some(old) = old {
            // SAFETY: signalling our own child, not yet reaped.
            unsafe { libc::kill(old.id() as libc::pid_t, libc::SIGTERM) };
            self.retiring.push((stage, old, Instant::now()));
        }
        self.last_swap = Some(json!({"stage": stage, "pid": pid, "outcome": "done", "ready_after_ms": took_ms}));
        self.event(
            Level::Stage,
            "stage-swapped",
            "stop the old one",
            format!("{stage}: pid {pid} ready after {took_ms:.0} ms and took over; pid {old_pid} stopping"),
        );
    }

    fn status_json(&self) -> serde_json::Value {
        let stages: Vec<_> = self
            .stages
            .iter()
            .map(|s| {
                json!({
                    "stage": s.id,
                    "pid": s.pid(),
                    "running": s.is_running(),
                    "ready": s.is_running() && s.starting_since_ns.is_none(),
                    "restarts": s.restarts.total,
                    "last_exit_code": s.exit,
                    "restart_pending": s.restart_at_ns.is_some(),
                    "down": s.down,
                    "records_lost": self.stage_records_lost(s.id),
                })
            })
            .collect();
        json!({
            "run_dir": self.run_dir.display().to_string(),
            "stages": stages,
            "frames": {"last_estimated": self.last_estimated, "last_commanded": self.last_commanded},
            "swap_pending": self.swap.is_some(),
            "last_swap": self.last_swap,
            "safety": self.safety_json(),
            "cpu": self.cpu.status(),
            "records_lost": self.records_lost_json(),
        })
    }

    fn safety_json(&self) -> serde_json::Value {
        let Some(w) = self.watch.as_ref() else { return json!({"monitor": self.cfg.safety.monitor, "prepared": false}) };
        let c = w.counts();
        let arm = w.last().map(|t| json!({"state": t.state, "actual_mm": t.actual.position.0, "speed_mm_s": t.velocity_mm_s.norm()}));
        json!({
            "monitor": self.cfg.safety.monitor,
            "prepared": true,
            "workspace": {"centre_mm": w.workspace().centre.0, "half_mm": w.workspace().half_mm},
            "controller_gone": self.controller_gone,
            "stopping": w.is_stopping(),
            "estops": c.estops,
            "power_cuts": c.power_cuts,
            "robot_kills": c.robot_kills,
            "telemetry_samples": c.telemetry_samples,
            "samples_outside_workspace": c.outside_workspace,
            "max_outside_workspace_mm": c.max_outside_mm,
            "samples_over_speed": c.over_speed,
            "longest_estop_to_rest_ms": c.longest_stop_ns as f64 * 1e-6,
            "arm": arm,
        })
    }
}
