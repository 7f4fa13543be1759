//! Milliseconds per frame of the RF synthesis for the default scene (the
//! crossed-channels phantom with its bubbles) and the Vermon 1024 through
//! 256 channels: the paper's amplitude-modulation sequence (12 events a
//! volume) and the B-mode one (4), each over the full 0-45 mm record and
//! over the 17-33 mm receive window the pipelines use; on one thread (the
//! budget is stated in core-ms) and on two. Beside each AM case, the same
//! frames with every transmit's tissue at its own time
//! (`scanner.full_transmit_from_halves = false`), measured frame for frame
//! in turn with it, so that the ratio is free of the machine's drift. The
//! stage moves as the default profile says and the probe follows it, as
//! the arm does when it tracks: the landmark stays under the probe (a probe
//! left behind sees the landmark leave, and fewer echoes).

use acquire::Scanner;
use std::time::Instant;
use wire::Pose;
use wire::config::{Pipeline, SequenceKind};

const FRAMES: u64 = 80;

/// Median ms per frame of each scanner, frames taken in turn.
fn median_ms(scanners: &mut [Scanner], threads: usize) -> Vec<f64> {
    let mut rf: Vec<Vec<i16>> = scanners.iter().map(|s| vec![0i16; s.frame_len()]).collect();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let mut times = vec![Vec::new(); scanners.len()];
    pool.install(|| {
        for k in 0..FRAMES {
            for (i, s) in scanners.iter_mut().enumerate() {
                let t_s = 3.0 + k as f64 / 85.0;
                let (pose, velocity) = (Pose::at(s.stage.displacement(t_s)), s.stage.velocity(t_s));
                let t = Instant::now();
                s.acquire(k, t_s, &pose, velocity, &mut rf[i]).unwrap();
                times[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    });
    times.iter_mut().map(|t| wire::stats::median(t)).collect()
}

fn main() {
    let pipeline = |kind: SequenceKind, window: bool| {
        let mut cfg = Pipeline::default();
        cfg.sequence.kind = kind;
        if window {
            (cfg.sequence.receive_start_mm, cfg.sequence.depth_mm) = (17.0, 33.0);
        }
        cfg
    };
    for (name, cfg) in [
        ("am, full record 0-45 mm", pipeline(SequenceKind::AmplitudeModulation, false)),
        ("am, receive window 17-33 mm", pipeline(SequenceKind::AmplitudeModulation, true)),
        ("bmode, full record 0-45 mm", pipeline(SequenceKind::BMode, false)),
        ("bmode, receive window 17-33 mm", pipeline(SequenceKind::BMode, true)),
    ] {
        let mut scanners = vec![Scanner::plan(&cfg).expect("pipeline plans")];
        if cfg.sequence.kind == SequenceKind::AmplitudeModulation {
            let mut exact = cfg.clone();
            exact.scanner.full_transmit_from_halves = false;
            scanners.push(Scanner::plan(&exact).expect("pipeline plans"));
        }
        let one = median_ms(&mut scanners, 1);
        let two = median_ms(&mut scanners, 2);
        let s = &scanners[0].sequence;
        let exact = match (one.get(1), two.get(1)) {
            (Some(e1), Some(e2)) => {
                format!("; every transmit's tissue at its own time: {e1:.2} ms on 1 thread, {e2:.2} on 2 (ratio {:.2}, {:.2})", one[0] / e1, two[0] / e2)
            }
            _ => String::new(),
        };
        println!(
            "synth {name}: {:.2} ms per frame on 1 thread ({:.0} frames/s), {:.2} ms on 2 ({:.0} frames/s){exact}; {} events x {} channels x {} samples = {:.1} MB, {} scatterers ({} in the last sub-aperture's reach), {} bubbles",
            one[0],
            1e3 / one[0],
            two[0],
            1e3 / two[0],
            s.events.len(),
            s.n_channels,
            s.n_samples,
            s.frame_len() as f64 * 2e-6,
            scanners[0].phantom.len(),
            scanners[0].synth.echoes_last_frame(),
            scanners[0].phantom.bubble_count(),
        );
    }
}
