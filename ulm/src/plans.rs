//! Beamforming on a grid that moves in whole voxels ([`ShiftedPlans`]): a
//! landmark followed through the view, or the contrast region carried
//! along with the tissue's motion (Lagrangian volumes). A plan is made for
//! each offset and the most recently used ones kept, so a target that
//! dwells reuses them; a whole-voxel shift keeps the grid on the lattice
//! the fast kernel needs. And the full view, to find the landmark in
//! ([`FullView`]).

use crate::UlmError;
use beamform::{BeamformParams, BeamformPlan, Contrast, Scratch};
use std::collections::VecDeque;
use wire::sequence::SequenceDescriptor;
use wire::{Grid, ProbeMm};

pub struct ShiftedPlans<'a> {
    seq: &'a SequenceDescriptor,
    params: BeamformParams,
    base: Grid,
    /// Most recently used first.
    plans: VecDeque<([i64; 3], BeamformPlan, Scratch)>,
    capacity: usize,
}

impl<'a> ShiftedPlans<'a> {
    pub fn new(seq: &'a SequenceDescriptor, base: Grid, params: BeamformParams, capacity: usize) -> ShiftedPlans<'a> {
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
                let plan = BeamformPlan::new(self.seq, grid, &self.params)?;
                let scratch = plan.scratch();
                self.plans.push_front((shift, plan, scratch));
            }
        }
        let (_, plan, scratch) = self.plans.front_mut().expect("pushed above");
        out.resize(grid.len(), 0.0);
        plan.beamform(rf, scratch, out)?;
        Ok(grid)
    }

    /// One volume on the base grid moved by exactly `offset_mm` (a plan of
    /// its own, not kept): for where a whole-voxel shift will not do.
    pub fn beamform_at(&self, rf: &[i16], offset_mm: [f64; 3], out: &mut Vec<f32>) -> Result<Grid, UlmError> {
        let o = self.base.origin_mm.0;
        let grid = Grid { origin_mm: ProbeMm([0, 1, 2].map(|a| o[a] + offset_mm[a])), ..self.base };
        let plan = BeamformPlan::new(self.seq, grid, &self.params)?;
        out.resize(grid.len(), 0.0);
        plan.beamform(rf, &mut plan.scratch(), out)?;
        Ok(grid)
    }
}

/// The full view at the stage's coarse voxel, in B-mode, to find the
/// landmark in.
pub struct FullView {
    plan: BeamformPlan,
    scratch: Scratch,
    volume: Vec<f32>,
}

impl FullView {
    /// `das`'s kernel and threads; B-mode DAS with the stage's envelope.
    pub fn new(seq: &SequenceDescriptor, das: &BeamformParams) -> Result<FullView, UlmError> {
        let cfg = wire::config::Beamform::default();
        let depth_mm = (seq.t0_s + seq.n_samples as f64 / seq.sampling_frequency_hz) * seq.speed_of_sound_m_s * 1e3 / 2.0;
        let view = beamform::grids::locate_view(seq, 0, &cfg, depth_mm);
        let plan = BeamformPlan::new(
            seq,
            view,
            &BeamformParams { contrast: Contrast::BMode, beamformer: beamform::Beamformer::Das, envelope_fwhm_mm: cfg.envelope_fwhm_mm, ..das.clone() },
        )?;
        let scratch = plan.scratch();
        Ok(FullView { plan, scratch, volume: vec![0.0; view.len()] })
    }

    /// The landmark's centre in this frame, probe frame, mm (None: not in view).
    pub fn landmark(&mut self, rf: &[i16]) -> Result<Option<[f64; 3]>, UlmError> {
        self.plan.beamform(rf, &mut self.scratch, &mut self.volume)?;
        Ok(beamform::locate::find_landmark(&self.volume, self.plan.grid()).ok().map(|l| l.centre.0))
    }
}
