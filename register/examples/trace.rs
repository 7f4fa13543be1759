use register::*;
fn main() {
    let dims = [31, 31, 31];
    let sp = [0.4; 3];
    let seed = 0;
    let scene = synth::ball_in_speckle(seed, dims, sp, 6.0);
    let r = scene.render(dims, sp, [0.0; 3]);
    let d = [0.0631319071751224, 0.22075611248927585, -0.5240998046049725];
    let m = scene.render(dims, sp, [d[0] * 0.4, d[1] * 0.4, d[2] * 0.4]);
    let mut t = TranslationTracker::new(&r, dims, sp, Params { global_search: GlobalSearch::Never, ..Params::default() }).unwrap();
    let e = t.estimate(&m, Some([0.0, 0.0, -0.2])).unwrap();
    println!("{e:?}");
    for z in [-0.6, -0.55, -0.53, -0.524, -0.51, -0.5, -0.49, -0.45] {
        println!("z {z}: ssd {:?}", reference::mean_ssd(&r, &m, dims, [d[0], d[1], z]));
    }
}
