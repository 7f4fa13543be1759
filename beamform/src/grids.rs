//! The grids the tracking loop beamforms, chosen in one place for the
//! stage, the benches and the offline tools: the first, larger view in which
//! the landmark is found, and the tracking cube around it.
//!
//! With `beamform.lattice` (the default) and a probe whose elements form a
//! lattice, both lie on the element lattice laterally (spacing = the pitch)
//! so that the lattice kernel runs; the cube is then a whole number of the
//! kernel's eight-voxel tiles across (12.4 mm at a 0.3 mm pitch: 40 voxels,
//! 12.0 mm), because a partial tile costs as much as a full one. Otherwise
//! both are `voxel_mm` in every direction.

use crate::lattice::{self, TILE};
use wire::config::{Beamform, ReceiveAperture};
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

/// The view in which the landmark is looked for: `locate_size_mm` laterally
/// around the probe axis, from `locate_min_depth_mm` to the imaging depth.
pub fn locate_view(seq: &SequenceDescriptor, event: usize, b: &Beamform, depth_mm: f64) -> Grid {
    let [wx, wy, depth] = b.locate_size_mm;
    let z_max = depth.min(depth_mm);
    // Not shallower than the record starts (a receive window).
    let z_min = b.locate_min_depth_mm.max(seq.t0_s * seq.speed_of_sound_m_s * 1e3 / 2.0);
    let centre = ProbeMm([0.0, 0.0, 0.5 * (z_min + z_max)]);
    b.lattice
        .then(|| lattice::lattice_grid(seq, event, centre, [wx, wy, z_max - z_min], b.voxel_mm))
        .flatten()
        .unwrap_or_else(|| Grid::spanning(ProbeMm([-0.5 * wx, -0.5 * wy, z_min]), ProbeMm([0.5 * wx, 0.5 * wy, z_max]), b.voxel_mm))
}

/// The tracking cube of edge `tracking_size_mm` around `centre`, summed
/// over `aperture` (a sparse one is a lattice of its own, its lateral
/// voxels as far apart as its elements).
pub fn tracking_cube(seq: &SequenceDescriptor, event: usize, b: &Beamform, aperture: ReceiveAperture, centre: ProbeMm) -> Grid {
    let edge = b.tracking_size_mm;
    // The lattice is that of the elements summed: the virtual event a plan
    // composes for this aperture (the sequence itself if it has none).
    let virtual_event = crate::Receive::new(seq, crate::Contrast::BMode, aperture, [centre.0[0], centre.0[1]]).ok();
    let (seq, event) = match &virtual_event {
        Some(r) => (r.sequence(), 0),
        None => (seq, event),
    };
    let on_lattice = b.lattice.then(|| lattice::lattice_grid(seq, event, centre, [1.0; 3], b.voxel_mm)).flatten();
    if let Some(probe) = on_lattice {
        let whole_tiles = |pitch: f64| (edge / pitch / TILE as f64).round().max(1.0) * TILE as f64 * pitch;
        let extent = [whole_tiles(probe.spacing_mm[0]), whole_tiles(probe.spacing_mm[1]), edge];
        if let Some(g) = lattice::lattice_grid(seq, event, centre, extent, b.voxel_mm) {
            return g;
        }
    }
    let n = ((edge / b.voxel_mm).round() as u32).max(4);
    Grid::centred(centre, [b.voxel_mm; 3], [n, n, n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::config::Pipeline;

    fn sequence() -> SequenceDescriptor {
        // A 32 x 32 lattice at 0.3 mm, as the default probe.
        let cfg = Pipeline::default();
        let positions = (0..32 * 32).map(|i| [((i % 32) as f32 - 15.5) * 0.3, ((i / 32) as f32 - 15.5) * 0.3, 0.0]).collect();
        SequenceDescriptor {
            id: 0,
            probe: wire::sequence::ProbeGeometry {
                name: "t".into(),
                element_positions_mm: positions,
                element_size_mm: [0.27; 2],
                centre_frequency_hz: 7.8e6,
                fractional_bandwidth: 0.7,
            },
            sampling_frequency_hz: 31.2e6,
            speed_of_sound_m_s: 1540.0,
            t0_s: 0.0,
            n_samples: 1920,
            n_channels: 1024,
            events: vec![wire::sequence::TransmitEvent {
                plane_wave_angles_rad: [0.0; 2],
                tx_apodisation: vec![1.0; 1024],
                rx_channel_elements: (0..1024).collect(),
                role: wire::sequence::TransmitRole::Full,
                sub_aperture: 0,
                tx_time_s: 0.0,
            }],
            volume_rate_hz: cfg.sequence.volume_rate_hz,
            pulse_interval_s: 1e-4,
        }
    }

    #[test]
    fn the_cube_is_whole_tiles_on_the_lattice_and_the_paper_cube_without_it() {
        let seq = sequence();
        let mut b = Beamform { tracking_size_mm: 12.4, ..Beamform::default() };
        let g = tracking_cube(&seq, 0, &b, ReceiveAperture::All, ProbeMm([0.2, -0.1, 25.0]));
        assert_eq!(g.dims, [40, 40, 31]);
        assert!((g.spacing_mm[0] - 0.3).abs() < 1e-6 && g.spacing_mm[2] == 0.4);
        // Lateral voxels are element positions plus whole pitches.
        let f = (g.origin_mm.0[0] + 4.65) / 0.3;
        assert!((f - f.round()).abs() < 1e-4);
        // Every other element: a lattice 0.6 mm apart, whole tiles of it.
        let g = tracking_cube(&seq, 0, &b, ReceiveAperture::Sparse { step: 2 }, ProbeMm([0.2, -0.1, 25.0]));
        assert_eq!(g.dims, [24, 24, 31]);
        assert!((g.spacing_mm[0] - 0.6).abs() < 1e-6);
        b.lattice = false;
        let g = tracking_cube(&seq, 0, &b, ReceiveAperture::All, ProbeMm([0.2, -0.1, 25.0]));
        assert_eq!(g.dims, [31, 31, 31]);
        assert_eq!(g.spacing_mm, [0.4; 3]);
        let v = locate_view(&seq, 0, &b, 45.0);
        assert!(v.origin_mm.0[2] >= 3.0 && v.position(0, 0, v.dims[2] as usize - 1).0[2] <= 45.0 + 1e-9);
    }
}
