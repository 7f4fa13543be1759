//! The pipeline file: its Rust types are its manual.
//!
//! Every field has a default, so a pipeline file holds only what it changes.
//! Unknown keys are refused. [`Pipeline::validate`] checks every range and
//! cross-field rule before anything starts; the supervisor adds the file name
//! and line to what it reports. The supervisor writes the resolved pipeline
//! (every default filled in, every override applied) to the run folder, and
//! each stage reads that file, so all processes of a run see the same values.
//!
//! One file per concern, each section's rules beside its struct: the run
//! and its records ([`run`]), the simulated world ([`world`]), the
//! processing ([`processing`]), the arm and its safety ([`safety`]), the
//! processes ([`stages`]) and the operator's console ([`console`]); the
//! command line's `--set` ([`overrides`]).

use serde::{Deserialize, Serialize};

mod console;
mod overrides;
mod processing;
mod run;
mod safety;
mod stages;
mod world;

pub use console::*;
pub use overrides::*;
pub use processing::*;
pub use run::*;
pub use safety::*;
pub use stages::*;
pub use world::*;

/// A whole pipeline: what to simulate, how to process it, which processes run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Pipeline {
    pub run: Run,
    pub probe: Probe,
    pub sequence: Sequence,
    pub scanner: Scanner,
    pub phantom: Phantom,
    pub motion: Motion,
    pub beamform: Beamform,
    pub register: Register,
    pub tracking: Tracking,
    pub robot: Robot,
    pub safety: Safety,
    pub record: Record,
    pub replay: Replay,
    pub console: Console,
    pub stages: Stages,
}

/// One value that breaks a rule.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    /// Dotted key, e.g. `motion.speed_mm_s`.
    pub key: String,
    /// What is expected, e.g. `a speed in (0, 30] mm/s`.
    pub expected: String,
    /// What was found.
    pub found: String,
}

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} = {}: expected {}", self.key, self.found, self.expected)
    }
}

/// The broken rules found so far (each section adds its own).
struct Checker(Vec<Invalid>);

impl Checker {
    fn range(&mut self, key: &str, v: f64, lo: f64, hi: f64, lo_open: bool, what: &str) {
        let ok = v.is_finite() && (if lo_open { v > lo } else { v >= lo }) && v <= hi;
        if !ok {
            let open = if lo_open { "(" } else { "[" };
            self.0.push(Invalid { key: key.into(), expected: format!("{what} in {open}{lo}, {hi}]"), found: v.to_string() });
        }
    }

    fn fail(&mut self, key: &str, expected: impl Into<String>, found: impl std::fmt::Display) {
        self.0.push(Invalid { key: key.into(), expected: expected.into(), found: found.to_string() });
    }
}

impl Pipeline {
    /// Reads a resolved pipeline file (as the supervisor wrote it).
    pub fn from_toml(text: &str) -> Result<Pipeline, toml::de::Error> {
        toml::from_str(text)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("pipeline serialises")
    }

    /// Wall-clock seconds the acquisition takes.
    pub fn wall_duration_s(&self) -> f64 {
        self.run.duration_s * self.run.time_scale
    }

    /// Frames the run acquires.
    pub fn frames(&self) -> u64 {
        (self.run.duration_s * self.sequence.volume_rate_hz).round() as u64
    }

    /// Checks every value against its rule; returns every broken rule. Each
    /// section checks its own keys, given the others its rules depend on.
    pub fn validate(&self) -> Result<(), Vec<Invalid>> {
        let mut c = Checker(Vec::new());
        self.run.check(&mut c);
        self.probe.check(&mut c);
        self.sequence.check(&mut c, &self.scanner);
        self.scanner.check(&mut c);
        self.phantom.check(&mut c, self.sequence.depth_mm);
        self.motion.check(&mut c);
        self.beamform.check(&mut c, &self.sequence);
        self.register.check(&mut c);
        self.tracking.check(&mut c);
        self.robot.check(&mut c, &self.motion);
        self.record.check(&mut c);
        self.replay.check(&mut c);
        self.safety.check(&mut c, &self.robot);
        self.console.check(&mut c);
        self.stages.check(&mut c);
        if c.0.is_empty() { Ok(()) } else { Err(c.0) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let p = Pipeline::default();
        p.validate().unwrap();
        let back = Pipeline::from_toml(&p.to_toml()).unwrap();
        assert_eq!(back, p);
        assert_eq!(p.frames(), 1700);
    }

    /// The value a field's doc gives after "Default ", when it is a literal
    /// (a number, a quoted name, a list, true or false, none); `None` for a
    /// default described in words.
    fn documented_default(doc: &str) -> Option<String> {
        let at = doc.find("Default ")? + "Default ".len();
        let rest = &doc[at..];
        let token = if let Some(quoted) = rest.strip_prefix('"') {
            format!("\"{}\"", &quoted[..quoted.find('"')?])
        } else if rest.starts_with('[') {
            rest[..rest.find(']')? + 1].to_string()
        } else {
            rest.split(|c: char| c.is_whitespace() || c == ',' || c == ';' || c == ':' || c == '(').next()?.trim_end_matches('.').to_string()
        };
        let literal = token.starts_with('"') || token.starts_with('[') || ["true", "false", "none"].contains(&token.as_str()) || token.parse::<f64>().is_ok();
        literal.then_some(token)
    }

    /// Whether a documented literal says what `impl Default` holds.
    fn agrees(doc: &str, value: Option<&toml::Value>) -> bool {
        use toml::Value as V;
        let num = |v: &V| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
        match (doc, value) {
            ("none", None) => true,
            ("none", Some(V::Array(a))) => a.is_empty(),
            ("none", Some(V::String(s))) => s.is_empty() || s == "none",
            ("true", Some(V::Boolean(b))) | ("false", Some(V::Boolean(b))) => (doc == "true") == *b,
            (d, Some(V::String(s))) if d.starts_with('"') => d.trim_matches('"') == s,
            (d, Some(V::Array(a))) if d.starts_with('[') => {
                let want: Vec<f64> = d.trim_matches(['[', ']']).split(',').filter_map(|x| x.trim().parse().ok()).collect();
                want.len() == a.len() && a.iter().zip(&want).all(|(v, w)| num(v).is_some_and(|v| (v - w).abs() <= 1e-9 * w.abs().max(1.0)))
            }
            (d, Some(v)) => match (d.parse::<f64>(), num(v)) {
                (Ok(w), Some(v)) => (v - w).abs() <= 1e-9 * w.abs().max(1.0),
                _ => false,
            },
            _ => false,
        }
    }

    #[test]
    fn every_key_documents_its_default_and_the_documented_default_is_the_default() {
        let source = [
            include_str!("run.rs"),
            include_str!("world.rs"),
            include_str!("processing.rs"),
            include_str!("safety.rs"),
            include_str!("stages.rs"),
            include_str!("console.rs"),
        ]
        .concat();
        let defaults = toml::Value::try_from(Pipeline::default()).unwrap();
        let (mut checked, mut in_words, mut wrong, mut undocumented) = (0, Vec::new(), Vec::new(), Vec::new());
        let mut section: Option<String> = None;
        let mut doc = String::new();
        for line in source.lines().map(str::trim) {
            if let Some(d) = line.strip_prefix("///") {
                // A struct's doc names its section first: "/// `[probe]`: ...".
                if doc.is_empty()
                    && let Some(name) = d.trim().strip_prefix("`[").and_then(|r| r.split_once("]`")).map(|(n, _)| n)
                {
                    section = (!name.contains('<')).then(|| name.to_string());
                }
                doc.push_str(d);
                continue;
            }
            if line.starts_with("#[") {
                continue;
            }
            if line == "}" || line.starts_with("impl ") || line.starts_with("fn ") {
                section = None;
            }
            if let (Some(sec), Some(field)) = (&section, line.strip_prefix("pub ").and_then(|l| l.split_once(':')).map(|(n, _)| n))
                && !field.contains(' ')
            {
                let key = format!("{sec}.{field}");
                let value = defaults.get(sec.as_str()).and_then(|t| t.get(field));
                if !doc.contains("Default") {
                    undocumented.push(key);
                } else if let Some(literal) = documented_default(&doc) {
                    checked += 1;
                    if !agrees(&literal, value) {
                        wrong.push(format!("{key}: documented {literal}, impl Default has {value:?}"));
                    }
                } else {
                    in_words.push(key);
                }
            }
            doc.clear();
        }
        assert!(wrong.is_empty(), "documented defaults that are not the defaults:\n{}", wrong.join("\n"));
        assert!(undocumented.is_empty(), "keys whose doc gives no default: {undocumented:?}");
        // Nearly every default is a literal; those described in words (the
        // flow channels) are kept few, so that a new one is looked at.
        assert!(checked >= 110, "only {checked} documented defaults were read: has the doc layout changed?");
        assert!(in_words.len() <= 3, "defaults described in words only: {in_words:?}");
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let e = Pipeline::from_toml("[motion]\nspeeed_mm_s = 3\n").unwrap_err();
        assert!(e.to_string().contains("speeed_mm_s"), "{e}");
        let e = Pipeline::from_toml("[stages.beamformer]\nexec = \"x\"\n").unwrap_err();
        assert!(e.to_string().contains("beamformer"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_key_and_rule() {
        let mut p = Pipeline::default();
        p.motion.speed_mm_s = 40.0;
        p.motion.direction = Direction::Named("sideways".into());
        let errs = p.validate().unwrap_err();
        let keys: Vec<_> = errs.iter().map(|e| e.key.as_str()).collect();
        assert_eq!(keys, ["motion.direction", "motion.speed_mm_s"]);
        assert!(errs[1].expected.contains("30"), "{}", errs[1]);
    }

    #[test]
    fn an_inconsistent_or_silently_disabled_safety_section_is_refused() {
        let keys = |p: &Pipeline| p.validate().unwrap_err().iter().map(|e| e.key.clone()).collect::<Vec<_>>();
        let mut p = Pipeline::default();
        p.safety.workspace_half_mm[0] = 250.0;
        assert_eq!(keys(&p), ["safety.workspace_half_mm[0]"], "larger than the arm's reach");
        let mut p = Pipeline::default();
        p.safety.max_speed_mm_s = 80.0;
        p.safety.max_accel_mm_s2 = 300.0;
        assert_eq!(keys(&p), ["safety.max_speed_mm_s", "safety.max_accel_mm_s2"], "above the arm's own limits");
        let mut p = Pipeline::default();
        p.safety.monitor = false;
        assert_eq!(keys(&p), ["safety.monitor"], "disabled without the override");
        p.safety.allow_unmonitored = true;
        p.validate().unwrap();
        let mut p = Pipeline::default();
        p.safety.estop_rest_within_ms = 10.0;
        let errs = p.validate().unwrap_err();
        assert!(errs[0].expected.contains("20 ms an e-stop"), "{}", errs[0]);
        let mut p = Pipeline::default();
        p.stages.acquire.restart = Some(Restart::Always);
        assert_eq!(keys(&p), ["stages.acquire.restart"]);
        assert_eq!(Pipeline::default().stages.beamform.restart_for("beamform"), Restart::OnFailure);
        assert_eq!(Pipeline::default().stages.robot_sim.restart_for("robot-sim"), Restart::Never);
    }

    #[test]
    fn directions_normalise() {
        let d = Direction::Vector([3.0, 4.0, 0.0]).unit().unwrap();
        assert!((d[0] - 0.6).abs() < 1e-12 && (d[1] - 0.8).abs() < 1e-12);
        assert!(Direction::Vector([0.0; 3]).unit().is_none());
        let a = Direction::Named("arbitrary".into()).unit().unwrap();
        assert!((a[0] - a[1]).abs() < 1e-12 && a[2] == 0.0);
    }
}
