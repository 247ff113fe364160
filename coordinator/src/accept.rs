//! Accept loops that slow, idle or hostile clients cannot stall: a cap on the connections held
//! at once, a growing pause when `accept` itself fails (out of file descriptors: EMFILE, ENFILE)
//! instead of a spin, and for gRPC a deadline on a new connection's first bytes, the oldest
//! still-silent connection making room when too many wait.
//!
//! Both the metrics endpoint ([`crate::metrics`]) and the gRPC server ([`crate::service`]) accept
//! through [`accept`]. The gRPC side hands hyper only connections that have sent their first
//! bytes ([`grpc_incoming`]): hyper waits for an HTTP/2 preface without any deadline, and its
//! keep-alive pings, which drop dead or mute peers, start only once the preface is in.

use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures::Stream;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc, oneshot};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// The pause after each failed `accept`: doubles from `first` up to `max`, and starts over after
/// a success. Failing accepts mean the process is out of descriptors; retrying at once only
/// burns the CPU the connections that would free them need.
#[derive(Debug, Clone)]
pub struct AcceptBackoff {
    first: Duration,
    max: Duration,
    next: Duration,
}

impl AcceptBackoff {
    pub fn new(first: Duration, max: Duration) -> Self {
        AcceptBackoff { first, max, next: first }
    }

    /// How long to wait after one more failure.
    pub fn failed(&mut self) -> Duration {
        let pause = self.next;
        self.next = (self.next * 2).min(self.max);
        pause
    }

    pub fn succeeded(&mut self) {
        self.next = self.first;
    }
}

impl Default for AcceptBackoff {
    fn default() -> Self {
        AcceptBackoff::new(Duration::from_millis(5), Duration::from_secs(1))
    }
}

/// At most one warning per `every` about a recurring event, counting the ones it held back, so
/// a flood of connections cannot flood the log as well.
#[derive(Debug, Clone)]
pub struct Throttle {
    every: Duration,
    last: Option<Instant>,
    held: u64,
}

impl Throttle {
    pub fn new(every: Duration) -> Self {
        Throttle { every, last: None, held: 0 }
    }

    /// `Some(n)` when a warning is due at `now`: `n` events happened since the last one (this
    /// one included).
    pub fn hit(&mut self, now: Instant) -> Option<u64> {
        self.held += 1;
        if self.last.is_some_and(|t| now.saturating_duration_since(t) < self.every) {
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.held))
    }
}

impl Default for Throttle {
    fn default() -> Self {
        Throttle::new(Duration::from_secs(10))
    }
}

/// The next connection on `listener`. A failing `accept` is retried after the backoff's pause,
/// with a (throttled) warning; `server` names the listener in it.
pub async fn accept(
    listener: &TcpListener,
    backoff: &mut AcceptBackoff,
    warnings: &mut Throttle,
    server: &'static str,
) -> (TcpStream, SocketAddr) {
    loop {
        match listener.accept().await {
            Ok(connection) => {
                backoff.succeeded();
                return connection;
            }
            Err(e) => {
                let pause = backoff.failed();
                if let Some(failures) = warnings.hit(Instant::now()) {
                    tracing::warn!(
                        server,
                        error = %e,
                        failures,
                        pause_ms = pause.as_millis() as u64,
                        "accept failed; pausing before the next try (out of file descriptors? see `ulimit -n`)"
                    );
                }
                tokio::time::sleep(pause).await;
            }
        }
    }
}

/// What the gRPC listener allows.
#[derive(Clone, Debug)]
pub struct GrpcLimits {
    /// Connections held at once, silent or speaking; one more is closed as soon as it is
    /// accepted. Every worker holds one, a `hyworld status` or `job` one more for its call.
    pub max_connections: usize,
    /// Connections that have not yet sent their first bytes; a new one over this closes the
    /// oldest of them, so a flood of idle connections cannot keep a real client out.
    pub max_silent: usize,
    /// How long a new connection has to send its first bytes (an HTTP/2 client sends its
    /// preface, a TLS client its hello, at once).
    pub first_bytes_within: Duration,
}

impl Default for GrpcLimits {
    fn default() -> Self {
        GrpcLimits { max_connections: 1024, max_silent: 16, first_bytes_within: Duration::from_secs(10) }
    }
}

/// The bytes a connection must send before hyper sees it: the length of the HTTP/2 client
/// preface (`PRI * HTTP/2.0…`); a TLS ClientHello is longer.
const FIRST_BYTES: usize = 24;

/// A gRPC connection that has spoken. It holds its place under [`GrpcLimits::max_connections`]
/// until hyper drops it.
pub struct Admitted {
    stream: TcpStream,
    _slot: OwnedSemaphorePermit,
}

impl AsyncRead for Admitted {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Admitted {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

impl Connected for Admitted {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

/// The connections still to send their first bytes, oldest first, each with the sender that
/// closes it.
#[derive(Default)]
struct Silent {
    next_id: u64,
    waiting: VecDeque<(u64, SocketAddr, oneshot::Sender<()>)>,
}

impl Silent {
    /// Enter a new connection, closing the oldest if `max` already wait; returns its id, the
    /// receiver that tells it to close, and the address of the one closed for it.
    fn enter(&mut self, peer: SocketAddr, max: usize) -> (u64, oneshot::Receiver<()>, Option<SocketAddr>) {
        let evicted = if self.waiting.len() >= max.max(1) {
            self.waiting.pop_front().map(|(_, addr, close)| {
                let _ = close.send(());
                addr
            })
        } else {
            None
        };
        let (close, closed) = oneshot::channel();
        let id = self.next_id;
        self.next_id += 1;
        self.waiting.push_back((id, peer, close));
        (id, closed, evicted)
    }

    fn leave(&mut self, id: u64) {
        self.waiting.retain(|(i, _, _)| *i != id);
    }
}

/// Accept gRPC connections on `listener` under `limits`, yielding those that have spoken, for
/// `Server::serve_with_incoming*`. The accept task stops when the stream is dropped (the server
/// shut down), which closes the listener.
pub fn grpc_incoming(listener: TcpListener, limits: GrpcLimits) -> impl Stream<Item = io::Result<Admitted>> {
    let (tx, rx) = mpsc::channel::<Admitted>(limits.max_silent.max(1));
    tokio::spawn(accept_grpc(listener, limits, tx));
    futures::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|c| (Ok(c), rx)) })
}

async fn accept_grpc(listener: TcpListener, limits: GrpcLimits, tx: mpsc::Sender<Admitted>) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let silent = Arc::new(Mutex::new(Silent::default()));
    let (mut backoff, mut accept_warnings) = (AcceptBackoff::default(), Throttle::default());
    let (mut over_cap, mut evictions) = (Throttle::default(), Throttle::default());
    loop {
        let (stream, peer) = tokio::select! {
            _ = tx.closed() => return,
            connection = accept(&listener, &mut backoff, &mut accept_warnings, "gRPC") => connection,
        };
        let Some(slot) = take_slot(&slots, &mut over_cap, peer, limits.max_connections, "gRPC") else {
            continue;
        };
        let (id, closed, evicted) = lock(&silent).enter(peer, limits.max_silent);
        if let Some(oldest) = evicted
            && let Some(closed) = evictions.hit(Instant::now())
        {
            tracing::warn!(
                %oldest,
                closed,
                max_silent = limits.max_silent,
                "too many gRPC connections that have sent nothing; closing the oldest of them"
            );
        }
        let (tx, silent, within) = (tx.clone(), silent.clone(), limits.first_bytes_within);
        tokio::spawn(async move {
            let spoke = tokio::select! {
                spoke = first_bytes(&stream) => spoke,
                _ = tokio::time::sleep(within) => Err(io::Error::new(io::ErrorKind::TimedOut, "timed out")),
                _ = closed => Err(io::Error::other("closed to make room for a newer connection")),
            };
            lock(&silent).leave(id);
            match spoke {
                Ok(true) => {
                    // Dead peers of an idle connection: the HTTP/2 keep-alive finds them; the
                    // TCP one also covers a peer that vanished mid-frame.
                    let keepalive = socket2::TcpKeepalive::new().with_time(Duration::from_secs(30));
                    let _ = socket2::SockRef::from(&stream).set_tcp_keepalive(&keepalive);
                    let _ = stream.set_nodelay(true);
                    let _ = tx.send(Admitted { stream, _slot: slot }).await;
                }
                Ok(false) => {}
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                    tracing::warn!(%peer, within_s = within.as_secs_f64(), "gRPC connection sent nothing in time; closed");
                }
                Err(e) => tracing::debug!(%peer, error = %e, "gRPC connection closed before it spoke"),
            }
        });
    }
}

/// A connection slot for `peer` of a listener capped at `max` (`what` names it), or `None` when
/// all are taken: the connection is then closed at once, with a throttled warning.
pub fn take_slot(
    slots: &Arc<Semaphore>,
    over_cap: &mut Throttle,
    peer: SocketAddr,
    max: usize,
    what: &str,
) -> Option<OwnedSemaphorePermit> {
    let slot = slots.clone().try_acquire_owned().ok();
    if slot.is_none()
        && let Some(refused) = over_cap.hit(Instant::now())
    {
        tracing::warn!(%peer, refused, max_connections = max, "{what} connection cap reached; closing new connections at once");
    }
    slot
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Whether the peer has sent [`FIRST_BYTES`] bytes (`false`: it closed first). Peeks, so that
/// hyper still reads them.
async fn first_bytes(stream: &TcpStream) -> io::Result<bool> {
    let mut buf = [0u8; FIRST_BYTES];
    loop {
        let n = stream.peek(&mut buf).await?;
        if n == 0 {
            return Ok(false);
        }
        if n == FIRST_BYTES {
            return Ok(true);
        }
        // Some of them: `peek` would return at once again, so look again a little later.
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    #[test]
    fn the_backoff_doubles_to_its_cap_and_starts_over_after_a_success() {
        let mut b = AcceptBackoff::new(Duration::from_millis(5), Duration::from_millis(40));
        let pauses: Vec<u128> = (0..6).map(|_| b.failed().as_millis()).collect();
        assert_eq!(pauses, [5, 10, 20, 40, 40, 40]);
        b.succeeded();
        assert_eq!(b.failed(), Duration::from_millis(5));
    }

    #[test]
    fn a_throttle_warns_once_per_period_and_counts_what_it_held_back() {
        let mut t = Throttle::new(Duration::from_secs(10));
        let t0 = Instant::now();
        assert_eq!(t.hit(t0), Some(1));
        assert_eq!(t.hit(t0 + Duration::from_secs(1)), None);
        assert_eq!(t.hit(t0 + Duration::from_secs(2)), None);
        assert_eq!(t.hit(t0 + Duration::from_secs(11)), Some(3));
    }

    /// Whether the server side of `s` has been closed (EOF or reset within `within`).
    async fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
        use tokio::io::AsyncReadExt;
        let mut b = [0u8; 1];
        matches!(tokio::time::timeout(within, s.read(&mut b)).await, Ok(Ok(0) | Err(_)))
    }

    #[tokio::test]
    async fn silent_connections_make_room_and_time_out_while_one_that_speaks_gets_through() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let limits = GrpcLimits { max_connections: 8, max_silent: 2, first_bytes_within: Duration::from_millis(500) };
        let mut incoming = Box::pin(grpc_incoming(listener, limits));
        let mut idle = Vec::new();
        for _ in 0..3 {
            idle.push(TcpStream::connect(addr).await.unwrap());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // Three silent ones, two allowed: the first was closed for the third.
        assert!(closed_within(&mut idle[0], Duration::from_millis(300)).await, "the oldest silent one stays open");
        let mut speaker = TcpStream::connect(addr).await.unwrap();
        speaker.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").await.unwrap();
        let admitted = tokio::time::timeout(Duration::from_secs(2), futures::StreamExt::next(&mut incoming))
            .await
            .expect("the speaker is handed on")
            .unwrap()
            .unwrap();
        assert_eq!(admitted.connect_info().remote_addr(), Some(speaker.local_addr().unwrap()));
        // The rest of the silent ones are closed at the deadline.
        for s in &mut idle[1..] {
            assert!(closed_within(s, Duration::from_secs(2)).await, "a silent connection outlived its deadline");
        }
    }

    #[tokio::test]
    async fn over_the_cap_a_new_connection_is_closed_at_once() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let limits = GrpcLimits { max_connections: 2, max_silent: 4, first_bytes_within: Duration::from_secs(30) };
        let _incoming = Box::pin(grpc_incoming(listener, limits));
        let mut held = Vec::new();
        for _ in 0..2 {
            held.push(TcpStream::connect(addr).await.unwrap());
        }
        let mut third = TcpStream::connect(addr).await.unwrap();
        assert!(closed_within(&mut third, Duration::from_secs(2)).await, "the connection over the cap stays open");
        assert!(
            !closed_within(&mut held[0], Duration::from_millis(200)).await,
            "a connection under the cap was closed"
        );
    }
}
