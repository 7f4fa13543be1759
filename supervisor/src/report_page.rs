//! `report.html`: the run's report as a page a person reads with a double
//! click: the headline figures, the residual plot, the arm and the stages,
//! and every event, with `report.json` folded in at the end. No server, no
//! network (the plot is inside the page).

use plot::html::{Page, figure};
use serde_json::Value;
use std::path::Path;

pub const PAGE_FILE: &str = "report.html";

fn at(r: &Value, pointer: &str) -> Option<f64> {
    r.pointer(pointer).and_then(Value::as_f64)
}

/// The page of the run in `run_dir`, from its `report` and `events.jsonl`.
pub fn write(run_dir: &Path, report: &Value) -> std::io::Result<()> {
    let name = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    let mut page = Page::new(&format!("Run {name}"));
    let m = &report["motion"];
    page.paragraph(&format!(
        "{}. Motion: {} {} at {} mm/s over {} mm; tracking {}; predictor {}; {} frames at {} Hz.",
        report["outcome"].as_str().unwrap_or("no outcome recorded"),
        m["profile"].as_str().unwrap_or("?"),
        m["direction"].as_str().map_or_else(|| m["direction"].to_string(), str::to_string),
        figure(m["speed_mm_s"].as_f64()),
        figure(m["range_mm"].as_f64()),
        if report["tracking"].as_bool() == Some(true) { "on" } else { "off" },
        report["predictor"].as_str().unwrap_or("?"),
        report["frames_acquired"],
        figure(report["volume_rate_hz"].as_f64()),
    ));
    if let Some(note) = report["truth_note"].as_str() {
        page.paragraph(note);
    }

    let row = |label: &str, value: String, note: &str| vec![label.to_string(), value, note.to_string()];
    let mut rows = vec![
        row("frames acquired", figure(at(report, "/frames_acquired")), ""),
        row("frames dropped (deadlines the scanner skipped)", figure(at(report, "/frames_dropped")), ""),
        row("processed fraction", figure(at(report, "/processed_fraction")), "frames whose estimate reached the arm"),
        row("landmark in view", figure(at(report, "/in_fov_fraction")), "share of frames with the whole landmark inside the tracking volume"),
    ];
    // Per axis the report keeps the mean and SD of the absolute value; the norm its maximum too.
    for axis in ["lateral", "elevational", "axial"] {
        let s = format!("/residual_mm/{axis}");
        rows.push(row(
            &format!("residual, {axis}: mean / SD of |r|, mm"),
            format!("{} / {}", figure(at(report, &format!("{s}/mean"))), figure(at(report, &format!("{s}/sd")))),
            "",
        ));
    }
    rows.push(row(
        "residual, norm: mean / SD / max, mm",
        format!(
            "{} / {} / {}",
            figure(at(report, "/residual_mm/norm/mean")),
            figure(at(report, "/residual_mm/norm/sd")),
            figure(at(report, "/residual_mm/norm/max"))
        ),
        "the target's true position in the probe frame against the first frame's, while the stage moves",
    ));
    rows.extend([
        row(
            "loop latency p50 / p99 / max, ms",
            format!(
                "{} / {} / {}",
                figure(at(report, "/loop_latency_ms/p50")),
                figure(at(report, "/loop_latency_ms/p99")),
                figure(at(report, "/loop_latency_ms/max"))
            ),
            "acquisition to the arm's command",
        ),
        row(
            "estimate error p50 / p99, mm",
            format!("{} / {}", figure(at(report, "/estimate_error_mm/p50")), figure(at(report, "/estimate_error_mm/p99"))),
            "against the simulator's truth",
        ),
        row(
            "commands sent / held / refused",
            format!("{} / {} / {}", figure(at(report, "/commands/sent")), figure(at(report, "/commands/held")), figure(at(report, "/commands/refused"))),
            "",
        ),
        row("e-stops / power cuts", format!("{} / {}", figure(at(report, "/safety/estops")), figure(at(report, "/safety/power_cuts"))), ""),
        row(
            "telemetry outside the workspace / over speed",
            format!(
                "{} / {} of {}",
                figure(at(report, "/safety/samples_outside_workspace")),
                figure(at(report, "/safety/samples_over_speed")),
                figure(at(report, "/safety/telemetry_samples"))
            ),
            "",
        ),
        row("longest e-stop to rest, ms", figure(at(report, "/safety/longest_estop_to_rest_ms")), ""),
    ]);
    page.heading("Figures").table(&["figure", "value", ""], &rows);
    page.heading("Residual motion").image(&run_dir.join("residual.png"), "The target's position in the probe frame relative to the first frame, per axis");

    let stages: Vec<Vec<String>> = report["stage_restarts"]
        .as_object()
        .map(|o| {
            o.iter()
                .map(|(id, n)| {
                    let share = at(report, &format!("/cpu/stages/{id}/share"));
                    let ms = at(report, &format!("/cpu/stages/{id}/ms_per_frame"));
                    vec![id.clone(), n.to_string(), report["stage_exit_codes"][id].to_string(), figure(share), figure(ms)]
                })
                .collect()
        })
        .unwrap_or_default();
    page.heading("Stages").table(&["stage", "restarts", "last exit code", "CPU share of the machine", "CPU ms per frame"], &stages);

    let events: Vec<Vec<String>> = wire::events::read(run_dir)
        .unwrap_or_default()
        .iter()
        .map(|e| {
            vec![
                format!("{:.3}", e.unix_ms as f64 * 1e-3),
                e.stage.clone(),
                format!("{:?}", e.level),
                e.cause.clone(),
                e.action.clone(),
                e.outcome.clone(),
                e.source.clone().unwrap_or_default(),
            ]
        })
        .collect();
    page.heading(&format!("Events ({})", events.len()));
    if events.is_empty() {
        page.paragraph("None: no stage ended, no limit was met, no one pressed a button.");
    } else {
        page.table(&["Unix time, s", "stage", "level", "cause", "action", "outcome", "asked by"], &events);
    }
    page.details("report.json", &serde_json::to_string_pretty(report).unwrap_or_default());
    page.write(&run_dir.join(PAGE_FILE))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_page_holds_the_figures_and_the_events_and_reads_without_a_network() {
        let dir = std::env::temp_dir().join(format!("tandem-report-page-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = wire::events::EventLog::open(&dir, "supervisor").unwrap();
        log.record_from(Some("console"), wire::events::Level::EStop, "estop-requested", "e-stop", "e-stop asked for from the console; e-stop sent", None);
        log.close();
        let report = json!({
            "outcome": "completed", "frames_acquired": 850, "frames_dropped": 0, "processed_fraction": 0.99, "in_fov_fraction": 1.0,
            "residual_mm": {"norm": {"mean": 0.0123, "sd": 0.004, "max": 0.05}},
            "loop_latency_ms": {"p50": 4.2, "p99": 9.1, "max": 12.0},
            "stage_restarts": {"beamform": 1}, "stage_exit_codes": {"beamform": 0},
            "motion": {"profile": "steps", "direction": "lateral", "speed_mm_s": 5.0, "range_mm": 10.0}, "tracking": true,
        });
        write(&dir, &report).unwrap();
        let html = std::fs::read_to_string(dir.join(PAGE_FILE)).unwrap();
        assert!(html.contains("0.01230 / 0.004000 / 0.05000"), "the residual's figures");
        assert!(html.contains("estop-requested") && html.contains("<td>console</td>"), "the event and who asked");
        assert!(html.contains("residual.png"), "a missing plot is named where it would be");
        assert!(!html.contains("http://") && !html.contains("https://") && !html.contains("<script"), "nothing to fetch, nothing to run");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
