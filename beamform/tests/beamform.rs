//! The beamformer against the simulator's truth and against the slow
//! reference.

use acquire::phantom::Phantom;
use acquire::synth::Synthesiser;
use beamform::lattice::lattice_grid;
use beamform::{BeamformParams, BeamformPlan, Beamformer, Contrast, Engine, Kernel, locate, reference};
use wire::config::Pipeline;
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

/// The paper's: the Vermon 1024 through 256 channels, amplitude modulation.
fn sequence() -> SequenceDescriptor {
    let cfg = Pipeline::default();
    acquire::Plan::new(&cfg).unwrap().sequence
}

fn points(at: &[[f32; 3]]) -> Phantom {
    Phantom::points(at)
}

fn rf_of(seq: &SequenceDescriptor, phantom: &Phantom, noise_db: f64) -> Vec<i16> {
    let mut cfg = Pipeline::default();
    cfg.scanner.channel_noise_db = noise_db;
    let mut s = Synthesiser::plan(seq, &cfg.scanner, &cfg.phantom, 5);
    let mut rf = vec![0i16; seq.frame_len()];
    s.synthesise(phantom, acquire::synth::FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
    rf
}

/// The column kernels, which take any grid.
fn kernels() -> Vec<Kernel> {
    let mut k = vec![Kernel::Portable];
    if beamform::best_column_kernel() != Kernel::Portable {
        k.push(beamform::best_column_kernel());
    }
    k
}

fn argmax(v: &[f32]) -> usize {
    v.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0
}

/// One frame beamformed on `grid` as `params` plan it: the engine the
/// plan took, and the volume.
fn formed(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, rf: &[i16]) -> (Engine, Vec<f32>) {
    let plan = BeamformPlan::new(seq, grid, params).unwrap();
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform(rf, &mut scratch, &mut vol).unwrap();
    (plan.engine(), vol)
}

/// The worst voxel's difference of `vol` from `truth`, and `truth`'s peak.
fn worst_and_peak(truth: &[f32], vol: &[f32]) -> (f32, f32) {
    (truth.iter().zip(vol).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max), truth.iter().cloned().fold(0f32, f32::max))
}

/// Points on voxel centres: the envelope's axial width (about 0.12 mm at
/// 70% bandwidth) is far below the 0.4 mm voxel, so a point between voxel
/// depths would peak wherever the coarse samples best catch the PSF's
/// curved ridge, not necessarily at the nearest voxel.
#[test]
fn a_point_target_beamforms_to_its_voxel() {
    let seq = sequence();
    for (i, p) in [[0.0f32, 0.0, 25.0], [1.2, -0.8, 22.6], [-2.0, 2.4, 28.2], [4.0, 3.6, 19.0]].into_iter().enumerate() {
        let rf = rf_of(&seq, &points(&[p]), -40.0);
        let grid = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.4; 3], [31, 31, 31]);
        for kernel in kernels() {
            let plan = BeamformPlan::new(&seq, grid, &BeamformParams { kernel, threads: 2, ..BeamformParams::default() }).unwrap();
            let mut scratch = plan.scratch();
            let mut vol = vec![0f32; grid.len()];
            plan.beamform(&rf, &mut scratch, &mut vol).unwrap();
            let best = argmax(&vol);
            let (ix, iy, iz) = (best / (31 * 31), (best / 31) % 31, best % 31);
            let at = grid.position(ix, iy, iz).0;
            for a in 0..3 {
                assert!((at[a] - p[a] as f64).abs() < 1e-3, "point {i} kernel {kernel:?} axis {a}: voxel at {at:?}, point at {p:?}");
            }
            // The peak stands far above the volume's median (a focused image).
            assert_eq!(plan.engine().name(), kernel.name());
            let mut sorted = vol.clone();
            sorted.sort_by(f32::total_cmp);
            assert!(vol[best] > 30.0 * sorted[sorted.len() / 2], "kernel {kernel:?}: weak focus");
        }
    }
}

#[test]
fn a_point_on_a_lattice_voxel_peaks_there_with_the_lattice_kernel() {
    let seq = sequence();
    for p in [[0.15f32, -0.3, 25.0], [1.35, 0.9, 21.4], [-2.85, 3.6, 29.0]] {
        let rf = rf_of(&seq, &points(&[p]), -40.0);
        let grid = lattice_grid(&seq, 0, ProbeMm([0.0, 0.0, 25.0]), [12.4; 3], 0.4).unwrap();
        let plan = BeamformPlan::new(&seq, grid, &BeamformParams { threads: 2, ..BeamformParams::default() }).unwrap();
        assert_eq!(plan.engine(), Engine::Lattice);
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; grid.len()];
        plan.beamform(&rf, &mut scratch, &mut vol).unwrap();
        let best = argmax(&vol);
        let [_, ny, nz] = grid.dims_usize();
        let at = grid.position(best / (ny * nz), (best / nz) % ny, best % nz).0;
        for a in 0..3 {
            assert!((at[a] - p[a] as f64).abs() < 1e-3, "axis {a}: voxel at {at:?}, point at {p:?}");
        }
    }
}

#[test]
fn fast_kernels_match_the_reference_on_a_phantom() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 11);
    let rf = rf_of(&seq, &phantom, -30.0);
    // A slab through the landmark, small enough for the slow reference.
    let grid = Grid::centred(ProbeMm([0.2, -0.1, 25.0]), [0.4; 3], [9, 7, 40]);
    let params = BeamformParams { threads: 2, ..BeamformParams::default() };
    let truth = reference::beamform(&seq, &grid, &params, &rf);
    for kernel in kernels() {
        let (engine, vol) = formed(&seq, grid, &BeamformParams { kernel, ..params.clone() }, &rf);
        assert_eq!(engine.name(), kernel.name());
        let (worst, peak) = worst_and_peak(&truth, &vol);
        // Fixed-point delays (1/16384 sample) and f32 sums: 0.1 % of the peak.
        assert!(worst <= 1e-3 * peak, "kernel {kernel:?}: worst {worst}, peak {peak}");
        assert_eq!(argmax(&vol), argmax(&truth), "kernel {kernel:?}: the brightest voxel moved");
    }
}

#[test]
fn band_limited_kernels_match_the_band_limited_reference() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 13);
    let rf = rf_of(&seq, &phantom, -30.0);
    let params = BeamformParams { threads: 2, envelope_fwhm_mm: 0.4, ..BeamformParams::default() };
    let lattice = Grid { origin_mm: ProbeMm([-1.35, -0.6, 23.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [8, 6, 12], _reserved: 0 };
    let columns = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 5, 12]);
    for (grid, kernels) in [(lattice, vec![Kernel::Lattice]), (columns, kernels())] {
        let truth = reference::beamform(&seq, &grid, &params, &rf);
        for kernel in kernels {
            let (_, vol) = formed(&seq, grid, &BeamformParams { kernel, ..params.clone() }, &rf);
            let (worst, peak) = worst_and_peak(&truth, &vol);
            assert!(worst <= 1e-3 * peak, "kernel {kernel:?}: worst {worst}, peak {peak}");
        }
    }
}

#[test]
fn band_limiting_lengthens_a_points_envelope_in_depth_to_what_was_asked() {
    let seq = sequence();
    let p = [0.15f32, -0.3, 25.0];
    let rf = rf_of(&seq, &points(&[p]), -60.0);
    // A column of fine depth steps through the point.
    let grid = Grid { origin_mm: ProbeMm([0.15, -0.3, 24.0]), spacing_mm: [0.3, 0.3, 0.01], dims: [1, 1, 201], _reserved: 0 };
    for (fwhm, expect) in [(0.0, 0.12), (0.4, 0.4), (0.8, 0.8)] {
        let params = BeamformParams { threads: 1, envelope_fwhm_mm: fwhm, kernel: Kernel::Lattice, ..BeamformParams::default() };
        let plan = BeamformPlan::new(&seq, grid, &params).unwrap();
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; grid.len()];
        plan.beamform(&rf, &mut scratch, &mut vol).unwrap();
        let peak = vol.iter().cloned().fold(0f32, f32::max);
        let width = vol.iter().filter(|&&v| v >= 0.5 * peak).count() as f64 * 0.01;
        assert!((width - expect).abs() < 0.25 * expect, "asked {fwhm} mm: envelope {width} mm long, expected about {expect}");
    }
}

#[test]
fn the_lattice_kernel_is_exact_on_lattice_voxels() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 12);
    let rf = rf_of(&seq, &phantom, -30.0);
    // Voxels on element positions (pitch 0.3 mm, elements at x = +-0.15 +
    // 0.3 k, y = 0.3 k), reaching past the aperture on one side.
    let grid = Grid { origin_mm: ProbeMm([-1.35, 3.9, 22.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [9, 8, 20], _reserved: 0 };
    let params = BeamformParams { threads: 2, kernel: Kernel::Lattice, ..BeamformParams::default() };
    let truth = reference::beamform(&seq, &grid, &params, &rf);
    let (_, vol) = formed(&seq, grid, &params, &rf);
    let (worst, peak) = worst_and_peak(&truth, &vol);
    assert!(worst <= 1e-3 * peak, "worst {worst}, peak {peak}");
}

/// Grids finer than the pitch (a half, a third) and grids on the pitch
/// but off the element positions are sub-lattices of it: the lattice
/// kernel forms them, as exactly as it forms the lattice's own voxels,
/// for delay-and-sum, CoV and AM contrast.
#[test]
fn the_lattice_kernel_is_exact_on_grids_finer_than_the_pitch_and_off_it() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 14);
    let rf = rf_of(&seq, &phantom, -30.0);
    let grids = [
        Grid { origin_mm: ProbeMm([-0.52, 0.37, 24.6]), spacing_mm: [0.1, 0.1, 0.1], dims: [13, 11, 9], _reserved: 0 },
        Grid { origin_mm: ProbeMm([0.9, -1.0, 25.1]), spacing_mm: [0.15, 0.1, 0.2], dims: [9, 10, 6], _reserved: 0 },
        Grid { origin_mm: ProbeMm([-1.28, 0.07, 23.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [8, 6, 10], _reserved: 0 },
    ];
    for grid in grids {
        for (what, params) in [
            ("das", BeamformParams { threads: 2, ..BeamformParams::default() }),
            ("cov", BeamformParams { threads: 2, beamformer: Beamformer::Cov, envelope_fwhm_mm: 0.2, ..BeamformParams::default() }),
            ("am", BeamformParams { threads: 2, contrast: Contrast::AmplitudeModulation, ..BeamformParams::default() }),
        ] {
            let truth = reference::beamform(&seq, &grid, &params, &rf);
            let (engine, vol) = formed(&seq, grid, &params, &rf);
            assert_eq!(engine, Engine::Lattice, "auto takes the lattice for {:?} mm", grid.spacing_mm);
            let (worst, peak) = worst_and_peak(&truth, &vol);
            eprintln!("{what} on {:?} mm from {:?}: worst {:.1e} of the peak", grid.spacing_mm, grid.origin_mm.0, worst / peak);
            assert!(worst <= 1e-3 * peak, "{what}, {:?}: worst {worst}, peak {peak}", grid.spacing_mm);
        }
    }
    // A spacing that is no whole part of the pitch stays with the columns.
    let grid = Grid { spacing_mm: [0.12, 0.1, 0.1], ..grids[0] };
    assert_ne!(BeamformPlan::new(&seq, grid, &BeamformParams::default()).unwrap().engine(), Engine::Lattice);
}

#[test]
fn auto_picks_the_lattice_for_a_plane_wave_and_refuses_it_when_steered() {
    let seq = sequence();
    let grid = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.4; 3], [8, 8, 8]);
    assert_ne!(BeamformPlan::new(&seq, grid, &BeamformParams::default()).unwrap().engine(), Engine::Lattice, "0.4 mm voxels are off the lattice");
    let e = BeamformPlan::new(&seq, grid, &BeamformParams { kernel: Kernel::Lattice, ..BeamformParams::default() }).err().unwrap();
    assert!(e.to_string().contains("not the element pitch or a whole part of it"), "{e}");
    let grid = lattice_grid(&seq, 0, ProbeMm([0.1, 0.0, 25.0]), [3.0, 3.0, 3.2], 0.4).unwrap();
    assert_eq!(grid.dims, [10, 10, 8]);
    assert_eq!(BeamformPlan::new(&seq, grid, &BeamformParams::default()).unwrap().engine(), Engine::Lattice);
    let mut steered = seq.clone();
    for e in &mut steered.events {
        e.plane_wave_angles_rad = [0.1, 0.0];
    }
    assert_ne!(BeamformPlan::new(&steered, grid, &BeamformParams::default()).unwrap().engine(), Engine::Lattice);
    let e = BeamformPlan::new(&steered, grid, &BeamformParams { kernel: Kernel::Lattice, ..BeamformParams::default() }).err().unwrap();
    assert!(e.to_string().contains("steered"), "{e}");
}

#[test]
fn the_landmark_is_located_in_the_full_view() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let mut phantom_cfg = cfg.phantom.clone();
    phantom_cfg.landmark_position_mm = [1.7, -2.2, 23.0];
    let phantom = Phantom::generate(&phantom_cfg, &seq.probe, [20.0, 0.0, 0.0], 45.0, 2);
    let rf = rf_of(&seq, &phantom, -30.0);
    let grid = Grid::spanning(ProbeMm([-10.0, -10.0, 3.0]), ProbeMm([10.0, 10.0, 45.0]), 0.4);
    let plan = BeamformPlan::new(&seq, grid, &BeamformParams { threads: 2, ..BeamformParams::default() }).unwrap();
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform(&rf, &mut scratch, &mut vol).unwrap();
    let l = locate::find_landmark(&vol, &grid).unwrap();
    for a in 0..3 {
        assert!((l.centre.0[a] - phantom_cfg.landmark_position_mm[a]).abs() < 0.3, "axis {a}: {:?}", l.centre);
    }
}

#[test]
fn bad_input_is_refused_with_what_is_wrong() {
    let seq = sequence();
    let grid = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.4; 3], [8, 8, 8]);
    let plan = BeamformPlan::new(&seq, grid, &BeamformParams::default()).unwrap();
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    let e = plan.beamform(&[0i16; 100], &mut scratch, &mut vol).unwrap_err();
    assert!(e.to_string().contains("its sequence needs"), "{e}");
    let e = plan.beamform(&vec![0i16; seq.frame_len()], &mut scratch, &mut vol[..10]).unwrap_err();
    assert!(e.to_string().contains("grid has 512"), "{e}");
    let above = Grid::centred(ProbeMm([0.0, 0.0, 1.0]), [0.4; 3], [8, 8, 8]);
    assert!(BeamformPlan::new(&seq, above, &BeamformParams::default()).is_err());
    // A one-event sequence (1024 channels, no multiplexer) has no event 3.
    let mut cfg = Pipeline::default();
    (cfg.scanner.channels, cfg.sequence.kind) = (1024, wire::config::SequenceKind::BMode);
    let direct = acquire::Plan::new(&cfg).unwrap().sequence;
    let e = BeamformPlan::new(&direct, grid, &BeamformParams { event: 3, ..BeamformParams::default() }).err().unwrap();
    assert!(e.to_string().contains("event 3 does not exist"), "{e}");
    // Contrast needs the amplitude-modulation halves.
    cfg.scanner.channels = 256;
    let bmode = acquire::Plan::new(&cfg).unwrap().sequence;
    let e = BeamformPlan::new(&bmode, grid, &BeamformParams { contrast: beamform::Contrast::AmplitudeModulation, ..BeamformParams::default() }).err().unwrap();
    assert!(e.to_string().contains("sequence.kind = \"am\""), "{e}");
}
