//! The true bubbles' own tracks, drawn as the maps draw the measured ones,
//! on the same frames, in the same zone: the maps, and the FSC between
//! their even and odd halves, that a perfect localiser and tracker would
//! give on this recording.
//!
//! The FSC of a density map measures how well two independent halves of
//! the tracks fill the same vessels, so it depends on how many bubbles
//! passed as much as on how well each was placed. This reference tells the
//! two apart: a measured FSC near it is limited by the recording, one far
//! above it by the localisation. It is not a bound: a bubble whose
//! measured track breaks into pieces lands in both halves, which then
//! share it and agree finer. [`of_phantom`] draws it straight from a
//! phantom, without beamforming, for recordings not made (how long, at
//! what concentration, a resolution needs).

use crate::UlmError;
use crate::maps::Maps;
use crate::score::Zone;
use crate::tracks::{Point, Track};
use std::collections::{BTreeMap, BTreeSet};
use wire::Grid;

pub struct TrueTracks {
    /// Open tracks by true bubble id (ordered, so that tracks close, and
    /// fall into halves, in the same order on every run).
    open: BTreeMap<u64, Track>,
    maps: Maps,
    zone: Zone,
    min_points: usize,
    next_id: u64,
}

impl TrueTracks {
    /// Maps over `region` at `voxel_mm`; bubbles are followed inside
    /// `zone`; tracks of fewer than `min_points` frames are dropped, as the
    /// measured ones are.
    pub fn new(region: &Grid, voxel_mm: f64, zone: Zone, min_points: usize) -> Result<TrueTracks, UlmError> {
        Ok(TrueTracks { open: BTreeMap::new(), maps: Maps::halves_only(region, voxel_mm)?, zone, min_points, next_id: 0 })
    }

    /// One frame the maps use: its true bubbles, in the maps' frame. A
    /// bubble's track closes at the first such frame without it (it left
    /// the zone, or re-entered its channel under a new id).
    pub fn frame(&mut self, push: u64, frame: u64, t_s: f64, bubbles: impl IntoIterator<Item = (u64, [f64; 3])>) {
        let mut here = BTreeSet::new();
        for (id, mm) in bubbles {
            if !self.zone.contains(&mm) || !here.insert(id) {
                continue;
            }
            let track = self.open.entry(id).or_insert_with(|| Track { id: 0, points: Vec::new(), last_push: push });
            track.points.push(Point { frame, push, t_s, mm, label: Some(id) });
            track.last_push = push;
        }
        let gone: Vec<u64> = self.open.keys().filter(|id| !here.contains(id)).copied().collect();
        for id in gone {
            let track = self.open.remove(&id).expect("listed above");
            self.close(track);
        }
    }

    fn close(&mut self, mut track: Track) {
        if track.points.len() >= self.min_points {
            track.id = self.next_id;
            self.next_id += 1;
            self.maps.add(&track);
        }
    }

    /// Closes the open tracks; the maps of all the kept ones.
    pub fn finish(mut self) -> Maps {
        for track in std::mem::take(&mut self.open).into_values() {
            self.close(track);
        }
        self.maps
    }
}

/// The true tracks of `phantom`'s bubbles seen at `times_s`, in the
/// phantom's frame (the probe's at the start: the maps' frame of a
/// recording whose motion is corrected exactly).
pub fn of_phantom(phantom: &acquire::phantom::Phantom, times_s: impl IntoIterator<Item = f64>, mut tracks: TrueTracks) -> Maps {
    let mut bubbles = Vec::new();
    for (push, t_s) in times_s.into_iter().enumerate() {
        phantom.bubbles_at(t_s, &mut bubbles);
        tracks.frame(push as u64, push as u64, t_s, bubbles.iter().map(|b| (b.id, b.position_mm)));
    }
    tracks.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fsc::fsc;
    use wire::ProbeMm;

    fn region() -> Grid {
        Grid::spanning(ProbeMm([-0.8, -0.8, -0.4]), ProbeMm([0.8, 0.8, 0.4]), 0.1)
    }

    const ZONE: Zone = Zone { lo_mm: [-0.6, -0.6, -0.3], hi_mm: [0.6, 0.6, 0.3] };

    /// `n` bubbles at 1 mm/s along x, each at its own (y, z) in a 0.2 mm
    /// channel, one after another, seen every 10 ms.
    fn channel(n: usize, seed: u64) -> TrueTracks {
        let mut t = TrueTracks::new(&region(), 0.02, ZONE, 4).unwrap();
        let mut state = seed;
        let mut uniform = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let places: Vec<[f64; 2]> = (0..n).map(|_| [0.2 * uniform() - 0.1, 0.2 * uniform() - 0.1]).collect();
        // Each bubble takes 1.6 s to cross; the next enters 0.4 s later.
        for step in 0..(n * 40 + 160) {
            let t_s = step as f64 * 0.01;
            let bubbles = places.iter().enumerate().map(|(k, p)| (k as u64, [t_s - 0.4 * k as f64 - 0.8, p[0], p[1]]));
            t.frame(step as u64, step as u64, t_s, bubbles);
        }
        t
    }

    #[test]
    fn each_bubble_is_one_track_in_alternate_halves_and_short_ones_are_dropped() {
        let maps = channel(6, 1).finish();
        assert_eq!(maps.tracks, 6);
        let ones = |v: &[f32]| v.iter().filter(|&&d| d > 0.0).count();
        let (even, odd) = (ones(&maps.halves[0]), ones(&maps.halves[1]));
        // Three tracks of 1.2 mm (the zone) at 20 um each: about 3 x 61 voxels.
        assert!((150..=200).contains(&even) && (150..=200).contains(&odd), "{even} {odd}");
        // A bubble seen in three frames only is not a track.
        let mut t = TrueTracks::new(&region(), 0.02, ZONE, 4).unwrap();
        for step in 0..3 {
            t.frame(step, step, step as f64 * 0.01, [(9, [0.0, 0.0, 0.0])]);
        }
        t.frame(3, 3, 0.03, []);
        assert_eq!(t.finish().tracks, 0);
    }

    #[test]
    fn more_bubbles_through_the_channel_give_a_finer_fsc_of_the_truth() {
        let fsc_of = |n: usize| {
            let maps = channel(n, 7).finish();
            fsc(&maps.halves[0], &maps.halves[1], maps.grid.dims_usize(), 0.02).resolution_um.unwrap_or(40.0)
        };
        // Ten lines in the channel: the halves share its course only. A
        // thousand: they fill it alike, to its edges.
        let (few, many) = (fsc_of(10), fsc_of(1000));
        assert!(many < 0.7 * few, "10 bubbles: {few} um, 1000: {many} um");
    }
}
