//! Whole pipelines, as a user runs them: every stage its own process, the
//! outcome judged from the run folder.

use tests::{ONE_RUN_AT_A_TIME, repo, scratch_dir, start, still_running};

/// A short run: the stage moves 10 mm laterally and back at 5 mm/s
/// (beyond the tracking cube's half-width of 6.2 mm), without recording
/// (the recording's writeback competes with processing on two cores).
const SHORT: [&str; 6] = ["run.duration_s=8", "motion.range_mm=10", "motion.speed_mm_s=5", "motion.start_delay_s=0.3", "run.seed=3", "record.enabled=false"];

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn tracking_holds_the_target_and_without_it_the_target_is_lost() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("tracking");
    let demo = repo().join("pipelines/demo.toml");

    let on = start(&demo, &dir.join("on"), &SHORT);
    assert_eq!(on.code, 0, "tracking run failed:\n{}", on.stderr);
    let mut off_sets = SHORT.to_vec();
    off_sets.push("tracking.enabled=false");
    let off = start(&demo, &dir.join("off"), &off_sets);
    assert_eq!(off.code, 0, "run without tracking failed:\n{}", off.stderr);

    let (r_on, r_off) = (on.report(), off.report());
    for (name, r) in [("tracking", &r_on), ("no tracking", &r_off)] {
        assert_eq!(r["outcome"], "completed");
        assert_eq!(num(&r["frames_acquired"]), 8.0 * 85.0, "{name}: every planned frame is acquired: {}", r["acquire"]);
        assert_eq!(num(&r["frames_dropped"]), 0.0, "{name}: {}", r["acquire"]);
        assert!((num(&r["volume_rate_hz"]) - 85.0).abs() < 0.5);
        eprintln!(
            "pipeline: {name}: processed {:.3} of the frames, residual mean {:.4} mm, in view {:.3}",
            num(&r["processed_fraction"]),
            num(&r["residual_mm"]["norm"]["mean"]),
            num(&r["in_fov_fraction"])
        );
        // Measured 0.95 with tracking and 0.89 without (2 cores, Zen 1); the
        // margin is for a machine loaded by something else.
        assert!(num(&r["processed_fraction"]) >= 0.75, "{name}: processing falls behind: {}", r["processed_fraction"]);
    }
    let fov_on = num(&r_on["in_fov_fraction"]);
    let fov_off = num(&r_off["in_fov_fraction"]);
    assert!(fov_on >= 0.99, "with tracking the landmark stays in view: {fov_on}");
    assert!(fov_off < 0.8, "without tracking it leaves: {fov_off}");
    let res_on = num(&r_on["residual_mm"]["norm"]["mean"]);
    let res_off = num(&r_off["residual_mm"]["norm"]["mean"]);
    // Measured 0.02 mm with tracking, 5 mm without.
    assert!(res_on < 0.1 && res_on < 0.2 * res_off, "residual with tracking {res_on} mm, without {res_off} mm");
    assert!(num(&r_off["residual_mm"]["lateral"]["mean"]) > 3.0, "the stage moved the target laterally");
    assert_eq!(num(&r_on["commands"]["refused"]), 0.0);

    // The CPU budget: every stage's CPU per frame and share of the machine,
    // which with the supervisor, the rest of the machine and idle add up
    // to the machine.
    let cpu = &r_on["cpu"];
    let mut total = 0.0;
    for stage in ["acquire", "beamform", "register", "robot", "robot-sim"] {
        let s = &cpu["stages"][stage];
        assert!(num(&s["ms_per_frame"]) > 0.0 && num(&s["share"]) > 0.0, "{stage}: {s}");
        total += num(&s["share"]);
    }
    assert!(cpu["stages"]["acquire"]["threads"].as_object().is_some_and(|t| !t.is_empty()), "acquire's threads: {cpu}");
    for part in ["supervisor", "other", "idle"] {
        total += num(&cpu[part]["share"]);
    }
    assert!((total - 1.0).abs() < 0.03, "the shares add up to the machine: {total} in {cpu}");
    assert!(num(&cpu["stages"]["acquire"]["ms_per_frame"]) < 1e3 / 85.0 * num(&cpu["cores"]), "{cpu}");

    // The run folder holds what the README promises.
    for f in [
        "report.json",
        "frames.csv",
        "pipeline.toml",
        "acquire-frames.csv",
        "robot.csv",
        "logs/acquire.log",
        "logs/beamform.log",
        "logs/register.log",
        "logs/robot.log",
        "logs/robot-sim.log",
    ] {
        assert!(on.run_dir.join(f).is_file(), "{f} missing from the run folder");
    }
    let frames = std::fs::read_to_string(on.run_dir.join("frames.csv")).unwrap();
    let mut lines = frames.lines();
    assert!(lines.next().unwrap().starts_with("frame,t_s,stage_x,stage_y,stage_z,probe_x,probe_y,probe_z,target_x,target_y,target_z,est_x,est_y,est_z"));
    assert_eq!(lines.count(), 680, "one row per acquired frame");
    for run in [&on, &off] {
        assert!(run.shm_leftovers().is_empty(), "shared memory left: {:?}", run.shm_leftovers());
        assert!(!still_running("target/", &run.run_dir), "a stage outlived its run");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn prediction_beats_the_papers_law_at_5_mm_s() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("predict");
    let demo = repo().join("pipelines/demo.toml");
    let mut kalman = SHORT.to_vec();
    kalman.push("robot.predictor=kalman");
    let mut none = SHORT.to_vec();
    none.push("robot.predictor=none");
    let (a, b) = (start(&demo, &dir.join("kalman"), &kalman), start(&demo, &dir.join("none"), &none));
    assert_eq!(a.code, 0, "{}", a.stderr);
    assert_eq!(b.code, 0, "{}", b.stderr);
    let lateral = |r: &tests::Run| num(&r.report()["residual_mm"]["lateral"]["mean"]);
    let (with, without) = (lateral(&a), lateral(&b));
    // The paper's law lags by about v x latency; the predictor removes most of it.
    assert!(with < 0.7 * without, "lateral residual with prediction {with} mm, without {without} mm");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stage_that_dies_ends_the_run_with_a_clear_error_and_leaves_nothing() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("dies");
    let demo = repo().join("pipelines/demo.toml");
    let run = start(&demo, &dir.join("run"), &["run.duration_s=3", "stages.register.exec=/bin/false"]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(run.stderr.contains("register exited with code 1"), "{}", run.stderr);
    let report = run.report();
    assert!(report["outcome"].as_str().unwrap().starts_with("failed: register"), "{report}");
    // The failure is on the event log, and counted.
    let events = wire::events::read(&run.run_dir).unwrap();
    assert!(events.iter().any(|e| e.stage == "supervisor" && e.cause == "run-failed" && e.outcome.contains("register exited with code 1")), "{events:?}");
    assert_eq!(report["events"]["by_cause"]["run-failed"], 1, "{report}");
    assert!(run.shm_leftovers().is_empty(), "shared memory left: {:?}", run.shm_leftovers());
    assert!(!still_running("target/", &run.run_dir), "a stage outlived its run");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_sweep_runs_its_runs_and_writes_the_table_and_plots() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("sweep");
    let demo = repo().join("pipelines/demo.toml");
    let sweep = dir.join("sweep.toml");
    std::fs::write(
        &sweep,
        format!(
            "[sweep]\nname = \"smoke\"\npipeline = \"{}\"\n\n[[runs]]\nname = \"mix-on\"\nset = [\"motion.profile=mix\", \"motion.round_trips=2\", \"motion.range_mm=3\", \"motion.start_delay_s=0.3\", \"run.duration_s=5\"]\n\n[[runs]]\nname = \"mix-off\"\nset = [\"motion.profile=mix\", \"motion.round_trips=2\", \"motion.range_mm=3\", \"motion.start_delay_s=0.3\", \"run.duration_s=5\", \"tracking.enabled=false\"]\n",
            demo.display()
        ),
    )
    .unwrap();
    let out = std::process::Command::new(tests::bin_dir().join("supervisor")).arg("sweep").arg(&sweep).arg("--out").arg(dir.join("out")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    // A row per speed level (4 and 2 mm/s) and one for the whole run, per run.
    for row in [
        "| mix-on | mix | lateral | true | kalman | 4.000 |",
        "| mix-on | mix | lateral | true | kalman | 2.000 |",
        "| mix-on | mix | lateral | true | kalman | all |",
        "| mix-off | mix | lateral | false |",
    ] {
        assert!(md.contains(row), "{row:?} missing from:\n{md}");
    }
    assert!(md.contains("Residual against speed"), "{md}");
    let csv = std::fs::read_to_string(dir.join("out/results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2 * 3, "{csv}");
    for f in ["out/residual-vs-speed.png", "out/mix-on/residual.png", "out/mix-off/report.json", "out/mix-on/report.html", "out/index.html"] {
        let bytes = std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(bytes.len() > 1000, "{f} is too small");
    }
    // The pages read with a double click: the plot inside, nothing to fetch.
    let index = std::fs::read_to_string(dir.join("out/index.html")).unwrap();
    assert!(index.contains("data:image/png;base64,") && index.contains("href=\"mix-on/report.html\"") && index.contains("<td>mix-off</td>"), "index.html");
    let page = std::fs::read_to_string(dir.join("out/mix-on/report.html")).unwrap();
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("out/mix-on/report.json")).unwrap()).unwrap();
    assert!(page.contains(&plot::html::figure(report["processed_fraction"].as_f64())), "the report's figures on its page");
    assert!(page.contains("data:image/png;base64,"), "the residual plot inside the page");
    for p in [&index, &page] {
        assert!(!p.contains("http://") && !p.contains("https://") && !p.contains("<script"), "a page that needs nothing else");
    }
    // An interrupted sweep is resumed: the completed run is kept, the one cut
    // short is moved aside (not deleted) and run again.
    std::fs::remove_file(dir.join("out/mix-off/report.json")).unwrap();
    let again = std::process::Command::new(tests::bin_dir().join("supervisor"))
        .arg("sweep")
        .arg(&sweep)
        .arg("--out")
        .arg(dir.join("out"))
        .arg("--resume")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("mix-on completed before, kept"), "{stderr}");
    let aside: Vec<_> =
        std::fs::read_dir(dir.join("out")).unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with("mix-off.interrupted-")).collect();
    assert_eq!(aside.len(), 1, "the cut-short run's records are kept aside");
    assert!(aside[0].path().join("frames.csv").exists());
    assert!(dir.join("out/mix-off/report.json").exists(), "the cut-short run is run again");
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    assert!(md.contains("| mix-on | mix | lateral | true | kalman | all |") && md.contains("| mix-off | mix | lateral | false |"), "{md}");
    // A sweep folder that holds a sweep is not reused without --resume.
    let refused = std::process::Command::new(tests::bin_dir().join("supervisor")).arg("sweep").arg(&sweep).arg("--out").arg(dir.join("out")).output().unwrap();
    assert_eq!(refused.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_refused_before_anything_starts() {
    let dir = scratch_dir("bad");
    let demo = repo().join("pipelines/demo.toml");
    let cases: [(&str, Vec<&str>, &str); 8] = [
        ("missing file", vec![], "cannot read pipeline file"),
        ("out of range", vec!["motion.speed_mm_s=45"], "motion.speed_mm_s = 45"),
        ("unknown key", vec!["motion.sped=2"], "unknown field `sped`"),
        ("missing executable", vec!["stages.beamform.exec=no-such-beamformer"], "stages.beamform.exec = \"no-such-beamformer\": no such executable"),
        ("aperture past the probe", vec!["beamform.aperture=block:40x40"], "beamform.aperture = block:40x40: the probe is 32 x 35 elements"),
        (
            "aperture of no elements",
            vec!["beamform.aperture=block:0x8"],
            "beamform.aperture = \"block:0x8\": expected \"block:CxR\" with at least one element each way",
        ),
        ("no such sub-aperture", vec!["beamform.aperture=sub-aperture:7"], "beamform.aperture = sub-aperture:7: the sequence's sub-apertures are [0, 1, 2, 3]"),
        ("volume of no voxels", vec!["beamform.tracking_size_mm=0"], "beamform.tracking_size_mm = 0: expected an edge in mm in [2, 40]"),
    ];
    for (what, sets, expect) in cases {
        let pipeline = if what == "missing file" { dir.join("nope.toml") } else { demo.clone() };
        let run_dir = dir.join(what.replace(' ', "-"));
        let run = start(&pipeline, &run_dir, &sets);
        assert_eq!(run.code, 2, "{what}: {}", run.stderr);
        assert!(run.stderr.contains(expect), "{what}: expected {expect:?} in:\n{}", run.stderr);
        assert!(run.stderr.contains("nothing was started"), "{what}: {}", run.stderr);
        assert!(!run_dir.exists(), "{what}: no run folder is made");
    }
    // A run folder that holds a run is never reused.
    std::fs::create_dir_all(dir.join("used")).unwrap();
    std::fs::write(dir.join("used/report.json"), "{}").unwrap();
    let run = start(&demo, &dir.join("used"), &[]);
    assert_eq!(run.code, 2);
    assert!(run.stderr.contains("already holds a run"), "{}", run.stderr);
    assert_eq!(std::fs::read_to_string(dir.join("used/report.json")).unwrap(), "{}");
    let _ = std::fs::remove_dir_all(&dir);
}
