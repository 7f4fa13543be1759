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
use crate::score::Scores;
use crate::truth::TrueBubble;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What a chunk holds, in `run.json`'s `params.chunk_format` (2: the true
/// bubbles' positions; 3: scores split by crowding; 5: frame times on the
/// scanner's volume clock, not the host's, and the motion's trust with the
/// landmark's echo).
pub const CHUNK_FORMAT: u64 = 5;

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
    pub truth: Option<Vec<TrueBubble>>,
    pub score: Option<Scores>,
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
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| UlmError::Input(format!("{}: not a chunk file of this version ({e}): delete it to redo it", path.display())))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::score::Score;
    use wire::{Grid, ProbeMm};

    fn identity(every: usize) -> RunIdentity {
        RunIdentity {
            recording: serde_json::json!({"frames": 100}),
            params: serde_json::json!({"every": every, "voxel_mm": 0.1}),
            chunks: 3,
            chunk_frames: 40,
            region: Grid::centred(ProbeMm([0.0, 0.0, 27.0]), [0.1; 3], [4, 5, 6]),
            motion: None,
            has_truth: true,
            wavelength_mm: 0.197,
        }
    }

    fn chunk(c: usize) -> Chunk {
        let lost = FrameMotion { confidence: 0.1, ..FrameMotion::LOST };
        let found = Localisation { probe_mm: [0.1, -0.2, 27.03], reference_mm: [0.1 + 1.0 / 3.0, -0.2, 27.03], ncc: 0.93, amplitude: 5.5e3, truth_id: Some(7) };
        let frame = |f: u64, motion: FrameMotion| FrameRecord {
            frame: f,
            t_s: f as f64 / 85.0,
            motion,
            true_motion_mm: Some([1e-3, 0.0, -2e-3]),
            found: vec![found],
            truth: Some(vec![TrueBubble { id: 7, probe_mm: [0.1, -0.2, 27.0] }]),
            score: Some(Scores { isolated: Score { tp: 1, ..Score::default() }, ..Scores::default() }),
        };
        Chunk {
            chunk: c,
            frames: vec![frame(40 * c as u64, FrameMotion::NONE), frame(40 * c as u64 + 1, lost)],
            skipped_bad_checksum: vec![3],
            bmode_frames: 1,
        }
    }

    #[test]
    fn chunks_come_back_exactly_a_chunk_is_done_when_its_json_is_there_and_other_parameters_are_refused() {
        let out = std::env::temp_dir().join(format!("tandem-chunks-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let store = Store::at(&out);
        store.claim(&identity(1)).unwrap();
        store.claim(&identity(1)).unwrap();
        let e = store.claim(&identity(2)).unwrap_err().to_string();
        assert!(e.contains("params.every: 1 there, 2 now"), "{e}");
        assert_eq!(store.identity().unwrap(), identity(1));

        assert!(!store.is_done(1) && store.get(1).unwrap().is_none());
        let volume =
            formats::Volume { data: (0..120).map(|v| v as f32 * 0.25).collect(), dims: [4, 5, 6], spacing_mm: [0.1; 3], origin_mm: [-0.15, -0.2, 26.75] };
        store.put(&chunk(1), &[("power", volume.clone())]).unwrap();
        assert!(store.is_done(1) && !store.is_done(0));
        // Exactly, NaN (a lost frame) included.
        let back = store.get(1).unwrap().unwrap();
        assert!(back.frames[1].motion.displacement_mm.iter().all(|v| v.is_nan()));
        let (mut a, mut b) = (back, chunk(1));
        a.frames[1].motion.displacement_mm = [0.0; 3];
        b.frames[1].motion.displacement_mm = [0.0; 3];
        assert_eq!(a, b);
        assert_eq!(store.volume(1, "power").unwrap().data, volume.data);
        // No temporary file is left; a damaged chunk says how to redo it.
        assert!(std::fs::read_dir(&store.dir).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains("partial")));
        std::fs::write(store.dir.join("c000002.json"), "{\"chunk\": 2").unwrap();
        let e = store.get(2).unwrap_err().to_string();
        assert!(e.contains("c000002.json") && e.contains("delete it to redo it"), "{e}");
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn shards_split_the_chunks_between_them() {
        assert_eq!(Shard::parse("1/3").unwrap().chunks(8), vec![1, 4, 7]);
        assert_eq!(Shard::WHOLE.chunks(3), vec![0, 1, 2]);
        let all: Vec<usize> = (0..3).flat_map(|i| Shard { index: i, count: 3 }.chunks(8)).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        assert_eq!(all, (0..8).collect::<Vec<_>>());
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(Shard::parse(bad).unwrap_err().contains("expected I/N"), "{bad}");
        }
    }
}
