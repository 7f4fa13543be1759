//! `register`: the motion stage. Takes the first tracking volume as the
//! reference and estimates the target's 3-DoF translation in every newer
//! volume it receives, warm-started from the previous answer; publishes each
//! estimate with its confidence.
//!
//! Its tools run the same registration without a pipeline: `register pair`
//! (two NIfTI volumes) and `register bench`.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use register::keeper::{self, BadVolumes, Measured, ReferenceKeeper, ReferenceMeta};
use register::{RegisterParams, TranslationTracker};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;
use wire::clock::now_ns;
use wire::records::RecordFile;
use wire::run::{RunContext, main_with};
use wire::{MotionEstimate, ProbeMm, VolumeHeader, iox, services};

#[derive(clap::Parser)]
#[command(
    name = "register",
    about = "The motion stage, and the registration on files",
    after_help = "As a pipeline stage, the supervisor starts it as `register --run-dir DIR` (DIR holds pipeline.toml)."
)]
struct Cli {
    #[command(subcommand)]
    tool: Tool,
}

#[derive(clap::Subcommand)]
enum Tool {
    /// Timings, errors and capture range on built-in pairs, as one JSON object.
    ///
    /// The coarse pair (31^3 voxels of 0.4 mm, a 1 mm ball in speckle,
    /// simulated) at known shifts; the paper's gradient descent and
    /// Levenberg-Marquardt on the same pairs. One thread.
    Bench,
    /// The translation between two NIfTI volumes on the same grid, as JSON.
    ///
    /// Registers --moving to --fixed and prints the displacement (mm, in the
    /// volumes' axes: how far the content moved from fixed to moving; and
    /// in the world, counting the origins), the confidence and the time.
    Pair {
        /// The reference volume (NIfTI).
        #[arg(long, value_name = "A.nii[.gz]")]
        fixed: PathBuf,
        /// The volume whose content moved (NIfTI, the same grid as --fixed).
        #[arg(long, value_name = "B.nii[.gz]")]
        moving: PathBuf,
        /// The registration method.
        #[arg(long, value_enum, default_value_t = Method::Tracker)]
        method: Method,
    },
}

/// How `register pair` registers.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Method {
    /// Phase correlation, then inverse-compositional Gauss-Newton (the stage's).
    Tracker,
    /// The paper's regular-step gradient descent.
    Rsgd,
    /// Levenberg-Marquardt.
    Lm,
}

fn main() {
    wire::run::tools(|cli: Cli| match cli.tool {
        Tool::Bench => bench(),
        Tool::Pair { fixed, moving, method } => pair_from_files(&fixed, &moving, method),
    });
    main_with("register", run)
}

/// The coarse pair (31^3 at 0.4 mm, a 1 mm ball in speckle, simulated):
/// time per pair warm and cold, error against known sub-voxel shifts, and
/// the capture range along each axis.
fn bench() -> Result<(), Box<dyn std::error::Error>> {
    use register::synth;
    const DIMS: [usize; 3] = [31, 31, 31];
    const SP: [f64; 3] = [0.4, 0.4, 0.4];
    let scene = synth::ball_in_speckle(42, DIMS, SP, 6.0);
    let reference = scene.render(DIMS, SP, [0.0; 3]);
    let mut tracker = TranslationTracker::new(&reference, DIMS, SP, RegisterParams::default())?;
    let median = |t: &mut Vec<f64>| wire::stats::median(t);
    // Known shifts: a deterministic spread within +-1 mm (2.5 voxels).
    let shifts: Vec<[f64; 3]> = (0..60)
        .map(|i| {
            let f = |k: u32| ((i as f64 + 1.0) * (0.6180339887 * k as f64 + 0.1)).fract() * 2.0 - 1.0;
            [f(1), f(2), f(3)]
        })
        .collect();
    let (mut warm_ms, mut cold_ms, mut err2) = (Vec::new(), Vec::new(), 0.0);
    for s in &shifts {
        let moving = scene.render(DIMS, SP, *s);
        let t0 = now_ns();
        let cold = tracker.estimate(&moving, None)?;
        cold_ms.push((now_ns() - t0) as f64 * 1e-6);
        let near = [s[0] - 0.05, s[1] + 0.04, s[2] - 0.03];
        let t0 = now_ns();
        let _ = tracker.estimate(&moving, Some(near))?;
        warm_ms.push((now_ns() - t0) as f64 * 1e-6);
        err2 += (0..3).map(|a| ((cold.displacement_mm[a] - s[a]) / SP[a]).powi(2)).sum::<f64>() / 3.0;
    }
    // Capture range: the largest whole-voxel shift along each axis up to
    // which every cold estimate lands within 0.1 voxel.
    let mut capture = [0usize; 3];
    for (a, c) in capture.iter_mut().enumerate() {
        for v in 1..=12 {
            let mut s = [0.0; 3];
            s[a] = v as f64 * SP[a];
            let e = tracker.estimate(&scene.render(DIMS, SP, s), None)?;
            if (e.displacement_mm[a] - s[a]).abs() > 0.1 * SP[a] {
                break;
            }
            *c = v;
        }
    }
    // The paper's method on the same pairs (a third of them: it is slow).
    let (mut rsgd_ms, mut rsgd_err2, mut rsgd_iterations) = (Vec::new(), 0.0, Vec::new());
    let every = 3;
    for s in shifts.iter().step_by(every) {
        let moving = scene.render(DIMS, SP, *s);
        let t0 = now_ns();
        let r = register::rsgd::register(&reference, &moving, DIMS, SP, [0.0; 3], &register::rsgd::RsgdParams::default())?;
        rsgd_ms.push((now_ns() - t0) as f64 * 1e-6);
        rsgd_iterations.push(r.iterations as f64);
        rsgd_err2 += (0..3).map(|a| ((r.displacement_mm[a] - s[a]) / SP[a]).powi(2)).sum::<f64>() / 3.0;
    }
    let n_rsgd = rsgd_ms.len();
    // Levenberg-Marquardt (offline motion correction, each frame started from
    // the one before) on the same pairs, started 0.05 mm from the answer.
    let (mut lm_ms, mut lm_err2, mut lm_iterations) = (Vec::new(), 0.0, Vec::new());
    for s in shifts.iter().step_by(every) {
        let moving = scene.render(DIMS, SP, *s);
        let t0 = now_ns();
        let near = [s[0] - 0.05, s[1] + 0.04, s[2] - 0.03];
        let r = register::lm::register(&reference, &moving, DIMS, SP, near, &register::lm::LmParams::default())?;
        lm_ms.push((now_ns() - t0) as f64 * 1e-6);
        lm_iterations.push(r.iterations as f64);
        lm_err2 += (0..3).map(|a| ((r.displacement_mm[a] - s[a]) / SP[a]).powi(2)).sum::<f64>() / 3.0;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "dims": DIMS, "spacing_mm": SP, "pairs": shifts.len(),
            "warm_median_ms": median(&mut warm_ms), "cold_median_ms": median(&mut cold_ms),
            "error_rms_voxels": (err2 / shifts.len() as f64).sqrt(),
            "capture_range_voxels": capture,
            "rsgd": {
                "method": "regular-step gradient descent, mean squares, 3 pyramid levels (the paper's)",
                "pairs": n_rsgd,
                "median_ms": median(&mut rsgd_ms),
                "median_iterations": median(&mut rsgd_iterations),
                "error_rms_voxels": (rsgd_err2 / n_rsgd as f64).sqrt(),
            },
            "levenberg_marquardt": {
                "method": "Levenberg-Marquardt on SSD, trilinear, warm-started 0.07 mm from the answer",
                "pairs": lm_ms.len(),
                "median_ms": median(&mut lm_ms),
                "median_iterations": median(&mut lm_iterations),
                "error_rms_voxels": (lm_err2 / n_rsgd as f64).sqrt(),
            },
            "threads": 1,
        }))?
    );
    Ok(())
}

/// Registers `--moving` to `--fixed` and prints the translation (mm, in the
/// volumes' axes: how far the content moved from fixed to moving), the
/// confidence and the time as JSON.
fn pair_from_files(fixed: &Path, moving: &Path, method: Method) -> Result<(), Box<dyn std::error::Error>> {
    let a = formats::read_nifti(fixed)?;
    let b = formats::read_nifti(moving)?;
    if a.dims != b.dims || a.spacing_mm.iter().zip(&b.spacing_mm).any(|(x, y)| (x - y).abs() > 1e-6 * x.abs()) {
        return Err(format!(
            "the volumes are on different grids: {:?} voxels of {:?} mm against {:?} of {:?} mm; resample one onto the other first",
            a.dims, a.spacing_mm, b.dims, b.spacing_mm
        )
        .into());
    }
    // A shifted origin is a translation too: the content's move in the world.
    let world = |d: [f64; 3]| -> Vec<f64> { (0..3).map(|i| d[i] + b.origin_mm[i] - a.origin_mm[i]).collect() };
    let t0 = now_ns();
    match method {
        Method::Tracker => {
            let mut tracker = TranslationTracker::new(&a.data, a.dims, a.spacing_mm, RegisterParams::default())?;
            let e = tracker.estimate(&b.data, None)?;
            let ms = (now_ns() - t0) as f64 * 1e-6;
            println!(
                "{}",
                serde_json::json!({"method": "tracker", "displacement_mm": e.displacement_mm, "displacement_world_mm": world(e.displacement_mm), "confidence": e.confidence, "iterations": e.iterations, "global_search": e.used_global_search, "ms": ms})
            );
        }
        Method::Rsgd => {
            let r = register::rsgd::register(&a.data, &b.data, a.dims, a.spacing_mm, [0.0; 3], &register::rsgd::RsgdParams::default())?;
            let ms = (now_ns() - t0) as f64 * 1e-6;
            println!(
                "{}",
                serde_json::json!({"method": "rsgd", "displacement_mm": r.displacement_mm, "displacement_world_mm": world(r.displacement_mm), "mean_squares": r.metric, "iterations": r.iterations, "ms": ms})
            );
        }
        Method::Lm => {
            let r = register::lm::register(&a.data, &b.data, a.dims, a.spacing_mm, [0.0; 3], &register::lm::LmParams::default())?;
            let ms = (now_ns() - t0) as f64 * 1e-6;
            println!(
                "{}",
                serde_json::json!({"method": "lm", "displacement_mm": r.displacement_mm, "displacement_world_mm": world(r.displacement_mm), "mean_squares": r.metric, "iterations": r.iterations, "converged": r.converged, "ms": ms})
            );
        }
    }
    Ok(())
}

/// The reference volume, kept in the run folder so that a restarted or
/// swapped-in register measures against the same one: a new reference
/// would silently move the point the arm holds the target at.
const REFERENCE_FILE: &str = "register-reference.f32";
const REFERENCE_META: &str = "register-reference.json";

fn save_reference(ctx: &RunContext, h: &VolumeHeader, voxels: &[f32]) -> std::io::Result<()> {
    let bytes: Vec<u8> = voxels.iter().flat_map(|v| v.to_le_bytes()).collect();
    let tmp = ctx.path(&format!(".{REFERENCE_FILE}.tmp"));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, ctx.path(REFERENCE_FILE))?;
    let meta = ReferenceMeta::of(h);
    let tmp = ctx.path(&format!(".{REFERENCE_META}.tmp"));
    std::fs::write(&tmp, serde_json::to_string_pretty(&meta).map_err(std::io::Error::other)?)?;
    std::fs::rename(&tmp, ctx.path(REFERENCE_META))
}

/// A reference an earlier register of this run saved, if any.
fn saved_reference(ctx: &RunContext) -> Option<(ReferenceMeta, Vec<f32>)> {
    let meta: ReferenceMeta = serde_json::from_str(&std::fs::read_to_string(ctx.path(REFERENCE_META)).ok()?).ok()?;
    let bytes = std::fs::read(ctx.path(REFERENCE_FILE)).ok()?;
    let voxels: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    (voxels.len() == meta.grid.len()).then_some((meta, voxels))
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = &ctx.config.register;
    let params = RegisterParams { max_iterations: cfg.max_iterations, tolerance_voxels: cfg.tolerance_voxels, ..RegisterParams::default() };
    let node = ctx.transport.node("register")?;
    let volumes = iox::volume_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::VOLUME)?.listener_builder().create()?;
    let motion = iox::motion_service(&node)?.publisher_builder().create()?;
    let notify = iox::wakeup(&node, services::MOTION)?.notifier_builder().create()?;
    let csv = ctx.append_csv(
        "register-estimates.csv",
        "frame,t_acq_ns,t_beamformed_ns,t_estimated_ns,status,dx_mm,dy_mm,dz_mm,confidence,iterations,global_search,compute_ms",
    )?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let on_volume = waitset.attach_notification(&wake)?;
    let _heartbeat = waitset.attach_interval(Duration::from_millis(100))?;
    ctx.ready()?;

    let mut stage = Stage {
        ctx: &ctx,
        volumes: &volumes,
        wake: &wake,
        motion: &motion,
        notify: &notify,
        csv,
        keeper: ReferenceKeeper::new(params, cfg.min_confidence, saved_reference(&ctx)),
        bad_volumes: BadVolumes::default(),
        estimates: 0,
        skipped: 0,
    };
    let mut failure: Option<String> = None;
    let result = iox::run_waitset(&waitset, |id| {
        if !id.has_event_from(&on_volume) {
            return CallbackProgression::Continue;
        }
        match stage.handle_volumes() {
            Ok(()) => CallbackProgression::Continue,
            Err(why) => {
                failure = Some(why);
                CallbackProgression::Stop
            }
        }
    });
    let Stage { csv, keeper, bad_volumes, estimates, skipped, .. } = stage;
    drop(csv);
    ctx.log(format!(
        "{estimates} estimates, {skipped} volumes overtaken, {} bad volumes skipped, {} global re-checks after a drop in confidence",
        bad_volumes.count,
        keeper.rechecks()
    ));
    if let Some(f) = failure {
        return Err(f.into());
    }
    result?;
    Ok(())
}

/// The loop's ports and memory.
struct Stage<'a> {
    ctx: &'a RunContext,
    volumes: &'a Subscriber<ipc::Service, [f32], VolumeHeader>,
    wake: &'a Listener<ipc::Service>,
    motion: &'a Publisher<ipc::Service, MotionEstimate, ()>,
    notify: &'a Notifier<ipc::Service>,
    csv: RecordFile,
    keeper: ReferenceKeeper,
    bad_volumes: BadVolumes,
    estimates: u64,
    /// Volumes overtaken by a newer one before they were measured.
    skipped: u64,
}

impl Stage<'_> {
    /// A wake-up from the beamformer: the newest volume, if any. `Err`: why
    /// the stage ends.
    fn handle_volumes(&mut self) -> Result<(), String> {
        let _ = self.wake.try_wait(|_| {});
        // Work on the newest volume only; count what it overtook.
        let newest = iox::newest(|| self.volumes.receive(), &mut self.skipped).map_err(|e| format!("receiving volumes: {e:?}"))?;
        match newest {
            Some(sample) => self.handle_volume(sample),
            None => Ok(()),
        }
    }

    /// One volume: measured (or made the reference), then its estimate
    /// published and recorded.
    fn handle_volume(&mut self, sample: Sample<ipc::Service, [f32], VolumeHeader>) -> Result<(), String> {
        let h = *sample.user_header();
        // A volume that does not fill its grid, or holds NaN or infinity, is
        // skipped and counted: never measured, never passed on as a number.
        if !keeper::measurable(&h.grid, sample.payload()) {
            if self.bad_volumes.count_one() {
                self.ctx.log(format!(
                    "frame {}: a volume of {} values for a grid of {} voxels, or not finite: skipped ({} so far)",
                    h.frame,
                    sample.payload().len(),
                    h.grid.len(),
                    self.bad_volumes.count
                ));
            }
            wire::run::progressed();
            return Ok(());
        }
        let t_start = now_ns();
        let measured = self.keeper.measure(&h, sample.payload());
        match &measured {
            Measured::Followed { answer, taken_over } => {
                if let Some(frame) = taken_over {
                    self.ctx.log(format!("reference: frame {frame} taken over from {REFERENCE_FILE} (an earlier register of this run)"));
                }
                if let Some(err) = &answer.error {
                    self.ctx.log(format!("frame {}: {err}", h.frame));
                }
            }
            Measured::NewReference => {
                self.ctx.log(format!("reference: frame {} from {} (grid epoch {})", h.frame, h.beamformer.as_str(), h.grid_epoch));
                if let Err(e) = save_reference(self.ctx, &h, sample.payload()) {
                    self.ctx.log(format!("cannot save the reference ({e}): a restarted register would take a new one"));
                }
            }
            Measured::NotAReference(err) => self.ctx.log(format!("frame {} cannot be a reference: {err}", h.frame)),
        }
        let a = measured.answer();
        let t_estimated_ns = now_ns();
        let estimate = MotionEstimate {
            frame: h.frame,
            t_acq_ns: h.t_acq_ns,
            t_beamformed_ns: h.t_beamformed_ns,
            t_estimated_ns,
            probe_pose: h.probe_pose,
            displacement: ProbeMm(a.displacement_mm),
            confidence: a.confidence,
            iterations: a.iterations,
            status: a.status as u32,
            reference_frame: self.keeper.reference_frame(),
            truth: h.truth,
        };
        drop(sample);
        self.motion.send_copy(estimate).map_err(|e| format!("publishing an estimate: {e:?}"))?;
        let _ = self.notify.notify();
        self.estimates += 1;
        wire::run::progressed();
        let d_mm = a.displacement_mm;
        let _ = writeln!(
            self.csv,
            "{},{},{},{},{},{:.5},{:.5},{:.5},{:.4},{},{},{:.3}",
            h.frame,
            h.t_acq_ns,
            h.t_beamformed_ns,
            t_estimated_ns,
            a.status as u32,
            d_mm[0],
            d_mm[1],
            d_mm[2],
            a.confidence,
            a.iterations,
            a.used_global_search as u8,
            (t_estimated_ns - t_start) as f64 * 1e-6
        );
        self.csv.send();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_tools_command_line_is_well_formed() {
        <super::Cli as clap::CommandFactory>::command().debug_assert();
    }
}
