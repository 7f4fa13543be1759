//! The OpenIGTLink server 3D Slicer connects to (OpenIGTLinkIF, client,
//! 127.0.0.1, port 18944): every connected client gets the messages the
//! console sends, through a short queue of its own, so a slow or stalled
//! receiver loses messages (counted) and never holds the console. What a
//! client sends is read and dropped, each message bounded and checked
//! (`igtl::read_message`); a malformed one closes that client only.

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Messages waiting for one client: a few volumes' worth.
const QUEUE: usize = 8;
pub const MAX_CLIENTS: usize = 8;
/// The largest message a client may send us (Slicer sends small queries).
const MAX_IN_BYTES: u64 = 1 << 20;
/// A client that takes none of a message for this long is dropped.
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

type Bytes = Arc<Vec<u8>>;

struct Client {
    queue: SyncSender<Bytes>,
    /// Set by the client's reader or writer when its connection ends, so the
    /// client is gone at once, not at the next message its writer fails on.
    closed: Arc<AtomicBool>,
}

impl Client {
    fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Relaxed)
    }
}

#[derive(Default)]
struct Shared {
    clients: Mutex<Vec<Client>>,
    /// What a client gets as soon as it connects (the safety state).
    greeting: Mutex<Vec<Bytes>>,
    sent: AtomicU64,
    dropped: AtomicU64,
    connections: AtomicU64,
}

pub struct IgtlServer {
    shared: Arc<Shared>,
    port: u16,
}

/// Counts for the console's state.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct IgtlCounts {
    pub clients: usize,
    pub connections: u64,
    pub messages_sent: u64,
    pub messages_dropped: u64,
}

impl IgtlServer {
    /// Listens on `address` (port 0: any free port) and accepts clients on
    /// a thread of its own.
    pub fn bind(address: SocketAddr) -> std::io::Result<IgtlServer> {
        let listener = TcpListener::bind(address)?;
        let port = listener.local_addr()?.port();
        let shared = Arc::new(Shared::default());
        let accepting = shared.clone();
        std::thread::Builder::new().name("igtl-accept".into()).spawn(move || {
            for stream in listener.incoming().flatten() {
                accept(&accepting, stream);
            }
        })?;
        Ok(IgtlServer { shared, port })
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// Sends one whole message to every client.
    pub fn send(&self, message: Vec<u8>) {
        let message = Arc::new(message);
        let mut clients = self.shared.clients.lock().unwrap_or_else(|p| p.into_inner());
        clients.retain(|c| !c.is_closed());
        clients.retain(|c| match c.queue.try_send(message.clone()) {
            Ok(()) => {
                self.shared.sent.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Full(_)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }

    /// Sends `messages` to every client and keeps them to greet the ones
    /// that connect later (the last state, not a history).
    pub fn send_and_keep(&self, messages: Vec<Vec<u8>>) {
        let messages: Vec<Bytes> = messages.into_iter().map(Arc::new).collect();
        *self.shared.greeting.lock().unwrap_or_else(|p| p.into_inner()) = messages.clone();
        for m in messages {
            self.send(m.to_vec());
        }
    }

    pub fn counts(&self) -> IgtlCounts {
        IgtlCounts {
            clients: self.shared.clients.lock().map(|c| c.iter().filter(|c| !c.is_closed()).count()).unwrap_or(0),
            connections: self.shared.connections.load(Ordering::Relaxed),
            messages_sent: self.shared.sent.load(Ordering::Relaxed),
            messages_dropped: self.shared.dropped.load(Ordering::Relaxed),
        }
    }
}

fn accept(shared: &Arc<Shared>, stream: TcpStream) {
    let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
    clients.retain(|c| !c.is_closed());
    if clients.len() >= MAX_CLIENTS {
        let _ = stream.shutdown(Shutdown::Both);
        return;
    }
    let (Ok(reading), Ok(())) = (stream.try_clone(), stream.set_write_timeout(Some(WRITE_TIMEOUT))) else { return };
    let _ = stream.set_nodelay(true);
    let (queue, waiting) = sync_channel::<Bytes>(QUEUE);
    for m in shared.greeting.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        let _ = queue.try_send(m.clone());
    }
    let closed = Arc::new(AtomicBool::new(false));
    let closed_by_writer = closed.clone();
    let started = std::thread::Builder::new().name("igtl-write".into()).spawn(move || write_to(stream, waiting, &closed_by_writer));
    if started.is_err() {
        return;
    }
    let closed_by_reader = closed.clone();
    let _ = std::thread::Builder::new().name("igtl-read".into()).spawn(move || read_from(reading, &closed_by_reader));
    clients.push(Client { queue, closed });
    shared.connections.fetch_add(1, Ordering::Relaxed);
}

/// Writes the client's queue until a write fails or the client is dropped
/// from the list (its queue's sender gone).
fn write_to(mut stream: TcpStream, waiting: Receiver<Bytes>, closed: &AtomicBool) {
    for message in waiting {
        if stream.write_all(&message).is_err() {
            break;
        }
    }
    closed.store(true, Ordering::Relaxed);
    let _ = stream.shutdown(Shutdown::Both);
}

/// Reads and drops what the client sends until it closes or sends
/// something malformed; then closes the connection, which ends the writer.
fn read_from(mut stream: TcpStream, closed: &AtomicBool) {
    while igtl::read_message(&mut stream, MAX_IN_BYTES).is_ok() {}
    closed.store(true, Ordering::Relaxed);
    let _ = stream.shutdown(Shutdown::Both);
}

#[cfg(test)]
mod tests {
    use super::*;
    use igtl::{Pose, Timestamp, message, read_message, read_transform, transform_content};
    use std::io::Read;
    use std::time::Instant;

    fn loopback() -> SocketAddr {
        "127.0.0.1:0".parse().unwrap()
    }

    fn transform(x: f64) -> Vec<u8> {
        message("TRANSFORM", "Probe", Timestamp::default(), &transform_content(&Pose::translation([x, 0.0, 0.0]))).unwrap()
    }

    fn wait_for(mut done: impl FnMut() -> bool) {
        let until = Instant::now() + Duration::from_secs(5);
        while !done() {
            assert!(Instant::now() < until, "timed out");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn a_client_gets_the_kept_state_then_what_is_sent() {
        let server = IgtlServer::bind(loopback()).unwrap();
        server.send_and_keep(vec![transform(1.0)]);
        let mut client = TcpStream::connect(("127.0.0.1", server.port())).unwrap();
        client.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        wait_for(|| server.counts().clients == 1);
        server.send(transform(2.0));
        for expected in [1.0, 2.0] {
            let m = read_message(&mut client, 1 << 20).unwrap();
            assert_eq!(read_transform(&m.content).unwrap().translation_mm[0], expected);
        }
    }

    #[test]
    fn a_client_that_sends_garbage_is_closed_and_the_others_go_on() {
        let server = IgtlServer::bind(loopback()).unwrap();
        let mut bad = TcpStream::connect(("127.0.0.1", server.port())).unwrap();
        let mut good = TcpStream::connect(("127.0.0.1", server.port())).unwrap();
        good.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        bad.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        wait_for(|| server.counts().clients == 2);
        // A header that claims version 9: malformed, so the server closes it.
        let mut garbage = transform(0.0);
        garbage[1] = 9;
        bad.write_all(&garbage).unwrap();
        let mut rest = Vec::new();
        assert_eq!(bad.read_to_end(&mut rest).unwrap_or(0), 0, "closed by the server");
        // Gone from the count at once, with nothing sent since.
        wait_for(|| server.counts().clients == 1);
        server.send(transform(3.0));
        assert_eq!(read_transform(&read_message(&mut good, 1 << 20).unwrap().content).unwrap().translation_mm[0], 3.0);
        assert_eq!(server.counts().messages_sent, 1, "sent to the good client only");
    }

    #[test]
    fn a_client_that_reads_nothing_loses_messages_and_holds_no_one() {
        let server = IgtlServer::bind(loopback()).unwrap();
        let _stalled = TcpStream::connect(("127.0.0.1", server.port())).unwrap();
        wait_for(|| server.counts().clients == 1);
        let big = vec![0u8; 1 << 20];
        let started = Instant::now();
        for _ in 0..64 {
            server.send(big.clone());
        }
        assert!(started.elapsed() < Duration::from_secs(1), "sending never waits for a client");
        assert!(server.counts().messages_dropped > 0);
    }
}
