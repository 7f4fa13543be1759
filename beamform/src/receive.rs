//! From a multiplexed, multi-transmit frame to the channel data one volume
//! is formed from.
//!
//! A scanner with fewer channels than elements reads one sub-aperture per
//! transmit, so a volume's receive aperture is spread over several events:
//! for B-mode, the full-aperture transmit of every sub-aperture; for
//! amplitude-modulation contrast, `full - (half A + half B)` of every
//! sub-aperture, combined on channel data before beamforming (delay-and-sum
//! is linear, so this is beamforming once instead of three times). Either
//! way the result is one virtual event in which every element has its own
//! channel, and the delay-and-sum plans never see the multiplexer.
//! Only the samples a plan reads are composed, and only the channels of
//! the receive aperture ([`crate::aperture`]).

use crate::error::BeamformError;
use wire::config::ReceiveAperture;
use wire::sequence::{SequenceDescriptor, TransmitEvent, TransmitRole};

pub use wire::config::Contrast;

/// Rows of the real frame that make one virtual channel.
#[derive(Debug, Clone, Copy)]
struct Source {
    full: usize,
    halves: Option<[usize; 2]>,
}

/// How one virtual, all-element event is composed from a frame.
#[derive(Debug, Clone)]
pub struct Receive {
    virtual_sequence: SequenceDescriptor,
    sources: Vec<Source>,
    /// The frame already is the virtual event (one full transmit read on
    /// every element): nothing to compose.
    identity: bool,
    frame_len: usize,
    n_samples: usize,
}

impl Receive {
    /// The virtual event of `contrast` over the elements of `aperture` (a
    /// block centred under `centre_mm`, lateral and elevational).
    pub fn new(seq: &SequenceDescriptor, contrast: Contrast, aperture: ReceiveAperture, centre_mm: [f64; 2]) -> Result<Receive, BeamformError> {
        let kept = crate::aperture::elements(seq, aperture, centre_mm)?;
        let full = seq.events_with(TransmitRole::Full);
        if full.is_empty() {
            return Err(BeamformError::NoFullTransmit);
        }
        if contrast == Contrast::AmplitudeModulation && !seq.has_amplitude_modulation() {
            return Err(BeamformError::NoAmplitudeModulation);
        }
        let nc = seq.n_channels as usize;
        let mut sources = Vec::new();
        let mut elements = Vec::new();
        for &f in &full {
            let ev = &seq.events[f];
            let half = |role| {
                (0..seq.events.len()).find(|&e| {
                    seq.events[e].role == role && seq.events[e].sub_aperture == ev.sub_aperture && seq.events[e].rx_channel_elements == ev.rx_channel_elements
                })
            };
            let halves = match contrast {
                Contrast::BMode => None,
                Contrast::AmplitudeModulation => match (half(TransmitRole::HalfA), half(TransmitRole::HalfB)) {
                    (Some(a), Some(b)) => Some([a, b]),
                    _ => return Err(BeamformError::IncompleteAmplitudeModulation(ev.sub_aperture)),
                },
            };
            for (c, &e) in ev.rx_channel_elements.iter().enumerate() {
                if kept.binary_search(&e).is_err() {
                    continue;
                }
                sources.push(Source { full: f * nc + c, halves: halves.map(|[a, b]| [a * nc + c, b * nc + c]) });
                elements.push(e);
            }
        }
        let identity = contrast == Contrast::BMode && seq.events.len() == 1 && elements.len() == nc;
        let mut virtual_sequence = seq.clone();
        virtual_sequence.n_channels = elements.len() as u32;
        virtual_sequence.events = vec![TransmitEvent {
            plane_wave_angles_rad: seq.events[full[0]].plane_wave_angles_rad,
            tx_apodisation: seq.events[full[0]].tx_apodisation.clone(),
            rx_channel_elements: elements,
            role: TransmitRole::Full,
            sub_aperture: 0,
            tx_time_s: 0.0,
        }];
        Ok(Receive { virtual_sequence: virtual_sequence.sealed(), sources, identity, frame_len: seq.frame_len(), n_samples: seq.n_samples as usize })
    }

    /// The one-event sequence the composed channel data follow.
    pub fn sequence(&self) -> &SequenceDescriptor {
        &self.virtual_sequence
    }

    /// Per virtual channel, the frame rows it is composed from: the full
    /// transmit's, then the halves' for AM (subtracted), -1 where there are
    /// none; `rows_per_channel` (1 or 3) each.
    #[cfg(feature = "gpu")]
    pub(crate) fn rows(&self) -> (Vec<i32>, usize) {
        let per_channel = if self.sources.iter().any(|s| s.halves.is_some()) { 3 } else { 1 };
        let mut rows = Vec::with_capacity(self.sources.len() * per_channel);
        for s in &self.sources {
            rows.push(s.full as i32);
            if per_channel == 3 {
                let [a, b] = s.halves.map_or([-1, -1], |h| h.map(|r| r as i32));
                rows.extend([a, b]);
            }
        }
        (rows, per_channel)
    }

    pub fn is_identity(&self) -> bool {
        self.identity
    }

    /// Samples of the composed frame.
    pub fn composed_len(&self) -> usize {
        self.sources.len() * self.n_samples
    }

    /// Composes input samples `range` of every virtual channel into `out`
    /// (`composed_len() * per_sample` long; samples outside `range` are left
    /// as they are). `per_sample` values make one sample: 1 for RF, 2 for
    /// IQ's `(re, im)`.
    pub fn compose<T: ChannelValue>(&self, rf: &[T], range: std::ops::Range<usize>, per_sample: usize, out: &mut [T]) -> Result<(), BeamformError> {
        if rf.len() != self.frame_len * per_sample {
            return Err(BeamformError::FrameLength { got: rf.len() / per_sample, needed: self.frame_len });
        }
        if out.len() != self.composed_len() * per_sample {
            return Err(BeamformError::ScratchMismatch);
        }
        let ns = self.n_samples * per_sample;
        let (lo, hi) = (range.start.min(self.n_samples) * per_sample, range.end.min(self.n_samples) * per_sample);
        for (src, dest) in self.sources.iter().zip(out.chunks_exact_mut(ns)) {
            let full = &rf[src.full * ns + lo..src.full * ns + hi];
            match src.halves {
                None => dest[lo..hi].copy_from_slice(full),
                Some([a, b]) => {
                    let (a, b) = (&rf[a * ns + lo..a * ns + hi], &rf[b * ns + lo..b * ns + hi]);
                    for (((d, &f), &a), &b) in dest[lo..hi].iter_mut().zip(full).zip(a).zip(b) {
                        *d = T::full_minus_halves(f, a, b);
                    }
                }
            }
        }
        Ok(())
    }
}

/// A value of channel data: RF samples (i16) or one part of an IQ sample (f32).
pub trait ChannelValue: Copy {
    /// `full - (a + b)`, the amplitude-modulation contrast.
    fn full_minus_halves(full: Self, a: Self, b: Self) -> Self;
}

impl ChannelValue for i16 {
    fn full_minus_halves(full: i16, a: i16, b: i16) -> i16 {
        (full as i32 - a as i32 - b as i32).clamp(i16::MIN as i32, i16::MAX as i32) as i16
    }
}

impl ChannelValue for f32 {
    fn full_minus_halves(full: f32, a: f32, b: f32) -> f32 {
        full - (a + b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::{Probe, Sequence};

    #[test]
    fn every_element_gets_one_channel_and_contrast_subtracts_the_halves() {
        let layout = acquire::probe::layout(&Probe::default(), 256).unwrap();
        let seq = acquire::sequence::build(&layout, &Sequence::default(), 256);
        let b = Receive::new(&seq, Contrast::BMode, ReceiveAperture::All, [0.0; 2]).unwrap();
        assert!(!b.is_identity());
        let v = b.sequence();
        assert_eq!((v.events.len(), v.n_channels), (1, 1024));
        let mut all = v.events[0].rx_channel_elements.clone();
        all.sort();
        assert_eq!(all, (0..1024).collect::<Vec<_>>());
        // A frame whose every sample names its event: B-mode reads the full
        // transmits, contrast full - A - B.
        let ns = seq.n_samples as usize;
        let rf: Vec<i16> = (0..seq.frame_len()).map(|i| (i / (256 * ns)) as i16 * 10).collect();
        let mut out = vec![0i16; b.composed_len()];
        b.compose(&rf, 0..ns, 1, &mut out).unwrap();
        assert_eq!(out[0], 10, "sub-aperture 0's full transmit is event 1");
        assert_eq!(out[300 * ns], 40, "channel 300 is sub-aperture 1's, event 4");
        let am = Receive::new(&seq, Contrast::AmplitudeModulation, ReceiveAperture::All, [0.0; 2]).unwrap();
        am.compose(&rf, 10..20, 1, &mut out).unwrap();
        assert_eq!(out[300 * ns + 15], 40 - 30 - 50);
        assert_eq!(out[300 * ns + 25], 40, "outside the range: untouched");
        // A B-mode-only sequence has no contrast.
        let bmode = acquire::sequence::build(&layout, &Sequence { kind: wire::config::SequenceKind::BMode, ..Sequence::default() }, 256);
        let e = Receive::new(&bmode, Contrast::AmplitudeModulation, ReceiveAperture::All, [0.0; 2]).unwrap_err().to_string();
        assert!(e.contains("sequence.kind = \"am\""), "{e}");
        assert!(b.compose(&rf[1..], 0..ns, 1, &mut out).is_err());
        // One event on every element needs no composing.
        let direct = acquire::sequence::build(
            &acquire::probe::layout(&Probe::default(), 1024).unwrap(),
            &Sequence { kind: wire::config::SequenceKind::BMode, ..Sequence::default() },
            1024,
        );
        assert!(Receive::new(&direct, Contrast::BMode, ReceiveAperture::All, [0.0; 2]).unwrap().is_identity());
        // A sparse aperture reads a quarter of the channels, each once.
        let sparse = Receive::new(&seq, Contrast::BMode, ReceiveAperture::Sparse { step: 2 }, [0.0; 2]).unwrap();
        assert_eq!(sparse.sequence().n_channels as usize, crate::aperture::elements(&seq, ReceiveAperture::Sparse { step: 2 }, [0.0; 2]).unwrap().len());
        assert!(!Receive::new(&direct, Contrast::BMode, ReceiveAperture::Sparse { step: 2 }, [0.0; 2]).unwrap().is_identity());
    }
}
