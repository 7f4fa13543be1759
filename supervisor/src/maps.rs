//! The ULM maps a sweep makes from its recordings (`[[maps]]`): the paper's
//! central comparison (tracking on; tracking off with motion correction;
//! off, corrected and gated) as one command.
//!
//! Each entry names a run of the sweep and how its recording becomes maps:
//! `ulm reconstruct` with its options, or `ulm merge` of another entry's
//! chunks (`chunks_of`: the same localisations, other maps, such as a
//! gate), optionally gated to the frames in which `ulm residual` finds the
//! landmark in view, and also cut to the first seconds of the recording
//! (`also_until_s`: the resolution against the recording's length). The
//! options are checked by `ulm reconstruct --check` before the first run
//! starts. After the runs, each entry is made into `<sweep>/maps/<name>`
//! unless its `report.json` is there already, made with the same options
//! (`made-with.json`): a resumed sweep redoes only what is missing, `ulm
//! reconstruct` itself resumes from its chunks, and maps made with other
//! options, or merged from chunks made again, are moved aside
//! (`<name>.stale-<time>`) and made again. Then `ulm compare` puts them
//! side by side on one scale.

use crate::run;
use serde::Deserialize;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// One `[[maps]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepMaps {
    /// Folder name under `<sweep>/maps` (letters, digits, '-', '_').
    pub name: String,
    /// The run whose recording the maps are made from.
    pub run: String,
    /// `ulm reconstruct`'s options: `["--region=-4:4,-4:4,26.2:27.8",
    /// "--every", "2"]`. Default none (ulm's defaults).
    #[serde(default)]
    pub reconstruct: Vec<String>,
    /// Made from this earlier entry's chunks by `ulm merge` instead (same
    /// run; no `reconstruct` options of its own): `"tracking-off"`.
    /// Default none.
    pub chunks_of: Option<String>,
    /// The maps' options, given to `ulm reconstruct` and to every `ulm
    /// merge` of this entry: `["--map-voxel-mm", "0.02"]`. Default none.
    #[serde(default)]
    pub map_options: Vec<String>,
    /// Keep only the frames in which `ulm residual` finds the landmark in
    /// view (the gating of a recording made without tracking). Default
    /// false.
    #[serde(default)]
    pub gate: bool,
    /// Also the maps of the first this many seconds, each into
    /// `<name>-<s>s` (the resolution against the recording's length):
    /// `[20.0, 40.0]`. Default none.
    #[serde(default)]
    pub also_until_s: Vec<f64>,
    /// What the paper reports for this condition, printed beside. Default
    /// none.
    pub paper: Option<String>,
}

/// One set of maps to make, in order.
#[derive(Debug, Clone)]
pub struct MapsJob {
    /// Its folder under `<sweep>/maps`.
    pub name: String,
    /// The run whose recording it is made from.
    pub run: String,
    pub source: Source,
    pub map_options: Vec<String>,
    pub gate: bool,
    /// The seconds it is cut to (None: the whole recording).
    pub until_s: Option<f64>,
    pub paper: Option<String>,
    /// The entry it belongs to (its own name for the whole recording).
    pub entry: String,
}

/// How a set of maps is made.
#[derive(Debug, Clone)]
pub enum Source {
    /// `ulm reconstruct` of the run's recording, with these options.
    Reconstruct(Vec<String>),
    /// `ulm merge` of the chunks of this job's output (by name).
    Merge(String),
}

/// The options the sweep gives ulm itself, refused in an entry's lists.
const OPTIONS_OF_THE_SWEEP: [(&str, &str); 4] =
    [("--out", "maps go to <sweep>/maps/<name>"), ("--gate", "gate = true"), ("--until-s", "also_until_s"), ("--shard", "a sweep makes whole maps")];

/// A run's or a maps entry's name: letters, digits, '-' and '_'.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_".contains(c))
}

/// The `ulm` executable beside the supervisor (or on PATH).
fn ulm_executable() -> Result<PathBuf, String> {
    run::find_executable("ulm").map_err(|searched| format!("the ulm executable is not found (searched {searched}): build it with `cargo build --release`"))
}

/// The folder name of an entry cut to `s` seconds.
fn until_name(name: &str, s: f64) -> String {
    format!("{name}-{}s", format!("{s}").replace('.', "_"))
}

/// Checks the `[[maps]]` entries against the runs (`runs`: name, whether
/// it records AM channel data) and `ulm reconstruct --check`; returns what
/// to make, in order. `Err` says what is wrong with which entry (None:
/// with all of them).
pub fn plan(entries: &[SweepMaps], runs: &[(String, bool)]) -> Result<Vec<MapsJob>, (Option<String>, String)> {
    let mut planned: Vec<MapsJob> = Vec::new();
    if entries.is_empty() {
        return Ok(planned);
    }
    let ulm = ulm_executable().map_err(|why| (None, why))?;
    for e in entries {
        let bad = |why: String| (Some(e.name.clone()), why);
        if !valid_name(&e.name) {
            return Err(bad("a maps name is letters, digits, '-' and '_'".into()));
        }
        let records =
            runs.iter().find(|(r, _)| *r == e.run).map(|(_, am)| *am).ok_or_else(|| bad(format!("run {:?} is not among the sweep's [[runs]]", e.run)))?;
        if !records {
            return Err(bad(format!("run {:?} records no AM channel data: its maps need record.enabled = true and sequence.kind = \"am\"", e.run)));
        }
        let source = match (&e.chunks_of, e.reconstruct.is_empty()) {
            (Some(other), true) => {
                let o = planned
                    .iter()
                    .find(|p| p.name == *other && p.until_s.is_none())
                    .ok_or_else(|| bad(format!("chunks_of {other:?}: no earlier [[maps]] entry of that name")))?;
                if o.run != e.run {
                    return Err(bad(format!(
                        "chunks_of {other:?} is made from run {:?}, this entry from {:?}: the chunks must be the same recording's",
                        o.run, e.run
                    )));
                }
                if !matches!(o.source, Source::Reconstruct(_)) {
                    return Err(bad(format!("chunks_of {other:?}: that entry merges the chunks of another; name the one that reconstructs")));
                }
                Source::Merge(other.clone())
            }
            (Some(_), false) => {
                return Err(bad("give either reconstruct options or chunks_of, not both: merged maps reuse the other entry's chunks as they are".into()));
            }
            (None, _) => Source::Reconstruct(e.reconstruct.clone()),
        };
        for option in e.reconstruct.iter().chain(&e.map_options) {
            if let Some((_, instead)) = OPTIONS_OF_THE_SWEEP.iter().find(|(o, _)| option == o || option.starts_with(&format!("{o}="))) {
                return Err(bad(format!("{option}: the sweep gives that option itself ({instead})")));
            }
        }
        // Every option, as ulm itself parses it (a placeholder run folder:
        // the recording does not exist yet).
        let mut check = Command::new(&ulm);
        check.arg("reconstruct").arg("--check").args(match &source {
            Source::Reconstruct(o) => o.as_slice(),
            Source::Merge(_) => &[],
        });
        check.args(&e.map_options).arg("<recording>");
        let out = check.output().map_err(|err| bad(format!("{}: {err}", ulm.display())))?;
        if !out.status.success() {
            return Err(bad(format!("its options: {}", String::from_utf8_lossy(&out.stderr).trim())));
        }
        for &s in &e.also_until_s {
            if !(s > 0.0 && s.is_finite()) {
                return Err(bad(format!("also_until_s {s}: give seconds of recording, positive numbers")));
            }
        }
        let mut names: Vec<String> = vec![e.name.clone()];
        names.extend(e.also_until_s.iter().map(|&s| until_name(&e.name, s)));
        for n in &names {
            if n == "compare" || planned.iter().any(|p| p.name == *n) {
                return Err(bad(format!("two [[maps]] outputs would be named {n:?} (and \"compare\" is the comparison's)")));
            }
        }
        let one = |name: String, source: Source, until_s: Option<f64>| MapsJob {
            name,
            run: e.run.clone(),
            source,
            map_options: e.map_options.clone(),
            gate: e.gate,
            until_s,
            paper: e.paper.clone().filter(|_| until_s.is_none()),
            entry: e.name.clone(),
        };
        // The cuts merge the chunks, wherever they are.
        let chunks = match &source {
            Source::Merge(other) => other.clone(),
            Source::Reconstruct(_) => e.name.clone(),
        };
        planned.push(one(e.name.clone(), source, None));
        for &s in &e.also_until_s {
            planned.push(one(until_name(&e.name, s), Source::Merge(chunks.clone()), Some(s)));
        }
    }
    Ok(planned)
}

/// What became of one set of maps.
#[derive(Debug, Clone)]
pub struct Made {
    pub job: MapsJob,
    /// Its report.json; None when it was not made.
    pub report: Option<Value>,
    pub status: Status,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    MadeNow,
    /// Made by an earlier sweep in this folder with the same options.
    Kept,
    /// Why not.
    NotMade(String),
}

impl Status {
    fn note(&self) -> &str {
        match self {
            Status::MadeNow => "",
            Status::Kept => "made before, kept",
            Status::NotMade(why) => why,
        }
    }
}

/// The folder of a set of maps.
pub fn folder_of(sweep: &Path, name: &str) -> PathBuf {
    sweep.join("maps").join(name)
}

/// The ulm command a set of maps was made with, beside its outputs.
const MADE_WITH: &str = "made-with.json";

fn read_report(dir: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).ok()?).ok()
}

/// Runs one ulm command; Err: the last lines it printed on stderr.
fn ulm(args: &[std::ffi::OsString]) -> Result<(), String> {
    let exe = ulm_executable()?;
    let out = Command::new(&exe)
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .output()
        .map_err(|e| format!("{}: {e}", exe.display()))?;
    if out.status.success() {
        return Ok(());
    }
    let err = String::from_utf8_lossy(&out.stderr);
    let tail: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    let said = if tail.is_empty() { format!("it ended with {}", out.status) } else { tail[tail.len().saturating_sub(3)..].join(" / ") };
    Err(format!("ulm {}: {said}", args.first().map_or(String::new(), |a| a.to_string_lossy().into_owned())))
}

/// The run's `residual.csv` from `ulm residual`, made once per run (into
/// a partial folder renamed when complete, so a killed sweep never leaves
/// a torn one).
fn gate_file(run_dir: &Path) -> Result<PathBuf, String> {
    let done = run_dir.join("residual");
    let csv = done.join("residual.csv");
    if csv.exists() {
        return Ok(csv);
    }
    let partial = run_dir.join("residual.partial");
    let _ = std::fs::remove_dir_all(&partial);
    ulm(&["residual".into(), run_dir.into(), "--out".into(), partial.clone().into()])?;
    std::fs::rename(&partial, &done).map_err(|e| format!("{}: {e}", done.display()))?;
    Ok(csv)
}

/// The ulm arguments of a job, but for the folders (which move with the
/// sweep): what says whether maps made before are these.
fn options_of(job: &MapsJob) -> Value {
    let source = match &job.source {
        Source::Reconstruct(o) => serde_json::json!({ "reconstruct": o }),
        Source::Merge(from) => serde_json::json!({ "merge": from }),
    };
    serde_json::json!({ "source": source, "map_options": job.map_options, "gate": job.gate, "until_s": job.until_s })
}

/// Makes every planned set of maps that is not there yet (`runs`: each
/// run's name, folder and whether it completed), then the comparison
/// (false: it failed, said on stderr).
pub fn make(sweep: &Path, jobs: &[MapsJob], runs: &[(String, PathBuf, bool)], verbose: bool) -> (Vec<Made>, bool) {
    let mut made: Vec<Made> = Vec::new();
    for (i, job) in jobs.iter().enumerate() {
        let out = folder_of(sweep, &job.name);
        let say = |what: &str| {
            if verbose {
                eprintln!("supervisor: maps {} of {}: {}: {what}", i + 1, jobs.len(), job.name);
            }
        };
        let done = |report: Option<Value>, status: Status| Made { job: job.clone(), report, status };
        // Maps made before with other options (or merged from chunks made
        // again now) are moved aside, never deleted, and made again.
        let options = options_of(job);
        let before: Option<Value> = std::fs::read_to_string(out.join(MADE_WITH)).ok().and_then(|t| serde_json::from_str(&t).ok());
        let source_remade = matches!(&job.source, Source::Merge(from) if made.iter().any(|m| m.job.name == *from && m.status == Status::MadeNow));
        if before.as_ref() == Some(&options) && !source_remade {
            if let Some(report) = read_report(&out) {
                say("made before, kept");
                made.push(done(Some(report), Status::Kept));
                continue;
            }
        } else if out.exists() {
            let aside = sweep.join("maps").join(format!("{}.stale-{}", job.name, run::timestamp()));
            if let Err(e) = std::fs::rename(&out, &aside) {
                made.push(done(None, Status::NotMade(format!("not made: moving the earlier {} aside: {e}", out.display()))));
                continue;
            }
            say(&format!("made before with other options or chunks: moved to {}", aside.display()));
        }
        let Some((_, run_dir, completed)) = runs.iter().find(|(r, _, _)| *r == job.run) else {
            made.push(done(None, Status::NotMade(format!("run {} was not run", job.run))));
            continue;
        };
        if !completed {
            say("not made: its run did not complete");
            made.push(done(None, Status::NotMade(format!("not made: run {} did not complete", job.run))));
            continue;
        }
        say(match &job.source {
            Source::Reconstruct(_) => "ulm reconstruct (resumes from its chunks)",
            Source::Merge(_) => "ulm merge",
        });
        let result = (|| -> Result<(), String> {
            let mut args: Vec<std::ffi::OsString> = match &job.source {
                Source::Reconstruct(options) => {
                    let mut a: Vec<std::ffi::OsString> = vec!["reconstruct".into(), run_dir.into()];
                    a.extend(options.iter().map(Into::into));
                    a
                }
                Source::Merge(from) => {
                    if !made.iter().any(|m| m.job.name == *from && m.report.is_some()) {
                        return Err(format!("not made: {from}, whose chunks it merges, was not made"));
                    }
                    vec!["merge".into(), folder_of(sweep, from).into()]
                }
            };
            args.extend(job.map_options.iter().map(Into::into));
            if job.gate {
                args.extend(["--gate".into(), gate_file(run_dir)?.into()]);
            }
            if let Some(s) = job.until_s {
                args.extend(["--until-s".into(), s.to_string().into()]);
            }
            args.extend(["--out".into(), out.clone().into()]);
            std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
            // Written first: a reconstruction cut short resumes under the
            // same options, and only under them.
            std::fs::write(out.join(MADE_WITH), serde_json::to_string_pretty(&options).expect("serialises")).map_err(|e| format!("{}: {e}", out.display()))?;
            ulm(&args)
        })();
        match result {
            Ok(()) => made.push(done(read_report(&out), Status::MadeNow)),
            Err(why) => {
                say(&why);
                made.push(done(None, Status::NotMade(why)));
            }
        }
    }
    let whole: Vec<PathBuf> = made.iter().filter(|m| m.job.until_s.is_none() && m.report.is_some()).map(|m| folder_of(sweep, &m.job.name)).collect();
    let compare = folder_of(sweep, "compare");
    // An earlier comparison is never shown beside other maps.
    let _ = std::fs::remove_dir_all(&compare);
    let mut compared = true;
    if whole.len() >= 2 {
        let mut args: Vec<std::ffi::OsString> = vec!["compare".into()];
        args.extend(whole.into_iter().map(Into::into));
        args.extend(["--out".into(), compare.into()]);
        if let Err(why) = ulm(&args) {
            eprintln!("supervisor: the maps' comparison: {why}");
            compared = false;
        }
    }
    (made, compared)
}

fn num(v: &Value, pointer: &str, decimals: usize) -> String {
    v.pointer(pointer).and_then(Value::as_f64).map_or("-".into(), |x| format!("{x:.decimals$}"))
}

/// The FSC as the report says it, first crossing and what follows.
fn fsc_text(r: &Value, key: &str) -> String {
    r[key].as_str().map_or("-".into(), str::to_string)
}

/// Measured over true: how far the maps are from what perfect
/// localisation and tracking would give on the same frames.
fn ratio(r: &Value) -> String {
    match (r["fsc_resolution_um"].as_f64(), r["fsc_true_tracks_resolution_um"].as_f64()) {
        (Some(m), Some(t)) if t > 0.0 => format!("{:.2}", m / t),
        _ => "-".into(),
    }
}

/// Cells of a markdown table's row, each ` x |` (a blank one ` |`).
fn row(cells: &[String]) -> String {
    cells.iter().map(|c| if c.is_empty() { " |".to_string() } else { format!(" {c} |") }).collect()
}

/// The results' "ULM maps" section (markdown), the CSV of its rows, and
/// the comparison's figure when there is one.
pub fn section(sweep: &Path, made: &[Made], run_reports: &[(String, Value)]) -> (String, String, Option<PathBuf>) {
    let mut md = String::from(
        "\n## ULM maps\n\nThe maps made from the recordings (`[[maps]]`): frames evaluated and those whose bubbles are in the maps (not gated out, motion trusted); the resolution by FSC of the density maps of odd and even tracks (1/2-bit threshold; first crossing, and where the curve crosses again), measured and for the simulator's true tracks on the same frames; the tracked localisation scores against the truth; the motion correction's RMS error against the landmark's true displacement; the fraction of the run's frames with the whole landmark in the tracking volume (its `in_fov_fraction`).\n\n",
    );
    md.push_str("| maps | run | tracking | frames | in maps | FSC, measured | FSC, true tracks | measured / true | tracked RMSE (um) | tracked Jaccard | tracked Jaccard, isolated | motion error RMS x, y, z (um) | landmark in the tracking volume (run) | the paper |\n");
    md.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    let mut csv = String::from(
        "maps,run,tracking,gate,until_s,frames_evaluated,frames_in_maps,fsc_um,fsc_true_tracks_um,fsc_last_crossing_um,tracked_rmse_um,tracked_jaccard,tracked_isolated_jaccard,motion_error_rms_x_um,motion_error_rms_y_um,motion_error_rms_z_um,landmark_in_fov_fraction,note\n",
    );
    let mut lengths = String::new();
    for m in made {
        let p = &m.job;
        let run = run_reports.iter().find(|(n, _)| *n == p.run).map(|(_, r)| r.clone()).unwrap_or(Value::Null);
        let tracking = run["tracking"].as_bool().map_or("-".into(), |t| if t { "on" } else { "off" }.to_string());
        let in_view = num(&run, "/in_fov_fraction", 3);
        let note = m.status.note();
        // The table's cells from "frames" to the motion error, and the CSV's
        // from frames_evaluated to the motion error: blank, but for why, when
        // the maps were not made.
        let (cells, values): (Vec<String>, Vec<String>) = match &m.report {
            Some(r) => {
                let motion = ["/motion_error_rms_um/0", "/motion_error_rms_um/1", "/motion_error_rms_um/2"].map(|q| num(r, q, 1));
                let motion_text = if r["motion_correction"] == false { "no motion correction".to_string() } else { motion.join(", ") };
                let cells = vec![
                    r["frames_evaluated"].to_string(),
                    r["frames_in_maps"].to_string(),
                    fsc_text(r, "fsc_resolution"),
                    fsc_text(r, "fsc_true_tracks_resolution"),
                    ratio(r),
                    num(r, "/tracked/rmse_um", 1),
                    num(r, "/tracked/jaccard", 3),
                    num(r, "/tracked_isolated/jaccard", 3),
                    motion_text,
                ];
                let mut values = vec![
                    r["frames_evaluated"].to_string(),
                    r["frames_in_maps"].to_string(),
                    num(r, "/fsc_resolution_um", 1),
                    num(r, "/fsc_true_tracks_resolution_um", 1),
                    num(r, "/fsc_last_crossing_um", 1),
                    num(r, "/tracked/rmse_um", 2),
                    num(r, "/tracked/jaccard", 4),
                    num(r, "/tracked_isolated/jaccard", 4),
                ];
                values.extend(motion);
                (cells, values)
            }
            None => {
                let mut cells = vec![String::new(); 9];
                cells[2] = note.to_string();
                (cells, vec![String::new(); 11])
            }
        };
        if p.until_s.is_none() {
            let gated = if p.gate && m.report.is_some() { ", gated" } else { "" };
            let _ = writeln!(md, "| {} | {} | {tracking}{gated} |{} {in_view} | {} |", p.name, p.run, row(&cells), p.paper.as_deref().unwrap_or(""));
        }
        let until = p.until_s.map_or(String::new(), |s| s.to_string());
        let _ = writeln!(csv, "{},{},{tracking},{},{until},{},{in_view},{}", p.name, p.run, p.gate, values.join(","), note.replace(',', ";"));
    }

    // The resolution against the recording's length, per entry cut short.
    for entry in made.iter().filter(|m| m.job.until_s.is_some()).map(|m| m.job.entry.clone()).collect::<std::collections::BTreeSet<_>>() {
        let mut rows: Vec<&Made> = made.iter().filter(|m| m.job.entry == entry).collect();
        rows.sort_by(|a, b| a.job.until_s.unwrap_or(f64::INFINITY).total_cmp(&b.job.until_s.unwrap_or(f64::INFINITY)));
        for m in rows {
            let length = m.job.until_s.map_or("all".to_string(), |s| format!("{s}"));
            let cells = match &m.report {
                Some(r) => vec![r["frames_in_maps"].to_string(), fsc_text(r, "fsc_resolution"), fsc_text(r, "fsc_true_tracks_resolution"), ratio(r)],
                None => vec![String::new(), m.status.note().to_string(), String::new(), String::new()],
            };
            let _ = writeln!(lengths, "| {entry} | {length} |{}", row(&cells));
        }
    }
    if !lengths.is_empty() {
        md.push_str("\n### The resolution against the recording's length\n\nThe same chunks, the maps of the first seconds only (`ulm merge --until-s`).\n\n| maps | first seconds | frames in maps | FSC, measured | FSC, true tracks | measured / true |\n| --- | --- | --- | --- | --- | --- |\n");
        md.push_str(&lengths);
    }
    let figure = folder_of(sweep, "compare").join("compare-density.png");
    let figure = figure.exists().then_some(figure);
    if figure.is_some() {
        md.push_str("\nThe density projections side by side on one scale: `maps/compare/compare-density.png` (B-mode: `compare-bmode.png`; every figure: `compare.md`). Each set of maps has its own page, `maps/<name>/index.html`.\n");
    }
    (md, csv, figure)
}
