//! The operator's console in real runs: who may read and act (the token,
//! the Origin, bad requests), what 3D Slicer gets over OpenIGTLink (read by
//! this repository's reader here; by pyigtl, an implementation no one here
//! wrote, in tests/peers/console_peers.py), the E-STOP button, and a console
//! killed mid-run, which changes nothing for the loop.

use serde_json::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};
use tests::{ONE_RUN_AT_A_TIME, Running, arm_samples, events, repo, scratch_dir, still_running};

const RUN: [&str; 6] = ["run.duration_s=10", "motion.range_mm=10", "motion.speed_mm_s=5", "motion.round_trips=2", "run.seed=11", "record.enabled=false"];

fn started(name: &str, extra: &[&str]) -> Running {
    tests::started_demo(name, &RUN, extra)
}

struct ConsoleFile {
    token: String,
    http_port: u16,
    igtl_port: u16,
}

fn console_file(run_dir: &Path) -> ConsoleFile {
    use std::os::unix::fs::PermissionsExt;
    let path = run_dir.join("console.json");
    let mode = std::fs::metadata(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "console.json holds the token: owner-only");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let token = v["token"].as_str().unwrap().to_string();
    assert!(token.len() >= 32 && token.chars().all(|c| c.is_ascii_hexdigit()), "at least 128 random bits: {token}");
    let http_port = v["http_port"].as_u64().unwrap() as u16;
    assert_eq!(v["url"], format!("http://127.0.0.1:{http_port}/#token={token}"));
    ConsoleFile { token, http_port, igtl_port: v["igtl_port"].as_u64().unwrap() as u16 }
}

/// One HTTP/1.1 request on its own connection: the status and the body.
/// `None`: the server closed the connection without an answer.
fn http(port: u16, request: &[u8]) -> Option<(u16, String)> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("the console listens");
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    s.write_all(request).ok()?;
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text.split_whitespace().nth(1)?.parse().ok()?;
    Some((status, text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default()))
}

fn request(port: u16, method: &str, path: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
    let mut r = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    for (k, v) in headers {
        r.push_str(&format!("{k}: {v}\r\n"));
    }
    r.push_str("\r\n");
    r.push_str(body);
    http(port, r.as_bytes()).unwrap_or_else(|| panic!("{method} {path}: no answer"))
}

/// The volume frames of the first `n` server-sent events of `/api/events`
/// (`query`: the token in the URL, as EventSource sends it, instead of the
/// header).
fn stream_frames(port: u16, bearer: &str, query: bool, n: usize) -> Vec<u64> {
    use std::io::BufRead;
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let token = bearer.strip_prefix("Bearer ").unwrap();
    if query {
        write!(s, "GET /api/events?token={token} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n").unwrap();
    } else {
        write!(s, "GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: {bearer}\r\n\r\n").unwrap();
    }
    let mut r = std::io::BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert!(line.starts_with("HTTP/1.1 200"), "{line}");
    loop {
        line.clear();
        r.read_line(&mut line).unwrap();
        if line.trim().is_empty() {
            break;
        }
        if line.to_ascii_lowercase().starts_with("content-type:") {
            assert!(line.contains("text/event-stream"), "{line}");
        }
    }
    let mut frames = Vec::new();
    while frames.len() < n {
        line.clear();
        assert!(r.read_line(&mut line).expect("an event within 5 s") > 0, "the stream ended");
        if let Some(data) = line.trim_end().strip_prefix("data: ") {
            let update: Value = serde_json::from_str(data).expect("an update as JSON");
            frames.push(update["volume"]["frame"].as_u64().expect("a volume in the update"));
        }
    }
    frames
}

/// The OpenIGTLink messages a client gets in `for_how_long`, by type.
fn igtl_messages(port: u16, for_how_long: Duration, mut until: impl FnMut(&igtl::Received) -> bool) -> Vec<igtl::Received> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("the OpenIGTLink server listens");
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let end = Instant::now() + for_how_long;
    let mut got = Vec::new();
    while Instant::now() < end {
        let m = igtl::read_message(&mut s, 1 << 24).expect("a well-formed message with its CRC");
        let done = until(&m);
        got.push(m);
        if done {
            break;
        }
    }
    got
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
}

fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn nice_of(pid: u32) -> i64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command's closing parenthesis; niceness is field 19.
    stat.rsplit_once(')').unwrap().1.split_whitespace().nth(16).unwrap().parse().unwrap()
}

#[test]
fn the_console_answers_only_its_token_and_origin_and_bad_requests_leave_it_serving() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("console-access", &["run.duration_s=15"]);
    let c = console_file(&run.run_dir);
    let port = c.http_port;
    let bearer = format!("Bearer {}", c.token);
    let good: [(&str, &str); 1] = [("Authorization", &bearer)];

    let (status, page) = request(port, "GET", "/", &[], "");
    assert_eq!(status, 200, "the page's shell loads without the token");
    assert!(page.contains("E-STOP") && !page.contains(&c.token), "a shell with the buttons and no data");
    for path in ["/api/state", "/api/live", "/api/events"] {
        assert_eq!(request(port, "GET", path, &[], "").0, 401, "{path} without the token");
        assert_eq!(request(port, "GET", path, &[("Authorization", "Bearer 0123456789abcdef0123456789abcdef")], "").0, 401, "{path} with a wrong token");
        assert_eq!(request(port, "GET", path, &[("Authorization", &bearer), ("Origin", "http://evil.example")], "").0, 403, "{path} from another origin");
    }
    for path in ["/api/estop", "/api/stop"] {
        assert_eq!(request(port, "POST", path, &[], "").0, 401, "{path} without the token");
        assert_eq!(request(port, "POST", path, &[("Authorization", &bearer), ("Origin", "http://evil.example")], "").0, 403, "{path} from another origin");
        assert_eq!(request(port, "POST", path, &[("Authorization", &bearer), ("Origin", "null")], "").0, 403, "{path} from a sandboxed page");
        assert_eq!(request(port, "GET", path, &good, "").0, 405, "{path} is POST only");
        let big = "x".repeat(64 * 1024);
        assert_eq!(request(port, "POST", path, &good, &big).0, 413, "{path} with a 64 KiB body");
    }
    let rebinding = format!("GET /api/state HTTP/1.1\r\nHost: attacker.example:{port}\r\nAuthorization: {bearer}\r\nConnection: close\r\n\r\n");
    assert_eq!(http(port, rebinding.as_bytes()).map(|r| r.0), Some(403), "a foreign Host (DNS rebinding)");
    // Malformed and oversized requests: refused or dropped, and the console serves on.
    let header_flood = format!("GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\nX-Pad: {}\r\n\r\n", "a".repeat(1 << 20));
    let bad_length =
        format!("POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: {bearer}\r\nConnection: close\r\nContent-Length: -5\r\n\r\n");
    for bad in [&b"\x00\x01\x02 garbage \xff\r\n\r\n"[..], b"GET\r\n\r\n", bad_length.as_bytes(), header_flood.as_bytes()] {
        if let Some((status, _)) = http(port, bad) {
            assert!((400..500).contains(&status), "a bad request is refused, got {status}");
        }
    }

    let (status, body) = request(port, "GET", "/api/state", &good, "");
    assert_eq!(status, 200, "{body}");
    let state: Value = serde_json::from_str(&body).unwrap();
    assert!(state["arm"]["position_mm"].is_array() && state["estimate"]["frame"].is_u64(), "{state}");
    let stages = state["supervisor"]["stages"].as_array().expect("the supervisor's view of the stages");
    assert!(stages.iter().any(|s| s["stage"] == "console" && s["ready"] == true), "{stages:?}");
    // 6 data requests, 8 actions and the foreign Host refused by the checks (the 413s and tiny_http's own 400s are not counted).
    assert!(state["console"]["refused_requests"].as_u64().unwrap() >= 15, "{}", state["console"]);
    // Two live updates: a newer volume each time, its projections drawn from data.
    let live = |after: Option<u64>| -> Value {
        let q = after.map_or(String::new(), |a| format!("after={a}&"));
        let (status, body) = request(port, "GET", &format!("/api/live?{q}events=0"), &good, "");
        assert_eq!(status, 200);
        serde_json::from_str(&body).unwrap()
    };
    let first = live(None);
    let frame = first["volume"]["frame"].as_u64().expect("a volume");
    let second = live(Some(frame));
    assert!(second["volume"]["frame"].as_u64().unwrap() > frame, "the long poll waits for a newer volume");
    for p in second["volume"]["projections"].as_array().unwrap() {
        let px: Vec<u64> = p["pixels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert_eq!(px.len() as u64, p["width"].as_u64().unwrap() * p["height"].as_u64().unwrap());
        assert!(px.iter().max() == Some(&255) && px.iter().min() < Some(&128), "a projection with contrast: {:?}", &px[..20]);
    }

    // The page's stream: server-sent events, each a newer volume.
    for query in [false, true] {
        let frames = stream_frames(port, &bearer, query, 3);
        assert!(frames.windows(2).all(|w| w[1] > w[0]), "each event a newer volume: {frames:?}");
    }
    let wrong = format!("GET /api/events?token=0123456789abcdef0123456789abcdef HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n");
    assert_eq!(http(port, wrong.as_bytes()).map(|r| r.0), Some(401), "a wrong token in the URL");

    // Beside the loop, below it: the console's niceness is above the loop's.
    let status = run.status().unwrap();
    let pid = |id: &str| status["stages"].as_array().unwrap().iter().find(|s| s["stage"] == id).and_then(|s| s["pid"].as_u64()).unwrap() as u32;
    assert!(nice_of(pid("console")) > nice_of(pid("beamform")), "console nice {} against beamform's {}", nice_of(pid("console")), nice_of(pid("beamform")));

    let run = run.finish();
    assert_eq!(run.code, 0, "none of it stopped the run: {}", run.stderr);
    assert!(run.stderr.contains(&format!("console: http://127.0.0.1:{port}/#token=")), "the URL is printed: {}", run.stderr);
    assert!(events(&run.run_dir).iter().all(|e| e.cause != "estop-requested" && e.cause != "stop-requested"), "no refused action acted");
    assert!(run.shm_leftovers().is_empty() && !still_running("target/", &run.run_dir));
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

#[test]
fn slicer_gets_the_volume_in_place_with_the_probes_transform_and_the_estop_as_status() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("console-igtl", &[]);
    let c = console_file(&run.run_dir);
    let unix_minus_mono = unix_ns() as i128 - mono_ns() as i128;
    // A second of messages: the arm's state first (kept for each new client), then volumes.
    let got = igtl_messages(c.igtl_port, Duration::from_secs(1), |_| false);
    let of = |t: &str| got.iter().filter(|m| m.header.type_name == t).collect::<Vec<_>>();
    let (images, transforms, statuses) = (of("IMAGE"), of("TRANSFORM"), of("STATUS"));
    assert_eq!(got[0].header.type_name, "STATUS", "a new client hears the arm's state first");
    let arm = igtl::read_status(&statuses[0].content).unwrap();
    assert_eq!(arm.code, igtl::status_code::OK, "{arm:?}");
    assert!((6..=14).contains(&images.len()), "{} volumes in a second at console.igtl_hz = 10", images.len());
    // The second may end between a volume's IMAGE and its TRANSFORM.
    assert!(images.len() - transforms.len() <= 1, "one transform with each volume: {} and {}", images.len(), transforms.len());

    let cfg = std::fs::read_to_string(run.run_dir.join("pipeline.toml")).unwrap();
    assert!(cfg.contains("[console]"), "the resolved pipeline has the console's section");
    let samples_at_end = |run_dir: &Path| arm_samples(run_dir);
    let mut checked = Vec::new();
    for (image, transform) in images.iter().zip(&transforms) {
        assert_eq!(image.header.device_name, "TrackingVolume");
        assert_eq!(transform.header.device_name, "ProbeToWorld");
        assert_eq!(image.header.timestamp, transform.header.timestamp, "the image and its pose are of one acquisition");
        let (g, voxels) = igtl::read_image(&image.content).unwrap();
        let pose = igtl::read_transform(&transform.content).unwrap();
        assert_eq!(g.coordinates, igtl::Coordinates::Ras);
        assert_eq!(g.directions, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "the world's axes, no flip");
        assert!(g.size.iter().all(|&n| n >= 8) && voxels.iter().all(|v| v.is_finite()), "{g:?}");
        // The landmark is the brightest thing in the tracking volume, which is
        // centred on it: the peak sits near the image's centre.
        let peak = (0..voxels.len()).max_by(|&a, &b| voxels[a].total_cmp(&voxels[b])).unwrap();
        let (nx, ny) = (g.size[0] as usize, g.size[1] as usize);
        let ijk = [peak % nx, (peak / nx) % ny, peak / (nx * ny)];
        for a in 0..3 {
            let off = (ijk[a] as f64 - (g.size[a] as f64 - 1.0) / 2.0).abs() * g.spacing_mm[a];
            assert!(off < 1.5, "the landmark's peak {off:.2} mm off the centre along axis {a}: {ijk:?} in {:?}", g.size);
        }
        checked.push((image.header.timestamp.to_unix_ns(), pose.translation_mm));
    }
    // E-STOP from the console's button: STATUS says panic, the arm comes to rest.
    let bearer = format!("Bearer {}", c.token);
    let origin = format!("http://127.0.0.1:{}", c.http_port);
    let pressed_mono = mono_ns();
    let listener = {
        let port = c.igtl_port;
        std::thread::spawn(move || {
            igtl_messages(port, Duration::from_secs(3), |m| {
                m.header.type_name == "STATUS" && igtl::read_status(&m.content).is_ok_and(|s| s.code == igtl::status_code::PANIC)
            })
        })
    };
    std::thread::sleep(Duration::from_millis(200));
    let (status, body) = request(c.http_port, "POST", "/api/estop", &[("Authorization", &bearer), ("Origin", &origin)], "");
    assert_eq!(status, 200, "{body}");
    let after = listener.join().unwrap();
    let panic = after.iter().rev().find(|m| m.header.type_name == "STATUS").expect("a STATUS after the e-stop");
    let s = igtl::read_status(&panic.content).unwrap();
    assert_eq!((s.code, s.error_name.as_str()), (igtl::status_code::PANIC, "EmergencyStop"), "{s:?}");

    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(r["frames_acquired"], 850, "acquisition goes on through the e-stop");
    assert_eq!(r["safety"]["estops"], 1);
    let rest_ms = r["safety"]["longest_estop_to_rest_ms"].as_f64().unwrap();
    let bound = cfg.lines().find_map(|l| l.strip_prefix("estop_rest_within_ms = ")).unwrap().parse::<f64>().unwrap();
    assert!(rest_ms > 0.0 && rest_ms <= bound, "at rest {rest_ms} ms after the console's e-stop (bound {bound} ms)");
    let ev = events(&run.run_dir);
    let estop = ev.iter().find(|e| e.cause == "estop-requested").expect("the e-stop is in events.jsonl");
    assert_eq!(estop.source.as_deref(), Some("console"), "{estop:?}");
    assert_eq!(estop.safety_level, 3);
    let pressed_unix = (pressed_mono as i128 + unix_minus_mono) as u64;
    assert!(estop.unix_ms * 1_000_000 + 1_000_000_000 > pressed_unix, "recorded when pressed");

    // Each transform is the probe where the arm had it at that acquisition.
    let samples = samples_at_end(&run.run_dir);
    for (t_unix, translation) in &checked {
        let t_mono = (*t_unix as i128 - unix_minus_mono) as u64;
        let nearest = samples.iter().min_by_key(|s| s.t_ns.abs_diff(t_mono)).unwrap();
        assert!(nearest.t_ns.abs_diff(t_mono) < 20_000_000, "telemetry within 20 ms of the acquisition");
        let d: f64 = (0..3).map(|a| (nearest.actual_mm[a] - translation[a]).powi(2)).sum::<f64>().sqrt();
        assert!(d < 0.2, "the transform {translation:?} is {d:.3} mm from the arm's telemetry {:?}", nearest.actual_mm);
    }
    assert!(run.shm_leftovers().is_empty() && !still_running("target/", &run.run_dir));
    let _ = std::fs::remove_dir_all(run.run_dir.parent().unwrap());
}

#[test]
fn a_console_killed_mid_run_is_restarted_on_its_url_and_the_loop_never_notices() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run = started("console-kill", &[]);
    let before = console_file(&run.run_dir);
    std::thread::sleep(Duration::from_millis(2500));
    run.signal("console", libc::SIGKILL);
    // Back on the same port with the same token, so an open page reconnects.
    let until = Instant::now() + Duration::from_secs(5);
    let bearer = format!("Bearer {}", before.token);
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let answered = TcpStream::connect(("127.0.0.1", before.http_port)).is_ok()
            && request(before.http_port, "GET", "/api/state", &[("Authorization", &bearer)], "").0 == 200;
        if answered {
            break;
        }
        assert!(Instant::now() < until, "the console is not back within 5 s");
    }
    let after = console_file(&run.run_dir);
    assert_eq!((after.token, after.http_port, after.igtl_port), (before.token, before.http_port, before.igtl_port));
    let run = run.finish();
    assert_eq!(run.code, 0, "{}", run.stderr);
    let r = run.report();
    assert_eq!(r["stage_restarts"]["console"], 1, "restarted once, by its policy (on-failure): {}", r["stage_restarts"]);
    for id in ["beamform", "register", "robot"] {
        assert_eq!(r["stage_restarts"][id], 0, "{id} untouched: {}", r["stage_restarts"]);
    }
    // The loop's figures are those of any run (tests/pipeline.rs's bounds).
    assert_eq!(r["frames_acquired"], 850);
    assert_eq!(r["frames_dropped"], 0);
    assert!(r["processed_fraction"].as_f64().unwrap() >= 0.75, "{}", r["processed_fraction"]);
    assert_eq!(r["in_fov_fraction"], 1.0);
    assert!(r["residual_mm"]["norm"]["max"].as_f64().unwrap() < 0.1, "{}", r["residual_mm"]);
    assert_eq!(r["safety"]["estops"], 0);
    let ev = events(&run.run_dir);
    assert!(ev.iter().any(|e| e.cause == "stage-exited" && e.outcome.starts_with("console exited")), "{ev:?}");
    assert!(run.shm_leftovers().is_empty() && !still_running("target/", &run.run_dir));

    // The same run without a console: no console process, no console.json,
    // and the loop's figures alike.
    let without = started("console-none", &["console.enabled=false"]).finish();
    assert_eq!(without.code, 0, "{}", without.stderr);
    let w = without.report();
    assert!(w["stage_restarts"].get("console").is_none() && !without.run_dir.join("console.json").exists(), "{}", w["stage_restarts"]);
    assert!(!without.stderr.contains("console: http"), "no URL printed");
    assert_eq!(w["frames_acquired"], 850);
    let processed = |r: &Value| r["processed_fraction"].as_f64().unwrap();
    assert!((processed(&r) - processed(&w)).abs() < 0.05, "processed {} with the killed console, {} without one", processed(&r), processed(&w));
    let residual = |r: &Value| r["residual_mm"]["norm"]["mean"].as_f64().unwrap();
    let ratio = residual(&r) / residual(&w);
    assert!((0.5..2.0).contains(&ratio), "residual mean {} mm with the killed console, {} without one", residual(&r), residual(&w));
    eprintln!(
        "console killed: processed {:.3}, residual mean {:.4} mm; without a console: {:.3}, {:.4} mm",
        processed(&r),
        residual(&r),
        processed(&w),
        residual(&w)
    );
    for dir in [&run.run_dir, &without.run_dir] {
        let _ = std::fs::remove_dir_all(dir.parent().unwrap());
    }
}

/// A published tracking volume: its acquisition time and voxels (z fastest).
struct Published {
    t_acq_ns: u64,
    dims: [usize; 3],
    voxels: Vec<f32>,
}

/// Subscribes to the run's volumes (as any stage would) once its
/// pipeline.toml names the transport, and keeps the last few hundred until
/// `done` appears.
fn collect_volumes(run_dir: &Path, done: &Path) -> Vec<Published> {
    let pipeline = run_dir.join("pipeline.toml");
    let until = Instant::now() + Duration::from_secs(30);
    while !pipeline.exists() || !run_dir.join("console.json").exists() {
        assert!(Instant::now() < until, "the run did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let cfg = wire::config::Pipeline::from_toml(&std::fs::read_to_string(&pipeline).unwrap()).unwrap();
    let transport = wire::iox::Transport { prefix: cfg.run.iox_prefix.clone(), root: cfg.run.iox_root.clone().into() };
    let node = transport.node("test-volumes").expect("a node in the run");
    let volumes = wire::iox::volume_service(&node).unwrap().subscriber_builder().create().unwrap();
    let mut kept = std::collections::VecDeque::new();
    while !done.exists() {
        assert!(Instant::now() < until + Duration::from_secs(30), "the peers never finished with OpenIGTLink");
        while let Some(s) = volumes.receive().unwrap() {
            let h = s.user_header();
            kept.push_back(Published { t_acq_ns: h.t_acq_ns, dims: h.grid.dims_usize(), voxels: s.payload().to_vec() });
            if kept.len() > 400 {
                kept.pop_front();
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    kept.into()
}

#[test]
fn pyigtl_and_a_headless_chromium_see_the_run_and_the_pages_estop_stops_the_arm() {
    let _one = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir("console-peers");
    let child = std::process::Command::new(tests::peers_python())
        .arg(repo().join("tests/peers/console_peers.py"))
        .arg(tests::bin_dir())
        .arg(repo())
        .arg(&dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the peers' script runs");
    let published = collect_volumes(&dir.join("run"), &dir.join("igtl-done"));
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    // Every volume pyigtl decoded is, voxel for voxel, one the stage published.
    let meta: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("igtl-images.json")).unwrap()).unwrap();
    let shape: Vec<usize> = meta["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let raw = std::fs::read(dir.join("igtl-images.f32")).unwrap();
    let images: Vec<f32> = raw.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    let unix_minus_mono = unix_ns() as i128 - mono_ns() as i128;
    let per_image = shape.iter().product::<usize>();
    for (n, t) in meta["timestamps_unix_s"].as_array().unwrap().iter().enumerate() {
        let t_mono = ((t.as_f64().unwrap() * 1e9) as i128 - unix_minus_mono) as u64;
        let v = published.iter().min_by_key(|p| p.t_acq_ns.abs_diff(t_mono)).expect("volumes were published");
        assert!(v.t_acq_ns.abs_diff(t_mono) < 2_000_000, "image {n}: no published volume within 2 ms of its acquisition time");
        let [nx, ny, nz] = v.dims;
        assert_eq!(shape, [nz, ny, nx], "pyigtl's (k, j, i) is the grid's (z, y, x)");
        let image = &images[n * per_image..(n + 1) * per_image];
        for x in 0..nx {
            for y in 0..ny {
                for z in 0..nz {
                    assert_eq!(image[(z * ny + y) * nx + x], v.voxels[z + nz * (y + ny * x)], "image {n}, voxel ({x}, {y}, {z})");
                }
            }
        }
    }
    let figures: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    eprintln!("console peers: {figures}");
    assert!(figures["browser_updates_per_s"].as_f64().unwrap() >= 10.0);
    assert!(figures["console_cpu_share"].as_f64().unwrap() < 0.05, "the console takes {} of the machine", figures["console_cpu_share"]);
    let run_dir = dir.join("run");
    let run = tests::Run { code: 0, stderr: String::new(), run_dir: run_dir.clone() };
    assert!(run.shm_leftovers().is_empty() && !still_running("target/", &run_dir));
    let _ = std::fs::remove_dir_all(&dir);
}
