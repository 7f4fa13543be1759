use register::*;
fn main() {
    let dims = [31, 31, 31];
    let sp = [0.4; 3];
    for kind in ["ball", "speckle"] {
        let mut worst_gn: f64 = 0.0;
        let mut worst_pc: f64 = 0.0;
        let mut minconf: f64 = 1.0;
        let mut maxit = 0;
        for seed in 0..20u64 {
            let scene = if kind == "ball" { synth::ball_in_speckle(seed, dims, sp, 6.0) } else { synth::band_limited_speckle(seed, dims, sp, 6.0) };
            let r = scene.render(dims, sp, [0.0; 3]);
            let mut rng = synth::Rng::new(seed + 100);
            let d = [rng.range(-2.0, 2.0), rng.range(-2.0, 2.0), rng.range(-2.0, 2.0)];
            let m = scene.render(dims, sp, [d[0] * 0.4, d[1] * 0.4, d[2] * 0.4]);
            let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
            let e = t.estimate(&m, None).unwrap();
            let g = t.global_estimate(&m).unwrap();
            let err = (0..3).map(|a| (e.displacement_mm[a] / 0.4 - d[a]).abs()).fold(0.0, f64::max);
            let gerr = (0..3).map(|a| (g[a] / 0.4 - d[a]).abs()).fold(0.0, f64::max);
            worst_gn = worst_gn.max(err);
            worst_pc = worst_pc.max(gerr);
            minconf = minconf.min(e.confidence);
            maxit = maxit.max(e.iterations);
            if err > 0.03 { println!("{kind} seed {seed} d {d:?} err {err:.4} pc {gerr:.3} {e:?}"); }
        }
        println!("{kind}: worst gn {worst_gn:.4} vox, worst pc {worst_pc:.3}, min conf {minconf:.3}, max it {maxit}");
        // large shifts
        for (seed, d) in [(1u64, [8.0, 5.0, 0.0]), (2, [-12.0, 0.0, 3.0]), (3, [0.0, 12.0, -12.0]), (4, [10.0, -10.0, 6.0])] {
            let scene = if kind == "ball" { synth::ball_in_speckle(seed, dims, sp, 6.0) } else { synth::band_limited_speckle(seed, dims, sp, 6.0) };
            let r = scene.render(dims, sp, [0.0; 3]);
            let m = scene.render(dims, sp, [d[0] * 0.4, d[1] * 0.4, d[2] * 0.4]);
            let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
            let e = t.estimate(&m, None).unwrap();
            let g = t.global_estimate(&m).unwrap();
            println!("{kind} large {d:?}: est {:?} pc {:?} conf {:.3} conv {} it {}", e.displacement_mm.map(|v| (v / 0.4 * 1000.0).round() / 1000.0), g.map(|v| (v / 0.4 * 100.0).round() / 100.0), e.confidence, e.converged, e.iterations);
        }
        // decorrelated
        for seed in 0..5u64 {
            let scene = if kind == "ball" { synth::ball_in_speckle(seed, dims, sp, 12.0) } else { synth::band_limited_speckle(seed, dims, sp, 12.0) };
            let other = if kind == "ball" { synth::ball_in_speckle(seed + 50, dims, sp, 12.0) } else { synth::band_limited_speckle(seed + 50, dims, sp, 12.0) };
            let r = scene.render(dims, sp, [0.0; 3]);
            let m1 = other.render(dims, sp, [0.0; 3]);
            let m2 = scene.render(dims, sp, [12.0, 0.0, 0.0]);
            let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
            let e1 = t.estimate(&m1, None).unwrap();
            let e2 = t.estimate(&m2, None).unwrap();
            let e3 = t.estimate(&m2, Some([0.0; 3])).unwrap();
            println!("{kind} decorrelated: independent {:.3} moved-out {:.3} warm {:.3} (disp {:?})", e1.confidence, e2.confidence, e3.confidence, e2.displacement_mm);
        }
    }
    // timing
    let scene = synth::ball_in_speckle(5, dims, sp, 6.0);
    let r = scene.render(dims, sp, [0.0; 3]);
    let m = scene.render(dims, sp, [0.12, -0.08, 0.05]);
    let mut t = TranslationTracker::new(&r, dims, sp, Params::default()).unwrap();
    for (name, init) in [("warm", Some([0.1, -0.1, 0.0])), ("cold", None)] {
        let mut v = vec![];
        let mut it = 0;
        for _ in 0..200 { let s = std::time::Instant::now(); let e = t.estimate(&m, init).unwrap(); v.push(s.elapsed().as_secs_f64()*1e3); it = e.iterations; }
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!("{name}: median {:.3} ms it {it}", v[100]);
    }
    let mut v = vec![];
    for _ in 0..200 { let s = std::time::Instant::now(); t.global_estimate(&m).unwrap(); v.push(s.elapsed().as_secs_f64()*1e3); }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("global: median {:.3} ms", v[100]);
}
