//! What can go wrong planning or running a beamformer.

#[derive(Debug, thiserror::Error)]
pub enum BeamformError {
    #[error("the sequence has {1} transmit events; event {0} does not exist")]
    NoSuchEvent(usize, usize),
    #[error("the grid has no voxels")]
    EmptyGrid,
    #[error("the grid starts at depth {0} mm: every voxel must lie below the probe face (z > 0)")]
    GridAboveProbe(f64),
    #[error("{0} = {1} is out of range")]
    BadParameter(&'static str, f64),
    #[error("the RF frame holds {got} samples, not a whole number of events of {per_event}")]
    FrameSize { got: usize, per_event: usize },
    #[error("the RF frame holds {got} samples; its sequence needs {needed} (events x channels x samples)")]
    FrameLength { got: usize, needed: usize },
    #[error("the output holds {got} voxels, the grid has {needed}")]
    OutputSize { got: usize, needed: usize },
    #[error("the scratch buffers were made for another plan: use plan.scratch()")]
    ScratchMismatch,
    #[error("kernel {0:?} is not supported by this CPU: use \"auto\" or \"portable\"")]
    KernelUnavailable(&'static str),
    #[error("the plan was made for {planned} channel data, and was given {given}: make the plan with BeamformParams::input matching the data")]
    InputMismatch { planned: &'static str, given: &'static str },
    #[error("the IQ channel data hold a {0} value at sample {1}: check the file (NaN or infinite values cannot be beamformed)")]
    NotFinite(&'static str, usize),
    #[error("the lattice kernel does not apply: {0} (use kernel \"auto\", \"avx2\" or \"portable\")")]
    NotALattice(&'static str),
    #[error("the sequence has no full-aperture transmit to form a volume from")]
    NoFullTransmit,
    #[error("the sequence fires no amplitude-modulation halves: contrast volumes need sequence.kind = \"am\" (B-mode still works)")]
    NoAmplitudeModulation,
    #[error("sub-aperture {0} lacks half A or half B of the amplitude-modulation triplet")]
    IncompleteAmplitudeModulation(u32),
    #[error("beamform.aperture = {0}")]
    Aperture(String),
    #[error("cannot start the worker threads: {0}")]
    Threads(String),
    #[error(
        "no landmark in the volume: the brightest spot is only {contrast_db:.1} dB above the median (needs {needed_db} dB); is the landmark inside the locating volume?"
    )]
    NoLandmark { contrast_db: f64, needed_db: f64 },
    #[error("GPU: {0}")]
    Gpu(String),
    #[error("beamform.device = \"gpu\": this build has no GPU engine (built without the \"gpu\" feature); rebuild with it, or use \"cpu\"")]
    NoGpuEngine,
}
