//! The CoV beamformer, the band-limited interpolation and IQ input: each
//! fast kernel against the slow reference, and each against what it is
//! for (a narrower point, a truer delay, the same image from IQ as from RF).

use acquire::phantom::Phantom;
use acquire::synth::Synthesiser;
use beamform::analytic::demodulate;
use beamform::lattice::lattice_grid;
use beamform::{BeamformParams, BeamformPlan, Kernel, reference};
use beamform::{Beamformer, Channels, Input, Interpolation};
use wire::config::Pipeline;
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

fn sequence() -> SequenceDescriptor {
    acquire::Plan::new(&Pipeline::default()).unwrap().sequence
}

fn rf_of(seq: &SequenceDescriptor, phantom: &Phantom, noise_db: f64, seed: u64) -> Vec<i16> {
    let mut cfg = Pipeline::default();
    cfg.scanner.channel_noise_db = noise_db;
    let mut s = Synthesiser::plan(seq, &cfg.scanner, &cfg.phantom, seed);
    let mut rf = vec![0i16; seq.frame_len()];
    s.synthesise(phantom, acquire::synth::FrameMotion::at_rest(ProbeMm::ZERO), 0, &mut rf);
    rf
}

fn column_kernels() -> Vec<Kernel> {
    let mut k = vec![Kernel::Portable];
    if beamform::best_column_kernel() != Kernel::Portable {
        k.push(beamform::best_column_kernel());
    }
    k
}

fn run(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, rf: &[i16]) -> Vec<f32> {
    let plan = BeamformPlan::new(seq, grid, params).unwrap();
    assert!(params.kernel == Kernel::Auto || plan.engine().name() == params.kernel.name());
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform(rf, &mut scratch, &mut vol).unwrap();
    vol
}

fn worst_error(a: &[f32], b: &[f32]) -> (f32, f32) {
    let peak = a.iter().cloned().fold(0f32, f32::max);
    (a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max), peak)
}

fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().map(|&v| v as f64).sum::<f64>() / n, b.iter().map(|&v| v as f64).sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa * bb).sqrt()
}

#[test]
fn cov_kernels_match_the_reference_on_a_phantom() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 21);
    let rf = rf_of(&seq, &phantom, -30.0, 3);
    let params = BeamformParams { threads: 2, beamformer: Beamformer::Cov, ..BeamformParams::default() };
    let lattice = Grid { origin_mm: ProbeMm([-1.35, -0.6, 23.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [8, 6, 12], _reserved: 0 };
    let columns = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 5, 12]);
    for (grid, kernels) in [(lattice, vec![Kernel::Lattice]), (columns, column_kernels())] {
        let truth = reference::beamform(&seq, &grid, &params, &rf);
        let das = reference::beamform(&seq, &grid, &BeamformParams { beamformer: Beamformer::Das, ..params.clone() }, &rf);
        assert!(truth.iter().zip(&das).any(|(c, d)| (c - d).abs() > 0.1 * d), "CoV must differ from DAS");
        for kernel in kernels {
            let vol = run(&seq, grid, &BeamformParams { kernel, ..params.clone() }, &rf);
            let (worst, peak) = worst_error(&truth, &vol);
            // A ratio of differences of sums: f32 sums and fixed-point delays
            // give 0.5 % of the peak at worst.
            assert!(worst <= 5e-3 * peak, "kernel {kernel:?}: worst {worst}, peak {peak}");
        }
    }
}

/// -6 dB width along x of a profile, in voxels, by linear interpolation.
fn width_at_half(profile: &[f32]) -> f64 {
    let (peak_at, &peak) = profile.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
    let half = 0.5 * peak;
    let edge = |step: isize| {
        let mut i = peak_at as isize;
        while i + step >= 0 && ((i + step) as usize) < profile.len() && profile[(i + step) as usize] > half {
            i += step;
        }
        let (a, b) = (profile[i as usize], profile.get((i + step) as usize).copied().unwrap_or(0.0));
        i as f64 + step as f64 * ((a - half) / (a - b).max(1e-12)) as f64
    };
    edge(1) - edge(-1)
}

#[test]
fn cov_narrows_a_bubble_and_darkens_what_is_not_one() {
    // Two bubbles 1.2 mm apart laterally in channel noise, on a fine line.
    let seq = sequence();
    let (a, b) = ([-0.6f32, 0.3, 24.0], [0.6f32, 0.3, 24.0]);
    let rf = rf_of(&seq, &Phantom::points(&[a, b]), -20.0, 8);
    let line = Grid { origin_mm: ProbeMm([-4.0, 0.3, 24.0]), spacing_mm: [0.02, 0.3, 0.1], dims: [401, 1, 1], _reserved: 0 };
    let das = run(&seq, line, &BeamformParams { threads: 2, ..BeamformParams::default() }, &rf);
    let cov = run(&seq, line, &BeamformParams { threads: 2, beamformer: Beamformer::Cov, ..BeamformParams::default() }, &rf);
    // Around bubble a: voxels -1.2 .. 0 mm.
    let (wa_das, wa_cov) = (width_at_half(&das[140..201]) * 0.02, width_at_half(&cov[140..201]) * 0.02);
    assert!(wa_cov < 0.8 * wa_das, "-6 dB width: CoV {wa_cov:.3} mm, DAS {wa_das:.3} mm");
    // Far from both (beyond 2 mm): the side lobes and the noise.
    let off = |v: &[f32]| {
        let peak = v.iter().cloned().fold(0f32, f32::max);
        let far: Vec<f32> = v[..50].iter().chain(&v[351..]).map(|x| x / peak).collect();
        far.iter().sum::<f32>() / far.len() as f32
    };
    let (off_das, off_cov) = (off(&das), off(&cov));
    assert!(off_cov < 0.3 * off_das, "mean level away from the bubbles, of the peak: CoV {off_cov:.4}, DAS {off_das:.4}");
}

#[test]
fn sinc_interpolation_matches_its_reference_and_moves_the_image_little() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 5);
    let rf = rf_of(&seq, &phantom, -30.0, 4);
    let params = BeamformParams { threads: 2, interpolation: Interpolation::Sinc, ..BeamformParams::default() };
    let lattice = Grid { origin_mm: ProbeMm([-1.35, -0.6, 23.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [8, 6, 10], _reserved: 0 };
    let columns = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 5, 10]);
    for (grid, kernels) in [(lattice, vec![Kernel::Lattice]), (columns, column_kernels())] {
        let truth = reference::beamform(&seq, &grid, &params, &rf);
        for kernel in kernels {
            let vol = run(&seq, grid, &BeamformParams { kernel, ..params.clone() }, &rf);
            let (worst, peak) = worst_error(&truth, &vol);
            assert!(worst <= 1e-3 * peak, "kernel {kernel:?}: worst {worst}, peak {peak}");
        }
        // Linear interpolation's error is small after summing a thousand
        // channels: the two images agree closely.
        let linear = reference::beamform(&seq, &grid, &BeamformParams { interpolation: Interpolation::Linear, ..params.clone() }, &rf);
        assert!(correlation(&truth, &linear) > 0.99);
    }
}

#[test]
fn iq_channel_data_give_the_image_the_rf_gives() {
    let seq = sequence();
    let cfg = Pipeline::default();
    let phantom = Phantom::generate(&cfg.phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, 9);
    let rf = rf_of(&seq, &phantom, -30.0, 6);
    let fc = seq.probe.centre_frequency_hz;
    let iq_params = BeamformParams { threads: 2, input: Input::Iq { demodulation_hz: fc }, ..BeamformParams::default() };
    let lattice = lattice_grid(&seq, 0, ProbeMm([0.0, 0.0, 25.0]), [2.4, 1.8, 4.0], 0.4).unwrap();
    let columns = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 5, 10]);
    // Demodulated at fc and kept at 2 fc (half the RF's samples, the whole
    // band) and at fc (one sample a period: the low-pass cuts into the
    // band's edges and the image is a little softer in depth).
    // Band-limited to a 0.4 mm envelope (as the stage runs) too: a Gaussian
    // on the baseband instead of the RF's band-pass.
    for (decimation, agreement, envelope_fwhm_mm) in [(2, 0.98, 0.0), (4, 0.95, 0.0), (2, 0.98, 0.4), (4, 0.98, 0.4)] {
        let (iq_seq, iq) = demodulate(&seq, &rf, fc, decimation);
        let iq_params = BeamformParams { envelope_fwhm_mm, ..iq_params.clone() };
        for (grid, kernels) in [(lattice, vec![Kernel::Lattice]), (columns, column_kernels())] {
            let from_rf = run(&seq, grid, &BeamformParams { threads: 2, envelope_fwhm_mm, ..BeamformParams::default() }, &rf);
            let truth = reference::beamform_channels(&iq_seq, &grid, &iq_params, Channels::Iq(&iq));
            let r = correlation(&from_rf, &truth);
            assert!(r > agreement, "IQ at fs / {decimation}, envelope {envelope_fwhm_mm} mm: correlation with the RF image {r:.4}");
            for kernel in kernels {
                let plan = BeamformPlan::new(&iq_seq, grid, &BeamformParams { kernel, ..iq_params.clone() }).unwrap();
                let mut scratch = plan.scratch();
                let mut vol = vec![0f32; grid.len()];
                plan.beamform_iq(&iq, &mut scratch, &mut vol).unwrap();
                let (worst, peak) = worst_error(&truth, &vol);
                // The column kernels quantise IQ to i16 (peak 8000).
                assert!(worst <= 2e-3 * peak, "IQ at fs / {decimation}, kernel {kernel:?}: worst {worst}, peak {peak}");
                // The wrong form of data is refused, not misread.
                let e = plan.beamform(&rf, &mut scratch, &mut vol).unwrap_err().to_string();
                assert!(e.contains("made for IQ"), "{e}");
            }
        }
    }
    // Contrast from IQ: full - (A + B) composed on the complex samples (a
    // quadratic echo's residue lies at 0 and 2 fc, mostly outside an IQ
    // band around fc, so it is checked against the reference, not the RF).
    let (iq_seq, iq) = demodulate(&seq, &rf, fc, 2);
    let am = BeamformParams { contrast: beamform::Contrast::AmplitudeModulation, ..iq_params.clone() };
    let grid = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 6, 8]);
    let truth = reference::beamform_channels(&iq_seq, &grid, &am, Channels::Iq(&iq));
    let plan = BeamformPlan::new(&iq_seq, grid, &am).unwrap();
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform_iq(&iq, &mut scratch, &mut vol).unwrap();
    let (worst, peak) = worst_error(&truth, &vol);
    assert!(worst <= 2e-3 * peak, "AM contrast from IQ: worst {worst}, peak {peak}");
    // NaN in the data: refused with where.
    let mut bad = iq.clone();
    bad[1001] = f32::NAN;
    let e = plan.beamform_iq(&bad, &mut scratch, &mut vol).unwrap_err().to_string();
    assert!(e.contains("NaN value at sample 500"), "{e}");
}

#[test]
fn complex_voxels_are_the_magnitudes_phases_and_add_as_echoes_do() {
    // Two bubbles 0.3 mm apart, closer than the PSF: their images overlap.
    // (Each synthesis sets its own receive gain: the pair's frame is the
    // sum of the two, halved to stay in range.)
    let seq = sequence();
    let (rf_a, rf_b) = (rf_of(&seq, &Phantom::points(&[[0.0, 0.2, 25.0]]), -90.0, 3), rf_of(&seq, &Phantom::points(&[[0.3, 0.2, 25.05]]), -90.0, 4));
    let rf_ab: Vec<i16> = rf_a.iter().zip(&rf_b).map(|(x, y)| ((*x as i32 + *y as i32) / 2) as i16).collect();
    let grid = Grid::centred(ProbeMm([0.15, 0.2, 25.0]), [0.1; 3], [12, 7, 9]);
    for kernel in column_kernels() {
        for beamformer in [Beamformer::Das, Beamformer::Cov] {
            let params = BeamformParams { threads: 2, kernel, beamformer, ..BeamformParams::default() };
            let plan = BeamformPlan::new(&seq, grid, &params).unwrap();
            let mut scratch = plan.scratch();
            let mut complex = |rf: &[i16]| {
                let mut v = vec![[0f32; 2]; grid.len()];
                plan.beamform_complex(Channels::Rf(rf), &mut scratch, &mut v).unwrap();
                v
            };
            let (ca, cb, cab) = (complex(&rf_a), complex(&rf_b), complex(&rf_ab));
            let peak = cab.iter().map(|c| c[0].hypot(c[1])).fold(0f32, f32::max);
            // The two echoes add in the complex image (not in its magnitude).
            let worst = cab.iter().zip(ca.iter().zip(&cb)).map(|(s, (x, y))| (2.0 * s[0] - x[0] - y[0]).hypot(2.0 * s[1] - x[1] - y[1])).fold(0f32, f32::max);
            assert!(worst <= 0.01 * 2.0 * peak, "{kernel:?} {beamformer:?}: the pair's image departs from the sum of the two by {worst} (peak {peak})");
            let magnitude_sum = ca.iter().zip(&cb).map(|(x, y)| x[0].hypot(x[1]) + y[0].hypot(y[1])).fold(0f32, f32::max);
            assert!(
                magnitude_sum > 1.2 * 2.0 * peak || magnitude_sum < 0.8 * 2.0 * peak,
                "the two echoes should interfere: sum of magnitudes {magnitude_sum}, twice the pair's peak {}",
                2.0 * peak
            );
            if beamformer == Beamformer::Das {
                // Its magnitude is the DAS volume.
                let mut das = vec![0f32; grid.len()];
                plan.beamform(&rf_ab, &mut scratch, &mut das).unwrap();
                let worst = das.iter().zip(&cab).map(|(d, c)| (d - c[0].hypot(c[1])).abs()).fold(0f32, f32::max);
                assert!(worst <= 1e-4 * peak, "{kernel:?}: magnitude off the DAS by {worst} (peak {peak})");
            }
        }
    }
    // The lattice kernel sums magnitudes only: refused, with what to do.
    let lattice = lattice_grid(&seq, 0, ProbeMm([0.0, 0.0, 25.0]), [2.4, 1.8, 1.0], 0.1).unwrap();
    let plan = BeamformPlan::new(&seq, lattice, &BeamformParams { threads: 2, kernel: Kernel::Lattice, ..BeamformParams::default() }).unwrap();
    let e = plan.beamform_complex(Channels::Rf(&rf_ab), &mut plan.scratch(), &mut vec![[0f32; 2]; lattice.len()]).unwrap_err().to_string();
    assert!(e.contains("complex voxels") && e.contains("portable"), "{e}");
}
