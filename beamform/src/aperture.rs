//! Which elements a volume is summed over.
//!
//! Tracking needs the landmark's speckle at coarse resolution, not the
//! finest image the probe can make, and the cost of a volume is its voxels
//! times the elements summed. A matrix probe's elements sit on a lattice,
//! so a receive aperture is chosen on it: every element; a block of them
//! under the landmark (a narrower aperture: coarser speckle, which the
//! volume's 0.3 mm lateral voxels then sample finely); every Nth along each
//! axis (the same extent, so the same resolution, with grating lobes and
//! voxels N pitches apart); or one multiplexer sub-aperture (one receive
//! event's channels). `beamform.aperture` names one
//! ([`ReceiveAperture`]); docs/BENCHMARKS.md measures what each costs and
//! how well the registration does on it.
//!
//! A sparse aperture is itself a lattice (N pitches apart), so the lattice
//! kernel still runs on it, with lateral voxels N pitches apart.

use crate::error::BeamformError;
use wire::config::ReceiveAperture;
use wire::sequence::{SequenceDescriptor, TransmitRole};

/// The elements every full-aperture transmit's receive covers, in probe
/// order.
fn received(seq: &SequenceDescriptor) -> Vec<u32> {
    let mut all: Vec<u32> = seq.events.iter().filter(|e| e.role == TransmitRole::Full).flat_map(|e| e.rx_channel_elements.iter().copied()).collect();
    all.sort_unstable();
    all.dedup();
    all
}

/// Elements on a regular, flat 2-D lattice (a matrix probe's columns and
/// rows), found from their positions: the pitch is the smallest gap between
/// distinct coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct ElementLattice {
    /// Each element's (column, row), in the order given.
    pub cells: Vec<[usize; 2]>,
    /// Columns and rows from the first cell to the last.
    pub size: [usize; 2],
    /// The first cell's position, mm (lateral, elevational).
    pub origin_mm: [f64; 2],
    /// Lateral and elevational pitch, mm (1 along an axis with one coordinate).
    pub pitch_mm: [f64; 2],
}

impl ElementLattice {
    /// The lattice of `elements` (indices into the probe's positions); None
    /// when there are none, they are not flat, or not on a lattice.
    pub fn of(seq: &SequenceDescriptor, elements: &[u32]) -> Option<ElementLattice> {
        let pos: Vec<[f64; 3]> = elements.iter().map(|&e| seq.probe.element_positions_mm[e as usize].map(f64::from)).collect();
        if pos.is_empty() || pos.iter().any(|p| p[2].abs() > 1e-6) {
            return None;
        }
        let (mut origin_mm, mut pitch_mm) = ([0.0; 2], [1.0; 2]);
        for a in 0..2 {
            let mut v: Vec<f64> = pos.iter().map(|p| p[a]).collect();
            v.sort_by(f64::total_cmp);
            v.dedup_by(|x, y| (*x - *y).abs() < 1e-4);
            origin_mm[a] = v[0];
            if v.len() > 1 {
                pitch_mm[a] = v.windows(2).map(|w| w[1] - w[0]).fold(f64::MAX, f64::min);
            }
        }
        let mut size = [0usize; 2];
        let mut cells = Vec::with_capacity(pos.len());
        for p in &pos {
            let mut cell = [0usize; 2];
            for a in 0..2 {
                let f = (p[a] - origin_mm[a]) / pitch_mm[a];
                if (f - f.round()).abs() > 1e-3 {
                    return None;
                }
                cell[a] = f.round() as usize;
                size[a] = size[a].max(cell[a] + 1);
            }
            cells.push(cell);
        }
        Some(ElementLattice { cells, size, origin_mm, pitch_mm })
    }
}

/// The elements `aperture` sums, in probe order (indices into the probe's
/// element positions), or why it names none; a block is the one whose
/// middle is nearest `centre_mm` (lateral, elevational: the tracking
/// volume's centre). `Auto` here is every element: the tracking plan
/// resolves it against the time it has ([`crate::tracking`]).
pub fn elements(seq: &SequenceDescriptor, aperture: ReceiveAperture, centre_mm: [f64; 2]) -> Result<Vec<u32>, BeamformError> {
    let all = received(seq);
    if all.is_empty() {
        return Err(BeamformError::NoFullTransmit);
    }
    let on_lattice = || {
        ElementLattice::of(seq, &all)
            .ok_or_else(|| BeamformError::Aperture(format!("{aperture}: the probe's elements are not on a regular lattice; use \"all\"")))
    };
    let chosen: Vec<u32> = match aperture {
        ReceiveAperture::All | ReceiveAperture::Auto => all.clone(),
        ReceiveAperture::Sparse { step } => {
            let ElementLattice { cells, size, .. } = on_lattice()?;
            let step = step as usize;
            if step >= size[0].max(size[1]) {
                return Err(BeamformError::Aperture(format!(
                    "{aperture}: the probe is {} x {} elements; take every Nth with N below {}",
                    size[0],
                    size[1],
                    size[0].max(size[1])
                )));
            }
            // The kept columns and rows centred on the lattice as well as
            // whole steps allow.
            let first = size.map(|n| ((n - 1) % step) / 2);
            all.iter().zip(&cells).filter(|(_, c)| (0..2).all(|a| c[a] >= first[a] && (c[a] - first[a]) % step == 0)).map(|(&e, _)| e).collect()
        }
        ReceiveAperture::SubAperture(k) => {
            let events: Vec<_> = seq.events.iter().filter(|e| e.role == TransmitRole::Full).collect();
            let mut ids: Vec<u32> = events.iter().map(|e| e.sub_aperture).collect();
            ids.sort_unstable();
            ids.dedup();
            let event = events
                .iter()
                .find(|e| e.sub_aperture == k)
                .ok_or_else(|| BeamformError::Aperture(format!("{aperture}: the sequence's sub-apertures are {ids:?}")))?;
            let mut e = event.rx_channel_elements.clone();
            e.sort_unstable();
            e
        }
        ReceiveAperture::Block { columns, rows } => {
            let ElementLattice { cells, size, origin_mm: lo, pitch_mm: pitch } = on_lattice()?;
            let want = [columns as usize, rows as usize];
            if want[0] > size[0] || want[1] > size[1] {
                return Err(BeamformError::Aperture(format!("{aperture}: the probe is {} x {} elements", size[0], size[1])));
            }
            // The block's first cell: its middle nearest the centre, inside
            // the lattice.
            let first = [0, 1].map(|a| {
                let middle = (centre_mm[a] - lo[a]) / pitch[a];
                ((middle - 0.5 * (want[a] - 1) as f64).round().max(0.0) as usize).min(size[a] - want[a])
            });
            all.iter().zip(&cells).filter(|(_, c)| (0..2).all(|a| c[a] >= first[a] && c[a] < first[a] + want[a])).map(|(&e, _)| e).collect()
        }
    };
    if chosen.is_empty() {
        return Err(BeamformError::Aperture(format!("{aperture} holds no element of this probe")));
    }
    Ok(chosen)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::{Probe, Sequence};

    fn vermon() -> SequenceDescriptor {
        let layout = acquire::probe::layout(&Probe::default(), 256).unwrap();
        acquire::sequence::build(&layout, &Sequence::default(), 256)
    }

    #[test]
    fn each_aperture_names_the_elements_it_says() {
        let seq = vermon();
        let middle = [0.0; 2];
        assert_eq!(elements(&seq, ReceiveAperture::All, middle).unwrap().len(), 1024);
        // Every other column of 32 and every other row of 35 (of which 3
        // are blank): 16 x 18 lattice points, minus the blank rows' ones.
        let sparse = elements(&seq, ReceiveAperture::Sparse { step: 2 }, middle).unwrap();
        let ElementLattice { cells, size, pitch_mm: pitch, .. } = ElementLattice::of(&seq, &sparse).unwrap();
        assert!(sparse.len() >= 240 && sparse.len() <= 288, "{}", sparse.len());
        assert_eq!(size[0], 16, "a lattice of its own, two pitches apart");
        assert!((pitch[0] - 0.6).abs() < 1e-4 && cells.iter().all(|c| c[0] < 16));
        // One sub-aperture is one receive event's 256 channels.
        let sub = elements(&seq, ReceiveAperture::SubAperture(2), middle).unwrap();
        assert_eq!(sub.len(), 256);
        // A block sits under the point it is centred on, inside the probe.
        let mean_x = |e: &[u32]| e.iter().map(|&e| seq.probe.element_positions_mm[e as usize][0] as f64).sum::<f64>() / e.len() as f64;
        let block = ReceiveAperture::Block { columns: 16, rows: 16 };
        let centred = elements(&seq, block, middle).unwrap();
        assert!(mean_x(&centred).abs() < 0.2, "centred: mean x {}", mean_x(&centred));
        let beside = elements(&seq, block, [2.1, 0.0]).unwrap();
        assert!((mean_x(&beside) - 2.1).abs() < 0.2, "under x = 2.1 mm: mean x {}", mean_x(&beside));
        let edge = elements(&seq, block, [40.0, 0.0]).unwrap();
        assert!(mean_x(&edge) > 2.0 && mean_x(&edge) < 2.5, "at the probe's edge: mean x {}", mean_x(&edge));
        // What cannot hold says so.
        for bad in [ReceiveAperture::Sparse { step: 40 }, ReceiveAperture::SubAperture(9), ReceiveAperture::Block { columns: 33, rows: 2 }] {
            let e = elements(&seq, bad, middle).unwrap_err().to_string();
            assert!(e.contains(&bad.to_string()), "{e}");
        }
    }
}
