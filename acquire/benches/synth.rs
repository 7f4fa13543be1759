//! Frames per second of the RF synthesis for the default scene and sequence
//! (the Vermon 1024 through 256 channels, amplitude modulation: 12 events a
//! volume; the crossed-channels phantom with its bubbles), on one core and
//! on two, and for the B-mode-only sequence. The scanner's budget is one
//! frame interval, 11.8 ms at 85 Hz, shared with beamforming on this
//! machine.

use acquire::Scanner;
use std::time::Instant;
use wire::config::Pipeline;
use wire::{Pose, WorldMm};

fn median_ms(cfg: &Pipeline, threads: usize) -> (f64, Scanner) {
    let mut scanner = Scanner::plan(cfg).expect("pipeline plans");
    let mut rf = vec![0i16; scanner.frame_len()];
    let pose = Pose::at(WorldMm::ZERO);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let mut times = Vec::new();
    pool.install(|| {
        for k in 0..40u64 {
            let t = Instant::now();
            scanner.acquire(k, 3.0 + k as f64 / 85.0, &pose, WorldMm::ZERO, &mut rf).unwrap();
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    });
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], scanner)
}

fn main() {
    let am = Pipeline::default();
    let mut bmode = Pipeline::default();
    bmode.sequence.kind = "bmode".into();
    let mut window = Pipeline::default();
    (window.sequence.receive_start_mm, window.sequence.depth_mm) = (17.0, 33.0);
    for (name, cfg) in [("am (default)", &am), ("am, receive window 17-33 mm", &window), ("bmode", &bmode)] {
        let (one, _) = median_ms(cfg, 1);
        let (two, scanner) = median_ms(cfg, 2);
        let s = &scanner.sequence;
        println!(
            "synth {name}: {one:.2} ms per frame on 1 thread ({:.0} frames/s), {two:.2} ms on 2 ({:.0} frames/s); {} events x {} channels x {} samples = {:.1} MB, {} scatterers ({} in the last sub-aperture's reach), {} bubbles",
            1e3 / one,
            1e3 / two,
            s.events.len(),
            s.n_channels,
            s.n_samples,
            s.frame_len() as f64 * 2e-6,
            scanner.phantom.len(),
            scanner.synth.echoes_last_frame(),
            scanner.phantom.bubble_count(),
        );
    }
}
