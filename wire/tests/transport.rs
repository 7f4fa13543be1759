//! The contract's types cross a real iceoryx2 transport unchanged, under a
//! run's own prefix, and the run's shared memory can be removed afterwards.

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use wire::iox::{self, Transport};
use wire::messages::ShortName;
use wire::sequence::SequenceDescriptor;
use wire::{
    ControllerState, Grid, MotionEstimate, MotionStatus, Pose, ProbeMm, RfHeader, RobotTelemetry, SimTruth, VolumeHeader, VolumeKind, WorldMm, services,
};

fn transport() -> Transport {
    Transport::unique("wt", &std::env::temp_dir().join("tandem-iox-test"))
}

/// Removes a transport's shared memory even when the test fails.
struct Cleanup(Transport);

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = self.0.remove_leftovers();
    }
}

#[test]
fn headers_and_payloads_round_trip_through_shared_memory() {
    let t = transport();
    let _cleanup = Cleanup(t.clone());
    {
        let tx = t.node("producer").unwrap();
        let rx = t.node("consumer").unwrap();

        // RF: a header and an i16 slice, published into a loaned sample.
        let rf_pub =
            iox::rf_service(&tx).unwrap().publisher_builder().initial_max_slice_len(1000).allocation_strategy(AllocationStrategy::Static).create().unwrap();
        let rf_sub = iox::rf_service(&rx).unwrap().subscriber_builder().create().unwrap();
        let header = RfHeader {
            frame: 42,
            t_acq_ns: 123_456_789,
            t_published_ns: 123_999_999,
            sequence_id: 0xfeed,
            n_events: 1,
            n_channels: 10,
            n_samples: 100,
            skipped_deadlines: 3,
            probe_pose: Pose { position: WorldMm([1.0, -2.0, 3.5]), rotation_deg: [180.0, 0.0, 0.0] },
            truth: SimTruth { stage_mm: WorldMm([4.0, 0.0, 0.0]), target_probe: ProbeMm([0.1, 0.2, 25.0]), stage_moving: 1, _reserved: 0 },
        };
        let mut s = rf_pub.loan_slice_uninit(1000).unwrap();
        *s.user_header_mut() = header;
        s.write_from_fn(|i| i as i16 - 500).send().unwrap();
        let got = rf_sub.receive().unwrap().expect("an RF sample");
        assert_eq!(*got.user_header(), header);
        assert!(got.payload().iter().enumerate().all(|(i, &v)| v == i as i16 - 500));

        // Volumes.
        let grid = Grid::centred(ProbeMm([0.0, 0.0, 25.0]), [0.3, 0.3, 0.4], [4, 5, 6]);
        let v_pub = iox::volume_service(&tx).unwrap().publisher_builder().initial_max_slice_len(grid.len()).create().unwrap();
        let v_sub = iox::volume_service(&rx).unwrap().subscriber_builder().create().unwrap();
        let vh = VolumeHeader {
            frame: 42,
            t_acq_ns: 1,
            t_beamformed_ns: 2,
            probe_pose: header.probe_pose,
            grid,
            kind: VolumeKind::BMode as u32,
            grid_epoch: 1,
            beamformer: ShortName::new("das"),
            truth: header.truth,
        };
        let mut s = v_pub.loan_slice_uninit(grid.len()).unwrap();
        *s.user_header_mut() = vh;
        s.write_from_fn(|i| i as f32 * 0.5).send().unwrap();
        let got = v_sub.receive().unwrap().expect("a volume");
        assert_eq!(*got.user_header(), vh);
        assert_eq!(got.user_header().beamformer.as_str(), "das");
        assert_eq!(got.payload().len(), 120);

        // Fixed messages.
        let m_pub = iox::motion_service(&tx).unwrap().publisher_builder().create().unwrap();
        let m_sub = iox::motion_service(&rx).unwrap().subscriber_builder().create().unwrap();
        let m = MotionEstimate {
            frame: 42,
            displacement: ProbeMm([0.5, -0.25, 0.125]),
            confidence: 0.93,
            status: MotionStatus::Tracked as u32,
            ..Default::default()
        };
        m_pub.send_copy(m).unwrap();
        assert_eq!(*m_sub.receive().unwrap().unwrap().payload(), m);
        let tel_pub = iox::telemetry_service(&tx).unwrap().publisher_builder().create().unwrap();
        let tel_sub = iox::telemetry_service(&rx).unwrap().subscriber_builder().create().unwrap();
        let tel = RobotTelemetry { t_ns: 9, tick: 3, state: ControllerState::Moving as u32, velocity_mm_s: WorldMm([1.0, 0.0, 0.0]), ..Default::default() };
        tel_pub.send_copy(tel).unwrap();
        assert_eq!(*tel_sub.receive().unwrap().unwrap().payload(), tel);

        // The sequence descriptor, as postcard bytes kept in history for a
        // subscriber that comes late.
        let seq = SequenceDescriptor {
            id: 0,
            probe: wire::sequence::ProbeGeometry {
                name: "p".into(),
                element_positions_mm: vec![[0.0; 3]; 3],
                element_size_mm: [0.27; 2],
                centre_frequency_hz: 7.8e6,
                fractional_bandwidth: 0.7,
            },
            sampling_frequency_hz: 31.2e6,
            speed_of_sound_m_s: 1540.0,
            t0_s: 0.0,
            n_samples: 64,
            n_channels: 3,
            events: vec![],
            volume_rate_hz: 85.0,
            pulse_interval_s: 1e-4,
        }
        .sealed();
        let bytes = seq.to_bytes();
        let s_pub = iox::sequence_service(&tx).unwrap().publisher_builder().initial_max_slice_len(bytes.len()).create().unwrap();
        s_pub.loan_slice_uninit(bytes.len()).unwrap().write_from_slice(&bytes).send().unwrap();
        let late = iox::sequence_service(&rx).unwrap().subscriber_builder().create().unwrap();
        // History reaches a new subscriber when the publisher next updates
        // its connections (the scanner does so every frame).
        s_pub.update_connections().unwrap();
        let got = late.receive().unwrap().expect("history delivers the descriptor");
        assert_eq!(SequenceDescriptor::from_bytes(got.payload()).unwrap(), seq);

        // Wake-ups.
        let notifier = iox::wakeup(&tx, services::RF).unwrap().notifier_builder().create().unwrap();
        let listener = iox::wakeup(&rx, services::RF).unwrap().listener_builder().create().unwrap();
        notifier.notify().unwrap();
        let mut woken = 0;
        listener.timed_wait(|_| woken += 1, std::time::Duration::from_secs(1)).unwrap();
        assert_eq!(woken, 1);
    }
    // The run's records are under its own root until it is cleaned up.
    assert!(t.root.exists());
    t.remove_leftovers().unwrap();
    assert!(t.leftovers().is_empty(), "{:?}", t.leftovers());
    assert!(!t.root.exists());
}

#[test]
fn runs_with_different_prefixes_do_not_see_each_other() {
    let (a, b) = (transport(), Transport::unique("wu", &std::env::temp_dir().join("tandem-iox-test")));
    let _cleanup = (Cleanup(a.clone()), Cleanup(b.clone()));
    {
        let na = a.node("a").unwrap();
        let nb = b.node("b").unwrap();
        let p = iox::motion_service(&na).unwrap().publisher_builder().create().unwrap();
        let s = iox::motion_service(&nb).unwrap().subscriber_builder().create().unwrap();
        p.send_copy(MotionEstimate { frame: 7, ..Default::default() }).unwrap();
        assert!(s.receive().unwrap().is_none(), "a sample crossed between runs");
    }
    a.remove_leftovers().unwrap();
    b.remove_leftovers().unwrap();
    assert!(a.leftovers().is_empty() && b.leftovers().is_empty());
}
