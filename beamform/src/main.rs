//! `beamform`: the imaging stage. Reads the sequence descriptor, finds the
//! landmark once in a first, larger volume, then beamforms the tracking cube
//! around it from the newest RF frame, every time it can, straight from the
//! RF in shared memory into a loaned volume sample.

use beamform::{DasParams, DasPlan, Kernel, grids, locate};
use iceoryx2::prelude::*;
use std::time::Duration;
use wire::clock::now_ns;
use wire::messages::ShortName;
use wire::run::{RunContext, main_with};
use wire::sequence::SequenceDescriptor;
use wire::{Grid, VolumeHeader, VolumeKind, iox, services};

fn main() {
    main_with("beamform", run)
}

fn run(ctx: RunContext) -> wire::run::anyhow_like::Result {
    let cfg = &ctx.config.beamform;
    let kernel = Kernel::from_name(&cfg.kernel)?;
    let params = DasParams {
        f_number: [cfg.f_number_lateral, cfg.f_number_elevational],
        kernel,
        threads: cfg.threads as usize,
        envelope_fwhm_mm: cfg.envelope_fwhm_mm,
        ..DasParams::default()
    };
    let name = ShortName::new(&cfg.name);
    let node = ctx.transport.node("beamform")?;
    let sequences = iox::sequence_service(&node)?.subscriber_builder().create()?;
    let rf = iox::rf_service(&node)?.subscriber_builder().create()?;
    let wake = iox::wakeup(&node, services::RF)?.listener_builder().create()?;
    let volume_service = iox::volume_service(&node)?;
    let notify = iox::wakeup(&node, services::VOLUME)?.notifier_builder().create()?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let on_rf = waitset.attach_notification(&wake)?;
    let _heartbeat = waitset.attach_interval(Duration::from_millis(100))?;
    ctx.ready()?;
    ctx.log(format!("kernel {}, {} threads", kernel.name(), cfg.threads));

    let mut sequence: Option<SequenceDescriptor> = None;
    // The locating plan, made as soon as the descriptor is known (before the
    // first frame, so that its cost does not land on the scanner's first
    // frames); the tracking plan, its scratch and its publisher, made once
    // the landmark is found.
    let mut locating: Option<DasPlan> = None;
    let mut tracking = None;
    let (mut volumes, mut skipped) = (0u64, 0u64);
    let mut failure: Option<Box<dyn std::error::Error + Send + Sync>> = None;
    let result = waitset.wait_and_process(|id| {
        if sequence.is_none() {
            while let Ok(Some(s)) = sequences.receive() {
                match SequenceDescriptor::from_bytes(s.payload()) {
                    Ok(d) => sequence = Some(d),
                    Err(e) => ctx.log(format!("unreadable sequence descriptor: {e}")),
                }
            }
            if let Some(seq) = &sequence {
                let view = grids::locate_view(seq, params.event, &ctx.config.beamform, ctx.config.sequence.depth_mm);
                match DasPlan::new(seq, view, &params) {
                    Ok(p) => locating = Some(p),
                    Err(e) => {
                        failure = Some(e.into());
                        return CallbackProgression::Stop;
                    }
                }
            }
        }
        if !id.has_event_from(&on_rf) {
            return CallbackProgression::Continue;
        }
        let _ = wake.try_wait(|_| {});
        let newest = match iox::newest(|| rf.receive(), &mut skipped) {
            Ok(n) => n,
            Err(e) => {
                failure = Some(format!("receiving RF: {e:?}").into());
                return CallbackProgression::Stop;
            }
        };
        let Some(frame) = newest else { return CallbackProgression::Continue };
        let h = *frame.user_header();
        if sequence.as_ref().map(|s| s.id) != Some(h.sequence_id) {
            // A frame of a sequence we do not know yet: its descriptor is in history.
            while let Ok(Some(s)) = sequences.receive() {
                match SequenceDescriptor::from_bytes(s.payload()) {
                    Ok(d) => sequence = Some(d),
                    Err(e) => ctx.log(format!("unreadable sequence descriptor: {e}")),
                }
            }
            if sequence.as_ref().map(|s| s.id) != Some(h.sequence_id) {
                ctx.log(format!("frame {}: no descriptor for sequence {:#x} yet", h.frame, h.sequence_id));
                return CallbackProgression::Continue;
            }
            tracking = None;
            locating = None;
        }
        let seq = sequence.as_ref().expect("checked above");
        if tracking.is_none() {
            match plan_tracking(&ctx, seq, &params, locating.take(), frame.payload()) {
                Ok((plan, grid)) => {
                    let publisher = match volume_service
                        .publisher_builder()
                        .initial_max_slice_len(grid.len())
                        .allocation_strategy(AllocationStrategy::Static)
                        .create()
                    {
                        Ok(p) => p,
                        Err(e) => {
                            failure = Some(format!("creating the volume publisher: {e:?}").into());
                            return CallbackProgression::Stop;
                        }
                    };
                    let scratch = plan.scratch();
                    tracking = Some((plan, scratch, publisher, grid));
                }
                Err(e) => {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
            }
        }
        let (plan, scratch, publisher, grid) = tracking.as_mut().expect("planned above");
        let mut sample = match publisher.loan_slice_uninit(grid.len()) {
            Ok(s) => s,
            Err(e) => {
                failure = Some(format!("loaning a volume: {e:?}").into());
                return CallbackProgression::Stop;
            }
        };
        // SAFETY: beamform writes every voxel of the slice before it is sent.
        let out = unsafe { sample.payload_mut().assume_init_mut() };
        if let Err(e) = plan.beamform(frame.payload(), scratch, out) {
            failure = Some(e.into());
            return CallbackProgression::Stop;
        }
        *sample.user_header_mut() = VolumeHeader {
            frame: h.frame,
            t_acq_ns: h.t_acq_ns,
            t_beamformed_ns: now_ns(),
            probe_pose: h.probe_pose,
            grid: *grid,
            kind: VolumeKind::BMode as u32,
            grid_epoch: 1,
            beamformer: name,
            truth: h.truth,
        };
        drop(frame);
        // SAFETY: initialised in full by beamform above.
        let sample = unsafe { sample.assume_init() };
        if let Err(e) = sample.send() {
            failure = Some(format!("publishing a volume: {e:?}").into());
            return CallbackProgression::Stop;
        }
        let _ = notify.notify();
        volumes += 1;
        wire::run::progressed();
        CallbackProgression::Continue
    });
    ctx.log(format!("{volumes} volumes, {skipped} RF frames overtaken"));
    if let Some(f) = failure {
        return Err(f);
    }
    result?;
    Ok(())
}

/// The landmark a beamformer before this one found in this run, if any.
fn recorded_landmark(ctx: &RunContext) -> Option<wire::ProbeMm> {
    let text = std::fs::read_to_string(ctx.path("tracking-grid.json")).ok()?;
    let record: serde_json::Value = serde_json::from_str(&text).ok()?;
    let c = record["landmark_probe_mm"].as_array()?;
    let v: Vec<f64> = c.iter().filter_map(|x| x.as_f64()).collect();
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| wire::ProbeMm([v[0], v[1], v[2]]))
}

/// Beamforms the first, larger volume, finds the landmark in it and plans
/// the tracking cube around it (recorded in `tracking-grid.json`).
fn plan_tracking(
    ctx: &RunContext,
    seq: &SequenceDescriptor,
    params: &DasParams,
    locating: Option<DasPlan>,
    rf: &[i16],
) -> Result<(DasPlan, Grid), Box<dyn std::error::Error + Send + Sync>> {
    let b = &ctx.config.beamform;
    let t0 = now_ns();
    // A beamformer restarted (or swapped in) during a run takes over the
    // tracking cube of the one before it: the register stage's reference
    // stays valid, and tracking resumes without locating again.
    if let Some(centre) = recorded_landmark(ctx) {
        let grid = grids::tracking_cube(seq, params.event, b, centre);
        let plan = DasPlan::new(seq, grid, params)?;
        ctx.log(format!("tracking grid {:?} around the landmark at {:.2?} mm taken over from tracking-grid.json", grid.dims, centre.0));
        return Ok((plan, grid));
    }
    let plan = match locating {
        Some(p) => p,
        None => DasPlan::new(seq, grids::locate_view(seq, params.event, b, ctx.config.sequence.depth_mm), params)?,
    };
    let view = *plan.grid();
    let mut scratch = plan.scratch();
    let mut volume = vec![0f32; view.len()];
    plan.beamform(rf, &mut scratch, &mut volume)?;
    let landmark = locate::find_landmark(&volume, &view)?;
    drop((plan, scratch, volume));
    let grid = grids::tracking_cube(seq, params.event, b, landmark.centre);
    let plan = DasPlan::new(seq, grid, params)?;
    let record = serde_json::json!({
        "landmark_probe_mm": landmark.centre.0,
        "contrast_db": landmark.contrast_db,
        "locate_grid": { "origin_mm": view.origin_mm.0, "spacing_mm": view.spacing_mm, "dims": view.dims },
        "tracking_grid": { "origin_mm": grid.origin_mm.0, "spacing_mm": grid.spacing_mm, "dims": grid.dims },
        "locate_ms": (now_ns() - t0) as f64 * 1e-6,
    });
    std::fs::write(ctx.path("tracking-grid.json"), serde_json::to_string_pretty(&record)?)?;
    ctx.log(format!(
        "landmark at {:.2?} mm ({:.1} dB above the median), tracking grid {:?} voxels of {:.2?} mm ({} kernel), located in {:.0} ms",
        landmark.centre.0,
        landmark.contrast_db,
        grid.dims,
        grid.spacing_mm,
        plan.kernel().name(),
        (now_ns() - t0) as f64 * 1e-6
    ));
    Ok((plan, grid))
}
