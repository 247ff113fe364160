//! The ring algorithms over a [`RingLink`].
//!
//! All-reduce = reduce-scatter then all-gather, 2(n−1) steps each moving 1/n of the buffer. Each
//! segment travels in chunks: a chunk received and added is sent on at once (the next step sends
//! exactly the segment just received), so sending, receiving and adding overlap. Segment k starts
//! at rank k and is accumulated `local + incoming` around the ring, the same order every call,
//! so results are reproducible and identical on every rank.

use std::time::Instant;

use super::segment;
use crate::Result;

/// Elements per pipelined chunk (1 MiB of f32).
pub const CHUNK_ELEMS: usize = 256 * 1024;

/// `acc[i] += incoming[i]`, the one place the ring adds (local value first, so every backend
/// rounds identically).
pub fn add_into(acc: &mut [f32], incoming: &[f32]) {
    for (x, y) in acc.iter_mut().zip(incoming) {
        *x += *y;
    }
}

/// The two neighbours of a rank in the ring.
pub trait RingLink: Send {
    /// Queue `chunk` for the successor; may return before it is on the wire.
    ///
    /// Contract (relied on by the TCP link, which sends without copying): the chunk's memory
    /// stays valid and unchanged until the next [`RingLink::flush`] returns. The algorithms
    /// below keep it: a chunk sent is never written again within the call — a segment is
    /// next overwritten only by all-gather data that causally required it to have arrived —
    /// and they flush before returning.
    fn send(&mut self, chunk: &[f32]) -> Result<()>;
    /// Receive the next chunk from the predecessor; its length must be `out.len()`.
    fn recv(&mut self, out: &mut [f32]) -> Result<()>;
    /// Receive the next chunk and add it element-wise into `acc` (`acc[i] += chunk[i]`).
    fn recv_add(&mut self, acc: &mut [f32]) -> Result<()>;
    /// Wait until everything queued has been handed to the transport.
    fn flush(&mut self) -> Result<()>;
}

fn chunks(range: std::ops::Range<usize>) -> impl Iterator<Item = std::ops::Range<usize>> {
    range.clone().step_by(CHUNK_ELEMS).map(move |start| start..(start + CHUNK_ELEMS).min(range.end))
}

/// Ring all-reduce (sum) of `data` for rank `rank` of `n`; returns seconds spent in `recv`.
pub fn all_reduce_sum(link: &mut dyn RingLink, rank: usize, n: usize, data: &mut [f32]) -> Result<f64> {
    if n <= 1 || data.is_empty() {
        return Ok(0.0);
    }
    let len = data.len();
    let mut waited = 0.0;
    // Reduce-scatter, step 0: our own segment goes first.
    for c in chunks(segment(len, n, rank)) {
        link.send(&data[c])?;
    }
    for s in 0..n - 1 {
        let seg = (rank + 2 * n - s - 1) % n;
        for c in chunks(segment(len, n, seg)) {
            let t = Instant::now();
            link.recv_add(&mut data[c.clone()])?;
            waited += t.elapsed().as_secs_f64();
            // Forward: the next reduce-scatter step sends this segment, and after the last
            // step it is fully reduced and is what the all-gather sends first.
            link.send(&data[c])?;
        }
    }
    // All-gather: receive finished segments, pass them on until they have gone round.
    for s in 0..n - 1 {
        let seg = (rank + n - s) % n;
        for c in chunks(segment(len, n, seg)) {
            let t = Instant::now();
            link.recv(&mut data[c.clone()])?;
            waited += t.elapsed().as_secs_f64();
            if s + 1 < n - 1 {
                link.send(&data[c])?;
            }
        }
    }
    link.flush()?;
    Ok(waited)
}

/// Ring broadcast from `root`: the buffer flows root → root+1 → … in chunks.
pub fn broadcast(link: &mut dyn RingLink, rank: usize, n: usize, data: &mut [f32], root: usize) -> Result<f64> {
    if n <= 1 || data.is_empty() {
        return Ok(0.0);
    }
    let last = (root + n - 1) % n;
    let mut waited = 0.0;
    for c in chunks(0..data.len()) {
        if rank != root {
            let t = Instant::now();
            link.recv(&mut data[c.clone()])?;
            waited += t.elapsed().as_secs_f64();
        }
        if rank != last {
            link.send(&data[c])?;
        }
    }
    link.flush()?;
    Ok(waited)
}
