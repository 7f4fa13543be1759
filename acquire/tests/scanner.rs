//! The scanner as a whole: planned from a pipeline, frames carry the truth
//! the stage and the probe pose imply.

use acquire::Scanner;
use wire::config::Pipeline;
use wire::{Pose, WorldMm};

#[test]
fn the_truth_follows_the_stage_and_the_probe() {
    let cfg = Pipeline::default();
    let mut scanner = Scanner::plan(&cfg).unwrap();
    let mut rf = vec![0i16; scanner.frame_len()];
    let start = cfg.phantom.landmark_position_mm;
    // At rest, probe at its start: the landmark where the phantom puts it.
    let t = scanner.acquire(0, 0.0, &Pose::at(WorldMm::ZERO), WorldMm::ZERO, &mut rf).unwrap();
    assert_eq!(t.stage_moving, 0);
    for a in 0..3 {
        assert!((t.target_probe.0[a] - start[a]).abs() < 1e-9);
    }
    // Mid-leg, the stage has carried it laterally; a probe that followed it
    // by 3 mm sees it 3 mm nearer its start.
    let t_s = 1.0 + 2.0;
    let stage = scanner.stage.displacement(t_s);
    let t = scanner.acquire(1, t_s, &Pose::at(WorldMm([3.0, 0.0, 0.0])), WorldMm::ZERO, &mut rf).unwrap();
    assert_eq!(t.stage_moving, 1);
    assert!(stage.0[0] > 5.0);
    assert!((t.target_probe.0[0] - (start[0] + stage.0[0] - 3.0)).abs() < 1e-9);
    // The frame holds echoes, not silence.
    assert!(rf.iter().map(|v| v.unsigned_abs() as u64).max().unwrap() > 1000);
}

#[test]
fn a_buffer_of_the_wrong_size_is_refused() {
    let mut scanner = Scanner::plan(&Pipeline::default()).unwrap();
    let mut rf = vec![0i16; 10];
    let e = scanner.acquire(0, 0.0, &Pose::at(WorldMm::ZERO), WorldMm::ZERO, &mut rf).unwrap_err();
    assert!(e.to_string().contains("the sequence needs"), "{e}");
}
