//! The transmit-receive sequence as a descriptor the beamformer reads.

use wire::config::Sequence as SequenceConfig;
use wire::sequence::{ProbeGeometry, SequenceDescriptor, TransmitEvent};

/// One unsteered plane wave from the full aperture, every element received
/// on its own channel, sampled to `depth_mm` and back.
pub fn plane_wave(probe: &ProbeGeometry, cfg: &SequenceConfig) -> SequenceDescriptor {
    let n = probe.element_positions_mm.len();
    let fs = cfg.sampling_factor * probe.centre_frequency_hz;
    let c = cfg.speed_of_sound_m_s;
    // The deepest echo: down to depth_mm and back to the farthest element.
    let half_diag_mm = probe
        .element_positions_mm
        .iter()
        .map(|e| ((e[0] * e[0] + e[1] * e[1]) as f64).sqrt())
        .fold(0.0, f64::max);
    let longest_path_mm = cfg.depth_mm + (cfg.depth_mm * cfg.depth_mm + half_diag_mm * half_diag_mm).sqrt();
    let samples = (longest_path_mm * 1e-3 / c * fs).ceil() as u32 + 16;
    // Multiples of 64 keep channel rows aligned for vector loads.
    let n_samples = samples.div_ceil(64) * 64;
    SequenceDescriptor {
        id: 0,
        probe: probe.clone(),
        sampling_frequency_hz: fs,
        speed_of_sound_m_s: c,
        t0_s: 0.0,
        n_samples,
        n_channels: n as u32,
        events: vec![TransmitEvent {
            plane_wave_angles_rad: [0.0, 0.0],
            tx_apodisation: vec![1.0; n],
            rx_channel_elements: (0..n as u32).collect(),
        }],
        volume_rate_hz: cfg.volume_rate_hz,
    }
    .sealed()
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Probe;

    #[test]
    fn default_sequence_samples_45_mm_at_4_fc() {
        let s = plane_wave(&crate::probe::matrix(&Probe::default()), &SequenceConfig::default());
        assert!((s.sampling_frequency_hz - 31.2e6).abs() < 1.0);
        // 2 x 45 mm at 1540 m/s is 58.4 us, 1823 samples at 31.2 MHz.
        assert!(s.n_samples >= 1823 && s.n_samples <= 1920 + 64, "{}", s.n_samples);
        assert_eq!(s.n_samples % 64, 0);
        assert_eq!(s.frame_len(), 1024 * s.n_samples as usize);
    }
}
