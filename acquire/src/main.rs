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
use iceoryx2::port::update_connections::UpdateConnections;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;
use wire::clock::{now_ns, sleep_until_ns};
use wire::config::WhenFull;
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

/// Telemetry older than this is from an arm that no longer reports (the
/// servo publishes every millisecond).
const TELEMETRY_STALE_NS: u64 = 20_000_000;

/// Arm states seen on the telemetry stream, the last two seconds of them:
/// a frame the simulation delivers late is still acquired with the pose the
/// arm really had at its acquisition time.
struct ArmState {
    latest: Option<RobotTelemetry>,
    recent: std::collections::VecDeque<RobotTelemetry>,
}

/// Telemetry samples kept (the servo publishes every millisecond).
const HISTORY: usize = 2048;

impl ArmState {
    fn absorb(&mut self, t: RobotTelemetry) {
        self.latest = Some(t);
        if self.recent.len() == HISTORY {
            self.recent.pop_front();
        }
        self.recent.push_back(t);
    }

    /// The probe pose and velocity at `t_ns`: from the sample nearest to it
    /// when the history holds one within 2 ms, else extrapolated at constant
    /// velocity from the newest. Telemetry that has stopped (the controller
    /// lost its power or ended) leaves the probe where it last was, on the
    /// arm's brakes, rather than extrapolated away.
    fn pose_at(&self, t_ns: u64) -> Option<(Pose, WorldMm)> {
        if let Some(s) = self.nearest(t_ns) {
            return Some((extrapolate(s, t_ns), s.velocity_mm_s));
        }
        let s = self.latest?;
        if t_ns.saturating_sub(s.t_ns) > TELEMETRY_STALE_NS {
            return Some((s.actual, WorldMm::ZERO));
        }
        Some((extrapolate(&s, t_ns), s.velocity_mm_s))
    }

    fn nearest(&self, t_ns: u64) -> Option<&RobotTelemetry> {
        // Sorted by time: the first sample at or after t_ns, or the one before it.
        let i = self.recent.partition_point(|s| s.t_ns < t_ns);
        let candidates = [i.checked_sub(1), Some(i)];
        let s = candidates.into_iter().flatten().filter_map(|k| self.recent.get(k)).min_by_key(|s| s.t_ns.abs_diff(t_ns))?;
        (s.t_ns.abs_diff(t_ns) <= 2_000_000).then_some(s)
    }

    /// The pose at `t_ns` from the sample nearest to it, once it exists.
    fn measured_at(&self, t_ns: u64) -> Option<Pose> {
        self.nearest(t_ns).map(|s| extrapolate(s, t_ns))
    }
}

fn extrapolate(s: &RobotTelemetry, t_ns: u64) -> Pose {
    let dt = wire::clock::seconds_between(s.t_ns, t_ns);
    Pose { position: s.actual.position + s.velocity_mm_s * dt, rotation_deg: s.actual.rotation_deg }
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config;
    if !cfg.replay.from.is_empty() {
        return replay::run(&ctx);
    }
    // The synthesis's workers, named for the CPU account (report.json cpu).
    let _ = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("synth-{i}")).build_global();
    let mut scanner = Scanner::plan(cfg)?;
    let frame_len = scanner.frame_len();
    std::fs::write(ctx.path("sequence.json"), serde_json::to_string_pretty(&scanner.sequence)?)?;
    // Every frame goes to disk as it is acquired; a recording is never
    // overwritten, so a second acquire in the same folder is refused here.
    let mut recorder = if cfg.record.enabled {
        let max = (cfg.record.max_gb > 0.0).then_some((cfg.record.max_gb * 1e9) as u64);
        // Frames wait for the disk in these buffers, off the acquisition's
        // deadline (about half a second of frames).
        let buffers = ((0.5 * cfg.sequence.volume_rate_hz) as usize).clamp(4, 64);
        let recorder = acquire::recording::Recorder::create(&ctx.run_dir, &scanner.sequence)?.with_max_bytes(max);
        Some(acquire::recording::Background::start(recorder, buffers))
    } else {
        None
    };
    let mut bubble_truth = match cfg.record.enabled && scanner.phantom.bubble_count() > 0 {
        true => Some(ctx.append_csv("truth-bubbles.csv", "frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm,x_phantom_mm,y_phantom_mm,z_phantom_mm")?),
        false => None,
    };
    // Where and why the recording stopped (a full disk, record.max_gb).
    let mut record_stop: Option<acquire::recording::Stopped> = None;
    let mut ended_early: Option<String> = None;
    // Since which frame, how many and the last, the recording has been
    // dropping frames because the disk is behind: one event when it begins,
    // one when none was dropped for two seconds.
    let mut behind: Option<(u64, u64, u64)> = None;
    let caught_up_after = (2.0 * cfg.sequence.volume_rate_hz) as u64;
    let mut record_ms = Vec::new();
    // Opened once: its writer thread, not this loop, waits for the disk.
    let mut events = ctx.events()?;

    let node = ctx.transport.node("acquire")?;
    let ScannerPorts { rf, notify, sequence } = ScannerPorts::open(&node, &scanner.sequence)?;
    let telemetry = iox::telemetry_service(&node)?.subscriber_builder().create()?;

    // The probe is wherever the arm is: wait for its first telemetry.
    let mut arm = ArmState { latest: None, recent: std::collections::VecDeque::with_capacity(HISTORY) };
    let give_up = now_ns() + (cfg.run.startup_timeout_s * 1e9) as u64;
    while arm.latest.is_none() {
        while let Some(s) = telemetry.receive()? {
            arm.absorb(*s.payload());
        }
        if now_ns() > give_up {
            return Err("no arm telemetry: is robot-sim running?".into());
        }
        if iox::asked_to_stop(&node) {
            return Err("asked to stop before the arm's first telemetry".into());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut csv = ctx.append_csv("acquire-frames.csv", FRAMES_HEADER)?;
    ctx.ready()?;

    let frames = cfg.frames();
    // With run.time_scale k the world runs k times slower than the wall
    // clock: frames leave k intervals apart, each simulated at its world time.
    let scale = cfg.run.time_scale;
    let period_ns = 1e9 * scale / cfg.sequence.volume_rate_hz;
    let transfer_ns = (cfg.scanner.transfer_ms * 1e6) as u64;
    let buffer_ns = (cfg.scanner.buffer_frames as f64 * period_ns) as u64;
    // A short lead-in: the beamformer plans its first volume from the
    // descriptor meanwhile, and the scanner times a synthesis (the second
    // of two: the first warms its buffers), where its lead begins.
    let t0 = now_ns() + 300_000_000;
    let timed_ns = {
        let (pose, velocity) = arm.pose_at(now_ns()).expect("telemetry arrived before the loop");
        let mut scratch = vec![0i16; frame_len];
        let mut ns = 0;
        for _ in 0..2 {
            let start = now_ns();
            scanner.acquire(0, 0.0, &pose, velocity * scale, &mut scratch)?;
            ns = now_ns() - start;
        }
        ns as f64
    };
    ctx.log(format!(
        "{frames} frames at {} Hz, {:.1} MB each{}",
        cfg.sequence.volume_rate_hz,
        frame_len as f64 * 2e-6,
        if scale != 1.0 { format!(", the world {scale} times slower than the wall clock") } else { String::new() }
    ));

    let (mut acquired, mut skipped, mut late) = (0u64, 0u64, 0u64);
    let mut synth_ms = Vec::with_capacity(frames as usize);
    let mut extrapolation_mm = Vec::with_capacity(frames as usize);
    // Synthesis (and the copy for the recording) starts ahead of the publish
    // time by the longest it took lately (acquire::schedule): the frame
    // then waits, ready, for its time.
    let mut lead = acquire::schedule::Lead::new(timed_ns, period_ns);
    let mut stopped = false;
    for k in 0..frames {
        let t_acq = t0 + (k as f64 * period_ns).round() as u64;
        let t_publish = t_acq + transfer_ns;
        sleep_until_ns(t_publish.saturating_sub(lead.lead_ns()));
        if iox::asked_to_stop(&node) {
            stopped = true;
            break;
        }
        if now_ns() > t_publish + buffer_ns {
            // The scanner's buffer would have overflowed: this frame is lost.
            skipped += 1;
            continue;
        }
        while let Some(s) = telemetry.receive()? {
            arm.absorb(*s.payload());
        }
        let (pose, probe_velocity) = arm.pose_at(t_acq).expect("telemetry arrived before the loop");
        let start = now_ns();
        let mut sample = rf.loan_slice_uninit(frame_len)?;
        // SAFETY: i16 has no invalid bit patterns and synthesis writes every sample.
        let payload = unsafe { sample.payload_mut().assume_init_mut() };
        let t_s = k as f64 / cfg.sequence.volume_rate_hz;
        // The arm moves in wall time: per world second, k times as far.
        let truth = scanner.acquire(k, t_s, &pose, probe_velocity * scale, payload)?;
        let synth = now_ns() - start;
        if let Some(r) = recorder.as_mut().filter(|_| record_stop.is_none()) {
            let t_record = now_ns();
            let queued = r.submit(k, t_acq, &pose, payload);
            record_ms.push((now_ns() - t_record) as f64 * 1e-6);
            match (&queued, behind) {
                (Ok(acquire::recording::Submitted::Dropped), None) => {
                    behind = Some((k, 1, k));
                    let outcome = format!(
                        "the disk is behind the data rate (every buffer waits for it): frame {k} and those after it until it catches up are dropped from the recording only, and listed in rf-index.csv"
                    );
                    ctx.log(&outcome);
                    events.record(wire::events::Level::Stage, "recording-behind", "drop frames from the recording only", outcome, Some(k));
                }
                (Ok(acquire::recording::Submitted::Dropped), Some((since, n, _))) => behind = Some((since, n + 1, k)),
                (Ok(acquire::recording::Submitted::Queued), Some((since, n, last))) if k - last >= caught_up_after => {
                    behind = None;
                    let outcome = format!("the disk caught up: {n} frames of {since}..={last} were dropped from the recording; recording every frame again");
                    ctx.log(&outcome);
                    events.record(wire::events::Level::Stage, "recording-behind", "record every frame", outcome, Some(k));
                }
                _ => {}
            }
            if let Err(stop) = queued {
                // A full disk is a recording event, not a run failure: what
                // is recorded stays intact; record.when_full says the rest.
                let (action, then) = match cfg.record.when_full {
                    WhenFull::KeepTracking => ("keep tracking, unrecorded", "acquisition and tracking go on unrecorded"),
                    WhenFull::EndRun => ("end the run", "the run ends (record.when_full = end-run)"),
                };
                let outcome = format!("{}; frames from {} on are not recorded: {then}", stop.why, stop.frame);
                ctx.log(format!("recording stopped: {outcome}"));
                events.record(wire::events::Level::Stage, "recording-stopped", action, outcome.clone(), Some(stop.frame));
                record_stop = Some(stop);
                drop(bubble_truth.take());
                if cfg.record.when_full == WhenFull::EndRun {
                    ended_early = Some(format!("the recording stopped and record.when_full = end-run: {outcome}"));
                    stopped = true;
                    break;
                }
            }
        }
        lead.took((now_ns() - start) as f64);
        // The bubbles' truth goes with the recording (it stops when the recording
        // is found stopped: a few frames queued for the disk then have truth
        // and no bytes).
        if let Some(w) = bubble_truth.as_mut() {
            for b in scanner.bubbles() {
                let q = scanner.phantom_to_probe(b.position_mm, t_s, &pose).0;
                let p = b.position_mm;
                let _ = writeln!(w, "{k},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}", b.id, q[0], q[1], q[2], p[0], p[1], p[2]);
            }
            w.send();
        }
        *sample.user_header_mut() = RfHeader {
            frame: k,
            t_acq_ns: t_acq,
            t_published_ns: 0,
            sequence_id: scanner.sequence.id,
            n_events: scanner.sequence.events.len() as u32,
            n_channels: scanner.sequence.n_channels,
            n_samples: scanner.sequence.n_samples,
            skipped_deadlines: skipped as u32,
            probe_pose: pose,
            truth,
        };
        sleep_until_ns(t_publish);
        sample.user_header_mut().t_published_ns = now_ns();
        // SAFETY: every sample was written by the synthesis above.
        let sample = unsafe { sample.assume_init() };
        sample.send()?;
        notify.notify()?;
        // A stage that starts late (a restarted or swapped beamformer) gets
        // the descriptor from history once the publisher sees it.
        sequence.update_connections()?;
        acquired += 1;
        let late_ns = now_ns().saturating_sub(t_publish);
        if late_ns as f64 > 0.5 * period_ns {
            late += 1;
        }
        synth_ms.push(synth as f64 * 1e-6);

        // How far the extrapolated pose was from where the arm really was.
        while let Some(s) = telemetry.receive()? {
            arm.absorb(*s.payload());
        }
        if let Some(m) = arm.measured_at(t_acq) {
            extrapolation_mm.push((m.position - pose.position).norm());
        }
        let (s, p, g) = (truth.stage_mm.0, pose.position.0, truth.target_probe.0);
        let _ = writeln!(
            csv,
            "{k},{t_acq},{t_s:.6},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{},{:.3},{:.3}",
            s[0],
            s[1],
            s[2],
            p[0],
            p[1],
            p[2],
            g[0],
            g[1],
            g[2],
            truth.stage_moving,
            scanner.stage.cruise_mm_s(t_s).unwrap_or(0.0),
            synth as f64 * 1e-6,
            late_ns as f64 * 1e-6
        );
        csv.send();
        wire::run::progressed();
    }
    if let Some((since, n, last)) = behind {
        events.record(
            wire::events::Level::Stage,
            "recording-behind",
            "none",
            format!("the disk was still behind when the acquisition ended: {n} frames of {since}..={last} were dropped from the recording"),
            Some(last),
        );
    }
    // Everything queued is written before the summary says the run is done;
    // the stages after this one get nothing more meanwhile.
    wire::run::finishing();
    drop(csv);
    drop(bubble_truth.take());
    let recording = match recorder.take() {
        Some(r) => {
            let late_stop = r.stopped();
            let dropped = r.dropped;
            // The writer still has up to half a second of frames to put on
            // the disk, longer when it is busy: that is work going on, not a
            // stalled loop, and the supervisor is told so.
            let writing = std::sync::atomic::AtomicBool::new(true);
            let done = std::thread::scope(|scope| {
                scope.spawn(|| {
                    while writing.load(std::sync::atomic::Ordering::Relaxed) {
                        wire::run::progressed();
                        std::thread::sleep(Duration::from_millis(50));
                    }
                });
                let done = r.finish();
                writing.store(false, std::sync::atomic::Ordering::Relaxed);
                done
            })?;
            if record_stop.is_none() {
                record_stop = late_stop;
            }
            serde_json::json!({
                "frames": done.frames,
                "bytes": done.bytes,
                "stopped": record_stop.as_ref().map(|s| s.why.clone()),
                "stopped_at_frame": record_stop.as_ref().map(|s| s.frame),
                "when_full": cfg.record.when_full,
                "frames_dropped_slow_disk": dropped,
                "queue_ms": { "p50": percentile(&mut record_ms, 0.5), "p99": percentile(&mut record_ms, 0.99), "max": percentile(&mut record_ms, 1.0) },
            })
        }
        None => serde_json::Value::Null,
    };
    let planned = frames;
    let summary = serde_json::json!({
        "frames_planned": planned,
        "frames_acquired": acquired,
        "frames_skipped": skipped,
        "frames_late": late,
        "stopped_early": stopped,
        "t0_ns": t0,
        "volume_rate_hz": cfg.sequence.volume_rate_hz,
        "rf_bytes_per_frame": frame_len * 2,
        "synth_ms": { "p50": percentile(&mut synth_ms, 0.5), "p99": percentile(&mut synth_ms, 0.99), "max": percentile(&mut synth_ms, 1.0) },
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
