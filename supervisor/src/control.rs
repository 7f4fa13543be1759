//! The control interface of a running pipeline: a Unix socket in the run
//! folder (`control.sock`, owner-only), one JSON request a connection, one
//! JSON reply.
//!
//! Requests: `{"command": "status"}`, `{"command": "estop"}`,
//! `{"command": "reset"}`, `{"command": "stop"}` (e-stop and stop may say who
//! asks: `"source": "console"`; the event records it), `{"command": "swap", "stage": "beamform", "exec":
//! null, "args": null}`. `supervisor status|estop|reset|stop|swap <run dir>` are
//! the clients. The server answers only its own user: the socket's mode is 0600
//! and each peer's uid is checked as well (`SO_PEERCRED`).

use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::Duration;

pub const SOCKET_FILE: &str = "control.sock";

/// What a client asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Request {
    Status,
    /// `source`: who asks ("console"); `supervisor estop` is the "command line".
    EStop {
        source: Option<String>,
    },
    /// Release an e-stop and bring the arm back to standby (a person has
    /// looked and says it is safe); the robot stage then tracks again.
    Reset,
    Stop {
        source: Option<String>,
    },
    /// Start a replacement of `stage` (its executable, or `exec` with
    /// `args`), hand over, stop the old one.
    Swap {
        stage: String,
        exec: Option<String>,
        args: Option<Vec<String>>,
    },
}

impl Request {
    pub fn name(&self) -> &'static str {
        match self {
            Request::Status => "status",
            Request::EStop { .. } => "estop",
            Request::Reset => "reset",
            Request::Stop { .. } => "stop",
            Request::Swap { .. } => "swap",
        }
    }

    fn to_json(&self) -> Value {
        match self {
            Request::Swap { stage, exec, args } => json!({"command": "swap", "stage": stage, "exec": exec, "args": args}),
            Request::EStop { source: Some(source) } | Request::Stop { source: Some(source) } => json!({"command": self.name(), "source": source}),
            other => json!({"command": other.name()}),
        }
    }

    fn parse(line: &str) -> Result<Request, String> {
        let v: Value = serde_json::from_str(line).map_err(|e| format!("not JSON: {e}"))?;
        match v.get("command").and_then(Value::as_str) {
            Some("status") => Ok(Request::Status),
            Some("estop") => Ok(Request::EStop { source: source(&v)? }),
            Some("reset") => Ok(Request::Reset),
            Some("stop") => Ok(Request::Stop { source: source(&v)? }),
            Some("swap") => {
                let stage = v.get("stage").and_then(Value::as_str).ok_or("swap: no \"stage\"")?.to_string();
                let exec = v.get("exec").and_then(Value::as_str).map(String::from);
                let args = match v.get("args") {
                    None | Some(Value::Null) => None,
                    Some(Value::Array(a)) => {
                        Some(a.iter().map(|x| x.as_str().map(String::from).ok_or("swap: \"args\" holds strings")).collect::<Result<Vec<_>, _>>()?)
                    }
                    Some(_) => return Err("swap: \"args\" is a list of strings".into()),
                };
                Ok(Request::Swap { stage, exec, args })
            }
            Some(other) => Err(format!("unknown command {other:?}: use status, estop, reset, stop or swap")),
            None => Err("no \"command\"".into()),
        }
    }
}

/// Who asks, where a request says: a short name.
fn source(v: &Value) -> Result<Option<String>, String> {
    match v.get("source") {
        None | Some(Value::Null) => Ok(None),
        Some(Value::String(s)) if !s.is_empty() && s.len() <= 32 && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == ' ') => Ok(Some(s.clone())),
        Some(_) => Err("\"source\" is a short name (letters, digits, spaces, dashes; at most 32)".into()),
    }
}

/// The server side, polled by the run loop (never blocks it for long).
pub struct ControlSocket {
    listener: UnixListener,
    path: PathBuf,
}

/// The uid of the process at the other end of `stream`.
fn peer_uid(stream: &UnixStream) -> Option<u32> {
    use std::os::fd::AsRawFd;
    let mut cred = libc::ucred { pid: 0, uid: 0, gid: 0 };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: `cred` and `len` are valid for writes of the sizes given.
    let rc = unsafe { libc::getsockopt(stream.as_raw_fd(), libc::SOL_SOCKET, libc::SO_PEERCRED, (&mut cred as *mut libc::ucred).cast(), &mut len) };
    (rc == 0).then_some(cred.uid)
}

impl ControlSocket {
    /// Binds `control.sock` in the run folder, mode 0600.
    pub fn bind(run_dir: &Path) -> std::io::Result<ControlSocket> {
        let path = run_dir.join(SOCKET_FILE);
        // Owner-only from the moment it exists: no window with a wider mode.
        // SAFETY: umask is process-wide but only changed around this bind.
        let old = unsafe { libc::umask(0o077) };
        let bound = UnixListener::bind(&path);
        unsafe { libc::umask(old) };
        let listener = bound?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
        listener.set_nonblocking(true)?;
        Ok(ControlSocket { listener, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Serves every waiting client: `answer` turns a request into the reply.
    pub fn serve(&self, answer: impl FnMut(Request) -> Value) {
        // SAFETY: geteuid has no preconditions.
        self.serve_for(unsafe { libc::geteuid() }, answer)
    }

    /// As [`ControlSocket::serve`], answering only clients of user `owner`.
    fn serve_for(&self, owner: u32, mut answer: impl FnMut(Request) -> Value) {
        while let Ok((stream, _)) = self.listener.accept() {
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
            let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
            let reply = if peer_uid(&stream) != Some(owner) {
                json!({"ok": false, "error": "refused: this run belongs to another user"})
            } else {
                let mut line = String::new();
                let mut reader = BufReader::new((&stream).take(4096));
                match reader.read_line(&mut line) {
                    Ok(_) => match Request::parse(line.trim()) {
                        Ok(r) => answer(r),
                        Err(e) => json!({"ok": false, "error": e}),
                    },
                    Err(e) => json!({"ok": false, "error": format!("reading the request: {e}")}),
                }
            };
            let mut s = &stream;
            let _ = writeln!(s, "{reply}");
        }
    }
}

impl Drop for ControlSocket {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Why a control command could not be delivered.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{0} is not a run folder that exists")]
    NoRun(PathBuf),
    #[error("no pipeline is running in {0} (it has no control.sock): start one with `supervisor start`")]
    NotRunning(PathBuf),
    #[error("the run in {0} has ended (its control socket no longer answers)")]
    Ended(PathBuf),
    #[error("refused: the run in {0} belongs to another user")]
    OtherUser(PathBuf),
    #[error("talking to the run in {0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("the run in {0} answered: {1}")]
    Refused(PathBuf, String),
}

/// Sends one request to the run in `run_dir`; returns its reply.
pub fn send(run_dir: &Path, request: &Request) -> Result<Value, ClientError> {
    if !run_dir.is_dir() {
        return Err(ClientError::NoRun(run_dir.into()));
    }
    let path = run_dir.join(SOCKET_FILE);
    let stream = UnixStream::connect(&path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => ClientError::NotRunning(run_dir.into()),
        std::io::ErrorKind::ConnectionRefused => ClientError::Ended(run_dir.into()),
        std::io::ErrorKind::PermissionDenied => ClientError::OtherUser(run_dir.into()),
        _ => ClientError::Io(run_dir.into(), e),
    })?;
    let io = |e| ClientError::Io(run_dir.into(), e);
    stream.set_read_timeout(Some(Duration::from_secs(5))).map_err(io)?;
    let mut s = &stream;
    writeln!(s, "{}", request.to_json()).map_err(io)?;
    let mut line = String::new();
    BufReader::new(&stream).read_line(&mut line).map_err(io)?;
    let reply: Value = serde_json::from_str(line.trim()).map_err(|e| ClientError::Io(run_dir.into(), std::io::Error::other(e)))?;
    if reply["ok"] == false {
        return Err(ClientError::Refused(run_dir.into(), reply["error"].as_str().unwrap_or("?").to_string()));
    }
    Ok(reply)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_answered_and_the_socket_is_owner_only() {
        let dir = std::env::temp_dir().join(format!("tandem-control-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let server = ControlSocket::bind(&dir).unwrap();
        let mode = std::fs::metadata(server.path()).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let client = {
            let dir = dir.clone();
            std::thread::spawn(move || (send(&dir, &Request::Status), send(&dir, &Request::EStop { source: None })))
        };
        let mut seen = Vec::new();
        let until = std::time::Instant::now() + Duration::from_secs(5);
        while seen.len() < 2 && std::time::Instant::now() < until {
            server.serve(|r| {
                let reply = json!({"ok": true, "command": r.name()});
                seen.push(r);
                reply
            });
            std::thread::sleep(Duration::from_millis(5));
        }
        let (status, estop) = client.join().unwrap();
        assert_eq!(status.unwrap()["command"], "status");
        assert_eq!(estop.unwrap()["command"], "estop");
        assert_eq!(seen, [Request::Status, Request::EStop { source: None }]);
        // A client of another user is refused, whatever it asks.
        let other = {
            let dir = dir.clone();
            std::thread::spawn(move || send(&dir, &Request::EStop { source: None }))
        };
        // SAFETY: geteuid has no preconditions.
        let someone_else = unsafe { libc::geteuid() } + 1;
        let until = std::time::Instant::now() + Duration::from_secs(5);
        while !other.is_finished() && std::time::Instant::now() < until {
            server.serve_for(someone_else, |_| panic!("a request from another user was acted on"));
            std::thread::sleep(Duration::from_millis(5));
        }
        let refused = other.join().unwrap().unwrap_err().to_string();
        assert!(refused.contains("belongs to another user"), "{refused}");
        drop(server);
        assert!(matches!(send(&dir, &Request::Status), Err(ClientError::NotRunning(_))));
        assert!(matches!(send(&dir.join("nope"), &Request::Status), Err(ClientError::NoRun(_))));
        let swap = Request::Swap { stage: "beamform".into(), exec: Some("/x/das".into()), args: Some(vec!["--fast".into()]) };
        assert_eq!(Request::parse(&swap.to_json().to_string()).unwrap(), swap);
        assert!(Request::parse("{\"command\": \"dance\"}").unwrap_err().contains("unknown command"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
