//! `acquire`: the simulated scanner as its own process.
//!
//! Frames are acquired at absolute deadlines `t0 + k / rate` and never wait
//! for anyone. Each frame is synthesised for the probe pose at its
//! acquisition time (the arm's telemetry, extrapolated over the few
//! milliseconds the synthesis runs ahead) straight into a loaned
//! shared-memory sample, and published `scanner.transfer_ms` after its
//! acquisition, as a real scanner's link would deliver it. A frame the
//! simulation delivers late keeps its acquisition time and is counted late;
//! one it could not deliver within the scanner's buffer (`buffer_frames`
//! intervals) is lost and counted as a skipped deadline.

mod replay;

use acquire::Scanner;
use acquire::arm::ArmHistory;
use acquire::recording::{Behind, BehindEdge, Submitted};
use acquire::schedule::{Deadlines, Lead};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::ipc;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use wire::clock::{now_ns, sleep_until_ns};
use wire::config::WhenFull;
use wire::events::{EventLog, Level};
use wire::records::RecordFile;
use wire::run::{RunContext, main_with};
use wire::stats::percentile;
use wire::{Pose, RfHeader, RobotTelemetry, WorldMm, iox, services};

#[derive(clap::Parser)]
#[command(
    name = "acquire",
    about = "The simulated scanner, and its recordings and frames on files",
    after_help = "As a pipeline stage, the supervisor starts it as `acquire --run-dir DIR` (DIR holds pipeline.toml)."
)]
struct Cli {
    #[command(subcommand)]
    tool: Tool,
}

#[derive(clap::Subcommand)]
enum Tool {
    /// One simulated RF frame to files, no pipeline running.
    ///
    /// Synthesises one frame of the pipeline's phantom (built-in defaults
    /// without --pipeline) and writes it as int16 NumPy, shape (events,
    /// channels, samples), with its sequence descriptor as JSON: channel data
    /// for `beamform volume`, NumPy or any other beamformer. Prints the files,
    /// the shape and the landmark's position in the probe frame as JSON.
    Frame(FrameArgs),
    /// What a recording holds (frames, bytes, checksums, sequence), as JSON.
    Inspect {
        /// The run folder.
        #[arg(value_name = "RUN_DIR")]
        dir: PathBuf,
    },
    /// A recording's frames as NumPy channel data, to a folder.
    ///
    /// Writes rf.npy (frames, events, channels, samples), sequence.json and
    /// frames.csv to --out; prints the export's report as JSON.
    Export {
        /// The run folder.
        #[arg(value_name = "RUN_DIR")]
        dir: PathBuf,
        /// The frames: A..B (B exclusive), A..=B, A.., ..B or N; default every frame.
        #[arg(long, value_name = "A..B", value_parser = acquire::recording::parse_frame_range)]
        frames: Option<std::ops::Range<u64>>,
        /// The folder to write.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// The recorded run again: its pipeline, the scanner publishing the recording.
    ///
    /// Runs `supervisor start` on the recording's own pipeline file (or
    /// --pipeline) with the scanner replaced by the recording. --rate and
    /// --pipeline come before any pass-through option: everything from the
    /// first other argument on goes to `supervisor start` as it is.
    Replay {
        /// The run folder or export folder to replay.
        #[arg(value_name = "RUN_DIR|EXPORT_DIR")]
        dir: String,
        /// Frames per second to replay at (default: the recording's rate).
        #[arg(long, value_name = "HZ", value_parser = frames_per_second, allow_hyphen_values = true)]
        rate: Option<f64>,
        /// The pipeline to run the recording through (default: the run folder's pipeline.toml).
        #[arg(long, value_name = "FILE")]
        pipeline: Option<String>,
        /// `supervisor start` options, passed through (after --rate and --pipeline).
        #[arg(value_name = "SUPERVISOR_START_OPTIONS", trailing_var_arg = true, allow_hyphen_values = true)]
        rest: Vec<String>,
    },
}

/// `acquire frame`: where the probe is, when, and the files to write.
#[derive(clap::Args)]
struct FrameArgs {
    /// The pipeline whose scanner and phantom to simulate (default: the built-in defaults).
    #[arg(long, value_name = "FILE")]
    pipeline: Option<String>,
    /// The probe's position, mm, world frame.
    #[arg(long, value_name = "X,Y,Z", value_parser = probe_offset_mm, allow_hyphen_values = true, default_value = "0,0,0")]
    probe_offset_mm: [f64; 3],
    /// The acquisition time, s (the phantom's motion at that time).
    #[arg(long, value_name = "T", value_parser = seconds, allow_hyphen_values = true, default_value_t = 0.0)]
    t_s: f64,
    /// The RF frame to write (int16 NumPy).
    #[arg(long, value_name = "RF.npy")]
    out: PathBuf,
    /// The sequence descriptor to write (JSON).
    #[arg(long, value_name = "SEQUENCE.json")]
    sequence_out: PathBuf,
}

/// `--probe-offset-mm`: three numbers, x,y,z.
fn probe_offset_mm(v: &str) -> Result<[f64; 3], String> {
    let bad = || format!("{v:?}: three numbers, x,y,z");
    let parts: Vec<f64> = v.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    <[f64; 3]>::try_from(parts).map_err(|_| bad())
}

/// `--t-s`: a number of seconds.
fn seconds(v: &str) -> Result<f64, String> {
    v.parse().map_err(|_| "a number of seconds".to_string())
}

/// `--rate`: frames per second.
fn frames_per_second(v: &str) -> Result<f64, String> {
    v.parse().map_err(|_| "frames per second".to_string())
}

fn main() {
    wire::run::tools(|cli: Cli| match cli.tool {
        Tool::Frame(args) => frame_to_files(args),
        Tool::Inspect { dir } => inspect(&dir),
        Tool::Export { dir, frames, out } => export(&dir, frames.unwrap_or(0..u64::MAX), &out),
        Tool::Replay { dir, rate, pipeline, rest } => replay_run(dir, rate, pipeline, rest),
    });
    main_with("acquire", run)
}

fn inspect(dir: &Path) -> Result<(), Box<dyn std::error::Error>> {
    println!("{}", serde_json::to_string_pretty(&acquire::recording::inspect(dir)?)?);
    Ok(())
}

fn export(dir: &Path, frames: std::ops::Range<u64>, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let report = acquire::recording::export(dir, frames, out)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// Runs the recorded pipeline again (its own resolved pipeline file) with
/// the scanner replaced by the recording: `supervisor start` does the rest.
fn replay_run(dir: String, rate: Option<f64>, pipeline: Option<String>, rest: Vec<String>) -> Result<(), Box<dyn std::error::Error>> {
    // Readable before anything starts.
    let recording = acquire::recording::Recording::open(Path::new(&dir))?;
    let pipeline = pipeline.unwrap_or_else(|| Path::new(&dir).join(wire::run::PIPELINE_FILE).display().to_string());
    if !Path::new(&pipeline).exists() {
        return Err(format!("{pipeline} does not exist: name the pipeline to run the recording through with --pipeline FILE").into());
    }
    let supervisor = std::env::current_exe()?.with_file_name("supervisor");
    let mut cmd = std::process::Command::new(if supervisor.exists() { supervisor.into_os_string() } else { "supervisor".into() });
    cmd.arg("start").arg(&pipeline).arg("--set").arg(format!("replay.from={dir}"));
    if let Some(r) = rate {
        cmd.arg("--set").arg(format!("replay.rate_hz={r}"));
    }
    cmd.args(["--set", "run.iox_prefix=", "--set", "run.iox_root="]).args(rest);
    eprintln!("replaying {} frames of {dir} through {pipeline}", recording.len());
    let status = cmd.status()?;
    std::process::exit(status.code().unwrap_or(1));
}

/// Synthesises one RF frame of the pipeline's phantom (built-in defaults
/// without `--pipeline`) and writes it as int16 `.npy`, shape (events,
/// channels, samples), with its sequence descriptor as JSON: channel data
/// for `beamform volume`, NumPy or any other beamformer.
fn frame_to_files(args: FrameArgs) -> Result<(), Box<dyn std::error::Error>> {
    let FrameArgs { pipeline, probe_offset_mm: offset, t_s, out, sequence_out: seq_out } = args;
    let cfg = match &pipeline {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{p}: {e}"))?;
            let cfg = wire::config::Pipeline::from_toml(&text).map_err(|e| format!("{p}: {e}"))?;
            cfg.validate().map_err(|errs| format!("{p}: {}", errs.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ")))?;
            cfg
        }
        None => wire::config::Pipeline::default(),
    };
    let mut scanner = Scanner::plan(&cfg)?;
    let mut rf = vec![0i16; scanner.frame_len()];
    let probe = Pose { position: wire::WorldMm(offset), rotation_deg: cfg.robot.start_rotation_deg };
    let truth = scanner.acquire(0, t_s, &probe, WorldMm::ZERO, &mut rf)?;
    let seq = &scanner.sequence;
    let shape = [seq.events.len(), seq.n_channels as usize, seq.n_samples as usize];
    formats::write_npy_i16(&out, &rf, &shape)?;
    std::fs::write(&seq_out, serde_json::to_string_pretty(seq)?)?;
    println!(
        "{}",
        serde_json::json!({"rf": out.display().to_string(), "shape": shape, "sequence": seq_out.display().to_string(), "landmark_probe_mm": truth.target_probe.0})
    );
    Ok(())
}

/// `acquire-frames.csv`: per frame, its times and the simulator's truth.
pub const FRAMES_HEADER: &str =
    "frame,t_acq_ns,t_s,stage_x,stage_y,stage_z,probe_x,probe_y,probe_z,target_x,target_y,target_z,stage_moving,stage_cruise_mm_s,synth_ms,late_ms";

/// One line of `acquire-frames.csv` (see [`FRAMES_HEADER`]).
pub struct FrameLine {
    pub frame: u64,
    pub t_acq_ns: u64,
    pub t_s: f64,
    pub pose: Pose,
    pub truth: wire::SimTruth,
    pub stage_cruise_mm_s: f64,
    pub synth_ms: f64,
    pub late_ms: f64,
}

impl FrameLine {
    pub fn write_to(&self, csv: &mut RecordFile) {
        let (s, p, g) = (self.truth.stage_mm.0, self.pose.position.0, self.truth.target_probe.0);
        let _ = writeln!(
            csv,
            "{},{},{:.6},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{},{:.3},{:.3}",
            self.frame,
            self.t_acq_ns,
            self.t_s,
            s[0],
            s[1],
            s[2],
            p[0],
            p[1],
            p[2],
            g[0],
            g[1],
            g[2],
            self.truth.stage_moving,
            self.stage_cruise_mm_s,
            self.synth_ms,
            self.late_ms
        );
        csv.send();
    }
}

/// What the scanner publishes on: the RF frames, their wake-up event, and
/// the sequence descriptor (sent once, kept in history for late stages).
pub struct ScannerPorts {
    pub rf: iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, [i16], wire::RfHeader>,
    pub notify: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
    pub sequence: iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, [u8], ()>,
}

impl ScannerPorts {
    pub fn open(node: &iox::Node, seq: &wire::sequence::SequenceDescriptor) -> Result<ScannerPorts, Box<dyn std::error::Error + Send + Sync>> {
        let rf = iox::rf_service(node)?
            .publisher_builder()
            .initial_max_slice_len(seq.frame_len())
            .allocation_strategy(iceoryx2::prelude::AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()?;
        let notify = iox::wakeup(node, services::RF)?.notifier_builder().create()?;
        let bytes = seq.to_bytes();
        let sequence = iox::sequence_service(node)?.publisher_builder().initial_max_slice_len(bytes.len()).create()?;
        sequence.loan_slice_uninit(bytes.len())?.write_from_slice(&bytes).send()?;
        Ok(ScannerPorts { rf, notify, sequence })
    }
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config;
    if !cfg.replay.from.is_empty() {
        return replay::run(&ctx);
    }
    // The synthesis's workers, named for the CPU account (report.json cpu).
    let _ = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("synth-{i}")).build_global();
    let scanner = Scanner::plan(cfg)?;
    std::fs::write(ctx.path("sequence.json"), serde_json::to_string_pretty(&scanner.sequence)?)?;
    let recording = Recording::start(&ctx, &scanner)?;
    let node = ctx.transport.node("acquire")?;
    let ports = ScannerPorts::open(&node, &scanner.sequence)?;
    let telemetry = iox::telemetry_service(&node)?.subscriber_builder().create()?;
    let arm = first_telemetry(&ctx, &node, &telemetry)?;
    let csv = ctx.append_csv("acquire-frames.csv", FRAMES_HEADER)?;
    ctx.ready()?;

    let mut acquisition = Acquisition::start(&ctx, scanner, recording, arm, csv)?;
    for k in 0..cfg.frames() {
        if iox::asked_to_stop(&node) {
            acquisition.stopped = true;
            break;
        }
        if acquisition.handle_frame(&ctx, k, &ports, &telemetry)? == Step::EndRun {
            break;
        }
    }
    acquisition.finish(&ctx)
}

/// The probe is wherever the arm is: waits for its first telemetry.
fn first_telemetry(ctx: &RunContext, node: &iox::Node, telemetry: &Subscriber<ipc::Service, RobotTelemetry, ()>) -> Result<ArmHistory, StageError> {
    let mut arm = ArmHistory::new();
    let give_up = now_ns() + (ctx.config.run.startup_timeout_s * 1e9) as u64;
    while !arm.has_reported() {
        while let Some(s) = telemetry.receive()? {
            arm.absorb(*s.payload());
        }
        if now_ns() > give_up {
            return Err("no arm telemetry: is robot-sim running?".into());
        }
        if iox::asked_to_stop(node) {
            return Err("asked to stop before the arm's first telemetry".into());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(arm)
}

type StageError = Box<dyn std::error::Error + Send + Sync>;

/// What the acquisition does after a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    Next,
    /// The recording stopped and `record.when_full = "end-run"`.
    EndRun,
}

/// The recording beside the acquisition: the frames' writer, the bubbles'
/// truth, and where and why it stopped.
struct Recording {
    writer: Option<acquire::recording::Background>,
    bubble_truth: Option<RecordFile>,
    /// Where and why the recording stopped (a full disk, record.max_gb).
    stopped: Option<acquire::recording::Stopped>,
    behind: Behind,
    /// Time to hand each frame to the writer, ms.
    queue_ms: Vec<f64>,
}

impl Recording {
    /// Every frame goes to disk as it is acquired; a recording is never
    /// overwritten, so a second acquire in the same folder is refused here.
    fn start(ctx: &RunContext, scanner: &Scanner) -> Result<Recording, StageError> {
        let cfg = &ctx.config;
        let writer = if cfg.record.enabled {
            let max = (cfg.record.max_gb > 0.0).then_some((cfg.record.max_gb * 1e9) as u64);
            // Frames wait for the disk in these buffers, off the
            // acquisition's deadline (about half a second of frames).
            let buffers = ((0.5 * cfg.sequence.volume_rate_hz) as usize).clamp(4, 64);
            let recorder = acquire::recording::Recorder::create(&ctx.run_dir, &scanner.sequence)?.with_max_bytes(max);
            Some(acquire::recording::Background::start(recorder, buffers))
        } else {
            None
        };
        let bubble_truth = match cfg.record.enabled && scanner.phantom.bubble_count() > 0 {
            true => Some(ctx.append_csv("truth-bubbles.csv", "frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm,x_phantom_mm,y_phantom_mm,z_phantom_mm")?),
            false => None,
        };
        // A run of dropped frames ends after two seconds without one.
        let behind = Behind::new((2.0 * cfg.sequence.volume_rate_hz) as u64);
        Ok(Recording { writer, bubble_truth, stopped: None, behind, queue_ms: Vec::new() })
    }

    /// Hands frame `k` to the writer, while the recording goes on; says so
    /// once when the disk falls behind and when it catches up, and when the
    /// recording stops. `Some`: why the run ends (record.when_full).
    fn submit(&mut self, ctx: &RunContext, events: &mut EventLog, k: u64, t_acq: u64, pose: &Pose, payload: &[i16]) -> Option<String> {
        let writer = self.writer.as_mut().filter(|_| self.stopped.is_none())?;
        let t_record = now_ns();
        let queued = writer.submit(k, t_acq, pose, payload);
        self.queue_ms.push((now_ns() - t_record) as f64 * 1e-6);
        let stop = match queued {
            Ok(submitted) => {
                self.note_behind(ctx, events, k, submitted);
                return None;
            }
            Err(stop) => stop,
        };
        // A full disk is a recording event, not a run failure: what is
        // recorded stays intact; record.when_full says the rest.
        let when_full = ctx.config.record.when_full;
        let (action, then) = match when_full {
            WhenFull::KeepTracking => ("keep tracking, unrecorded", "acquisition and tracking go on unrecorded"),
            WhenFull::EndRun => ("end the run", "the run ends (record.when_full = end-run)"),
        };
        let outcome = format!("{}; frames from {} on are not recorded: {then}", stop.why, stop.frame);
        ctx.log(format!("recording stopped: {outcome}"));
        events.record(Level::Stage, "recording-stopped", action, outcome.clone(), Some(stop.frame));
        self.stopped = Some(stop);
        drop(self.bubble_truth.take());
        (when_full == WhenFull::EndRun).then(|| format!("the recording stopped and record.when_full = end-run: {outcome}"))
    }

    fn note_behind(&mut self, ctx: &RunContext, events: &mut EventLog, k: u64, submitted: Submitted) {
        let (action, outcome) = match self.behind.note(k, submitted) {
            None => return,
            Some(BehindEdge::Began(k)) => (
                "drop frames from the recording only",
                format!(
                    "the disk is behind the data rate (every buffer waits for it): frame {k} and those after it until it catches up are dropped from the recording only, and listed in rf-index.csv"
                ),
            ),
            Some(BehindEdge::CaughtUp(run)) => (
                "record every frame",
                format!(
                    "the disk caught up: {} frames of {}..={} were dropped from the recording; recording every frame again",
                    run.dropped, run.since, run.last
                ),
            ),
        };
        ctx.log(&outcome);
        events.record(Level::Stage, "recording-behind", action, outcome, Some(k));
    }

    /// The bubbles' truth of frame `k` goes with the recording (it stops
    /// when the recording is found stopped: a few frames queued for the
    /// disk then have truth and no bytes).
    fn bubbles(&mut self, scanner: &Scanner, k: u64, t_s: f64, pose: &Pose) {
        let Some(w) = self.bubble_truth.as_mut() else { return };
        for b in scanner.bubbles() {
            let q = scanner.phantom_to_probe(b.position_mm, t_s, pose).0;
            let p = b.position_mm;
            let _ = writeln!(w, "{k},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}", b.id, q[0], q[1], q[2], p[0], p[1], p[2]);
        }
        w.send();
    }

    /// Everything queued on the disk; the recording's part of the summary.
    /// `write_for`: how long the writer may go on writing what is queued.
    fn finish(mut self, events: &mut EventLog, when_full: WhenFull, write_for: Duration) -> Result<serde_json::Value, StageError> {
        if let Some(run) = self.behind.still_behind() {
            events.record(
                Level::Stage,
                "recording-behind",
                "none",
                format!(
                    "the disk was still behind when the acquisition ended: {} frames of {}..={} were dropped from the recording",
                    run.dropped, run.since, run.last
                ),
                Some(run.last),
            );
        }
        drop(self.bubble_truth.take());
        let Some(writer) = self.writer.take() else { return Ok(serde_json::Value::Null) };
        let late_stop = writer.stopped();
        let dropped_before = writer.dropped;
        // The writer still has up to half a second of frames to put on the
        // disk, longer when it is busy: that is work going on, not a stalled
        // loop, and the supervisor is told so.
        let writing = AtomicBool::new(true);
        let done = std::thread::scope(|scope| {
            scope.spawn(|| {
                while writing.load(Ordering::Relaxed) {
                    wire::run::progressed();
                    std::thread::sleep(Duration::from_millis(50));
                }
            });
            let done = writer.finish(write_for);
            writing.store(false, Ordering::Relaxed);
            done
        })?;
        let (done, dropped_at_end) = done;
        if dropped_at_end > 0 {
            events.record(
                Level::Stage,
                "recording-behind",
                "none",
                format!(
                    "the disk was too slow to take the last {dropped_at_end} queued frames before the stage had to stop: they are listed as dropped from the recording"
                ),
                None,
            );
        }
        let dropped = dropped_before + dropped_at_end;
        let stopped = self.stopped.or(late_stop);
        Ok(serde_json::json!({
            "frames": done.frames,
            "bytes": done.bytes,
            "stopped": stopped.as_ref().map(|s| s.why.clone()),
            "stopped_at_frame": stopped.as_ref().map(|s| s.frame),
            "when_full": when_full,
            "frames_dropped_slow_disk": dropped,
            "queue_ms": p50_p99_max(&mut self.queue_ms),
        }))
    }
}

fn p50_p99_max(v: &mut [f64]) -> serde_json::Value {
    serde_json::json!({ "p50": percentile(v, 0.5), "p99": percentile(v, 0.99), "max": percentile(v, 1.0) })
}

/// The acquisition under way: the scanner, its deadlines, the arm it reads
/// the probe pose from, the recording, and what it counted.
struct Acquisition {
    scanner: Scanner,
    recording: Recording,
    arm: ArmHistory,
    csv: RecordFile,
    events: EventLog,
    deadlines: Deadlines,
    /// Synthesis (and the copy for the recording) starts ahead of the
    /// publish time by the longest it took lately: the frame then waits,
    /// ready, for its time.
    lead: Lead,
    t0_ns: u64,
    volume_rate_hz: f64,
    /// With run.time_scale k the arm moves k times as far per world second.
    time_scale: f64,
    acquired: u64,
    skipped: u64,
    late: u64,
    stopped: bool,
    ended_early: Option<String>,
    synth_ms: Vec<f64>,
    extrapolation_mm: Vec<f64>,
}

impl Acquisition {
    /// Sets the deadlines after a short lead-in: the beamformer plans its
    /// first volume from the descriptor meanwhile, and the scanner times a
    /// synthesis (the second of two: the first warms its buffers), where
    /// its lead begins.
    fn start(ctx: &RunContext, mut scanner: Scanner, recording: Recording, arm: ArmHistory, csv: RecordFile) -> Result<Acquisition, StageError> {
        let cfg = &ctx.config;
        let t0_ns = now_ns() + 300_000_000;
        let deadlines = Deadlines::new(t0_ns, cfg.sequence.volume_rate_hz, cfg.run.time_scale, cfg.scanner.transfer_ms, cfg.scanner.buffer_frames);
        let (pose, velocity) = arm.pose_at(now_ns()).expect("telemetry arrived before the loop");
        let mut scratch = vec![0i16; scanner.frame_len()];
        let mut timed_ns = 0;
        for _ in 0..2 {
            let start = now_ns();
            scanner.acquire(0, 0.0, &pose, velocity * cfg.run.time_scale, &mut scratch)?;
            timed_ns = now_ns() - start;
        }
        let frames = cfg.frames();
        ctx.log(format!(
            "{frames} frames at {} Hz, {:.1} MB each{}",
            cfg.sequence.volume_rate_hz,
            scanner.frame_len() as f64 * 2e-6,
            if cfg.run.time_scale != 1.0 { format!(", the world {} times slower than the wall clock", cfg.run.time_scale) } else { String::new() }
        ));
        Ok(Acquisition {
            scanner,
            recording,
            arm,
            csv,
            // Opened once: its writer thread, not this loop, waits for the disk.
            events: ctx.events()?,
            lead: Lead::new(timed_ns as f64, deadlines.period_ns()),
            deadlines,
            t0_ns,
            volume_rate_hz: cfg.sequence.volume_rate_hz,
            time_scale: cfg.run.time_scale,
            acquired: 0,
            skipped: 0,
            late: 0,
            stopped: false,
            ended_early: None,
            synth_ms: Vec::with_capacity(frames as usize),
            extrapolation_mm: Vec::with_capacity(frames as usize),
        })
    }

    /// Frame `k`: synthesised for the probe pose at its acquisition time
    /// straight into a loaned sample, recorded, published at its deadline,
    /// logged. A frame the scanner's buffer would have lost is skipped.
    fn handle_frame(
        &mut self,
        ctx: &RunContext,
        k: u64,
        ports: &ScannerPorts,
        telemetry: &Subscriber<ipc::Service, RobotTelemetry, ()>,
    ) -> Result<Step, StageError> {
        let (t_acq, t_publish) = (self.deadlines.acquired_at(k), self.deadlines.published_at(k));
        sleep_until_ns(t_publish.saturating_sub(self.lead.lead_ns()));
        if self.deadlines.lost(k, now_ns()) {
            self.skipped += 1;
            return Ok(Step::Next);
        }
        while let Some(s) = telemetry.receive()? {
            self.arm.absorb(*s.payload());
        }
        let (pose, probe_velocity) = self.arm.pose_at(t_acq).expect("telemetry arrived before the loop");
        let start = now_ns();
        let frame_len = self.scanner.frame_len();
        let mut sample = ports.rf.loan_slice_uninit(frame_len)?;
        // SAFETY: i16 has no invalid bit patterns and synthesis writes every sample.
        let payload = unsafe { sample.payload_mut().assume_init_mut() };
        let t_s = k as f64 / self.volume_rate_hz;
        // The arm moves in wall time: per world second, time_scale times as far.
        let truth = self.scanner.acquire(k, t_s, &pose, probe_velocity * self.time_scale, payload)?;
        let synth_ns = now_ns() - start;
        if let Some(why) = self.recording.submit(ctx, &mut self.events, k, t_acq, &pose, payload) {
            self.ended_early = Some(why);
            self.stopped = true;
            return Ok(Step::EndRun);
        }
        self.lead.took((now_ns() - start) as f64);
        self.recording.bubbles(&self.scanner, k, t_s, &pose);
        let sequence = &self.scanner.sequence;
        *sample.user_header_mut() = RfHeader {
            frame: k,
            t_acq_ns: t_acq,
            t_published_ns: 0,
            sequence_id: sequence.id,
            n_events: sequence.events.len() as u32,
            n_channels: sequence.n_channels,
            n_samples: sequence.n_samples,
            skipped_deadlines: self.skipped as u32,
            probe_pose: pose,
            truth,
        };
        sleep_until_ns(t_publish);
        sample.user_header_mut().t_published_ns = now_ns();
        // SAFETY: every sample was written by the synthesis above.
        let sample = unsafe { sample.assume_init() };
        sample.send()?;
        ports.notify.notify()?;
        // A stage that starts late (a restarted or swapped beamformer) gets
        // the descriptor from history once the publisher sees it.
        ports.sequence.update_connections()?;
        self.acquired += 1;
        let published = now_ns();
        if self.deadlines.late(k, published) {
            self.late += 1;
        }
        self.synth_ms.push(synth_ns as f64 * 1e-6);

        // How far the extrapolated pose was from where the arm really was.
        while let Some(s) = telemetry.receive()? {
            self.arm.absorb(*s.payload());
        }
        if let Some(m) = self.arm.measured_at(t_acq) {
            self.extrapolation_mm.push((m.position - pose.position).norm());
        }
        FrameLine {
            frame: k,
            t_acq_ns: t_acq,
            t_s,
            pose,
            truth,
            stage_cruise_mm_s: self.scanner.stage.cruise_mm_s(t_s).unwrap_or(0.0),
            synth_ms: synth_ns as f64 * 1e-6,
            late_ms: published.saturating_sub(t_publish) as f64 * 1e-6,
        }
        .write_to(&mut self.csv);
        wire::run::progressed();
        Ok(Step::Next)
    }

    /// Everything queued is written before the summary says the run is
    /// done; the stages after this one get nothing more meanwhile.
    fn finish(self, ctx: &RunContext) -> wire::run::StageResult {
        let cfg = &ctx.config;
        wire::run::finishing();
        let Acquisition {
            scanner, recording, csv, mut events, t0_ns, acquired, skipped, late, stopped, ended_early, mut synth_ms, mut extrapolation_mm, ..
        } = self;
        drop(csv);
        // Half the time the supervisor gives a stage to stop: the rest is
        // for the recording's end and the stage's report.
        let write_for = Duration::from_secs_f64(0.5 * cfg.run.stop_timeout_s);
        let recording = recording.finish(&mut events, cfg.record.when_full, write_for)?;
        let summary = serde_json::json!({
            "frames_planned": cfg.frames(),
            "frames_acquired": acquired,
            "frames_skipped": skipped,
            "frames_late": late,
            "stopped_early": stopped,
            "t0_ns": t0_ns,
            "volume_rate_hz": cfg.sequence.volume_rate_hz,
            "rf_bytes_per_frame": scanner.frame_len() * 2,
            "synth_ms": p50_p99_max(&mut synth_ms),
            "pose_extrapolation_mm": { "p50": percentile(&mut extrapolation_mm, 0.5), "max": percentile(&mut extrapolation_mm, 1.0) },
            "scatterers": scanner.phantom.len(),
            "bubbles": scanner.phantom.bubble_count(),
            "recording": recording,
            "ended_early": ended_early,
            "records_lines_lost": wire::records::lost_by_file().into_iter().collect::<std::collections::BTreeMap<_, _>>(),
            "probe_start_world_mm": WorldMm(cfg.robot.start_position_mm).0,
        });
        std::fs::write(ctx.path("acquire-summary.json"), serde_json::to_string_pretty(&summary)?)?;
        ctx.log(format!("{acquired} frames acquired, {skipped} deadlines skipped, {late} late"));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{Cli, Tool};
    use clap::Parser;

    #[test]
    fn the_tools_command_line_is_well_formed() {
        <Cli as clap::CommandFactory>::command().debug_assert();
    }

    #[test]
    fn frame_takes_negative_offsets_and_defaults() {
        let cli = Cli::try_parse_from(["acquire", "frame", "--probe-offset-mm", "-0.4,0,0.2", "--out", "rf.npy", "--sequence-out", "s.json"]).unwrap();
        let Tool::Frame(a) = cli.tool else { panic!("not frame") };
        assert_eq!((a.probe_offset_mm, a.t_s, a.pipeline), ([-0.4, 0.0, 0.2], 0.0, None));
        let Tool::Frame(a) = Cli::try_parse_from(["acquire", "frame", "--out", "rf.npy", "--sequence-out", "s.json"]).unwrap().tool else {
            panic!("not frame")
        };
        assert_eq!(a.probe_offset_mm, [0.0; 3]);
        assert!(Cli::try_parse_from(["acquire", "frame", "--probe-offset-mm", "1,2", "--out", "rf.npy", "--sequence-out", "s.json"]).is_err());
        assert!(Cli::try_parse_from(["acquire", "frame", "--out", "rf.npy"]).is_err());
    }

    #[test]
    fn replay_passes_the_rest_through_to_the_supervisor() {
        let cli =
            Cli::try_parse_from(["acquire", "replay", "runs/x", "--rate", "20", "--pipeline", "p.toml", "--set", "run.duration_s=4", "--no-summary"]).unwrap();
        let Tool::Replay { dir, rate, pipeline, rest } = cli.tool else { panic!("not replay") };
        assert_eq!((dir.as_str(), rate, pipeline.as_deref()), ("runs/x", Some(20.0), Some("p.toml")));
        assert_eq!(rest, ["--set", "run.duration_s=4", "--no-summary"]);
        let Tool::Replay { rate, rest, .. } = Cli::try_parse_from(["acquire", "replay", "runs/x"]).unwrap().tool else { panic!("not replay") };
        assert_eq!((rate, rest.len()), (None, 0));
    }

    #[test]
    fn export_frames_parse_as_ranges() {
        let Tool::Export { frames, .. } = Cli::try_parse_from(["acquire", "export", "runs/x", "--frames", "10..20", "--out", "x"]).unwrap().tool else {
            panic!("not export")
        };
        assert_eq!(frames, Some(10..20));
        assert!(Cli::try_parse_from(["acquire", "export", "runs/x", "--frames", "a..b", "--out", "x"]).is_err());
    }
}
