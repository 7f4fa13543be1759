//! RF transport between two processes, as the pipeline uses it (the RF
//! service, a wake-up event, the subscriber taking the newest sample):
//! publish-to-receive latency and the publisher's cost per frame, for
//! payloads from 1 kB to the paper's full frame (11.8 MB). Zero-copy means
//! both stay flat with size: only a handle crosses between the processes.
//!
//! `cargo bench -p wire --bench transport`. The subscriber is this same
//! executable, started again with `TRANSPORT_BENCH_SUBSCRIBER` set.

use iceoryx2::prelude::*;
use std::io::{BufRead, Write};
use std::time::Duration;
use wire::clock::now_ns;
use wire::iox::{self, Transport};
use wire::{RfHeader, services};

const FRAMES: u64 = 300;
const RATE_HZ: f64 = 85.0;

fn header(frame: u64, samples: usize) -> RfHeader {
    RfHeader { frame, n_samples: samples as u32, t_published_ns: now_ns(), ..RfHeader::default() }
}

use wire::stats::percentile;

/// The subscriber: receives until the last frame, then prints the
/// latencies' median and p99 (us).
fn subscribe(prefix: String, root: String) {
    let transport = Transport { prefix, root: root.into() };
    let node = transport.node("bench-subscriber").unwrap();
    let rf = iox::rf_service(&node).unwrap().subscriber_builder().create().unwrap();
    let wake = iox::wakeup(&node, services::RF).unwrap().listener_builder().create().unwrap();
    println!("ready");
    std::io::stdout().flush().unwrap();
    let mut latency_us = Vec::new();
    loop {
        let _ = wake.timed_wait(|_| {}, Duration::from_millis(500));
        let mut skipped = 0;
        if let Some(s) = iox::newest(|| rf.receive(), &mut skipped).unwrap() {
            let h = *s.user_header();
            // Read the payload's first and last sample: it is there, not copied.
            let p = s.payload();
            std::hint::black_box((p[0], p[p.len() - 1]));
            latency_us.push((now_ns() - h.t_published_ns) as f64 * 1e-3);
            if h.frame + 1 == FRAMES {
                break;
            }
        }
    }
    let n = latency_us.len();
    println!("{} {} {}", n, percentile(&mut latency_us, 0.5), percentile(&mut latency_us, 0.99));
}

fn main() {
    if let Ok(v) = std::env::var("TRANSPORT_BENCH_SUBSCRIBER") {
        let (prefix, root) = v.split_once('|').unwrap();
        return subscribe(prefix.into(), root.into());
    }
    let sizes: [usize; 6] = [512, 8 * 1024, 128 * 1024, 1024 * 1024, 2 * 1024 * 1024 + 96 * 1024, 12 * 256 * 1920];
    println!("RF transport between two processes at {RATE_HZ} Hz, {FRAMES} frames a size");
    for samples in sizes {
        let transport = Transport::unique("tbench", &std::env::temp_dir());
        let node = transport.node("bench-publisher").unwrap();
        let rf = iox::rf_service(&node)
            .unwrap()
            .publisher_builder()
            .initial_max_slice_len(samples)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .unwrap();
        let notify = iox::wakeup(&node, services::RF).unwrap().notifier_builder().create().unwrap();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .env("TRANSPORT_BENCH_SUBSCRIBER", format!("{}|{}", transport.prefix, transport.root.display()))
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        assert_eq!(lines.next().unwrap().unwrap(), "ready");
        std::thread::sleep(Duration::from_millis(100));
        let mut send_us = Vec::new();
        let t0 = now_ns();
        for k in 0..FRAMES {
            wire::clock::sleep_until_ns(t0 + (k as f64 * 1e9 / RATE_HZ) as u64);
            let start = now_ns();
            let mut sample = rf.loan_slice_uninit(samples).unwrap();
            // The producer writes its payload in place (the synthesis does);
            // here the first and last sample stand for it.
            let payload = sample.payload_mut();
            payload[0].write(k as i16);
            payload[samples - 1].write(1);
            *sample.user_header_mut() = header(k, samples);
            // SAFETY: i16 has no invalid bit patterns; the receiver reads only the samples written.
            let sample = unsafe { sample.assume_init() };
            sample.send().unwrap();
            notify.notify().unwrap();
            send_us.push((now_ns() - start) as f64 * 1e-3);
        }
        let result = lines.next().unwrap().unwrap();
        child.wait().unwrap();
        let v: Vec<f64> = result.split(' ').map(|x| x.parse().unwrap()).collect();
        println!(
            "transport {:>9} bytes: publish-to-receive median {:7.1} us, p99 {:7.1} us ({} received); publisher loan+send median {:5.1} us",
            samples * 2,
            v[1],
            v[2],
            v[0],
            percentile(&mut send_us, 0.5)
        );
        drop((rf, notify, node));
        let _ = transport.remove_leftovers();
        let _ = std::fs::remove_dir_all(&transport.root);
    }
}
