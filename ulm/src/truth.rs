//! The simulator's truth for each frame, from `acquire-frames.csv`: where
//! the landmark really was in the probe frame, and whether the stage moved.
//! A real recording has no such file; everything that needs it says so.

use crate::UlmError;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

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

/// Every bubble's true position in the probe frame, per frame number, read
/// from the file a frame at a time: at 1e6 bubbles per mL a 70 s
/// recording's truth is 0.65 GB of text, which held in memory (with its
/// parse) took a reconstruction's peak from 0.3 to 1.2 GB, and grew with
/// the recording's length.
#[derive(Debug, Clone)]
pub struct BubbleTruth {
    path: PathBuf,
    /// Each frame's lines: byte ranges in the file (one when the recorder
    /// wrote the frame's bubbles together, as it does).
    frames: HashMap<u64, Vec<(u64, u64)>>,
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrueBubble {
    pub id: u64,
    pub probe_mm: [f64; 3],
}

impl BubbleTruth {
    /// Indexes `dir/truth-bubbles.csv` for the frames in `frames` (all:
    /// None); `Ok(None)` when the run has none.
    pub fn read(dir: &Path, frames: Option<&std::ops::Range<u64>>) -> Result<Option<BubbleTruth>, UlmError> {
        use std::io::BufRead;
        let path = dir.join(BUBBLES_CSV);
        let bad = |why: String| UlmError::Truth { path: path.display().to_string(), why };
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(bad(e.to_string())),
        };
        let mut reader = std::io::BufReader::with_capacity(1 << 20, file);
        let mut line = String::new();
        reader.read_line(&mut line).map_err(|e| bad(e.to_string()))?;
        if !line.starts_with("frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm") {
            return Err(bad("the header must start frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm".into()));
        }
        let mut offset = line.len() as u64;
        let mut index: HashMap<u64, Vec<(u64, u64)>> = HashMap::new();
        for n in 2.. {
            line.clear();
            let len = reader.read_line(&mut line).map_err(|e| bad(e.to_string()))? as u64;
            if len == 0 {
                break;
            }
            let start = offset;
            offset += len;
            if !line.ends_with('\n') {
                break; // a torn last line
            }
            let first = line.split(',').next().unwrap_or("");
            let frame = first.parse::<u64>().map_err(|_| bad(format!("line {n}: frame {first:?}")))?;
            if frames.is_some_and(|r| !r.contains(&frame)) {
                continue;
            }
            let ranges = index.entry(frame).or_default();
            match ranges.last_mut() {
                Some(last) if last.1 == start => last.1 = offset,
                _ => ranges.push((start, offset)),
            }
        }
        Ok(Some(BubbleTruth { path, frames: index }))
    }

    /// The true bubbles of `frame` (none when the file lists none for it).
    pub fn frame(&self, frame: u64) -> Result<Vec<TrueBubble>, UlmError> {
        use std::io::{Read, Seek};
        let Some(ranges) = self.frames.get(&frame) else { return Ok(Vec::new()) };
        let bad = |why: String| UlmError::Truth { path: self.path.display().to_string(), why };
        let mut file = std::fs::File::open(&self.path).map_err(|e| bad(e.to_string()))?;
        let mut out = Vec::new();
        let mut text = String::new();
        for &(start, end) in ranges {
            text.clear();
            file.seek(std::io::SeekFrom::Start(start)).map_err(|e| bad(e.to_string()))?;
            (&mut file).take(end - start).read_to_string(&mut text).map_err(|e| bad(e.to_string()))?;
            for line in text.lines() {
                let f: Vec<&str> = line.split(',').collect();
                if f.len() < 5 {
                    return Err(bad(format!("frame {frame}: {line:?} has fewer than 5 fields")));
                }
                let num = |i: usize| f[i].parse::<f64>().map_err(|_| bad(format!("frame {frame}: {:?} is not a number", f[i])));
                let id = f[1].parse::<u64>().map_err(|_| bad(format!("frame {frame}: bubble {:?}", f[1])))?;
                out.push(TrueBubble { id, probe_mm: [num(2)?, num(3)?, num(4)?] });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tandem-truth-test-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(BUBBLES_CSV), text).unwrap();
        dir
    }

    #[test]
    fn bubbles_are_read_a_frame_at_a_time_and_bad_lines_are_named() {
        let header = "frame,bubble,x_probe_mm,y_probe_mm,z_probe_mm,x_phantom_mm,y_phantom_mm,z_phantom_mm\n";
        let dir = folder("good", &format!("{header}0,7,1.5,-2,26.9,0,0,0\n0,8,0.25,0.5,27.1,0,0,0\n1,7,1.6,-2,26.9,0,0,0\n3,9,0,0,27,0,0,0\n4,9,0,0"));
        let all = BubbleTruth::read(&dir, None).unwrap().unwrap();
        assert_eq!(all.frame(0).unwrap(), vec![TrueBubble { id: 7, probe_mm: [1.5, -2.0, 26.9] }, TrueBubble { id: 8, probe_mm: [0.25, 0.5, 27.1] }]);
        assert_eq!(all.frame(1).unwrap().len(), 1);
        // None listed, and the torn last line (the recorder killed writing it).
        assert!(all.frame(2).unwrap().is_empty() && all.frame(4).unwrap().is_empty());
        let some = BubbleTruth::read(&dir, Some(&(1..4))).unwrap().unwrap();
        assert!(some.frame(0).unwrap().is_empty());
        assert_eq!(some.frame(3).unwrap(), vec![TrueBubble { id: 9, probe_mm: [0.0, 0.0, 27.0] }]);
        assert!(BubbleTruth::read(&dir.join("nothing"), None).unwrap().is_none(), "a real recording has no truth");

        let bad = folder("bad", &format!("{header}0,7,1.5,x,26.9,0,0,0\n"));
        let e = BubbleTruth::read(&bad, None).unwrap().unwrap().frame(0).unwrap_err().to_string();
        assert!(e.contains("frame 0") && e.contains("\"x\" is not a number"), "{e}");
        let headless = folder("headless", "0,7,1.5,2,26.9\n");
        assert!(BubbleTruth::read(&headless, None).unwrap_err().to_string().contains("the header must start"));
        for d in [dir, bad, headless] {
            std::fs::remove_dir_all(d).unwrap();
        }
    }
}
