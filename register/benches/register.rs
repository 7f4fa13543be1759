//! Per-frame cost of registration at the project's real size.
//!
//! 31^3 voxels at 0.4 mm, a bright 1 mm ball in weak speckle, one thread.
//! Inputs are rendered before timing; each case prints one line with the
//! median (and 10th/90th percentiles) of many runs, for docs/BENCHMARKS.md.
//! The budget at 85 Hz is 11.8 ms per frame for the whole pipeline; the
//! targets here are 1.5 ms warm and 6 ms with the global search.
//!
//! Run: `cargo bench -p register`.

use std::hint::black_box;
use std::time::Instant;

use register::{GlobalSearch, RegisterParams, TranslationTracker, synth};

const DIMS: [usize; 3] = [31, 31, 31];
const SPACING_MM: [f64; 3] = [0.4, 0.4, 0.4];
const RUNS: usize = 400;

fn report(name: &str, mut f: impl FnMut() -> u32) {
    for _ in 0..20 {
        f(); // warm caches and the branch predictor
    }
    let mut ms = Vec::with_capacity(RUNS);
    let mut iterations = 0;
    for _ in 0..RUNS {
        let start = Instant::now();
        iterations = f();
        ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    let pct = |p: usize| ms[(ms.len() - 1) * p / 100];
    println!("register {name:<36} median {:7.3} ms  p10 {:7.3}  p90 {:7.3}  ({RUNS} runs, {iterations} GN iterations)", pct(50), pct(10), pct(90));
}

fn main() {
    let scene = synth::ball_in_speckle(42, DIMS, SPACING_MM, 5.0);
    let reference = scene.render(DIMS, SPACING_MM, [0.0; 3]);
    // Frame-to-frame motion at 5 mm/s and 85 Hz is 0.06 mm; warm start from
    // the previous frame's answer.
    let previous_mm = [0.52, -0.31, 0.20];
    let small = scene.render(DIMS, SPACING_MM, [0.58, -0.33, 0.17]);
    // 8 and 5 voxels: needs the global search.
    let large = scene.render(DIMS, SPACING_MM, [3.27, -1.96, 0.13]);

    let mut tracker = TranslationTracker::new(&reference, DIMS, SPACING_MM, RegisterParams::default()).unwrap();
    report("warm GN, small shift", || {
        let e = tracker.estimate(black_box(&small), Some(previous_mm)).unwrap();
        assert!(!e.used_global_search);
        e.iterations
    });
    report("cold (global + GN), 8/5 voxel shift", || {
        let e = tracker.estimate(black_box(&large), None).unwrap();
        assert!(e.used_global_search && e.converged);
        e.iterations
    });
    report("global only (phase correlation)", || {
        black_box(tracker.global_estimate(black_box(&large)).unwrap());
        0
    });

    // Worst case: the target is gone (independent speckle). The warm run
    // fails, the global search runs, and both refinements may use all their
    // iterations.
    let gone = synth::ball_in_speckle(43, DIMS, SPACING_MM, 13.0).render(DIMS, SPACING_MM, [12.0, 0.0, 0.0]);
    report("decorrelated, warm (worst case)", || {
        let e = tracker.estimate(black_box(&gone), Some(previous_mm)).unwrap();
        assert!(e.confidence < 0.5);
        e.iterations
    });

    let always = RegisterParams { global_search: GlobalSearch::Always, ..RegisterParams::default() };
    let mut tracker = TranslationTracker::new(&reference, DIMS, SPACING_MM, always).unwrap();
    report("warm + forced global, small shift", || tracker.estimate(black_box(&small), Some(previous_mm)).unwrap().iterations);

    let start = Instant::now();
    let plans = 20;
    for _ in 0..plans {
        black_box(TranslationTracker::new(&reference, DIMS, SPACING_MM, RegisterParams::default()).unwrap());
    }
    println!("register {:<36} mean   {:7.3} ms  ({plans} runs)", "plan (new, once per reference)", start.elapsed().as_secs_f64() * 1e3 / plans as f64);
}
