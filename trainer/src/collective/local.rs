//! The `local` backend: N ranks as threads of one process, neighbours joined by channels.
//! Same ring algorithm as `tcp`, so the two give bit-identical results.

use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::Duration;

use super::ring::{self, RingLink};
use super::{Collective, FlightRecorder};
use crate::{Error, Result};

/// Channels to the successor and from the predecessor. Unbounded: in the first reduce-scatter
/// step every rank queues a whole segment before receiving anything.
struct ChannelLink {
    rank: usize,
    world: usize,
    to_next: Sender<Vec<f32>>,
    from_prev: Receiver<Vec<f32>>,
    timeout: Duration,
}

impl RingLink for ChannelLink {
    fn send(&mut self, chunk: &[f32]) -> Result<()> {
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
    fn next_chunk(&mut self, expected: usize) -> Result<Vec<f32>> {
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
                    link: ChannelLink { rank, world, to_next, from_prev, timeout },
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
        f: impl FnOnce(&mut ChannelLink) -> Result<f64>,
    ) -> Result<()> {
        let link = &mut self.link;
        self.recorder.record(link.rank, op, bytes, &mut self.waited, || f(link))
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
        let (rank, world) = (self.link.rank, self.link.world);
        self.record("all_reduce", data.len() * 4, |link| ring::all_reduce_sum(link, rank, world, data))
    }
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()> {
        let (rank, world) = (self.link.rank, self.link.world);
        self.record("broadcast", data.len() * 4, |link| ring::broadcast(link, rank, world, data, root))
    }
    fn recorder(&self) -> &FlightRecorder {
        &self.recorder
    }
    fn take_wait_seconds(&mut self) -> f64 {
        std::mem::take(&mut self.waited)
    }
}
