//! The transmit-receive sequence as a descriptor the beamformer reads.
//!
//! Every transmit is one unsteered plane wave. The scanner's channels read
//! one sub-aperture per transmit (the multiplexer), so a volume fires once
//! per sub-aperture and transmit kind: for the paper's amplitude
//! modulation, half A, full, half B back to back on each sub-aperture (the
//! three pulses that are subtracted are as close in time as they can be),
//! 12 events for the Vermon 1024 on 256 channels; for B-mode the full
//! aperture once per sub-aperture. Events are `pulse_interval_s` apart.

use crate::probe::ProbeLayout;
use wire::config::{Sequence as SequenceConfig, SequenceKind};
use wire::sequence::{SequenceDescriptor, TransmitEvent, TransmitRole};

/// The sequence the pipeline asks for, on `probe` read through `channels`.
pub fn build(probe: &ProbeLayout, cfg: &SequenceConfig, channels: u32) -> SequenceDescriptor {
    let geometry = &probe.geometry;
    let n = geometry.element_positions_mm.len();
    let fs = cfg.sampling_factor * geometry.centre_frequency_hz;
    let c = cfg.speed_of_sound_m_s;
    let spm = fs / (c * 1e3);
    // The record runs from the round trip to receive_start_mm to the
    // deepest echo: depth_mm down and back to the farthest element.
    let half_diag_mm = geometry.element_positions_mm.iter().map(|e| ((e[0] * e[0] + e[1] * e[1]) as f64).sqrt()).fold(0.0, f64::max);
    let longest_path_mm = cfg.depth_mm + (cfg.depth_mm * cfg.depth_mm + half_diag_mm * half_diag_mm).sqrt();
    let first_sample = (2.0 * cfg.receive_start_mm * spm).floor();
    let samples = (longest_path_mm * spm - first_sample).ceil() as u32 + 16;
    // Multiples of 64 keep channel rows aligned for vector loads.
    let n_samples = samples.div_ceil(64) * 64;

    let roles: &[TransmitRole] =
        if cfg.kind == SequenceKind::AmplitudeModulation { &[TransmitRole::HalfA, TransmitRole::Full, TransmitRole::HalfB] } else { &[TransmitRole::Full] };
    let interval_s = cfg.pulse_interval_s();
    let mut events = Vec::new();
    for (k, sub) in probe.sub_apertures.iter().enumerate() {
        for &role in roles {
            let tx_apodisation = (0..n)
                .map(|e| match role {
                    TransmitRole::Full => 1.0,
                    TransmitRole::HalfA => probe.half_a[e] as u8 as f32,
                    TransmitRole::HalfB => !probe.half_a[e] as u8 as f32,
                })
                .collect();
            // A sub-aperture smaller than the channel count leaves its last
            // channels unconnected: they record zeros.
            events.push(TransmitEvent {
                plane_wave_angles_rad: [0.0, 0.0],
                tx_apodisation,
                rx_channel_elements: sub.clone(),
                role,
                sub_aperture: k as u32,
                tx_time_s: events.len() as f64 * interval_s,
            });
        }
    }
    let n_channels = probe.sub_apertures.iter().map(Vec::len).max().unwrap_or(0).min(channels as usize) as u32;
    SequenceDescriptor {
        id: 0,
        probe: geometry.clone(),
        sampling_frequency_hz: fs,
        speed_of_sound_m_s: c,
        t0_s: first_sample / fs,
        n_samples,
        n_channels,
        events,
        volume_rate_hz: cfg.volume_rate_hz,
        pulse_interval_s: interval_s,
    }
    .sealed()
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Probe;

    fn vermon() -> ProbeLayout {
        crate::probe::layout(&Probe::default(), 256).unwrap()
    }

    #[test]
    fn the_paper_sequence_is_twelve_events_of_256_channels_at_4_fc() {
        let s = build(&vermon(), &SequenceConfig::default(), 256);
        assert!((s.sampling_frequency_hz - 31.2e6).abs() < 1.0);
        // 2 x 45 mm at 1540 m/s is 58.4 us, 1823 samples at 31.2 MHz.
        assert!(s.n_samples >= 1823 && s.n_samples <= 1920 + 64, "{}", s.n_samples);
        assert_eq!(s.n_samples % 64, 0);
        assert_eq!((s.events.len(), s.n_channels), (12, 256));
        // About 1 GB/s at 85 Hz.
        let rate = s.frame_len() as f64 * 2.0 * 85.0;
        assert!((0.9e9..1.1e9).contains(&rate), "{rate}");
        let roles: Vec<_> = s.events[..3].iter().map(|e| e.role).collect();
        assert_eq!(roles, [TransmitRole::HalfA, TransmitRole::Full, TransmitRole::HalfB]);
        // Four times the 45 mm round trip between pulses.
        assert!((s.pulse_interval_s - 4.0 * 2.0 * 0.045 / 1540.0).abs() < 1e-12);
        assert!((s.events[11].tx_time_s - 11.0 * s.pulse_interval_s).abs() < 1e-12);
        // Halves are complementary and each fires 512 elements.
        let a: f32 = s.events[0].tx_apodisation.iter().sum();
        assert_eq!(a, 512.0);
        assert!(s.events[0].tx_apodisation.iter().zip(&s.events[2].tx_apodisation).all(|(a, b)| a + b == 1.0));
        assert!(s.has_amplitude_modulation());
        assert_eq!(s.events_with(TransmitRole::Full), [1, 4, 7, 10]);
    }

    #[test]
    fn b_mode_and_a_receive_window_shrink_the_frame() {
        let full = build(&vermon(), &SequenceConfig::default(), 256);
        let bmode = build(&vermon(), &SequenceConfig { kind: wire::config::SequenceKind::BMode, ..SequenceConfig::default() }, 256);
        assert_eq!(bmode.events.len(), 4);
        assert!(!bmode.has_amplitude_modulation());
        let window = build(&vermon(), &SequenceConfig { receive_start_mm: 15.0, depth_mm: 35.0, ..SequenceConfig::default() }, 256);
        // The record starts at the 15 mm round trip.
        assert!((window.t0_s - 2.0 * 0.015 / 1540.0).abs() < 1.0 / 31.2e6);
        assert!(window.n_samples < full.n_samples / 2 + 64, "{} of {}", window.n_samples, full.n_samples);
        // 1024 channels: no multiplexing, one sub-aperture.
        let direct = build(&crate::probe::layout(&Probe::default(), 1024).unwrap(), &SequenceConfig::default(), 1024);
        assert_eq!((direct.events.len(), direct.n_channels), (3, 1024));
    }
}
