//! Time to synthesise one RF frame of the default pipeline (the scanner's
//! budget is one frame interval, 11.8 ms at 85 Hz, on one core).

use acquire::Scanner;
use std::time::Instant;
use wire::config::Pipeline;
use wire::{Pose, WorldMm};

fn main() {
    let cfg = Pipeline::default();
    let mut scanner = Scanner::plan(&cfg).expect("default pipeline plans");
    let mut rf = vec![0i16; scanner.frame_len()];
    let pose = Pose::at(WorldMm::ZERO);
    let mut times = Vec::new();
    for k in 0..60u64 {
        let t = Instant::now();
        scanner.acquire(k, 3.0 + k as f64 / 85.0, &pose, &mut rf).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let in_view = scanner.phantom.len();
    println!(
        "synth: median {:.2} ms per frame ({} scatterers in the phantom, {} in view, {} elements, {} samples, {:.1} MB of RF)",
        times[times.len() / 2],
        in_view,
        scanner.synth.echoes_last_frame(),
        scanner.sequence.n_channels,
        scanner.sequence.n_samples,
        rf.len() as f64 * 2.0 / 1e6
    );
}
