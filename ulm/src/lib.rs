//! Offline analysis of a recording (a run folder: `rf.bin`, `rf-index.csv`,
//! `sequence.json`, and the simulator's truth in `acquire-frames.csv` when
//! there is one).
//!
//! - [`residual`]: the paper's residual-motion evaluation: the landmark's
//!   weighted centroid in fine B-mode every frame, its displacement from the
//!   first frame, the motion onset, mean and SD during motion, and beside
//!   them the truth and the centroid method's own error.
//! - [`bubbles`]: contrast volumes (AM, CoV, 0.1 mm), denoised, the PSF
//!   from isolated bubbles, every bubble localised ([`localise`]) and
//!   scored against the truth with PALA's definitions ([`score`]).
//! - [`reconstruct`]: the whole chain, in chunks that resume and split
//!   across machines ([`chunks`]): motion correction ([`motion`]),
//!   Lagrangian contrast volumes, localisation, tracks ([`tracks`]),
//!   density and speed maps at 20 um ([`maps`]), the resolution by Fourier
//!   shell correlation ([`fsc`]) beside the one the true bubbles' own
//!   tracks give ([`true_tracks`]), mean B-mode, power Doppler and their
//!   projections ([`images`]).
//! - [`compare`]: several runs' projections and figures side by side.
//!
//! Algorithms are plain functions over a [`acquire::recording::Recording`];
//! the `ulm` binary only parses arguments and writes files.

pub mod bubbles;
pub mod chunks;
pub mod compare;
pub mod fsc;
pub mod images;
pub mod localise;
pub mod maps;
pub mod motion;
pub mod page;
pub mod plans;
pub mod reconstruct;
pub mod residual;
pub mod score;
pub mod stats;
pub mod tracks;
pub mod true_tracks;
pub mod truth;

/// The recording's indices of the frames numbered in `frames` (all: None),
/// every `every`-th of them (`every` at least 1).
pub fn select_frames(rec: &acquire::recording::Recording, frames: Option<&std::ops::Range<u64>>, every: usize) -> Vec<usize> {
    (0..rec.len()).filter(|&i| frames.is_none_or(|r| r.contains(&rec.frames[i].frame))).step_by(every.max(1)).collect()
}

/// When a frame was acquired, s from the recording's frame 0, on the
/// scanner's volume clock: the world's time even in a run slowed down by
/// `run.time_scale` (whose host timestamps run that much slower), and free
/// of the host's timing jitter. A track's speed is measured on it.
pub fn acquisition_time_s(rec: &acquire::recording::Recording, entry: &acquire::recording::IndexEntry) -> f64 {
    entry.frame as f64 / rec.sequence.volume_rate_hz
}

#[derive(Debug, thiserror::Error)]
pub enum UlmError {
    #[error(transparent)]
    Recording(#[from] acquire::recording::RecordError),
    #[error(transparent)]
    Beamform(#[from] beamform::BeamformError),
    #[error("{path}: {why}")]
    Truth { path: String, why: String },
    #[error("{0}")]
    Input(String),
    #[error("writing {path}: {why}")]
    Write { path: String, why: String },
}
