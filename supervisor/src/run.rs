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

use crate::pipeline::{self, LoadError, Override};
use serde_json::json;
use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use wire::config::{Pipeline, STAGE_IDS};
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

struct Stage {
    id: &'static str,
    child: Child,
    exit: Option<i32>,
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

fn spawn(id: &'static str, exe: &Path, args: &[String], nice: i32, run_dir: &Path) -> std::io::Result<Child> {
    let log = File::create(run_dir.join("logs").join(format!("{id}.log")))?;
    let mut cmd = Command::new(exe);
    cmd.arg("--run-dir").arg(run_dir).args(args).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // Own process group: a Ctrl-C at the terminal reaches the
            // supervisor, which then stops the stages in order.
            libc::setpgid(0, 0);
            // If the supervisor dies, its stages are told to stop.
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if nice != 0 {
                libc::setpriority(libc::PRIO_PROCESS, 0, nice);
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

impl Stage {
    fn poll(&mut self) -> Option<i32> {
        if self.exit.is_none() {
            if let Ok(Some(status)) = self.child.try_wait() {
                self.exit = Some(status.code().unwrap_or_else(|| 128 + std::os::unix::process::ExitStatusExt::signal(&status).unwrap_or(0)));
            }
        }
        self.exit
    }

    /// SIGTERM, then SIGKILL after the timeout; always reaps.
    fn stop(&mut self, timeout: Duration) {
        if self.poll().is_some() {
            return;
        }
        let pid = self.child.id() as libc::pid_t;
        // SAFETY: signalling our own child.
        unsafe { libc::kill(pid, libc::SIGTERM) };
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.poll().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        if let Ok(status) = self.child.wait() {
            self.exit = Some(status.code().unwrap_or(128 + libc::SIGKILL));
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
    let mut cfg = pipeline::load(&opts.pipeline, &opts.overrides)?;
    let mut executables = Vec::new();
    for id in STAGE_IDS {
        let spec = cfg.stages.get(id).expect("every id has a spec");
        let exe = find_executable(&spec.exec).map_err(|searched| StartError::Executable { stage: id.into(), exec: spec.exec.clone(), searched })?;
        executables.push((id, exe, spec.args.clone(), spec.nice_for(id)));
    }
    let run_dir = make_run_dir(&cfg, opts.out.as_deref())?;
    let transport = if cfg.run.iox_prefix.is_empty() {
        Transport::unique("td", &std::env::temp_dir().join("tandem-iox"))
    } else {
        Transport { prefix: cfg.run.iox_prefix.clone(), root: std::env::temp_dir().join("tandem-iox").join(&cfg.run.iox_prefix) }
    };
    cfg.run.iox_prefix = transport.prefix.clone();
    cfg.run.iox_root = transport.root.display().to_string();
    let write = |p: PathBuf, t: String| std::fs::write(&p, t).map_err(|source| StartError::RunFolder { path: p, source });
    write(run_dir.join(PIPELINE_FILE), cfg.to_toml())?;
    write(run_dir.join("pipeline.source.toml"), std::fs::read_to_string(&opts.pipeline).unwrap_or_default())?;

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

    let mut stages: Vec<Stage> = Vec::new();
    let outcome = run_stages(&cfg, &executables, &run_dir, &mut stages, &interrupted, opts.verbose);

    // Stop whatever still runs: the scanner first, the controller last, so
    // the robot stage can still bring the arm to rest.
    let timeout = Duration::from_secs_f64(cfg.run.stop_timeout_s);
    for id in ["acquire", "beamform", "register", "robot", "robot-sim"] {
        if let Some(s) = stages.iter_mut().find(|s| s.id == id) {
            s.stop(timeout);
        }
    }
    let _ = transport.remove_leftovers();
    let leftover_shm = transport.leftovers().len();
    for id in STAGE_IDS {
        let _ = std::fs::remove_file(ready_file(&run_dir, id));
    }

    if let Outcome::Failed(why) = &outcome {
        if let Ok(mut events) = wire::events::EventLog::open(&run_dir, "supervisor") {
            let _ = events.record(wire::events::Level::Stage, "run-failed", "every stage stopped; records kept", why.clone(), None);
        }
    }
    let exits: serde_json::Map<String, serde_json::Value> = stages.iter().map(|s| (s.id.to_string(), json!(s.exit))).collect();
    let outcome_text = match &outcome {
        Outcome::Completed => "completed".to_string(),
        Outcome::Failed(why) => format!("failed: {why}"),
        Outcome::Interrupted => "interrupted".to_string(),
    };
    let extra = json!({
        "outcome": outcome_text,
        "stage_exit_codes": exits,
        "leftover_shm_files": leftover_shm,
        "run_dir": run_dir.display().to_string(),
    });
    let (report, report_error) = match crate::report::write(&run_dir, &cfg, extra) {
        Ok(r) => (Some(r), None),
        Err(e) => {
            let _ = std::fs::write(run_dir.join("report.json"), serde_json::to_string_pretty(&json!({"outcome": outcome_text, "report_error": e.to_string(), "events": crate::report::event_counts(&run_dir)})).unwrap_or_default());
            (None, Some(e.to_string()))
        }
    };
    Ok(RunResult { run_dir, outcome, report, report_error, leftover_shm })
}

fn run_stages(
    cfg: &Pipeline,
    executables: &[(&'static str, PathBuf, Vec<String>, i32)],
    run_dir: &Path,
    stages: &mut Vec<Stage>,
    interrupted: &AtomicBool,
    verbose: bool,
) -> Outcome {
    let startup = Duration::from_secs_f64(cfg.run.startup_timeout_s);
    for (id, exe, args, nice) in executables {
        let child = match spawn(id, exe, args, *nice, run_dir) {
            Ok(c) => c,
            Err(e) => return Outcome::Failed(format!("cannot start {id} ({}): {e}", exe.display())),
        };
        stages.push(Stage { id, child, exit: None });
        let since = Instant::now();
        while !ready_file(run_dir, id).exists() {
            if interrupted.load(Ordering::SeqCst) {
                return Outcome::Interrupted;
            }
            for s in stages.iter_mut() {
                if let Some(code) = s.poll() {
                    return Outcome::Failed(format!("{} exited with code {code} while starting: {} (logs/{}.log)", s.id, log_tail(run_dir, s.id), s.id));
                }
            }
            if since.elapsed() > startup {
                return Outcome::Failed(format!("{id} did not become ready within {} s (logs/{id}.log)", startup.as_secs_f64()));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        say(verbose, format!("{id} ready"));
    }
    say(verbose, format!("acquiring {} frames at {} Hz", cfg.frames(), cfg.sequence.volume_rate_hz));
    let deadline = Instant::now() + Duration::from_secs_f64(cfg.run.duration_s * 1.5 + 30.0);
    loop {
        if interrupted.load(Ordering::SeqCst) {
            return Outcome::Interrupted;
        }
        for s in stages.iter_mut() {
            match (s.id, s.poll()) {
                ("acquire", Some(0)) => {
                    // Let the last frames through the loop before stopping.
                    std::thread::sleep(Duration::from_millis(300));
                    return Outcome::Completed;
                }
                (_, Some(code)) => {
                    return Outcome::Failed(format!("{} exited with code {code}: {} (logs/{}.log)", s.id, log_tail(run_dir, s.id), s.id));
                }
                _ => {}
            }
        }
        if Instant::now() > deadline {
            return Outcome::Failed(format!("acquire did not finish {} s of acquisition in time", cfg.run.duration_s));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
