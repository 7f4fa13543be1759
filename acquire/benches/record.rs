//! Time to record one RF frame of the full size (12 events x 256 channels x
//! 1920 samples, 11.8 MB) in the acquisition loop, whose budget is one frame
//! interval (11.8 ms at 85 Hz), and the rate the disk sustains including
//! `finish()`. Writes into target/tmp (a real disk, not a tmpfs /tmp).
//! `RECORD_BENCH_HZ=85` paces the writes as the scanner would.

use acquire::recording::Recorder;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use wire::sequence::{ProbeGeometry, SequenceDescriptor, TransmitEvent, TransmitRole};
use wire::{Pose, WorldMm};

const FRAMES: u64 = 300;

fn sequence() -> SequenceDescriptor {
    let n = 256;
    let event = TransmitEvent {
        plane_wave_angles_rad: [0.0; 2],
        tx_apodisation: vec![1.0; n],
        rx_channel_elements: (0..n as u32).collect(),
        role: TransmitRole::Full,
        sub_aperture: 0,
        tx_time_s: 0.0,
    };
    SequenceDescriptor {
        id: 0,
        probe: ProbeGeometry {
            name: "bench".into(),
            element_positions_mm: (0..n).map(|i| [(i % 16) as f32 * 0.3, (i / 16) as f32 * 0.3, 0.0]).collect(),
            element_size_mm: [0.27, 0.27],
            centre_frequency_hz: 7.8e6,
            fractional_bandwidth: 0.7,
        },
        sampling_frequency_hz: 31.2e6,
        speed_of_sound_m_s: 1540.0,
        t0_s: 0.0,
        n_samples: 1920,
        n_channels: n as u32,
        events: vec![event; 12],
        volume_rate_hz: 85.0,
        pulse_interval_s: 1e-4,
    }
    .sealed()
}

/// A /proc/meminfo figure, MB.
fn meminfo_mb(key: &str) -> f64 {
    let text = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let kb = text.lines().find_map(|l| l.strip_prefix(key)?.strip_prefix(':')?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok());
    kb.unwrap_or(f64::NAN) / 1024.0
}

fn main() {
    let seq = sequence();
    let hz: Option<f64> = std::env::var("RECORD_BENCH_HZ").ok().and_then(|s| s.parse().ok());
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("record-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A few distinct frames, made outside the timed part.
    let frames: Vec<Vec<i16>> = (0..4).map(|k| (0..seq.frame_len()).map(|i| ((i * 2654435761 + k * 97) >> 7) as i16).collect()).collect();
    let frame_mb = seq.frame_len() as f64 * 2.0 / 1e6;
    let pose = Pose::at(WorldMm([0.0, 0.0, 30.0]));
    let cached_start = meminfo_mb("Cached");

    let mut rec = Recorder::create(&dir, &seq).unwrap();
    let mut times = Vec::new();
    let t0 = Instant::now();
    for k in 0..FRAMES {
        if let Some(hz) = hz {
            let due = t0 + Duration::from_secs_f64(k as f64 / hz);
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
        }
        let t = Instant::now();
        rec.write_frame(k, k * 11_764_706, &pose, &frames[k as usize % 4]).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (cached, dirty) = (meminfo_mb("Cached") - cached_start, meminfo_mb("Dirty"));
    let t_finish = Instant::now();
    let summary = rec.finish().unwrap();
    let finish_s = t_finish.elapsed().as_secs_f64();
    let total_s = t0.elapsed().as_secs_f64();
    std::fs::remove_dir_all(&dir).unwrap();

    let mut pct = |p: f64| wire::stats::percentile(&mut times, p);
    println!(
        "record: write_frame median {:.2} ms, p99 {:.2} ms, max {:.2} ms per {frame_mb:.1} MB frame{}; {:.0} MB/s sustained over {} frames including finish ({finish_s:.2} s); page cache grew {cached:.0} MB, {dirty:.0} MB dirty before finish",
        pct(0.5),
        pct(0.99),
        pct(1.0),
        hz.map(|h| format!(" (paced at {h} Hz)")).unwrap_or_default(),
        summary.bytes as f64 / 1e6 / total_s,
        summary.frames,
    );
}
