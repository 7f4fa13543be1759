//! Several reconstructions side by side (the paper's comparison: tracking
//! on, tracking off, and off gated to the frames where the landmark is in
//! view): their density and B-mode projections on one scale, and a table
//! of their figures.

use crate::UlmError;
use crate::images::{levels_db, levels_sqrt, mip, peak};
use std::path::{Path, PathBuf};

/// One reconstruction's folder: the folder itself when it holds
/// `report.json`, else its `ulm/` (a run folder reconstructed in place).
pub fn output_folder(p: &Path) -> Result<PathBuf, UlmError> {
    for f in [p.to_path_buf(), p.join("ulm")] {
        if f.join("report.json").exists() {
            return Ok(f);
        }
    }
    Err(UlmError::Input(format!("{}: no report.json here or in its ulm/: run `ulm reconstruct` on it first", p.display())))
}

struct Run {
    name: String,
    report: serde_json::Value,
    density: formats::Volume,
    bmode: formats::Volume,
}

fn read_run(p: &Path) -> Result<Run, UlmError> {
    let dir = output_folder(p)?;
    let bad = |f: &str, e: String| UlmError::Input(format!("{}: {e}", dir.join(f).display()));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).map_err(|e| bad("report.json", e.to_string()))?)
        .map_err(|e| bad("report.json", e.to_string()))?;
    let density = formats::read_nifti(&dir.join("density-smoothed.nii.gz")).map_err(|e| bad("density-smoothed.nii.gz", e.to_string()))?;
    let bmode = formats::read_nifti(&dir.join("mean-bmode.nii.gz")).map_err(|e| bad("mean-bmode.nii.gz", e.to_string()))?;
    // The last two parts of the path: run folders' outputs are often all "ulm".
    let parts: Vec<String> = p.components().rev().take(2).map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    let name = parts.into_iter().rev().collect::<Vec<_>>().join("/");
    Ok(Run { name, report, density, bmode })
}

/// The figures compared, as (column, JSON pointer into report.json).
const FIGURES: [(&str, &str); 13] = [
    ("frames", "/frames_evaluated"),
    ("gated out", "/frames_gated_out"),
    ("localisations", "/localisations"),
    ("tracks", "/tracks_kept"),
    ("tracks on one bubble", "/tracks_following_one_bubble"),
    ("track points on its main bubble", "/track_points_on_main_bubble"),
    ("FSC", "/fsc_resolution"),
    ("RMSE (um)", "/rmse_um"),
    ("Jaccard", "/jaccard"),
    ("tracked Jaccard", "/tracked/jaccard"),
    ("tracked Jaccard, isolated", "/tracked_isolated/jaccard"),
    ("largest motion x (mm)", "/motion_max_abs_mm/0"),
    ("largest motion z (mm)", "/motion_max_abs_mm/2"),
];

fn cell(v: Option<&serde_json::Value>) -> String {
    match v {
        Some(serde_json::Value::Number(n)) if n.is_f64() => format!("{:.3}", n.as_f64().unwrap_or(f64::NAN)),
        Some(serde_json::Value::Null) | None => "-".into(),
        Some(serde_json::Value::String(s)) => s.clone(),
        Some(v) => v.to_string(),
    }
}

/// Writes `compare-density.png`, `compare-bmode.png`, `compare.md` and
/// `compare.json` into `out`; returns the JSON.
pub fn compare(runs: &[PathBuf], out: &Path) -> Result<serde_json::Value, UlmError> {
    if runs.len() < 2 {
        return Err(UlmError::Input("compare needs at least two reconstructions".into()));
    }
    let runs: Vec<Run> = runs.iter().map(|p| read_run(p)).collect::<Result<_, _>>()?;
    std::fs::create_dir_all(out).map_err(|e| UlmError::Write { path: out.display().to_string(), why: e.to_string() })?;
    // One scale for all: the brightest projection of any run.
    let panels = |volume: &dyn Fn(&Run) -> &formats::Volume, levels: &dyn Fn(&[f32], f32) -> Vec<u8>| -> Vec<plot::Panel> {
        let images: Vec<(Vec<f32>, usize, usize)> = runs.iter().map(|r| mip(&volume(r).data, volume(r).dims, 1)).collect();
        let top = images.iter().map(|i| peak(&i.0)).fold(0f32, f32::max);
        runs.iter().zip(images).map(|(r, (img, width, height))| plot::Panel { caption: r.name.clone(), width, height, levels: levels(&img, top) }).collect()
    };
    let fail = |p: PathBuf, e: String| UlmError::Write { path: p.display().to_string(), why: e };
    let density_png = out.join("compare-density.png");
    plot::image_panels(&density_png, "Track density, X-Z projection (one scale, square root)", &panels(&|r| &r.density, &levels_sqrt))
        .map_err(|e| fail(density_png.clone(), e.to_string()))?;
    let bmode_png = out.join("compare-bmode.png");
    plot::image_panels(&bmode_png, "Mean B-mode, X-Z projection (one scale, 20 dB)", &panels(&|r| &r.bmode, &|v, top| levels_db(v, top, 20.0)))
        .map_err(|e| fail(bmode_png.clone(), e.to_string()))?;

    let mut md = format!("| run | {} |\n|---|{}\n", FIGURES.map(|f| f.0).join(" | "), "---|".repeat(FIGURES.len()));
    let mut rows = Vec::new();
    for r in &runs {
        md.push_str(&format!("| {} | {} |\n", r.name, FIGURES.map(|(_, p)| cell(r.report.pointer(p))).join(" | ")));
        let mut row = serde_json::Map::new();
        row.insert("run".into(), r.name.clone().into());
        for (name, p) in FIGURES {
            row.insert(name.into(), r.report.pointer(p).cloned().unwrap_or(serde_json::Value::Null));
        }
        rows.push(serde_json::Value::Object(row));
    }
    let md_path = out.join("compare.md");
    std::fs::write(&md_path, &md).map_err(|e| fail(md_path.clone(), e.to_string()))?;
    let json = serde_json::json!({ "runs": rows, "files": ["compare-density.png", "compare-bmode.png", "compare.md", "compare.json"] });
    let json_path = out.join("compare.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&json).expect("serialises")).map_err(|e| fail(json_path.clone(), e.to_string()))?;
    Ok(json)
}
