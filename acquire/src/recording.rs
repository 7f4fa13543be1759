//! Every acquired RF frame to disk, readable after a kill.
//!
//! A recording sits in the run folder beside `sequence.json` (the
//! descriptor its frames are read with):
//! - `rf.bin`: frames back to back, each `[event][channel][sample]` i16,
//!   little-endian. That is the host's own order (x86, aarch64), so frames
//!   are copied and read without conversion; a big-endian build is refused.
//! - `rf-index.csv`: one line per frame, [`INDEX_HEADER`]. `crc32` is zlib's
//!   CRC-32 of the frame's bytes, written as 0x-prefixed hex (8 digits). A
//!   frame the scanner acquired but the recording had to drop (a disk too
//!   slow for the data rate: see [`Background`]) has its line too, with
//!   `length_bytes` 0: [`Recording::dropped`] lists them.
//!
//! Why it survives kill -9: each frame goes into the file with `pwrite`, so
//! its bytes belong to the page cache, not to the process, once the call
//! returns; a frame's index line is written (one plain `write`) only after
//! that, so the index never names an incomplete frame, and a reader ignores
//! a torn last line. Space is reserved ahead with `posix_fallocate`, so a
//! full disk is found as a failed reservation, before a frame is torn.
//!
//! A full disk stops the recording cleanly: every frame before it stays
//! intact and indexed. It stops with [`KEEP_FREE_BYTES`] still free, so the
//! run's other records (the arm's telemetry, the events, the report) go on
//! being written after it.
//!
//! Space is reserved a chunk at a time (up to 32 MB). A helper thread
//! prepares the next chunk while one fills: it reserves it, starts writing
//! back the chunk just filled, and drops the one before from the page
//! cache, so a 70 GB recording does not fill the cache and the writer only
//! copies (on ext4 a reservation takes ~100 ms while the file is being
//! written back). Frames were copied into a shared map of the chunk before:
//! every fresh page of it faulted in and was zeroed first, about three
//! times the CPU of the kernel's own copy (docs/BENCHMARKS.md).
//!
//! `acquire export` writes an export folder: `rf.npy` (int16, shape
//! (frames, events, channels, samples), C order), `frames.csv` (the index
//! without `offset_bytes`) and `sequence.json`. [`Recording::open`] reads
//! both kinds of folder.

use memmap2::Mmap;
use ndarray_npy::ViewNpyExt;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;
use wire::sequence::SequenceDescriptor;
use wire::{Pose, WorldMm};

#[cfg(target_endian = "big")]
compile_error!("rf.bin is little-endian and read zero-copy: a big-endian host needs a byte-swapping recorder");

pub const INDEX_HEADER: &str = "frame,t_acq_ns,offset_bytes,length_bytes,crc32,probe_x_mm,probe_y_mm,probe_z_mm,probe_rx_deg,probe_ry_deg,probe_rz_deg";
pub const EXPORT_HEADER: &str = "frame,t_acq_ns,length_bytes,crc32,probe_x_mm,probe_y_mm,probe_z_mm,probe_rx_deg,probe_ry_deg,probe_rz_deg";

/// Space is reserved and mapped this many frames at a time, or fewer so a
/// chunk stays under [`CHUNK_MAX_BYTES`] (at least [`CHUNK_MIN_FRAMES`]). Small
/// chunks write back in small steps: with 256 MB chunks the bursts of
/// writeback delayed the scanner's synthesis on two cores (publish jitter
/// p99 10-12 ms in the demo; 1.4-3.4 ms with 32 MB).
const CHUNK_FRAMES: u64 = 64;
/// At least this many frames a chunk, however large the frames: mapping and
/// reserving a chunk every frame or two costs more than the copy (full-size
/// 11.8 MB frames: 6.8 ms a frame in 32 MB chunks).
const CHUNK_MIN_FRAMES: u64 = 4;
const CHUNK_MAX_BYTES: u64 = 32 << 20;
/// The recording stops when less than this would be left on its disk:
/// about a minute of every other record of a run (telemetry, estimates,
/// commands, the bubbles' truth: ~1 MB/s together).
pub const KEEP_FREE_BYTES: u64 = 64 << 20;

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(
        "the disk holding {} is full after {frames_written} frames ({:.2} GB; the recording leaves 64 MB for the run's other records): every one of them is intact and indexed; free space, set record.max_gb, or record to a larger disk",
        path.display(), *bytes_written as f64 / 1e9
    )]
    DiskFull { frames_written: u64, bytes_written: u64, path: PathBuf },
    #[error("record.max_gb ({:.2} GB) is reached after {frames_written} frames: every one of them is intact and indexed", *max_bytes as f64 / 1e9)]
    CapReached { frames_written: u64, max_bytes: u64 },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{} already exists: a recording is never overwritten; use a new folder", path.display())]
    Exists { path: PathBuf },
    #[error(
        "a frame of {got} samples, but this sequence's frames hold {expected} (events x channels x samples): record with the descriptor the frames were acquired with"
    )]
    FrameLength { got: usize, expected: usize },
    #[error("{} is missing: {what}", path.display())]
    Missing { path: PathBuf, what: &'static str },
    #[error("{}: {why}", path.display())]
    Malformed { path: PathBuf, why: String },
    #[error("frames {requested}: {why}")]
    Range { requested: String, why: String },
    #[error("frame index {i} is past the recording's {len} frames")]
    NoSuchFrame { i: usize, len: usize },
    #[error("frames {frames:?} fail their checksum: export a range that avoids them (`acquire inspect` counts them)")]
    BadFrames { frames: Vec<u64> },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io { path: path.into(), source }
}

fn malformed(path: &Path, why: impl Into<String>) -> RecordError {
    RecordError::Malformed { path: path.into(), why: why.into() }
}

/// One line of the index: where a frame is and what it was acquired with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexEntry {
    pub frame: u64,
    pub t_acq_ns: u64,
    pub offset_bytes: u64,
    pub length_bytes: u64,
    pub crc32: u32,
    pub probe_pose: Pose,
}

impl IndexEntry {
    fn write_line(&self, out: &mut String, with_offset: bool) {
        let (p, r) = (self.probe_pose.position.0, self.probe_pose.rotation_deg);
        let _ = write!(out, "{},{},", self.frame, self.t_acq_ns);
        if with_offset {
            let _ = write!(out, "{},", self.offset_bytes);
        }
        let _ = writeln!(out, "{},0x{:08x},{},{},{},{},{},{}", self.length_bytes, self.crc32, p[0], p[1], p[2], r[0], r[1], r[2]);
    }

    fn parse(line: &str, with_offset: bool) -> Result<IndexEntry, String> {
        let f: Vec<&str> = line.split(',').collect();
        let n = if with_offset { 11 } else { 10 };
        if f.len() != n {
            return Err(format!("{} fields, {n} expected", f.len()));
        }
        let int = |s: &str| s.parse::<u64>().map_err(|e| format!("{s:?}: {e}"));
        let num = |s: &str| s.parse::<f64>().map_err(|e| format!("{s:?}: {e}"));
        let o = with_offset as usize;
        let crc = f[3 + o];
        let crc32 = match crc.strip_prefix("0x") {
            Some(hex) => u32::from_str_radix(hex, 16),
            None => crc.parse(),
        }
        .map_err(|e| format!("crc32 {crc:?}: {e}"))?;
        let v: Vec<f64> = f[4 + o..].iter().map(|s| num(s)).collect::<Result<_, _>>()?;
        Ok(IndexEntry {
            frame: int(f[0])?,
            t_acq_ns: int(f[1])?,
            offset_bytes: if with_offset { int(f[2])? } else { 0 },
            length_bytes: int(f[2 + o])?,
            crc32,
            probe_pose: Pose { position: WorldMm([v[0], v[1], v[2]]), rotation_deg: [v[3], v[4], v[5]] },
        })
    }
}

/// What [`Recorder::finish`] leaves.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingSummary {
    pub dir: PathBuf,
    pub frames: u64,
    pub bytes: u64,
}

/// Writes frames into `rf.bin` and `rf-index.csv` as they are acquired.
pub struct Recorder {
    dir: PathBuf,
    rf_path: PathBuf,
    rf: Arc<File>,
    index_path: PathBuf,
    index: File,
    /// Bytes of complete lines in the index (a failed write may leave a torn one).
    index_len: u64,
    frame_bytes: u64,
    chunk_frames: u64,
    /// The reserved chunk being filled (file offsets).
    chunk: Option<Range<u64>>,
    /// The helper reserving the next chunk (this range) while this one fills;
    /// it returns posix_fallocate's code.
    ahead: Option<(JoinHandle<i32>, Range<u64>)>,
    /// The last chunk filled, dropped from the page cache when the next one is.
    retired: Option<Range<u64>>,
    frames_written: u64,
    bytes_written: u64,
    max_bytes: Option<u64>,
    /// Set by the first DiskFull: nothing more is written after it.
    full: bool,
    line: String,
}

impl Recorder {
    /// Starts a recording in `dir` (refuses if rf.bin exists: never overwrite a recording).
    pub fn create(dir: &Path, sequence: &SequenceDescriptor) -> Result<Recorder, RecordError> {
        let frame_bytes = sequence.frame_len() as u64 * 2;
        let seq_path = dir.join("sequence.json");
        if frame_bytes == 0 {
            return Err(malformed(&seq_path, "the sequence's frames hold no samples"));
        }
        let (rf_path, index_path) = (dir.join("rf.bin"), dir.join("rf-index.csv"));
        for p in [&rf_path, &index_path] {
            if p.exists() {
                return Err(RecordError::Exists { path: p.clone() });
            }
        }
        if seq_path.exists() {
            // The acquire stage writes it first; frames read with another descriptor would be garbage.
            let on_disk = read_sequence(&seq_path)?;
            if on_disk.id != sequence.id {
                return Err(malformed(&seq_path, format!("describes sequence {:#x}, but the frames are acquired with {:#x}", on_disk.id, sequence.id)));
            }
        } else {
            let json = serde_json::to_string_pretty(sequence).expect("descriptor serialises");
            std::fs::write(&seq_path, json).map_err(io(&seq_path))?;
        }
        let create = |p: &Path| {
            OpenOptions::new().read(true).write(true).create_new(true).open(p).map_err(|e| match e.kind() {
                std::io::ErrorKind::AlreadyExists => RecordError::Exists { path: p.into() },
                _ => io(p)(e),
            })
        };
        let rf = create(&rf_path)?;
        let mut index = create(&index_path)?;
        let header = format!("{INDEX_HEADER}\n");
        index.write_all(header.as_bytes()).map_err(io(&index_path))?;
        let chunk_frames = (CHUNK_MAX_BYTES / frame_bytes).clamp(CHUNK_MIN_FRAMES, CHUNK_FRAMES);
        Ok(Recorder {
            dir: dir.into(),
            rf_path,
            rf: Arc::new(rf),
            index_path,
            index,
            index_len: header.len() as u64,
            frame_bytes,
            chunk_frames,
            chunk: None,
            ahead: None,
            retired: None,
            frames_written: 0,
            bytes_written: 0,
            max_bytes: None,
            full: false,
            line: String::with_capacity(256),
        })
    }

    /// Optional cap (bytes of rf.bin); reaching it behaves exactly like a full disk.
    pub fn with_max_bytes(mut self, max: Option<u64>) -> Recorder {
        self.max_bytes = max;
        self
    }

    /// Copies one frame in. `data.len()` must equal sequence.frame_len().
    pub fn write_frame(&mut self, frame: u64, t_acq_ns: u64, probe_pose: &Pose, data: &[i16]) -> Result<(), RecordError> {
        if data.len() as u64 * 2 != self.frame_bytes {
            return Err(RecordError::FrameLength { got: data.len(), expected: (self.frame_bytes / 2) as usize });
        }
        let end = self.bytes_written + self.frame_bytes;
        if let Some(max_bytes) = self.max_bytes.filter(|&m| end > m) {
            self.full = true;
            return Err(RecordError::CapReached { frames_written: self.frames_written, max_bytes });
        }
        if self.full {
            return Err(self.disk_full());
        }
        if self.chunk.as_ref().is_none_or(|c| end > c.end) {
            self.next_chunk()?;
        }
        // SAFETY: i16 has no padding; the frame's bytes, in the host's (little-endian) order.
        let src = unsafe { std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), data.len() * 2) };
        let crc32 = crc32fast::hash(src);
        if let Err(e) = std::os::unix::fs::FileExt::write_all_at(&*self.rf, src, self.bytes_written) {
            return Err(match e.raw_os_error() {
                Some(libc::ENOSPC | libc::EFBIG) => self.disk_full(),
                _ => io(&self.rf_path)(e),
            });
        }
        // After the copy, one write: the index never names an incomplete frame.
        self.index_line(IndexEntry { frame, t_acq_ns, offset_bytes: self.bytes_written, length_bytes: self.frame_bytes, crc32, probe_pose: *probe_pose })?;
        self.frames_written += 1;
        self.bytes_written = end;
        Ok(())
    }

    /// Lists a frame the recording dropped (acquired, not recorded) in the
    /// index, in its place among the frames: `length_bytes` 0.
    pub fn write_dropped(&mut self, frame: u64, t_acq_ns: u64, probe_pose: &Pose) -> Result<(), RecordError> {
        if self.full {
            return Err(self.disk_full());
        }
        self.index_line(IndexEntry { frame, t_acq_ns, offset_bytes: self.bytes_written, length_bytes: 0, crc32: 0, probe_pose: *probe_pose })
    }

    /// Appends `entry`'s line to the index in one write.
    fn index_line(&mut self, entry: IndexEntry) -> Result<(), RecordError> {
        self.line.clear();
        entry.write_line(&mut self.line, true);
        if let Err(e) = self.index.write_all(self.line.as_bytes()) {
            return Err(match e.raw_os_error() {
                Some(libc::ENOSPC | libc::EFBIG) => self.disk_full(),
                _ => io(&self.index_path)(e),
            });
        }
        self.index_len += self.line.len() as u64;
        Ok(())
    }

    pub fn frames_written(&self) -> u64 {
        self.frames_written
    }

    pub fn bytes_written(&self) -> u64 {
        self.bytes_written
    }

    /// Truncates rf.bin to the bytes used and starts writing back what is
    /// still in the page cache; returns a summary. It does not wait for the
    /// disk (seconds, for gigabytes): a process killed now loses nothing,
    /// the kernel owns the pages (a power cut may lose the last seconds).
    pub fn finish(mut self) -> Result<RecordingSummary, RecordError> {
        if let Some((helper, _)) = self.ahead.take() {
            let _ = helper.join();
        }
        self.chunk = None;
        self.rf.set_len(self.bytes_written).map_err(io(&self.rf_path))?;
        writeback(&self.rf, 0..self.bytes_written);
        // Drops a line torn by a failed write.
        self.index.set_len(self.index_len).map_err(io(&self.index_path))?;
        // No fsync: on ext4 it would commit the journal, and wait for every
        // gigabyte of channel data still in the cache.
        Ok(RecordingSummary { dir: self.dir.clone(), frames: self.frames_written, bytes: self.bytes_written })
    }

    fn disk_full(&mut self) -> RecordError {
        self.full = true;
        RecordError::DiskFull { frames_written: self.frames_written, bytes_written: self.bytes_written, path: self.rf_path.clone() }
    }

    /// Bytes of the chunk starting at `start`: whole frames, within the cap.
    fn chunk_len(&self, start: u64) -> u64 {
        let len = self.chunk_frames * self.frame_bytes;
        self.max_bytes.map_or(len, |max| len.min(max.saturating_sub(start) / self.frame_bytes * self.frame_bytes))
    }

    /// Reserves the next chunk, starting at the end of the last frame, and
    /// sets a helper to prepare the one after it.
    fn next_chunk(&mut self) -> Result<(), RecordError> {
        let (start, fb) = (self.bytes_written, self.frame_bytes);
        // What the chunk reserved ahead took is already off the free space.
        if wire::records::free_bytes(&self.rf_path).is_some_and(|free| free < KEEP_FREE_BYTES) {
            return Err(self.disk_full());
        }
        let filled = self.chunk.take();
        let reserved = match self.ahead.take() {
            Some((helper, r)) => (helper.join().ok() == Some(0) && r.start == start && !r.is_empty()).then_some(r.end - r.start),
            None => None,
        };
        let len = match reserved {
            Some(len) => len,
            None => {
                let mut len = self.chunk_len(start);
                let mut rc = fallocate(&self.rf, start..start + len);
                if matches!(rc, libc::ENOSPC | libc::EFBIG) && len > fb {
                    // A whole chunk does not fit: frames one at a time, to the last that does.
                    len = fb;
                    rc = fallocate(&self.rf, start..start + len);
                }
                match rc {
                    0 => len,
                    libc::ENOSPC | libc::EFBIG => return Err(self.disk_full()),
                    e => return Err(io(&self.rf_path)(std::io::Error::from_raw_os_error(e))),
                }
            }
        };
        self.chunk = Some(start..start + len);
        // Off the acquisition thread (each can take tens of ms): start writing
        // back the chunk just filled, drop the one before it (clean by now)
        // from the cache, reserve the next chunk.
        let next = start + len..start + len + self.chunk_len(start + len);
        let drop_range = std::mem::replace(&mut self.retired, filled.clone());
        let (file, reserve) = (self.rf.clone(), next.clone());
        let helper = std::thread::Builder::new().name("rf-reserve".into()).spawn(move || {
            wire::run::leave_realtime();
            if let Some(r) = filled {
                writeback(&file, r);
            }
            if let Some(r) = drop_range {
                fadvise_dontneed(&file, r);
            }
            if reserve.is_empty() { 0 } else { fallocate(&file, reserve) }
        });
        // No thread (out of resources): the next chunk is reserved in line.
        self.ahead = helper.ok().map(|h| (h, next));
        Ok(())
    }
}

/// A [`Recorder`] on its own thread, so that the disk's pauses (writeback
/// throttling holds a writer for tens of milliseconds at a time, a slow
/// disk for seconds) never delay the acquisition: [`Background::submit`]
/// copies the frame into one of a few buffers and returns; the thread
/// writes them in order. When every buffer still waits for the disk, the
/// frame is dropped from the recording only (the scanner publishes it as
/// ever): counted, and listed in the index in its place. Frames are then
/// dropped until half the buffers are free again, so that what is recorded
/// comes in runs of consecutive frames (what tracking bubbles needs), not
/// one frame in four.
pub struct Background {
    to_writer: Option<std::sync::mpsc::Sender<Job>>,
    free: std::sync::mpsc::Receiver<Vec<i16>>,
    writer: Option<JoinHandle<Result<RecordingSummary, RecordError>>>,
    /// Why the writer stopped (then it writes nothing more), and the first
    /// frame it could not record.
    failed: Arc<std::sync::Mutex<Option<Stopped>>>,
    /// Frames dropped from the recording because no buffer was free.
    pub dropped: u64,
    /// When the writer stops writing what is still queued and lists it as
    /// dropped instead (ns, the monotonic clock; u64::MAX until `finish`).
    give_up_at_ns: Arc<std::sync::atomic::AtomicU64>,
    /// Frames the writer listed as dropped for that.
    dropped_at_finish: Arc<std::sync::atomic::AtomicU64>,
    /// Frames handed to the writer and not yet written, of `buffers`.
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
    buffers: usize,
    /// Dropping until half the buffers are free.
    draining: bool,
    /// How long the last `submit` took to hand its frame over, ms.
    pub last_wait_ms: f64,
}

/// Why and where a recording stopped.
#[derive(Debug, Clone, PartialEq)]
pub struct Stopped {
    /// The first frame not recorded.
    pub frame: u64,
    pub why: String,
}

/// What [`Background::submit`] did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Submitted {
    Queued,
    /// Every buffer waits for the disk: dropped from the recording.
    Dropped,
}

/// A run of frames dropped from the recording because the disk is behind:
/// it begins with the first frame dropped and ends once none was dropped
/// for `caught_up_after` frames, so that one event marks each end, not
/// each frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BehindRun {
    /// The first frame dropped.
    pub since: u64,
    /// Frames dropped so far.
    pub dropped: u64,
    /// The last frame dropped.
    pub last: u64,
}

/// The edges of the runs of [`BehindRun`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BehindEdge {
    /// Frame `.0` was the first one dropped.
    Began(u64),
    /// No frame dropped for a while: the run that ended.
    CaughtUp(BehindRun),
}

/// Follows what [`Background::submit`] did with each frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Behind {
    run: Option<BehindRun>,
    caught_up_after: u64,
}

impl Behind {
    /// A run ends after `caught_up_after` frames recorded in a row.
    pub fn new(caught_up_after: u64) -> Behind {
        Behind { run: None, caught_up_after }
    }

    /// Frame `frame` was `submitted`; the edge it makes, if any.
    pub fn note(&mut self, frame: u64, submitted: Submitted) -> Option<BehindEdge> {
        match (submitted, self.run.as_mut()) {
            (Submitted::Dropped, None) => {
                self.run = Some(BehindRun { since: frame, dropped: 1, last: frame });
                Some(BehindEdge::Began(frame))
            }
            (Submitted::Dropped, Some(run)) => {
                run.dropped += 1;
                run.last = frame;
                None
            }
            (Submitted::Queued, Some(run)) if frame - run.last >= self.caught_up_after => {
                let ended = *run;
                self.run = None;
                Some(BehindEdge::CaughtUp(ended))
            }
            (Submitted::Queued, _) => None,
        }
    }

    /// The run still going, if any (at the end of the acquisition).
    pub fn still_behind(&self) -> Option<BehindRun> {
        self.run
    }
}

/// How much nicer than the acquisition the recording thread runs: below
/// the scanner and the loop, above other work on the machine
/// (docs/ARCHITECTURE.md, priorities).
const WRITER_NICER_BY: i32 = 8;

enum Job {
    Frame {
        frame: u64,
        t_acq_ns: u64,
        pose: Pose,
        data: Vec<i16>,
    },
    /// Acquired, not recorded: a line in the index without bytes.
    Dropped {
        frame: u64,
        t_acq_ns: u64,
        pose: Pose,
    },
}

impl Background {
    /// Starts the writer with `buffers` frame buffers.
    pub fn start(recorder: Recorder, buffers: usize) -> Background {
        let frame_len = (recorder.frame_bytes / 2) as usize;
        // Unbounded: frames in it are bounded by the buffers, and a dropped
        // frame's job holds no samples.
        let (to_writer, jobs) = std::sync::mpsc::channel::<Job>();
        let (give_back, free) = std::sync::mpsc::channel();
        for _ in 0..buffers.max(1) {
            let _ = give_back.send(touched(vec![0i16; frame_len]));
        }
        let failed = Arc::new(std::sync::Mutex::new(None));
        let failed_in = failed.clone();
        let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let written_in = in_flight.clone();
        let give_up_at_ns = Arc::new(std::sync::atomic::AtomicU64::new(u64::MAX));
        let (give_up_in, dropped_at_finish) = (give_up_at_ns.clone(), Arc::new(std::sync::atomic::AtomicU64::new(0)));
        let dropped_in = dropped_at_finish.clone();
        let writer = std::thread::Builder::new()
            .name("rf-writer".into())
            .spawn(move || {
                // Below the acquisition's threads: the disk waits a moment
                // for them, never the other way round (on Linux a thread's
                // niceness is its own; raising it is always allowed).
                wire::run::leave_realtime();
                #[cfg(target_os = "linux")]
                // SAFETY: plain syscalls on the calling thread.
                unsafe {
                    let own = libc::getpriority(libc::PRIO_PROCESS, 0);
                    libc::setpriority(libc::PRIO_PROCESS, 0, (own + WRITER_NICER_BY).min(19));
                }
                let mut recorder = recorder;
                let mut stopped = false;
                // Polled (wire::records::POLL_EVERY): the scanner, real-time,
                // never waits on a lock this thread, eight steps nicer, holds.
                while let Some(job) = wire::records::next(&jobs) {
                    let (frame, written) = match job {
                        Job::Frame { frame, t_acq_ns, pose, data } => {
                            let late = wire::clock::now_ns() > give_up_in.load(std::sync::atomic::Ordering::Relaxed);
                            let written = if stopped {
                                Ok(())
                            } else if late {
                                dropped_in.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                                recorder.write_dropped(frame, t_acq_ns, &pose)
                            } else {
                                recorder.write_frame(frame, t_acq_ns, &pose, &data)
                            };
                            let _ = give_back.send(data);
                            written_in.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
                            (frame, written)
                        }
                        Job::Dropped { frame, t_acq_ns, pose } => (frame, if stopped { Ok(()) } else { recorder.write_dropped(frame, t_acq_ns, &pose) }),
                    };
                    if let Err(e) = written {
                        stopped = true;
                        if let Ok(mut f) = failed_in.lock() {
                            *f = Some(Stopped { frame, why: e.to_string() });
                        }
                    }
                }
                recorder.finish()
            })
            .expect("the recording thread starts");
        Background {
            to_writer: Some(to_writer),
            free,
            writer: Some(writer),
            failed,
            dropped: 0,
            give_up_at_ns,
            dropped_at_finish,
            in_flight,
            buffers: buffers.max(1),
            draining: false,
            last_wait_ms: 0.0,
        }
    }

    /// Hands one frame to the writer, or drops it from the recording when
    /// every buffer still waits for the disk; never waits. Err: the
    /// recording has stopped (a full disk, `record.max_gb`, an I/O error):
    /// what was written before is intact.
    pub fn submit(&mut self, frame: u64, t_acq_ns: u64, pose: &Pose, data: &[i16]) -> Result<Submitted, Stopped> {
        if let Some(e) = self.stopped() {
            return Err(e);
        }
        let t = std::time::Instant::now();
        let ended = || Stopped { frame, why: "the recording thread ended".into() };
        let to_writer = self.to_writer.as_ref().expect("open until finish");
        let behind = self.draining && self.in_flight.load(std::sync::atomic::Ordering::Acquire) > self.buffers / 2;
        let next = if behind { Err(std::sync::mpsc::TryRecvError::Empty) } else { self.free.try_recv() };
        let submitted = match next {
            Ok(mut buffer) => {
                self.draining = false;
                self.in_flight.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
                if buffer.len() != data.len() {
                    return Err(Stopped { frame, why: RecordError::FrameLength { got: data.len(), expected: buffer.len() }.to_string() });
                }
                buffer.copy_from_slice(data);
                to_writer.send(Job::Frame { frame, t_acq_ns, pose: *pose, data: buffer }).map_err(|_| ended())?;
                Submitted::Queued
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => {
                to_writer.send(Job::Dropped { frame, t_acq_ns, pose: *pose }).map_err(|_| ended())?;
                self.draining = true;
                self.dropped += 1;
                Submitted::Dropped
            }
            Err(std::sync::mpsc::TryRecvError::Disconnected) => return Err(self.stopped().unwrap_or_else(ended)),
        };
        self.last_wait_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(submitted)
    }

    /// Why and from which frame the recording stopped, if it has.
    pub fn stopped(&self) -> Option<Stopped> {
        self.failed.lock().ok().and_then(|f| f.clone())
    }

    /// Writes what is queued for up to `write_for`, lists the rest as
    /// dropped (a slow disk can hold half a second of frames for several
    /// seconds, longer than the supervisor waits for a stage to stop), then
    /// finishes the recording; also says how many it listed so.
    pub fn finish(mut self, write_for: std::time::Duration) -> Result<(RecordingSummary, u64), RecordError> {
        self.give_up_at_ns.store(wire::clock::now_ns().saturating_add(write_for.as_nanos() as u64), std::sync::atomic::Ordering::Relaxed);
        drop(self.to_writer.take());
        let summary =
            self.writer.take().expect("joined once").join().unwrap_or_else(|_| Err(malformed(Path::new("rf.bin"), "the recording thread panicked")))?;
        Ok((summary, self.dropped_at_finish.load(std::sync::atomic::Ordering::Relaxed)))
    }
}

/// `buffer` with every page written: a zeroed allocation is mapped lazily,
/// and the first frames copied into it would pay its page faults (4.3 MB a
/// frame of the paper's sequence, for the first half second) on the
/// scanner's time.
fn touched(mut buffer: Vec<i16>) -> Vec<i16> {
    for i in (0..buffer.len()).step_by(2048) {
        // SAFETY: in bounds; volatile, so the write is not taken out as a
        // store of the zero already there.
        unsafe { std::ptr::write_volatile(buffer.as_mut_ptr().add(i), 0) };
    }
    buffer
}

/// posix_fallocate's code for `r` of `file` (0: reserved).
fn fallocate(file: &File, r: Range<u64>) -> i32 {
    loop {
        // SAFETY: a plain syscall on an open descriptor.
        match unsafe { libc::posix_fallocate(file.as_raw_fd(), r.start as libc::off_t, (r.end - r.start) as libc::off_t) } {
            libc::EINTR => continue,
            rc => return rc,
        }
    }
}

/// Starts writing `r` back (a hint).
fn writeback(file: &File, r: Range<u64>) {
    #[cfg(target_os = "linux")]
    // SAFETY: a plain syscall on an open descriptor.
    unsafe {
        libc::sync_file_range(file.as_raw_fd(), r.start as libc::off64_t, (r.end - r.start) as libc::off64_t, libc::SYNC_FILE_RANGE_WRITE);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (file, r);
}

/// Drops the clean pages of `r` from the page cache (a hint).
fn fadvise_dontneed(file: &File, r: Range<u64>) {
    // SAFETY: a plain syscall on an open descriptor.
    unsafe { libc::posix_fadvise(file.as_raw_fd(), r.start as libc::off_t, (r.end - r.start) as libc::off_t, libc::POSIX_FADV_DONTNEED) };
}

fn read_sequence(path: &Path) -> Result<SequenceDescriptor, RecordError> {
    let text = std::fs::read_to_string(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            RecordError::Missing { path: path.into(), what: "the sequence descriptor every frame is read with (the acquire stage writes it)" }
        }
        _ => io(path)(e),
    })?;
    serde_json::from_str(&text).map_err(|e| malformed(path, format!("not a sequence descriptor: {e}")))
}

/// A recording or an export, memory-mapped.
#[derive(Debug)]
pub struct Recording {
    pub sequence: SequenceDescriptor,
    pub frames: Vec<IndexEntry>,
    /// Frames acquired but dropped from the recording (a disk too slow for
    /// the data rate), listed in the index without bytes.
    pub dropped: Vec<IndexEntry>,
    /// The index's last line was torn (the recorder was killed writing it) and is ignored.
    pub torn_index_line: bool,
    /// An export folder (rf.npy + frames.csv) rather than a run folder.
    pub is_export: bool,
    data_path: PathBuf,
    map: Mmap,
}

impl Recording {
    /// Opens a run folder (rf.bin + rf-index.csv) or an export folder (rf.npy + frames.csv).
    pub fn open(dir: &Path) -> Result<Recording, RecordError> {
        let is_export = !dir.join("rf-index.csv").exists() && dir.join("frames.csv").exists();
        let (index_name, data_name) = if is_export { ("frames.csv", "rf.npy") } else { ("rf-index.csv", "rf.bin") };
        let (index_path, data_path) = (dir.join(index_name), dir.join(data_name));
        let missing = |path: &Path, e: std::io::Error| match e.kind() {
            std::io::ErrorKind::NotFound => RecordError::Missing {
                path: path.into(),
                what: "a run folder holds rf.bin + rf-index.csv (written while recording is on), an export holds rf.npy + frames.csv (from `acquire export`)",
            },
            _ => io(path)(e),
        };
        let text = std::fs::read_to_string(&index_path).map_err(|e| missing(&index_path, e))?;
        let sequence = read_sequence(&dir.join("sequence.json"))?;
        let (listed, torn_index_line) = parse_index(&index_path, &text, !is_export)?;
        let (dropped, mut frames): (Vec<IndexEntry>, Vec<IndexEntry>) = listed.into_iter().partition(|e| e.length_bytes == 0 && !is_export);
        let file = File::open(&data_path).map_err(|e| missing(&data_path, e))?;
        // SAFETY: recordings are never rewritten in place (a recorder only
        // appends past what the index names; export refuses to overwrite).
        let map = unsafe { Mmap::map(&file) }.map_err(io(&data_path))?;
        let frame_bytes = sequence.frame_len() as u64 * 2;
        if is_export {
            let view = ndarray::ArrayView4::<i16>::view_npy(&map).map_err(|e| malformed(&data_path, format!("not an int16 4-D .npy: {e}")))?;
            let want = [frames.len(), sequence.events.len(), sequence.n_channels as usize, sequence.n_samples as usize];
            if view.shape() != want || !view.is_standard_layout() {
                return Err(malformed(&data_path, format!("shape {:?}, but frames.csv and sequence.json say {want:?} in C order", view.shape())));
            }
            let data_start = view.as_ptr() as u64 - map.as_ptr() as u64;
            for (i, e) in frames.iter_mut().enumerate() {
                e.offset_bytes = data_start + i as u64 * frame_bytes;
            }
        }
        for e in &frames {
            if e.length_bytes != frame_bytes || e.offset_bytes + e.length_bytes > map.len() as u64 {
                return Err(malformed(
                    &index_path,
                    format!(
                        "frame {} is {} bytes at byte {}, but frames of this sequence are {frame_bytes} bytes and {} holds {} bytes",
                        e.frame,
                        e.length_bytes,
                        e.offset_bytes,
                        data_path.display(),
                        map.len()
                    ),
                ));
            }
        }
        Ok(Recording { sequence, frames, dropped, torn_index_line, is_export, data_path, map })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    fn bytes(&self, e: &IndexEntry) -> &[u8] {
        &self.map[e.offset_bytes as usize..][..e.length_bytes as usize]
    }

    /// Frame `i` (in index order), `[event][channel][sample]`, straight from
    /// the map. Its pages leave this process's memory when the frame is
    /// dropped (they are read from the file again if it is read again): a
    /// pass over a long recording holds no more of it than the frames in
    /// hand.
    pub fn frame(&self, i: usize) -> Result<RecordedFrame<'_>, RecordError> {
        let e = self.frames.get(i).ok_or(RecordError::NoSuchFrame { i, len: self.len() })?;
        let b = self.bytes(e);
        if b.as_ptr().align_offset(align_of::<i16>()) != 0 {
            return Err(malformed(&self.data_path, format!("frame {} starts at byte {}, not 2-byte aligned", e.frame, e.offset_bytes)));
        }
        // SAFETY: aligned (checked), even length (checked at open), any bit pattern is an i16.
        let samples = unsafe { std::slice::from_raw_parts(b.as_ptr().cast::<i16>(), b.len() / 2) };
        Ok(RecordedFrame { recording: self, entry: e, samples })
    }

    /// Lets the system drop the whole pages of `e`'s bytes from this
    /// process's memory. Pages shared with the neighbouring frames are kept.
    fn release(&self, e: &IndexEntry) {
        let page = page_size();
        let (start, end) = ((e.offset_bytes as usize).next_multiple_of(page), (e.offset_bytes + e.length_bytes) as usize / page * page);
        if end > start {
            // SAFETY: a read-only map of a file never rewritten in place:
            // a page dropped is read back unchanged, and the range holds
            // whole pages of this frame only, which no slice borrows across
            // this call (a `Frame` releases when dropped, `check` after its
            // sum).
            let _ = unsafe { self.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start) };
        }
    }

    /// Whether frame `i`'s checksum holds (its pages are let go after, as
    /// a dropped [`RecordedFrame`]'s).
    pub fn check(&self, i: usize) -> bool {
        self.frames.get(i).is_some_and(|e| {
            let ok = crc32fast::hash(self.bytes(e)) == e.crc32;
            self.release(e);
            ok
        })
    }
}

/// One frame of a [`Recording`], read in place: derefs to its samples, and
/// lets its pages go when dropped.
pub struct RecordedFrame<'a> {
    recording: &'a Recording,
    entry: &'a IndexEntry,
    samples: &'a [i16],
}

impl std::ops::Deref for RecordedFrame<'_> {
    type Target = [i16];

    fn deref(&self) -> &[i16] {
        self.samples
    }
}

impl Drop for RecordedFrame<'_> {
    fn drop(&mut self) {
        self.recording.release(self.entry);
    }
}

/// The system's memory page, bytes.
fn page_size() -> usize {
    // SAFETY: sysconf only reads a constant of the system.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if page > 0 { page as usize } else { 4096 }
}

/// The entries of an index, and whether its last line was torn.
fn parse_index(path: &Path, text: &str, with_offset: bool) -> Result<(Vec<IndexEntry>, bool), RecordError> {
    let header = if with_offset { INDEX_HEADER } else { EXPORT_HEADER };
    let mut lines = text.split_inclusive('\n').peekable();
    if lines.next().map(str::trim_end) != Some(header) {
        return Err(malformed(path, format!("the first line must be the header {header:?}")));
    }
    let (mut frames, mut torn) = (Vec::new(), false);
    let mut n = 1;
    while let Some(line) = lines.next() {
        n += 1;
        match IndexEntry::parse(line.trim_end(), with_offset) {
            Ok(e) if line.ends_with('\n') => frames.push(e),
            // A killed recorder's last write: the frame it names is not trusted.
            _ if lines.peek().is_none() => torn = true,
            Err(why) => return Err(malformed(path, format!("line {n}: {why}"))),
            Ok(_) => unreachable!("only the last piece lacks a newline"),
        }
    }
    Ok((frames, torn))
}

/// `acquire inspect <run dir>`: one JSON object.
pub fn inspect(dir: &Path) -> Result<serde_json::Value, RecordError> {
    let r = Recording::open(dir)?;
    let bad: Vec<u64> = (0..r.len()).into_par_iter().filter(|&i| !r.check(i)).map(|i| r.frames[i].frame).collect();
    // Frames never acquired (the scanner's skipped deadlines): gaps in the
    // index that are not listed as dropped from the recording.
    let (mut missing, mut first_missing) = (0u64, None);
    let dropped: std::collections::HashSet<u64> = r.dropped.iter().map(|e| e.frame).collect();
    for w in r.frames.windows(2) {
        for f in w[0].frame + 1..w[1].frame {
            if !dropped.contains(&f) {
                missing += 1;
                first_missing.get_or_insert(f);
            }
        }
    }
    let (first, last) = (r.frames.first(), r.frames.last());
    let duration_s = first.zip(last).map(|(a, b)| (b.t_acq_ns.saturating_sub(a.t_acq_ns)) as f64 / 1e9);
    let rate_hz = duration_s.filter(|&d| d > 0.0).map(|d| (r.len() - 1) as f64 / d);
    let s = &r.sequence;
    Ok(serde_json::json!({
        "dir": dir,
        "kind": if r.is_export { "export" } else { "run" },
        "frames": r.len(),
        "bytes": r.frames.iter().map(|e| e.length_bytes).sum::<u64>(),
        "first_frame": first.map(|e| e.frame),
        "last_frame": last.map(|e| e.frame),
        "checksums_ok": bad.is_empty(),
        "bad_frames": bad.len(),
        "first_bad_frame": bad.first(),
        "frames_missing": missing,
        "first_missing": first_missing,
        "frames_dropped": r.dropped.len(),
        "first_dropped": r.dropped.first().map(|e| e.frame),
        "duration_s": duration_s,
        "mean_rate_hz": rate_hz,
        "torn_index_line": r.torn_index_line,
        "sequence": {
            "id": s.id,
            "events": s.events.len(),
            "channels": s.n_channels,
            "samples": s.n_samples,
            "frame_bytes": s.frame_len() * 2,
            "sampling_frequency_hz": s.sampling_frequency_hz,
            "volume_rate_hz": s.volume_rate_hz,
            "probe": s.probe.name,
            "elements": s.probe.element_positions_mm.len(),
        },
    }))
}

fn show(r: &Range<u64>) -> String {
    if r.end == u64::MAX { format!("{}..", r.start) } else { format!("{}..{}", r.start, r.end) }
}

/// `acquire export <run dir> --frames A..B --out DIR`: frame numbers `A..B`
/// (as in the index) to `rf.npy`, `frames.csv` and `sequence.json` in `out`,
/// streamed one frame at a time. Frames whose checksum fails are refused.
pub fn export(dir: &Path, frames: Range<u64>, out: &Path) -> Result<serde_json::Value, RecordError> {
    let r = Recording::open(dir)?;
    let range_err = |why: String| RecordError::Range { requested: show(&frames), why };
    let (Some(first), Some(last)) = (r.frames.first().map(|e| e.frame), r.frames.last().map(|e| e.frame)) else {
        return Err(range_err("the recording holds no frames".into()));
    };
    let holds = format!("the recording holds frames {first}..={last}");
    if frames.start > last || (frames.end != u64::MAX && frames.end > last + 1) {
        return Err(range_err(format!("out of range: {holds}")));
    }
    let picked: Vec<usize> = (0..r.len()).filter(|&i| frames.contains(&r.frames[i].frame)).collect();
    if picked.is_empty() {
        return Err(range_err(format!("no recorded frame in it ({holds})")));
    }
    // Checksums recomputed here are the ones frames.csv carries.
    let crcs: Vec<u32> = picked.par_iter().map(|&i| crc32fast::hash(r.bytes(&r.frames[i]))).collect();
    let bad: Vec<u64> = picked.iter().zip(&crcs).filter(|&(&i, &c)| c != r.frames[i].crc32).map(|(&i, _)| r.frames[i].frame).collect();
    if !bad.is_empty() {
        return Err(RecordError::BadFrames { frames: bad });
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let npy_path = out.join("rf.npy");
    let file = OpenOptions::new().write(true).create_new(true).open(&npy_path).map_err(|e| match e.kind() {
        std::io::ErrorKind::AlreadyExists => RecordError::Exists { path: npy_path.clone() },
        _ => io(&npy_path)(e),
    })?;
    let s = &r.sequence;
    let shape = [picked.len(), s.events.len(), s.n_channels as usize, s.n_samples as usize];
    let mut w = BufWriter::with_capacity(1 << 20, file);
    let mut csv = format!("{EXPORT_HEADER}\n");
    w.write_all(&formats::npy_i16_header(&shape)).map_err(io(&npy_path))?;
    for (&i, &crc32) in picked.iter().zip(&crcs) {
        let e = &r.frames[i];
        w.write_all(r.bytes(e)).map_err(io(&npy_path))?;
        IndexEntry { crc32, ..*e }.write_line(&mut csv, false);
    }
    w.into_inner().map_err(|e| io(&npy_path)(e.into_error()))?;
    let (csv_path, seq_path) = (out.join("frames.csv"), out.join("sequence.json"));
    std::fs::write(&csv_path, csv).map_err(io(&csv_path))?;
    std::fs::write(&seq_path, serde_json::to_string_pretty(s).expect("descriptor serialises")).map_err(io(&seq_path))?;
    Ok(serde_json::json!({
        "out": out,
        "frames": picked.len(),
        "first_frame": r.frames[picked[0]].frame,
        "last_frame": r.frames[*picked.last().unwrap()].frame,
        "shape": shape,
        "bytes": picked.len() as u64 * s.frame_len() as u64 * 2,
    }))
}

/// Frame numbers: "A..B" (B exclusive), "A..=B", "A.." (to the end), "..B", or "N".
pub fn parse_frame_range(s: &str) -> Result<Range<u64>, String> {
    let bad = |why: String| format!("frames {s:?}: {why}; expected A..B (B exclusive), A..=B, A.., ..B or N");
    let num = |t: &str| t.trim().parse::<u64>().map_err(|e| bad(format!("{t:?} is not a frame number ({e})")));
    let r = match s.trim().split_once("..") {
        None => {
            let n = num(s)?;
            n..n.checked_add(1).ok_or_else(|| bad("too large".into()))?
        }
        Some((a, b)) => {
            let start = if a.trim().is_empty() { 0 } else { num(a)? };
            let end = match b.strip_prefix('=') {
                Some(b) => num(b)?.checked_add(1).ok_or_else(|| bad("too large".into()))?,
                None if b.trim().is_empty() => u64::MAX,
                None => num(b)?,
            };
            start..end
        }
    };
    if r.start >= r.end {
        return Err(bad("empty (B is exclusive, so it must exceed A)".into()));
    }
    Ok(r)
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_run_of_frames_dropped_for_a_slow_disk_begins_at_the_first_and_ends_after_enough_recorded_in_a_row() {
        let mut b = Behind::new(3);
        assert_eq!(b.note(0, Submitted::Queued), None);
        assert_eq!(b.note(1, Submitted::Dropped), Some(BehindEdge::Began(1)));
        assert_eq!(b.note(2, Submitted::Dropped), None);
        assert_eq!(b.note(3, Submitted::Queued), None, "one frame recorded is not caught up");
        assert_eq!(b.note(4, Submitted::Dropped), None, "the same run goes on");
        assert_eq!(b.note(5, Submitted::Queued), None);
        assert_eq!(b.note(6, Submitted::Queued), None);
        assert_eq!(b.still_behind(), Some(BehindRun { since: 1, dropped: 3, last: 4 }));
        assert_eq!(b.note(7, Submitted::Queued), Some(BehindEdge::CaughtUp(BehindRun { since: 1, dropped: 3, last: 4 })));
        assert_eq!(b.still_behind(), None);
        assert_eq!(b.note(8, Submitted::Dropped), Some(BehindEdge::Began(8)), "a new run");
    }

    use super::*;
    use wire::sequence::{ProbeGeometry, TransmitEvent, TransmitRole};

    /// 2 events x 4 channels x 64 samples: 1024 bytes a frame.
    fn small() -> SequenceDescriptor {
        let event = |a: f64| TransmitEvent {
            plane_wave_angles_rad: [a, 0.0],
            tx_apodisation: vec![1.0; 4],
            rx_channel_elements: vec![0, 1, 2, 3],
            role: TransmitRole::Full,
            sub_aperture: 0,
            tx_time_s: 0.0,
        };
        SequenceDescriptor {
            id: 0,
            probe: ProbeGeometry {
                name: "test".into(),
                element_positions_mm: (0..4).map(|i| [i as f32 * 0.3, 0.0, 0.0]).collect(),
                element_size_mm: [0.27, 0.27],
                centre_frequency_hz: 7.8e6,
                fractional_bandwidth: 0.7,
            },
            sampling_frequency_hz: 31.2e6,
            speed_of_sound_m_s: 1540.0,
            t0_s: 0.0,
            n_samples: 64,
            n_channels: 4,
            events: vec![event(-0.1), event(0.1)],
            volume_rate_hz: 85.0,
            pulse_interval_s: 1e-4,
        }
        .sealed()
    }

    const FB: u64 = 1024;

    fn data(k: u64) -> Vec<i16> {
        (0..512).map(|i| (i as i16).wrapping_mul(331) ^ (k as i16 * 7)).collect()
    }

    fn pose(k: u64) -> Pose {
        Pose { position: WorldMm([k as f64 * 0.1, -2.5, 30.0 + 1.0 / 3.0]), rotation_deg: [180.0, 0.0, 90.0] }
    }

    fn t_ns(k: u64) -> u64 {
        1_000_000_000 + k * 11_764_706
    }

    /// A scratch folder, removed when dropped.
    struct Scratch(PathBuf);
    impl Scratch {
        fn new(name: &str) -> Scratch {
            let p = std::env::temp_dir().join(format!("tandem-recording-{}-{name}", std::process::id()));
            let _ = std::fs::remove_dir_all(&p);
            std::fs::create_dir_all(&p).unwrap();
            Scratch(p)
        }
    }
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn record(dir: &Path, n: u64) -> Recorder {
        let mut rec = Recorder::create(dir, &small()).unwrap();
        for k in 0..n {
            rec.write_frame(k, t_ns(k), &pose(k), &data(k)).unwrap();
        }
        rec
    }

    fn assert_reads_back(r: &Recording, frames: Range<u64>) {
        assert_eq!(r.len() as u64, frames.end - frames.start);
        for (i, k) in frames.enumerate() {
            assert_eq!(&*r.frame(i).unwrap(), &data(k)[..], "frame {k}");
            assert!(r.check(i), "frame {k}");
            let e = r.frames[i];
            assert_eq!((e.frame, e.t_acq_ns, e.probe_pose), (k, t_ns(k), pose(k)));
        }
    }

    #[test]
    fn frames_read_back_byte_equal_and_inspect_agrees() {
        let d = Scratch::new("roundtrip");
        let summary = record(&d.0, 20).finish().unwrap();
        assert_eq!((summary.frames, summary.bytes), (20, 20 * FB));
        assert_eq!(std::fs::metadata(d.0.join("rf.bin")).unwrap().len(), 20 * FB);
        assert_reads_back(&Recording::open(&d.0).unwrap(), 0..20);
        let j = inspect(&d.0).unwrap();
        assert_eq!(j["frames"], 20);
        assert_eq!(j["checksums_ok"], true);
        assert_eq!(j["frames_missing"], 0);
        assert_eq!(j["torn_index_line"], false);
        assert_eq!(j["sequence"]["frame_bytes"], FB);
        assert!((j["mean_rate_hz"].as_f64().unwrap() - 85.0).abs() < 1e-3);
    }

    #[test]
    fn a_frame_let_go_reads_back_the_same() {
        // Frames of 64 KiB: whole pages of each are let go when it drops.
        let d = Scratch::new("release");
        let seq = SequenceDescriptor { n_samples: 4096, ..small() }.sealed();
        let frame = |k: u64| -> Vec<i16> { (0..32768).map(|i| (i as i16).wrapping_mul(331) ^ (k as i16 * 7)).collect() };
        let mut rec = Recorder::create(&d.0, &seq).unwrap();
        for k in 0..6 {
            rec.write_frame(k, t_ns(k), &pose(k), &frame(k)).unwrap();
        }
        rec.finish().unwrap();
        let r = Recording::open(&d.0).unwrap();
        for round in 0..2 {
            for i in 0..6 {
                assert!(r.check(i), "round {round}, frame {i}");
                assert_eq!(&*r.frame(i).unwrap(), &frame(i as u64)[..], "round {round}, frame {i}");
            }
        }
        // Two frames held at once, in either order of dropping.
        let (a, b) = (r.frame(2).unwrap(), r.frame(3).unwrap());
        drop(a);
        assert_eq!(&*b, &frame(3)[..]);
    }

    #[test]
    fn a_writer_told_to_stop_lists_what_is_still_queued_as_dropped() {
        let d = Scratch::new("give-up");
        let mut bg = Background::start(Recorder::create(&d.0, &small()).unwrap(), 64);
        for k in 0..40 {
            assert_eq!(bg.submit(k, t_ns(k), &pose(k), &data(k)), Ok(Submitted::Queued));
        }
        // No time left: whatever the writer has not reached is listed, not written.
        let (summary, dropped) = bg.finish(std::time::Duration::ZERO).unwrap();
        assert_eq!(summary.frames + dropped, 40, "written {} and listed {dropped}", summary.frames);
        let r = Recording::open(&d.0).unwrap();
        assert_eq!((r.len() as u64, r.dropped.len() as u64), (summary.frames, dropped));
        assert_reads_back(&r, 0..summary.frames);
    }

    #[test]
    fn a_corrupt_byte_is_found_in_its_frame_and_refused_on_export() {
        let d = Scratch::new("corrupt");
        record(&d.0, 20).finish().unwrap();
        let path = d.0.join("rf.bin");
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[(7 * FB + 100) as usize] ^= 0x40;
        std::fs::write(&path, bytes).unwrap();
        let j = inspect(&d.0).unwrap();
        assert_eq!((j["checksums_ok"].clone(), j["bad_frames"].clone(), j["first_bad_frame"].clone()), (false.into(), 1.into(), 7.into()));
        let e = export(&d.0, 5..10, &d.0.join("out")).unwrap_err();
        assert!(matches!(&e, RecordError::BadFrames { frames } if frames == &[7]), "{e}");
        assert!(export(&d.0, 8..20, &d.0.join("out")).is_ok());
    }

    #[test]
    fn a_killed_recorder_leaves_every_indexed_frame_and_a_torn_line_is_ignored() {
        let d = Scratch::new("killed");
        // As kill -9 would: no finish, no unmap; rf.bin keeps its reserved length.
        std::mem::forget(record(&d.0, 10));
        let mut index = OpenOptions::new().append(true).open(d.0.join("rf-index.csv")).unwrap();
        index.write_all(b"10,1117647060,10240,10").unwrap();
        let r = Recording::open(&d.0).unwrap();
        assert!(r.torn_index_line);
        assert_reads_back(&r, 0..10);
        assert!(std::fs::metadata(d.0.join("rf.bin")).unwrap().len() > 10 * FB);
    }

    const CHILD: &str = "TANDEM_RECORDING_FSIZE_CHILD";

    #[test]
    fn a_full_disk_stops_the_recording_cleanly() {
        if let Ok(dir) = std::env::var(CHILD) {
            // The child: a file size limit of 5 frames makes posix_fallocate fail with EFBIG.
            let lim = libc::rlimit { rlim_cur: 5 * FB as libc::rlim_t, rlim_max: libc::RLIM_INFINITY };
            unsafe {
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0);
            }
            let mut rec = Recorder::create(Path::new(&dir), &small()).unwrap();
            let e = (0..100).find_map(|k| rec.write_frame(k, t_ns(k), &pose(k), &data(k)).err()).unwrap();
            assert!(matches!(e, RecordError::DiskFull { frames_written: 5, .. }), "{e}");
            rec.finish().unwrap();
            println!("child: {e}");
            return;
        }
        // The cap behaves like a full disk.
        let d = Scratch::new("cap");
        let mut rec = record(&d.0, 0).with_max_bytes(Some(5 * FB));
        for k in 0..5 {
            rec.write_frame(k, t_ns(k), &pose(k), &data(k)).unwrap();
        }
        let e = rec.write_frame(5, t_ns(5), &pose(5), &data(5)).unwrap_err();
        assert!(e.to_string().contains("record.max_gb (0.00 GB) is reached after 5 frames"), "{e}");
        assert!(matches!(rec.write_frame(6, t_ns(6), &pose(6), &data(6)), Err(RecordError::CapReached { frames_written: 5, .. })));
        assert_eq!(rec.finish().unwrap().frames, 5);
        assert_reads_back(&Recording::open(&d.0).unwrap(), 0..5);

        // The real thing, in a child process, which must report it, not die of it.
        let d = Scratch::new("efbig");
        let name = concat!(module_path!(), "::a_full_disk_stops_the_recording_cleanly");
        let name = name.split_once("::").unwrap().1;
        let out = std::process::Command::new(std::env::current_exe().unwrap()).args(["--exact", name, "--nocapture"]).env(CHILD, &d.0).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success() && stdout.contains("child: the disk holding"), "{:?}\n{stdout}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
        assert_reads_back(&Recording::open(&d.0).unwrap(), 0..5);
    }

    #[test]
    fn a_frame_dropped_from_the_recording_is_listed_in_its_place_and_not_counted_missing() {
        let d = Scratch::new("dropped");
        let mut rec = record(&d.0, 3);
        rec.write_dropped(3, t_ns(3), &pose(3)).unwrap();
        rec.write_dropped(4, t_ns(4), &pose(4)).unwrap();
        // Frame 5 was never acquired (a skipped deadline), 6 and 7 were.
        for k in [6, 7] {
            rec.write_frame(k, t_ns(k), &pose(k), &data(k)).unwrap();
        }
        assert_eq!(rec.finish().unwrap().frames, 5);
        let r = Recording::open(&d.0).unwrap();
        assert_eq!(r.frames.iter().map(|e| e.frame).collect::<Vec<_>>(), [0, 1, 2, 6, 7]);
        assert_eq!(r.dropped.iter().map(|e| (e.frame, e.t_acq_ns, e.probe_pose)).collect::<Vec<_>>(), [(3, t_ns(3), pose(3)), (4, t_ns(4), pose(4))]);
        assert_eq!(&*r.frame(3).unwrap(), &data(6)[..], "the frame after the dropped ones reads back whole");
        let j = inspect(&d.0).unwrap();
        assert_eq!((j["frames"].as_u64(), j["frames_dropped"].as_u64(), j["first_dropped"].as_u64()), (Some(5), Some(2), Some(3)));
        assert_eq!((j["frames_missing"].as_u64(), j["first_missing"].as_u64()), (Some(1), Some(5)), "only the frame never acquired is missing");
        assert_eq!(j["checksums_ok"], true);
    }

    #[test]
    fn an_export_holds_the_frames_asked_for_and_opens_as_a_recording() {
        let d = Scratch::new("export");
        record(&d.0, 20).finish().unwrap();
        let out = d.0.join("out");
        let j = export(&d.0, 3..8, &out).unwrap();
        assert_eq!(j["frames"], 5);
        let (npy, shape) = formats::read_npy_i16(&out.join("rf.npy")).unwrap();
        assert_eq!(shape, [5, 2, 4, 64]);
        assert_eq!(npy, (3..8).flat_map(data).collect::<Vec<_>>());
        let r = Recording::open(&out).unwrap();
        assert!(r.is_export);
        assert_reads_back(&r, 3..8);
        assert_eq!(inspect(&out).unwrap()["checksums_ok"], true);
        assert!(matches!(export(&d.0, 3..8, &out), Err(RecordError::Exists { .. })));
        let e = export(&d.0, 15..30, &d.0.join("out2")).unwrap_err();
        assert!(e.to_string().contains("holds frames 0..=19"), "{e}");
        assert_eq!(export(&d.0, 15..u64::MAX, &d.0.join("out3")).unwrap()["frames"], 5);

        assert_eq!(parse_frame_range("3..8"), Ok(3..8));
        assert_eq!(parse_frame_range(" 3.. "), Ok(3..u64::MAX));
        assert_eq!(parse_frame_range("..8"), Ok(0..8));
        assert_eq!(parse_frame_range("7"), Ok(7..8));
        assert_eq!(parse_frame_range("2..=4"), Ok(2..5));
        for bad in ["8..3", "5..5", "x..4", "", "1..2..3", "-1"] {
            assert!(parse_frame_range(bad).unwrap_err().contains("expected A..B"), "{bad}");
        }
    }

    #[test]
    fn the_checksum_is_zlibs() {
        assert_eq!(crc32fast::hash(b"123456789"), 0xcbf43926, "zlib's check value");
    }

    #[test]
    fn wrong_sizes_and_missing_files_say_what_is_wrong() {
        let d = Scratch::new("errors");
        let e = Recording::open(&d.0).unwrap_err().to_string();
        assert!(e.contains("rf-index.csv is missing") && e.contains("export"), "{e}");
        let mut rec = record(&d.0, 1);
        let e = rec.write_frame(1, 0, &pose(1), &[0; 100]).unwrap_err().to_string();
        assert!(e.contains("100 samples") && e.contains("hold 512"), "{e}");
        rec.finish().unwrap();
        assert!(matches!(Recorder::create(&d.0, &small()), Err(RecordError::Exists { .. })));
        std::fs::remove_file(d.0.join("sequence.json")).unwrap();
        assert!(Recording::open(&d.0).unwrap_err().to_string().contains("sequence.json is missing"));
    }
}
