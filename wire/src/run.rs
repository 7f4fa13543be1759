//! What every stage process does the same way: find its run folder, read
//! the resolved pipeline, open the run's transport, say when it is ready,
//! log, and exit with a code the supervisor understands.
//!
//! A stage is started as `<stage> --run-dir DIR [extra args]`; it reads
//! `DIR/pipeline.toml`, which the supervisor wrote with every default filled
//! in and the run's iceoryx2 prefix set.

use crate::StagePhase;
use crate::config::{Override, Pipeline};
use crate::iox::Transport;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Exit codes of every stage binary.
pub mod exit {
    /// Ran to the end or stopped on request.
    pub const OK: i32 = 0;
    /// Failed while running (the log says why).
    pub const FAILED: i32 = 1;
    /// Could not start: bad arguments or configuration.
    pub const BAD_START: i32 = 2;
}

/// Records of a CSV file that may wait for the disk: ten seconds of the
/// arm's 1 kHz telemetry. A disk slower than that drops lines (counted).
const CSV_QUEUE: usize = 10_000;

/// The resolved pipeline file inside a run folder.
pub const PIPELINE_FILE: &str = "pipeline.toml";

/// A stage's view of its run.
pub struct RunContext {
    pub stage: &'static str,
    pub run_dir: PathBuf,
    pub config: Pipeline,
    pub transport: Transport,
    /// Arguments after `--run-dir DIR`, for the stage to interpret.
    pub extra_args: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("usage: {0} --run-dir DIR (the supervisor starts stages this way; DIR holds pipeline.toml)")]
    Usage(&'static str),
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path} is not a valid pipeline: {source}")]
    Parse { path: PathBuf, source: toml::de::Error },
    #[error("{path} has no iceoryx2 prefix (run.iox_prefix): start the stage through the supervisor, or set it")]
    NoTransport { path: PathBuf },
    #[error("{0} needs a number of seconds, 0 or more")]
    BadHook(&'static str),
    #[error("{0}")]
    BadSet(String),
}

impl RunContext {
    /// Reads the arguments and the run's pipeline.
    pub fn from_args(stage: &'static str) -> Result<RunContext, RunError> {
        let mut args = std::env::args().skip(1);
        let mut run_dir = None;
        let mut extra_args = Vec::new();
        while let Some(a) = args.next() {
            if a == "--run-dir" {
                run_dir = Some(PathBuf::from(args.next().ok_or(RunError::Usage(stage))?));
            } else if let Some(v) = a.strip_prefix("--run-dir=") {
                run_dir = Some(PathBuf::from(v));
            } else {
                extra_args.push(a);
            }
        }
        let run_dir = run_dir.ok_or(RunError::Usage(stage))?;
        take_hooks(&mut extra_args)?;
        let sets = take_sets(&mut extra_args)?;
        let mut ctx = RunContext::load(stage, &run_dir, extra_args)?;
        if !sets.is_empty() {
            ctx.config = with_sets(&ctx.config, &sets)?;
            let texts: Vec<&str> = sets.iter().map(|o| o.text.as_str()).collect();
            log(stage, format!("this process's settings beside the run's: {}", texts.join(" ")));
        }
        Ok(ctx)
    }

    pub fn load(stage: &'static str, run_dir: &Path, extra_args: Vec<String>) -> Result<RunContext, RunError> {
        let path = run_dir.join(PIPELINE_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| RunError::Read { path: path.clone(), source })?;
        let config = Pipeline::from_toml(&text).map_err(|source| RunError::Parse { path: path.clone(), source })?;
        if config.run.iox_prefix.is_empty() || config.run.iox_root.is_empty() {
            return Err(RunError::NoTransport { path });
        }
        let transport = Transport { prefix: config.run.iox_prefix.clone(), root: PathBuf::from(&config.run.iox_root) };
        Ok(RunContext { stage, run_dir: run_dir.to_path_buf(), config, transport, extra_args })
    }

    /// A file in the run folder.
    pub fn path(&self, name: &str) -> PathBuf {
        self.run_dir.join(name)
    }

    /// Tells the supervisor this stage has opened its services and can run:
    /// the file's existence says so; its content (the pid, for a swap) is
    /// written where the disk still takes it.
    pub fn ready(&self) -> std::io::Result<()> {
        let mut file = std::fs::File::create(ready_file(&self.run_dir, self.stage))?;
        if let Err(e) = writeln!(file, "{}", std::process::id()) {
            log(self.stage, format!("ready, but its ready file holds no pid ({e})"));
        }
        Ok(())
    }

    /// One line on the stage's log (stderr, which the supervisor keeps).
    pub fn log(&self, message: impl std::fmt::Display) {
        log(self.stage, message)
    }

    /// A CSV record of this stage in the run folder, appended to: a
    /// restarted stage continues its predecessor's file instead of
    /// replacing it. The header is written when the file is new. Lines are
    /// written by a thread of their own ([`crate::records`]): a loop on a
    /// deadline never waits for the disk (appends block behind writeback
    /// for tens of milliseconds when the disk is busy, seconds when it is
    /// slow), and a line the disk will not take is counted, not fatal.
    /// `write!` into it, then `send()` once per record.
    pub fn append_csv(&self, name: &str, header: &str) -> std::io::Result<crate::records::RecordFile> {
        crate::records::RecordFile::append(&self.path(name), header, CSV_QUEUE)
    }

    /// The run's event log, written as this stage.
    pub fn events(&self) -> std::io::Result<crate::events::EventLog> {
        crate::events::EventLog::open(&self.run_dir, self.stage)
    }
}

/// The process's [`StagePhase`] code; sent with every heartbeat.
static PHASE: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(StagePhase::Working as u32);

/// The stage's loop has ended; it writes out what it holds (which may take
/// seconds on a slow disk) and calls [`progressed`] meanwhile so as not to
/// look stalled. The supervisor then expects nothing of the stages after it.
pub fn finishing() {
    PHASE.store(StagePhase::Finishing as u32, std::sync::atomic::Ordering::Relaxed);
}

/// Test hook (`--slow-exit SECONDS`): the process waits this long once its
/// work is done and its heartbeats have stopped, as an exit held by a slow
/// disk does.
static SLOW_EXIT_NS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Items this process's loop has handled; sent with every heartbeat.
static PROGRESS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
/// Test hook (`--stall-after SECONDS`): from this time on the loop blocks in
/// [`progressed`] forever while the heartbeat goes on, as a deadlock would.
static STALL_AT_NS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(u64::MAX);

/// Puts the calling thread under the normal scheduler (keeping its
/// niceness): a helper thread (a writer, a heartbeat) of a stage that runs
/// real-time must not take the CPU from the loop.
pub fn leave_realtime() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain syscalls on the calling thread (0: itself).
    unsafe {
        if libc::sched_getscheduler(0) == libc::SCHED_FIFO {
            let param = libc::sched_param { sched_priority: 0 };
            libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
        }
    }
}

/// The stage's loop handled one more item.
pub fn progressed() {
    PROGRESS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    if crate::clock::now_ns() > STALL_AT_NS.load(std::sync::atomic::Ordering::Relaxed) {
        log("stage", "STALL INJECTED (--stall-after): the loop blocks here from now on");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
    }
}

/// `--set SECTION.KEY=VALUE` arguments (as `supervisor start` takes them):
/// settings of this process alone, such as a swapped-in beamformer's
/// `beamform.device=gpu`. The run's own keys stay as they are.
fn take_sets(args: &mut Vec<String>) -> Result<Vec<Override>, RunError> {
    let mut sets = Vec::new();
    while let Some(i) = args.iter().position(|a| a == "--set") {
        let text = args.get(i + 1).cloned().ok_or_else(|| RunError::BadSet("--set: expected SECTION.KEY=VALUE after it".into()))?;
        args.drain(i..i + 2);
        sets.push(Override::parse(&text).map_err(|e| RunError::BadSet(e.to_string()))?);
    }
    Ok(sets)
}

/// `config` with `sets` applied and checked as a pipeline file is.
fn with_sets(config: &Pipeline, sets: &[Override]) -> Result<Pipeline, RunError> {
    let changed = crate::config::apply_overrides(config, sets).map_err(|e| RunError::BadSet(e.to_string()))?;
    changed.validate().map_err(|problems| {
        let what: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
        RunError::BadSet(format!("{}: {}", sets.iter().map(|o| format!("--set {}", o.text)).collect::<Vec<_>>().join(" "), what.join("; ")))
    })?;
    Ok(changed)
}

/// Takes the test hooks `--stall-after SECONDS` and `--slow-exit SECONDS`
/// out of the stage's arguments (first start only, like every injected
/// fault).
fn take_hooks(args: &mut Vec<String>) -> Result<(), RunError> {
    if let Some(s) = take_seconds(args, "--stall-after")?.filter(|_| first_start()) {
        STALL_AT_NS.store(crate::clock::now_ns() + (s * 1e9) as u64, std::sync::atomic::Ordering::Relaxed);
    }
    if let Some(s) = take_seconds(args, "--slow-exit")?.filter(|_| first_start()) {
        SLOW_EXIT_NS.store((s * 1e9) as u64, std::sync::atomic::Ordering::Relaxed);
    }
    Ok(())
}

/// `flag SECONDS` taken out of `args`, if there.
fn take_seconds(args: &mut Vec<String>, flag: &'static str) -> Result<Option<f64>, RunError> {
    let Some(i) = args.iter().position(|a| a == flag) else { return Ok(None) };
    let v = args.get(i + 1).and_then(|v| v.parse::<f64>().ok()).filter(|v| v.is_finite() && *v >= 0.0).ok_or(RunError::BadHook(flag))?;
    args.drain(i..i + 2);
    Ok(Some(v))
}

/// The heartbeat thread of a stage: its own iceoryx2 node, so the beat goes
/// on while the stage's loop is busy; it stops only with the process (or
/// when dropped, after one last beat).
pub struct Heartbeat {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    pub fn start(transport: &Transport, stage: &'static str, every_ms: f64) -> Heartbeat {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let transport = transport.clone();
        let thread = std::thread::Builder::new()
            .name("heartbeat".into())
            .spawn(move || {
                leave_realtime();
                let beat = || -> Result<(), Box<dyn std::error::Error>> {
                    let node = transport.node(&format!("{stage}.health"))?;
                    let publisher = crate::iox::health_service(&node)?.publisher_builder().create()?;
                    let every = std::time::Duration::from_secs_f64(every_ms * 1e-3);
                    let pid = std::process::id();
                    let mut seq = 0;
                    loop {
                        seq += 1;
                        let progress = PROGRESS.load(std::sync::atomic::Ordering::Relaxed);
                        let records_lost = crate::records::lines_lost().min(u32::MAX as u64) as u32;
                        let phase = PHASE.load(std::sync::atomic::Ordering::Relaxed);
                        publisher.send_copy(crate::Heartbeat {
                            t_ns: crate::clock::now_ns(),
                            seq,
                            progress,
                            pid,
                            records_lost,
                            phase,
                            _reserved: 0,
                            stage: crate::messages::ShortName::new(stage),
                        })?;
                        if flag.load(std::sync::atomic::Ordering::Relaxed) {
                            return Ok(());
                        }
                        std::thread::sleep(every);
                    }
                };
                if let Err(e) = beat() {
                    log(stage, format!("heartbeat stopped: {e}"));
                }
            })
            .ok();
        Heartbeat { stop, thread }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The environment variable the supervisor sets on each stage process: "0"
/// at its first start, the number of restarts before it after, "swap" for
/// a replacement.
pub const START_ENV: &str = "TANDEM_START";

/// Whether this process is its stage's first start in the run.
pub fn first_start() -> bool {
    std::env::var(START_ENV).map_or(true, |v| v == "0")
}

/// Whether this process was started by its stage's restart policy (not
/// first, nor as a swap's replacement): what a fault injected on purpose
/// is not committed again by.
pub fn restarted() -> bool {
    std::env::var(START_ENV).is_ok_and(|v| v.parse::<u32>().is_ok_and(|n| n > 0))
}

/// The file a stage creates when it is ready.
pub fn ready_file(run_dir: &Path, stage: &str) -> PathBuf {
    run_dir.join(format!(".{stage}.ready"))
}

/// One timestamped line on stderr, written by a thread of its own: a
/// stage's stderr is its log file in the run folder, and on a slow disk a
/// write there can wait for seconds (writeback throttling holds whichever
/// thread dirties the next page), which a loop on a deadline must not.
pub fn log(stage: &str, message: impl std::fmt::Display) {
    let t = crate::clock::now_ns();
    let line = format!("[{:>10.3}] {stage}: {message}\n", t as f64 * 1e-9);
    let queued = LOG.lock().ok().and_then(|mut w| {
        let w = w.get_or_insert_with(LogWriter::start);
        w.tx.as_ref().map(|tx| tx.send(line.clone()).is_ok())
    });
    if queued != Some(true) {
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
    }
}

/// Writes what [`log`] queued and waits for it (before the process exits).
pub fn flush_log() {
    let writer = LOG.lock().ok().and_then(|mut w| w.take());
    if let Some(mut w) = writer {
        drop(w.tx.take());
        if let Some(h) = w.thread.take() {
            let _ = h.join();
        }
    }
}

static LOG: std::sync::Mutex<Option<LogWriter>> = std::sync::Mutex::new(None);

struct LogWriter {
    tx: Option<std::sync::mpsc::Sender<String>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LogWriter {
    fn start() -> LogWriter {
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let thread = std::thread::Builder::new()
            .name("log".into())
            .spawn(move || {
                leave_realtime();
                while let Some(line) = crate::records::next(&rx) {
                    let _ = std::io::stderr().lock().write_all(line.as_bytes());
                }
            })
            .ok();
        // No thread (out of resources): log() writes in line.
        LogWriter { tx: thread.is_some().then_some(tx), thread }
    }
}

/// A stage binary's tools as the subcommands of a clap parser `C`: when the
/// first argument names one of them (or asks for help), parses the command
/// line as `C` (clap prints help, and usage errors with exit code 2), runs
/// `tool`, prints its error as `<bin> <subcommand>: ...`, and exits (0, or 2
/// on an error). Otherwise returns, and the binary goes on as the stage
/// (`<bin> --run-dir DIR`, see [`RunContext::from_args`]).
pub fn tools<C: clap::Parser>(tool: impl FnOnce(C) -> Result<(), Box<dyn std::error::Error>>) {
    let Some(first) = std::env::args().nth(1) else { return };
    let command = C::command();
    if !names_a_tool(&command, &first) {
        return;
    }
    let cli = C::parse();
    exit_tool(command.get_name(), &first, tool(cli))
}

/// Whether a binary's first argument starts one of its tools (or its help)
/// rather than the stage.
fn names_a_tool(command: &clap::Command, first: &str) -> bool {
    command.find_subcommand(first).is_some() || matches!(first, "help" | "--help" | "-h")
}

/// Exits a tool: 0, or 2 with its error on stderr as `<bin> <name>: ...`.
fn exit_tool(bin: &str, name: &str, outcome: Result<(), Box<dyn std::error::Error>>) -> ! {
    std::process::exit(match outcome {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("{bin} {name}: {e}");
            2
        }
    })
}

/// Runs a stage's body, printing the error chain once and mapping the
/// outcome to the documented exit codes.
pub fn main_with(stage: &'static str, body: impl FnOnce(RunContext) -> StageResult) -> ! {
    let code = match RunContext::from_args(stage) {
        Err(e) => {
            log(stage, format!("cannot start: {e}"));
            flush_log();
            exit::BAD_START
        }
        Ok(ctx) => {
            let transport = ctx.transport.clone();
            let parent_at_start = std::os::unix::process::parent_id();
            let heartbeat = Heartbeat::start(&transport, stage, ctx.config.run.heartbeat_ms);
            let code = match body(ctx) {
                Ok(()) => exit::OK,
                Err(e) => {
                    log(stage, format!("failed: {}", chain(e.as_ref())));
                    exit::FAILED
                }
            };
            // From here the heartbeats say the work is done: the log's last
            // lines can wait seconds for a slow disk, and the process's end
            // is timed by run.stop_timeout_s, not the hang timeout.
            PHASE.store(StagePhase::Exiting as u32, std::sync::atomic::Ordering::Relaxed);
            flush_log();
            drop(heartbeat);
            std::thread::sleep(std::time::Duration::from_nanos(SLOW_EXIT_NS.load(std::sync::atomic::Ordering::Relaxed)));
            // The stage's own node is gone now; whatever a killed process of
            // the run left (the supervisor's, if it died) goes with it.
            let _ = transport.remove_dead_nodes();
            // The last process of a run whose supervisor died removes the
            // rest (normally the supervisor does, after every stage ended).
            if std::os::unix::process::parent_id() != parent_at_start && transport.alive_nodes() == 0 {
                let _ = transport.remove_leftovers();
            }
            code
        }
    };
    std::process::exit(code)
}

/// An error and its causes on one line: "outer: inner: root".
pub fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let m = c.to_string();
        if !s.contains(&m) {
            s.push_str(": ");
            s.push_str(&m);
        }
        cur = c.source();
    }
    s
}

/// The error type stage bodies return: any error with a readable chain.
/// What a stage's body returns: any error, boxed, its chain printed once
/// to the stage's log by [`main_with`] (and the exit code `exit::FAILED`).
/// `?` takes every library's typed error and a `String` alike.
pub type StageResult = Result<(), Box<dyn std::error::Error + Send + Sync + 'static>>;

/// `workspace.json` in the run folder: the safe workspace of this
/// acquisition, written by the supervisor once it has read the arm's pose at
/// the start (levels 1 and 2 both use it). A restarted robot stage reads the
/// same file, so the workspace never moves with the arm.
pub const WORKSPACE_FILE: &str = "workspace.json";

/// Reading and writing `workspace.json`.
impl crate::SafeWorkspace {
    pub fn write(&self, run_dir: &Path) -> std::io::Result<()> {
        // Written whole then renamed: a reader never sees half a file.
        let tmp = run_dir.join(format!(".{WORKSPACE_FILE}.tmp"));
        std::fs::write(&tmp, serde_json::to_string_pretty(self).map_err(std::io::Error::other)?)?;
        std::fs::rename(tmp, run_dir.join(WORKSPACE_FILE))
    }

    /// The file, once it exists (`None` before).
    pub fn read(run_dir: &Path) -> std::io::Result<Option<crate::SafeWorkspace>> {
        match std::fs::read_to_string(run_dir.join(WORKSPACE_FILE)) {
            Ok(t) => serde_json::from_str(&t).map(Some).map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{WORKSPACE_FILE}: {e}"))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn a_stages_own_sets_change_its_settings_and_are_checked_as_the_runs_are() {
        let mut args: Vec<String> = ["--inject-fault", "gpu-lost@3", "--set", "beamform.device=gpu", "--set", "beamform.threads=1"].map(String::from).into();
        let sets = take_sets(&mut args).unwrap();
        assert_eq!(args, ["--inject-fault", "gpu-lost@3"], "the stage's other arguments stay");
        let run = Pipeline::default();
        let mine = with_sets(&run, &sets).unwrap();
        assert_eq!((mine.beamform.device, mine.beamform.threads), (crate::config::Device::Gpu, 1));
        assert_eq!(run.beamform.device, crate::config::Device::Cpu);
        for (bad, says) in
            [("beamform.voxel_mm=-1", "beamform.voxel_mm"), ("beamform.devise=gpu", "devise"), ("beamform.device=tpu", "tpu"), ("device=gpu", "section.key")]
        {
            let e = take_sets(&mut vec!["--set".into(), bad.into()]).and_then(|sets| with_sets(&run, &sets)).unwrap_err().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert!(take_sets(&mut vec!["--set".into()]).is_err());
    }

    #[derive(clap::Parser)]
    #[command(name = "stage")]
    struct Cli {
        #[command(subcommand)]
        tool: Tool,
    }

    #[derive(clap::Subcommand)]
    enum Tool {
        Bench,
        Volume {
            #[arg(long)]
            out: String,
        },
    }

    #[test]
    fn test_hooks_are_taken_out_of_the_arguments_and_bad_ones_named() {
        let mut args: Vec<String> = ["--slow-exit", "0.5", "--keep", "--stall-after", "2"].map(String::from).to_vec();
        assert_eq!(take_seconds(&mut args, "--slow-exit").unwrap(), Some(0.5));
        assert_eq!(take_seconds(&mut args, "--stall-after").unwrap(), Some(2.0));
        assert_eq!(args, ["--keep"]);
        assert_eq!(take_seconds(&mut args, "--slow-exit").unwrap(), None);
        for bad in [vec!["--slow-exit"], vec!["--slow-exit", "-1"], vec!["--slow-exit", "soon"]] {
            let mut args: Vec<String> = bad.iter().map(|a| a.to_string()).collect();
            let e = take_seconds(&mut args, "--slow-exit").unwrap_err().to_string();
            assert_eq!(e, "--slow-exit needs a number of seconds, 0 or more");
        }
    }

    #[test]
    fn tool_names_and_help_start_a_tool_and_stage_arguments_do_not() {
        let command = Cli::command();
        for first in ["bench", "volume", "help", "--help", "-h"] {
            assert!(names_a_tool(&command, first), "{first}");
        }
        for first in ["--run-dir", "--run-dir=/tmp/run", "--stall-after", "benchmark", "--out", ""] {
            assert!(!names_a_tool(&command, first), "{first}");
        }
    }
}
