//! A list of runs and the table they make: the paper's experiments as one
//! command (`supervisor sweep <sweep.toml>`).
//!
//! The sweep file names a default pipeline and a list of runs, each with
//! overrides. Every run's pipeline is loaded and validated before the first
//! one starts; then they run one after another, each into its own folder
//! under the sweep's folder, and the sweep writes `results.csv`,
//! `results.md` (each figure beside the paper's) and `residual-vs-speed.png`.
//! Each run folder keeps its own `report.json` and `residual.png`. A sweep
//! that records can also make ULM maps of its recordings (`[[maps]]`, see
//! [`crate::maps`]); their rows join `results.md`.

use crate::maps::{self, Made, SweepMaps};
use crate::pipeline::{self, LoadError, Override};
use crate::run::{self, Outcome, StartOptions};
use plot::{COLOURS, PALETTE, Series, YScale, line_plot_scaled};
use serde::Deserialize;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `[sweep]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepHeader {
    /// Name of the sweep, used in its folder name.
    pub name: String,
    /// Folder in which the sweep makes its own folder. Default "runs".
    #[serde(default = "default_out_dir")]
    pub out_dir: String,
    /// Pipeline file of every run that names none, relative to the sweep file.
    pub pipeline: Option<String>,
}

fn default_out_dir() -> String {
    "runs".into()
}

/// One `[[runs]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepRun {
    /// Folder name of the run (letters, digits, '-', '_').
    pub name: String,
    /// Pipeline file, relative to the sweep file (default: the sweep's).
    pub pipeline: Option<String>,
    /// Overrides, as on the command line: `["motion.speed_mm_s=3"]`.
    #[serde(default)]
    pub set: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    pub sweep: SweepHeader,
    pub runs: Vec<SweepRun>,
    /// ULM maps made from the runs' recordings once they are recorded.
    #[serde(default)]
    pub maps: Vec<SweepMaps>,
}

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("cannot read sweep file {0}: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{0}: {1}")]
    Parse(PathBuf, String),
    #[error("{file}: run {run:?}: {why}")]
    Run { file: PathBuf, run: String, why: String },
    #[error("{0}: run {1:?}: {2}")]
    Pipeline(PathBuf, String, LoadError),
    #[error("{file}: maps {maps:?}: {why}")]
    Maps { file: PathBuf, maps: String, why: String },
    #[error("{0}: [[maps]]: {1}")]
    MapsTool(PathBuf, String),
    #[error(transparent)]
    Start(#[from] run::StartError),
    #[error("--resume: {0} holds no earlier sweep; leave out --resume to start one")]
    NothingToResume(PathBuf),
    #[error("writing the results: {0}")]
    Write(#[from] std::io::Error),
}

/// A validated run, ready to start.
struct Planned {
    name: String,
    options: StartOptions,
}

/// The paper's figures at 5 mm/s with the steps profile, per direction
/// (two trials each).
fn paper_at_5(direction: &str) -> Option<&'static str> {
    match direction {
        "lateral" => Some("1.12 +- 0.65, 1.10 +- 0.65"),
        "arbitrary" => Some("1.12 +- 0.67, 1.02 +- 0.58"),
        "elevational" => Some("0.90 +- 0.59, 0.93 +- 0.56"),
        _ => None,
    }
}

/// What a sweep did.
#[derive(Debug)]
pub struct SweepOutcome {
    pub folder: PathBuf,
    pub runs: usize,
    pub runs_completed: usize,
    pub maps: usize,
    pub maps_made: usize,
    /// `ulm compare` of the maps went well (or had nothing to compare).
    pub maps_compared: bool,
}

/// Loads a sweep file and validates every run's pipeline and every maps
/// entry's options.
fn plan(path: &Path, out: Option<&Path>) -> Result<(SweepFile, PathBuf, Vec<Planned>, Vec<maps::MapsJob>), SweepError> {
    let text = std::fs::read_to_string(path).map_err(|e| SweepError::Read(path.into(), e))?;
    let file: SweepFile = toml::from_str(&text).map_err(|e| SweepError::Parse(path.into(), e.to_string().trim_end().to_string()))?;
    if file.runs.is_empty() {
        return Err(SweepError::Parse(path.into(), "no [[runs]]: nothing to do".into()));
    }
    let base = path.parent().unwrap_or(Path::new("."));
    let folder = match out {
        Some(o) => o.to_path_buf(),
        None => PathBuf::from(&file.sweep.out_dir).join(format!("{}-{}", file.sweep.name, run::timestamp())),
    };
    let mut planned = Vec::new();
    let mut records = Vec::new();
    let mut names = std::collections::HashSet::new();
    for r in &file.runs {
        let bad = |why: String| SweepError::Run { file: path.into(), run: r.name.clone(), why };
        if !maps::valid_name(&r.name) {
            return Err(bad("a run name is letters, digits, '-' and '_'".into()));
        }
        if r.name == "maps" {
            return Err(bad("\"maps\" is the folder of the sweep's maps: give the run another name".into()));
        }
        if !names.insert(r.name.clone()) {
            return Err(bad("two runs have this name".into()));
        }
        let pipeline = r.pipeline.as_ref().or(file.sweep.pipeline.as_ref()).ok_or_else(|| bad("no pipeline: give runs.pipeline or sweep.pipeline".into()))?;
        let pipeline = base.join(pipeline);
        let overrides =
            r.set.iter().map(|s| Override::parse(s)).collect::<Result<Vec<_>, _>>().map_err(|e| SweepError::Pipeline(path.into(), r.name.clone(), e.into()))?;
        let cfg = pipeline::load(&pipeline, &overrides).map_err(|e| SweepError::Pipeline(path.into(), r.name.clone(), e))?;
        records.push((r.name.clone(), cfg.record.enabled && cfg.sequence.kind == wire::config::SequenceKind::AmplitudeModulation));
        planned.push(Planned { name: r.name.clone(), options: StartOptions { pipeline, overrides, out: Some(folder.join(&r.name)), verbose: false } });
    }
    let made = maps::plan(&file.maps, &records).map_err(|(maps, why)| match maps {
        Some(maps) => SweepError::Maps { file: path.into(), maps, why },
        None => SweepError::MapsTool(path.into(), why),
    })?;
    Ok((file, folder, planned, made))
}

/// Checks a sweep file as [`sweep`] does before its first run; says what
/// it would run and make.
pub fn check(path: &Path, out: Option<&Path>) -> Result<String, SweepError> {
    let (file, folder, planned, maps) = plan(path, out)?;
    Ok(format!(
        "{}: {} runs ({}) and {} sets of maps ({}), into {}",
        file.sweep.name,
        planned.len(),
        planned.iter().map(|p| p.name.as_str()).collect::<Vec<_>>().join(", "),
        maps.len(),
        maps.iter().map(|m| m.name.as_str()).collect::<Vec<_>>().join(", "),
        folder.display()
    ))
}

/// The report of a run that completed in an earlier, interrupted sweep.
fn completed_report(run_dir: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(run_dir.join("report.json")).ok()?;
    let report: Value = serde_json::from_str(&text).ok()?;
    (report["outcome"] == "completed").then_some(report)
}

/// Runs a sweep, then makes its maps. With `resume`, an existing sweep
/// folder is continued: runs that completed there are kept as they are, a
/// run that was cut short is moved aside (`<run>.interrupted-<time>`,
/// nothing deleted) and run again, and only the maps not made are made.
pub fn sweep(path: &Path, out: Option<&Path>, resume: bool, verbose: bool) -> Result<SweepOutcome, SweepError> {
    let (file, folder, planned, planned_maps) = plan(path, out)?;
    let in_use = folder.exists() && std::fs::read_dir(&folder).map_or(true, |mut d| d.next().is_some());
    if in_use && !resume {
        return Err(run::StartError::RunFolderInUse(folder).into());
    }
    if resume && !in_use {
        return Err(SweepError::NothingToResume(folder));
    }
    std::fs::create_dir_all(&folder)?;
    std::fs::write(folder.join("sweep.toml"), std::fs::read_to_string(path).map_err(|e| SweepError::Read(path.into(), e))?)?;
    let mut reports = Vec::new();
    let mut completed = 0;
    for (i, p) in planned.iter().enumerate() {
        let run_dir = folder.join(&p.name);
        if resume {
            if let Some(report) = completed_report(&run_dir) {
                if verbose {
                    eprintln!("supervisor: sweep {}: run {} of {}: {} completed before, kept", file.sweep.name, i + 1, planned.len(), p.name);
                }
                completed += 1;
                reports.push((p.name.clone(), report));
                continue;
            }
            if run_dir.exists() {
                let aside = folder.join(format!("{}.interrupted-{}", p.name, run::timestamp()));
                std::fs::rename(&run_dir, &aside)?;
                if verbose {
                    eprintln!("supervisor: run {} was cut short; its records are kept in {}", p.name, aside.display());
                }
            }
        }
        if verbose {
            eprintln!("supervisor: sweep {}: run {} of {}: {}", file.sweep.name, i + 1, planned.len(), p.name);
        }
        let result = run::start(&p.options)?;
        if result.outcome == Outcome::Completed {
            completed += 1;
        } else if verbose {
            eprintln!("supervisor: run {} did not complete: {:?}", p.name, result.outcome);
        }
        let report = result.report.unwrap_or(Value::Null);
        reports.push((p.name.clone(), report));
        // Results so far, so that an interrupted sweep keeps them.
        write_results(&folder, &file.sweep.name, &reports, &[])?;
    }
    let runs: Vec<(String, PathBuf, bool)> = reports.iter().map(|(name, r)| (name.clone(), folder.join(name), r["outcome"] == "completed")).collect();
    let (made, compared) = maps::make(&folder, &planned_maps, &runs, verbose);
    write_results(&folder, &file.sweep.name, &reports, &made)?;
    Ok(SweepOutcome {
        folder,
        runs: planned.len(),
        runs_completed: completed,
        maps: planned_maps.len(),
        maps_made: made.iter().filter(|m| m.report.is_some()).count(),
        maps_compared: compared,
    })
}

fn f(v: &Value) -> String {
    v.as_f64().map_or("-".into(), |x| format!("{x:.3}"))
}

fn ms(v: &Value) -> String {
    format!("{} +- {}", f(&v["mean"]), f(&v["sd"]))
}

/// Least-squares line through (speed, residual): slope, intercept.
fn fit(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let (sx, sy) = points.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
    let (mx, my) = (sx / n, sy / n);
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let slope = sxy / sxx;
    Some((slope, my - slope * mx))
}

fn direction_of(r: &Value) -> String {
    match &r["motion"]["direction"] {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn write_results(folder: &Path, name: &str, reports: &[(String, Value)], made: &[Made]) -> Result<(), SweepError> {
    let mut csv = String::from(
        "run,profile,direction,tracking,predictor,speed_mm_s,lateral_mean_mm,lateral_sd_mm,elevational_mean_mm,elevational_sd_mm,axial_mean_mm,axial_sd_mm,norm_mean_mm,norm_sd_mm,in_fov_fraction,latency_p50_ms,processed_fraction,frames_dropped,outcome\n",
    );
    let mut md = format!(
        "# Sweep {name}\n\nResidual motion: the target's true position in the probe frame minus its position at the first frame, over the frames during which the stage moves; mean +- SD of the absolute value, mm. Per cruise speed of the stage, then over the whole run (speed \"all\").\n\n"
    );
    md.push_str("| run | profile | direction | tracking | predictor | speed (mm/s) | lateral | elevational | axial | norm | the paper (5 mm/s, steps) | in view | latency p50 (ms) | processed | dropped |\n");
    md.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    let mut fits = String::new();
    let mut series = Vec::new();
    for (k, (run, r)) in reports.iter().enumerate() {
        if r.is_null() {
            let _ = writeln!(md, "| {run} | | | | | | | | | | | | | | no report |");
            continue;
        }
        let profile = r["motion"]["profile"].as_str().unwrap_or("?").to_string();
        let direction = direction_of(r);
        let tracking = r["tracking"].as_bool().unwrap_or(false);
        let predictor = r["predictor"].as_str().unwrap_or("?").to_string();
        let mut rows: Vec<(String, &Value)> =
            r["residual_by_speed"].as_array().map(|a| a.iter().map(|s| (f(&s["speed_mm_s"]), s)).collect()).unwrap_or_default();
        let whole = &r["residual_mm"];
        rows.push(("all".into(), whole));
        let mut points = Vec::new();
        for (speed, s) in &rows {
            let paper = if speed == "5.000" && profile == "steps" { paper_at_5(&direction).unwrap_or("") } else { "" };
            let _ = writeln!(
                md,
                "| {run} | {profile} | {direction} | {tracking} | {predictor} | {speed} | {} | {} | {} | {} | {paper} | {} | {} | {} | {} |",
                ms(&s["lateral"]),
                ms(&s["elevational"]),
                ms(&s["axial"]),
                ms(&s["norm"]),
                f(&r["in_fov_fraction"]),
                f(&r["loop_latency_ms"]["p50"]),
                f(&r["processed_fraction"]),
                r["frames_dropped"]
            );
            let _ = writeln!(
                csv,
                "{run},{profile},{direction},{tracking},{predictor},{speed},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                f(&s["lateral"]["mean"]),
                f(&s["lateral"]["sd"]),
                f(&s["elevational"]["mean"]),
                f(&s["elevational"]["sd"]),
                f(&s["axial"]["mean"]),
                f(&s["axial"]["sd"]),
                f(&s["norm"]["mean"]),
                f(&s["norm"]["sd"]),
                f(&r["in_fov_fraction"]),
                f(&r["loop_latency_ms"]["p50"]),
                f(&r["processed_fraction"]),
                r["frames_dropped"],
                r["outcome"].as_str().unwrap_or("?")
            );
            if let (Ok(v), Some(m)) = (speed.parse::<f64>(), s["norm"]["mean"].as_f64()) {
                points.push((v, m));
            }
        }
        if let Some((slope, intercept)) = fit(&points) {
            let _ = writeln!(fits, "| {run} | {direction} | {slope:.4} | {intercept:.3} | {:.2} |", 0.224 / slope.abs().max(1e-9));
        }
        if !points.is_empty() {
            series.push(Series { name: run.clone(), points, colour: PALETTE[k % PALETTE.len()], markers: true });
        }
    }
    if !fits.is_empty() {
        md.push_str("\n## Residual against speed\n\nLeast-squares line of the mean residual (norm) against the stage's cruise speed. The paper's residual grows linearly with speed, about 1.12 mm at 5 mm/s: through the origin, 0.224 mm per mm/s.\n\n| run | direction | slope (mm per mm/s) | intercept (mm) | the paper's slope / this slope |\n| --- | --- | --- | --- | --- |\n");
        md.push_str(&fits);
    }
    md.push_str("\nPlots: `residual-vs-speed.png` here; `<run>/residual.png` for each run's residual over time; `index.html`, this page with the plot and each run's `report.html`.\n");
    // While the runs go on there are no maps yet (and an earlier sweep's
    // comparison is not theirs).
    let mut maps_figure = None;
    if !made.is_empty() {
        let (maps_md, maps_csv, figure) = maps::section(folder, made, reports);
        md.push_str(&maps_md);
        std::fs::write(folder.join("maps.csv"), maps_csv)?;
        maps_figure = figure;
    }
    std::fs::write(folder.join("results.md"), &md)?;
    std::fs::write(folder.join("results.csv"), csv)?;
    let plot = folder.join("residual-vs-speed.png");
    if !series.is_empty() {
        series.push(Series {
            name: "the paper, 0.224 mm per mm/s".into(),
            points: (1..=10).map(|i| (i as f64 * 0.5, 0.224 * i as f64 * 0.5)).collect(),
            colour: COLOURS[5],
            markers: false,
        });
        // A log axis: an untracked run's 10 mm and a tracked one's 0.01 mm
        // both readable (on a linear axis every tracked point sat on zero).
        line_plot_scaled(
            &plot,
            "Residual motion against stage speed",
            "stage cruise speed (mm/s)",
            "mean residual, norm (mm, log scale)",
            &series,
            YScale::Log,
        )
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    }
    let mut page = plot::html::Page::new(&format!("Sweep {name}"));
    page.markdown(md.split_once('\n').map_or(md.as_str(), |(_, rest)| rest));
    if !series.is_empty() {
        page.image(&plot, "Mean residual (norm) against the stage's cruise speed, one colour per run; the paper's line in black");
    }
    if let Some(figure) = &maps_figure {
        page.image(figure, "Track density of each set of maps, X-Z projection, one scale (square root)");
    }
    page.heading("Each run");
    for (run, r) in reports {
        if !r.is_null() {
            page.link(&format!("{run}/{}", crate::report_page::PAGE_FILE), run);
        }
    }
    if made.iter().any(|m| m.report.is_some()) {
        page.heading("Each set of maps");
        for m in made.iter().filter(|m| m.report.is_some()) {
            page.link(&format!("maps/{}/index.html", m.job.name), &m.job.name);
        }
    }
    page.write(&folder.join("index.html"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_is_fitted_and_bad_sweeps_are_refused_before_running() {
        let (s, i) = fit(&[(1.0, 0.3), (2.0, 0.5), (3.0, 0.7)]).unwrap();
        assert!((s - 0.2).abs() < 1e-12 && (i - 0.1).abs() < 1e-12);
        assert!(fit(&[(1.0, 0.3)]).is_none());

        let dir = std::env::temp_dir().join(format!("tandem-sweep-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("p.toml"), "[run]\nduration_s = 2.0\n\n[safety]\n").unwrap();
        let write = |text: &str| {
            let p = dir.join("s.toml");
            std::fs::write(&p, text).unwrap();
            plan(&p, Some(&dir.join("out"))).err().map(|e| e.to_string()).unwrap_or_default()
        };
        let e = write("[sweep]\nname = \"x\"\npipeline = \"missing.toml\"\n[[runs]]\nname = \"a\"\n");
        assert!(e.contains("run \"a\"") && e.contains("cannot read pipeline file"), "{e}");
        let e = write("[sweep]\nname = \"x\"\npipeline = \"p.toml\"\n[[runs]]\nname = \"a\"\nset = [\"motion.sped=3\"]\n");
        assert!(e.contains("run \"a\"") && e.contains("sped"), "{e}");
        let e = write("[sweep]\nname = \"x\"\npipeline = \"p.toml\"\n[[runs]]\nname = \"a\"\n[[runs]]\nname = \"a\"\n");
        assert!(e.contains("two runs have this name"), "{e}");
        let e = write("[sweep]\nname = \"x\"\nfolder = \"y\"\n[[runs]]\nname = \"a\"\n");
        assert!(e.contains("folder"), "{e}");
        assert_eq!(write("[sweep]\nname = \"x\"\npipeline = \"p.toml\"\n[[runs]]\nname = \"a\"\nset = [\"motion.speed_mm_s=3\"]\n"), "");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
