//! Loading a pipeline file: parse, apply `--set` overrides, validate, and
//! say exactly what is wrong and where before anything starts.
//!
//! The file is deserialised on its own first, so a syntax error, an unknown
//! key or a wrong type is reported with the file's own line and caret. The
//! overrides are then applied to the complete pipeline (every default filled
//! in), so `--set` can name any key and an unknown one is refused by name.
//! Finally every value is checked against its rule; a broken rule names the
//! key, the line it came from (or the override), and what is expected.

use std::fmt;
use std::path::{Path, PathBuf};
use wire::config::{Invalid, Pipeline};
use wire::sequence::SequenceDescriptor;

pub use wire::config::Override;

/// Why a pipeline could not be loaded.
#[derive(Debug)]
pub enum LoadError {
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Syntax, unknown key or wrong type in the file (the message carries
    /// the line and a caret).
    Parse {
        path: PathBuf,
        message: String,
    },
    BadOverride {
        text: String,
        why: String,
    },
    /// The file has no `[safety]` section: its limits are never assumed.
    NoSafety {
        path: PathBuf,
    },
    /// Values that break their rules, each with where it came from.
    Invalid {
        path: PathBuf,
        problems: Vec<(Invalid, Origin)>,
    },
    /// The probe, phantom or motion files it names cannot be used.
    Plan {
        path: PathBuf,
        message: String,
    },
}

/// Where a value came from.
#[derive(Debug, Clone, PartialEq)]
pub enum Origin {
    Line(usize),
    Override(String),
    Default,
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LoadError::Read { path, source } => write!(f, "cannot read pipeline file {}: {source}", path.display()),
            LoadError::Parse { path, message } => write!(f, "{}: {}", path.display(), message.trim_end()),
            LoadError::BadOverride { text, why } => write!(f, "--set {text}: {why}"),
            LoadError::NoSafety { path } => write!(
                f,
                "{}: no [safety] section: the arm's workspace and limits are never assumed; copy the [safety] section of pipelines/demo.toml and check its values for this setup",
                path.display()
            ),
            LoadError::Plan { path, message } => write!(f, "{}: {message}", path.display()),
            LoadError::Invalid { path, problems } => {
                write!(f, "{}: {} invalid value{}:", path.display(), problems.len(), if problems.len() == 1 { "" } else { "s" })?;
                for (p, origin) in problems {
                    let at = match origin {
                        Origin::Line(l) => format!("line {l}"),
                        Origin::Override(t) => format!("--set {t}"),
                        Origin::Default => "default".into(),
                    };
                    write!(f, "\n  {at}: {p}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for LoadError {}

impl From<wire::config::BadOverride> for LoadError {
    fn from(e: wire::config::BadOverride) -> LoadError {
        LoadError::BadOverride { text: e.text, why: e.why }
    }
}

/// Reads, overrides and validates a pipeline file.
pub fn load(path: &Path, overrides: &[Override]) -> Result<Pipeline, LoadError> {
    load_with_sequence(path, overrides).map(|(pipeline, _)| pipeline)
}

/// [`load`], with the sequence the scanner will acquire (or the recording replays).
pub fn load_with_sequence(path: &Path, overrides: &[Override]) -> Result<(Pipeline, SequenceDescriptor), LoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Read { path: path.into(), source })?;
    let file: Pipeline = toml::from_str(&text).map_err(|e| LoadError::Parse { path: path.into(), message: e.to_string() })?;
    let pipeline = wire::config::apply_overrides(&file, overrides)?;
    if let Err(problems) = pipeline.validate() {
        let problems = problems
            .into_iter()
            .map(|p| {
                let origin = origin_of(&p.key, &text, overrides);
                (p, origin)
            })
            .collect();
        return Err(LoadError::Invalid { path: path.into(), problems });
    }
    let has_safety = toml::from_str::<toml::Table>(&text).is_ok_and(|t| t.get("safety").is_some_and(|s| s.is_table()));
    if !has_safety {
        return Err(LoadError::NoSafety { path: path.into() });
    }
    let mut pipeline = pipeline;
    resolve_paths(&mut pipeline, path);
    // The files the pipeline names (probe, phantom, motion trace) are read
    // and checked now, before anything starts.
    let sequence = if pipeline.replay.from.is_empty() {
        acquire::Plan::new(&pipeline).map_err(|e| LoadError::Plan { path: path.into(), message: e.to_string() })?.sequence
    } else {
        acquire::recording::Recording::open(Path::new(&pipeline.replay.from))
            .map_err(|e| LoadError::Plan { path: path.into(), message: format!("replay.from: {e}") })?
            .sequence
    };
    // The tracking volume can be formed on this probe and sequence (its
    // aperture holds elements, its cube voxels).
    beamform::tracking::check(&sequence, &pipeline.beamform).map_err(|message| LoadError::Plan { path: path.into(), message })?;
    // A cap that holds no frame would record nothing at all.
    let frame_bytes = sequence.frame_len() as f64 * 2.0;
    let r = &pipeline.record;
    if r.enabled && r.max_gb > 0.0 && r.max_gb * 1e9 < frame_bytes {
        let problem = Invalid {
            key: "record.max_gb".into(),
            expected: format!("at least one frame of this sequence, {:.4} GB (or 0: no cap)", frame_bytes / 1e9),
            found: r.max_gb.to_string(),
        };
        let origin = origin_of(&problem.key, &text, overrides);
        return Err(LoadError::Invalid { path: path.into(), problems: vec![(problem, origin)] });
    }
    Ok((pipeline, sequence))
}

/// Files named relative: from the current folder if there, else from the
/// pipeline file's folder; made absolute, so every stage reads the same.
fn resolve_paths(p: &mut Pipeline, pipeline_file: &Path) {
    let base = pipeline_file.parent().unwrap_or(Path::new("."));
    for value in [&mut p.probe.file, &mut p.phantom.file, &mut p.motion.csv, &mut p.replay.from] {
        if value.is_empty() || Path::new(value.as_str()).is_absolute() {
            continue;
        }
        let here = Path::new(value.as_str());
        let found = if here.exists() { here.to_path_buf() } else { base.join(here) };
        if let Ok(abs) = std::path::absolute(&found) {
            *value = abs.display().to_string();
        }
    }
}

/// The line of `key` (dotted, optionally ending in `[i]`) in the file, the
/// override that set it, or the default.
fn origin_of(key: &str, text: &str, overrides: &[Override]) -> Origin {
    let plain = key.split('[').next().unwrap_or(key);
    if let Some(o) = overrides.iter().rev().find(|o| o.key.join(".") == plain) {
        return Origin::Override(o.text.clone());
    }
    let Ok(root) = toml::de::DeTable::parse(text) else { return Origin::Default };
    let mut table = root.get_ref();
    let parts: Vec<&str> = plain.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let Some((_, value)) = table.iter().find(|(k, _)| k.get_ref().as_ref() == *part) else {
            return Origin::Default;
        };
        if i + 1 == parts.len() {
            let line = text[..value.span().start.min(text.len())].matches('\n').count() + 1;
            return Origin::Line(line);
        }
        match value.get_ref().as_table() {
            Some(t) => table = t,
            None => return Origin::Default,
        }
    }
    Origin::Default
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pipeline file in a folder of its own, removed when dropped.
    struct File(PathBuf);

    impl std::ops::Deref for File {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    impl Drop for File {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(self.0.parent().expect("made below"));
        }
    }

    #[test]
    fn every_pipeline_file_in_the_repository_loads_and_validates() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../pipelines");
        let mut checked = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap();
            // A sweep file (its [[runs]]) is checked by the sweep's own tests.
            if path.extension().is_none_or(|e| e != "toml") || text.contains("[[runs]]") {
                continue;
            }
            if let Err(e) = load(&path, &[]) {
                panic!("{}: {e}", path.display());
            }
            checked.push(path.file_name().unwrap().to_string_lossy().into_owned());
        }
        checked.sort();
        assert!(checked.iter().any(|n| n == "demo.toml") && checked.iter().any(|n| n == "paper-ulm.toml"), "{checked:?}");
    }

    fn write(name: &str, text: &str) -> File {
        let dir = std::env::temp_dir().join(format!("tandem-pipeline-test-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        File(p)
    }

    #[test]
    fn overrides_parse_toml_values_and_bare_strings() {
        let o = Override::parse("motion.speed_mm_s=3.5").unwrap();
        assert_eq!(o.key, ["motion", "speed_mm_s"]);
        assert_eq!(o.value, toml::Value::Float(3.5));
        assert_eq!(Override::parse("tracking.enabled=false").unwrap().value, toml::Value::Boolean(false));
        assert_eq!(Override::parse("motion.direction=lateral").unwrap().value, toml::Value::String("lateral".into()));
        assert!(Override::parse("speed=3").is_err());
        assert!(Override::parse("motion.speed").is_err());
    }

    #[test]
    fn an_override_replaces_the_file_value_and_unknown_keys_are_named() {
        let p = write("o.toml", "[motion]\nspeed_mm_s = 2.0\n\n[safety]\n");
        let cfg = load(&p, &[Override::parse("motion.speed_mm_s=4").unwrap()]).unwrap();
        assert_eq!(cfg.motion.speed_mm_s, 4.0);
        let e = load(&p, &[Override::parse("motion.sped=4").unwrap()]).unwrap_err().to_string();
        assert!(e.contains("`sped`") && e.contains("speed_mm_s"), "{e}");
        let cfg = load(&p, &[Override::parse("stages.beamform.nice=7").unwrap()]).unwrap();
        assert_eq!(cfg.stages.beamform.nice, Some(7));
        let e = load(&p, &[Override::parse("motion.speed_mm_s=fast").unwrap()]).unwrap_err().to_string();
        assert!(e.contains("speed_mm_s") || e.contains("float"), "{e}");
    }

    #[test]
    fn invalid_values_name_the_line_or_the_override() {
        let p = write("v.toml", "[run]\nduration_s = 5\n\n[motion]\nspeed_mm_s = 45.0\n");
        let e = load(&p, &[Override::parse("sequence.volume_rate_hz=-3").unwrap()]).unwrap_err().to_string();
        assert!(e.contains("line 5: motion.speed_mm_s = 45"), "{e}");
        assert!(e.contains("--set sequence.volume_rate_hz=-3"), "{e}");
    }

    #[test]
    fn syntax_errors_carry_the_file_and_line() {
        let p = write("s.toml", "[run]\nduration_s = = 5\n");
        let e = load(&p, &[]).unwrap_err().to_string();
        assert!(e.contains("s.toml") && e.contains("line 2"), "{e}");
        let e = load(Path::new("/nonexistent/pipeline.toml"), &[]).unwrap_err().to_string();
        assert!(e.contains("cannot read pipeline file /nonexistent/pipeline.toml"), "{e}");
    }
}
