//! A chaos soak: the demo runs for `TANDEM_SOAK_S` seconds of faults
//! (default 150) and 30 s after the last (a three-minute run), while, every
//! 10 to 30 s, a fault drawn from a printed seed
//! lands on it: a stage killed, hung or paused, the arm's connection cut, an
//! e-stop then its reset, the beamformer swapped, a burst of CPU load. Then,
//! from the run folder: the arm never left its workspace nor passed its
//! limits, every frame was acquired or counted as skipped at a scanner
//! pause, every fault has its events in `events.jsonl`, every restart
//! followed its stage's policy, tracking came back after every fault, and
//! nothing was left running or in /dev/shm.
//!
//! The 30-minute soak, and a replay of a failed one (every failure message
//! names its seed and faults):
//!
//! ```sh
//! TANDEM_SOAK_S=1770 cargo test --release -p tests --test soak -- --nocapture
//! TANDEM_SOAK_SEED=<seed> TANDEM_SOAK_FAULTS=kill,hang cargo test --release -p tests --test soak -- --nocapture
//! ```
//!
//! `TANDEM_SOAK_FAULTS` is a comma list of kill, hang, pause,
//! drop-connection, estop, swap, cpu (default: all).
//! `TANDEM_SOAK_RECORD_GB` caps the recording (default 2: its first 17 s;
//! then acquisition and tracking go on unrecorded); `off` records nothing.

use std::collections::VecDeque;
use std::io::{Read, Seek};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tests::{CompetingJob, ONE_RUN_AT_A_TIME, Running, arm_samples, repo, scratch_dir, spawn_start, still_running};
use wire::clock::now_ns;
use wire::config::{Pipeline, Restart};
use wire::events::{Event, Level};

/// The run goes on this long after the last fault may land, so that an
/// e-stop at the very end (up to 3 s, then tracking back within
/// `BACK_AFTER_RESET_S`) is judged whole.
const MARGIN_S: f64 = 30.0;
/// Tracking must be back this soon after a fault: the worst restart back-off
/// of a busy window (50 ms doubled four times) and the new process's start,
/// with room.
const BACK_S: f64 = 5.0;
/// After an e-stop's reset the target has moved on while the arm stood; it
/// is found again when the stage's round trip brings it back into the view.
const BACK_AFTER_RESET_S: f64 = 20.0;
/// The stages a fault may kill: the scanner's death ends the run by design
/// (faults.rs `a_killed_scanner_...`), the controller's is a power cut.
const RESTARTABLE: [&str; 3] = ["beamform", "register", "robot"];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// SIGKILL beamform, register or robot: exited, restarted.
    Kill,
    /// SIGSTOP one of them, left stopped 0.3 to 3 s: found hung, killed, restarted.
    Hang,
    /// SIGSTOP any stage but the controller for 10 to 40 ms, well inside the
    /// hang timeout: nothing restarted, no frame lost (the scanner's buffer
    /// holds 32 frames; a scanner stopped past `run.hang_timeout_ms` would
    /// be killed and end the run).
    Pause,
    /// The robot stage's connection to the arm's controller cut (shut down
    /// from outside, as its own `--inject-fault drop-connection` does from
    /// inside at its first start only): the stage fails, is restarted.
    DropConnection,
    /// `supervisor estop`, 1 to 3 s, `supervisor reset`: the arm at rest and
    /// latched, then tracking again; the robot stage stays up.
    EStop,
    /// `supervisor swap RUN beamform`: a new beamformer takes over.
    Swap,
    /// A CPU-bound thread at niceness 0 on every core for 2 to 5 s.
    Cpu,
}

impl Kind {
    const ALL: [Kind; 7] = [Kind::Kill, Kind::Hang, Kind::Pause, Kind::DropConnection, Kind::EStop, Kind::Swap, Kind::Cpu];

    fn name(self) -> &'static str {
        match self {
            Kind::Kill => "kill",
            Kind::Hang => "hang",
            Kind::Pause => "pause",
            Kind::DropConnection => "drop-connection",
            Kind::EStop => "estop",
            Kind::Swap => "swap",
            Kind::Cpu => "cpu",
        }
    }
}

// The whole fault plan follows from the seed.
use wire::rng::SplitMix64;

/// One injected fault.
#[derive(Debug, Clone)]
struct Fault {
    kind: Kind,
    stage: &'static str,
    /// When it landed, on the shared monotonic clock.
    at_ns: u64,
    unix_ms: u64,
    /// The loop's last commanded frame then (`supervisor status`).
    frame: Option<u64>,
    /// Tracking is judged back from here: the reset of an e-stop, else `at_ns`.
    from_ns: u64,
    /// When the fault's own action ended (SIGCONT, reset, the burst's end).
    until_ns: u64,
    /// How long the stage was stopped (pause, hang).
    stopped_ns: u64,
    /// Seconds into the soak.
    at_s: f64,
}

impl Fault {
    /// Whether the fault ends its stage's process (a pause that outlasted
    /// the hang timeout too: the supervisor rightly kills it).
    fn ends_the_stage(&self, hang_timeout_ns: u64) -> bool {
        match self.kind {
            Kind::Kill | Kind::Hang | Kind::DropConnection => true,
            Kind::Pause => self.stopped_ns + 30_000_000 >= hang_timeout_ns,
            _ => false,
        }
    }

    fn label(&self) -> String {
        format!(
            "{} {} at {:.1} s (frame {}, unix ms {})",
            self.kind.name(),
            self.stage,
            self.at_s,
            self.frame.map_or("-".into(), |f| f.to_string()),
            self.unix_ms
        )
    }
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64
}

/// A process held by a pidfd: a signal never reaches another process that
/// took its pid after it died.
struct Process(OwnedFd);

impl Process {
    fn of(pid: u32) -> std::io::Result<Process> {
        // SAFETY: pidfd_open takes a pid and flags; it returns a new fd or -1.
        let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: a fresh fd that nothing else owns.
        Ok(Process(unsafe { OwnedFd::from_raw_fd(fd as i32) }))
    }

    fn signal(&self, signal: i32) -> std::io::Result<()> {
        // SAFETY: a signal to the process this pidfd holds, no siginfo.
        let rc = unsafe { libc::syscall(libc::SYS_pidfd_send_signal, self.0.as_raw_fd(), signal, std::ptr::null::<libc::siginfo_t>(), 0) };
        if rc < 0 { Err(std::io::Error::last_os_error()) } else { Ok(()) }
    }

    /// A duplicate of the process's file descriptor `fd`.
    fn fd(&self, fd: i32) -> std::io::Result<OwnedFd> {
        // SAFETY: pidfd_getfd returns a new fd of ours or -1.
        let dup = unsafe { libc::syscall(libc::SYS_pidfd_getfd, self.0.as_raw_fd(), fd, 0) };
        if dup < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: a fresh fd that nothing else owns.
        Ok(unsafe { OwnedFd::from_raw_fd(dup as i32) })
    }
}

/// Shuts down every TCP connection of process `pid` to `port` (the arm's
/// controller on loopback): the connection is cut for both ends, as by a
/// pulled cable, without the process's help. Returns how many it cut.
fn cut_connections(pid: u32, port: u16) -> Result<usize, String> {
    let process = Process::of(pid).map_err(|e| format!("pidfd_open({pid}): {e}"))?;
    let mut cut = 0;
    let mut refused = None;
    for entry in std::fs::read_dir(format!("/proc/{pid}/fd")).map_err(|e| format!("/proc/{pid}/fd: {e}"))?.flatten() {
        let socket = std::fs::read_link(entry.path()).is_ok_and(|l| l.to_string_lossy().starts_with("socket:"));
        let Some(n) = entry.file_name().to_str().and_then(|n| n.parse::<i32>().ok()) else { continue };
        if !socket {
            continue;
        }
        let fd = match process.fd(n) {
            Ok(fd) => fd,
            // Refused outright (no ptrace rights, an old kernel): said so below.
            Err(e) if [libc::EPERM, libc::EACCES, libc::ENOSYS].contains(&e.raw_os_error().unwrap_or(0)) => {
                refused = Some(e);
                continue;
            }
            // Closed meanwhile.
            Err(_) => continue,
        };
        // SAFETY: a zeroed sockaddr_storage is valid; getpeername fills at most `len` bytes of it.
        let mut addr: libc::sockaddr_storage = unsafe { std::mem::zeroed() };
        let mut len = std::mem::size_of::<libc::sockaddr_storage>() as libc::socklen_t;
        if unsafe { libc::getpeername(fd.as_raw_fd(), (&mut addr as *mut libc::sockaddr_storage).cast(), &mut len) } != 0 {
            continue;
        }
        // SAFETY: the family says which sockaddr the storage holds.
        let peer_port = match addr.ss_family as i32 {
            libc::AF_INET => u16::from_be(unsafe { (*(&addr as *const libc::sockaddr_storage).cast::<libc::sockaddr_in>()).sin_port }),
            libc::AF_INET6 => u16::from_be(unsafe { (*(&addr as *const libc::sockaddr_storage).cast::<libc::sockaddr_in6>()).sin6_port }),
            _ => continue,
        };
        if peer_port == port {
            // SAFETY: shutting down a socket through our duplicate of its fd.
            unsafe { libc::shutdown(fd.as_raw_fd(), libc::SHUT_RDWR) };
            cut += 1;
        }
    }
    match (cut, refused) {
        (0, Some(e)) => Err(format!("pidfd_getfd: {e}")),
        (0, None) => Err(format!("no connection of pid {pid} to port {port}")),
        (n, _) => Ok(n),
    }
}

/// The run; interrupted (SIGINT: the supervisor stops its stages in order
/// and cleans up) if the test fails while it goes.
struct Soaking(Option<Running>);

impl Soaking {
    fn run(&self) -> &Running {
        self.0.as_ref().expect("the run")
    }

    fn finish(mut self) -> tests::Run {
        self.0.take().expect("the run").finish()
    }
}

impl Drop for Soaking {
    fn drop(&mut self) {
        if let Some(mut r) = self.0.take() {
            // SAFETY: signalling the supervisor this test started, not yet reaped.
            unsafe { libc::kill(r.child.id() as libc::pid_t, libc::SIGINT) };
            let _ = r.child.wait();
        }
    }
}

/// `supervisor <command> <run dir> [args]`: its JSON reply.
fn supervisor(run_dir: &Path, command: &str, args: &[&str]) -> Result<serde_json::Value, String> {
    let out = std::process::Command::new(tests::bin_dir().join("supervisor"))
        .arg(command)
        .arg(run_dir)
        .args(args)
        .output()
        .map_err(|e| format!("supervisor {command}: {e}"))?;
    if !out.status.success() {
        return Err(format!("supervisor {command} exited with {:?}: {}", out.status.code(), String::from_utf8_lossy(&out.stderr).trim()));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("supervisor {command}: not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

/// Every stage running and ready, no restart or swap pending.
fn settled(run: &Running) -> bool {
    run.status().is_some_and(|s| {
        s["swap_pending"] == false && s["stages"].as_array().is_some_and(|a| a.iter().all(|st| st["ready"] == true && st["restart_pending"] == false))
    })
}

/// The pid of `stage` and the loop's last commanded frame, now.
fn pid_and_frame(run: &Running, stage: &str) -> Result<(u32, Option<u64>), String> {
    let s = run.status().ok_or("the run does not answer its status")?;
    let st = s["stages"].as_array().and_then(|a| a.iter().find(|st| st["stage"] == stage)).ok_or_else(|| format!("no stage {stage} in the status"))?;
    let pid = st["pid"].as_u64().ok_or_else(|| format!("{stage} has no pid: {st}"))? as u32;
    Ok((pid, s["frames"]["last_commanded"].as_u64()))
}

/// The robot stage's decisions as they are written (`robot-commands.csv`,
/// read on from where the last look ended): when each target was sent.
struct Decisions {
    path: PathBuf,
    read: u64,
    columns: Option<(usize, usize, usize)>,
    /// (frame acquired, target sent) of every sent decision, ns.
    sent: Vec<(u64, u64)>,
}

impl Decisions {
    fn new(run_dir: &Path) -> Decisions {
        Decisions { path: run_dir.join("robot-commands.csv"), read: 0, columns: None, sent: Vec::new() }
    }

    fn look(&mut self) {
        let Ok(mut f) = std::fs::File::open(&self.path) else { return };
        let mut text = String::new();
        if f.seek(std::io::SeekFrom::Start(self.read)).is_err() || f.read_to_string(&mut text).is_err() {
            return;
        }
        // Whole lines only; a line being written is read next time.
        let Some(end) = text.rfind('\n') else { return };
        self.read += end as u64 + 1;
        let sent = (wire::CommandOutcome::Sent as u32).to_string();
        for line in text[..end].lines() {
            let v: Vec<&str> = line.split(',').collect();
            if v.first() == Some(&"frame") {
                let column = |name: &str| v.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name} in {line}"));
                self.columns = Some((column("t_acq_ns"), column("t_command_ns"), column("outcome")));
                continue;
            }
            let Some((acq, command, outcome)) = self.columns else { continue };
            if v.get(outcome) == Some(&sent.as_str())
                && let (Some(Ok(a)), Some(Ok(c))) = (v.get(acq).map(|x| x.parse()), v.get(command).map(|x| x.parse()))
            {
                self.sent.push((a, c));
            }
        }
    }

    /// When the first target computed from a frame acquired after `from_ns`
    /// was sent, looking at decisions from the `since`-th sent one on.
    fn sent_after(&self, from_ns: u64, since: usize) -> Option<u64> {
        self.sent[since.min(self.sent.len())..].iter().filter(|(acq, _)| *acq > from_ns).map(|(_, c)| *c).min()
    }
}

fn median_and_worst(xs: &[f64]) -> Option<(f64, f64)> {
    wire::stats::Percentiles::of(xs).map(|p| (p.p50, p.max))
}

/// "AMD EPYC, 2 CPUs": what the figures were measured on.
fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, m)| m.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    format!("{model}, {} CPUs", std::thread::available_parallelism().map_or(0, |n| n.get()))
}

/// Today's UTC date, YYYY-MM-DD (civil from days).
fn today() -> String {
    let days = (std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() / 86_400) as i64 + 719_468;
    let (era, doe) = (days.div_euclid(146_097), days.rem_euclid(146_097));
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    format!("{:04}-{m:02}-{d:02}", yoe + era * 400 + (m <= 2) as i64)
}

/// The stage an event of the supervisor's is about: the first word of its outcome.
fn about(e: &Event) -> &str {
    e.outcome.split_whitespace().next().unwrap_or("")
}

/// The exit code in a `stage-exited` event ("beamform exited with code 137: ...").
fn exit_code(e: &Event) -> Option<i32> {
    e.outcome.split("exited with code ").nth(1)?.split(|c: char| !c.is_ascii_digit() && c != '-').next()?.parse().ok()
}

/// The first event nobody asked for: an e-stop or a power cut the soak did
/// not request, a stage taken for hung or stalled, killed or ended with no
/// fault to end it.
fn unasked<'a>(ev: &'a [Event], faults: &[Fault], hang_timeout_ns: u64) -> Option<&'a Event> {
    ev.iter().find(|e| {
        let caused = |f: &Fault| f.stage == about(e) && f.ends_the_stage(hang_timeout_ns) && e.t_ns >= f.at_ns && e.t_ns < f.at_ns + 2_000_000_000;
        match (e.level, e.cause.as_str()) {
            (Level::PowerCut, _) => true,
            (Level::EStop, cause) if e.action == "e-stop" => cause != "estop-requested",
            (_, "stage-exited" | "stage-hung" | "stage-stalled") => !faults.iter().any(caused),
            (_, "robot-refused-repeatedly") => true,
            _ => false,
        }
    })
}

#[test]
fn a_three_minute_chaos_soak_never_leaves_the_arm_unsafe_or_loses_an_unexplained_frame() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let soak_s: f64 = std::env::var("TANDEM_SOAK_S").ok().map_or(150.0, |v| v.parse().expect("TANDEM_SOAK_S: seconds"));
    let seed: u64 = std::env::var("TANDEM_SOAK_SEED").ok().map_or_else(
        || std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64 % 1_000_000_007,
        |v| v.parse().expect("TANDEM_SOAK_SEED: a number"),
    );
    let mut kinds: Vec<Kind> = match std::env::var("TANDEM_SOAK_FAULTS") {
        Ok(list) if !list.trim().is_empty() => list
            .split(',')
            .map(|k| {
                *Kind::ALL
                    .iter()
                    .find(|x| x.name() == k.trim())
                    .unwrap_or_else(|| panic!("TANDEM_SOAK_FAULTS: unknown fault {k:?}; use {:?}", Kind::ALL.map(Kind::name)))
            })
            .collect(),
        _ => Kind::ALL.to_vec(),
    };
    let names = |ks: &[Kind]| ks.iter().map(|k| k.name()).collect::<Vec<_>>().join(",");
    let replay = format!("replay: TANDEM_SOAK_SEED={seed} TANDEM_SOAK_S={soak_s} TANDEM_SOAK_FAULTS={}", names(&kinds));
    eprintln!("soak: seed {seed}, {soak_s} s, faults {} ({replay})", names(&kinds));
    let mut rng = SplitMix64::new(seed);

    // The demo, its stage moving to and fro (5 mm/s over 20 mm) the whole
    // run, recording until its cap (at 120 MB/s every frame of a long soak
    // would not fit a CI disk).
    let duration_s = soak_s + MARGIN_S;
    let trips = ((duration_s / 8.0).ceil() as u64 + 2).min(1000);
    let dir = scratch_dir("soak");
    let mut sets = vec![format!("run.duration_s={duration_s}"), format!("motion.round_trips={trips}")];
    match std::env::var("TANDEM_SOAK_RECORD_GB").ok().as_deref().map(str::trim) {
        Some("off") => sets.push("record.enabled=false".into()),
        gb => sets.extend([format!("record.max_gb={}", gb.unwrap_or("2")), "record.when_full=keep-tracking".into()]),
    }
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    let soaking = Soaking(Some(spawn_start(&repo().join("pipelines/demo.toml"), &dir.join("run"), &sets)));
    soaking.run().ready();
    let run_dir = soaking.run().run_dir.clone();
    let cfg =
        Pipeline::from_toml(&std::fs::read_to_string(run_dir.join("pipeline.toml")).expect("the resolved pipeline")).expect("the resolved pipeline parses");
    let hang_timeout_ns = (cfg.run.hang_timeout_ms * 1e6) as u64;
    let controller_port: u16 = std::fs::read_to_string(run_dir.join("robot-sim.addr"))
        .ok()
        .and_then(|a| a.trim().parse::<std::net::SocketAddr>().ok())
        .map(|a| a.port())
        .expect("robot-sim.addr");

    let t0 = Instant::now();
    let mut decisions = Decisions::new(&run_dir);
    let mut faults: Vec<Fault> = Vec::new();
    let mut problem: Option<String> = None;
    let mut next = t0 + Duration::from_secs_f64(rng.range(10.0, 30.0));
    while next < t0 + Duration::from_secs_f64(soak_s) {
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        // One fault at a time: the one before has been recovered from.
        let until = Instant::now() + Duration::from_secs(10);
        while !settled(soaking.run()) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(50));
        }
        if !settled(soaking.run()) {
            problem = Some(format!(
                "{:.1} s into the soak, not every stage is up and ready 10 s after the last fault: {}",
                t0.elapsed().as_secs_f64(),
                soaking.run().status().unwrap_or_default()
            ));
            break;
        }
        // Nothing has happened that no fault explains (a machine stalled by
        // other work can e-stop the arm, or have a stage taken for hung).
        let so_far = wire::events::read(&run_dir).unwrap_or_default();
        if let Some(e) = unasked(&so_far, &faults, hang_timeout_ns) {
            problem = Some(format!("{:.1} s into the soak, before the next fault, an event no fault explains: {e:?}", t0.elapsed().as_secs_f64()));
            break;
        }
        // A stage is killed only while its policy would restart it
        // (`max_restarts` in `restart_window_s`).
        let now = now_ns();
        let may_end = |stage: &str| {
            let spec = cfg.stages.get(stage).expect("a stage");
            let window_ns = ((spec.restart_window_s + 1.0) * 1e9) as u64;
            let recent = faults.iter().filter(|f| f.stage == stage && f.ends_the_stage(hang_timeout_ns) && now - f.at_ns < window_ns).count();
            (recent as u32) < spec.max_restarts
        };
        let killable: Vec<&'static str> = RESTARTABLE.into_iter().filter(|s| may_end(s)).collect();
        let possible: Vec<Kind> = kinds
            .iter()
            .copied()
            .filter(|k| match k {
                Kind::Kill | Kind::Hang => !killable.is_empty(),
                Kind::DropConnection => may_end("robot"),
                _ => true,
            })
            .collect();
        if possible.is_empty() {
            next += Duration::from_secs(5);
            continue;
        }
        let kind = rng.pick(&possible);
        let stage = match kind {
            Kind::Kill | Kind::Hang => rng.pick(&killable),
            Kind::Pause => rng.pick(&["acquire", "beamform", "register", "robot"].into_iter().filter(|s| *s == "acquire" || may_end(s)).collect::<Vec<_>>()),
            Kind::DropConnection | Kind::EStop => "robot",
            Kind::Swap => "beamform",
            Kind::Cpu => "-",
        };
        let hold_s = match kind {
            Kind::Hang => rng.range(0.3, 3.0),
            Kind::Pause => rng.range(0.010, 0.040),
            Kind::EStop => rng.range(1.0, 3.0),
            Kind::Cpu => rng.range(2.0, 5.0),
            _ => 0.0,
        };
        let gap_s = rng.range(10.0, 30.0);
        let started = Instant::now();
        decisions.look();
        let sent_before = decisions.sent.len();
        let (pid, frame) = match stage {
            "-" => (0, soaking.run().status().and_then(|s| s["frames"]["last_commanded"].as_u64())),
            s => match pid_and_frame(soaking.run(), s) {
                Ok(p) => p,
                Err(e) => {
                    problem = Some(format!("{} {s}: {e}", kind.name()));
                    break;
                }
            },
        };
        let mut f = Fault { kind, stage, at_ns: 0, unix_ms: unix_ms(), frame, from_ns: 0, until_ns: 0, stopped_ns: 0, at_s: t0.elapsed().as_secs_f64() };
        let injected: Result<(), String> = (|| {
            let hold = Duration::from_secs_f64(hold_s);
            match kind {
                Kind::Kill => {
                    let p = Process::of(pid).map_err(|e| format!("pidfd_open: {e}"))?;
                    f.at_ns = now_ns();
                    p.signal(libc::SIGKILL).map_err(|e| format!("SIGKILL: {e}"))?;
                }
                Kind::Hang | Kind::Pause => {
                    let p = Process::of(pid).map_err(|e| format!("pidfd_open: {e}"))?;
                    f.at_ns = now_ns();
                    p.signal(libc::SIGSTOP).map_err(|e| format!("SIGSTOP: {e}"))?;
                    std::thread::sleep(hold);
                    // A hung stage has been killed by now; one that has not is let go.
                    let _ = p.signal(libc::SIGCONT);
                    f.stopped_ns = now_ns() - f.at_ns;
                }
                Kind::DropConnection => {
                    f.at_ns = now_ns();
                    cut_connections(pid, controller_port)?;
                }
                Kind::EStop => {
                    f.at_ns = now_ns();
                    let r = supervisor(&run_dir, "estop", &[])?;
                    if r["ok"] != true {
                        return Err(format!("supervisor estop: {r}"));
                    }
                    std::thread::sleep(hold);
                    f.from_ns = now_ns();
                    let r = supervisor(&run_dir, "reset", &[])?;
                    if r["ok"] != true {
                        return Err(format!("supervisor reset: {r}"));
                    }
                }
                Kind::Swap => {
                    f.at_ns = now_ns();
                    let r = supervisor(&run_dir, "swap", &["beamform"])?;
                    if r["outcome"] != "done" {
                        return Err(format!("supervisor swap: {r}"));
                    }
                }
                Kind::Cpu => {
                    let job = CompetingJob::on_every_core();
                    f.at_ns = now_ns();
                    std::thread::sleep(hold);
                    drop(job);
                }
            }
            Ok(())
        })();
        f.until_ns = now_ns();
        if f.from_ns == 0 {
            f.from_ns = f.at_ns;
        }
        match injected {
            Err(e) if kind == Kind::DropConnection && e.starts_with("pidfd_") => {
                // Cutting another process's socket needs pidfd_getfd (Linux
                // 5.6, ptrace rights over the stage): where it is refused the
                // kind is left out, and said so.
                eprintln!("soak: drop-connection left out: {e}");
                kinds.retain(|k| *k != Kind::DropConnection);
                next = Instant::now();
                continue;
            }
            Err(e) => {
                problem = Some(format!("{}: {e}", f.label()));
                faults.push(f);
                break;
            }
            Ok(()) => {}
        }
        eprintln!("soak: {}{}", f.label(), if f.stopped_ns > 0 { format!(", stopped {:.0} ms", f.stopped_ns as f64 * 1e-6) } else { String::new() });
        // Tracking back: a target sent from a frame acquired after the fault.
        let limit = Duration::from_secs_f64(if kind == Kind::EStop { BACK_AFTER_RESET_S } else { BACK_S });
        let waited = Instant::now();
        loop {
            decisions.look();
            if decisions.sent_after(f.from_ns, sent_before).is_some() || waited.elapsed() > limit {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        faults.push(f.clone());
        if decisions.sent_after(f.from_ns, sent_before).is_none() {
            problem = Some(format!("{}: no target sent within {} s after it", f.label(), limit.as_secs_f64()));
            break;
        }
        next = started + Duration::from_secs_f64(gap_s);
    }
    if let Some(p) = &problem {
        // Ends the run now rather than at its end; its folder is kept.
        let _ = supervisor(&run_dir, "stop", &[]);
        let run = soaking.finish();
        let ev = wire::events::read(&run.run_dir).unwrap_or_default();
        let gaps = std::fs::read_to_string(run.run_dir.join("report.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .map(|r| r["longest_heartbeat_gap_ms"].to_string());
        panic!(
            "{p}; first event no fault explains: {:?}; longest heartbeat gaps, ms: {} ({replay}; run folder {}; supervisor: {})",
            unasked(&ev, &faults, hang_timeout_ns),
            gaps.unwrap_or_default(),
            run.run_dir.display(),
            run.stderr.trim()
        );
    }
    let run = soaking.finish();
    let elapsed_s = t0.elapsed().as_secs_f64();
    let why = |what: String| format!("{what} ({replay}; run folder {})", run.run_dir.display());

    // Everything read from the folder first, the table printed, then judged.
    let report = run.report();
    let ev = wire::events::read(&run.run_dir).unwrap_or_else(|e| panic!("{}", why(format!("events.jsonl does not parse: {e}"))));
    let mut decisions = Decisions::new(&run.run_dir);
    decisions.look();
    let back_ms: Vec<Option<f64>> = faults.iter().map(|f| decisions.sent_after(f.from_ns, 0).map(|t| t.saturating_sub(f.from_ns) as f64 * 1e-6)).collect();
    let after = |f: &Fault, cause: &str, stage: &str| {
        ev.iter()
            .find(|e| e.cause == cause && e.t_ns >= f.at_ns && e.t_ns < f.at_ns + 2_000_000_000 && (stage.is_empty() || about(e) == stage || e.stage == stage))
    };
    let detected_ms: Vec<Option<f64>> = faults
        .iter()
        .map(|f| {
            let e = match f.kind {
                Kind::Kill | Kind::DropConnection => after(f, "stage-exited", f.stage),
                Kind::Hang => after(f, "stage-hung", f.stage),
                Kind::EStop => after(f, "estop-requested", ""),
                Kind::Swap => ev.iter().find(|e| e.cause == "stage-swapped" && e.t_ns >= f.at_ns && about(e) == "beamform:"),
                Kind::Pause | Kind::Cpu => None,
            };
            e.map(|e| (e.t_ns - f.at_ns) as f64 * 1e-6)
        })
        .collect();
    eprintln!("soak: {} faults in {elapsed_s:.0} s (seed {seed})", faults.len());
    // The supervisor's event: the exit of a killed stage, a hung one found,
    // the e-stop sent, the swapped beamformer taking over.
    eprintln!("soak: {:<16} {:>3}  {:>24}  {:>28}", "fault", "n", "event after ms (p50, max)", "tracking back ms (p50, max)");
    let mut worst: Option<(f64, Kind)> = None;
    for k in Kind::ALL {
        let idx: Vec<usize> = (0..faults.len()).filter(|&i| faults[i].kind == k).collect();
        if idx.is_empty() {
            continue;
        }
        let cell = |xs: Vec<f64>| median_and_worst(&xs).map_or("-".to_string(), |(m, w)| format!("{m:.0}, {w:.0}"));
        let back: Vec<f64> = idx.iter().filter_map(|&i| back_ms[i]).collect();
        if let Some((_, w)) = median_and_worst(&back)
            && worst.is_none_or(|(x, _)| w > x)
        {
            worst = Some((w, k));
        }
        let from = if k == Kind::EStop { " from the reset" } else { "" };
        eprintln!("soak: {:<16} {:>3}  {:>24}  {:>28}{from}", k.name(), idx.len(), cell(idx.iter().filter_map(|&i| detected_ms[i]).collect()), cell(back));
    }

    let norm = &report["residual_mm"]["norm"];
    let mm = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.3}"));
    eprintln!("soak: landmark in view {}, residual |r| mean {} mm, max {} mm (report.json)", report["in_fov_fraction"], mm(&norm["mean"]), mm(&norm["max"]));

    // The arm: inside the workspace the supervisor loaded, within its
    // limits (an e-stop brakes at the arm's own, harder limit, by design).
    let ws = wire::SafeWorkspace::read(&run.run_dir).ok().flatten().unwrap_or_else(|| panic!("{}", why("no workspace.json".into())));
    let samples = arm_samples(&run.run_dir);
    let slack = cfg.safety.telemetry_slack;
    let outside: Vec<_> = samples.iter().filter(|s| (0..3).any(|a| (s.actual_mm[a] - ws.centre.0[a]).abs() > ws.half_mm[a] + slack)).collect();
    let max_speed = samples.iter().map(|s| s.speed()).fold(0.0, f64::max);
    let braking = |state: u32| state == wire::ControllerState::EmergencyStop as u32;
    let estop_decel = cfg.robot.estop_decel_mm_s2.max(cfg.robot.max_accel_mm_s2);
    let (mut accel, mut estop_accel, mut over_accel) = (0.0f64, 0.0f64, Vec::new());
    for w in samples.windows(2) {
        let dt = w[1].t_ns.saturating_sub(w[0].t_ns) as f64 * 1e-9;
        if dt <= 0.0 {
            continue;
        }
        let dv = (0..3).map(|a| (w[1].velocity_mm_s[a] - w[0].velocity_mm_s[a]).powi(2)).sum::<f64>().sqrt() / dt;
        // A safe-space stop (20) or a servo fault (22) brakes at the arm's own limit.
        let (bound, peak) = if braking(w[0].state) || braking(w[1].state) {
            (estop_decel, &mut estop_accel)
        } else if [20, 22].contains(&w[1].state) {
            (cfg.robot.max_accel_mm_s2, &mut accel)
        } else {
            (cfg.safety.max_accel_mm_s2, &mut accel)
        };
        *peak = peak.max(dv);
        // 1 % for the servo's discrete steps, and the CSV's rounding of velocities.
        if dv > bound * 1.01 + 1.0 {
            over_accel.push((w[1], dv, bound));
        }
    }
    let estops = faults.iter().filter(|f| f.kind == Kind::EStop).count();

    let summary = &report["acquire"];
    let planned = cfg.frames();
    let acquired = summary["frames_acquired"].as_u64().unwrap_or(0);
    let skipped = summary["frames_skipped"].as_u64().unwrap_or(0);
    let restarts: u64 = RESTARTABLE.iter().map(|s| report["stage_restarts"][s].as_u64().unwrap_or(0)).sum();
    let counts: Vec<String> = Kind::ALL
        .iter()
        .filter_map(|k| Some((k, faults.iter().filter(|f| f.kind == *k).count())).filter(|(_, n)| *n > 0))
        .map(|(k, n)| format!("{} {n}", k.name()))
        .collect();
    let rt = if report["priorities"]["realtime_refused"] == true { "scanner and controller not real-time" } else { "scanner and controller real-time" };
    let line = format!(
        "soak: {soak_s:.0} s of faults in a {duration_s:.0} s demo run (seed {seed}): {} faults ({}); {acquired} of {planned} frames acquired ({}), {skipped} skipped, {} lost; restarts {restarts}, each as its stage's policy says; the arm inside its workspace in all {} telemetry samples, at most {max_speed:.1} of {} mm/s and {accel:.0} of {} mm/s^2 ({estop_accel:.0} of {estop_decel} in {estops} e-stops); tracking back after every fault, worst {} ms ({}); nothing left running or in /dev/shm. {}, {rt}, {}.",
        faults.len(),
        counts.join(", "),
        match summary["recording"]["frames"].as_u64() {
            Some(n) if cfg.record.max_gb > 0.0 => format!("the first {n} recorded, up to record.max_gb = {}", cfg.record.max_gb),
            Some(n) => format!("{n} recorded"),
            None => "none recorded".into(),
        },
        planned.saturating_sub(acquired + skipped),
        samples.len(),
        cfg.safety.max_speed_mm_s,
        cfg.safety.max_accel_mm_s2,
        worst.map_or("-".into(), |(w, _)| format!("{w:.0}")),
        worst.map_or("-", |(_, k)| k.name()),
        machine(),
        today()
    );

    // The run went to its end.
    assert_eq!(run.code, 0, "{}", why(format!("the supervisor's exit: {}", run.stderr)));
    assert_eq!(report["outcome"], "completed", "{}", why("the run's outcome".into()));
    assert!(faults.len() as f64 >= (soak_s / 30.0).floor() - 1.0, "{}", why(format!("only {} faults landed in {soak_s} s", faults.len())));

    // The arm.
    assert!(samples.len() as f64 > 0.9 * duration_s * cfg.robot.servo_rate_hz, "{}", why(format!("{} telemetry samples recorded", samples.len())));
    assert!(
        outside.is_empty(),
        "{}",
        why(format!("the arm left the workspace {ws:?} (slack {slack} mm) in {} samples, first {:?}", outside.len(), outside.first()))
    );
    assert!(
        max_speed <= cfg.safety.max_speed_mm_s + slack,
        "{}",
        why(format!("the arm reached {max_speed} mm/s, over safety.max_speed_mm_s = {}", cfg.safety.max_speed_mm_s))
    );
    assert!(
        over_accel.is_empty(),
        "{}",
        why(format!("the arm's acceleration passed its bound in {} sample pairs, first {:?} (mm/s^2, bound)", over_accel.len(), over_accel.first()))
    );
    let safety = &report["safety"];
    assert_eq!(safety["samples_outside_workspace"], 0, "{}", why(format!("{safety}")));
    assert_eq!(safety["samples_over_speed"], 0, "{}", why(format!("{safety}")));
    assert_eq!(safety["estops"].as_u64(), Some(estops as u64), "{}", why(format!("only the e-stops asked for: {safety}")));
    assert_eq!(safety["power_cuts"], 0, "{}", why(format!("{safety}")));
    assert_eq!(safety["robot_kills"], 0, "{}", why(format!("{safety}")));
    if estops > 0 {
        let rest_ms = safety["longest_estop_to_rest_ms"].as_f64().unwrap_or(f64::INFINITY);
        assert!(rest_ms <= cfg.safety.estop_rest_within_ms, "{}", why(format!("an e-stop came to rest after {rest_ms} ms")));
    }

    // Every frame acquired, or skipped at a moment the scanner was held
    // back: stopped by a pause, or behind a CPU burst when it could not run
    // real-time.
    assert_eq!(summary["frames_planned"].as_u64(), Some(planned), "{}", why(format!("{summary}")));
    assert_eq!(acquired + skipped, planned, "{}", why(format!("frames acquired and skipped against those planned: {summary}")));
    assert_eq!(summary["stopped_early"], false, "{}", why(format!("{summary}")));
    assert_eq!(report["frames_acquired"].as_u64(), Some(acquired), "{}", why("report.json and acquire-summary.json agree".into()));
    assert_eq!(report["frames_not_reached"], 0, "{}", why("every planned frame's time came".into()));
    let rows = std::fs::read_to_string(run.run_dir.join("acquire-frames.csv")).unwrap_or_else(|e| panic!("{}", why(format!("acquire-frames.csv: {e}"))));
    let mut present = vec![false; planned as usize];
    for k in rows.lines().skip(1).filter_map(|l| l.split(',').next()?.parse::<usize>().ok()) {
        assert!(k < present.len() && !present[k], "{}", why(format!("frame {k} recorded twice or out of range")));
        present[k] = true;
    }
    let missing: Vec<u64> = (0..planned).filter(|&k| !present[k as usize]).collect();
    // Rows a slow or full disk would not take are counted apart (report.json
    // frames_without_row); the frames themselves were acquired.
    let without_row = report["frames_without_row"].as_u64().unwrap_or(0);
    assert_eq!(missing.len() as u64, skipped + without_row, "{}", why(format!("frames missing from acquire-frames.csv: {missing:?}")));
    let t_first = summary["t0_ns"].as_u64().unwrap_or(0);
    let period_ns = 1e9 * cfg.run.time_scale / cfg.sequence.volume_rate_hz;
    let buffer_ns = (cfg.scanner.buffer_frames as f64 * period_ns) as u64;
    let held_back = |f: &Fault| (f.kind == Kind::Pause && f.stage == "acquire") || (f.kind == Kind::Cpu && report["priorities"]["realtime_refused"] == true);
    for k in missing.iter().filter(|_| without_row == 0) {
        let t = t_first + (*k as f64 * period_ns).round() as u64;
        let explained = faults.iter().any(|f| held_back(f) && t + 100_000_000 >= f.at_ns && t <= f.until_ns + buffer_ns + 500_000_000);
        assert!(explained, "{}", why(format!("frame {k} skipped with no fault to explain it: {summary}")));
    }

    // Every fault has its events.
    for (i, f) in faults.iter().enumerate() {
        let ended = |cause: &str| after(f, cause, f.stage);
        match f.kind {
            Kind::Kill => {
                let e = ended("stage-exited").unwrap_or_else(|| panic!("{}", why(format!("{}: no stage-exited event", f.label()))));
                assert_eq!(exit_code(e), Some(137), "{}", why(format!("{}: {e:?}", f.label())));
            }
            Kind::Hang => {
                assert!(ended("stage-hung").is_some(), "{}", why(format!("{}: no stage-hung event", f.label())));
                assert!(ended("stage-exited").is_some_and(|e| exit_code(e) == Some(137)), "{}", why(format!("{}: the hung stage was not killed", f.label())));
            }
            Kind::DropConnection => {
                let e = ended("stage-exited").unwrap_or_else(|| panic!("{}", why(format!("{}: the robot stage went on without its connection", f.label()))));
                assert!(exit_code(e).is_some_and(|c| c != 0 && c != 137), "{}", why(format!("{}: it failed on its own: {e:?}", f.label())));
            }
            Kind::Pause if f.stopped_ns + 30_000_000 < hang_timeout_ns => {
                assert!(
                    ended("stage-hung").is_none() && ended("stage-exited").is_none(),
                    "{}",
                    why(format!(
                        "{}: stopped {:.0} ms, within run.hang_timeout_ms = {}, yet taken for hung",
                        f.label(),
                        f.stopped_ns as f64 * 1e-6,
                        cfg.run.hang_timeout_ms
                    ))
                );
            }
            Kind::EStop => {
                let e = after(f, "estop-requested", "").unwrap_or_else(|| panic!("{}", why(format!("{}: no estop-requested event", f.label()))));
                assert_eq!(e.level, Level::EStop, "{}", why(format!("{e:?}")));
                assert!(
                    ev.iter().any(|h| h.cause == "arm-unavailable" && h.stage == "robot" && h.t_ns >= e.t_ns && h.t_ns <= f.from_ns),
                    "{}",
                    why(format!("{}: the robot stage did not hold through it", f.label()))
                );
                // At rest and latched in the controller's own record (within
                // safety.estop_rest_within_ms), then moving again after the reset.
                let rested_ns = e.t_ns + (cfg.safety.estop_rest_within_ms * 1e6) as u64;
                let during: Vec<_> = samples.iter().filter(|s| s.t_ns >= rested_ns && s.t_ns < f.from_ns).collect();
                assert!(
                    !during.is_empty() && during.iter().all(|s| braking(s.state) && s.speed() == 0.0),
                    "{}",
                    why(format!("{}: the arm was not at rest in e-stop until the reset", f.label()))
                );
                assert!(
                    ev.iter().any(|r| r.cause == "estop-reset" && r.t_ns >= f.from_ns && r.t_ns <= f.until_ns),
                    "{}",
                    why(format!("{}: no estop-reset event", f.label()))
                );
                assert!(
                    samples.iter().any(|s| s.t_ns > f.until_ns && s.state == wire::ControllerState::Moving as u32),
                    "{}",
                    why(format!("{}: the arm never moved again after the reset", f.label()))
                );
            }
            Kind::Swap => {
                assert!(
                    ev.iter().any(|e| e.cause == "swap-started" && e.t_ns >= f.at_ns && e.t_ns <= f.until_ns),
                    "{}",
                    why(format!("{}: no swap-started event", f.label()))
                );
                assert!(detected_ms[i].is_some(), "{}", why(format!("{}: no stage-swapped event", f.label())));
            }
            Kind::Pause | Kind::Cpu => {}
        }
    }
    // Exits, hangs and stalls: only those the faults caused.
    let exits: Vec<&Event> = ev.iter().filter(|e| e.cause == "stage-exited").collect();
    // A machine that stalls (other work on it) shows in every stage's longest heartbeat gap at once.
    let e = unasked(&ev, &faults, hang_timeout_ns);
    assert!(e.is_none(), "{}", why(format!("an event no fault explains: {e:?}; longest heartbeat gaps, ms: {}", report["longest_heartbeat_gap_ms"])));
    let caused_exits = faults
        .iter()
        .filter(|f| ev.iter().any(|e| e.cause == "stage-exited" && about(e) == f.stage && e.t_ns >= f.at_ns && e.t_ns < f.at_ns + 2_000_000_000))
        .count();
    assert_eq!(exits.len(), caused_exits, "{}", why("one exit per fault that ended a stage".into()));
    let hangs = ev.iter().filter(|e| e.cause == "stage-hung").count();
    assert_eq!(report["stage_hangs"].as_u64(), Some(hangs as u64), "{}", why("stage_hangs against the stage-hung events".into()));
    assert_eq!(report["stage_stalls"], 0, "{}", why("no stage taken for stalled".into()));
    assert_eq!(
        ev.iter().filter(|e| e.level == Level::EStop && e.action == "e-stop").count(),
        estops,
        "{}",
        why("the supervisor e-stopped only when asked".into())
    );

    // Every restart as its stage's policy says (supervisor/src/restart.rs):
    // restarted on failure with a back-off doubling for each restart within
    // the window, up to `max_restarts`, each after the exit it answers.
    for stage in wire::config::STAGE_IDS {
        let spec = cfg.stages.get(stage).expect("a stage");
        let (window_ns, mut recent, mut total) = ((spec.restart_window_s * 1e9) as u64, VecDeque::<u64>::new(), 0u64);
        for e in exits.iter().filter(|e| about(e) == stage) {
            let code = exit_code(e).unwrap_or_else(|| panic!("{}", why(format!("no exit code in {e:?}"))));
            let wanted = match spec.restart_for(stage) {
                Restart::Never => false,
                Restart::OnFailure => code != 0,
                Restart::Always => true,
            };
            while recent.front().is_some_and(|&t| e.t_ns.saturating_sub(t) > window_ns) {
                recent.pop_front();
            }
            if !wanted || recent.len() as u32 >= spec.max_restarts {
                assert!(e.outcome.contains("not restarted"), "{}", why(format!("{stage} should have stayed down: {e:?}")));
                continue;
            }
            let backoff_ms = spec.restart_backoff_ms * (1u64 << recent.len().min(16)) as f64;
            recent.push_back(e.t_ns);
            total += 1;
            assert!(
                e.outcome.ends_with(&format!("restart {total} in {backoff_ms:.0} ms")),
                "{}",
                why(format!("{stage}: restart {total} after {backoff_ms:.0} ms expected: {e:?}"))
            );
            let restarted =
                ev.iter().find(|r| r.cause == "stage-restarted" && about(r) == stage && r.t_ns > e.t_ns && r.outcome.contains(&format!("(restart {total},")));
            let r = restarted.unwrap_or_else(|| panic!("{}", why(format!("{stage}: no restart {total} after {e:?}"))));
            // The back-off counts from the death (the exit's event comes
            // later, after the dead stage's shared memory is cleaned up): the
            // signal, or for a hung stage the supervisor's kill.
            let f = faults
                .iter()
                .find(|f| f.stage == stage && e.t_ns >= f.at_ns && e.t_ns < f.at_ns + 2_000_000_000)
                .expect("every exit has its fault (checked above)");
            let died_ns = ev
                .iter()
                .filter(|h| h.cause == "stage-hung" && about(h) == stage && h.t_ns >= f.at_ns && h.t_ns <= e.t_ns)
                .map(|h| h.t_ns)
                .next()
                .unwrap_or(f.at_ns);
            let waited_ms = r.t_ns.saturating_sub(died_ns) as f64 * 1e-6;
            assert!(
                waited_ms + 1.0 >= backoff_ms && r.t_ns < e.t_ns + (backoff_ms * 1e6) as u64 + 2_000_000_000,
                "{}",
                why(format!("{stage}: restart {total} {waited_ms:.0} ms after the stage died, back-off {backoff_ms:.0} ms"))
            );
        }
        assert_eq!(report["stage_restarts"][stage].as_u64(), Some(total), "{}", why(format!("{stage}'s restarts: {}", report["stage_restarts"])));
    }

    // Tracking came back after every fault, in bounded time.
    for (f, back) in faults.iter().zip(&back_ms) {
        let limit_ms = 1000.0 * if f.kind == Kind::EStop { BACK_AFTER_RESET_S } else { BACK_S };
        assert!(back.is_some_and(|b| b <= limit_ms), "{}", why(format!("{}: tracking back after {back:?} ms (bound {limit_ms} ms)", f.label())));
    }

    // Nothing left behind.
    assert!(run.shm_leftovers().is_empty(), "{}", why(format!("shared memory left: {:?}", run.shm_leftovers())));
    assert!(!still_running("target/", &run.run_dir), "{}", why("a stage outlived its run".into()));
    assert!(!run.run_dir.join("control.sock").exists(), "{}", why("the control socket is removed".into()));
    eprintln!("{line}");
    let _ = std::fs::remove_dir_all(&dir);
}
