//! Beamforming on a grid that moves in whole voxels: a landmark followed
//! through the view, or the contrast region carried along with the tissue's
//! motion (Lagrangian volumes). A plan is made for each offset and the most
//! recently used ones kept, so a target that dwells reuses them; a
//! whole-voxel shift keeps the grid on the lattice the fast kernel needs.

use crate::UlmError;
use beamform::{DasParams, DasPlan, Scratch};
use std::collections::VecDeque;
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

pub struct ShiftedPlans<'a> {
    seq: &'a SequenceDescriptor,
    params: DasParams,
    base: Grid,
    /// Most recently used first.
    plans: VecDeque<([i64; 3], DasPlan, Scratch)>,
    capacity: usize,
}

impl<'a> ShiftedPlans<'a> {
    pub fn new(seq: &'a SequenceDescriptor, base: Grid, params: DasParams, capacity: usize) -> ShiftedPlans<'a> {
        ShiftedPlans { seq, params, base, plans: VecDeque::new(), capacity: capacity.max(1) }
    }

    pub fn base(&self) -> &Grid {
        &self.base
    }

    /// The base grid moved by `shift` voxels.
    pub fn grid(&self, shift: [i64; 3]) -> Grid {
        let o = self.base.origin_mm.0;
        Grid { origin_mm: ProbeMm([0, 1, 2].map(|a| o[a] + shift[a] as f64 * self.base.spacing_mm[a])), ..self.base }
    }

    /// The whole-voxel shift nearest a displacement in mm.
    pub fn nearest_shift(&self, mm: [f64; 3]) -> [i64; 3] {
        [0, 1, 2].map(|a| (mm[a] / self.base.spacing_mm[a]).round() as i64)
    }

    /// Beamforms one RF frame on the grid moved by `shift` voxels into
    /// `out` (resized); returns that grid.
    pub fn beamform(&mut self, rf: &[i16], shift: [i64; 3], out: &mut Vec<f32>) -> Result<Grid, UlmError> {
        let grid = self.grid(shift);
        match self.plans.iter().position(|(k, ..)| *k == shift) {
            Some(at) => {
                let hit = self.plans.remove(at).expect("found above");
                self.plans.push_front(hit);
            }
            None => {
                if self.plans.len() >= self.capacity {
                    self.plans.pop_back();
                }
                let plan = DasPlan::new(self.seq, grid, &self.params)?;
                let scratch = plan.scratch();
                self.plans.push_front((shift, plan, scratch));
            }
        }
        let (_, plan, scratch) = self.plans.front_mut().expect("pushed above");
        out.resize(grid.len(), 0.0);
        plan.beamform(rf, scratch, out)?;
        Ok(grid)
    }
}
