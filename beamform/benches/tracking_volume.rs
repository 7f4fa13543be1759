//! The tracking volume against its budget: for each choice of receive
//! aperture, cube, depth step and envelope, the time to beamform it (one
//! thread) and to register it, and the registration's error against the
//! simulator's truth, on the same frames.
//!
//! The frames are the paper's acquisition (the AM sequence through the
//! multiplexer, the 17-33 mm receive window, the crossed-channels phantom
//! with its bubbles flowing), the probe moving on a smooth path about the
//! landmark as the arm does when it follows: a small one (0.1 mm, what the
//! tracked loop sees) and a large one (1 mm, what it sees while catching
//! up). Every choice gets the same frames; its first frame is its
//! reference, and each later volume is registered as the register stage
//! does (`register::Follower`, warm-started, re-checked on a drop in
//! confidence). One line per choice; `docs/BENCHMARKS.md` quotes the table.
//!
//! Run: `cargo bench -p beamform --bench tracking_volume` (about a minute;
//! `TRACKING_FRAMES=N` for more frames per path, default 80).

use acquire::Scanner;
use beamform::{BeamformParams, BeamformPlan, Kernel};
use std::time::Instant;
use wire::config::{Pipeline, ReceiveAperture};
use wire::{Pose, ProbeMm, WorldMm};

/// One way of forming the tracking volume.
struct Choice {
    label: &'static str,
    aperture: ReceiveAperture,
    tracking_size_mm: f64,
    depth_step_mm: f64,
    envelope_fwhm_mm: f64,
}

/// A choice planned, with its reference and what it measured.
struct Run {
    plan: BeamformPlan,
    scratch: beamform::Scratch,
    volume: Vec<f32>,
    follower: Option<register::Follower>,
    beamform_ms: Vec<f64>,
    register_ms: Vec<f64>,
    error_mm: Vec<f64>,
    lost: usize,
}

fn percentile(v: &[f64], p: f64) -> f64 {
    wire::stats::percentile(&mut v.to_vec(), p)
}

fn main() {
    let frames: usize = std::env::var("TRACKING_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(80);
    let mut cfg = Pipeline::default();
    (cfg.sequence.receive_start_mm, cfg.sequence.depth_mm) = (17.0, 33.0);
    cfg.motion.profile = wire::config::MotionProfile::None;
    let mut scanner = Scanner::plan(&cfg).expect("the paper's acquisition plans");
    let seq = scanner.sequence.clone();
    let start = WorldMm(cfg.robot.start_position_mm);
    let landmark = scanner.target_in_probe(0.0, &Pose::at(start));

    let choice =
        |label, aperture, tracking_size_mm, depth_step_mm, envelope_fwhm_mm| Choice { label, aperture, tracking_size_mm, depth_step_mm, envelope_fwhm_mm };
    let sparse = |step| ReceiveAperture::Sparse { step };
    let block = |n| ReceiveAperture::Block { columns: n, rows: n };
    let choices = [
        choice("all elements, 12.4 mm (before the budget)", ReceiveAperture::All, 12.4, 0.4, 0.4),
        choice("all elements, 7.2 mm", ReceiveAperture::All, 7.2, 0.4, 0.4),
        choice("block 24 x 24, 7.2 mm", block(24), 7.2, 0.4, 0.4),
        choice("block 20 x 20, 7.2 mm", block(20), 7.2, 0.4, 0.4),
        choice("block 16 x 16, 7.2 mm (the budget's choice)", block(16), 7.2, 0.4, 0.4),
        choice("block 16 x 16, 4.8 mm", block(16), 4.8, 0.4, 0.4),
        choice("block 12 x 12, 7.2 mm", block(12), 7.2, 0.4, 0.4),
        choice("block 8 x 8, 7.2 mm", block(8), 7.2, 0.4, 0.4),
        choice("block 16 x 16, 7.2 mm, 0.6 mm depth step and envelope", block(16), 7.2, 0.6, 0.6),
        choice("block 16 x 16, 7.2 mm, full-band envelope", block(16), 7.2, 0.4, 0.0),
        choice("every 2nd element, 12.4 mm", sparse(2), 12.4, 0.4, 0.4),
        choice("every 2nd element, 9.6 mm", sparse(2), 9.6, 0.4, 0.4),
        choice("every 2nd element, 9.6 mm, 0.8 mm depth step and envelope", sparse(2), 9.6, 0.8, 0.8),
        choice("every 3rd element, 12.4 mm", sparse(3), 12.4, 0.4, 0.4),
        choice("one sub-aperture (32 x 8), 12.4 mm", ReceiveAperture::SubAperture(1), 12.4, 0.4, 0.4),
        choice("one sub-aperture (32 x 8), 7.2 mm", ReceiveAperture::SubAperture(1), 7.2, 0.4, 0.4),
    ];
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    println!(
        "tracking volume against its budget: {} frames per path, one thread, {} elements, {} events of {} samples",
        frames,
        seq.probe.element_positions_mm.len(),
        seq.events.len(),
        seq.n_samples
    );
    println!();
    println!(
        "| choice | aperture | elements | voxels (spacing) | voxel-element pairs | beamform ms (p50, 1 thread) | register ms (p50) | path | error p50 mm | error p99 mm | error max mm | not tracked |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut json = Vec::new();
    for (path, amplitude_mm) in [("small (0.1 mm)", 0.1), ("large (1 mm)", 1.0)] {
        let mut runs: Vec<(Run, &Choice, wire::Grid, usize)> = choices
            .iter()
            .map(|c| {
                let mut b = cfg.beamform.clone();
                (b.tracking_size_mm, b.voxel_mm, b.envelope_fwhm_mm) = (c.tracking_size_mm, c.depth_step_mm, c.envelope_fwhm_mm);
                let grid = beamform::grids::tracking_cube(&seq, 0, &b, c.aperture, landmark);
                let params = BeamformParams {
                    kernel: Kernel::Auto,
                    threads: 1,
                    envelope_fwhm_mm: c.envelope_fwhm_mm,
                    aperture: c.aperture,
                    aperture_centre_mm: [landmark.0[0], landmark.0[1]],
                    ..BeamformParams::default()
                };
                let plan = BeamformPlan::new(&seq, grid, &params).expect("the choice plans");
                let elements = beamform::aperture::elements(&seq, c.aperture, [landmark.0[0], landmark.0[1]]).unwrap().len();
                let scratch = plan.scratch();
                (
                    Run {
                        plan,
                        scratch,
                        volume: vec![0f32; grid.len()],
                        follower: None,
                        beamform_ms: Vec::new(),
                        register_ms: Vec::new(),
                        error_mm: Vec::new(),
                        lost: 0,
                    },
                    c,
                    grid,
                    elements,
                )
            })
            .collect();
        let mut rf = vec![0i16; scanner.frame_len()];
        let mut target_0 = ProbeMm::ZERO;
        for k in 0..=frames {
            // A smooth path in all three axes (depth half as far), each at
            // its own period, from rest at the reference frame.
            let t_s = 2.0 + k as f64 / cfg.sequence.volume_rate_hz;
            let phase = k as f64 / frames as f64 * std::f64::consts::TAU;
            let offset = [amplitude_mm * phase.sin(), amplitude_mm * (1.3 * phase).sin(), 0.5 * amplitude_mm * (0.7 * phase).sin()];
            let rate = frames as f64 / cfg.sequence.volume_rate_hz;
            let velocity = [amplitude_mm * phase.cos(), 1.3 * amplitude_mm * (1.3 * phase).cos(), 0.35 * amplitude_mm * (0.7 * phase).cos()]
                .map(|v| v * std::f64::consts::TAU / rate);
            let pose = Pose::at(start + WorldMm(offset));
            scanner.acquire(k as u64, t_s, &pose, WorldMm(velocity), &mut rf).unwrap();
            let target = scanner.target_in_probe(t_s, &pose);
            if k == 0 {
                target_0 = target;
            }
            let truth = target - target_0;
            for (run, _, grid, _) in runs.iter_mut() {
                let t = Instant::now();
                pool.install(|| run.plan.beamform(&rf, &mut run.scratch, &mut run.volume)).unwrap();
                let beamformed = t.elapsed().as_secs_f64() * 1e3;
                let Some(follower) = run.follower.as_mut() else {
                    run.follower = Some(
                        register::Follower::new(
                            &run.volume,
                            grid.dims_usize(),
                            grid.spacing_mm,
                            register::RegisterParams::default(),
                            cfg.register.min_confidence,
                        )
                        .expect("a reference"),
                    );
                    continue;
                };
                let t = Instant::now();
                let a = follower.follow(&run.volume);
                run.register_ms.push(t.elapsed().as_secs_f64() * 1e3);
                run.beamform_ms.push(beamformed);
                if a.status != wire::MotionStatus::Tracked {
                    run.lost += 1;
                    continue;
                }
                run.error_mm.push((ProbeMm(a.displacement_mm) - truth).norm());
            }
        }
        for (run, c, grid, elements) in &runs {
            let (b50, r50) = (percentile(&run.beamform_ms, 0.5), percentile(&run.register_ms, 0.5));
            let (e50, e99, emax) = (percentile(&run.error_mm, 0.5), percentile(&run.error_mm, 0.99), percentile(&run.error_mm, 1.0));
            let pairs = grid.len() * elements;
            println!(
                "| {} | {} | {elements} | {:?} {:.2?} mm | {:.1e} | {b50:.2} | {r50:.2} | {path} | {e50:.4} | {e99:.4} | {emax:.4} | {} of {frames} |",
                c.label, c.aperture, grid.dims, grid.spacing_mm, pairs as f64, run.lost
            );
            json.push(serde_json::json!({
                "choice": c.label, "aperture": c.aperture.to_string(), "elements": elements, "dims": grid.dims, "spacing_mm": grid.spacing_mm,
                "envelope_fwhm_mm": c.envelope_fwhm_mm, "voxel_element_pairs": pairs, "path": path,
                "beamform_ms_p50": b50, "register_ms_p50": r50, "error_mm": {"p50": e50, "p99": e99, "max": emax}, "not_tracked": run.lost, "frames": frames,
            }));
        }
    }
    println!();
    println!("{}", serde_json::to_string(&json).unwrap());
}
