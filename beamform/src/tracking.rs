//! The tracking volume the stage forms every frame: the cube around the
//! landmark, summed over a receive aperture chosen for the time there is.
//!
//! At 85 Hz a frame interval is 11.8 ms, and on a machine of two cores the
//! scanner, the recorder and the rest of the loop share it with the
//! beamformer; the whole aperture's cube (about 1e7 voxel-element pairs at
//! 7.2 mm, 5e7 at 12.4 mm) costs more there than the loop can give it. The
//! registration needs the landmark's speckle at coarse resolution, which
//! a block of elements under the landmark gives at a fraction of the work:
//! its estimate errs within 0.01 mm (p99) of the whole aperture's on the
//! same frames (docs/BENCHMARKS.md, the tracking-volume table).
//! `beamform.aperture = "auto"` therefore times the whole aperture's cube
//! on the frame the landmark was found in, on one thread (its cost in
//! core-ms), and keeps it where it costs at most [`WHOLE_APERTURE_SHARE`]
//! of the machine's CPU per frame interval (a machine of 16 cores runs it
//! at 85 Hz), else takes [`ReceiveAperture::BUDGET`]. On a hardware GPU
//! the whole aperture is kept where the GPU forms its cube in
//! [`GPU_WHOLE_APERTURE_SHARE`] of an interval.

use crate::error::BeamformError;
use crate::params::BeamformParams;
use crate::plan::BeamformPlan;
use wire::config::{Beamform, ReceiveAperture};
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

/// Times the whole aperture is beamformed to decide `auto` (the median
/// counts).
const TIMING_RUNS: usize = 3;

/// The share of the machine's CPU per frame interval the whole aperture's
/// cube may cost for `auto` to keep it: the scanner, the recorder and the
/// registration need the rest (on two Zen 1 cores the AM scanner alone
/// takes two thirds of the machine).
pub const WHOLE_APERTURE_SHARE: f64 = 0.25;

/// The share of a frame interval a hardware GPU's whole-aperture cube may
/// take, transfers included (the GPU is the beamformer's alone; the rest
/// leaves room for a frame that comes late).
pub const GPU_WHOLE_APERTURE_SHARE: f64 = 0.5;

/// How far over the budget a first timing may be for `auto` to decide on
/// it alone.
const CLEARLY_OVER: f64 = 4.0;

/// What `auto` holds the whole aperture's cube to on `plan`'s engine,
/// timed on `threads` threads, frames `interval_ms` apart: the cores one
/// millisecond of its wall time takes, and the budget a frame (core-ms;
/// GPU-ms on a hardware GPU, which has the interval to itself; a software
/// GPU such as lavapipe runs on every core, whatever `threads` says).
pub fn whole_aperture_budget(plan: &BeamformPlan, threads: usize, interval_ms: f64) -> (usize, f64) {
    let cpu_budget = WHOLE_APERTURE_SHARE * cores() as f64 * interval_ms;
    match plan_gpu_is_hardware(plan) {
        Some(true) => (1, GPU_WHOLE_APERTURE_SHARE * interval_ms),
        Some(false) => (cores(), cpu_budget),
        None => (threads, cpu_budget),
    }
}

/// Whether `auto` keeps the whole aperture whose cube took `wall_ms` with
/// `plan` (see [`whole_aperture_budget`]); and its cost and budget a frame.
pub fn keeps_whole_aperture(wall_ms: f64, plan: &BeamformPlan, threads: usize, interval_ms: f64) -> (bool, f64, f64) {
    let (cores_taken, budget) = whole_aperture_budget(plan, threads, interval_ms);
    let cost = wall_ms * cores_taken as f64;
    (cost <= budget, cost, budget)
}

/// The machine's cores, as the worker pools count them.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A planned tracking volume.
pub struct Tracking {
    pub plan: BeamformPlan,
    pub grid: Grid,
    /// The aperture summed (never `Auto`).
    pub aperture: ReceiveAperture,
    /// With `auto`: what the whole aperture's cube cost (core-ms: its
    /// median wall time times the threads) against the budget.
    pub whole_aperture_core_ms: Option<(f64, f64)>,
}

/// Plans the tracking cube around `centre` over `params.aperture`; `auto`
/// is decided by beamforming `rf` (a frame of this sequence) with the
/// whole aperture, frames `interval_ms` apart.
pub fn plan(seq: &SequenceDescriptor, params: &BeamformParams, b: &Beamform, centre: ProbeMm, rf: &[i16], interval_ms: f64) -> Result<Tracking, BeamformError> {
    let planned = |aperture: ReceiveAperture| -> Result<(BeamformPlan, Grid), BeamformError> {
        let grid = crate::grids::tracking_cube(seq, params.event, b, aperture, centre);
        Ok((BeamformPlan::new(seq, grid, &BeamformParams { aperture, aperture_centre_mm: [centre.0[0], centre.0[1]], ..params.clone() })?, grid))
    };
    if params.aperture != ReceiveAperture::Auto {
        let (plan, grid) = planned(params.aperture)?;
        return Ok(Tracking { plan, grid, aperture: params.aperture, whole_aperture_core_ms: None });
    }
    // Timed on one thread: its cost in core-ms, without taking the cores
    // from the scanner while the acquisition has begun (on a GPU, by
    // whole_aperture_budget's rule).
    let grid = crate::grids::tracking_cube(seq, params.event, b, ReceiveAperture::All, centre);
    let one_thread = BeamformPlan::new(seq, grid, &BeamformParams { aperture: ReceiveAperture::All, threads: 1, ..params.clone() })?;
    let (cores_taken, budget) = whole_aperture_budget(&one_thread, 1, interval_ms);
    let wall_ms = cost_ms(&one_thread, rf, budget / cores_taken as f64)?;
    let (keep, core_ms, budget) = keeps_whole_aperture(wall_ms, &one_thread, 1, interval_ms);
    drop(one_thread);
    let aperture = if keep { ReceiveAperture::All } else { ReceiveAperture::BUDGET };
    let (plan, grid) = planned(aperture)?;
    Ok(Tracking { plan, grid, aperture, whole_aperture_core_ms: Some((core_ms, budget)) })
}

/// Median wall time of beamforming `rf` with `plan`, after a first run
/// that warms its buffers; that first run alone when it took more than
/// [`CLEARLY_OVER`] times `budget_ms` (the answer is plain, and a slow
/// device would otherwise hold the start of tracking for seconds).
fn cost_ms(plan: &BeamformPlan, rf: &[i16], budget_ms: f64) -> Result<f64, BeamformError> {
    let mut scratch = plan.scratch();
    let mut out = vec![0f32; plan.grid().len()];
    let t = std::time::Instant::now();
    plan.beamform(rf, &mut scratch, &mut out)?;
    let first_ms = t.elapsed().as_secs_f64() * 1e3;
    if first_ms > CLEARLY_OVER * budget_ms {
        return Ok(first_ms);
    }
    // The first run was the warm-up.
    wire::stats::median_ms_warm(TIMING_RUNS, || plan.beamform(rf, &mut scratch, &mut out))
}

/// Whether the plan runs on a hardware GPU (`Some(true)`), a software one
/// (`Some(false)`), or the CPU (`None`).
fn plan_gpu_is_hardware(plan: &BeamformPlan) -> Option<bool> {
    #[cfg(feature = "gpu")]
    if let Some(g) = plan.gpu() {
        return Some(!g.gpu().is_software());
    }
    let _ = plan;
    None
}

/// Whether `b` can be planned on `seq` at all: its aperture holds
/// elements, its cube voxels, and `device = "gpu"` an adapter (its shaders
/// and limits are the stage's to check, on the device). What `supervisor
/// start` checks before anything runs, with the key to change.
pub fn check(seq: &SequenceDescriptor, b: &Beamform) -> Result<(), String> {
    let params = BeamformParams::from_config(b).map_err(|e| e.to_string())?;
    let aperture = if params.aperture == ReceiveAperture::Auto { ReceiveAperture::BUDGET } else { params.aperture };
    crate::aperture::elements(seq, aperture, [0.0; 2]).map_err(|e| e.to_string())?;
    // Around the middle of the record's depths.
    let depth_mm = |t_s: f64| t_s * seq.speed_of_sound_m_s * 1e3 / 2.0;
    let middle = 0.5 * (depth_mm(seq.t0_s) + depth_mm(seq.t0_s + seq.n_samples as f64 / seq.sampling_frequency_hz));
    let grid = crate::grids::tracking_cube(seq, params.event, b, aperture, ProbeMm([0.0, 0.0, middle]));
    if grid.is_empty() {
        return Err(format!("beamform.tracking_size_mm = {}: the tracking volume has no voxels", b.tracking_size_mm));
    }
    if params.device == crate::Device::Gpu {
        crate::plan::find_adapter(params.device).map_err(|e| format!("beamform.device = \"gpu\": {e}"))?;
    }
    Ok(())
}
