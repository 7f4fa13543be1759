//! The console's web server: the page (embedded in the binary: no CDN,
//! the machine may have no network), `GET /api/state`, the live updates as
//! server-sent events `GET /api/events` (what the page reads, at
//! `update_hz`; the token in the header, or `?token=` for EventSource) or one at a time `GET /api/live?after=<frame>&events=<n>`
//! (a long poll for scripts: answered when a volume newer than `frame` is
//! there, or after half a second) and the two actions, `POST /api/estop` and `POST /api/stop`, which go
//! through the supervisor's control socket exactly as `supervisor estop`
//! does. HTTP parsing is tiny_http's; each request is checked by
//! [`crate::access`] before anything is read or done.

use crate::access::{Access, Refusal, Request as Checked, Route};
use crate::live::Live;
use serde_json::{Value, json};
use std::io::Read;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tiny_http::{Header, Method, Request, Response, Server};

const PAGE: &str = include_str!("../assets/index.html");
const SCRIPT: &str = include_str!("../assets/console.js");
const STYLE: &str = include_str!("../assets/console.css");

/// An action's body is empty or a small JSON object.
const MAX_BODY_BYTES: usize = 4096;
/// Live streams and requests open at once (each holds a thread).
pub const MAX_STREAMS: usize = 8;
/// How long a live request waits for a newer volume.
const LONG_POLL: Duration = Duration::from_millis(500);

/// What the console does for an action; the stage wires it to the
/// supervisor's control socket.
pub trait Actions: Send + Sync + 'static {
    fn estop(&self) -> Result<Value, String>;
    fn stop(&self) -> Result<Value, String>;
}

pub struct Console {
    pub access: Access,
    pub live: Arc<Mutex<Live>>,
    pub actions: Box<dyn Actions>,
    /// How often the page asks for an update (it says so in `/api/state`).
    pub update_hz: f64,
    pub streams: AtomicUsize,
    /// Counts for `GET /api/state` and the report.
    pub refused: AtomicUsize,
}

/// Serves until the server is dropped or fails; a live request waits on a
/// thread of its own.
pub fn serve(server: Arc<Server>, console: Arc<Console>) {
    for request in server.incoming_requests() {
        let console = console.clone();
        if matches!(request.url().split('?').next(), Some("/api/live" | "/api/events")) {
            if console.streams.fetch_add(1, Ordering::SeqCst) >= MAX_STREAMS {
                console.streams.fetch_sub(1, Ordering::SeqCst);
                let _ = request.respond(text(503, "too many live views open: close one"));
                continue;
            }
            let spawned = std::thread::Builder::new().name("console-live".into()).spawn(move || {
                handle(&console, request);
                console.streams.fetch_sub(1, Ordering::SeqCst);
            });
            if spawned.is_err() {
                continue;
            }
        } else {
            handle(&console, request);
        }
    }
}

fn header<'a>(request: &'a Request, name: &'static str) -> Option<&'a str> {
    request.headers().iter().find(|h| h.field.equiv(name)).map(|h| h.value.as_str())
}

fn content_type(value: &str) -> Header {
    Header::from_bytes(&b"Content-Type"[..], value.as_bytes()).expect("a valid header")
}

fn text(status: u16, body: &str) -> Response<std::io::Cursor<Vec<u8>>> {
    Response::from_string(body).with_status_code(status).with_header(content_type("text/plain; charset=utf-8"))
}

fn json_response(status: u16, v: &Value) -> Response<std::io::Cursor<Vec<u8>>> {
    Response::from_string(v.to_string()).with_status_code(status).with_header(content_type("application/json")).with_header(no_store())
}

fn no_store() -> Header {
    Header::from_bytes(&b"Cache-Control"[..], &b"no-store"[..]).expect("a valid header")
}

fn route(path: &str) -> Option<Route> {
    match path {
        "/" | "/index.html" | "/console.js" | "/console.css" => Some(Route::Shell),
        "/api/state" | "/api/live" | "/api/events" => Some(Route::Data),
        "/api/estop" | "/api/stop" => Some(Route::Action),
        _ => None,
    }
}

fn handle(console: &Console, mut request: Request) {
    let path = request.url().split('?').next().unwrap_or("").to_string();
    let Some(kind) = route(&path) else {
        let _ = request.respond(text(404, "no such page: open the URL the supervisor printed"));
        return;
    };
    let method = request.method().to_string();
    // EventSource cannot send a header: the stream takes the token from its URL.
    let from_query = (path == "/api/events").then(|| query_token(request.url())).flatten();
    let authorization = header(&request, "Authorization").map(str::to_string).or(from_query);
    let checked = Checked { method: &method, host: header(&request, "Host"), origin: header(&request, "Origin"), authorization: authorization.as_deref() };
    if let Err(Refusal { status, why }) = console.access.check(kind, &checked) {
        console.refused.fetch_add(1, Ordering::Relaxed);
        let mut response = text(status, &why);
        if status == 401 {
            response = response.with_header(Header::from_bytes(&b"WWW-Authenticate"[..], &b"Bearer"[..]).expect("a valid header"));
        }
        let _ = request.respond(response);
        return;
    }
    // tiny_http reads a Content-Length it cannot parse as none: an action
    // sent with one is malformed, and is not acted on.
    if header(&request, "Content-Length").is_some_and(|l| l.trim().parse::<u64>().is_err()) {
        let _ = request.respond(text(400, "a malformed Content-Length"));
        return;
    }
    if request.body_length().unwrap_or(0) > MAX_BODY_BYTES {
        let _ = request.respond(text(413, "the request's body is too large: actions take no body"));
        return;
    }
    let mut body = Vec::new();
    if (&mut request.as_reader()).take(MAX_BODY_BYTES as u64 + 1).read_to_end(&mut body).is_err() || body.len() > MAX_BODY_BYTES {
        let _ = request.respond(text(413, "the request's body is too large: actions take no body"));
        return;
    }
    let response = match (request.method(), path.as_str()) {
        (_, "/" | "/index.html") => Response::from_string(PAGE).with_header(content_type("text/html; charset=utf-8")),
        (_, "/console.js") => Response::from_string(SCRIPT).with_header(content_type("text/javascript; charset=utf-8")),
        (_, "/console.css") => Response::from_string(STYLE).with_header(content_type("text/css; charset=utf-8")),
        (Method::Get, "/api/state") => {
            let mut state = console.live.lock().unwrap_or_else(|p| p.into_inner()).state_json();
            state["console"] = json!({
                "update_hz": console.update_hz,
                "live_requests_waiting": console.streams.load(Ordering::Relaxed),
                "refused_requests": console.refused.load(Ordering::Relaxed),
            });
            json_response(200, &state)
        }
        (Method::Get, "/api/events") => {
            stream_events(&console.live, Duration::from_secs_f64(1.0 / console.update_hz), request.into_writer());
            return;
        }
        (Method::Get, "/api/live") => {
            let (after, events_after) = cursor(request.url());
            json_response(200, &next_update(console, after, events_after))
        }
        (Method::Post, "/api/estop") => action(console.actions.estop()),
        (Method::Post, "/api/stop") => action(console.actions.stop()),
        _ => text(405, "not a method this route takes"),
    };
    let _ = request.respond(response);
}

fn action(result: Result<Value, String>) -> Response<std::io::Cursor<Vec<u8>>> {
    match result {
        Ok(reply) => json_response(200, &reply),
        Err(e) => json_response(502, &json!({"ok": false, "error": e})),
    }
}

/// `GET /api/events`: one `data:` line of JSON (the update of
/// [`wait_for_update`]) at most `update_hz` times a second, each as soon as
/// a newer volume is there (or after half a second without one), until the
/// client goes. Written on the connection itself, each event flushed: as a
/// tiny_http body, io::copy gathered the events into 8 KiB chunks, and a
/// browser saw each one an update late.
fn stream_events(live: &Mutex<Live>, every: Duration, mut out: Box<dyn std::io::Write + Send>) {
    let head = "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n";
    if out.write_all(head.as_bytes()).and_then(|()| out.flush()).is_err() {
        return;
    }
    let (mut after, mut events_after) = (None, 0);
    loop {
        let update = wait_for_update(live, after, events_after);
        after = update["volume"]["frame"].as_u64().or(after);
        events_after = update["events_seen"].as_u64().unwrap_or(events_after);
        if out.write_all(format!("data: {update}\n\n").as_bytes()).and_then(|()| out.flush()).is_err() {
            return;
        }
        std::thread::sleep(every);
    }
}

/// `token=<token>` of a URL, as an Authorization header would carry it.
fn query_token(url: &str) -> Option<String> {
    let query = url.split_once('?')?.1;
    query.split('&').find_map(|kv| kv.strip_prefix("token=")).map(|t| format!("Bearer {t}"))
}

/// `after=<frame>&events=<n>` of a live request: the newest volume frame
/// and the number of events the page has.
fn cursor(url: &str) -> (Option<u64>, u64) {
    let query = url.split_once('?').map(|(_, q)| q).unwrap_or("");
    let value = |key: &str| query.split('&').find_map(|kv| kv.strip_prefix(key)?.strip_prefix('=')?.parse::<u64>().ok());
    (value("after"), value("events").unwrap_or(0))
}

/// Waits (up to half a second) for a volume newer than `after`, then
/// answers with the update: a long poll, so a page gets each volume as
/// soon as it is beamformed and asks again at the pace it can draw.
fn next_update(console: &Console, after: Option<u64>, events_after: u64) -> Value {
    wait_for_update(&console.live, after, events_after)
}

fn wait_for_update(live: &Mutex<Live>, after: Option<u64>, events_after: u64) -> Value {
    let until = std::time::Instant::now() + LONG_POLL;
    loop {
        {
            let live = live.lock().unwrap_or_else(|p| p.into_inner());
            let newer = live.volume.as_ref().is_some_and(|v| after.is_none_or(|a| v.frame > a));
            if newer || std::time::Instant::now() >= until {
                let mut update = live.update_json(events_after, wire::clock::now_ns());
                // With the volume's age at this moment, the page works out
                // how long after acquisition it drew it (one machine, one clock).
                update["sent_unix_ms"] = json!(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64() * 1e3));
                return update;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
