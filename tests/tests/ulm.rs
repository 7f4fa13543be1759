//! Offline analysis of a recorded run: the residual motion measured in the
//! images against the simulator's truth, and what happens with damaged
//! frames or no truth at all.

use std::process::Command;
use tests::*;

fn residual(dir: &std::path::Path, out: &std::path::Path) -> (i32, serde_json::Value, String) {
    let o = Command::new(bin_dir().join("ulm")).arg("residual").arg(dir).args(["--every", "2", "--threads", "2", "--out"]).arg(out).output().unwrap();
    let json = serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null);
    (o.status.code().unwrap_or(-1), json, String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn residual_motion_is_measured_in_the_images_and_scored_against_the_truth() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("ulm-residual");
    // Tracking on, a 5 mm/s ramp along an arbitrary direction.
    let run = start(
        &repo().join("pipelines/demo.toml"),
        &dir.join("run"),
        &[
            "run.duration_s=4",
            "motion.profile=constant",
            "motion.direction=[1.0, 0.6, 0.2]",
            "motion.range_mm=8",
            "motion.speed_mm_s=5",
            "motion.start_delay_s=0.5",
            "run.seed=3",
        ],
    );
    assert_eq!(run.code, 0, "{}", run.stderr);
    let (code, out, err) = residual(&run.run_dir, &dir.join("ulm"));
    assert_eq!(code, 0, "{err}");
    let r = &out["residual"];
    assert_eq!(r["frames_evaluated"].as_u64(), Some(170), "{r}");
    assert_eq!(r["frames_out_of_view"].as_u64(), Some(0), "{r}");
    // While the stage moved, the measurement against the truth.
    let w = &r["while_stage_moves_mm"];
    for axis in ["lateral", "elevational", "axial"] {
        let (m, t) = (w["measured"][axis]["mean"].as_f64().unwrap(), w["truth"][axis]["mean"].as_f64().unwrap());
        assert!((m - t).abs() < 0.005, "{axis} while the stage moves: measured {m} mm against truth {t} mm");
    }
    // The centroid method against the truth, every frame: 4 to 9 um RMS
    // measured on two cores (CI's run included), where the residual it
    // measures is 40 to 60 um with tracking on: the bound keeps the
    // method's error within a fifth of that.
    for axis in ["lateral", "elevational", "axial"] {
        let e = r["method_error_mm"][axis]["rms"].as_f64().unwrap();
        assert!(e < 0.012, "{axis}: centroid error {e} mm RMS");
    }
    // The files: a table, a per-frame CSV, a plot.
    let md = std::fs::read_to_string(dir.join("ulm/residual.md")).unwrap();
    assert!(md.contains("| lateral |") && md.contains("centroid error"), "{md}");
    let csv = std::fs::read_to_string(dir.join("ulm/residual.csv")).unwrap();
    assert_eq!(csv.lines().count(), 171);
    let png = std::fs::read(dir.join("ulm/residual.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // A damaged frame is skipped and named, never used.
    let index = std::fs::read_to_string(run.run_dir.join("rf-index.csv")).unwrap();
    let line: Vec<&str> = index.lines().nth(11).unwrap().split(',').collect();
    let (frame, offset): (u64, u64) = (line[0].parse().unwrap(), line[2].parse().unwrap());
    let rf = run.run_dir.join("rf.bin");
    let mut bytes = std::fs::read(&rf).unwrap();
    bytes[offset as usize + 1000] ^= 0x55;
    std::fs::write(&rf, bytes).unwrap();
    let (code, out, err) = residual(&run.run_dir, &dir.join("ulm-damaged"));
    assert_eq!(code, 0, "{err}");
    assert_eq!(out["residual"]["frames_skipped_bad_checksum"], serde_json::json!([frame]), "{}", out["residual"]);
    assert_eq!(out["residual"]["frames_evaluated"].as_u64(), Some(169));

    // No truth (a real recording): the scores are left out, with a note.
    std::fs::rename(run.run_dir.join("acquire-frames.csv"), dir.join("frames-aside.csv")).unwrap();
    let (code, out, err) = residual(&run.run_dir, &dir.join("ulm-no-truth"));
    assert_eq!(code, 0, "{err}");
    let r = &out["residual"];
    assert!(r["truth_note"].as_str().unwrap().contains("no simulator truth"), "{r}");
    assert!(r["truth_mm"].is_null() && r["method_error_mm"].is_null(), "{r}");
    assert!(r["measured_mm"]["lateral"]["mean"].is_f64());

    // Tracking off: the landmark drifts millimetres, the grid follows it
    // until it leaves the aperture, and the frames without it are counted.
    let off = start(
        &repo().join("pipelines/demo.toml"),
        &dir.join("off"),
        &[
            "run.duration_s=4",
            "motion.profile=constant",
            "motion.direction=[1.0, 0.6, 0.2]",
            "motion.range_mm=8",
            "motion.speed_mm_s=5",
            "motion.start_delay_s=0.5",
            "run.seed=3",
            "tracking.enabled=false",
        ],
    );
    assert_eq!(off.code, 0, "{}", off.stderr);
    let (code, out, err) = residual(&off.run_dir, &dir.join("ulm-off"));
    assert_eq!(code, 0, "{err}");
    let r = &out["residual"];
    let (lateral, truth) = (r["measured_mm"]["lateral"]["max"].as_f64().unwrap(), r["truth_mm"]["lateral"]["max"].as_f64().unwrap());
    assert!(lateral > 3.0 && truth > lateral, "followed to {lateral} mm of {truth} mm");
    assert!(r["frames_out_of_view"].as_u64().unwrap() > 10, "{r}");
    // The motion starts after the stage's 0.5 s delay and its ramp, not before.
    let onset = r["onset_frame"].as_u64().expect("an onset");
    assert!((43..90).contains(&onset), "onset at frame {onset}");
    for axis in ["lateral", "elevational"] {
        let e = r["method_error_mm"][axis]["rms"].as_f64().unwrap();
        assert!(e < 0.1, "{axis}: centroid error {e} mm RMS while the landmark crosses the view");
    }

    // Contrast needs the amplitude-modulation sequence; this run is B-mode.
    let o = Command::new(bin_dir().join("ulm")).arg("localise").arg(&off.run_dir).args(["--region", "-1:1,-1:1,26:28"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("sequence.kind = \"am\""), "{}", String::from_utf8_lossy(&o.stderr));

    // Not a recording: a clear error.
    let (code, _, err) = residual(&dir, &dir.join("x"));
    assert_eq!(code, 2);
    assert!(err.contains("run folder holds rf.bin"), "{err}");
    assert!(run.shm_leftovers().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

fn localise(dir: &std::path::Path, out: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let o = Command::new(bin_dir().join("ulm"))
        .arg("localise")
        .arg(dir)
        .args(["--region", "-4:4,-4:4,26.2:27.8", "--threads", "2", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["localise"].clone()
}

#[test]
fn bubbles_are_localised_in_contrast_volumes_and_scored_against_the_truth() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("ulm-localise");
    // The paper's AM sequence in a narrow receive window, tracking on,
    // bubbles sparse enough to be told apart (0.25 per mm of channel).
    let run = start(
        &repo().join("pipelines/demo.toml"),
        &dir.join("run"),
        &[
            "run.duration_s=1.5",
            "sequence.kind=am",
            "sequence.receive_start_mm=19",
            "sequence.depth_mm=31",
            "run.time_scale=1.5",
            "run.seed=5",
            "phantom.bubbles_per_ml=1e4",
        ],
    );
    assert_eq!(run.code, 0, "{}", run.stderr);
    let l = localise(&run.run_dir, &dir.join("ncc"), &[]);
    eprintln!("localise: RMSE {} um, Jaccard {}, precision {}", l["rmse_um"], l["jaccard"], l["precision"]);
    // Every frame of the recording: its first 30 alone score lower and
    // vary more from run to run (precision 0.28 to 0.38 over 17 runs; the
    // live loop moves the probe a little differently each time), which a
    // bound could not hold.
    assert_eq!(l["frames_evaluated"], run.report()["acquire"]["recording"]["frames"], "{l}");
    assert!(l["psf_samples"].as_u64().unwrap() >= 5, "{l}");
    // PALA's scores against the truth. Measured on nine recordings (two
    // beside this file's other tests): RMSE 30.6-32.0 um, Jaccard
    // 0.345-0.368, precision 0.525-0.548 (issue 7 aims at 20 um and 0.8):
    // these bounds catch a regression, they are not the aim.
    let (rmse, jaccard, precision) = (l["rmse_um"].as_f64().unwrap(), l["jaccard"].as_f64().unwrap(), l["precision"].as_f64().unwrap());
    let lambda_um = 1e3 * l["wavelength_mm"].as_f64().unwrap();
    assert!(rmse < lambda_um / 5.0, "RMSE {rmse} um against lambda/5 = {} um: {l}", lambda_um / 5.0);
    assert!(jaccard > 0.25 && precision > 0.4, "Jaccard {jaccard}, precision {precision}: {l}");
    let rows = std::fs::read_to_string(dir.join("ncc/localisations.csv")).unwrap();
    assert_eq!(rows.lines().count() as u64 - 1, l["localisations"].as_u64().unwrap());
    // The other localiser, on the same volumes.
    let g = localise(&run.run_dir, &dir.join("gaussian"), &["--localiser", "gaussian"]);
    assert!(g["rmse_um"].as_f64().unwrap() < lambda_um / 5.0, "{g}");
    assert_eq!(g["localiser"], "gaussian");
    // The same localisation on GPU volumes (lavapipe in CI: a few frames),
    // against the CPU's on those frames (measured: every fit within 0.01 um,
    // the CSV's precision, of the CPU lattice kernel's; a rounding may still tip a fit to its
    // next optimum, so the bound is lambda/5).
    let few = |device: &str| {
        let out = dir.join(format!("few-{device}"));
        let o = Command::new(bin_dir().join("ulm"))
            .arg("localise")
            .arg(&run.run_dir)
            .args(["--region", "-4:4,-4:4,26.2:27.8", "--frames", "0..4", "--threads", "2", "--device", device, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "--device {device}: {}", String::from_utf8_lossy(&o.stderr));
        let rows = std::fs::read_to_string(out.join("localisations.csv")).unwrap();
        rows.lines()
            .skip(1)
            .map(|l| {
                let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                (v[0] as u64, [v[1], v[2], v[3]])
            })
            .collect::<Vec<_>>()
    };
    let (cpu, gpu) = (few("cpu"), few("gpu"));
    assert!(!cpu.is_empty() && cpu.len().abs_diff(gpu.len()) <= 1, "CPU {} localisations, GPU {}", cpu.len(), gpu.len());
    let apart_um: Vec<f64> = gpu
        .iter()
        .map(|(f, g)| {
            let near =
                cpu.iter().filter(|(fc, _)| fc == f).map(|(_, c)| (0..3).map(|k| (c[k] - g[k]).powi(2)).sum::<f64>().sqrt()).fold(f64::INFINITY, f64::min);
            1e3 * near
        })
        .collect();
    let matched = apart_um.iter().filter(|d| **d <= lambda_um / 5.0).count();
    eprintln!("localise on the GPU: {} localisations, {matched} within lambda/5 of the CPU's, apart (um) {apart_um:.1?}", gpu.len());
    assert!(matched + 1 >= cpu.len().max(gpu.len()), "{apart_um:?}");

    // At 1e4 per mL some bubbles travel in pairs: both classes are there,
    // and add up to the whole.
    for k in ["tp", "fp", "fn"] {
        assert_eq!(g["score"][k].as_u64().unwrap(), g["isolated"]["score"][k].as_u64().unwrap() + g["crowded"]["score"][k].as_u64().unwrap(), "{k}: {g}");
    }
    for class in ["isolated", "crowded"] {
        assert!(g[class]["score"]["tp"].as_u64().unwrap() + g[class]["score"]["fn"].as_u64().unwrap() > 0, "no {class} true bubble: {g}");
    }

    // The chain to maps, in chunks of 10 frames, two at a time: motion
    // correction, Lagrangian volumes, tracks, density and speed at 20 um,
    // the resolution by FSC, the averages and their projections.
    let reconstruct = |out: &str, extra: &[&str]| {
        let o = Command::new(bin_dir().join("ulm"))
            .arg("reconstruct")
            .arg(&run.run_dir)
            .args(["--region", "-4:4,-4:4,26.2:27.8", "--frames", "0..40", "--threads", "2", "--localiser", "gaussian", "--chunk-frames", "10", "--out"])
            .arg(dir.join(out))
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let whole = reconstruct("maps", &["--jobs", "2"]);
    let r = &whole["report"];
    // Every NIfTI it wrote, as nibabel (no one here wrote it) reads it: the
    // maps on the report's map grid, the averages on the region's.
    let peek = Command::new(tests::peers_python()).arg(tests::repo().join("tests/peers/nifti_peek.py")).arg(dir.join("maps")).output().unwrap();
    assert!(peek.status.success(), "{}", String::from_utf8_lossy(&peek.stderr));
    let niftis: serde_json::Value = serde_json::from_slice(&peek.stdout).unwrap();
    let num = |v: &serde_json::Value| v.as_f64().unwrap();
    for name in ["density.nii.gz", "speed.nii.gz", "density-smoothed.nii.gz", "speed-smoothed.nii.gz", "mean-bmode.nii.gz", "power-doppler.nii.gz"] {
        let n = &niftis[name];
        assert_eq!((n["unit"].as_str(), n["finite"].as_bool()), (Some("mm"), Some(true)), "{name}: {n}");
        let region = [(-4.0, 4.0), (-4.0, 4.0), (26.2, 27.8)];
        for a in 0..3 {
            let (spacing, origin) = (num(&n["spacing_mm"][a]), num(&n["origin_mm"][a]));
            if name.starts_with("density") || name.starts_with("speed") {
                assert_eq!(n["shape"][a], whole["report"]["map_dims"][a], "{name}: {n}");
                assert!((spacing - num(&whole["report"]["map_voxel_mm"])).abs() < 1e-6, "{name}: spacing {spacing} mm");
                assert!((origin - num(&whole["report"]["map_origin_mm"][a])).abs() < 1e-4, "{name}: origin {origin} mm");
            } else {
                assert!(spacing > 0.0 && origin >= region[a].0 - spacing && origin <= region[a].1, "{name}: axis {a} origin {origin} mm, spacing {spacing} mm");
            }
        }
    }
    let page = std::fs::read_to_string(dir.join("maps/index.html")).expect("the reconstruction's page");
    assert!(page.matches("data:image/png;base64,").count() >= 3, "the projections and the FSC curve inside the page");
    assert!(page.contains("fsc_resolution_um") && !page.contains("http://"), "its scores, nothing to fetch");
    // The figures quoted below (`cargo test --release -p tests --test ulm -- --nocapture`).
    eprintln!(
        "reconstruct: motion error {} um, tracks {} (true {}), on one bubble {}, points on the main bubble {}, RMSE {} um, Jaccard {}; tracked: RMSE {} um, Jaccard {}; FSC {} um (true tracks {} um)",
        r["motion_error_rms_um"],
        r["tracks_kept"],
        r["true_tracks"],
        r["tracks_following_one_bubble"],
        r["track_points_on_main_bubble"],
        r["rmse_um"],
        r["jaccard"],
        r["tracked"]["rmse_um"],
        r["tracked"]["jaccard"],
        r["fsc_resolution_um"],
        r["fsc_true_tracks_resolution_um"]
    );
    assert_eq!((r["chunks"].as_u64(), r["frames_evaluated"].as_u64(), r["processed"]["chunks_computed"].as_u64()), (Some(4), Some(40), Some(4)), "{r}");
    // The motion against the landmark's true displacement (measured 2, 11
    // and 1 um; the bound is lambda/10, the localisation's aim).
    assert_eq!(r["motion_correction"], true);
    for a in 0..3 {
        let e = r["motion_error_rms_um"][a].as_f64().unwrap();
        assert!(e < 20.0, "motion error {e} um on axis {a}: {r}");
    }
    // Measured on these 40 frames: 7 to 10 tracks, 3 or 4 of them on one
    // true bubble throughout (a regression bound, not the aim; as a share,
    // 0.3 to 0.5 and once below, a few tracks more or less).
    let kept = r["tracks_kept"].as_u64().unwrap();
    assert!(kept >= 3, "{r}");
    let following = (kept as f64 * r["tracks_following_one_bubble"].as_f64().unwrap()).round();
    assert!(following >= 2.0, "{following} tracks follow one bubble: {r}");
    // Of their points, most pair with their track's main bubble (measured
    // 0.74); at most all.
    let main = r["track_points_on_main_bubble"].as_f64().unwrap();
    assert!((0.6..=1.0).contains(&main), "{r}");
    // The smoothed tracks (what the maps are made of) against the truth in
    // the reference frame: nearer than the single frames' localisations
    // though the motion's error now counts, and fewer false or missed.
    // (Measured 0.61 to 0.85 of the single frames' RMSE: 40 frames of five
    // bubbles, and the live loop's motion, whose error counts here, differs
    // from run to run.)
    let tracked = &r["tracked"];
    assert_eq!(r["tracked_frames_scored"].as_u64(), Some(40), "{r}");
    assert!(tracked["rmse_um"].as_f64().unwrap() < r["rmse_um"].as_f64().unwrap(), "{tracked} against {}", r["rmse_um"]);
    assert!(tracked["jaccard"].as_f64().unwrap() > r["jaccard"].as_f64().unwrap(), "{tracked} against {}", r["jaccard"]);
    // Split by crowding (another true bubble within 1.5 FWHM of the PSF
    // along each axis): the classes add up to the whole, and the isolated
    // bubbles, whose peaks no neighbour moves, are found at least as well.
    for a in 0..3 {
        assert!((r["crowding_mm"][a].as_f64().unwrap() - 1.5e-3 * r["psf_fwhm_um"][a].as_f64().unwrap()).abs() < 1e-9, "{r}");
    }
    for (whole, isolated, crowded) in [(&r["score"], &r["isolated"], &r["crowded"]), (&tracked["score"], &r["tracked_isolated"], &r["tracked_crowded"])] {
        for k in ["tp", "fp", "fn"] {
            assert_eq!(
                whole[k].as_u64().unwrap(),
                isolated["score"][k].as_u64().unwrap() + crowded["score"][k].as_u64().unwrap(),
                "{k}: {whole} against {isolated} and {crowded}"
            );
        }
    }
    assert!(r["tracked_isolated"]["jaccard"].as_f64().unwrap() >= tracked["jaccard"].as_f64().unwrap(), "{r}");
    let scores = std::fs::read_to_string(dir.join("maps/scores.csv")).unwrap();
    assert_eq!(scores.lines().next(), Some("frame,found,truth,tp,fp,fn,crowded_tp,crowded_fp,crowded_fn"));
    let crowded_tp: u64 = scores.lines().skip(1).map(|l| l.split(',').nth(6).unwrap().parse::<u64>().unwrap()).sum();
    assert_eq!(crowded_tp, r["crowded"]["score"]["tp"].as_u64().unwrap());
    let density = formats::read_nifti(&dir.join("maps/density.nii.gz")).unwrap();
    assert!((density.spacing_mm[0] - 0.02).abs() < 1e-6 && density.data.iter().any(|&d| d >= 1.0));
    assert_eq!(density.dims, [401, 401, 81]);
    for f in [
        "speed.nii.gz",
        "density-smoothed.nii.gz",
        "speed-smoothed.nii.gz",
        "mean-bmode.nii.gz",
        "power-doppler.nii.gz",
        "fsc.png",
        "density-mip.png",
        "bmode-mip.png",
        "power-doppler-mip.png",
        "report.json",
        "localisations.csv",
        "motion.csv",
        "scores.csv",
        "tracks.csv",
    ] {
        assert!(dir.join("maps").join(f).is_file(), "{f}");
    }
    let bmode = formats::read_nifti(&dir.join("maps/mean-bmode.nii.gz")).unwrap();
    assert_eq!(bmode.dims, [81, 81, 17]);
    assert!(bmode.origin_mm.iter().zip([-4.0, -4.0, 26.2]).all(|(a, b)| (a - b).abs() < 1e-4), "{:?}", bmode.origin_mm);
    assert!(bmode.data.iter().all(|v| v.is_finite()) && bmode.data.iter().any(|&v| v > 0.0));
    assert!(r["fsc"]["fsc"].as_array().unwrap().len() > 10 && r["fsc_nyquist_um"].as_f64() == Some(40.0), "{r}");
    // The true bubbles' own tracks on the same frames, drawn alike: the
    // FSC a perfect localiser would reach, on the same shells.
    let true_tracks = r["true_tracks"].as_u64().unwrap();
    assert!(true_tracks >= 2 && r["tracks_kept"].as_u64().unwrap() <= 3 * true_tracks, "{r}");
    assert_eq!(r["fsc_true_tracks"]["frequency_per_mm"], r["fsc"]["frequency_per_mm"]);
    // The same ceiling straight from the run's phantom (`ulm true-fsc`, no
    // beamforming) over the same 40 frames: the same tracks, the same FSC
    // (the recorded truth is rounded to 10 nm, and the true motion moved
    // it back).
    let o = Command::new(bin_dir().join("ulm"))
        .arg("true-fsc")
        .arg(&run.run_dir)
        .args(["--region=-4:4,-4:4,26.2:27.8", "--duration-s", &(40.5 / 85.0).to_string()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap();
    assert_eq!((p["frames"].as_u64(), p["true_tracks"].as_u64()), (Some(40), Some(true_tracks)), "{p}");
    match (p["fsc_resolution_um"].as_f64(), r["fsc_true_tracks_resolution_um"].as_f64()) {
        (Some(a), Some(b)) => assert!((a - b).abs() < 0.02 * b, "true-fsc {a} um, reconstruct {b} um"),
        (a, b) => assert_eq!(a, b),
    }
    // The resolution is always said in words, never null: a number of um,
    // or finer than the map's Nyquist when the curve never crosses.
    for (what, text, um) in [("true-fsc", &p["fsc_resolution"], &p["fsc_resolution_um"]), ("reconstruct", &r["fsc_resolution"], &r["fsc_resolution_um"])] {
        let text = text.as_str().unwrap_or_else(|| panic!("{what}: no fsc_resolution"));
        match um.as_f64() {
            Some(v) => assert!(text.starts_with(&format!("{v:.1} um")), "{what}: {text} for {v} um"),
            None => assert!(text.starts_with("finer than the map's Nyquist"), "{what}: {text}"),
        }
    }
    let rows = std::fs::read_to_string(dir.join("maps/localisations.csv")).unwrap();
    assert_eq!(rows.lines().count() as u64 - 1, r["localisations"].as_u64().unwrap());

    // Interrupted: a chunk lost (its JSON is what marks it done) is redone,
    // the others reused, and the maps are the same.
    std::fs::remove_file(dir.join("maps/chunks/c000002.json")).unwrap();
    let again = reconstruct("maps", &[]);
    assert_eq!(
        (again["report"]["processed"]["chunks_computed"].as_u64(), again["report"]["processed"]["chunks_reused"].as_u64()),
        (Some(1), Some(3)),
        "{again}"
    );
    assert_eq!(formats::read_nifti(&dir.join("maps/density.nii.gz")).unwrap().data, density.data);
    // Other parameters on the same folder are refused.
    let o = Command::new(bin_dir().join("ulm"))
        .arg("reconstruct")
        .arg(&run.run_dir)
        .args(["--region", "-4:4,-4:4,26.2:27.8", "--frames", "0..40", "--chunk-frames", "20", "--out"])
        .arg(dir.join("maps"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("chunk_frames"), "{}", String::from_utf8_lossy(&o.stderr));

    // Two shards, each its own folder, merged: exactly the single run.
    reconstruct("shard0", &["--shard", "0/2"]);
    let merge = |shards: &[&str]| {
        Command::new(bin_dir().join("ulm")).arg("merge").args(shards.iter().map(|s| dir.join(s))).arg("--out").arg(dir.join("merged")).output().unwrap()
    };
    let o = merge(&["shard0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("2 of 4 chunks are missing (1, 3)"), "{}", String::from_utf8_lossy(&o.stderr));
    reconstruct("shard1", &["--shard", "1/2"]);
    let o = merge(&["shard0", "shard1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = &serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["report"];
    for f in [
        "localisations",
        "tracks_kept",
        "fsc_resolution_um",
        "fsc_resolution",
        "fsc_last_crossing_um",
        "true_tracks",
        "fsc_true_tracks",
        "rmse_um",
        "jaccard",
        "tracked",
        "isolated",
        "crowded",
        "tracked_isolated",
        "tracked_crowded",
        "motion_error_rms_um",
    ] {
        assert_eq!(m[f], r[f], "{f}");
    }
    for f in ["density.nii.gz", "speed.nii.gz", "mean-bmode.nii.gz", "power-doppler.nii.gz"] {
        assert_eq!(formats::read_nifti(&dir.join("merged").join(f)).unwrap().data, formats::read_nifti(&dir.join("maps").join(f)).unwrap().data, "{f}");
    }

    // Gated (the paper's without tracking): only the frames a residual.csv
    // marks in view make the maps, and the tracks stop at the gap.
    let mut gate = String::from("frame,t_s,in_view\n");
    for f in 0..40 {
        gate.push_str(&format!("{f},0,{}\n", f < 20));
    }
    std::fs::write(dir.join("gate.csv"), gate).unwrap();
    let o = Command::new(bin_dir().join("ulm"))
        .arg("merge")
        .arg(dir.join("maps"))
        .arg("--gate")
        .arg(dir.join("gate.csv"))
        .arg("--out")
        .arg(dir.join("gated"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g = &serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["report"];
    assert_eq!((g["frames_gated_out"].as_u64(), g["frames_evaluated"].as_u64()), (Some(20), Some(40)), "{g}");
    assert!(g["tracks_kept"].as_u64().unwrap() < r["tracks_kept"].as_u64().unwrap(), "{g}");

    // Side by side.
    let o = Command::new(bin_dir().join("ulm"))
        .arg("compare")
        .arg(dir.join("maps"))
        .arg(dir.join("merged"))
        .arg("--out")
        .arg(dir.join("compare"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = std::fs::read_to_string(dir.join("compare/compare.md")).unwrap();
    assert_eq!(table.lines().count(), 4, "{table}");
    assert!(dir.join("compare/compare-density.png").is_file() && dir.join("compare/compare-bmode.png").is_file());

    // The diagnosis with the simulator's true motion: the maps placed by
    // it (no motion error at all), said in the report; refused where there
    // is no motion correction to stand in for.
    let by_truth = reconstruct("truth-motion", &["--motion-from-truth"]);
    let t = &by_truth["report"];
    assert_eq!(t["motion_from_truth"].as_bool(), Some(true), "{t}");
    assert!((0..3).all(|a| t["motion_error_rms_um"][a].as_f64() == Some(0.0)), "{t}");
    assert!(t["localisations"].as_u64() > Some(0) && t["tracks_kept"].as_u64() > Some(0), "{t}");
    assert_eq!(whole["report"]["motion_from_truth"].as_bool(), Some(false));
    // The first 10 frames into `out`, whatever the outcome.
    let reconstruct_10 = |out: &str, extra: &[&str]| {
        Command::new(bin_dir().join("ulm"))
            .arg("reconstruct")
            .arg(&run.run_dir)
            .args(["--region", "-4:4,-4:4,26.2:27.8", "--frames", "0..10"])
            .args(extra)
            .arg("--out")
            .arg(dir.join(out))
            .output()
            .unwrap()
    };
    let o = reconstruct_10("truth-motion-refused", &["--motion-from-truth", "--no-motion-correction"]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--motion-from-truth places the maps by the true motion: leave out --no-motion-correction"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A region below the recorded depths (19 to 31 mm asked; the record
    // runs to 33.2 mm for the far elements' paths): said so, nothing written.
    let o = Command::new(bin_dir().join("ulm"))
        .arg("reconstruct")
        .arg(&run.run_dir)
        .args(["--region", "-4:4,-4:4,34:36", "--frames", "0..10", "--out"])
        .arg(dir.join("too-deep"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("region depths 34-36 mm: the recording holds 19.0-33.2 mm"), "{stderr}");
    assert!(!dir.join("too-deep").exists(), "a refused reconstruction writes nothing");

    // No bubble truth (a real recording): the chain runs, the scores and
    // the true tracks are left out with a note.
    std::fs::rename(run.run_dir.join("truth-bubbles.csv"), dir.join("bubbles-aside.csv")).unwrap();
    let o = reconstruct_10("no-truth", &["--threads", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let n = &serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["report"];
    assert!(n["truth_note"].as_str().unwrap().contains("no simulator truth"), "{n}");
    for f in ["jaccard", "tracked", "true_tracks", "fsc_true_tracks", "tracks_following_one_bubble", "track_points_on_main_bubble"] {
        assert!(n[f].is_null(), "{f}: {n}");
    }
    assert_eq!(n["frames_evaluated"].as_u64(), Some(10), "{n}");
    assert!(run.shm_leftovers().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `supervisor sweep` on a sweep file written into `dir`; its exit code and stderr.
fn sweep(dir: &std::path::Path, text: &str, extra: &[&str]) -> (i32, String) {
    let file = dir.join("sweep.toml");
    std::fs::write(&file, text).unwrap();
    let o = Command::new(bin_dir().join("supervisor")).arg("sweep").arg(&file).args(extra).output().unwrap();
    (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn the_papers_comparison_is_one_resumable_sweep() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("ulm-comparison");
    let out = dir.join("out");
    let out_arg = out.to_str().unwrap();
    // The paper's comparison in miniature: the AM sequence, the stage
    // carrying the phantom 8 mm sideways at 5 mm/s, recorded with tracking
    // on and off (the same seed: the same bubbles and motion).
    let run = |name: &str, extra: &str| {
        format!(
            "[[runs]]\nname = \"{name}\"\nset = [\"run.duration_s=2.5\", \"sequence.kind=am\", \"sequence.receive_start_mm=19\", \"sequence.depth_mm=31\", \"run.time_scale=1.5\", \"run.seed=5\", \"phantom.bubbles_per_ml=1e4\", \"motion.profile=constant\", \"motion.direction=lateral\", \"motion.range_mm=8\", \"motion.speed_mm_s=5\", \"motion.start_delay_s=0.3\"{extra}]\n\n"
        )
    };
    let reconstruct = r#"reconstruct = ["--region=-4:4,-4:4,26.2:27.8", "--every", "4", "--localiser", "gaussian", "--chunk-frames", "16", "--threads", "2"]"#;
    let head = format!(
        "[sweep]\nname = \"comparison\"\npipeline = \"{}\"\n\n{}{}",
        repo().join("pipelines/demo.toml").display(),
        run("on", ""),
        run("off", ", \"tracking.enabled=false\"")
    );
    let maps = format!(
        "[[maps]]\nname = \"on\"\nrun = \"on\"\n{reconstruct}\nalso_until_s = [1.0]\npaper = \"56.5 um\"\n\n[[maps]]\nname = \"off-corrected\"\nrun = \"off\"\n{reconstruct}\n\n[[maps]]\nname = \"off-gated\"\nrun = \"off\"\nchunks_of = \"off-corrected\"\ngate = true\nalso_until_s = [1.5]\n"
    );

    // Bad maps are refused before anything runs, each with what to change.
    for (bad, says) in [
        (maps.replace("run = \"on\"", "run = \"onn\""), "run \"onn\" is not among the sweep's [[runs]]"),
        (maps.replace("\"--every\", \"4\"", "\"--every\", \"0\""), "--every (0)"),
        (maps.replace("\"gaussian\"", "\"guassian\""), "guassian"),
        (maps.replace("chunks_of = \"off-corrected\"", &format!("chunks_of = \"off-corrected\"\n{reconstruct}")), "either reconstruct options or chunks_of"),
        (maps.replace("chunks_of = \"off-corrected\"", "chunks_of = \"on\""), "the chunks must be the same recording's"),
        (maps.replace("also_until_s = [1.0]", "also_until_s = [-1.0]"), "also_until_s -1"),
        (maps.replace("name = \"off-gated\"", "name = \"on-1s\""), "two [[maps]] outputs would be named \"on-1s\""),
        (maps.replace("\"--threads\", \"2\"", "\"--threads\", \"2\", \"--out\", \"x\""), "--out: the sweep gives that option itself"),
        (maps.replace("gate = true", "gate = true\nmap_options = [\"--until-s=3\"]"), "--until-s=3: the sweep gives that option itself (also_until_s)"),
    ] {
        let (code, stderr) = sweep(&dir, &format!("{head}{bad}"), &["--out", out_arg]);
        assert_eq!(code, 2, "{stderr}");
        assert!(stderr.contains(says), "expected {says:?} in: {stderr}");
        assert!(!out.exists(), "a refused sweep writes nothing");
    }
    let (code, stderr) = sweep(
        &dir,
        &format!("{head}{maps}").replace(", \"run.seed=5\", \"phantom", ", \"run.seed=5\", \"record.enabled=false\", \"phantom"),
        &["--out", out_arg],
    );
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("records no AM channel data"), "{stderr}");

    let (code, stderr) = sweep(&dir, &format!("{head}{maps}"), &["--out", out_arg]);
    assert_eq!(code, 0, "{stderr}");
    let report = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join("maps").join(name).join("report.json")).unwrap_or_else(|e| panic!("maps {name}: {e}\n{stderr}")))
            .unwrap()
    };
    let (on, corrected, gated, first) = (report("on"), report("off-corrected"), report("off-gated"), report("on-1s"));
    let n = |r: &serde_json::Value, k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k}: {r}"));
    let motion_um = |r: &serde_json::Value| (0..3).map(|a| r["motion_error_rms_um"][a].as_f64().unwrap()).fold(0.0, f64::max);
    eprintln!(
        "comparison: frames in maps on {} of {}, off {} of {}, gated {}; worst motion error on {:.1} um, off {:.1} um, gated {:.1} um; FSC {} / {} / {}",
        n(&on, "frames_in_maps"),
        n(&on, "frames_evaluated"),
        n(&corrected, "frames_in_maps"),
        n(&corrected, "frames_evaluated"),
        n(&gated, "frames_in_maps"),
        motion_um(&on),
        motion_um(&corrected),
        motion_um(&gated),
        on["fsc_resolution"],
        corrected["fsc_resolution"],
        gated["fsc_resolution"]
    );
    // Tracking on keeps (nearly) every frame, its motion within a few um
    // (measured: every frame, 3.1 um at worst).
    assert!(n(&on, "frames_in_maps") as f64 >= 0.95 * n(&on, "frames_evaluated") as f64, "{on}");
    assert!(motion_um(&on) < 10.0, "{on}");
    // Off, the landmark leaves the probe's footprint: those frames' motion
    // is not trusted and their bubbles stay out of the maps; the rest are
    // placed within tens of um (those near the footprint's edge err most;
    // the error is over the frames in the maps).
    assert!(n(&corrected, "frames_in_maps") < n(&corrected, "frames_evaluated"), "{corrected}");
    assert!(motion_um(&corrected) < 50.0, "{corrected}");
    // The gate comes from the same chunks: the same frames evaluated, fewer kept.
    assert_eq!(n(&gated, "frames_evaluated"), n(&corrected, "frames_evaluated"));
    assert!(n(&gated, "frames_gated_out") > 0 && n(&gated, "frames_in_maps") <= n(&corrected, "frames_in_maps"), "{gated}");
    // The first second: frames 0, 4, ... 84 on the scanner's clock (85
    // volumes a second, frames 0 to 84; 22 unless the recorder dropped
    // one), though the run went 1.5 times slower than real time.
    let motion_csv = std::fs::read_to_string(out.join("maps/on/motion.csv")).unwrap();
    let in_first_second = motion_csv.lines().skip(1).filter(|l| l.split(',').next().unwrap().parse::<u64>().unwrap() < 85).count() as u64;
    assert!(in_first_second >= 20, "{motion_csv}");
    assert_eq!((n(&first, "frames_evaluated"), first["until_s"].as_f64()), (in_first_second, Some(1.0)), "{first}");
    for r in [&on, &corrected, &gated, &first] {
        assert!(r["fsc_resolution"].is_string() && r["fsc_true_tracks_resolution"].is_string(), "{r}");
    }

    // The results: a row per set of maps, the length table, the figure.
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    let (e, m) = (|r: &serde_json::Value| n(r, "frames_evaluated"), |r: &serde_json::Value| n(r, "frames_in_maps"));
    for row in [
        format!("| on | on | on | {} | {} |", e(&on), m(&on)),
        format!("| off-corrected | off | off | {} | {} |", e(&corrected), m(&corrected)),
        format!("| off-gated | off | off, gated | {} | {} |", e(&gated), m(&gated)),
        format!("| on | 1 | {} |", m(&first)),
        format!("| on | all | {} |", m(&on)),
    ] {
        assert!(md.contains(&row), "{row:?} missing from:\n{md}");
    }
    assert!(md.contains("56.5 um"), "the paper's figure beside: {md}");
    let csv = std::fs::read_to_string(out.join("maps.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5, "{csv}");
    // A cut of gated maps comes from the chunks they were gated from.
    let gated_first = report("off-gated-1_5s");
    assert!(n(&gated_first, "frames_evaluated") < n(&gated, "frames_evaluated") && gated_first["until_s"].as_f64() == Some(1.5), "{gated_first}");
    let png = std::fs::read(out.join("maps/compare/compare-density.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 1000);
    let index = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(index.contains("href=\"maps/off-gated/index.html\"") && index.contains("data:image/png;base64,"), "index.html");

    // Killed part way: a resumed sweep keeps the recordings and the maps
    // made, and makes only what is missing, the same as before: here a
    // reconstruction cut short (its report and a chunk gone) and a set of
    // maps never finished; what was merged from the chunks made again is
    // made again too.
    let kept = std::fs::metadata(out.join("maps/off-corrected/report.json")).unwrap().modified().unwrap();
    for file in ["on/report.json", "on/chunks/c000001.json", "off-gated/report.json"] {
        std::fs::remove_file(out.join("maps").join(file)).unwrap();
    }
    let (code, stderr) = sweep(&dir, &format!("{head}{maps}"), &["--out", out_arg, "--resume"]);
    assert_eq!(code, 0, "{stderr}");
    for says in [
        "on completed before, kept",
        "off completed before, kept",
        "on: ulm reconstruct",
        "on-1s: made before with other options or chunks: moved to",
        "on-1s: ulm merge",
        "off-corrected: made before, kept",
        "off-gated: ulm merge",
        "off-gated-1_5s: made before, kept",
    ] {
        assert!(stderr.contains(says), "expected {says:?} in: {stderr}");
    }
    assert_eq!(std::fs::metadata(out.join("maps/off-corrected/report.json")).unwrap().modified().unwrap(), kept);
    for (before, again) in [(&gated, report("off-gated")), (&on, report("on"))] {
        for k in ["frames_in_maps", "frames_gated_out", "localisations", "fsc_resolution_um"] {
            assert_eq!(again[k], before[k], "{k}");
        }
    }
    // Other options: the earlier maps are moved aside, never deleted.
    let changed = format!("{head}{maps}").replace("also_until_s = [1.5]", "also_until_s = [1.5]\nmap_options = [\"--track-smoothing\", \"3\"]");
    let (code, stderr) = sweep(&dir, &changed, &["--out", out_arg, "--resume"]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stderr.contains("off-gated: made before with other options or chunks: moved to"), "{stderr}");
    let aside = std::fs::read_dir(out.join("maps"))
        .unwrap()
        .flatten()
        .filter(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with("off-gated") && n.contains(".stale-")
        })
        .count();
    assert_eq!(aside, 2, "off-gated and its cut, each kept aside once");
    for r in ["on", "off"] {
        assert!(Run { code: 0, stderr: String::new(), run_dir: out.join(r) }.shm_leftovers().is_empty());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_sweep_file_in_the_repository_checks() {
    let mut checked = 0;
    for entry in std::fs::read_dir(repo().join("pipelines")).unwrap() {
        let path = entry.unwrap().path();
        let is_sweep =
            path.extension().is_some_and(|e| e == "toml") && std::fs::read_to_string(&path).unwrap().lines().any(|l| l.trim_start().starts_with("[[runs]]"));
        if !is_sweep {
            continue;
        }
        let o = Command::new(bin_dir().join("supervisor")).arg("sweep").arg("--check").arg(&path).output().unwrap();
        assert!(o.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&o.stderr));
        checked += 1;
    }
    assert!(checked >= 2, "the paper's protocol and its ULM comparison");
}
