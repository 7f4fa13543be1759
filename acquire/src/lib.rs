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

pub mod arm;
pub mod motion;
pub mod phantom;
pub mod probe;
pub mod recording;
pub mod schedule;
pub mod sequence;
pub mod synth;

use motion::StageMotion;
use phantom::{Bubble, Phantom};
use synth::{FrameMotion, Synthesiser};
use wire::config::Pipeline;
use wire::sequence::SequenceDescriptor;
use wire::{Pose, ProbeMm, SimTruth, WorldMm};

/// A data file (a probe, a phantom) as TOML, or JSON by its extension; the
/// error says what is wrong without the path, which the caller adds.
pub(crate) fn read_toml_or_json<T: serde::de::DeserializeOwned>(path: &str) -> Result<T, String> {
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    if path.ends_with(".json") { serde_json::from_str(&text).map_err(|e| e.to_string()) } else { toml::from_str(&text).map_err(|e| e.to_string()) }
}

/// Why a scanner could not be planned.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("motion profile: {0}")]
    Motion(#[from] motion::MotionError),
    #[error("{0}")]
    Probe(#[from] probe::ProbeError),
    #[error("{0}")]
    Phantom(#[from] phantom::PhantomError),
    #[error("the stage's motion peaks at {found:.1} {unit}; the arm's limit {key} = {limit} could not follow it")]
    ArmTooSlow { found: f64, unit: &'static str, key: &'static str, limit: f64 },
    #[error("the RF buffer holds {got} samples, the sequence needs {needed}")]
    BufferSize { got: usize, needed: usize },
}

/// The probe, sequence, phantom and motion of a pipeline, checked: what
/// [`Scanner::plan`] builds before the synthesiser, cheap enough for the
/// supervisor to run before it starts anything.
pub struct Plan {
    pub sequence: SequenceDescriptor,
    pub phantom: Phantom,
    pub stage: StageMotion,
}

impl Plan {
    pub fn new(cfg: &Pipeline) -> Result<Plan, PlanError> {
        let layout = probe::layout(&cfg.probe, cfg.scanner.channels)?;
        let sequence = sequence::build(&layout, &cfg.sequence, cfg.scanner.channels);
        let phantom_cfg = phantom::resolve(&cfg.phantom)?;
        let stage = StageMotion::from_config(&cfg.motion)?;
        // A recorded trace's peaks are known only once it is read.
        if cfg.motion.profile == wire::config::MotionProfile::Csv {
            let (speed, accel) = stage.peaks();
            if speed >= cfg.robot.max_speed_mm_s {
                return Err(PlanError::ArmTooSlow { found: speed, unit: "mm/s", key: "robot.max_speed_mm_s", limit: cfg.robot.max_speed_mm_s });
            }
            if accel >= cfg.robot.max_accel_mm_s2 {
                return Err(PlanError::ArmTooSlow { found: accel, unit: "mm/s^2", key: "robot.max_accel_mm_s2", limit: cfg.robot.max_accel_mm_s2 });
            }
        }
        let phantom = Phantom::generate(&phantom_cfg, &sequence.probe, stage.reach_mm(), cfg.sequence.depth_mm, cfg.run.seed);
        Ok(Plan { sequence, phantom, stage })
    }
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
        let Plan { sequence, phantom, stage } = Plan::new(cfg)?;
        let mut synth = Synthesiser::plan(&sequence, &cfg.scanner, &cfg.phantom, cfg.run.seed);
        let probe_start = WorldMm(cfg.robot.start_position_mm);
        // The receive gain is set at the start: probe at its start pose,
        // stage at rest (where the first frame is acquired).
        synth.calibrate(&phantom, FrameMotion::at_rest(ProbeMm::ZERO));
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

    /// Acquires one frame whose first transmit fires `t_s` after the start
    /// of the acquisition, with the probe at `probe` moving at
    /// `probe_velocity` (world frame, mm/s), into `rf`
    /// (`[event][channel][sample]`). `frame` seeds the frame's thermal noise.
    pub fn acquire(&mut self, frame: u64, t_s: f64, probe: &Pose, probe_velocity: WorldMm, rf: &mut [i16]) -> Result<SimTruth, PlanError> {
        if rf.len() != self.frame_len() {
            return Err(PlanError::BufferSize { got: rf.len(), needed: self.frame_len() });
        }
        let stage = self.stage.displacement(t_s);
        // Phantom point p sits at probe_start + p + stage in the world; in the
        // probe frame that is p plus this one offset, which changes at the
        // stage's velocity less the probe's.
        let offset = probe.to_probe(self.probe_start + stage);
        let dt = 1e-3;
        let later = Pose { position: probe.position + probe_velocity * dt, rotation_deg: probe.rotation_deg };
        let offset_later = later.to_probe(self.probe_start + self.stage.displacement(t_s + dt));
        let velocity_mm_s = [0, 1, 2].map(|i| (offset_later.0[i] - offset.0[i]) / dt);
        self.synth.synthesise(&self.phantom, FrameMotion { offset, velocity_mm_s, t_s }, frame, rf);
        Ok(SimTruth { stage_mm: stage, target_probe: self.target_in_probe(t_s, probe), stage_moving: self.stage.is_moving(t_s) as u32, _reserved: 0 })
    }

    /// The bubbles of the last frame acquired, phantom frame.
    pub fn bubbles(&self) -> &[Bubble] {
        self.synth.bubbles_last_frame()
    }

    /// A point of the phantom frame in the probe frame, with the probe at
    /// `probe` and the stage at `t_s`.
    pub fn phantom_to_probe(&self, p_mm: [f64; 3], t_s: f64, probe: &Pose) -> ProbeMm {
        probe.to_probe(self.probe_start + WorldMm(p_mm) + self.stage.displacement(t_s))
    }
}
