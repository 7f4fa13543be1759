//! The GPU engine against the slow reference (and the CPU kernels), on
//! whatever adapter the machine has: in CI, Mesa's lavapipe, a real Vulkan
//! device in software (`.ci/run` installs it). No adapter is a failure
//! here, not a skip.

#![cfg(feature = "gpu")]

use acquire::phantom::Phantom;
use acquire::synth::{FrameMotion, Synthesiser};
use beamform::analytic::demodulate;
use beamform::{BeamformParams, BeamformPlan, Beamformer, Channels, Contrast, Device, Engine, Input, Interpolation, Kernel, reference};
use wire::config::{Pipeline, SequenceKind};
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

/// The pipeline's own sequence: AM, 256 channels multiplexed over 1024
/// elements (12 events a frame).
fn am_sequence() -> SequenceDescriptor {
    acquire::Plan::new(&Pipeline::default()).unwrap().sequence
}

/// One B-mode transmit read on all 1024 elements.
fn direct_sequence() -> SequenceDescriptor {
    let mut cfg = Pipeline::default();
    (cfg.scanner.channels, cfg.sequence.kind) = (1024, SequenceKind::BMode);
    acquire::Plan::new(&cfg).unwrap().sequence
}

fn rf_of(seq: &SequenceDescriptor, phantom: &Phantom, seed: u64, offset: ProbeMm) -> Vec<i16> {
    let mut cfg = Pipeline::default();
    cfg.scanner.channel_noise_db = -30.0;
    let mut s = Synthesiser::plan(seq, &cfg.scanner, &cfg.phantom, seed);
    let mut rf = vec![0i16; seq.frame_len()];
    s.synthesise(phantom, FrameMotion::at_rest(offset), 0, &mut rf);
    rf
}

fn phantom(seq: &SequenceDescriptor, seed: u64) -> Phantom {
    Phantom::generate(&Pipeline::default().phantom, &seq.probe, [20.0, 0.0, 0.0], 45.0, seed)
}

fn gpu_params(params: &BeamformParams) -> BeamformParams {
    BeamformParams { device: Device::Gpu, ..params.clone() }
}

/// The plan on the GPU; it must be there (lavapipe at least).
fn gpu_plan(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams) -> BeamformPlan {
    let plan = BeamformPlan::new(seq, grid, &gpu_params(params)).unwrap_or_else(|e| panic!("{e} (CI installs mesa-vulkan-drivers for lavapipe)"));
    assert_eq!(plan.engine(), Engine::Gpu);
    eprintln!("GPU adapter: {}", plan.adapter());
    plan
}

fn on_gpu(seq: &SequenceDescriptor, grid: Grid, params: &BeamformParams, rf: &[i16]) -> Vec<f32> {
    let plan = gpu_plan(seq, grid, params);
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform(rf, &mut scratch, &mut vol).unwrap();
    vol
}

/// The worst difference of `b` from `a`, as a share of `a`'s peak.
fn worst_of_peak(a: &[f32], b: &[f32]) -> f32 {
    let peak = a.iter().cloned().fold(0f32, f32::max);
    assert!(peak > 0.0);
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / peak
}

/// The bound: every voxel within 1e-3 of the reference's peak.
const WITHIN_OF_PEAK: f32 = 1e-3;

#[test]
fn the_gpu_matches_the_reference_for_das_cov_am_linear_and_sinc() {
    let (am, direct) = (am_sequence(), direct_sequence());
    let (rf_am, rf_direct) = (rf_of(&am, &phantom(&am, 21), 3, ProbeMm::ZERO), rf_of(&direct, &phantom(&direct, 22), 4, ProbeMm::ZERO));
    // A lateral lattice grid, a column grid off every lattice, and a
    // steeper one deeper down.
    let grids = [
        Grid { origin_mm: ProbeMm([-1.35, -0.6, 23.0]), spacing_mm: [0.3, 0.3, 0.4], dims: [8, 6, 12], _reserved: 0 },
        Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 5, 12]),
        Grid::centred(ProbeMm([-3.0, 2.1, 33.0]), [0.25, 0.5, 0.2], [7, 4, 9]),
    ];
    let base = BeamformParams { threads: 2, ..BeamformParams::default() };
    let cases: Vec<(&str, BeamformParams)> = vec![
        ("das", base.clone()),
        ("das, envelope 0.4 mm", BeamformParams { envelope_fwhm_mm: 0.4, ..base.clone() }),
        ("cov", BeamformParams { beamformer: Beamformer::Cov, ..base.clone() }),
        ("sinc", BeamformParams { interpolation: Interpolation::Sinc, ..base.clone() }),
        ("am contrast", BeamformParams { contrast: Contrast::AmplitudeModulation, ..base.clone() }),
        (
            "am contrast, cov, sinc",
            BeamformParams { contrast: Contrast::AmplitudeModulation, beamformer: Beamformer::Cov, interpolation: Interpolation::Sinc, ..base.clone() },
        ),
        ("tapered to 0.6, f-numbers 1.5 x 0.8", BeamformParams { taper_fraction: 0.6, f_number: [1.5, 0.8], ..base.clone() }),
    ];
    for (name, params) in &cases {
        for grid in grids {
            let mut sequences = vec![("AM, multiplexed", &am, &rf_am)];
            if params.contrast == Contrast::BMode {
                sequences.push(("B-mode, 1024 channels", &direct, &rf_direct));
            }
            for (which, seq, rf) in sequences {
                let truth = reference::beamform(seq, &grid, params, rf);
                let vol = on_gpu(seq, grid, params, rf);
                let worst = worst_of_peak(&truth, &vol);
                eprintln!("{name}, {which}, grid {:?}: worst {worst:.2e} of the peak", grid.dims);
                assert!(worst <= WITHIN_OF_PEAK, "{name}, {which}, grid {:?}: worst {worst:.2e} of the reference's peak", grid.dims);
            }
        }
    }
}

#[test]
fn the_gpu_beamforms_iq_and_complex_voxels_as_the_cpu_does() {
    let seq = am_sequence();
    let rf = rf_of(&seq, &phantom(&seq, 5), 6, ProbeMm::ZERO);
    let fc = seq.probe.centre_frequency_hz;
    let grid = Grid::centred(ProbeMm([0.1, 0.2, 25.0]), [0.4; 3], [6, 6, 10]);
    // IQ at 2 fc, B-mode and AM.
    let (iq_seq, iq) = demodulate(&seq, &rf, fc, 2);
    for contrast in [Contrast::BMode, Contrast::AmplitudeModulation] {
        let params = BeamformParams { input: Input::Iq { demodulation_hz: fc }, contrast, envelope_fwhm_mm: 0.4, ..BeamformParams::default() };
        let truth = reference::beamform_channels(&iq_seq, &grid, &params, Channels::Iq(&iq));
        let plan = gpu_plan(&iq_seq, grid, &params);
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; grid.len()];
        plan.beamform_iq(&iq, &mut scratch, &mut vol).unwrap();
        let worst = worst_of_peak(&truth, &vol);
        assert!(worst <= WITHIN_OF_PEAK, "IQ, {contrast:?}: worst {worst:.2e} of the reference's peak");
        let e = plan.beamform(&rf, &mut scratch, &mut vol).unwrap_err().to_string();
        assert!(e.contains("made for IQ"), "{e}");
    }
    // The complex sums: the CPU column kernel's, within its fixed point.
    let params = BeamformParams { kernel: Kernel::Portable, threads: 2, ..BeamformParams::default() };
    let complex = |plan: &BeamformPlan| {
        let mut scratch = plan.scratch();
        let mut out = vec![[0f32; 2]; grid.len()];
        plan.beamform_complex(Channels::Rf(&rf), &mut scratch, &mut out).unwrap();
        out
    };
    let cpu = complex(&BeamformPlan::new(&seq, grid, &params).unwrap());
    let gpu_plan = gpu_plan(&seq, grid, &params);
    let gpu = complex(&gpu_plan);
    let peak = cpu.iter().map(|[i, q]| i.hypot(*q)).fold(0f32, f32::max);
    let worst = cpu.iter().zip(&gpu).map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1])).fold(0f32, f32::max);
    assert!(worst <= 2e-3 * peak, "complex voxels: worst {:.2e} of the peak", worst / peak);
    // Their magnitudes are the magnitude volume.
    let magnitudes = on_gpu(&seq, grid, &params, &rf);
    for (c, m) in gpu.iter().zip(&magnitudes) {
        assert!((c[0].hypot(c[1]) - m).abs() <= 1e-5 * peak);
    }
}

#[test]
fn registration_on_gpu_volumes_finds_what_it_finds_on_cpu_volumes() {
    // The tracking cube of the stage, the phantom moved between frames.
    let seq = am_sequence();
    let cfg = Pipeline::default();
    let ph = phantom(&seq, 9);
    let centre = ProbeMm([0.0, 0.0, 25.0]);
    let aperture = wire::config::ReceiveAperture::All;
    let grid = beamform::grids::tracking_cube(&seq, 0, &cfg.beamform, aperture, centre);
    let params = BeamformParams { aperture, ..BeamformParams::from_config(&cfg.beamform).unwrap() };
    let cpu = BeamformPlan::new(&seq, grid, &params).unwrap();
    let gpu = gpu_plan(&seq, grid, &params);
    let volume = |plan: &BeamformPlan, rf: &[i16]| {
        let mut scratch = plan.scratch();
        let mut vol = vec![0f32; grid.len()];
        plan.beamform(rf, &mut scratch, &mut vol).unwrap();
        vol
    };
    let reference_rf = rf_of(&seq, &ph, 11, ProbeMm::ZERO);
    let dims = grid.dims_usize();
    let tracker = |vol: &[f32]| register::TranslationTracker::new(vol, dims, grid.spacing_mm, register::RegisterParams::default()).unwrap();
    let (mut on_cpu, mut on_gpu) = (tracker(&volume(&cpu, &reference_rf)), tracker(&volume(&gpu, &reference_rf)));
    for (k, shift) in [[0.35, -0.2, 0.1], [-0.8, 0.45, -0.3], [1.3, 0.9, 0.55]].into_iter().enumerate() {
        let rf = rf_of(&seq, &ph, 12 + k as u64, ProbeMm(shift));
        let a = on_cpu.estimate(&volume(&cpu, &rf), None).unwrap();
        let b = on_gpu.estimate(&volume(&gpu, &rf), None).unwrap();
        let apart = (0..3).map(|i| (a.displacement_mm[i] - b.displacement_mm[i]).powi(2)).sum::<f64>().sqrt();
        eprintln!("shift {shift:?} mm: CPU {:.4?}, GPU {:.4?}, {apart:.5} mm apart", a.displacement_mm, b.displacement_mm);
        assert!(apart <= 0.005, "shift {shift:?} mm: the estimates from CPU and GPU volumes are {apart:.4} mm apart");
    }
}

#[test]
fn a_lost_device_fails_every_later_frame_with_what_happened() {
    // A context of its own: losing the shared one would fail the other tests.
    let seq = direct_sequence();
    let rf = rf_of(&seq, &phantom(&seq, 2), 1, ProbeMm::ZERO);
    let grid = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.4; 3], [4, 4, 4]);
    let gpu = beamform::gpu::Gpu::open_own().unwrap();
    let plan = BeamformPlan::new_on(&seq, grid, &gpu_params(&BeamformParams::default()), gpu.clone()).unwrap();
    let mut scratch = plan.scratch();
    let mut vol = vec![0f32; grid.len()];
    plan.beamform(&rf, &mut scratch, &mut vol).unwrap();
    gpu.lose();
    for _ in 0..2 {
        let e = plan.beamform(&rf, &mut scratch, &mut vol).unwrap_err().to_string();
        assert!(e.starts_with("GPU: ") && e.contains("lost"), "{e}");
    }
}
