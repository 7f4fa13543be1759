//! The sequence descriptor: everything a beamformer needs to read one RF
//! frame (probe geometry, transmits, receive channel map, sampling).
//!
//! It is sent once on `tandem/acquire/sequence` as postcard bytes (with
//! history, so a stage that starts late still gets it); every RF header
//! carries the `id` of the descriptor it must be read with.

use serde::{Deserialize, Serialize};

/// The probe as data: element centres and sizes in the probe frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeGeometry {
    pub name: String,
    /// Element centres, probe frame, mm (z = 0 on the face).
    pub element_positions_mm: Vec<[f32; 3]>,
    /// Element size, lateral x elevational, mm.
    pub element_size_mm: [f32; 2],
    pub centre_frequency_hz: f64,
    /// -6 dB fractional bandwidth of the two-way pulse.
    pub fractional_bandwidth: f64,
}

/// What an event transmits: the full aperture, or one of the interleaved
/// halves of the amplitude-modulation sequence (half A + half B = full, so
/// full - (A + B) cancels every linear echo and keeps the bubbles').
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TransmitRole {
    Full,
    HalfA,
    HalfB,
}

/// One transmit-receive event of the sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransmitEvent {
    /// Plane-wave steering (lateral, elevational), radians; zero is unsteered.
    /// Transmit time zero is when the wavefront crosses the probe centre.
    pub plane_wave_angles_rad: [f64; 2],
    /// Transmit apodisation per element (0 = silent).
    pub tx_apodisation: Vec<f32>,
    /// The element each receive channel reads, in channel order (the
    /// multiplexer's setting for this event).
    pub rx_channel_elements: Vec<u32>,
    pub role: TransmitRole,
    /// Which receive sub-aperture (multiplexer setting) the event reads.
    pub sub_aperture: u32,
    /// When the event fires after the volume's acquisition time, s.
    pub tx_time_s: f64,
}

/// Everything needed to read one RF frame. The frame is
/// `[event][channel][sample]` int16: event `e`'s channel `c` is the echo on
/// element `events[e].rx_channel_elements[c]` of the transmit `events[e]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceDescriptor {
    /// Content hash, set by [`SequenceDescriptor::sealed`].
    pub id: u64,
    pub probe: ProbeGeometry,
    pub sampling_frequency_hz: f64,
    pub speed_of_sound_m_s: f64,
    /// Time of RF sample 0 after transmit time zero, seconds.
    pub t0_s: f64,
    pub n_samples: u32,
    pub n_channels: u32,
    pub events: Vec<TransmitEvent>,
    pub volume_rate_hz: f64,
    /// Time between two transmits, s.
    pub pulse_interval_s: f64,
}

impl SequenceDescriptor {
    /// Sets `id` to a hash of the content, so that frames name the descriptor
    /// they were acquired with.
    pub fn sealed(mut self) -> SequenceDescriptor {
        self.id = 0;
        let bytes = postcard::to_allocvec(&self).expect("descriptor serialises");
        self.id = fnv1a(&bytes);
        self
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        postcard::to_allocvec(self).expect("descriptor serialises")
    }

    pub fn from_bytes(b: &[u8]) -> Result<SequenceDescriptor, postcard::Error> {
        postcard::from_bytes(b)
    }

    pub fn wavelength_mm(&self) -> f64 {
        self.speed_of_sound_m_s / self.probe.centre_frequency_hz * 1e3
    }

    /// The events that transmit `role`, in order.
    pub fn events_with(&self, role: TransmitRole) -> Vec<usize> {
        (0..self.events.len()).filter(|&e| self.events[e].role == role).collect()
    }

    /// Whether the sequence fires the amplitude-modulation triplet.
    pub fn has_amplitude_modulation(&self) -> bool {
        !self.events_with(TransmitRole::HalfA).is_empty() && !self.events_with(TransmitRole::HalfB).is_empty()
    }

    /// Number of i16 values in one RF frame.
    pub fn frame_len(&self) -> usize {
        self.events.len() * self.n_channels as usize * self.n_samples as usize
    }
}

fn fnv1a(b: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &x in b {
        h ^= x as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SequenceDescriptor {
        SequenceDescriptor {
            id: 0,
            probe: ProbeGeometry {
                name: "test".into(),
                element_positions_mm: vec![[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]],
                element_size_mm: [0.27, 0.27],
                centre_frequency_hz: 7.8e6,
                fractional_bandwidth: 0.7,
            },
            sampling_frequency_hz: 31.2e6,
            speed_of_sound_m_s: 1540.0,
            t0_s: 0.0,
            n_samples: 64,
            n_channels: 2,
            events: vec![TransmitEvent {
                plane_wave_angles_rad: [0.0, 0.0],
                tx_apodisation: vec![1.0, 1.0],
                rx_channel_elements: vec![0, 1],
                role: TransmitRole::Full,
                sub_aperture: 0,
                tx_time_s: 0.0,
            }],
            volume_rate_hz: 85.0,
            pulse_interval_s: 1e-4,
        }
        .sealed()
    }

    #[test]
    fn descriptor_round_trips_through_postcard_and_keeps_its_id() {
        let d = small();
        assert_ne!(d.id, 0);
        let back = SequenceDescriptor::from_bytes(&d.to_bytes()).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.clone().sealed().id, d.id);
        assert_eq!(d.frame_len(), 128);
    }

    #[test]
    fn id_changes_with_content() {
        let mut d = small();
        d.n_samples = 65;
        assert_ne!(d.sealed().id, small().id);
    }
}
