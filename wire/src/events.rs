//! The run's event log, `events.jsonl` in the run folder: one JSON object a
//! line for every event a person reviewing the run must see (a hold that
//! began, tracking lost and found again, a target refused, a stage that
//! died, a safety level that acted). Events are edges, not samples: a hold
//! that lasts a thousand frames is one event when it begins and one when it
//! ends, with the count.
//!
//! Every stage and the supervisor append to the same file. Each event is one
//! `write` of one line to a file opened with `O_APPEND`, so lines from
//! different processes never interleave. The lines are written by a thread
//! of each log ([`crate::records`]), into space the supervisor reserved when
//! the run started: a slow or full disk never holds up, or loses, an event.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The event log's file name in the run folder.
pub const EVENTS_FILE: &str = "events.jsonl";

/// Which part of the safety model an event belongs to. `Tracking` is the
/// control loop's own behaviour (holds, losses, resumptions); 1 to 4 are
/// the four safety levels of the design.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Level {
    Tracking,
    CommandBounds,
    ControllerLimits,
    EStop,
    PowerCut,
    /// A stage's life: started, exited, restarted.
    Stage,
}

impl Level {
    /// The design's number for the level; 0 for tracking and stage events.
    pub fn number(self) -> u8 {
        match self {
            Level::Tracking | Level::Stage => 0,
            Level::CommandBounds => 1,
            Level::ControllerLimits => 2,
            Level::EStop => 3,
            Level::PowerCut => 4,
        }
    }
}

/// One line of `events.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// The shared monotonic clock ([`crate::clock::now_ns`]).
    pub t_ns: u64,
    /// Wall-clock time, for people: milliseconds since the Unix epoch.
    pub unix_ms: u64,
    /// The process that saw it.
    pub stage: String,
    pub level: Level,
    pub safety_level: u8,
    /// What happened, in a word or two ("target-outran-arm", "exited").
    pub cause: String,
    /// What was done about it ("hold", "restart", "power-cut").
    pub action: String,
    /// Details and how it ended, in words.
    pub outcome: String,
    /// The frame it concerns, where there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<u64>,
    /// Who asked, for an operator's action ("console", "command line").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// Appends events to a run's `events.jsonl`, through a writer thread
/// ([`crate::records`]): recording an event never waits for the disk and
/// never fails; an event the disk will not take is kept, tried again, and
/// printed on standard error if it is still unwritten when the log closes.
pub struct EventLog {
    path: PathBuf,
    stage: String,
    writer: crate::records::EventWriter,
    /// Every event this log recorded, in order (the supervisor's report
    /// counts them even when the file could not take them).
    recorded: Vec<Event>,
}

/// Space the supervisor reserves for `events.jsonl` when a run starts: about
/// 60 000 events, written even when the disk is full.
pub const RESERVED_BYTES: u64 = 16 << 20;

impl EventLog {
    /// Opens (or creates) the log of the run in `run_dir`, for `stage`.
    pub fn open(run_dir: &Path, stage: &str) -> std::io::Result<EventLog> {
        let path = run_dir.join(EVENTS_FILE);
        let writer = crate::records::EventWriter::open(&path)?;
        Ok(EventLog { path, stage: stage.to_string(), writer, recorded: Vec::new() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records one event (written by the log's thread, in order).
    pub fn record(&mut self, level: Level, cause: &str, action: &str, outcome: impl Into<String>, frame: Option<u64>) -> Event {
        self.record_from(None, level, cause, action, outcome, frame)
    }

    /// Records one event an operator asked for, with who asked (`source`).
    pub fn record_from(&mut self, source: Option<&str>, level: Level, cause: &str, action: &str, outcome: impl Into<String>, frame: Option<u64>) -> Event {
        let unix_ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        let event = Event {
            t_ns: crate::clock::now_ns(),
            unix_ms,
            stage: self.stage.clone(),
            level,
            safety_level: level.number(),
            cause: cause.to_string(),
            action: action.to_string(),
            outcome: outcome.into(),
            frame,
            source: source.map(str::to_string),
        };
        let mut line = serde_json::to_string(&event).expect("an event serialises");
        line.push('\n');
        self.writer.send(line);
        self.recorded.push(event.clone());
        event
    }

    /// Every event recorded through this log.
    pub fn recorded(&self) -> &[Event] {
        &self.recorded
    }

    /// Events recorded but not (yet) on the disk.
    pub fn unwritten(&self) -> u64 {
        self.writer.unwritten.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Writes what is queued; returns the lines the disk would not take
    /// (the caller shows them where a person sees them).
    pub fn close(&mut self) -> Vec<String> {
        self.writer.close()
    }
}

impl std::fmt::Debug for EventLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EventLog").field("path", &self.path).field("stage", &self.stage).field("recorded", &self.recorded.len()).finish()
    }
}

/// Reads a run's events; a line that does not parse is an error naming it.
pub fn read(run_dir: &Path) -> std::io::Result<Vec<Event>> {
    let path = run_dir.join(EVENTS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}:{}: {e}", path.display(), i + 1))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_from_several_writers_are_whole_lines_in_order_of_writing() {
        let dir = std::env::temp_dir().join(format!("tandem-events-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let threads: Vec<_> = (0..4)
            .map(|w| {
                let dir = dir.clone();
                std::thread::spawn(move || {
                    let mut log = EventLog::open(&dir, &format!("writer-{w}")).unwrap();
                    for i in 0..200 {
                        log.record(Level::Tracking, "hold", "hold", format!("{w} {i} {}", "x".repeat(300)), Some(i));
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let events = read(&dir).unwrap();
        assert_eq!(events.len(), 800);
        for w in 0..4 {
            let frames: Vec<u64> = events.iter().filter(|e| e.stage == format!("writer-{w}")).map(|e| e.frame.unwrap()).collect();
            assert_eq!(frames, (0..200).collect::<Vec<_>>(), "each writer's events in its order");
        }
        let e = &events[0];
        assert_eq!((e.level, e.safety_level), (Level::Tracking, 0));
        std::fs::write(dir.join(EVENTS_FILE), "not json\n").unwrap();
        let err = read(&dir).unwrap_err().to_string();
        assert!(err.contains("events.jsonl:1"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
