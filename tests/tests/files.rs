//! The beamformer and the registration on their own, from files, as a
//! researcher uses them: channel data as NumPy, volumes as NIfTI.

use std::path::Path;
use std::process::Command;
use tests::{bin_dir, scratch_dir};

/// Runs one of the binaries; its exit code, stdout parsed as JSON (when it
/// is), stderr.
fn tool(bin: &str, args: &[&str]) -> (i32, serde_json::Value, String) {
    let out = Command::new(bin_dir().join(bin)).args(args).output().unwrap();
    let json = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (out.status.code().unwrap_or(-1), json, String::from_utf8_lossy(&out.stderr).into_owned())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_frame_from_numpy_beamforms_to_nifti_and_two_volumes_register_to_their_shift() {
    let dir = scratch_dir("files");
    let (rf0, rf1, seq) = (dir.join("rf0.npy"), dir.join("rf1.npy"), dir.join("sequence.json"));
    let (code, frame, err) = tool("acquire", &["frame", "--out", s(&rf0), "--sequence-out", s(&seq)]);
    assert_eq!(code, 0, "{err}");
    // The paper's sequence: 12 receive events of 256 channels.
    assert_eq!(frame["shape"], serde_json::json!([12, 256, 1856]));
    // The probe 0.4 mm to the side and 0.2 mm deeper: the landmark moves the other way.
    let (code, _, err) = tool("acquire", &["frame", "--out", s(&rf1), "--sequence-out", s(&dir.join("seq1.json")), "--probe-offset-mm", "0.4,0,0.2"]);
    assert_eq!(code, 0, "{err}");
    let (v0, v1) = (dir.join("v0.nii"), dir.join("v1.nii.gz"));
    for (rf, v) in [(&rf0, &v0), (&rf1, &v1)] {
        let (code, out, err) = tool("beamform", &["volume", "--rf", s(rf), "--sequence", s(&seq), "--grid", "tracking:0,0,25", "--out", s(v)]);
        assert_eq!(code, 0, "{err}");
        assert_eq!(out["dims"], serde_json::json!([24, 24, 18]));
    }
    // The file says where its voxels are.
    let vol = formats::read_nifti(&v0).unwrap();
    assert_eq!(vol.dims, [24, 24, 18]);
    assert!((vol.spacing_mm[0] - 0.3).abs() < 1e-5 && (vol.spacing_mm[2] - 0.4).abs() < 1e-6, "{:?}", vol.spacing_mm);
    assert!((vol.origin_mm[2] - 21.6).abs() < 0.05, "{:?}", vol.origin_mm);
    // The landmark (a 1 mm ball at 0, 0, 25 mm) is where the file says: bright
    // against the volume's median there.
    let mut sorted = vol.data.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let (mut sum, mut n) = (0.0f64, 0);
    for (i, v) in vol.data.iter().enumerate() {
        // z fastest.
        let (z, y, x) = (i % 18, i / 18 % 24, i / (18 * 24));
        let p = [
            vol.origin_mm[0] + x as f64 * vol.spacing_mm[0],
            vol.origin_mm[1] + y as f64 * vol.spacing_mm[1],
            vol.origin_mm[2] + z as f64 * vol.spacing_mm[2] - 25.0,
        ];
        if p.iter().map(|c| c * c).sum::<f64>() < 0.5 * 0.5 {
            sum += *v as f64;
            n += 1;
        }
    }
    assert!(n > 0 && sum / n as f64 > 10.0 * median as f64, "the landmark's voxels average {} against a median of {median}", sum / n.max(1) as f64);
    // Amplitude-modulation contrast of the same frame: the (linear) ball
    // cancels, the bubbles in the channels below it stay.
    let am = dir.join("am.nii");
    let (code, _, err) =
        tool("beamform", &["volume", "--rf", s(&rf0), "--sequence", s(&seq), "--grid", "tracking:0,0,25", "--contrast", "am", "--out", s(&am)]);
    assert_eq!(code, 0, "{err}");
    let am = formats::read_nifti(&am).unwrap();
    let peak = |v: &formats::Volume, near: [f64; 3], r: f64| {
        v.data
            .iter()
            .enumerate()
            .filter(|(i, _)| {
                let (z, y, x) = (i % 18, i / 18 % 24, i / (18 * 24));
                let p = [v.origin_mm[0] + x as f64 * v.spacing_mm[0], v.origin_mm[1] + y as f64 * v.spacing_mm[1], v.origin_mm[2] + z as f64 * v.spacing_mm[2]];
                (0..3).map(|a| (p[a] - near[a]).powi(2)).sum::<f64>() < r * r
            })
            .map(|(_, v)| *v)
            .fold(0f32, f32::max)
    };
    let (ball_b, ball_am) = (peak(&vol, [0.0, 0.0, 25.0], 0.6), peak(&am, [0.0, 0.0, 25.0], 0.6));
    assert!(ball_am < 0.1 * ball_b, "the ball is cancelled: {ball_am} in contrast against {ball_b} in B-mode");
    let bubbles = am.data.iter().cloned().fold(0f32, f32::max);
    assert!(bubbles > 5.0 * ball_am, "the bubbles stay: brightest contrast voxel {bubbles}, the ball {ball_am}");
    // The complex image of a fine volume, for NumPy: complex64 (x, y, z),
    // whose magnitude is the DAS volume.
    let (fine, iq, mag) = ("-0.6:0.6,-0.6:0.6,26.4:27.2@0.1", dir.join("am-iq.npy"), dir.join("am-das.nii"));
    let common = ["volume", "--rf", s(&rf0), "--sequence", s(&seq), "--grid", fine, "--contrast", "am", "--beamformer", "das", "--kernel", "portable"];
    let (code, out, err) = tool("beamform", &[&common[..], &["--complex", "--out", s(&iq)]].concat());
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = tool("beamform", &[&common[..], &["--out", s(&mag)]].concat());
    assert_eq!(code, 0, "{err}");
    let (values, shape) = formats::read_npy_iq(&iq).unwrap();
    assert_eq!((shape, &out["dims"], &out["beamformer"]), (vec![12, 12, 9], &serde_json::json!([12, 12, 9]), &serde_json::json!("complex delay-and-sum")));
    let mag = formats::read_nifti(&mag).unwrap();
    let peak = mag.data.iter().cloned().fold(0f32, f32::max);
    let worst = mag.data.iter().zip(values.chunks_exact(2)).map(|(m, c)| (m - c[0].hypot(c[1])).abs()).fold(0f32, f32::max);
    assert!(peak > 0.0 && worst <= 1e-4 * peak, "|complex| off the DAS volume by {worst} (peak {peak})");
    // Complex voxels go to NumPy, and the lattice kernel has none.
    let (code, _, err) = tool("beamform", &[&common[..], &["--complex", "--out", s(&dir.join("x.nii"))]].concat());
    assert!(code != 0 && err.contains("name a .npy file"), "{err}");
    let (code, _, err) = tool("beamform", &["volume", "--rf", s(&rf0), "--sequence", s(&seq), "--grid", "tracking:0,0,25", "--complex", "--out", s(&iq)]);
    assert!(code != 0 && err.contains("complex voxels"), "{err}");

    let (code, pair, err) = tool("register", &["pair", "--fixed", s(&v0), "--moving", s(&v1)]);
    assert_eq!(code, 0, "{err}");
    let d: Vec<f64> = pair["displacement_mm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    for (got, want) in d.iter().zip([-0.4, 0.0, -0.2]) {
        assert!((got - want).abs() < 0.03, "displacement {d:?} mm, expected [-0.4, 0, -0.2]");
    }
    assert!(pair["confidence"].as_f64().unwrap() > 0.9, "{pair}");
    // The paper's regular-step gradient descent and Levenberg-Marquardt on
    // the same pair agree.
    for method in ["rsgd", "lm"] {
        let (code, other, err) = tool("register", &["pair", "--fixed", s(&v0), "--moving", s(&v1), "--method", method]);
        assert_eq!(code, 0, "{err}");
        let r: Vec<f64> = other["displacement_mm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        for (got, want) in r.iter().zip(&d) {
            assert!((got - want).abs() < 0.05, "{method} {r:?} mm against the tracker's {d:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn iq_channel_data_and_the_cov_beamformer_from_files() {
    let dir = scratch_dir("files-iq");
    let (rf, seq_path) = (dir.join("rf.npy"), dir.join("sequence.json"));
    assert_eq!(tool("acquire", &["frame", "--out", s(&rf), "--sequence-out", s(&seq_path)]).0, 0);
    // IQ as a scanner would give it: demodulated at fc, kept at 2 fc.
    let seq: wire::sequence::SequenceDescriptor = serde_json::from_str(&std::fs::read_to_string(&seq_path).unwrap()).unwrap();
    let (data, _) = formats::read_npy_i16(&rf).unwrap();
    let fc = seq.probe.centre_frequency_hz;
    let (iq_seq, iq) = beamform::analytic::demodulate(&seq, &data, fc, 2);
    let (iq_path, iq_seq_path) = (dir.join("iq.npy"), dir.join("iq-sequence.json"));
    formats::write_npy_iq(&iq_path, &iq, &[iq_seq.events.len(), iq_seq.n_channels as usize, iq_seq.n_samples as usize]).unwrap();
    std::fs::write(&iq_seq_path, serde_json::to_string(&iq_seq).unwrap()).unwrap();
    let (from_rf, from_iq, cov) = (dir.join("rf.nii"), dir.join("iq.nii"), dir.join("cov.nii"));
    let fc_arg = format!("{fc}");
    for (args, out) in [
        (vec!["--rf", s(&rf), "--sequence", s(&seq_path)], &from_rf),
        (vec!["--iq", s(&iq_path), "--demodulation-hz", &fc_arg, "--sequence", s(&iq_seq_path)], &from_iq),
        (vec!["--rf", s(&rf), "--sequence", s(&seq_path), "--beamformer", "cov"], &cov),
    ] {
        let mut all = vec!["volume", "--grid", "tracking:0,0,25", "--out", s(out)];
        all.extend(args);
        let (code, json, err) = tool("beamform", &all);
        assert_eq!(code, 0, "{all:?}: {err}");
        assert_eq!(json["dims"], serde_json::json!([24, 24, 18]));
    }
    let (a, b, c) = (formats::read_nifti(&from_rf).unwrap(), formats::read_nifti(&from_iq).unwrap(), formats::read_nifti(&cov).unwrap());
    let correlation = |x: &[f32], y: &[f32]| {
        let n = x.len() as f64;
        let (mx, my) = (x.iter().map(|&v| v as f64).sum::<f64>() / n, y.iter().map(|&v| v as f64).sum::<f64>() / n);
        let (mut xy, mut xx, mut yy) = (0.0, 0.0, 0.0);
        for (&p, &q) in x.iter().zip(y) {
            let (p, q) = (p as f64 - mx, q as f64 - my);
            (xy, xx, yy) = (xy + p * q, xx + p * p, yy + q * q);
        }
        xy / (xx * yy).sqrt()
    };
    assert!(correlation(&a.data, &b.data) > 0.98, "IQ against RF: {}", correlation(&a.data, &b.data));
    // CoV keeps the landmark where DAS has it and darkens the speckle around it.
    let argmax = |v: &[f32]| v.iter().enumerate().max_by(|p, q| p.1.total_cmp(q.1)).unwrap().0;
    // (Within a voxel: the landmark's peak is a 1 mm ball over 0.3-0.4 mm voxels.)
    let at = |i: usize| [i / (a.dims[2] * a.dims[1]), i / a.dims[2] % a.dims[1], i % a.dims[2]];
    let (peak_das, peak_cov) = (at(argmax(&a.data)), at(argmax(&c.data)));
    assert!((0..3).all(|k| peak_das[k].abs_diff(peak_cov[k]) <= 1), "DAS peaks at voxel {peak_das:?}, CoV at {peak_cov:?}");
    let median_of_peak = |v: &[f32]| {
        let mut s = v.to_vec();
        s.sort_by(f32::total_cmp);
        s[s.len() / 2] / s[s.len() - 1]
    };
    assert!(median_of_peak(&c.data) < 0.3 * median_of_peak(&a.data), "median against peak: CoV {}, DAS {}", median_of_peak(&c.data), median_of_peak(&a.data));
    // IQ without its demodulation frequency, or both forms at once: refused.
    let (code, _, err) = tool("beamform", &["volume", "--iq", s(&iq_path), "--sequence", s(&iq_seq_path), "--out", "x.nii"]);
    assert_eq!(code, 2);
    assert!(err.contains("--demodulation-hz"), "{err}");
    let (code, _, err) = tool("beamform", &["volume", "--iq", s(&iq_path), "--demodulation-hz", &fc_arg, "--sequence", s(&seq_path), "--out", "x.nii"]);
    assert_eq!(code, 2);
    assert!(err.contains("but the sequence reads [12, 256, 1856]"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_files_and_grids_get_a_clear_error() {
    let dir = scratch_dir("files-bad");
    let (rf, seq) = (dir.join("rf.npy"), dir.join("sequence.json"));
    assert_eq!(tool("acquire", &["frame", "--out", s(&rf), "--sequence-out", s(&seq)]).0, 0);
    let not_a_sequence = dir.join("not-a-sequence.json");
    std::fs::write(&not_a_sequence, "{\"probe\": 3}").unwrap();
    let short = dir.join("short.npy");
    formats::write_npy_i16(&short, &vec![0i16; 1024 * 100], &[1, 1024, 100]).unwrap();
    let cases: [(&[&str], &str); 7] = [
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--contrast", "doppler", "--out", "x.nii"], "invalid value 'doppler' for '--contrast <CONTRAST>'"),
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--beamformer", "mv", "--out", "x.nii"], "[possible values: das, cov]"),
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--interpolation", "cubic", "--out", "x.nii"], "[possible values: linear, sinc]"),
        (&["volume", "--rf", s(&short), "--sequence", s(&seq), "--out", "x.nii"], "but the sequence reads [12, 256, 1856]"),
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--grid", "1:0,0:1,0:1@0.4", "--out", "x.nii"], "from low to high"),
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--grid", "0:1,0:1,0:1@0", "--out", "x.nii"], "spacing in [0.01, 5] mm"),
        (&["volume", "--rf", s(&rf), "--sequence", s(&not_a_sequence), "--out", "x.nii"], "not a sequence descriptor"),
    ];
    for (args, expect) in cases {
        let (code, _, err) = tool("beamform", args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(expect), "{args:?}: expected {expect:?} in {err}");
    }
    // Volumes on different grids are refused, not registered.
    let (a, b) = (dir.join("a.nii"), dir.join("b.nii"));
    assert_eq!(tool("beamform", &["volume", "--rf", s(&rf), "--sequence", s(&seq), "--grid", "tracking:0,0,25", "--out", s(&a)]).0, 0);
    assert_eq!(tool("beamform", &["volume", "--rf", s(&rf), "--sequence", s(&seq), "--grid", "-6:6,-6:6,19:31@0.4", "--out", s(&b)]).0, 0);
    let (code, _, err) = tool("register", &["pair", "--fixed", s(&a), "--moving", s(&b)]);
    assert_eq!(code, 2);
    assert!(err.contains("different grids"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_benches_print_their_figures_as_json() {
    let (code, r, err) = tool("register", &["bench"]);
    assert_eq!(code, 0, "{err}");
    assert!(r["error_rms_voxels"].as_f64().unwrap() <= 0.05, "{r}");
    assert!(r["capture_range_voxels"].as_array().unwrap().iter().all(|c| c.as_u64().unwrap() >= 8), "{r}");
    // Timings are the bench's to judge (docs/BENCHMARKS.md); here, that
    // they are there and finite.
    for key in ["cold_median_ms", "warm_median_ms"] {
        assert!(r[key].as_f64().is_some_and(f64::is_finite), "{key}: {r}");
    }
    let (code, b, err) = tool("beamform", &["bench"]);
    assert_eq!(code, 0, "{err}");
    for case in ["coarse_tracking_cube", "full_view", "fine_0.1mm"] {
        let c = &b[case];
        let (ms, rate) = (c["median_ms"].as_f64().unwrap(), c["voxel_channels_per_s"].as_f64().unwrap());
        // The rate is the grid's voxels times the aperture's elements per
        // second of the median run.
        let work = c["voxels"].as_f64().unwrap() * c["elements"].as_f64().unwrap();
        assert!(ms.is_finite() && (rate * ms * 1e-3 / work - 1.0).abs() < 1e-9, "{case}: {c}");
        assert!(c["elements"].as_u64().unwrap() <= b["elements"].as_u64().unwrap(), "{case}: {c}");
    }
    assert_eq!(b["fine_0.1mm"]["spacing_mm"], serde_json::json!([0.1, 0.1, 0.1]));
}
