//! The simulated scanner.
//!
//! There is no scanner, stage or phantom here, so this crate stands where
//! they would: a matrix probe ([`probe`]) fires a plane-wave sequence
//! ([`sequence`]) into a phantom of point scatterers ([`phantom`]) that a
//! translation stage moves ([`motion`]), and the channel data are synthesised
//! from each scatterer's time of flight ([`synth`]). The probe pose comes
//! from the (simulated) arm, so the loop is closed physically. The
//! simulator's ground truth travels beside the RF, marked as such.
//!
//! [`Scanner`] ties them together: plan once from the pipeline file, then
//! [`Scanner::acquire`] one frame at a time into a caller-owned buffer (in
//! the stage, the loaned shared-memory sample).

pub mod motion;
pub mod phantom;
pub mod probe;
pub mod sequence;
pub mod synth;

use motion::StageMotion;
use phantom::Phantom;
use synth::Synthesiser;
use wire::config::Pipeline;
use wire::sequence::SequenceDescriptor;
use wire::{Pose, ProbeMm, SimTruth, WorldMm};

/// Why a scanner could not be planned.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("motion profile: {0}")]
    Motion(#[from] motion::MotionError),
    #[error("the RF buffer holds {got} samples, the sequence needs {needed}")]
    BufferSize { got: usize, needed: usize },
}

/// The whole simulated acquisition, planned once.
pub struct Scanner {
    pub sequence: SequenceDescriptor,
    pub phantom: Phantom,
    pub stage: StageMotion,
    pub synth: Synthesiser,
    /// Where the probe was at the start: the phantom frame is the probe frame
    /// at that moment.
    probe_start: WorldMm,
}

impl Scanner {
    pub fn plan(cfg: &Pipeline) -> Result<Scanner, PlanError> {
        let geometry = probe::matrix(&cfg.probe);
        let sequence = sequence::plane_wave(&geometry, &cfg.sequence);
        let phantom = Phantom::generate(&cfg.phantom, &geometry, &cfg.motion, cfg.sequence.depth_mm, cfg.run.seed);
        let stage = StageMotion::from_config(&cfg.motion)?;
        let mut synth = Synthesiser::plan(&sequence, &cfg.scanner, &cfg.phantom, cfg.run.seed);
        let probe_start = WorldMm(cfg.robot.start_position_mm);
        // The receive gain is set at the start: probe at its start pose,
        // stage at rest (where the first frame is acquired).
        synth.calibrate(&phantom, ProbeMm::ZERO);
        Ok(Scanner { sequence, phantom, stage, synth, probe_start })
    }

    /// Length of one RF frame in i16 samples.
    pub fn frame_len(&self) -> usize {
        self.sequence.frame_len()
    }

    /// The landmark's true position in the probe frame at time `t_s`.
    pub fn target_in_probe(&self, t_s: f64, probe: &Pose) -> ProbeMm {
        let world = self.probe_start + WorldMm(self.phantom.landmark_centre_mm.0) + self.stage.displacement(t_s);
        probe.to_probe(world)
    }

    /// Acquires one frame at time `t_s` after the start of the acquisition
    /// with the probe at `probe`, into `rf` (`[event][channel][sample]`).
    /// `frame` seeds the frame's thermal noise.
    pub fn acquire(&mut self, frame: u64, t_s: f64, probe: &Pose, rf: &mut [i16]) -> Result<SimTruth, PlanError> {
        if rf.len() != self.frame_len() {
            return Err(PlanError::BufferSize { got: rf.len(), needed: self.frame_len() });
        }
        let stage = self.stage.displacement(t_s);
        // Phantom point p sits at probe_start + p + stage in the world; in the
        // probe frame that is p plus this one offset.
        let offset = probe.to_probe(self.probe_start + stage);
        self.synth.synthesise(&self.phantom, offset, frame, rf);
        Ok(SimTruth {
            stage_mm: stage,
            target_probe: self.target_in_probe(t_s, probe),
            stage_moving: self.stage.is_moving(t_s) as u32,
            _reserved: 0,
        })
    }
}
