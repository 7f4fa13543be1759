//! `--set section.key=value`: any value of a pipeline, changed from the
//! command line, for `supervisor start` (the whole run) and for one stage
//! process (a swapped-in beamformer's `beamform.device=gpu`).

use super::Pipeline;

/// One `--set section.key=value`.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    pub key: Vec<String>,
    pub value: toml::Value,
    pub text: String,
}

impl Override {
    /// `section.key=value`; the value is read as TOML (`5`, `false`,
    /// `[1, 0, 0]`, `"x"`), or taken as a plain string when it is not TOML
    /// (`lateral`).
    pub fn parse(text: &str) -> Result<Override, BadOverride> {
        let (key, value) = text.split_once('=').ok_or_else(|| BadOverride { text: text.into(), why: "expected section.key=value".into() })?;
        let key: Vec<String> = key.trim().split('.').map(|s| s.trim().to_string()).collect();
        if key.len() < 2 || key.iter().any(|k| k.is_empty()) {
            return Err(BadOverride { text: text.into(), why: "the key must be section.key, e.g. motion.speed_mm_s".into() });
        }
        let value = value.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        Ok(Override { key, value, text: text.into() })
    }
}

/// An override that cannot be applied, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("--set {text}: {why}")]
pub struct BadOverride {
    pub text: String,
    pub why: String,
}

/// `file` with `overrides` applied in order, read back as a pipeline (the
/// schema refuses a wrong type or an unknown key, by name). The values'
/// rules are the caller's to check ([`Pipeline::validate`]).
pub fn apply_overrides(file: &Pipeline, overrides: &[Override]) -> Result<Pipeline, BadOverride> {
    if overrides.is_empty() {
        return Ok(file.clone());
    }
    let mut root = toml::Value::try_from(file).expect("a pipeline serialises");
    for o in overrides {
        let mut at = &mut root;
        for (depth, k) in o.key.iter().enumerate() {
            let table = at
                .as_table_mut()
                .ok_or_else(|| BadOverride { text: o.text.clone(), why: format!("{} is a value, not a section", o.key[..depth].join(".")) })?;
            if !table.contains_key(k) {
                if depth + 1 == o.key.len() {
                    // An optional key left out of the complete pipeline: set it
                    // and let the schema accept it or name what it expects.
                    table.insert(k.clone(), o.value.clone());
                    break;
                }
                let mut known: Vec<&str> = table.keys().map(|s| s.as_str()).collect();
                known.sort();
                let section = if depth == 0 { "the pipeline".to_string() } else { format!("[{}]", o.key[..depth].join(".")) };
                return Err(BadOverride { text: o.text.clone(), why: format!("unknown section {:?} in {section}; known: {}", k, known.join(", ")) });
            }
            if depth + 1 == o.key.len() {
                table.insert(k.clone(), o.value.clone());
                break;
            }
            at = table.get_mut(k).expect("checked");
        }
    }
    root.try_into::<Pipeline>()
        .map_err(|e| BadOverride { text: overrides.iter().map(|o| o.text.as_str()).collect::<Vec<_>>().join(" "), why: e.to_string().trim_end().to_string() })
}
