//! The ring algorithms over a [`RingLink`].
//!
//! All-reduce = reduce-scatter then all-gather, 2(n−1) steps each moving one part of the
//! buffer ([`Parts`], one per rank; [`Parts::even`] gives 1/n each). Each part travels in
//! chunks: a chunk received and added is sent on at once (the next step sends exactly the part
//! just received), so sending, receiving and adding overlap. Part k (owned by rank k) starts at
//! rank k + 1 and is accumulated `local + incoming` around the ring, ending at rank k — the
//! same order every call, so results are reproducible and identical on every rank, and the
//! halves called apart ([`reduce_scatter_sum`], then [`all_gather`]) do exactly the arithmetic
//! of the fused [`all_reduce_sum_parts`].
//!
//! Reduce-scatter, rank r: step 0 sends part r − 1 (its own contribution); step s receives
//! part r − 2 − s, adds, and sends it on, except at the last step (s = n − 2), where the part
//! received is r's own, now fully summed. All-gather, rank r: sends part r, then receives part
//! r − 1 − s at step s and sends it on, except at the last step.

use std::time::Instant;

use super::Parts;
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
    /// below keep it: a chunk sent is never written again within the call — a part is next
    /// overwritten only by all-gather data that causally required it to have arrived — and
    /// they flush before returning.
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

/// The rank `back` places before `rank` in the ring, `(rank − back) mod n`.
fn behind(rank: usize, n: usize, back: usize) -> usize {
    (rank + n - back % n) % n
}

/// Ring all-reduce (sum) of `data` over [`Parts::even`]; returns seconds spent in `recv`.
pub fn all_reduce_sum(link: &mut dyn RingLink, rank: usize, n: usize, data: &mut [f32]) -> Result<f64> {
    all_reduce_sum_parts(link, rank, n, data, &Parts::even(data.len(), n))
}

/// Ring all-reduce (sum) of `data` for rank `rank` of `n`, each part reduced in the ring order
/// that ends at its owner; returns seconds spent in `recv`. The caller has checked `parts`.
pub fn all_reduce_sum_parts(
    link: &mut dyn RingLink,
    rank: usize,
    n: usize,
    data: &mut [f32],
    parts: &Parts,
) -> Result<f64> {
    if n <= 1 || data.is_empty() {
        return Ok(0.0);
    }
    // The reduce-scatter forwards its last part too: it is what the all-gather sends first.
    let mut waited = reduce_scatter(link, rank, n, data, parts, true)?;
    waited += gather(link, rank, n, data, parts, false)?;
    link.flush()?;
    Ok(waited)
}

/// Ring reduce-scatter (sum): afterwards `data[parts.part(rank)]` holds the sum over all ranks
/// (the bytes [`all_reduce_sum_parts`] leaves there) and the other parts partial sums. Returns
/// seconds spent in `recv`. The caller has checked `parts`.
pub fn reduce_scatter_sum(
    link: &mut dyn RingLink,
    rank: usize,
    n: usize,
    data: &mut [f32],
    parts: &Parts,
) -> Result<f64> {
    if n <= 1 || data.is_empty() {
        return Ok(0.0);
    }
    let waited = reduce_scatter(link, rank, n, data, parts, false)?;
    link.flush()?;
    Ok(waited)
}

/// Ring all-gather: reads `data[parts.part(rank)]`, fills every other part from its owner.
/// Returns seconds spent in `recv`. The caller has checked `parts`.
pub fn all_gather(link: &mut dyn RingLink, rank: usize, n: usize, data: &mut [f32], parts: &Parts) -> Result<f64> {
    if n <= 1 || data.is_empty() {
        return Ok(0.0);
    }
    let waited = gather(link, rank, n, data, parts, true)?;
    link.flush()?;
    Ok(waited)
}

/// The reduce-scatter steps; `forward_last` sends the finished owned part on (the fused
/// all-reduce's first all-gather step). Does not flush.
fn reduce_scatter(
    link: &mut dyn RingLink,
    rank: usize,
    n: usize,
    data: &mut [f32],
    parts: &Parts,
    forward_last: bool,
) -> Result<f64> {
    let mut waited = 0.0;
    // Step 0: the part this rank starts (its predecessor's) goes first.
    for c in chunks(parts.part(behind(rank, n, 1))) {
        link.send(&data[c])?;
    }
    for s in 0..n - 1 {
        let part = behind(rank, n, s + 2);
        let last = s + 2 == n;
        for c in chunks(parts.part(part)) {
            let t = Instant::now();
            link.recv_add(&mut data[c.clone()])?;
            waited += t.elapsed().as_secs_f64();
            // Forward: the next step sends this part; after the last step it is this rank's,
            // fully reduced.
            if !last || forward_last {
                link.send(&data[c])?;
            }
        }
    }
    Ok(waited)
}

/// The all-gather steps; `send_own` first sends this rank's part (the fused all-reduce has sent
/// it already). Does not flush.
fn gather(
    link: &mut dyn RingLink,
    rank: usize,
    n: usize,
    data: &mut [f32],
    parts: &Parts,
    send_own: bool,
) -> Result<f64> {
    let mut waited = 0.0;
    if send_own {
        for c in chunks(parts.part(rank)) {
            link.send(&data[c])?;
        }
    }
    for s in 0..n - 1 {
        let part = behind(rank, n, s + 1);
        for c in chunks(parts.part(part)) {
            let t = Instant::now();
            link.recv(&mut data[c.clone()])?;
            waited += t.elapsed().as_secs_f64();
            if s + 2 < n {
                link.send(&data[c])?;
            }
        }
    }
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
