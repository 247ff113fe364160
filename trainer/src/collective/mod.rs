//! Collectives between data-parallel ranks: the ring all-reduce over the flat gradient (in
//! buckets), plus barrier and broadcast for start-up.
//!
//! One algorithm ([`ring`]) runs over a [`RingLink`] — the successor to send to and the
//! predecessor to receive from — so the `local` (threads) and `tcp` (processes) backends reduce
//! in exactly the same order and give bit-identical results.

pub mod ddp;
#[cfg(feature = "cuda")]
pub mod device;
pub mod local;
pub mod nccl;
pub mod recorder;
pub mod ring;
pub mod tcp;

pub use recorder::{FlightRecorder, OpRecord};

use crate::Result;

/// The communicator group id this process proposes for its next generation (the coordinator
/// hands rank 0's to every rank): an NCCL unique id where this build can make one — it must come
/// from rank 0's own process, as NCCL's bootstrap listens there — else 16 random bytes, which
/// is all the TCP ring needs (its handshake refuses a peer with another id).
pub fn propose_group_id() -> Vec<u8> {
    match nccl::unique_id() {
        Ok(id) => id,
        Err(e) => {
            tracing::debug!(reason = %e, "no NCCL id; proposing a random group id");
            use std::hash::{BuildHasher, Hasher};
            let mut bytes = Vec::with_capacity(16);
            for salt in 0..2u64 {
                // RandomState is seeded from the OS per process; the clock separates calls.
                let mut h = std::collections::hash_map::RandomState::new().build_hasher();
                h.write_u64(salt);
                h.write_u128(
                    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos(),
                );
                bytes.extend_from_slice(&h.finish().to_le_bytes());
            }
            bytes
        }
    }
}

/// Collective operations of one rank of a group.
pub trait Collective: Send {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;

    /// Element-wise sum over all ranks, in place; every rank ends with identical bytes.
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()>;

    /// Element-wise mean over all ranks, in place.
    fn all_reduce_mean(&mut self, data: &mut [f32]) -> Result<()> {
        self.all_reduce_sum(data)?;
        let scale = 1.0 / self.world_size() as f32;
        data.iter_mut().for_each(|x| *x *= scale);
        Ok(())
    }

    /// Returns once every rank has entered.
    fn barrier(&mut self) -> Result<()> {
        let mut token = [1.0f32];
        self.all_reduce_sum(&mut token)
    }

    /// Make every rank's `data` equal to rank `root`'s.
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()>;

    /// The recent operations, for diagnosing a failure.
    fn recorder(&self) -> &FlightRecorder;

    /// Seconds spent waiting in collectives since the last call (then reset).
    fn take_wait_seconds(&mut self) -> f64 {
        0.0
    }

    /// The reduction over buffers in GPU memory, for a backend that has one (`nccl`); the
    /// others reduce host slices only.
    fn device_reduce(&mut self) -> Option<&mut dyn DeviceReduce> {
        None
    }
}

/// All-reduce of a buffer that lies in this rank's GPU memory (the CUDA primary context of its
/// device, where burn-cuda allocates), without a copy through the host.
pub trait DeviceReduce {
    /// Sum the `len` f32 at device address `ptr` over all ranks, in place; returns once the
    /// result is in memory.
    ///
    /// # Safety
    /// `ptr` must address `len` f32 of this rank's GPU that nothing reads or writes until this
    /// returns, with every kernel that wrote them finished.
    unsafe fn all_reduce_sum_at(&mut self, ptr: u64, len: usize) -> Result<()>;
}

/// The group of one: every collective is the identity.
#[derive(Default)]
pub struct Solo {
    recorder: FlightRecorder,
}

impl Collective for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&mut self, _data: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn broadcast(&mut self, _data: &mut [f32], _root: usize) -> Result<()> {
        Ok(())
    }
    fn recorder(&self) -> &FlightRecorder {
        &self.recorder
    }
}

/// All-reduce (sum) a long buffer in buckets of at most `bucket_elems` elements, in order.
pub fn all_reduce_sum_bucketed(c: &mut dyn Collective, data: &mut [f32], bucket_elems: usize) -> Result<()> {
    for bucket in data.chunks_mut(bucket_elems.max(1)) {
        c.all_reduce_sum(bucket)?;
    }
    Ok(())
}

/// Where segment `i` of `n` of a buffer of `len` elements lies (lengths not divisible by `n`,
/// and `len < n`, give some empty or shorter segments).
pub fn segment(len: usize, n: usize, i: usize) -> std::ops::Range<usize> {
    (i * len / n)..((i + 1) * len / n)
}

#[cfg(test)]
mod tests;
