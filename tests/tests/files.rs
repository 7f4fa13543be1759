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
        assert_eq!(out["dims"], serde_json::json!([40, 40, 31]));
    }
    // The file says where its voxels are.
    let vol = formats::read_nifti(&v0).unwrap();
    assert_eq!(vol.dims, [40, 40, 31]);
    assert!((vol.spacing_mm[0] - 0.3).abs() < 1e-5 && (vol.spacing_mm[2] - 0.4).abs() < 1e-6, "{:?}", vol.spacing_mm);
    assert!((vol.origin_mm[2] - 19.0).abs() < 0.05, "{:?}", vol.origin_mm);
    // The landmark (a 1 mm ball at 0, 0, 25 mm) is where the file says: bright
    // against the volume's median there.
    let mut sorted = vol.data.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let (mut sum, mut n) = (0.0f64, 0);
    for (i, v) in vol.data.iter().enumerate() {
        // z fastest.
        let (z, y, x) = (i % 31, i / 31 % 40, i / (31 * 40));
        let p = [vol.origin_mm[0] + x as f64 * vol.spacing_mm[0], vol.origin_mm[1] + y as f64 * vol.spacing_mm[1], vol.origin_mm[2] + z as f64 * vol.spacing_mm[2] - 25.0];
        if p.iter().map(|c| c * c).sum::<f64>() < 0.5 * 0.5 {
            sum += *v as f64;
            n += 1;
        }
    }
    assert!(n > 0 && sum / n as f64 > 10.0 * median as f64, "the landmark's voxels average {} against a median of {median}", sum / n.max(1) as f64);
    // Amplitude-modulation contrast of the same frame: the (linear) ball
    // cancels, the bubbles in the channels below it stay.
    let am = dir.join("am.nii");
    let (code, _, err) = tool("beamform", &["volume", "--rf", s(&rf0), "--sequence", s(&seq), "--grid", "tracking:0,0,25", "--contrast", "am", "--out", s(&am)]);
    assert_eq!(code, 0, "{err}");
    let am = formats::read_nifti(&am).unwrap();
    let peak = |v: &formats::Volume, near: [f64; 3], r: f64| {
        v.data.iter().enumerate().filter(|(i, _)| {
            let (z, y, x) = (i % 31, i / 31 % 40, i / (31 * 40));
            let p = [v.origin_mm[0] + x as f64 * v.spacing_mm[0], v.origin_mm[1] + y as f64 * v.spacing_mm[1], v.origin_mm[2] + z as f64 * v.spacing_mm[2]];
            (0..3).map(|a| (p[a] - near[a]).powi(2)).sum::<f64>() < r * r
        }).map(|(_, v)| *v).fold(0f32, f32::max)
    };
    let (ball_b, ball_am) = (peak(&vol, [0.0, 0.0, 25.0], 0.6), peak(&am, [0.0, 0.0, 25.0], 0.6));
    assert!(ball_am < 0.1 * ball_b, "the ball is cancelled: {ball_am} in contrast against {ball_b} in B-mode");
    let bubbles = am.data.iter().cloned().fold(0f32, f32::max);
    assert!(bubbles > 5.0 * ball_am, "the bubbles stay: brightest contrast voxel {bubbles}, the ball {ball_am}");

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
fn bad_files_and_grids_get_a_clear_error() {
    let dir = scratch_dir("files-bad");
    let (rf, seq) = (dir.join("rf.npy"), dir.join("sequence.json"));
    assert_eq!(tool("acquire", &["frame", "--out", s(&rf), "--sequence-out", s(&seq)]).0, 0);
    let not_a_sequence = dir.join("not-a-sequence.json");
    std::fs::write(&not_a_sequence, "{\"probe\": 3}").unwrap();
    let short = dir.join("short.npy");
    formats::write_npy_i16(&short, &vec![0i16; 1024 * 100], &[1, 1024, 100]).unwrap();
    let cases: [(&[&str], &str); 5] = [
        (&["volume", "--rf", s(&rf), "--sequence", s(&seq), "--contrast", "doppler", "--out", "x.nii"], "--contrast \"doppler\""),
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
    assert!(r["cold_median_ms"].as_f64().unwrap() > 0.0);
    let (code, b, err) = tool("beamform", &["bench"]);
    assert_eq!(code, 0, "{err}");
    for case in ["coarse_tracking_cube", "full_view", "fine_0.1mm"] {
        assert!(b[case]["median_ms"].as_f64().unwrap() > 0.0, "{case}: {b}");
        assert!(b[case]["voxel_channels_per_s"].as_f64().unwrap() > 1e7, "{case}: {b}");
    }
    assert_eq!(b["fine_0.1mm"]["spacing_mm"], serde_json::json!([0.1, 0.1, 0.1]));
}
