//! The simulator's truth for each frame, from `acquire-frames.csv`: where
//! the landmark really was in the probe frame, and whether the stage moved.
//! A real recording has no such file; everything that needs it says so.

use crate::UlmError;
use std::collections::HashMap;
use std::path::Path;

/// The file's text, or None when there is no such file (a real recording
/// has no truth).
fn read_if_there(path: &Path) -> Result<Option<String>, UlmError> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(Some(t)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(UlmError::Truth { path: path.display().to_string(), why: e.to_string() }),
    }
}

/// Name of the scanner's per-frame table in a run folder.
pub const FRAMES_CSV: &str = "acquire-frames.csv";

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTruth {
    pub t_s: f64,
    /// The landmark's centre in the probe frame, mm.
    pub target_probe_mm: [f64; 3],
    pub stage_moving: bool,
}

/// Per frame number.
#[derive(Debug, Clone, Default)]
pub struct Truth {
    pub frames: HashMap<u64, FrameTruth>,
}

impl Truth {
    /// Reads `dir/acquire-frames.csv`; `Ok(None)` when the run has none.
    pub fn read(dir: &Path) -> Result<Option<Truth>, UlmError> {
        let path = dir.join(FRAMES_CSV);
        let Some(text) = read_if_there(&path)? else { return Ok(None) };
        let bad = |why: String| UlmError::Truth { path: path.display().to_string(), why };
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().ok_or_else(|| bad("empty".into()))?.split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).ok_or_else(|| bad(format!("no column {name:?} (is this a tandem run folder?)")));
        let (frame, t, moving) = (col("frame")?, col("t_s")?, col("stage_moving")?);
        let target = [col("target_x")?, col("target_y")?, col("target_z")?];
        let mut frames = HashMap::new();
        for (n, line) in lines.enumerate() {
            let f: Vec<&str> = line.split(',').collect();
            if f.len() < header.len() {
                // A run killed while writing its last line.
                continue;
            }
            let num = |i: usize| f[i].parse::<f64>().map_err(|_| bad(format!("line {}: {:?} is not a number", n + 2, f[i])));
            let id = f[frame].parse::<u64>().map_err(|_| bad(format!("line {}: frame {:?}", n + 2, f[frame])))?;
            frames.insert(
                id,
                FrameTruth {
                    t_s: num(t)?,
                    target_probe_mm: [num(target[0])?, num(target[1])?, num(target[2])?],
                    stage_moving: f[moving] == "true" || f[moving] == "1",
                },
            );
        }
        Ok(Some(Truth { frames }))
    }
}

/// Name of the bubbles' truth in a run folder.
pub const BUBBLES_CSV: &str = "truth-bubbles.csv";

/// Every bubble's true position in the probe frame, per frame number.
#[derive(Debug, Clone, Default)]
pub struct BubbleTruth {
    pub frames: HashMap<u64, Vec<TrueBubble>>,
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrueBubble {
    pub id: u64,
    pub probe_mm: [f64; 3],
}

impl BubbleTruth {
    /// Reads `dir/truth-bubbles.csv` for the frames in `frames` (all:
    /// None); `Ok(None)` when the run has none.
    pub fn read(dir: &Path, frames: Option<&std::ops::Range<u64>>) -> Result<Option<BubbleTruth>, UlmError> {
        let path = dir.join(BUBBLES_CSV);
        let Some(text) = read_if_there(&path)? else { return Ok(None) };
        let bad = |why: String| UlmError::Truth { path: path.display().to_string(), why };
        let mut lines = text.lines();
        if !lines.next().is_some_and(|h| h.starts_with("frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm")) {
            return Err(bad("the header must start frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm".into()));
        }
        let mut out = BubbleTruth::default();
        for (n, line) in lines.enumerate() {
            let f: Vec<&str> = line.split(',').collect();
            if f.len() < 5 {
                continue; // a torn last line
            }
            let frame = f[0].parse::<u64>().map_err(|_| bad(format!("line {}: frame {:?}", n + 2, f[0])))?;
            if frames.is_some_and(|r| !r.contains(&frame)) {
                continue;
            }
            let num = |i: usize| f[i].parse::<f64>().map_err(|_| bad(format!("line {}: {:?} is not a number", n + 2, f[i])));
            let id = f[1].parse::<u64>().map_err(|_| bad(format!("line {}: bubble {:?}", n + 2, f[1])))?;
            out.frames.entry(frame).or_default().push(TrueBubble { id, probe_mm: [num(2)?, num(3)?, num(4)?] });
        }
        Ok(Some(out))
    }
}
