//! The records a stage writes while it runs (its CSV files, its lines of
//! the event log), written so that the disk can never stop the stage.
//!
//! Each file has a writer thread of its own, below the stage's loop: a
//! disk that stalls for seconds (writeback throttling) holds that thread,
//! never a loop on a deadline or the arm's servo tick. What the disk cannot
//! take is counted, not fatal: on the real system the arm's controller is
//! hardware and keeps going when a telemetry log cannot be written, and the
//! stand-ins behave the same way.
//! - A CSV line that cannot be written (a full disk, an I/O error) is
//!   lost, and so is one that finds the queue full (a disk too slow for
//!   the rate); both are counted. A torn line is cut off again, so the file
//!   stays whole lines. Writing resumes by itself when the disk takes lines
//!   again.
//! - An event is never dropped: its queue has no bound, an event that
//!   cannot be written is kept and tried again with the next one and every
//!   second, and one still unwritten when the log closes goes to standard
//!   error. The supervisor reserves space for `events.jsonl` when the run
//!   starts ([`reserve`]), so events are written even when the disk is full.
//!
//! The process's total of lost lines travels with every heartbeat
//! ([`lines_lost`]); the supervisor shows it per stage in `supervisor
//! status` and in `report.json`.

use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// How long a writer thread sleeps when its queue is empty. The writers
/// poll rather than block in `recv`: a thread blocked in `recv` registers
/// itself under the channel's lock, which the sending thread then takes,
/// and a sender that runs real-time (the arm's servo tick, the scanner)
/// would wait for a writer preempted while holding it (a priority
/// inversion: 53 ms of the controller's silence, and a power cut, behind
/// a CPU-bound job). With nobody blocked, a send is a few atomics.
pub const POLL_EVERY: Duration = Duration::from_millis(10);

/// Lines this process could not write to its records, all files together.
static LINES_LOST: AtomicU64 = AtomicU64::new(0);
/// Each record file of this process, for its own count ([`lost_by_file`]).
static FILES: Mutex<Vec<Arc<Tally>>> = Mutex::new(Vec::new());

/// Lines this process could not write (disk full, I/O error, a queue
/// overflowed by a slow disk), all files together.
pub fn lines_lost() -> u64 {
    LINES_LOST.load(Ordering::Relaxed)
}

/// Each record file of this process that lost lines: (file name, lines lost).
pub fn lost_by_file() -> Vec<(String, u64)> {
    let files = FILES.lock().map(|f| f.clone()).unwrap_or_default();
    files.iter().map(|t| (t.name.clone(), t.lost.load(Ordering::Relaxed))).filter(|(_, n)| *n > 0).collect()
}

/// How many lines one file lost, and whether it has said so.
#[derive(Debug)]
struct Tally {
    name: String,
    lost: AtomicU64,
    /// Lines lost since the file last wrote one (0: writing).
    failing: AtomicU64,
}

impl Tally {
    fn new(path: &Path) -> Arc<Tally> {
        let name = path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned());
        let t = Arc::new(Tally { name, lost: AtomicU64::new(0), failing: AtomicU64::new(0) });
        if let Ok(mut files) = FILES.lock() {
            files.push(t.clone());
        }
        t
    }

    /// `lines` could not be written because of `why`: counted, and said
    /// once when the trouble begins (not once per line).
    fn lost(&self, lines: u64, why: &dyn std::fmt::Display) {
        self.lost.fetch_add(lines, Ordering::Relaxed);
        LINES_LOST.fetch_add(lines, Ordering::Relaxed);
        if self.failing.fetch_add(lines, Ordering::Relaxed) == 0 {
            crate::run::log("records", format!("cannot write {}: {why}; going on, lines not written are counted (report.json records_lost)", self.name));
        }
    }

    fn written(&self) {
        let missed = self.failing.swap(0, Ordering::Relaxed);
        if missed > 0 {
            crate::run::log("records", format!("{}: writing again; {missed} lines were not written", self.name));
        }
    }
}

/// A CSV file written by its own thread. `write!` into it, then
/// [`RecordFile::send`] once per record (a line, or a few that belong
/// together); dropping it writes what is queued and waits for the disk.
pub struct RecordFile {
    tx: Option<SyncSender<String>>,
    handle: Option<JoinHandle<()>>,
    pending: String,
    tally: Arc<Tally>,
    /// Records handed to the writer, and those it has finished with
    /// (written or counted lost), for [`RecordFile::send_and_wait`].
    queued: u64,
    done: Arc<AtomicU64>,
}

impl RecordFile {
    /// Opens `path` to append (a restarted stage goes on with its
    /// predecessor's file) and writes `header` first when the file is new.
    /// At most `queue` records wait for the disk; more are dropped, counted.
    pub fn append(path: &Path, header: &str, queue: usize) -> std::io::Result<RecordFile> {
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        let mut len = file.metadata()?.len();
        let tally = Tally::new(path);
        let (tx, rx) = std::sync::mpsc::sync_channel::<String>(queue.max(1));
        let mut queued = 0;
        if len == 0 {
            // Through the queue like any line: a full disk must not stop the stage here either.
            queued += u64::from(tx.try_send(format!("{header}\n")).is_ok());
        }
        let (t, done) = (tally.clone(), Arc::new(AtomicU64::new(0)));
        let finished = done.clone();
        let handle = std::thread::Builder::new().name(thread_name(path)).spawn(move || {
            crate::run::leave_realtime();
            let mut file = file;
            while let Some(text) = next(&rx) {
                match file.write_all(text.as_bytes()) {
                    Ok(()) => {
                        len += text.len() as u64;
                        t.written();
                    }
                    Err(e) => {
                        // Cut a torn line off: the file stays whole lines (one writer per file).
                        let _ = file.set_len(len);
                        t.lost(lines_in(&text), &e);
                    }
                }
                finished.fetch_add(1, Ordering::Release);
            }
        })?;
        Ok(RecordFile { tx: Some(tx), handle: Some(handle), pending: String::new(), tally, queued, done })
    }

    /// Hands what was written since the last call to the writer thread.
    pub fn send(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let text = std::mem::take(&mut self.pending);
        let Some(tx) = &self.tx else { return };
        match tx.try_send(text) {
            Ok(()) => self.queued += 1,
            Err(TrySendError::Full(text)) => self.tally.lost(lines_in(&text), &"the disk is slower than the records (its queue is full)"),
            Err(TrySendError::Disconnected(text)) => self.tally.lost(lines_in(&text), &"its writer thread ended"),
        }
    }

    /// Hands the record over like [`RecordFile::send`], then waits at most
    /// `at_most` for the writer to have put everything queued into the
    /// file; true when it has. For a record that must survive the process
    /// being killed a moment later (a queued line dies with the process, a
    /// written one is the kernel's). The wait wakes the writer and then
    /// sleeps in short steps: it takes no lock the writer could hold.
    pub fn send_and_wait(&mut self, at_most: Duration) -> bool {
        self.send();
        if let Some(h) = &self.handle {
            h.thread().unpark();
        }
        let until = std::time::Instant::now() + at_most;
        loop {
            if self.done.load(Ordering::Acquire) >= self.queued {
                return true;
            }
            if std::time::Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Lines this file could not write so far.
    pub fn lines_lost(&self) -> u64 {
        self.tally.lost.load(Ordering::Relaxed)
    }

    /// Writes what is queued; returns the lines lost.
    pub fn finish(mut self) -> u64 {
        self.close();
        self.lines_lost()
    }

    fn close(&mut self) {
        self.send();
        drop(self.tx.take());
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl std::fmt::Write for RecordFile {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        self.pending.push_str(s);
        Ok(())
    }
}

impl Drop for RecordFile {
    fn drop(&mut self) {
        self.close();
    }
}

/// The next item of `rx`, polling every [`POLL_EVERY`] (or sooner, when
/// the thread is unparked); None once every sender is gone and the queue
/// is empty.
pub fn next<T>(rx: &Receiver<T>) -> Option<T> {
    loop {
        match rx.try_recv() {
            Ok(item) => return Some(item),
            Err(std::sync::mpsc::TryRecvError::Empty) => std::thread::park_timeout(POLL_EVERY),
            Err(std::sync::mpsc::TryRecvError::Disconnected) => return None,
        }
    }
}

fn lines_in(text: &str) -> u64 {
    text.matches('\n').count().max(1) as u64
}

fn thread_name(path: &Path) -> String {
    let name = path.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    // Linux keeps 15 bytes of a thread's name.
    format!("w-{}", name.chars().take(13).collect::<String>())
}

/// Reserves `bytes` of disk for `path` beyond its end without changing its
/// size: appends then land in space already allocated, and succeed on a
/// full disk (ext4, xfs, tmpfs). Err where the filesystem cannot reserve.
pub fn reserve(path: &Path, bytes: u64) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    let start = file.metadata()?.len();
    loop {
        // SAFETY: a plain syscall on an open descriptor.
        let rc = unsafe { libc::fallocate(file.as_raw_fd(), libc::FALLOC_FL_KEEP_SIZE, start as libc::off_t, bytes as libc::off_t) };
        if rc == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// Bytes an unprivileged writer may still put on the filesystem holding `path`.
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: a plain syscall filling a struct we own, with a NUL-terminated path.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    (unsafe { libc::statvfs(c.as_ptr(), &mut st) } == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

/// Bytes allocated to `path` beyond its end (what is left of a [`reserve`]).
pub fn reserved_left(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path)?;
    Ok((m.blocks() * 512).saturating_sub(m.len()))
}

/// Writes `text` as the whole of `path` into the space [`reserve`] set
/// aside for it: in place, without truncating first (a truncation would
/// give the reservation back), then cut to its length.
pub fn write_reserved(path: &Path, text: &[u8]) -> std::io::Result<()> {
    use std::os::unix::fs::FileExt;
    let file = std::fs::OpenOptions::new().create(true).write(true).truncate(false).open(path)?;
    file.write_all_at(text, 0)?;
    file.set_len(text.len() as u64)
}

/// A stage's or the supervisor's writer of `events.jsonl` lines (see
/// [`crate::events::EventLog`]): a thread that writes every line in order
/// and never drops one.
pub(crate) struct EventWriter {
    tx: Option<std::sync::mpsc::Sender<String>>,
    handle: Option<JoinHandle<Vec<String>>>,
    pub(crate) unwritten: Arc<AtomicU64>,
}

/// How often lines that could not be written are tried again.
const RETRY_EVERY: Duration = Duration::from_secs(1);

impl EventWriter {
    pub(crate) fn open(path: &Path) -> std::io::Result<EventWriter> {
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let unwritten = Arc::new(AtomicU64::new(0));
        let (count, tally, path) = (unwritten.clone(), Tally::new(path), path.to_path_buf());
        let handle = std::thread::Builder::new().name("w-events".into()).spawn(move || {
            crate::run::leave_realtime();
            event_writer(file, &path, rx, &count, &tally)
        })?;
        Ok(EventWriter { tx: Some(tx), handle: Some(handle), unwritten })
    }

    pub(crate) fn send(&self, line: String) {
        self.unwritten.fetch_add(1, Ordering::Relaxed);
        if let Some(tx) = &self.tx {
            // The writer lives as long as this handle; a panic there leaves
            // the line counted as unwritten.
            let _ = tx.send(line);
        }
    }

    /// Writes every queued line; returns those the disk would not take.
    pub(crate) fn close(&mut self) -> Vec<String> {
        drop(self.tx.take());
        self.handle.take().and_then(|h| h.join().ok()).unwrap_or_default()
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        for line in self.close() {
            // The last place a person will see it.
            eprint!("EVENT NOT WRITTEN TO events.jsonl: {line}");
        }
    }
}

/// Writes lines in order; a line that fails waits, with those after it,
/// and all are tried again with the next line or after [`RETRY_EVERY`].
/// Returns what was still unwritten when the log closed.
fn event_writer(mut file: File, path: &Path, rx: Receiver<String>, unwritten: &AtomicU64, tally: &Tally) -> Vec<String> {
    let mut waiting = std::collections::VecDeque::new();
    let mut open = true;
    let mut last_try = std::time::Instant::now();
    while open || !waiting.is_empty() {
        // Polled, not blocked in (see POLL_EVERY); a waiting line is tried
        // again with the next one, or every RETRY_EVERY.
        match rx.try_recv() {
            Ok(line) => waiting.push_back(line),
            Err(TryRecvError::Empty) => {
                std::thread::sleep(POLL_EVERY);
                if waiting.is_empty() || last_try.elapsed() < RETRY_EVERY {
                    continue;
                }
            }
            Err(TryRecvError::Disconnected) => open = false,
        }
        last_try = std::time::Instant::now();
        while let Some(line) = waiting.front() {
            // One write a line: O_APPEND keeps lines of several processes whole.
            match file.write_all(line.as_bytes()) {
                Ok(()) => {
                    waiting.pop_front();
                    unwritten.fetch_sub(1, Ordering::Relaxed);
                    tally.written();
                }
                Err(e) => {
                    if tally.failing.load(Ordering::Relaxed) == 0 {
                        crate::run::log("records", format!("cannot write {}: {e}; the events are kept and tried again every second", path.display()));
                    }
                    tally.failing.store(waiting.len() as u64, Ordering::Relaxed);
                    break;
                }
            }
        }
        if !open && !waiting.is_empty() {
            // Closing: one last try above failed; hand the rest back.
            break;
        }
    }
    let left: Vec<String> = waiting.into_iter().collect();
    if !left.is_empty() {
        LINES_LOST.fetch_add(left.len() as u64, Ordering::Relaxed);
        tally.lost.fetch_add(left.len() as u64, Ordering::Relaxed);
    }
    left
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;
    use std::path::PathBuf;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tandem-records-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_record_file_writes_its_header_once_and_appends_after_a_restart() {
        let dir = scratch("append");
        let path = dir.join("x.csv");
        for run in 0..2 {
            let mut f = RecordFile::append(&path, "a,b", 16).unwrap();
            for i in 0..3 {
                let _ = writeln!(f, "{run},{i}");
                f.send();
            }
            assert_eq!(f.finish(), 0);
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, "a,b\n0,0\n0,1\n0,2\n1,0\n1,1\n1,2\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_record_sent_and_waited_for_is_in_the_file_while_the_writer_still_runs() {
        let dir = scratch("wait");
        let path = dir.join("x.csv");
        let mut f = RecordFile::append(&path, "a", 16).unwrap();
        for i in 0..5 {
            let _ = writeln!(f, "{i}");
            // Well under the writer's idle poll: the wait wakes it.
            let t = std::time::Instant::now();
            assert!(f.send_and_wait(Duration::from_secs(2)));
            assert!(t.elapsed() < Duration::from_secs(2));
            let text = std::fs::read_to_string(&path).unwrap();
            assert!(text.ends_with(&format!("{i}\n")), "{text:?}");
        }
        // A writer that cannot write finishes with the line too (counted lost).
        let mut full = RecordFile::append(Path::new("/dev/full"), "h", 4).unwrap();
        let _ = writeln!(full, "x");
        assert!(full.send_and_wait(Duration::from_secs(2)));
        assert_eq!(full.lines_lost(), 2);
        assert_eq!(f.finish(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_file_that_cannot_be_written_counts_its_lines_and_the_writer_goes_on() {
        // /dev/full: every write fails with ENOSPC, as a full disk does.
        let mut f = RecordFile::append(Path::new("/dev/full"), "h", 1024).unwrap();
        for i in 0..100 {
            let _ = writeln!(f, "{i}");
            f.send();
        }
        let lost = f.finish();
        assert_eq!(lost, 101, "every line counted, the header too");
        assert!(lines_lost() >= 101);
        assert!(lost_by_file().iter().any(|(name, n)| name == "full" && *n >= 101), "{:?}", lost_by_file());
    }

    #[test]
    fn events_that_cannot_be_written_are_kept_in_order_and_handed_back_when_the_log_closes() {
        let mut w = EventWriter::open(Path::new("/dev/full")).unwrap();
        for i in 0..5 {
            w.send(format!("{{\"n\":{i}}}\n"));
        }
        let left = w.close();
        assert_eq!(left, (0..5).map(|i| format!("{{\"n\":{i}}}\n")).collect::<Vec<_>>());
        assert_eq!(w.unwritten.load(Ordering::Relaxed), 5);
    }

    #[test]
    fn a_reserved_file_is_written_into_its_reservation_and_cut_to_its_length() {
        let dir = scratch("reserve");
        let path = dir.join("report.json");
        reserve(&path, 1 << 20).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 0, "the size is kept");
        assert!(reserved_left(&path).unwrap() >= 1 << 20);
        write_reserved(&path, b"{}\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{}\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
