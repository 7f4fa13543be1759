//! Milliseconds per volume for the tracking cube (31^3 at 0.4 mm) and the
//! full locating view, each kernel, one and two threads, on RF of the
//! default phantom. One line per case, median of repeated runs.
//! `cargo bench -p beamform --bench beamform -- WORD` runs only the cases
//! whose line names WORD (say `motion`).

use acquire::Scanner;
use beamform::{BeamformParams, BeamformPlan, Kernel};
use wire::config::Pipeline;
use wire::{Grid, Pose, ProbeMm, WorldMm};

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    let r: Result<f64, std::convert::Infallible> = wire::stats::median_ms(runs, || {
        f();
        Ok(())
    });
    r.unwrap_or_else(|e| match e {})
}

fn main() {
    let only: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let wanted = |name: &str| only.is_empty() || only.iter().any(|w| name.contains(w.as_str()));
    let cfg = Pipeline::default();
    let mut scanner = Scanner::plan(&cfg).unwrap();
    let mut rf = vec![0i16; scanner.frame_len()];
    scanner.acquire(0, 0.0, &Pose::at(WorldMm::ZERO), WorldMm::ZERO, &mut rf).unwrap();
    let seq = scanner.sequence.clone();
    let coarse = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.4; 3], [31, 31, 31]);
    let full = Grid::spanning(ProbeMm([-10.0, -10.0, 3.0]), ProbeMm([10.0, 10.0, 45.0]), 0.4);
    let mut kernels = vec![Kernel::Portable];
    if beamform::best_column_kernel() != Kernel::Portable {
        kernels.push(beamform::best_column_kernel());
    }
    // The same cubes on the element lattice (0.3 mm laterally, 0.4 mm in depth).
    // The grids the stage uses: on the element lattice (0.3 mm laterally,
    // 0.4 mm in depth).
    let b = &cfg.beamform;
    let coarse_lattice = beamform::grids::tracking_cube(&seq, 0, b, wire::config::ReceiveAperture::All, ProbeMm([0.0, 0.0, 25.0]));
    let full_lattice = beamform::grids::locate_view(&seq, 0, b, cfg.sequence.depth_mm);
    // As the stage runs it: the band-limited envelope (a longer filter).
    let envelope = b.envelope_fwhm_mm;
    let cases = [
        ("tracking cube on the lattice", coarse_lattice, 41, 0.0),
        ("tracking cube on the lattice, band-limited envelope", coarse_lattice, 41, envelope),
        ("locate view on the lattice", full_lattice, 5, 0.0),
    ];
    for (name, grid, runs, envelope_fwhm_mm) in cases.into_iter().filter(|c| wanted(c.0)) {
        for threads in [1, 2] {
            let plan =
                BeamformPlan::new(&seq, grid, &BeamformParams { kernel: Kernel::Lattice, threads, envelope_fwhm_mm, ..BeamformParams::default() }).unwrap();
            let mut scratch = plan.scratch();
            let mut vol = vec![0f32; grid.len()];
            let ms = median_ms(runs, || plan.beamform(&rf, &mut scratch, &mut vol).unwrap());
            let vc = grid.len() as f64 * seq.probe.element_positions_mm.len() as f64 / (ms * 1e-3);
            println!("beamform {name} {:?}: kernel lattice  threads {threads}: median {ms:8.2} ms, {:.2e} voxel-channels/s", grid.dims, vc);
        }
    }
    // ulm's motion correction forms its 31^3 cube of 0.1 mm B-mode at an
    // exact sub-voxel offset every frame: a plan of its own each time.
    let motion = Grid::centred(ProbeMm([0.0123, -0.0371, 25.0217]), [0.1; 3], [31, 31, 31]);
    for threads in [1, 2].into_iter().filter(|_| wanted("ulm motion cube")) {
        let params = BeamformParams { kernel: Kernel::Lattice, threads, envelope_fwhm_mm: 0.0, ..BeamformParams::default() };
        let plan_ms = median_ms(11, || drop(BeamformPlan::new(&seq, motion, &params).unwrap()));
        let plan = BeamformPlan::new(&seq, motion, &params).unwrap();
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; motion.len()];
        let ms = median_ms(21, || plan.beamform(&rf, &mut scratch, &mut vol).unwrap());
        println!(
            "beamform ulm motion cube 31^3 at 0.1 mm off the lattice: kernel lattice  threads {threads}: plan median {plan_ms:8.2} ms, beamform median {ms:8.2} ms"
        );
    }
    for (name, grid, runs) in [("coarse 31^3", coarse, 41), ("full 20x20x42 mm", full, 3)].into_iter().filter(|c| wanted(c.0)) {
        for &kernel in &kernels {
            for threads in [1, 2] {
                let plan = BeamformPlan::new(&seq, grid, &BeamformParams { kernel, threads, ..BeamformParams::default() }).unwrap();
                let mut scratch = plan.scratch();
                let mut vol = vec![0f32; grid.len()];
                let ms = median_ms(runs, || plan.beamform(&rf, &mut scratch, &mut vol).unwrap());
                let vc = grid.len() as f64 * seq.probe.element_positions_mm.len() as f64 / (ms * 1e-3);
                println!("beamform {name}: kernel {:8} threads {threads}: median {ms:8.2} ms, {:.2e} voxel-channels/s", kernel.name(), vc);
            }
        }
    }
}
