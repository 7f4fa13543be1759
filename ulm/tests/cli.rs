//! The `ulm` binary's answers to bad arguments (the analyses themselves are
//! tested end to end on recorded runs in `tests/tests/ulm.rs`).

use std::process::Command;

fn ulm(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_ulm")).args(args).output().unwrap();
    (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn bad_arguments_get_a_clear_error() {
    let missing = std::env::temp_dir().join(format!("tandem-ulm-cli-{}", std::process::id()));
    let m = missing.to_str().unwrap();
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/../pipelines/demo.toml");
    for (args, expect) in [
        (vec!["residual", m], "a run folder holds rf.bin"),
        (vec!["localise", m, "--region", "1:0,0:1"], "expected X0:X1,Y0:Y1,Z0:Z1"),
        (vec!["localise", m, "--frames", "9..3"], "--frames"),
        (vec!["localise", m, "--localiser", "brightest"], "unknown localiser \"brightest\""),
        (vec!["reconstruct", m, "--beamformer", "mv"], "--beamformer"),
        (vec!["reconstruct", m, "--shard", "2/2"], "expected I/N with 0 <= I < N"),
        (vec!["merge", m, "--out", m], "not there; is"),
        (vec!["compare", m, "--out", m], "at least two reconstructions"),
        (vec!["reconstruct", m, "--map-voxel-mm", "x"], "invalid value"),
        (vec!["true-fsc", m, "--region=-1:1,-1:1,20:21"], "give a pipeline file or a run folder"),
        (vec!["true-fsc", demo, "--region=1:-1,-1:1,20:21"], "each range from low to high"),
        (vec!["true-fsc", demo, "--region=-1:1,-1:1,20:21", "--bubbles-per-ml=-3"], "must be a positive number"),
        (vec!["true-fsc", demo, "--region=-1:1,-1:1,20:21", "--every", "0"], "both must be positive"),
        (vec!["true-fsc", demo, "--region=-1:1,-1:1,20:21", "--map-voxel-mm", "0"], "--map-voxel-mm 0"),
        (vec!["true-fsc", demo, "--region=-1:1,-1:1,20:21"], "0 true tracks in the region"),
        (vec!["frobnicate"], "unrecognized subcommand"),
    ] {
        let (code, err) = ulm(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(expect), "{args:?}: expected {expect:?} in {err}");
    }
}
