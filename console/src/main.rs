//! `console`: the operator's console stage. Subscribes to the tracking
//! volumes, the estimates, the commands and the arm's telemetry; serves the
//! page and its API (crate::http) and OpenIGTLink (crate::igtl_server);
//! polls the supervisor's status and tails the events. It never publishes
//! into the loop: killing it changes nothing for tracking or safety.
//!
//! Writes `console.json` in the run folder (owner-only): `url` (with the
//! token), `token`, `http_port`, `igtl_port`.

use console::access::{Access, new_token};
use console::http::{self, Actions, Console};
use console::igtl_server::IgtlServer;
use console::live::Live;
use console::slicer;
use serde_json::{Value, json};
use std::io::{BufRead, Seek};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicUsize;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use supervisor::control::{self, Request};
use wire::clock::now_ns;
use wire::run::{RunContext, main_with};
use wire::{ControllerState, iox};

pub const CONSOLE_FILE: &str = "console.json";
/// How often the supervisor's status (stages, restarts, CPU, safety) is
/// asked for.
const STATUS_EVERY: Duration = Duration::from_millis(500);
/// The loop's wake-up: drains the newest samples.
const TICK: Duration = Duration::from_millis(5);

fn main() {
    main_with("console", run)
}

/// The buttons, through the supervisor's control socket.
struct ControlSocket(PathBuf);

impl Actions for ControlSocket {
    fn estop(&self) -> Result<Value, String> {
        control::send(&self.0, &Request::EStop { source: Some("console".into()) }).map_err(|e| e.to_string())
    }
    fn stop(&self) -> Result<Value, String> {
        control::send(&self.0, &Request::Stop { source: Some("console".into()) }).map_err(|e| e.to_string())
    }
}

fn run(ctx: RunContext) -> wire::run::StageResult {
    let cfg = ctx.config.console.clone();
    let listen: IpAddr = cfg.listen_address().map_err(|e| format!("console.listen = {:?}: {e}", cfg.listen))?;
    // A restarted console keeps the run's token and ports: the page open in
    // the browser and Slicer's connection come back by themselves.
    let earlier = (!wire::run::first_start()).then(|| earlier_console(&ctx.run_dir)).flatten();
    let token = match &earlier {
        Some(e) => e.token.clone(),
        None => new_token(16)?,
    };
    let http_port = earlier.as_ref().map_or(cfg.http_port, |e| e.http_port);
    let server = page_server(SocketAddr::new(listen, http_port))
        .or_else(|e| if http_port != cfg.http_port { page_server(SocketAddr::new(listen, cfg.http_port)) } else { Err(e) })
        .map_err(|e| format!("the page's port {http_port}: {e}"))?;
    let http_port = server.server_addr().to_ip().map(|a| a.port()).ok_or("the page's server has no IP address")?;
    let igtl_port = earlier.as_ref().map_or(cfg.igtl_port, |e| e.igtl_port);
    let igtl = match IgtlServer::bind(SocketAddr::new(listen, igtl_port)) {
        Ok(s) => s,
        Err(e) if igtl_port != 0 && e.kind() == std::io::ErrorKind::AddrInUse => {
            let s = IgtlServer::bind(SocketAddr::new(listen, 0))?;
            ctx.log(format!("OpenIGTLink port {igtl_port} is taken (another run, or Slicer's own server): listening on {} instead", s.port()));
            s
        }
        Err(e) => return Err(format!("the OpenIGTLink port {igtl_port}: {e}").into()),
    };
    let hosts = listen.is_loopback().then(|| vec![format!("127.0.0.1:{http_port}"), format!("localhost:{http_port}"), format!("{listen}:{http_port}")]);
    let shown_host = if listen.is_unspecified() { "127.0.0.1".to_string() } else { listen.to_string() };
    let url = format!("http://{shown_host}:{http_port}/#token={token}");
    write_console_file(&ctx.run_dir, &json!({"url": url, "token": token, "http_port": http_port, "igtl_port": igtl.port(), "listen": cfg.listen}))?;

    let live = Arc::new(Mutex::new(Live::new(now_ns())));
    let console = Arc::new(Console {
        access: Access::new(token, hosts),
        live: live.clone(),
        actions: Box::new(ControlSocket(ctx.run_dir.clone())),
        update_hz: cfg.update_hz,
        streams: AtomicUsize::new(0),
        refused: AtomicUsize::new(0),
    });
    let server = Arc::new(server);
    {
        let (server, console) = (server.clone(), console.clone());
        std::thread::Builder::new().name("console-http".into()).spawn(move || http::serve(server, console))?;
    }
    {
        let (live, run_dir) = (live.clone(), ctx.run_dir.clone());
        std::thread::Builder::new().name("console-status".into()).spawn(move || watch_supervisor(&run_dir, &live))?;
    }

    let node = ctx.transport.node("console")?;
    let volumes = iox::volume_service(&node)?.subscriber_builder().create()?;
    let motion = iox::motion_service(&node)?.subscriber_builder().create()?;
    let commands = iox::robot_command_service(&node)?.subscriber_builder().create()?;
    let telemetry = iox::telemetry_service(&node)?.subscriber_builder().create()?;
    ctx.ready()?;
    // The token stays out of the log: it is in console.json, owner-only.
    ctx.log(format!("page on {listen}:{http_port}; OpenIGTLink on {listen}:{}", igtl.port()));

    let igtl_every_ns = (1e9 / cfg.igtl_hz) as u64;
    let (mut igtl_sent_frame, mut igtl_sent_at_ns, mut arm_state) = (None, 0u64, None::<ControllerState>);
    let mut overtaken = 0u64;
    while !iox::asked_to_stop(&node) {
        let now = now_ns();
        {
            let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(s) = iox::newest(|| volumes.receive(), &mut overtaken)? {
                l.on_volume(s.user_header(), s.payload());
            }
            while let Some(s) = commands.receive()? {
                l.on_command(s.payload());
            }
            while let Some(s) = motion.receive()? {
                l.on_estimate(s.payload(), now);
            }
            if let Some(s) = iox::newest(|| telemetry.receive(), &mut overtaken)? {
                l.on_telemetry(s.payload());
            }
            // Slicer: the newest volume at igtl_hz, the arm's state when it changes.
            if let Some(v) = l.volume.as_ref().filter(|v| Some(v.frame) != igtl_sent_frame && now >= igtl_sent_at_ns + igtl_every_ns) {
                for m in slicer::volume_messages(v, unix_time_of(v.t_acq_ns, now))? {
                    igtl.send(m);
                }
                (igtl_sent_frame, igtl_sent_at_ns) = (Some(v.frame), now);
            }
            if let Some(state) = l.arm_state().filter(|s| Some(*s) != arm_state) {
                igtl.send_and_keep(vec![slicer::arm_status(state, unix_time_of(now, now))?]);
                arm_state = Some(state);
            }
            l.igtl = Some(igtl.counts());
        }
        wire::run::progressed();
        std::thread::sleep(TICK);
    }
    ctx.log(format!("stopped; OpenIGTLink: {:?}", igtl.counts()));
    Ok(())
}

/// The page's server on `address`. Its sockets send at once (TCP_NODELAY,
/// which Linux's accepted sockets take from the listener): an update
/// written in pieces otherwise waits out the browser's delayed ACK, about
/// 40 ms on loopback.
fn page_server(address: SocketAddr) -> Result<tiny_http::Server, Box<dyn std::error::Error + Send + Sync>> {
    use std::os::fd::AsRawFd;
    let listener = std::net::TcpListener::bind(address)?;
    let on: libc::c_int = 1;
    // SAFETY: a plain setsockopt on an open socket, with a c_int value.
    let rc = unsafe {
        libc::setsockopt(
            listener.as_raw_fd(),
            libc::IPPROTO_TCP,
            libc::TCP_NODELAY,
            (&on as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error().into());
    }
    tiny_http::Server::from_listener(listener, None)
}

/// A monotonic time stamp as Unix time, for OpenIGTLink receivers.
fn unix_time_of(t_ns: u64, now_ns: u64) -> igtl::Timestamp {
    let unix_now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
    igtl::Timestamp::from_unix_ns(unix_now.saturating_sub(now_ns.saturating_sub(t_ns)))
}

/// What the console of this run wrote before it was restarted.
struct Earlier {
    token: String,
    http_port: u16,
    igtl_port: u16,
}

fn earlier_console(run_dir: &Path) -> Option<Earlier> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join(CONSOLE_FILE)).ok()?).ok()?;
    let port = |k: &str| v[k].as_u64().and_then(|p| u16::try_from(p).ok());
    Some(Earlier { token: v["token"].as_str()?.to_string(), http_port: port("http_port")?, igtl_port: port("igtl_port")? })
}

fn write_console_file(run_dir: &Path, v: &Value) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = run_dir.join(format!(".{CONSOLE_FILE}.tmp"));
    let mut f = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).open(&tmp)?;
    writeln!(f, "{}", serde_json::to_string_pretty(v).map_err(std::io::Error::other)?)?;
    drop(f);
    std::fs::rename(&tmp, run_dir.join(CONSOLE_FILE))
}

/// The supervisor's status and the run's events, into `live`, until the
/// process ends.
fn watch_supervisor(run_dir: &Path, live: &Mutex<Live>) {
    let mut events = EventTail { path: run_dir.join(wire::events::EVENTS_FILE), offset: 0, partial: String::new() };
    loop {
        let status = control::send(run_dir, &Request::Status).ok().map(|r| r["status"].clone());
        let new_events = events.read();
        {
            let mut l = live.lock().unwrap_or_else(|p| p.into_inner());
            if status.is_some() {
                l.supervisor = status;
            }
            for e in new_events {
                l.on_event(e);
            }
        }
        std::thread::sleep(STATUS_EVERY);
    }
}

/// `events.jsonl`, read as it grows.
struct EventTail {
    path: PathBuf,
    offset: u64,
    partial: String,
}

impl EventTail {
    fn read(&mut self) -> Vec<Value> {
        let Ok(mut f) = std::fs::File::open(&self.path) else { return Vec::new() };
        if f.seek(std::io::SeekFrom::Start(self.offset)).is_err() {
            return Vec::new();
        }
        let mut out = Vec::new();
        let mut reader = std::io::BufReader::new(f);
        loop {
            let mut line = String::new();
            match reader.read_line(&mut line) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    self.offset += n as u64;
                    self.partial.push_str(&line);
                    if self.partial.ends_with('\n') {
                        // A line still being written waits for its newline.
                        let text = std::mem::take(&mut self.partial);
                        if let Ok(v) = serde_json::from_str::<Value>(text.trim()) {
                            out.push(v);
                        }
                    }
                }
            }
        }
        out
    }
}
