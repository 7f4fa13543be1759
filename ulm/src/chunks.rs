//! A reconstruction's work on disk, in chunks: the unit that is resumed
//! after an interruption and split across machines.
//!
//! `<out>/chunks/run.json` says what the chunks were made from (the
//! recording's identity and every parameter that changes a result; not the
//! threads, jobs or shard). `psf.json` is the PSF every chunk used. Chunk
//! `c` holds the selected frames `[c K, (c + 1) K)`: per frame the motion,
//! the localisations (probe frame and reference frame) and their scores
//! (`c000012.json`), and the chunk's sums of the B-mode and the contrast
//! power volumes (`c000012-bmode.nii`, `c000012-power.nii`). The JSON is
//! written last, through a rename: a chunk is complete when its JSON is
//! there, so an interrupted chunk is redone, never half-used. Numbers go
//! through JSON exactly (shortest round-trip form), so chunks read back
//! give exactly the maps of a run that never stopped.

use crate::UlmError;
use crate::localise::Psf;
use crate::motion::FrameMotion;
use crate::score::Score;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const DIR: &str = "chunks";
pub const RUN_JSON: &str = "run.json";
pub const PSF_JSON: &str = "psf.json";

/// One localisation, in the probe frame as acquired and in the reference
/// frame (the motion taken off).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Localisation {
    pub probe_mm: [f64; 3],
    pub reference_mm: [f64; 3],
    pub ncc: f32,
    pub amplitude: f32,
    /// The true bubble within lambda/2 (nearest), when there is truth.
    pub truth_id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub frame: u64,
    pub t_s: f64,
    pub motion: FrameMotion,
    /// The landmark's true displacement, when the run has truth.
    pub true_motion_mm: Option<[f64; 3]>,
    pub found: Vec<Localisation>,
    /// The true bubbles near the scored zone, probe frame (None without
    /// truth).
    pub truth_mm: Option<Vec<[f64; 3]>>,
    pub score: Option<Score>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Chunk {
    pub chunk: usize,
    pub frames: Vec<FrameRecord>,
    pub skipped_bad_checksum: Vec<u64>,
    /// Frames summed into the chunk's B-mode volume.
    pub bmode_frames: usize,
}

/// What a set of chunks was made from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub recording: serde_json::Value,
    pub params: serde_json::Value,
    pub chunks: usize,
    pub chunk_frames: usize,
    /// The contrast region (also the mean B-mode's) and the grid the
    /// motion is measured on (None: no motion correction).
    pub region: wire::Grid,
    pub motion: Option<wire::Grid>,
    pub has_truth: bool,
    pub wavelength_mm: f64,
}

fn fail(path: &Path, why: impl ToString) -> UlmError {
    UlmError::Write { path: path.display().to_string(), why: why.to_string() }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), UlmError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(|e| fail(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| fail(path, e))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>, UlmError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(UlmError::Input(format!("{}: {e}", path.display()))),
    };
    serde_json::from_str(&text).map(Some).map_err(|e| UlmError::Input(format!("{}: not a chunk file of this version ({e}): delete it to redo it", path.display())))
}

/// A folder of chunks.
#[derive(Debug, Clone)]
pub struct Store {
    pub dir: PathBuf,
}

impl Store {
    pub fn at(out: &Path) -> Store {
        Store { dir: out.join(DIR) }
    }

    fn json(&self, c: usize) -> PathBuf {
        self.dir.join(format!("c{c:06}.json"))
    }

    pub fn volume_path(&self, c: usize, what: &str) -> PathBuf {
        self.dir.join(format!("c{c:06}-{what}.nii"))
    }

    /// Takes the folder for `identity`: creates it, or checks that what it
    /// holds was made from the same recording and parameters.
    pub fn claim(&self, identity: &RunIdentity) -> Result<(), UlmError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| fail(&self.dir, e))?;
        let path = self.dir.join(RUN_JSON);
        match read_json::<RunIdentity>(&path)? {
            Some(held) if held == *identity => Ok(()),
            Some(held) => Err(UlmError::Input(format!(
                "{} holds chunks made from another recording or other parameters ({}): give another --out, or delete that folder to start over",
                self.dir.display(),
                differences(&held, identity)
            ))),
            None => write_atomic(&path, serde_json::to_string_pretty(identity).expect("serialises").as_bytes()),
        }
    }

    pub fn identity(&self) -> Result<RunIdentity, UlmError> {
        let path = self.dir.join(RUN_JSON);
        read_json(&path)?.ok_or_else(|| UlmError::Input(format!("{}: not there; is {} the output of `ulm reconstruct`?", path.display(), self.dir.display())))
    }

    pub fn psf(&self) -> Result<Option<Psf>, UlmError> {
        read_json(&self.dir.join(PSF_JSON))
    }

    pub fn put_psf(&self, psf: &Psf) -> Result<(), UlmError> {
        write_atomic(&self.dir.join(PSF_JSON), serde_json::to_string(psf).expect("serialises").as_bytes())
    }

    pub fn is_done(&self, c: usize) -> bool {
        self.json(c).exists()
    }

    pub fn get(&self, c: usize) -> Result<Option<Chunk>, UlmError> {
        read_json(&self.json(c))
    }

    /// Writes a chunk: its volumes first, its JSON last.
    pub fn put(&self, chunk: &Chunk, volumes: &[(&str, formats::Volume)]) -> Result<(), UlmError> {
        for (what, v) in volumes {
            let path = self.volume_path(chunk.chunk, what);
            // (The NIfTI writer re-derives a name's extensions: keep one.)
            let tmp = self.dir.join(format!("c{:06}-{what}-partial.nii", chunk.chunk));
            formats::write_nifti(&tmp, v).map_err(|e| fail(&tmp, e))?;
            std::fs::rename(&tmp, &path).map_err(|e| fail(&path, e))?;
        }
        write_atomic(&self.json(chunk.chunk), serde_json::to_string(chunk).expect("serialises").as_bytes())
    }

    pub fn volume(&self, c: usize, what: &str) -> Result<formats::Volume, UlmError> {
        let path = self.volume_path(c, what);
        formats::read_nifti(&path).map_err(|e| UlmError::Input(format!("{}: {e} (delete chunk {c}'s files to redo it)", path.display())))
    }
}

/// Which top-level fields of two identities differ, for the message.
fn differences(a: &RunIdentity, b: &RunIdentity) -> String {
    let (a, b) = (serde_json::to_value(a).expect("serialises"), serde_json::to_value(b).expect("serialises"));
    let mut out = Vec::new();
    for (k, v) in a.as_object().expect("an object") {
        match (v, &b[k]) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                for (kk, vv) in x {
                    if y.get(kk) != Some(vv) {
                        out.push(format!("{k}.{kk}: {vv} there, {} now", y.get(kk).unwrap_or(&serde_json::Value::Null)));
                    }
                }
            }
            (x, y) if x != y => out.push(format!("{k}: {x} there, {y} now")),
            _ => {}
        }
    }
    out.join("; ")
}

/// `I/N`: shard I (from 0) of N.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn parse(s: &str) -> Result<Shard, String> {
        let bad = || format!("{s:?}: expected I/N with 0 <= I < N (the shard's index from 0, as in a Slurm array --array=0-N-1 or a Kubernetes indexed job)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (i.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The chunks this shard takes: every N-th, from I.
    pub fn chunks(&self, total: usize) -> Vec<usize> {
        (self.index..total).step_by(self.count).collect()
    }
}
