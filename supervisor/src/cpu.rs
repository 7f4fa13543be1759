//! Where the machine's CPU goes, from the kernel's own accounting.
//!
//! Every stage's CPU time is read from `/proc/<pid>/stat` (user plus system
//! time, all its threads, those that ended included) and each thread's from
//! `/proc/<pid>/task/<tid>/stat`; the machine's from `/proc/stat`. The
//! stages, the supervisor, the rest of the machine (other processes and the
//! kernel's own threads, such as the disk's writeback: the machine's busy
//! time less the processes') and idle time (the remainder) add up to the
//! cores times the wall time. The report gives each as milliseconds
//! of CPU per acquired frame and as a share of the machine; `supervisor
//! status` gives the same over the last second.
//!
//! The same files tell a process that waits for a CPU from one that does
//! not want one ([`Process::starved_since`]): a thread in state R (running
//! or runnable) whose time waiting in the run queue (`schedstat`) grows
//! faster than its time running is starved by other work on the machine,
//! while a stopped (T) or sleeping process that stops beating is hung.

use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};

/// One thread as the kernel accounts it.
#[derive(Debug, Clone, PartialEq)]
pub struct Thread {
    pub tid: u32,
    /// The thread's name (`comm`), digits at its end removed: the workers
    /// of one pool add up.
    pub name: String,
    /// R running or runnable, S sleeping, D waiting on I/O, T stopped, ...
    pub state: char,
    /// User plus system time, ns.
    pub cpu_ns: u64,
    /// Time on a CPU and time runnable but waiting for one (`schedstat`),
    /// ns; zero where the kernel does not keep them.
    pub run_ns: u64,
    pub wait_ns: u64,
}

/// One process and its threads.
#[derive(Debug, Clone, PartialEq)]
pub struct Process {
    /// User plus system time of the whole process, ns.
    pub cpu_ns: u64,
    pub threads: Vec<Thread>,
}

fn ns_per_tick() -> u64 {
    // SAFETY: a plain query.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    1_000_000_000 / if hz > 0 { hz as u64 } else { 100 }
}

/// `(comm, state, utime + stime in ticks)` of a `stat` line.
fn parse_stat(text: &str) -> Option<(String, char, u64)> {
    // comm may hold spaces and parentheses: it ends at the last ')'.
    let (open, close) = (text.find('(')?, text.rfind(')')?);
    let comm = text.get(open + 1..close)?.to_string();
    let rest: Vec<&str> = text.get(close + 1..)?.split_whitespace().collect();
    // After comm: state (field 3), ..., utime (14), stime (15).
    let state = rest.first()?.chars().next()?;
    let utime: u64 = rest.get(11)?.parse().ok()?;
    let stime: u64 = rest.get(12)?.parse().ok()?;
    Some((comm, state, utime + stime))
}

/// `(run_ns, wait_ns)` of a `schedstat` line.
fn parse_schedstat(text: &str) -> Option<(u64, u64)> {
    let mut v = text.split_whitespace().map(|x| x.parse::<u64>().ok());
    Some((v.next()??, v.next()??))
}

/// A thread pool's name without its worker number.
fn pool_name(comm: &str) -> String {
    let trimmed = comm.trim_end_matches(|c: char| c.is_ascii_digit());
    let trimmed = trimmed.trim_end_matches(['-', '_', '#']);
    if trimmed.is_empty() { comm.to_string() } else { trimmed.to_string() }
}

impl Process {
    /// Reads `/proc/<pid>`; None once the process is gone.
    pub fn read(pid: u32) -> Option<Process> {
        let tick = ns_per_tick();
        let (_, _, ticks) = parse_stat(&std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?)?;
        let mut threads = Vec::new();
        if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
            for t in tasks.flatten() {
                let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
                let Some((comm, state, ticks)) = std::fs::read_to_string(t.path().join("stat")).ok().and_then(|s| parse_stat(&s)) else { continue };
                let (run_ns, wait_ns) = std::fs::read_to_string(t.path().join("schedstat")).ok().and_then(|s| parse_schedstat(&s)).unwrap_or((0, 0));
                threads.push(Thread { tid, name: pool_name(&comm), state, cpu_ns: ticks * tick, run_ns, wait_ns });
            }
        }
        Some(Process { cpu_ns: ticks * tick, threads })
    }

    /// Whether this process, read `interval_ns` after `earlier`, has been
    /// waiting for a CPU rather than not wanting one: none of its threads
    /// stopped, one runnable now, and over the interval its threads waited
    /// in the run queue longer than they ran, or ran less than a quarter
    /// of it.
    pub fn starved_since(&self, earlier: &Process, interval_ns: u64) -> bool {
        if self.threads.iter().any(|t| matches!(t.state, 'T' | 't' | 'Z' | 'X')) || !self.threads.iter().any(|t| t.state == 'R') {
            return false;
        }
        let before: HashMap<u32, &Thread> = earlier.threads.iter().map(|t| (t.tid, t)).collect();
        let (mut waited, mut ran) = (0u64, 0u64);
        for t in &self.threads {
            if let Some(b) = before.get(&t.tid) {
                waited += t.wait_ns.saturating_sub(b.wait_ns);
                ran += t.run_ns.saturating_sub(b.run_ns);
            }
        }
        waited > ran || ran < interval_ns / 4
    }
}

/// `/proc/stat`'s first line: the machine's busy and idle time, ns (all
/// cores).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Machine {
    pub busy_ns: u64,
    pub idle_ns: u64,
}

impl Machine {
    pub fn read() -> Option<Machine> {
        let text = std::fs::read_to_string("/proc/stat").ok()?;
        Machine::parse(text.lines().next()?)
    }

    fn parse(line: &str) -> Option<Machine> {
        let v: Vec<u64> = line.strip_prefix("cpu ")?.split_whitespace().map(|x| x.parse().unwrap_or(0)).collect();
        // user nice system idle iowait irq softirq steal (guest is in user).
        let at = |i: usize| v.get(i).copied().unwrap_or(0);
        let tick = ns_per_tick();
        Some(Machine { busy_ns: (at(0) + at(1) + at(2) + at(5) + at(6) + at(7)) * tick, idle_ns: (at(3) + at(4)) * tick })
    }
}

/// One stage's CPU over the run, across its processes (restarts, swaps).
#[derive(Debug, Default)]
struct StageCpu {
    /// The last reading of each of its processes, by pid.
    last: HashMap<u32, Process>,
    /// The reading before it and when it was taken.
    earlier: HashMap<u32, (u64, Process)>,
    /// When `last` was taken.
    last_ns: HashMap<u32, u64>,
    /// Every thread seen, by (pid, tid): its name and CPU at its last
    /// reading (a thread that ended keeps it).
    threads: HashMap<(u32, u32), (String, u64)>,
    /// When the live window began and the stage's CPU then, ns.
    live_window: Option<(u64, u64)>,
    /// The share of the machine over the last window, for status.
    live_share: f64,
}

impl StageCpu {
    fn total_ns(&self) -> u64 {
        self.last.values().map(|p| p.cpu_ns).sum()
    }

    /// CPU by thread name; what no thread seen accounts for (threads that
    /// lived between two readings) under "(short-lived threads)".
    fn threads_ns(&self) -> BTreeMap<String, u64> {
        let mut by_name = BTreeMap::new();
        for (name, ns) in self.threads.values() {
            *by_name.entry(name.clone()).or_insert(0) += ns;
        }
        let rest = self.total_ns().saturating_sub(by_name.values().sum());
        if rest > 0 {
            by_name.insert("(short-lived threads)".to_string(), rest);
        }
        by_name
    }
}

/// How often `status`'s live shares are renewed.
const LIVE_WINDOW_NS: u64 = 1_000_000_000;

/// The shortest interval over which starvation is judged.
pub const STARVED_OVER_NS: u64 = 50_000_000;

/// The run's CPU account: read every [`CpuAccount::sample`].
pub struct CpuAccount {
    cores: usize,
    start_ns: u64,
    last_ns: u64,
    machine_start: Option<Machine>,
    machine_last: Option<Machine>,
    supervisor_start_ns: u64,
    stages: BTreeMap<&'static str, StageCpu>,
}

/// The supervisor's own CPU time, ns.
fn own_cpu_ns() -> u64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let ns = |t: libc::timeval| t.tv_sec as u64 * 1_000_000_000 + t.tv_usec as u64 * 1000;
    ns(u.ru_utime) + ns(u.ru_stime)
}

impl CpuAccount {
    pub fn new(now_ns: u64) -> CpuAccount {
        let machine = Machine::read();
        CpuAccount {
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            start_ns: now_ns,
            last_ns: now_ns,
            machine_start: machine,
            machine_last: machine,
            supervisor_start_ns: own_cpu_ns(),
            stages: BTreeMap::new(),
        }
    }

    /// Reads every stage process that runs now (`(stage, pid)`); a
    /// process that has ended keeps its last reading.
    pub fn sample(&mut self, now_ns: u64, processes: impl IntoIterator<Item = (&'static str, u32)>) {
        for (id, pid) in processes {
            if let Some(p) = Process::read(pid) {
                let s = self.stages.entry(id).or_default();
                for t in &p.threads {
                    s.threads.insert((pid, t.tid), (t.name.clone(), t.cpu_ns));
                }
                if let (Some(old), Some(&t)) = (s.last.insert(pid, p), s.last_ns.get(&pid)) {
                    s.earlier.insert(pid, (t, old));
                }
                s.last_ns.insert(pid, now_ns);
            }
        }
        let cores = self.cores as f64;
        for s in self.stages.values_mut() {
            let total = s.total_ns();
            match s.live_window {
                Some((t, ns)) if now_ns.saturating_sub(t) >= LIVE_WINDOW_NS => {
                    s.live_share = total.saturating_sub(ns) as f64 / ((now_ns - t) as f64 * cores);
                    s.live_window = Some((now_ns, total));
                }
                None => s.live_window = Some((now_ns, total)),
                _ => {}
            }
        }
        if let Some(m) = Machine::read() {
            self.machine_last = Some(m);
        }
        self.last_ns = now_ns;
    }

    /// Whether process `pid` of stage `id`, read now, has been starved of
    /// CPU since a reading at least [`STARVED_OVER_NS`] old
    /// ([`Process::starved_since`]); false where there is none yet.
    pub fn starved(&self, id: &str, pid: u32, now_ns: u64) -> bool {
        let Some(s) = self.stages.get(id) else { return false };
        let Some(now) = Process::read(pid) else { return false };
        let candidates = [s.last_ns.get(&pid).copied().zip(s.last.get(&pid)), s.earlier.get(&pid).map(|(t, p)| (*t, p))];
        let Some((t, before)) = candidates.into_iter().flatten().find(|(t, _)| now_ns.saturating_sub(*t) >= STARVED_OVER_NS) else { return false };
        now.starved_since(before, now_ns - t)
    }

    /// Live, for `supervisor status`: each stage's share of the machine
    /// over the last second and its CPU so far.
    pub fn status(&self) -> Value {
        let stages: serde_json::Map<String, Value> =
            self.stages.iter().map(|(id, s)| (id.to_string(), json!({"share": s.live_share, "cpu_s": s.total_ns() as f64 * 1e-9}))).collect();
        json!({"cores": self.cores, "stages": stages})
    }

    /// The run's figures: per stage (and per thread), the supervisor, the
    /// rest of the machine and idle, in ms of CPU per acquired frame and as
    /// shares of the machine over the run, which add up to 1.
    pub fn report(&self, frames: u64) -> Value {
        let wall_ns = self.last_ns.saturating_sub(self.start_ns).max(1);
        let capacity_ns = wall_ns as f64 * self.cores as f64;
        let figure = |ns: u64| json!({"ms_per_frame": if frames > 0 { ns as f64 * 1e-6 / frames as f64 } else { f64::NAN }, "share": ns as f64 / capacity_ns, "cpu_s": ns as f64 * 1e-9});
        let mut stages = serde_json::Map::new();
        let mut accounted = 0u64;
        for (id, s) in &self.stages {
            let total = s.total_ns();
            accounted += total;
            let mut f = figure(total);
            f["threads"] = Value::Object(s.threads_ns().into_iter().map(|(name, ns)| (name, figure(ns))).collect());
            stages.insert(id.to_string(), f);
        }
        let supervisor = own_cpu_ns().saturating_sub(self.supervisor_start_ns);
        accounted += supervisor;
        let busy = match (self.machine_start, self.machine_last) {
            (Some(a), Some(b)) => b.busy_ns.saturating_sub(a.busy_ns).max(accounted),
            _ => accounted,
        };
        // What the machine did beside the stages and the supervisor: other
        // processes, the kernel's threads (the disk's writeback among
        // them). Idle is the rest of the cores' time: /proc/stat's own idle
        // count lags the clock by a few percent on a busy machine here.
        let other = busy - accounted;
        let idle = (capacity_ns as u64).saturating_sub(busy);
        json!({
            "source": "/proc/<pid>/stat (utime + stime, every thread) and /proc/stat",
            "cores": self.cores,
            "wall_s": wall_ns as f64 * 1e-9,
            "frames": frames,
            "stages": stages,
            "supervisor": figure(supervisor),
            "other": figure(other),
            "idle": figure(idle),
            "machine_busy_share": busy as f64 / capacity_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_lines_are_read_past_a_name_with_spaces_and_parentheses() {
        let line = "4242 (rf writer (2)) R 1 2 3 4 5 6 7 8 9 10 250 31 0 0 20 0 3 0 99";
        assert_eq!(parse_stat(line), Some(("rf writer (2)".into(), 'R', 281)));
        assert_eq!(parse_schedstat("1887338 12 2\n"), Some((1887338, 12)));
        assert!(parse_stat("garbage").is_none());
        assert_eq!(pool_name("das-lattice-1"), "das-lattice");
        assert_eq!(pool_name("synth-12"), "synth");
        assert_eq!(pool_name("acquire"), "acquire");
        let m = Machine::parse("cpu  100 5 20 300 7 1 2 3 0 0").unwrap();
        assert_eq!((m.busy_ns, m.idle_ns), (131 * ns_per_tick(), 307 * ns_per_tick()));
    }

    fn thread(tid: u32, state: char, run_ns: u64, wait_ns: u64) -> Thread {
        Thread { tid, name: "t".into(), state, cpu_ns: run_ns, run_ns, wait_ns }
    }

    #[test]
    fn a_runnable_process_that_waits_more_than_it_runs_is_starved_and_a_stopped_or_sleeping_one_is_not() {
        let before = Process { cpu_ns: 0, threads: vec![thread(1, 'S', 100, 100), thread(2, 'R', 100, 100)] };
        let waiting = Process { cpu_ns: 0, threads: vec![thread(1, 'S', 100, 100), thread(2, 'R', 110, 900)] };
        let interval = 1000;
        assert!(waiting.starved_since(&before, interval));
        let running = Process { cpu_ns: 0, threads: vec![thread(1, 'S', 100, 100), thread(2, 'R', 900, 150)] };
        assert!(!running.starved_since(&before, interval), "running, not waiting: a busy loop");
        let held_off = Process { cpu_ns: 0, threads: vec![thread(1, 'S', 100, 100), thread(2, 'R', 150, 100)] };
        assert!(held_off.starved_since(&before, interval), "runnable, and it ran a twentieth of the time: never got on a CPU long enough to count its wait");
        let stopped = Process { cpu_ns: 0, threads: vec![thread(1, 'T', 100, 100), thread(2, 'R', 110, 900)] };
        assert!(!stopped.starved_since(&before, interval), "SIGSTOP: hung, whatever else waits");
        let asleep = Process { cpu_ns: 0, threads: vec![thread(1, 'S', 100, 100), thread(2, 'S', 100, 100)] };
        assert!(!asleep.starved_since(&before, interval), "wants no CPU: a deadlock");
    }

    #[test]
    fn this_process_is_read_and_its_cpu_grows_when_it_works() {
        let pid = std::process::id();
        let a = Process::read(pid).expect("/proc of this process");
        assert!(!a.threads.is_empty() && a.threads.iter().any(|t| t.state == 'R'));
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(60) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let b = Process::read(pid).unwrap();
        assert!(b.cpu_ns >= a.cpu_ns + 30_000_000, "{} then {}", a.cpu_ns, b.cpu_ns);
        let mut account = CpuAccount::new(0);
        account.sample(0, [("acquire", pid)]);
        account.sample(2_000_000_000, [("acquire", pid)]);
        let r = account.report(100);
        assert!(r["stages"]["acquire"]["ms_per_frame"].as_f64().unwrap() > 0.3, "{r}");
        assert!(r["stages"]["acquire"]["threads"].as_object().is_some_and(|t| !t.is_empty()), "{r}");
    }
}
