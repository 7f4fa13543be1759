use register::*;
fn main() {
    let dims = [31, 31, 31];
    let sp = [0.4; 3];
    for kind in ["ball", "speckle"] {
        let mut errs = vec![];
        let mut nonconv = 0;
        for seed in 0..150u64 {
            let scene = if kind == "ball" { synth::ball_in_speckle(seed, dims, sp, 2.0) } else { synth::band_limited_speckle(seed, dims, sp, 2.0) };
            let r = scene.render(dims, sp, [0.0; 3]);
            let mut rng = synth::Rng::new(seed + 1000);
            let d = [rng.range(-2.0, 2.0), rng.range(-2.0, 2.0), rng.range(-2.0, 2.0)];
            let m = scene.render(dims, sp, [d[0] * 0.4, d[1] * 0.4, d[2] * 0.4]);
            let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
            let e = t.estimate(&m, None).unwrap();
            if !e.converged { nonconv += 1; }
            let err = (0..3).map(|a| (e.displacement_mm[a] / 0.4 - d[a]).abs()).fold(0.0, f64::max);
            errs.push((err, seed, d));
        }
        errs.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
        let n = errs.len();
        println!("{kind}: median {:.4} p95 {:.4} max {:.4} ({:?}) nonconv {nonconv}", errs[n/2].0, errs[n*95/100].0, errs[n-1].0, errs[n-1]);
    }
    let d = [0.37, -0.21, 0.12];
    for seed in 0..5 {
        for kind in ["ball", "speckle"] {
            let scene = if kind == "ball" { synth::ball_in_speckle(seed, dims, sp, 2.0) } else { synth::band_limited_speckle(seed, dims, sp, 2.0) };
            let r = scene.render(dims, sp, [0.0; 3]);
            let m = scene.render(dims, sp, [d[0] * 0.4, d[1] * 0.4, d[2] * 0.4]);
            let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
            let e = t.estimate(&m, None).unwrap();
            let ev: Vec<f64> = (0..3).map(|a| e.displacement_mm[a] / 0.4 - d[a]).collect();
            let bf = brute_force_ssd(&r, &m, dims, sp, SearchWindow { radius_voxels: 1, final_step_voxels: 0.005, min_overlap_fraction: 0.3 }).unwrap();
            let bv: Vec<f64> = (0..3).map(|a| bf[a] / 0.4 - d[a]).collect();
            println!("{kind} {seed}: gn err {ev:.4?} bf err {bv:.4?}");
        }
    }
}
