//! The `tcp` backend: one process per rank on any hosts. Each rank connects to its ring
//! successor and accepts its predecessor, after a handshake (job token, generation, rank, world,
//! and the group id the coordinator handed out) that refuses strangers and stale generations.
//! Every accepted connection's hello is read on its own thread under its own short deadline, so
//! a silent or dripping stranger on the ring port is dropped without delaying the real peer. A
//! writer thread sends while the caller receives and adds, and every read and write has a
//! timeout, so a dead peer is an error naming its rank and address, never a hang. The ring
//! algorithms (all-reduce, reduce-scatter, all-gather, broadcast) are `ring`'s, the same as
//! `local`'s.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::ring::{self, RingLink};
use super::{Collective, FlightRecorder, Parts};
use crate::{Error, Result};

const MAGIC: &[u8; 4] = b"HYWR";
const VERSION: u32 = 2;

/// How long an accepted connection has, in total, to deliver its hello; a real peer sends it
/// right after connecting. (Capped by the collective timeout.)
const HELLO_DEADLINE: Duration = Duration::from_secs(5);
/// Hellos read at once; further connections wait in the listen backlog until one is done, so
/// a flood of strangers costs threads only up to this.
const HELLOS_IN_FLIGHT: usize = 16;

/// How to join a TCP group.
#[derive(Clone, Debug)]
pub struct TcpGroupConfig {
    pub rank: usize,
    /// Ring listen address of every rank, in rank order.
    pub peers: Vec<String>,
    /// Shared job token; peers presenting another are refused.
    pub token: String,
    /// Job generation; a peer from another generation is refused.
    pub generation: u64,
    /// The group id every rank got from the coordinator (rank 0's proposal, see
    /// [`super::propose_group_id`]); a peer presenting another is refused. Empty outside a job.
    pub group_id: Vec<u8>,
    /// Connect deadline and per-read/write timeout.
    pub timeout: Duration,
    /// Set from another thread to give up connecting (the generation ended meanwhile).
    pub cancel: Option<Arc<AtomicBool>>,
}

impl TcpGroupConfig {
    fn cancelled(&self) -> Result<()> {
        match &self.cancel {
            Some(flag) if flag.load(Ordering::SeqCst) => {
                Err(Error::Aborted(format!("rank {}: joining the ring was cancelled", self.rank)))
            }
            _ => Ok(()),
        }
    }
}

/// Why an acceptor refused a connection.
#[repr(u8)]
enum Verdict {
    Accepted = 0,
    Refused = 1,
}

/// An I/O error in words: a socket timeout (`WouldBlock`/`TimedOut`, which std reports as
/// "Resource temporarily unavailable (os error 11)") reads as a timeout.
fn describe(e: &std::io::Error) -> String {
    match e.kind() {
        ErrorKind::WouldBlock | ErrorKind::TimedOut => "timed out".to_string(),
        ErrorKind::UnexpectedEof => "closed the connection".to_string(),
        _ => e.to_string(),
    }
}

fn io_err(what: String) -> impl Fn(std::io::Error) -> Error {
    move |e| Error::Invalid(format!("{what}: {}", describe(&e)))
}

/// Reads from a socket until `deadline` in total, however the bytes trickle in: every read gets
/// the time left as its socket timeout. Running out is a `TimedOut` error.
struct ReadUntil<'a> {
    socket: &'a TcpStream,
    deadline: Instant,
}

impl Read for ReadUntil<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::Error::new(ErrorKind::TimedOut, "timed out"));
        }
        self.socket.set_read_timeout(Some(left))?;
        match (&mut &*self.socket).read(buf) {
            Err(e) if e.kind() == ErrorKind::WouldBlock => Err(std::io::Error::new(ErrorKind::TimedOut, "timed out")),
            other => other,
        }
    }
}

fn write_hello(s: &mut TcpStream, cfg: &TcpGroupConfig) -> std::io::Result<()> {
    let mut msg = Vec::with_capacity(32 + cfg.token.len());
    msg.extend_from_slice(MAGIC);
    msg.extend_from_slice(&VERSION.to_le_bytes());
    msg.extend_from_slice(&(cfg.rank as u32).to_le_bytes());
    msg.extend_from_slice(&(cfg.peers.len() as u32).to_le_bytes());
    msg.extend_from_slice(&cfg.generation.to_le_bytes());
    msg.extend_from_slice(&(cfg.token.len() as u32).to_le_bytes());
    msg.extend_from_slice(cfg.token.as_bytes());
    msg.extend_from_slice(&(cfg.group_id.len() as u32).to_le_bytes());
    msg.extend_from_slice(&cfg.group_id);
    s.write_all(&msg)
}

struct Hello {
    rank: usize,
    world: usize,
    generation: u64,
    token: String,
    group_id: Vec<u8>,
}

fn read_u32(s: &mut impl Read) -> std::io::Result<u32> {
    let mut b = [0u8; 4];
    s.read_exact(&mut b)?;
    Ok(u32::from_le_bytes(b))
}

fn read_hello(s: &mut impl Read) -> std::io::Result<std::result::Result<Hello, String>> {
    let mut magic = [0u8; 4];
    s.read_exact(&mut magic)?;
    if &magic != MAGIC {
        return Ok(Err("not a hyworld ring peer (bad magic)".into()));
    }
    let version = read_u32(s)?;
    if version != VERSION {
        return Ok(Err(format!("protocol version {version}, expected {VERSION}")));
    }
    let rank = read_u32(s)? as usize;
    let world = read_u32(s)? as usize;
    let mut g = [0u8; 8];
    s.read_exact(&mut g)?;
    let len = read_u32(s)? as usize;
    if len > 4096 {
        return Ok(Err("token too long".into()));
    }
    let mut token = vec![0u8; len];
    s.read_exact(&mut token)?;
    let id_len = read_u32(s)? as usize;
    if id_len > 4096 {
        return Ok(Err("group id too long".into()));
    }
    let mut group_id = vec![0u8; id_len];
    s.read_exact(&mut group_id)?;
    Ok(Ok(Hello {
        rank,
        world,
        generation: u64::from_le_bytes(g),
        token: String::from_utf8_lossy(&token).into(),
        group_id,
    }))
}

fn write_verdict(s: &mut TcpStream, verdict: Verdict, reason: &str) -> std::io::Result<()> {
    let mut msg = vec![verdict as u8];
    msg.extend_from_slice(&(reason.len() as u32).to_le_bytes());
    msg.extend_from_slice(reason.as_bytes());
    s.write_all(&msg)
}

/// Accept connections until the right predecessor arrives. Each connection's hello is read and
/// checked on its own thread ([`screen_hello`]); strangers are refused or dropped there, with a
/// warning naming their address, while this loop goes on accepting.
fn accept_predecessor(listener: TcpListener, cfg: &TcpGroupConfig, deadline: Instant) -> Result<TcpStream> {
    let world = cfg.peers.len();
    let prev = (cfg.rank + world - 1) % world;
    listener.set_nonblocking(true).map_err(io_err("collective: listener".into()))?;
    let shared = Arc::new(cfg.clone());
    let (found, predecessor) = channel::<(TcpStream, SocketAddr)>();
    let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    loop {
        if let Ok((mut s, from)) = predecessor.try_recv() {
            s.set_write_timeout(Some(cfg.timeout)).ok();
            write_verdict(&mut s, Verdict::Accepted, "")
                .map_err(io_err(format!("collective: rank {prev} at {from}")))?;
            s.set_nodelay(true).ok();
            return Ok(s);
        }
        let accepted = if in_flight.load(Ordering::SeqCst) < HELLOS_IN_FLIGHT {
            match listener.accept() {
                Ok(connection) => Some(connection),
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::WouldBlock | ErrorKind::ConnectionAborted | ErrorKind::Interrupted
                    ) =>
                {
                    None
                }
                Err(e) => return Err(Error::Invalid(format!("collective: accept on {}: {e}", cfg.peers[cfg.rank]))),
            }
        } else {
            None
        };
        match accepted {
            Some((s, from)) => {
                let hello_deadline = Instant::now() + HELLO_DEADLINE.min(cfg.timeout);
                let (cfg, found, in_flight) = (shared.clone(), found.clone(), in_flight.clone());
                in_flight.fetch_add(1, Ordering::SeqCst);
                let spawned = std::thread::Builder::new().name(format!("ring-hello-{}", cfg.rank)).spawn({
                    let in_flight = in_flight.clone();
                    move || {
                        if let Some(s) = screen_hello(s, from, &cfg, prev, hello_deadline) {
                            let _ = found.send((s, from));
                        }
                        in_flight.fetch_sub(1, Ordering::SeqCst);
                    }
                });
                if let Err(e) = spawned {
                    in_flight.fetch_sub(1, Ordering::SeqCst);
                    tracing::warn!(%from, error = %e, "ring handshake: cannot start a thread for the hello; dropped");
                }
            }
            None => {
                cfg.cancelled()?;
                if Instant::now() > deadline {
                    return Err(Error::Invalid(format!(
                        "collective: rank {prev} ({}) did not connect: timed out after {:?}",
                        cfg.peers[prev], cfg.timeout
                    )));
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

/// Read and check the hello of a connection from `from` within `deadline`: the stream if it is
/// the predecessor `prev` of this generation's ring; otherwise it is refused (with the reason
/// written back) or dropped, and named in a warning.
fn screen_hello(
    s: TcpStream,
    from: SocketAddr,
    cfg: &TcpGroupConfig,
    prev: usize,
    deadline: Instant,
) -> Option<TcpStream> {
    let world = cfg.peers.len();
    if let Err(e) = s.set_nonblocking(false) {
        tracing::warn!(%from, error = %e, "ring handshake: unusable connection, dropped");
        return None;
    }
    let hello = match read_hello(&mut ReadUntil { socket: &s, deadline }) {
        Ok(h) => h,
        Err(e) => {
            tracing::warn!(%from, rank = cfg.rank, error = %describe(&e), "ring handshake: no complete hello, dropped");
            return None;
        }
    };
    let refusal = match &hello {
        Err(why) => Some(why.clone()),
        Ok(h) if !crate::secret::tokens_match(&h.token, &cfg.token) => Some("wrong job token".to_string()),
        Ok(h) if h.generation != cfg.generation => {
            Some(format!("generation {} is not the current generation {}", h.generation, cfg.generation))
        }
        Ok(h) if h.world != world => Some(format!("world size {} differs from {world}", h.world)),
        Ok(h) if h.group_id != cfg.group_id => {
            Some("another communicator group (its group id is not the one the coordinator gave)".into())
        }
        Ok(h) if h.rank != prev => Some(format!("rank {} is not my predecessor {prev}", h.rank)),
        Ok(_) => None,
    };
    match refusal {
        Some(why) => {
            tracing::warn!(%from, rank = cfg.rank, reason = %why, "ring handshake refused");
            let mut s = s;
            s.set_write_timeout(Some(HELLO_DEADLINE)).ok();
            let _ = write_verdict(&mut s, Verdict::Refused, &why);
            None
        }
        None => Some(s),
    }
}

/// Connect to the successor and pass its handshake.
fn connect_successor(cfg: &TcpGroupConfig, deadline: Instant) -> Result<TcpStream> {
    let world = cfg.peers.len();
    let next = (cfg.rank + 1) % world;
    let addr_text = &cfg.peers[next];
    let addr: SocketAddr = addr_text
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| Error::Invalid(format!("collective: rank {next} address {addr_text} does not resolve")))?;
    loop {
        match TcpStream::connect_timeout(&addr, Duration::from_millis(500)) {
            Ok(mut s) => {
                let peer = format!("collective: rank {next} ({addr_text})");
                s.set_write_timeout(Some(cfg.timeout)).ok();
                write_hello(&mut s, cfg).map_err(io_err(peer.clone()))?;
                // The whole verdict within the timeout, not each of its reads.
                let mut answer = ReadUntil { socket: &s, deadline: Instant::now() + cfg.timeout };
                let verdict_err = |e: std::io::Error| {
                    Error::Invalid(format!("{peer}: no handshake verdict: {} (after {:?})", describe(&e), cfg.timeout))
                };
                let mut verdict = [0u8; 1];
                answer.read_exact(&mut verdict).map_err(verdict_err)?;
                let len = read_u32(&mut answer).map_err(verdict_err)? as usize;
                let mut reason = vec![0u8; len.min(4096)];
                answer.read_exact(&mut reason).map_err(verdict_err)?;
                s.set_read_timeout(Some(cfg.timeout)).ok();
                if verdict[0] != Verdict::Accepted as u8 {
                    return Err(Error::Invalid(format!(
                        "{peer} refused the connection: {}",
                        String::from_utf8_lossy(&reason)
                    )));
                }
                s.set_nodelay(true).ok();
                return Ok(s);
            }
            Err(_) if Instant::now() < deadline => {
                cfg.cancelled()?;
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                return Err(Error::Invalid(format!(
                    "collective: cannot reach rank {next} at {addr_text} within {:?}: {e}",
                    cfg.timeout
                )));
            }
        }
    }
}

enum ToWriter {
    /// A chunk of the caller's buffer (see the `RingLink::send` contract): pointer and length.
    Borrowed(*const f32, usize),
    Flush(Sender<()>),
}

// The pointer is only dereferenced while the ring call that queued it waits in `flush`.
unsafe impl Send for ToWriter {}

/// Stream from the predecessor plus a writer thread for the successor.
struct TcpLink {
    /// A handle on the predecessor's socket, to unblock the reader thread on teardown.
    reader: TcpStream,
    frames: Receiver<std::result::Result<Vec<f32>, String>>,
    recycle: Sender<Vec<f32>>,
    reader_thread: Option<std::thread::JoinHandle<()>>,
    prev: String,
    next: String,
    to_writer: Option<Sender<ToWriter>>,
    writer_error: Arc<Mutex<Option<String>>>,
    /// A handle on the writer's socket, to unblock it when the link is torn down.
    writer_socket: TcpStream,
    writer_thread: Option<std::thread::JoinHandle<()>>,
    timeout: Duration,
}

impl TcpLink {
    /// Stop the writer and wait for it, so that no borrowed chunk outlives a failed call.
    fn shut_down(&mut self) {
        self.to_writer = None;
        let _ = self.writer_socket.shutdown(std::net::Shutdown::Both);
        let _ = self.reader.shutdown(std::net::Shutdown::Both);
        if let Some(t) = self.writer_thread.take() {
            let _ = t.join();
        }
        if let Some(t) = self.reader_thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for TcpLink {
    fn drop(&mut self) {
        self.shut_down();
    }
}

fn as_bytes(v: &[f32]) -> &[u8] {
    // f32 has no invalid bit patterns and the wire format is little-endian (checked below).
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

fn as_bytes_mut(v: &mut [f32]) -> &mut [u8] {
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut u8, std::mem::size_of_val(v)) }
}

#[cfg(not(target_endian = "little"))]
compile_error!("the ring wire format is little-endian f32");

fn writer_loop(mut stream: TcpStream, rx: Receiver<ToWriter>, error: Arc<Mutex<Option<String>>>, next: String) {
    while let Ok(msg) = rx.recv() {
        match msg {
            ToWriter::Borrowed(ptr, len) => {
                // Safety: `RingLink::send`'s contract keeps the memory alive and unchanged
                // until the flush that follows it, which waits for this write.
                let chunk = unsafe { std::slice::from_raw_parts(ptr, len) };
                if let Err(e) = write_frame(&mut stream, chunk) {
                    if let Ok(mut slot) = error.lock() {
                        *slot = Some(format!("collective: sending to {next}: {}", describe(&e)));
                    }
                    return;
                }
            }
            ToWriter::Flush(done) => {
                let _ = done.send(());
            }
        }
    }
}

/// One frame of the ring's wire format: the value count (u32 LE), then the values (f32 LE).
pub fn write_frame(stream: &mut impl Write, chunk: &[f32]) -> std::io::Result<()> {
    stream.write_all(&(chunk.len() as u32).to_le_bytes())?;
    stream.write_all(as_bytes(chunk))
}

/// The next frame written by [`write_frame`], into the buffer `buffer` gives (resized); it is
/// asked for only once the header has arrived, so that the reader thread, blocked on the header
/// meanwhile, gets the buffer the caller has handed back by then.
pub fn read_frame(stream: &mut impl Read, buffer: impl FnOnce() -> Vec<f32>) -> std::io::Result<Vec<f32>> {
    let mut header = [0u8; 4];
    stream.read_exact(&mut header)?;
    let len = u32::from_le_bytes(header) as usize;
    // Every frame is at most one ring chunk: refuse a larger length before allocating what the
    // wire says (4 bytes could otherwise ask for 16 GiB).
    if len > ring::CHUNK_ELEMS {
        return Err(std::io::Error::new(
            ErrorKind::InvalidData,
            format!("a frame of {len} values, over the {} of a ring chunk", ring::CHUNK_ELEMS),
        ));
    }
    let mut buf = buffer();
    buf.resize(len, 0.0);
    stream.read_exact(as_bytes_mut(&mut buf))?;
    Ok(buf)
}

/// Frames from the predecessor, read ahead on their own thread so that receiving overlaps the
/// adding and forwarding done by the caller. Buffers come back through `recycle`.
pub(super) fn reader_loop(
    mut stream: TcpStream,
    frames: Sender<std::result::Result<Vec<f32>, String>>,
    recycle: Receiver<Vec<f32>>,
    prev: String,
) {
    loop {
        let read = read_frame(&mut stream, || recycle.try_recv().unwrap_or_default());
        let msg = read.map_err(|e| format!("collective: receiving from {prev}: {}", describe(&e)));
        let failed = msg.is_err();
        if frames.send(msg).is_err() || failed {
            return;
        }
    }
}

impl TcpLink {
    fn next_frame(&mut self, expected: usize) -> Result<Vec<f32>> {
        let frame = match self.frames.recv_timeout(self.timeout) {
            Ok(Ok(f)) => f,
            Ok(Err(msg)) => return Err(Error::Invalid(msg)),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                return Err(Error::Invalid(format!(
                    "collective: receiving from {}: timed out, no data within {:?}",
                    self.prev, self.timeout
                )));
            }
            Err(_) => {
                return Err(Error::Invalid(format!("collective: receiving from {}: the reader stopped", self.prev)));
            }
        };
        if frame.len() != expected {
            return Err(Error::Invalid(format!(
                "collective: {} sent {} values where {expected} were expected (ranks disagree on the buffer)",
                self.prev,
                frame.len()
            )));
        }
        Ok(frame)
    }

    fn writer_failure(&self) -> Error {
        let msg = self.writer_error.lock().ok().and_then(|m| m.clone());
        Error::Invalid(msg.unwrap_or_else(|| format!("collective: the sender to {} stopped", self.next)))
    }
}

impl RingLink for TcpLink {
    fn send(&mut self, chunk: &[f32]) -> Result<()> {
        let tx = self.to_writer.as_ref().ok_or_else(|| self.writer_failure())?;
        tx.send(ToWriter::Borrowed(chunk.as_ptr(), chunk.len())).map_err(|_| self.writer_failure())
    }

    fn recv(&mut self, out: &mut [f32]) -> Result<()> {
        let frame = self.next_frame(out.len())?;
        out.copy_from_slice(&frame);
        let _ = self.recycle.send(frame);
        Ok(())
    }

    fn recv_add(&mut self, acc: &mut [f32]) -> Result<()> {
        let frame = self.next_frame(acc.len())?;
        ring::add_into(acc, &frame);
        let _ = self.recycle.send(frame);
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        let (tx, rx) = channel();
        let to_writer = self.to_writer.as_ref().ok_or_else(|| self.writer_failure())?;
        to_writer.send(ToWriter::Flush(tx)).map_err(|_| self.writer_failure())?;
        rx.recv_timeout(self.timeout).map_err(|_| self.writer_failure())
    }
}

/// One rank of a TCP ring.
pub struct TcpCollective {
    rank: usize,
    world: usize,
    link: Option<TcpLink>,
    recorder: FlightRecorder,
    waited: f64,
}

impl TcpCollective {
    /// Join the group: bind this rank's address, connect and accept, handshake.
    pub fn connect(cfg: &TcpGroupConfig) -> Result<Self> {
        let listener = TcpListener::bind(&cfg.peers[cfg.rank])
            .map_err(io_err(format!("collective: cannot listen on {}", cfg.peers[cfg.rank])))?;
        Self::connect_with(cfg, listener)
    }

    /// Join the group on an already-bound listener.
    pub fn connect_with(cfg: &TcpGroupConfig, listener: TcpListener) -> Result<Self> {
        let world = cfg.peers.len();
        if cfg.rank >= world {
            return Err(Error::Invalid(format!("collective: rank {} outside a world of {world}", cfg.rank)));
        }
        if world == 1 {
            return Ok(TcpCollective {
                rank: 0,
                world: 1,
                link: None,
                recorder: FlightRecorder::default(),
                waited: 0.0,
            });
        }
        let deadline = Instant::now() + cfg.timeout;
        let accept_cfg = cfg.clone();
        let acceptor = std::thread::spawn(move || accept_predecessor(listener, &accept_cfg, deadline));
        let writer_stream = connect_successor(cfg, deadline);
        let reader = acceptor.join().map_err(|_| Error::Invalid("collective: accept thread panicked".into()))?;
        let (writer_stream, reader) = (writer_stream?, reader?);
        let prev_rank = (cfg.rank + world - 1) % world;
        let next_rank = (cfg.rank + 1) % world;
        let next = format!("rank {next_rank} ({})", cfg.peers[next_rank]);
        let (tx, rx) = channel();
        let writer_error = Arc::new(Mutex::new(None));
        let (err2, next2) = (writer_error.clone(), next.clone());
        let writer_socket = writer_stream
            .try_clone()
            .map_err(|e| Error::Invalid(format!("collective: cannot clone the socket to {next}: {e}")))?;
        let writer_thread = std::thread::Builder::new()
            .name(format!("ring-send-{}", cfg.rank))
            .spawn(move || writer_loop(writer_stream, rx, err2, next2))
            .map_err(|e| Error::Invalid(format!("collective: cannot start the sender thread: {e}")))?;
        // The reader thread blocks without a timeout (idle time between steps is not a
        // failure); the caller's wait for a frame carries the timeout instead.
        reader.set_read_timeout(None).ok();
        let reader_stream = reader
            .try_clone()
            .map_err(|e| Error::Invalid(format!("collective: cannot clone the socket from rank {prev_rank}: {e}")))?;
        let (frame_tx, frames) = channel();
        let (recycle, recycled) = channel();
        let prev = format!("rank {prev_rank} ({})", cfg.peers[prev_rank]);
        let prev2 = prev.clone();
        let reader_thread = std::thread::Builder::new()
            .name(format!("ring-recv-{}", cfg.rank))
            .spawn(move || reader_loop(reader_stream, frame_tx, recycled, prev2))
            .map_err(|e| Error::Invalid(format!("collective: cannot start the receiver thread: {e}")))?;
        tracing::info!(rank = cfg.rank, world, generation = cfg.generation, "ring connected");
        Ok(TcpCollective {
            rank: cfg.rank,
            world,
            link: Some(TcpLink {
                reader,
                frames,
                recycle,
                reader_thread: Some(reader_thread),
                prev,
                next,
                to_writer: Some(tx),
                writer_error,
                writer_socket,
                writer_thread: Some(writer_thread),
                timeout: cfg.timeout,
            }),
            recorder: FlightRecorder::default(),
            waited: 0.0,
        })
    }

    fn run(
        &mut self,
        op: &'static str,
        bytes: usize,
        f: impl FnOnce(&mut TcpLink, usize, usize) -> Result<f64>,
    ) -> Result<()> {
        if self.world == 1 {
            return Ok(());
        }
        let Some(link) = self.link.as_mut() else {
            return Err(Error::Invalid(format!(
                "collective: rank {}'s ring is down after an earlier failure",
                self.rank
            )));
        };
        let (rank, world) = (self.rank, self.world);
        let result = self.recorder.record(rank, op, bytes, &mut self.waited, || f(link, rank, world));
        if result.is_err() {
            // The writer may still hold chunks of the caller's buffer: stop it before returning.
            if let Some(mut link) = self.link.take() {
                link.shut_down();
            }
        }
        result
    }
}

/// Breaks a TCP ring from another thread: shutting its sockets down makes any send or receive in
/// flight fail at once (on this rank, and by EOF on its neighbours).
pub struct AbortHandle {
    sockets: Vec<TcpStream>,
}

impl AbortHandle {
    pub fn abort(&self) {
        for s in &self.sockets {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }
}

impl TcpCollective {
    /// A handle that can break this rank's ring from another thread.
    pub fn abort_handle(&self) -> AbortHandle {
        let sockets = self
            .link
            .iter()
            .flat_map(|l| [l.reader.try_clone().ok(), l.writer_socket.try_clone().ok()])
            .flatten()
            .collect();
        AbortHandle { sockets }
    }
}

impl Collective for TcpCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()> {
        self.run("all_reduce", data.len() * 4, |link, rank, world| ring::all_reduce_sum(link, rank, world, data))
    }
    fn all_reduce_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world, "all-reduce")?;
        self.run("all_reduce", data.len() * 4, |link, rank, world| {
            ring::all_reduce_sum_parts(link, rank, world, data, parts)
        })
    }
    fn reduce_scatter_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world, "reduce-scatter")?;
        self.run("reduce_scatter", data.len() * 4, |link, rank, world| {
            ring::reduce_scatter_sum(link, rank, world, data, parts)
        })
    }
    fn all_gather_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world, "all-gather")?;
        self.run("all_gather", data.len() * 4, |link, rank, world| ring::all_gather(link, rank, world, data, parts))
    }
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()> {
        self.run("broadcast", data.len() * 4, |link, rank, world| ring::broadcast(link, rank, world, data, root))
    }
    fn recorder(&self) -> &FlightRecorder {
        &self.recorder
    }
    fn take_wait_seconds(&mut self) -> f64 {
        std::mem::take(&mut self.waited)
    }
}

#[cfg(test)]
impl TcpCollective {
    /// Test hook: a reduce-scatter during which this rank dies (its sockets close, as when its
    /// process is killed) once it has sent `sends` chunks.
    pub(super) fn reduce_scatter_then_die(&mut self, data: &mut [f32], parts: &Parts, sends: usize) -> Result<()> {
        self.run("reduce_scatter", data.len() * 4, |link, rank, world| {
            let mut dying = super::tests::Dying::new(link, sends, TcpLink::shut_down);
            ring::reduce_scatter_sum(&mut dying, rank, world, data, parts)
        })
    }
}
