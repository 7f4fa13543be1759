//! The pipeline file's fixtures, valid and invalid, by name: each invalid
//! one must be refused with the file, the key and what is expected.

use std::path::PathBuf;
use supervisor::pipeline::{LoadError, Override, load};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn refused(name: &str) -> String {
    let e = load(&fixture(name), &[]).expect_err(name);
    let text = e.to_string();
    assert!(text.contains(name), "{name}: the error must name the file: {text}");
    text
}

#[test]
fn valid_fixtures_load() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap().to_string_lossy().starts_with("valid-") {
            load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 3);
}

#[test]
fn an_unknown_key_is_named_with_its_line() {
    let e = refused("invalid-unknown-key.toml");
    assert!(e.contains("sped_mm_s") && e.contains("line 3"), "{e}");
}

#[test]
fn an_unknown_stage_is_named() {
    let e = refused("invalid-unknown-stage.toml");
    assert!(e.contains("beamformer") && e.contains("robot-sim"), "{e}");
}

#[test]
fn a_profile_beyond_the_stage_limit_is_refused_before_the_run() {
    let e = refused("invalid-speed-above-stage-limit.toml");
    assert!(e.contains("line 3: motion.speed_mm_s = 45") && e.contains("max_speed_mm_s"), "{e}");
}

#[test]
fn syntax_and_type_errors_carry_the_line() {
    let e = refused("invalid-syntax.toml");
    assert!(e.contains("line 2"), "{e}");
    let e = refused("invalid-wrong-type.toml");
    assert!(e.contains("line 2") && e.contains("enabled"), "{e}");
}

#[test]
fn rule_breaks_say_what_is_expected() {
    let e = refused("invalid-direction.toml");
    assert!(e.contains("motion.direction") && e.contains("lateral"), "{e}");
    let e = refused("invalid-rate-too-high-for-depth.toml");
    assert!(e.contains("sequence.volume_rate_hz") && e.contains("at most"), "{e}");
}

#[test]
fn overrides_are_checked_like_the_file() {
    let p = fixture("valid-minimal.toml");
    let e = load(&p, &[Override::parse("motion.speed_mm_s=-2").unwrap()]).unwrap_err();
    assert!(matches!(e, LoadError::Invalid { .. }));
    assert!(e.to_string().contains("--set motion.speed_mm_s=-2"), "{e}");
    let e = load(&p, &[Override::parse("motoin.speed_mm_s=2").unwrap()]).unwrap_err().to_string();
    assert!(e.contains("motoin") && e.contains("motion"), "{e}");
    let ok = load(&p, &[Override::parse("tracking.enabled=false").unwrap(), Override::parse("motion.direction=[0, 1, 0]").unwrap()]).unwrap();
    assert!(!ok.tracking.enabled);
}

#[test]
fn a_missing_or_inconsistent_safety_section_is_refused() {
    let e = refused("invalid-no-safety.toml");
    assert!(e.contains("no [safety] section") && e.contains("pipelines/demo.toml"), "{e}");
    let e = refused("invalid-safety-beyond-the-arm.toml");
    assert!(e.contains("line 3: safety.workspace_half_mm[1] = 300") && e.contains("reach"), "{e}");
    assert!(e.contains("line 4: safety.max_speed_mm_s = 80") && e.contains("robot.max_speed_mm_s"), "{e}");
}
