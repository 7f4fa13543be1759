//! `index.html` in a reconstruction's folder: the projections, the FSC
//! curve and every score of `report.json`, as one page read with a double
//! click (no server, no network: the images are inside it).

use plot::html::{Page, figure};
use serde_json::Value;
use std::path::Path;

pub const PAGE_FILE: &str = "index.html";

/// Every number (and short list of numbers, and word) of `v` by its dotted
/// path; the curves and the file list are left to the figures.
fn leaves(v: &Value, path: &str, out: &mut Vec<Vec<String>>) {
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                if !matches!(k.as_str(), "fsc" | "fsc_true_tracks" | "files" | "processed" | "motion_grid") {
                    leaves(x, &if path.is_empty() { k.clone() } else { format!("{path}.{k}") }, out);
                }
            }
        }
        Value::Array(a) if a.len() <= 3 && a.iter().all(Value::is_number) => {
            out.push(vec![path.to_string(), a.iter().map(|x| figure(x.as_f64())).collect::<Vec<_>>().join(", ")]);
        }
        Value::Array(a) => out.push(vec![path.to_string(), format!("{} values (report.json)", a.len())]),
        Value::Number(n) => out.push(vec![path.to_string(), figure(n.as_f64())]),
        Value::String(s) => out.push(vec![path.to_string(), s.clone()]),
        Value::Bool(b) => out.push(vec![path.to_string(), b.to_string()]),
        Value::Null => out.push(vec![path.to_string(), "–".into()]),
    }
}

/// Writes the page of the reconstruction in `out` from its `report`.
pub fn write(out: &Path, report: &Value) -> std::io::Result<()> {
    let mut page = Page::new("ULM reconstruction");
    page.paragraph(&format!(
        "{} localisations in {} frames; FSC resolution {}; map voxel {} mm.",
        report["localisations"],
        report["frames_evaluated"],
        report["fsc_resolution"].as_str().map_or_else(|| format!("{} um", figure(report["fsc_resolution_um"].as_f64())), str::to_string),
        figure(report["map_voxel_mm"].as_f64()),
    ));
    if let Some(note) = report["truth_note"].as_str() {
        page.paragraph(note);
    }
    page.heading("Maps and the resolution");
    let files: Vec<&str> = report["files"].as_array().map(|a| a.iter().filter_map(Value::as_str).collect()).unwrap_or_default();
    for f in files.iter().filter(|f| f.ends_with(".png")) {
        page.image(&out.join(f), f);
    }
    let mut rows = Vec::new();
    leaves(report, "", &mut rows);
    page.heading("Scores").table(&["figure (report.json)", "value"], &rows);
    page.heading("Files");
    for f in &files {
        page.link(f, f);
    }
    page.details("report.json", &serde_json::to_string_pretty(report).unwrap_or_default());
    page.write(&out.join(PAGE_FILE))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn every_score_is_on_the_page_and_the_curves_are_left_to_the_figures() {
        let dir = std::env::temp_dir().join(format!("tandem-ulm-page-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let report = json!({"localisations": 1200, "frames_evaluated": 85, "fsc_resolution_um": 41.5, "psf_fwhm_um": [310.0, 305.0, 190.0],
            "tracked": {"recall": 0.81, "rmse_um": [12.0, 13.0, 9.0]}, "fsc": {"curve": [0.9, 0.8]}, "files": ["fsc.png"]});
        write(&dir, &report).unwrap();
        let html = std::fs::read_to_string(dir.join(PAGE_FILE)).unwrap();
        assert!(html.contains("<td>tracked.recall</td><td class=\"n\">0.8100</td>"), "{html}");
        assert!(html.contains("310, 305, 190") && html.contains("41.50"));
        assert!(!html.contains("<td>fsc.curve</td>"), "the curve is a figure, not a row");
        assert!(html.contains("fsc.png"), "the missing figure is named");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
