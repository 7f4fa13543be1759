//! The crate's integration test: registration as the tracking stage uses it.
//!
//! Every case renders its volumes analytically at the true shift
//! ([`register::synth`]), so the truth is exact, and asserts the error, the
//! confidence or the error variant against a stated threshold. Shifts are
//! written in voxels (0.4 mm) because that is where the accuracy targets are.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use register::synth::{self, Scene, SplitMix64};
use register::{GlobalSearch, RegisterError, RegisterParams, SearchWindow, TranslationTracker, brute_force_ssd};

const DIMS: [usize; 3] = [31, 31, 31];
const SPACING: [f64; 3] = [0.4, 0.4, 0.4];

/// Sub-voxel accuracy target, voxels.
const SUBVOXEL_TOLERANCE: f64 = 0.05;
/// Accuracy target after a large shift found by the global search, voxels.
const LARGE_SHIFT_TOLERANCE: f64 = 0.1;

// --- allocation counting, per thread (tests run in parallel threads) -------

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn note_allocation() {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations() -> usize {
    ALLOCATIONS.with(|c| c.get())
}

// --- helpers ---------------------------------------------------------------

#[derive(Debug, Clone, Copy)]
enum Kind {
    /// The project's target: bright 1 mm ball in weak speckle.
    Ball,
    /// Band-limited speckle alone.
    Speckle,
}

fn scene(kind: Kind, seed: u64, margin_mm: f64) -> Scene {
    match kind {
        Kind::Ball => synth::ball_in_speckle(seed, DIMS, SPACING, margin_mm),
        Kind::Speckle => synth::band_limited_speckle(seed, DIMS, SPACING, margin_mm),
    }
}

fn to_mm(voxels: [f64; 3]) -> [f64; 3] {
    [voxels[0] * SPACING[0], voxels[1] * SPACING[1], voxels[2] * SPACING[2]]
}

/// Largest per-axis error, voxels.
fn error_voxels(displacement_mm: [f64; 3], truth_voxels: [f64; 3]) -> f64 {
    (0..3).map(|a| (displacement_mm[a] / SPACING[a] - truth_voxels[a]).abs()).fold(0.0, f64::max)
}

fn tracker(reference: &[f32]) -> TranslationTracker {
    TranslationTracker::new(reference, DIMS, SPACING, RegisterParams::default()).expect("valid reference")
}

fn random_shift(rng: &mut SplitMix64, max_voxels: f64) -> [f64; 3] {
    [rng.range(-max_voxels, max_voxels), rng.range(-max_voxels, max_voxels), rng.range(-max_voxels, max_voxels)]
}

// --- accuracy --------------------------------------------------------------

#[test]
fn known_subvoxel_shift_recovered_on_ball_and_speckle() {
    let truth = [0.37, -0.21, 0.12];
    for kind in [Kind::Ball, Kind::Speckle] {
        let s = scene(kind, 1, 2.0);
        let reference = s.render(DIMS, SPACING, [0.0; 3]);
        let moving = s.render(DIMS, SPACING, to_mm(truth));
        let mut t = tracker(&reference);
        for initial in [None, Some([0.0; 3])] {
            let e = t.estimate(&moving, initial).unwrap();
            let err = error_voxels(e.displacement_mm, truth);
            assert!(err < SUBVOXEL_TOLERANCE, "{kind:?} {initial:?}: error {err:.4} voxel, {e:?}");
            assert!(e.converged, "{kind:?}: {e:?}");
            assert!(e.confidence > 0.8, "{kind:?}: a good match must be confident: {e:?}");
        }
    }
}

#[test]
fn seeded_random_shifts_up_to_two_voxels_recovered() {
    for kind in [Kind::Ball, Kind::Speckle] {
        let mut rng = synth::rng(2024);
        for seed in 0..8 {
            let truth = random_shift(&mut rng, 2.0);
            let s = scene(kind, 100 + seed, 2.0);
            let reference = s.render(DIMS, SPACING, [0.0; 3]);
            let moving = s.render(DIMS, SPACING, to_mm(truth));
            let mut t = tracker(&reference);
            let cold = t.estimate(&moving, None).unwrap();
            let near = random_shift(&mut rng, 0.5);
            let warm_start = to_mm([truth[0] + near[0], truth[1] + near[1], truth[2] + near[2]]);
            let warm = t.estimate(&moving, Some(warm_start)).unwrap();
            for (how, e) in [("cold", cold), ("warm", warm)] {
                let err = error_voxels(e.displacement_mm, truth);
                assert!(err < SUBVOXEL_TOLERANCE, "{kind:?} seed {seed} {how} truth {truth:?}: {err:.4} voxel, {e:?}");
                assert!(e.confidence > 0.8, "{kind:?} seed {seed} {how}: {e:?}");
            }
            assert!(!warm.used_global_search, "a warm start this close needs no global search: {warm:?}");
        }
    }
}

#[test]
fn large_shift_found_by_global_search() {
    // 8 voxels on one axis and 5 on another, whole and fractional, both signs.
    let cases = [[8.0, 5.0, 0.0], [-7.65, 0.2, 5.3], [0.4, -8.3, -4.8]];
    for kind in [Kind::Ball, Kind::Speckle] {
        for (i, truth) in cases.into_iter().enumerate() {
            let s = scene(kind, 200 + i as u64, 4.0);
            let reference = s.render(DIMS, SPACING, [0.0; 3]);
            let moving = s.render(DIMS, SPACING, to_mm(truth));
            let e = tracker(&reference).estimate(&moving, None).unwrap();
            let err = error_voxels(e.displacement_mm, truth);
            assert!(e.used_global_search);
            assert!(err < LARGE_SHIFT_TOLERANCE, "{kind:?} {truth:?}: {err:.4} voxel, {e:?}");
            assert!(e.confidence > 0.8, "{kind:?} {truth:?}: {e:?}");
        }
    }
}

#[test]
fn shifts_of_forty_percent_found_in_either_sign() {
    // 12 voxels is 39% of 31.
    for truth in [[12.0, 0.0, 0.0], [0.0, -12.0, 0.0], [-11.6, 0.0, 11.7]] {
        let s = scene(Kind::Ball, 300, 7.0);
        let reference = s.render(DIMS, SPACING, [0.0; 3]);
        let moving = s.render(DIMS, SPACING, to_mm(truth));
        let e = tracker(&reference).estimate(&moving, None).unwrap();
        let err = error_voxels(e.displacement_mm, truth);
        assert!(err < LARGE_SHIFT_TOLERANCE, "{truth:?}: {err:.4} voxel, {e:?}");
    }
}

#[test]
fn warm_started_tracking_follows_a_breathing_trajectory() {
    // 10 mm-scale breathing is too big for one volume; 1.2 mm amplitude,
    // 4 s period, sampled at 85 Hz: a few hundredths of a voxel per frame.
    let s = scene(Kind::Ball, 400, 2.0);
    let reference = s.render(DIMS, SPACING, [0.0; 3]);
    let mut t = tracker(&reference);
    let mut previous = None;
    for frame in 0..40 {
        let phase = std::f64::consts::TAU * frame as f64 / 85.0 / 4.0 * 8.0; // sped up 8x
        let truth_mm = [1.2 * phase.sin(), 0.4 * phase.cos(), -0.6 * phase.sin()];
        let moving = s.render(DIMS, SPACING, truth_mm);
        let e = t.estimate(&moving, previous).unwrap();
        let truth = [truth_mm[0] / 0.4, truth_mm[1] / 0.4, truth_mm[2] / 0.4];
        let err = error_voxels(e.displacement_mm, truth);
        assert!(err < SUBVOXEL_TOLERANCE, "frame {frame}: {err:.4} voxel, {e:?}");
        if frame > 0 {
            assert!(!e.used_global_search && e.iterations <= 6, "frame {frame}: {e:?}");
        }
        previous = Some(e.displacement_mm);
    }
}

#[test]
fn non_cubic_volume_with_anisotropic_spacing() {
    // Catches any mix-up of axes or of voxels and millimetres.
    let dims = [27, 33, 24];
    let spacing = [0.5, 0.4, 0.3];
    let s = Scene::speckle(500, synth::typical_speckle(dims, spacing, 1.0, 2.0));
    let reference = s.render(dims, spacing, [0.0; 3]);
    for truth_mm in [[0.61, -0.23, 0.17], [-3.1, 1.7, 0.9]] {
        let moving = s.render(dims, spacing, truth_mm);
        let mut t = TranslationTracker::new(&reference, dims, spacing, RegisterParams::default()).unwrap();
        let e = t.estimate(&moving, None).unwrap();
        for a in 0..3 {
            let err = (e.displacement_mm[a] - truth_mm[a]).abs() / spacing[a];
            assert!(err < SUBVOXEL_TOLERANCE, "axis {a} {truth_mm:?}: {err:.4} voxel, {e:?}");
        }
    }
}

// --- the slow, obvious reference ------------------------------------------

/// Fast estimate vs brute-force SSD search, seeded.
///
/// Stated tolerance: 0.12 voxel on realistic speckle, 0.02 voxel on smooth
/// content (a 1 mm-sigma blob; envelope speckle is never smooth, its zeros
/// are kinks). The two do not minimise quite the same thing: under trilinear
/// interpolation the SSD minimum is pulled towards whole-voxel shifts (the
/// interpolated volume is smoothest half-way), while the inverse-compositional
/// fixed point is pushed slightly the other way; on this speckle the two
/// biases reach about 0.07 and 0.04 voxel with opposite signs. On smooth
/// content both vanish and the estimators must coincide.
#[test]
fn fast_estimate_agrees_with_brute_force_ssd() {
    let dims = [21, 21, 21];
    let window = SearchWindow { radius_voxels: 2, final_step_voxels: 0.005, min_overlap_fraction: 0.3 };
    let mut rng = synth::rng(77);
    for case in 0..8u64 {
        let smooth = case % 2 == 1;
        let s = if smooth {
            let centre_mm = to_mm(random_shift(&mut rng, 2.0));
            Scene::empty().with_ball(synth::Ball { centre_mm, sigma_mm: 1.0, peak: 1.0 })
        } else {
            Scene::speckle(600 + case, synth::typical_speckle(dims, SPACING, 1.0, 1.0))
        };
        let truth = random_shift(&mut rng, 1.8);
        let reference = s.render(dims, SPACING, [0.0; 3]);
        let moving = s.render(dims, SPACING, to_mm(truth));
        let slow = brute_force_ssd(&reference, &moving, dims, SPACING, window).unwrap();
        let mut t = TranslationTracker::new(&reference, dims, SPACING, RegisterParams::default()).unwrap();
        let fast = t.estimate(&moving, None).unwrap();
        let tolerance = if smooth { 0.02 } else { 0.12 };
        for a in 0..3 {
            let diff = (fast.displacement_mm[a] - slow[a]).abs() / SPACING[a];
            assert!(diff < tolerance, "case {case} axis {a}: fast {fast:?} slow {slow:?} truth {truth:?}");
        }
    }
}

// --- confidence ------------------------------------------------------------

#[test]
fn decorrelated_input_gives_low_confidence() {
    for seed in 0..3 {
        // Independent speckle: nothing in common.
        let a = scene(Kind::Speckle, 700 + seed, 2.0).render(DIMS, SPACING, [0.0; 3]);
        let b = scene(Kind::Speckle, 800 + seed, 2.0).render(DIMS, SPACING, [0.0; 3]);
        let mut t = tracker(&a);
        for initial in [None, Some([0.0; 3])] {
            let e = t.estimate(&b, initial).unwrap();
            assert!(e.confidence < 0.5, "independent speckle {seed} {initial:?}: {e:?}");
        }

        // The ball (and the tissue with it) moved 12 mm: out of the volume.
        let s = scene(Kind::Ball, 900 + seed, 13.0);
        let reference = s.render(DIMS, SPACING, [0.0; 3]);
        let gone = s.render(DIMS, SPACING, [12.0, 0.0, 0.0]);
        let mut t = tracker(&reference);
        for initial in [None, Some([0.0; 3])] {
            let e = t.estimate(&gone, initial).unwrap();
            assert!(e.confidence < 0.5, "ball moved out {seed} {initial:?}: {e:?}");
        }
    }
}

#[test]
fn confidence_is_zero_below_min_overlap() {
    let s = scene(Kind::Ball, 1000, 2.0);
    let reference = s.render(DIMS, SPACING, [0.0; 3]);
    let mut t = tracker(&reference);
    let (confidence, overlap) = t.confidence_at(&reference, to_mm([22.0, 0.0, 0.0])).unwrap();
    assert!(overlap < 0.3 && confidence == 0.0, "{confidence} {overlap}");
    let (confidence, overlap) = t.confidence_at(&reference, [0.0; 3]).unwrap();
    assert!(overlap == 1.0 && confidence > 0.999_99, "{confidence} {overlap}");
}

// --- bad input -------------------------------------------------------------

#[test]
fn mismatched_length_is_dims_mismatch() {
    let reference = scene(Kind::Speckle, 1, 0.0).render(DIMS, SPACING, [0.0; 3]);
    let e = TranslationTracker::new(&reference[1..], DIMS, SPACING, RegisterParams::default()).unwrap_err();
    assert!(matches!(e, RegisterError::DimsMismatch { expected_voxels: 29791, actual_voxels: 29790, .. }), "{e:?}");

    let mut t = tracker(&reference);
    let e = t.estimate(&reference[..1000], None).unwrap_err();
    assert!(matches!(e, RegisterError::DimsMismatch { actual_voxels: 1000, .. }), "{e:?}");
    let e = t.global_estimate(&[]).unwrap_err();
    assert!(matches!(e, RegisterError::DimsMismatch { .. }), "{e:?}");
}

#[test]
fn dims_below_four_is_too_small() {
    for dims in [[3, 31, 31], [31, 2, 31], [31, 31, 0]] {
        let n = dims.iter().product();
        let volume: Vec<f32> = (0..n).map(|i| (i % 7) as f32).collect();
        let e = TranslationTracker::new(&volume, dims, SPACING, RegisterParams::default()).unwrap_err();
        assert!(matches!(e, RegisterError::TooSmall { min_per_axis: 4, .. }), "{dims:?}: {e:?}");
    }
    // The smallest allowed size works.
    let dims = [4, 4, 4];
    let blob = synth::Ball { centre_mm: [0.1, -0.15, 0.05], sigma_mm: 0.5, peak: 1.0 };
    let volume = Scene::empty().with_ball(blob).render(dims, SPACING, [0.0; 3]);
    let made = TranslationTracker::new(&volume, dims, SPACING, RegisterParams::default());
    assert!(made.is_ok(), "{:?}", made.err());
}

#[test]
fn textureless_reference_is_flat() {
    let constant = vec![0.7f32; 29791];
    let e = TranslationTracker::new(&constant, DIMS, SPACING, RegisterParams::default()).unwrap_err();
    assert_eq!(e, RegisterError::FlatReference);

    // Texture along x and y only: the z shift cannot be measured.
    let mut sheets = vec![0.0f32; 29791];
    for (i, v) in sheets.iter_mut().enumerate() {
        let (ix, iy) = (i / (31 * 31), (i / 31) % 31);
        *v = ((ix as f32) * 0.7).sin() + ((iy as f32) * 0.4).cos();
    }
    let e = TranslationTracker::new(&sheets, DIMS, SPACING, RegisterParams::default()).unwrap_err();
    assert_eq!(e, RegisterError::FlatReference);
}

#[test]
fn non_finite_input_is_rejected() {
    let mut volume = scene(Kind::Speckle, 2, 0.0).render(DIMS, SPACING, [0.0; 3]);
    let mut t = tracker(&volume);
    let e = t.estimate(&volume, Some([f64::NAN, 0.0, 0.0])).unwrap_err();
    assert!(matches!(e, RegisterError::NonFinite { what: "initial_mm" }), "{e:?}");
    volume[100] = f32::INFINITY;
    let e = t.estimate(&volume, None).unwrap_err();
    assert!(matches!(e, RegisterError::NonFinite { what: "moving volume" }), "{e:?}");
    let e = TranslationTracker::new(&volume, DIMS, SPACING, RegisterParams::default()).unwrap_err();
    assert!(matches!(e, RegisterError::NonFinite { what: "reference volume" }), "{e:?}");
}

// --- the hot path ------------------------------------------------------------

#[test]
fn estimate_does_not_allocate() {
    let s = scene(Kind::Ball, 1100, 4.0);
    let reference = s.render(DIMS, SPACING, [0.0; 3]);
    let small = s.render(DIMS, SPACING, to_mm([0.3, -0.2, 0.1]));
    let large = s.render(DIMS, SPACING, to_mm([7.5, 4.0, -1.0]));
    let always = RegisterParams { global_search: GlobalSearch::Always, ..RegisterParams::default() };
    let mut t = TranslationTracker::new(&reference, DIMS, SPACING, always).unwrap();
    let before = allocations();
    let warm = t.estimate(&small, Some([0.1, -0.1, 0.0])).unwrap();
    let cold = t.estimate(&large, None).unwrap();
    let _ = t.global_estimate(&small).unwrap();
    let _ = t.confidence_at(&small, [0.0; 3]).unwrap();
    let during = allocations() - before;
    assert_eq!(during, 0, "the hot path allocated {during} times");
    // And the calls did real work.
    assert!(warm.used_global_search && cold.converged && error_voxels(cold.displacement_mm, [7.5, 4.0, -1.0]) < 0.1);
}
