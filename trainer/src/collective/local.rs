//! The `local` backend: N ranks as threads of one process, neighbours joined by channels.
//! Same ring algorithms as `tcp` (all-reduce, reduce-scatter, all-gather, broadcast), so the two
//! give bit-identical results. A failed operation closes this rank's channels, so that its
//! neighbours fail at once ("has gone") instead of waiting out the timeout.

use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::Duration;

use super::ring::{self, RingLink};
use super::{Collective, FlightRecorder, Parts};
use crate::{Error, Result};

/// Channels to the successor and from the predecessor. Unbounded: in the first reduce-scatter
/// step every rank queues a whole segment before receiving anything.
struct ChannelLink {
    rank: usize,
    world: usize,
    to_next: Sender<Vec<f32>>,
    from_prev: Receiver<Vec<f32>>,
    timeout: Duration,
    /// Set by [`ChannelLink::close`] after a failure.
    closed: bool,
}

impl RingLink for ChannelLink {
    fn send(&mut self, chunk: &[f32]) -> Result<()> {
        self.check_open()?;
        let next = (self.rank + 1) % self.world;
        self.to_next
            .send(chunk.to_vec())
            .map_err(|_| Error::Invalid(format!("collective: local rank {next} has gone (its channel is closed)")))
    }

    fn recv(&mut self, out: &mut [f32]) -> Result<()> {
        let chunk = self.next_chunk(out.len())?;
        out.copy_from_slice(&chunk);
        Ok(())
    }

    fn recv_add(&mut self, acc: &mut [f32]) -> Result<()> {
        let chunk = self.next_chunk(acc.len())?;
        ring::add_into(acc, &chunk);
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        Ok(())
    }
}

impl ChannelLink {
    fn check_open(&self) -> Result<()> {
        if self.closed {
            return Err(Error::Invalid(format!(
                "collective: local rank {}'s ring is down after an earlier failure",
                self.rank
            )));
        }
        Ok(())
    }

    fn next_chunk(&mut self, expected: usize) -> Result<Vec<f32>> {
        self.check_open()?;
        let prev = (self.rank + self.world - 1) % self.world;
        let chunk = match self.from_prev.recv_timeout(self.timeout) {
            Ok(c) => c,
            Err(RecvTimeoutError::Timeout) => {
                return Err(Error::Invalid(format!(
                    "collective: no data from local rank {prev} within {:?}",
                    self.timeout
                )));
            }
            Err(RecvTimeoutError::Disconnected) => {
                return Err(Error::Invalid(format!("collective: local rank {prev} has gone (its channel is closed)")));
            }
        };
        if chunk.len() != expected {
            return Err(Error::Invalid(format!(
                "collective: local rank {prev} sent {} values where {expected} were expected (ranks disagree on the buffer)",
                chunk.len()
            )));
        }
        Ok(chunk)
    }
}

/// One rank of a thread group.
pub struct LocalCollective {
    link: ChannelLink,
    recorder: FlightRecorder,
    waited: f64,
}

impl LocalCollective {
    /// A connected group of `world` ranks; hand element r to the thread of rank r.
    pub fn group(world: usize, timeout: Duration) -> Vec<LocalCollective> {
        let (senders, receivers): (Vec<_>, Vec<_>) = (0..world).map(|_| channel::<Vec<f32>>()).unzip();
        // Rank r sends on channel r+1 (read by rank r+1) and reads channel r.
        let mut senders: Vec<Option<Sender<Vec<f32>>>> = senders.into_iter().map(Some).collect();
        receivers
            .into_iter()
            .enumerate()
            .map(|(rank, from_prev)| {
                let to_next = senders[(rank + 1) % world].take().unwrap_or_else(|| channel().0);
                LocalCollective {
                    link: ChannelLink { rank, world, to_next, from_prev, timeout, closed: false },
                    recorder: FlightRecorder::default(),
                    waited: 0.0,
                }
            })
            .collect()
    }

    fn record(
        &mut self,
        op: &'static str,
        bytes: usize,
        f: impl FnOnce(&mut ChannelLink, usize, usize) -> Result<f64>,
    ) -> Result<()> {
        let link = &mut self.link;
        let (rank, world) = (link.rank, link.world);
        let result = self.recorder.record(rank, op, bytes, &mut self.waited, || f(link, rank, world));
        if result.is_err() {
            // Like a TCP rank's sockets: the neighbours see this rank gone, now.
            self.link.close();
        }
        result
    }
}

impl ChannelLink {
    /// Drop both channel ends (replaced by dead ones): the successor's receive and the
    /// predecessor's send fail at once, and so does every later operation of this rank.
    fn close(&mut self) {
        self.to_next = channel().0;
        self.from_prev = channel().1;
        self.closed = true;
    }
}

impl Collective for LocalCollective {
    fn rank(&self) -> usize {
        self.link.rank
    }
    fn world_size(&self) -> usize {
        self.link.world
    }
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()> {
        self.record("all_reduce", data.len() * 4, |link, rank, world| ring::all_reduce_sum(link, rank, world, data))
    }
    fn all_reduce_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.link.world, "all-reduce")?;
        self.record("all_reduce", data.len() * 4, |link, rank, world| {
            ring::all_reduce_sum_parts(link, rank, world, data, parts)
        })
    }
    fn reduce_scatter_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.link.world, "reduce-scatter")?;
        self.record("reduce_scatter", data.len() * 4, |link, rank, world| {
            ring::reduce_scatter_sum(link, rank, world, data, parts)
        })
    }
    fn all_gather_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.link.world, "all-gather")?;
        self.record("all_gather", data.len() * 4, |link, rank, world| ring::all_gather(link, rank, world, data, parts))
    }
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()> {
        self.record("broadcast", data.len() * 4, |link, rank, world| ring::broadcast(link, rank, world, data, root))
    }
    fn recorder(&self) -> &FlightRecorder {
        &self.recorder
    }
    fn take_wait_seconds(&mut self) -> f64 {
        std::mem::take(&mut self.waited)
    }
}

#[cfg(test)]
impl LocalCollective {
    /// Test hook: a reduce-scatter during which this rank dies (its channels close, as when its
    /// thread ends) once it has sent `sends` chunks.
    pub(super) fn reduce_scatter_then_die(&mut self, data: &mut [f32], parts: &Parts, sends: usize) -> Result<()> {
        self.record("reduce_scatter", data.len() * 4, |link, rank, world| {
            let mut dying = super::tests::Dying::new(link, sends, ChannelLink::close);
            ring::reduce_scatter_sum(&mut dying, rank, world, data, parts)
        })
    }
}
