//! The arm's protocol against hostile input: random bytes, valid requests
//! mutated byte by byte, numbers out of every range, messages too long.
//! The parser and the controller must answer each with a reply or an
//! error, never a panic, and nothing they accept may move the arm outside
//! its safe space or past its limits.

use robot::controller::ArmController;
use robot::protocol::{MAX_MESSAGE_BYTES, MessageReader, Reply, Request, SafeSpace};
use wire::config::Robot;
use wire::{Pose, WorldMm};

// Seeded, so a failure is reproducible from its seed.
use wire::rng::SplitMix64 as Rng;

/// Requests of every kind, rendered as the driver sends them.
fn valid_lines() -> Vec<String> {
    let p = Pose { position: WorldMm([1.5, -2.0, 0.5]), rotation_deg: [180.0, 0.0, 0.0] };
    let box_ = SafeSpace { min: WorldMm([-50.0, -50.0, -5.0]), max: WorldMm([50.0, 50.0, 5.0]) };
    [
        Request::ConnectToBox,
        Request::Electrify,
        Request::StartMaster,
        Request::GrpPowerOn,
        Request::GrpStop,
        Request::GrpReset,
        Request::MoveL(p),
        Request::SetPcsSafeSpaceLimit(box_),
        Request::SetPoseTrackingState { tracking: true },
        Request::SetUpdateTrackingPose(p),
        Request::SetPoseTrackingStopTimeOut { timeout_s: 0.5 },
        Request::ReadActPos,
        Request::ReadRobotState,
        Request::ReadCurFSM,
        Request::EStop,
    ]
    .iter()
    .map(Request::format)
    .collect()
}

/// Numbers a hostile peer would try.
const NASTY: [&str; 14] = ["NaN", "inf", "-inf", "1e309", "-1e309", "1e300", "-0", "", " ", "0x10", "1,2", "99999999999999999999999999", "1e-320", "+5"];

fn mutate(line: &str, rng: &mut Rng) -> Vec<u8> {
    let mut b = line.as_bytes().to_vec();
    match rng.below(6) {
        0 => {
            // Flip bytes.
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(b.len());
                b[i] = rng.next_u64() as u8;
            }
        }
        1 => b.truncate(rng.below(b.len())),
        2 => {
            // Replace one field with a nasty number.
            let text = String::from_utf8_lossy(&b).into_owned();
            let mut fields: Vec<&str> = text.split(',').collect();
            let i = rng.below(fields.len());
            fields[i] = NASTY[rng.below(NASTY.len())];
            b = fields.join(",").into_bytes();
        }
        3 => {
            // Duplicate a field (wrong argument count).
            let text = String::from_utf8_lossy(&b).into_owned();
            let mut fields: Vec<&str> = text.split(',').collect();
            let i = rng.below(fields.len());
            fields.insert(i, fields[i]);
            b = fields.join(",").into_bytes();
        }
        4 => b = (0..rng.below(200)).map(|_| rng.next_u64() as u8).collect(),
        _ => {
            // Another command's name with these arguments.
            let other = valid_lines()[rng.below(15)].clone();
            let name = other.split(',').next().unwrap().to_string();
            let text = String::from_utf8_lossy(&b).into_owned();
            let rest = text.split_once(',').map_or("", |(_, r)| r).to_string();
            b = format!("{name},{rest}").into_bytes();
        }
    }
    b
}

fn standby() -> ArmController {
    let mut c = ArmController::new(&Robot::default(), 0).unwrap();
    for r in [Request::ConnectToBox, Request::Electrify, Request::StartMaster, Request::GrpPowerOn] {
        assert!(matches!(c.handle(r), Reply::Ok { .. }));
    }
    let space = SafeSpace { min: WorldMm([-50.0, -50.0, -5.0]), max: WorldMm([50.0, 50.0, 5.0]) };
    assert!(matches!(c.handle(Request::SetPcsSafeSpaceLimit(space)), Reply::Ok { .. }));
    c
}

#[test]
fn hostile_input_is_refused_without_a_panic_and_never_moves_the_arm_out_of_bounds() {
    for seed in [0x007A_4DE5, 1, 2, 3, 4] {
        hostile_input_from(seed);
    }
}

fn hostile_input_from(seed: u64) {
    let mut rng = Rng::new(seed);
    let lines = valid_lines();
    let mut controller = standby();
    let space = SafeSpace { min: WorldMm([-50.0, -50.0, -5.0]), max: WorldMm([50.0, 50.0, 5.0]) };
    let (mut accepted, mut refused) = (0, 0);
    for case in 0..60_000 {
        let bytes = mutate(&lines[rng.below(lines.len())], &mut rng);
        // Through the framing, as a connection would deliver it.
        let mut framed = bytes.clone();
        framed.push(b';');
        let mut reader = MessageReader::new(&framed[..]);
        let message = match reader.read_message() {
            Ok(Some(m)) => m,
            Ok(None) | Err(_) => {
                refused += 1;
                continue;
            }
        };
        match Request::parse(&message) {
            Ok(request) => {
                // Whatever parses is well-formed: finite, and it renders back
                // to something that parses to the same request.
                assert_eq!(Request::parse(&request.format()).as_ref(), Ok(&request), "case {case}: {message:?}");
                // A stand-in that cuts power or faults the arm ends this
                // controller's usefulness; skip those, test the rest.
                if matches!(request, Request::PowerCut | Request::BlackOut | Request::SimFault { .. } | Request::EStop) {
                    continue;
                }
                let _ = controller.handle(request);
                accepted += 1;
                for _ in 0..5 {
                    controller.tick(1e-3);
                }
                let p = controller.actual_pose().position;
                assert!(space.contains(p), "seed {seed} case {case}: {message:?} moved the arm to {p:?}");
                assert!(controller.velocity_mm_s().norm() <= Robot::default().max_speed_mm_s + 1e-9, "case {case}: over speed");
            }
            Err(_) => refused += 1,
        }
    }
    assert!(accepted > 5_000 && refused > 20_000, "both paths exercised: {accepted} accepted, {refused} refused");
}

#[test]
fn oversized_and_endless_messages_are_refused() {
    let long = vec![b'1'; MAX_MESSAGE_BYTES * 4];
    let mut r = MessageReader::new(&long[..]);
    assert!(r.read_message().is_err(), "a message longer than the limit is an error, not a buffer that grows");
    let mut with_end = vec![b','; MAX_MESSAGE_BYTES + 1];
    with_end.push(b';');
    assert!(MessageReader::new(&with_end[..]).read_message().is_err());
    let many_args = format!("MoveL,0{},;", ",1".repeat(100));
    assert!(Request::parse(&many_args).is_err());
}
