//! Collectives between data-parallel ranks: the ring all-reduce over the flat gradient (in
//! buckets), its two halves — reduce-scatter and all-gather — for a sharded optimizer, plus
//! barrier and broadcast for start-up.
//!
//! One algorithm ([`ring`]) runs over a [`RingLink`] — the successor to send to and the
//! predecessor to receive from — so the `local` (threads) and `tcp` (processes) backends reduce
//! in exactly the same order and give bit-identical results.
//!
//! # Ownership and the partition
//!
//! Reduce-scatter and all-gather split a buffer into one contiguous part per rank, in rank
//! order: a [`Parts`]. Rank `r` owns part `r`. [`Parts::even`] is the partition every plain call
//! uses — part `k` is [`segment`]`(len, n, k)`, the segments of the all-reduce — and a caller
//! that needs another layout (unequal or aligned shards, a bucket cut by a global ownership
//! layout, see [`Parts::within`]) passes its own to the `_parts`, `_into` and `_from` methods.
//!
//! - [`Collective::reduce_scatter_sum_parts`]: afterwards `data[parts.part(rank)]` holds the sum
//!   over all ranks; the rest of `data` holds partial sums (unspecified: do not read it).
//! - [`Collective::all_gather_parts`]: reads only `data[parts.part(rank)]`; afterwards every part
//!   holds its owner's values, on every rank.
//! - [`Collective::all_reduce_sum_parts`]: the sum everywhere, reduced in the order that
//!   partition picks (below). [`Collective::all_reduce_sum`] is this with [`Parts::even`].
//!
//! # Bit identity
//!
//! The ring accumulates part `k` starting at rank `k + 1` and going round to its owner `k`
//! (`((x[k+1] + x[k+2]) + …) + x[k]`), so an element's rounding depends only on which part it
//! lies in. Hence, on `local` and `tcp`, for any buffer and any [`Parts`] `p`:
//!
//! > `reduce_scatter_sum_parts(d, p)` then `all_gather_parts(d, p)` leaves exactly the bytes of
//! > `all_reduce_sum_parts(d, p)` on every rank, and `all_reduce_sum_parts(d, Parts::even(..))`
//! > is `all_reduce_sum(d)`.
//!
//! A sharded optimizer therefore sees the unsharded path's summed gradients bit for bit when
//! both use the same partition of each bucket: with `Parts::even` per bucket the unsharded path
//! is today's [`all_reduce_sum_bucketed`] unchanged; with another layout the unsharded path must
//! call `all_reduce_sum_parts` with the same parts (or [`all_reduce_sum_bucketed_parts`]).
//! Different partitions of the same data differ in the last bits for 3 or more ranks (for 2,
//! `a + b == b + a` and every partition gives the same bytes). The default methods of the trait
//! (built on `all_reduce_sum`) keep the same identity. NCCL chooses its own reduction order and
//! algorithm per call: there the identity is exact at 1 and 2 ranks only (see `nccl`).
//!
//! # Streaming gradient buckets (ZeRO stage 2)
//!
//! The stage-2 pattern per bucket: copy the bucket's gradients into one reused host buffer
//! `bucket` (len `B`), call [`Collective::reduce_scatter_sum_into`]`(&mut bucket, &parts, out)`
//! with `out` the rank's slot in its persistent gradient shard (`parts.part(rank).len()`
//! elements), and reuse `bucket` for the next one. `bucket` is the ring's scratch (it is
//! overwritten with partial sums), so the exchange holds `B + shard` floats, never a full-size
//! reduced copy. After the update, [`Collective::all_gather_from`]`(shard_slice, &parts, &mut
//! bucket)` fills the bucket with every owner's new parameters for writing into the model.
//! `parts` is `Parts::even(B, n)` (each rank owns `1/n` of every bucket: balanced, and the
//! unsharded path's order) or `owned.within(bucket_range)` for a global contiguous layout
//! `owned` of the flat parameter space (then whole buckets inside one rank's range go to that
//! rank alone: a ring reduce, sent once round the ring instead of split).
//!
//! The gradient norm for clipping, bit-identical too: each rank computes the squared norm of its
//! parts, [`Collective::all_gather_parts`] over `Parts::from_lens(&[1; n])` hands every rank
//! the `n` partial sums, and each adds them in rank order (in f64, say) — the same value on
//! every rank, which the unsharded path reproduces by summing the same parts in the same order.
//! (An all-reduce of one float gives the same order in f32: a 1-element buffer lies in part
//! `n − 1`, whose ring order starts at rank 0, so it is `((x0 + x1) + …) + x[n−1]`.)
//!
//! Every rank must pass the same lengths and the same parts: a rank that disagrees gets a chunk
//! of the wrong length from its neighbour, an error that says the ranks disagree (not a hang).
//! On GPU buffers the same operations exist at device addresses ([`DeviceReduce`], `nccl`).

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
///
/// Only `rank`, `world_size`, `all_reduce_sum`, `broadcast` and `recorder` are required; the
/// reduce-scatter / all-gather family has default methods built on `all_reduce_sum` (correct
/// and bit-consistent with it, at twice the traffic; the identity at world size 1), which the
/// ring and NCCL backends replace with the real operations.
pub trait Collective: Send {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;

    /// Element-wise sum over all ranks, in place; every rank ends with identical bytes.
    /// The same as [`Collective::all_reduce_sum_parts`] with [`Parts::even`].
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()>;

    /// Element-wise mean over all ranks, in place.
    fn all_reduce_mean(&mut self, data: &mut [f32]) -> Result<()> {
        self.all_reduce_sum(data)?;
        let scale = 1.0 / self.world_size() as f32;
        data.iter_mut().for_each(|x| *x *= scale);
        Ok(())
    }

    /// The all-reduce (sum) reduced in the order of the partition `parts` (see the module doc):
    /// bit-identical to `reduce_scatter_sum_parts` then `all_gather_parts` with the same parts.
    /// A backend without a partition-dependent order (the default) ignores `parts` beyond
    /// checking it.
    fn all_reduce_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world_size(), "all-reduce")?;
        self.all_reduce_sum(data)
    }

    /// Reduce-scatter (sum) over [`Parts::even`]: afterwards `data[segment(len, n, rank)]` holds
    /// the sum over all ranks; the rest of `data` is unspecified (partial sums).
    fn reduce_scatter_sum(&mut self, data: &mut [f32]) -> Result<()> {
        let parts = Parts::even(data.len(), self.world_size());
        self.reduce_scatter_sum_parts(data, &parts)
    }

    /// All-gather over [`Parts::even`]: reads `data[segment(len, n, rank)]`, and afterwards every
    /// segment holds its owner's values.
    fn all_gather(&mut self, data: &mut [f32]) -> Result<()> {
        let parts = Parts::even(data.len(), self.world_size());
        self.all_gather_parts(data, &parts)
    }

    /// Reduce-scatter (sum) over `parts`: afterwards `data[parts.part(rank)]` holds the sum over
    /// all ranks (the bytes `all_reduce_sum_parts` gives there); the rest of `data` is
    /// unspecified (partial sums on the ring; the full sums in the default method).
    fn reduce_scatter_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world_size(), "reduce-scatter")?;
        if self.world_size() == 1 {
            return Ok(());
        }
        self.all_reduce_sum(data)
    }

    /// All-gather over `parts`: reads only `data[parts.part(rank)]`; afterwards every part holds
    /// its owner's values (exactly its bytes) on every rank.
    fn all_gather_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world_size(), "all-gather")?;
        if self.world_size() == 1 {
            return Ok(());
        }
        // The other parts become -0.0, the additive identity of every f32 (x + -0.0 == x, for
        // +0.0 too), so the sum is each owner's values exactly.
        let own = parts.part(self.rank());
        data[..own.start].fill(-0.0);
        data[own.end..].fill(-0.0);
        self.all_reduce_sum(data)
    }

    /// Reduce-scatter that keeps only the owned part: `data` is this rank's contribution and
    /// the exchange's scratch (afterwards unspecified); `out` (`parts.part(rank).len()`
    /// elements, say this rank's slot in its gradient shard) receives the owned part's sum,
    /// the bytes of `reduce_scatter_sum_parts`.
    fn reduce_scatter_sum_into(&mut self, data: &mut [f32], parts: &Parts, out: &mut [f32]) -> Result<()> {
        let own = parts.owned_checked(data.len(), self.world_size(), self.rank(), out.len(), "reduce-scatter")?;
        self.reduce_scatter_sum_parts(data, parts)?;
        out.copy_from_slice(&data[own]);
        Ok(())
    }

    /// All-gather from the owned part held apart: `mine` (`parts.part(rank).len()` elements,
    /// say this rank's updated parameter shard) goes to `data[parts.part(rank)]`, and every other
    /// part of `data` is filled from its owner.
    fn all_gather_from(&mut self, mine: &[f32], parts: &Parts, data: &mut [f32]) -> Result<()> {
        let own = parts.owned_checked(data.len(), self.world_size(), self.rank(), mine.len(), "all-gather")?;
        data[own].copy_from_slice(mine);
        self.all_gather_parts(data, parts)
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

/// How a buffer of `len()` elements is split among `ranks()` ranks: part `k`, owned by rank `k`,
/// is the contiguous range `bounds[k]..bounds[k + 1]`; the parts are in rank order and cover the
/// buffer (some may be empty).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Parts {
    bounds: Vec<usize>,
}

impl Parts {
    /// The all-reduce's segments: part `k` is [`segment`]`(len, n, k)` (lengths differ by at
    /// most one; with `len < n` some are empty).
    pub fn even(len: usize, n: usize) -> Parts {
        assert!(n > 0, "a partition among 0 ranks");
        Parts { bounds: (0..=n).map(|k| segment(len, n, k).start).collect() }
    }

    /// The partition with these `n + 1` bounds: `bounds[0] == 0`, non-decreasing, the last is
    /// the buffer's length.
    pub fn from_bounds(bounds: Vec<usize>) -> Result<Parts> {
        if bounds.len() < 2 || bounds[0] != 0 || bounds.windows(2).any(|w| w[0] > w[1]) {
            return Err(crate::Error::Invalid(format!(
                "collective: partition bounds {bounds:?} are not n + 1 ≥ 2 non-decreasing offsets from 0"
            )));
        }
        Ok(Parts { bounds })
    }

    /// The partition whose part `k` has `lens[k]` elements.
    pub fn from_lens(lens: &[usize]) -> Parts {
        assert!(!lens.is_empty(), "a partition among 0 ranks");
        let mut bounds = Vec::with_capacity(lens.len() + 1);
        bounds.push(0);
        for &l in lens {
            bounds.push(bounds.last().unwrap() + l);
        }
        Parts { bounds }
    }

    /// This partition of a long buffer (the flat parameter space, say) seen from its window
    /// `range` (a bucket): part `k` of the result is `self.part(k) ∩ range`, shifted to start
    /// at 0. Buckets of one layout, each reduce-scattered with its `within`, leave every rank
    /// exactly its global part summed.
    pub fn within(&self, range: std::ops::Range<usize>) -> Parts {
        assert!(range.start <= range.end && range.end <= self.len(), "window {range:?} outside 0..{}", self.len());
        Parts { bounds: self.bounds.iter().map(|&b| b.clamp(range.start, range.end) - range.start).collect() }
    }

    pub fn ranks(&self) -> usize {
        self.bounds.len() - 1
    }

    /// Elements of the buffer partitioned.
    pub fn len(&self) -> usize {
        *self.bounds.last().unwrap()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where part `k` (rank `k`'s) lies.
    pub fn part(&self, k: usize) -> std::ops::Range<usize> {
        self.bounds[k]..self.bounds[k + 1]
    }

    /// The `ranks() + 1` offsets.
    pub fn bounds(&self) -> &[usize] {
        &self.bounds
    }

    /// The longest part (the slot size of a padded equal-count layout, as NCCL needs).
    pub fn max_len(&self) -> usize {
        self.bounds.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0)
    }

    /// `Some(c)` when every part has `c` elements (`len` divisible by `ranks`, even layout).
    pub fn equal_len(&self) -> Option<usize> {
        let c = self.max_len();
        self.bounds.windows(2).all(|w| w[1] - w[0] == c).then_some(c)
    }

    /// Refuse a partition for another buffer or group.
    pub fn check(&self, len: usize, world: usize, op: &str) -> Result<()> {
        if self.ranks() != world || self.len() != len {
            return Err(crate::Error::Invalid(format!(
                "collective: {op}: a partition of {} elements among {} ranks, used on {len} elements among {world}",
                self.len(),
                self.ranks()
            )));
        }
        Ok(())
    }

    /// [`Parts::check`], and that a separate buffer for the owned part has its length; returns
    /// the owned range.
    pub fn owned_checked(
        &self,
        len: usize,
        world: usize,
        rank: usize,
        own_len: usize,
        op: &str,
    ) -> Result<std::ops::Range<usize>> {
        self.check(len, world, op)?;
        let own = self.part(rank);
        if own.len() != own_len {
            return Err(crate::Error::Invalid(format!(
                "collective: {op}: rank {rank} owns {} elements ({own:?}) but its own buffer has {own_len}",
                own.len()
            )));
        }
        Ok(own)
    }
}

/// Reduction over buffers that lie in this rank's GPU memory (the CUDA primary context of its
/// device, where burn-cuda allocates), without a copy through the host. The partitions are the
/// ring's ([`Parts`]); see `nccl` for how they meet NCCL's equal counts.
pub trait DeviceReduce {
    /// Sum the `len` f32 at device address `ptr` over all ranks, in place; returns once the
    /// result is in memory.
    ///
    /// # Safety
    /// `ptr` must address `len` f32 of this rank's GPU that nothing reads or writes until this
    /// returns, with every kernel that wrote them finished.
    unsafe fn all_reduce_sum_at(&mut self, ptr: u64, len: usize) -> Result<()>;

    /// Reduce-scatter (sum): `data` holds this rank's `parts.len()` f32 contribution (only
    /// read); `out` receives the `parts.part(rank).len()` f32 of this rank's part summed over
    /// all ranks. Returns once the result is in memory.
    ///
    /// # Safety
    /// `data` and `out` must address that many f32 of this rank's GPU, not overlapping, that
    /// nothing else touches until this returns, with every kernel that wrote `data` finished.
    unsafe fn reduce_scatter_sum_at(&mut self, data: u64, parts: &Parts, out: u64) -> Result<()>;

    /// All-gather: `mine` holds this rank's `parts.part(rank).len()` f32 (only read); `data`
    /// (`parts.len()` f32) receives every rank's part at its place. Returns once it is in memory.
    ///
    /// # Safety
    /// As for [`DeviceReduce::reduce_scatter_sum_at`], with `mine` in the place of `data` and
    /// `data` in the place of `out`.
    unsafe fn all_gather_at(&mut self, mine: u64, parts: &Parts, data: u64) -> Result<()>;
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

/// All-reduce (sum) a long buffer in buckets of at most `bucket_elems` elements, each reduced in
/// the order of `layout` (a partition of the whole buffer) seen from the bucket
/// ([`Parts::within`]): the unsharded counterpart, bit for bit, of a sharded optimizer that owns
/// `layout` and reduce-scatters the same buckets.
pub fn all_reduce_sum_bucketed_parts(
    c: &mut dyn Collective,
    data: &mut [f32],
    bucket_elems: usize,
    layout: &Parts,
) -> Result<()> {
    layout.check(data.len(), c.world_size(), "all-reduce")?;
    let step = bucket_elems.max(1);
    for (i, bucket) in data.chunks_mut(step).enumerate() {
        let start = i * step;
        c.all_reduce_sum_parts(bucket, &layout.within(start..start + bucket.len()))?;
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
