//! The `nccl` backend: ranks on the GPUs of one or more hosts joined by an NCCL communicator
//! (cudarc's bindings; `libnccl` is loaded at run time, so the binary builds without it).
//!
//! The communicator is named by a 128-byte unique id that rank 0's process makes
//! ([`unique_id`]; NCCL starts its bootstrap listener in that process) and the coordinator hands
//! to every rank at registration. [`NcclCollective`] reduces the gradient where it lies: a cuda
//! rank's training loop hands it burn-cuda's device buffer by address ([`super::DeviceReduce`],
//! `collective::device`), with no copy through host memory. Host slices (the loss sums, the
//! barrier, a CPU rank) are staged through one reused device buffer.
//!
//! # Reduce-scatter and all-gather: the ring's partition on NCCL's equal counts
//!
//! `ncclReduceScatter` / `ncclAllGather` give rank `r` the `r`-th of `n` equal slots of `c`
//! elements. The ring's partition ([`Parts`]) is kept as it is: when every part has the same
//! length (`Parts::even` of a length divisible by `n`, the layout to choose for speed) the ring's
//! layout *is* NCCL's and the caller's buffers go to NCCL directly (in place allowed: `out` may
//! be `data`'s own part). Otherwise the parts are padded: part `k` is copied (on the device) into
//! slot `k` of a scratch buffer of `n·c` elements, `c = parts.max_len()`, whose tails are
//! don't-cares; NCCL runs on the slots, and the first `part(k).len()` elements of each slot are
//! copied back to part `k`'s place. The caller still sees the ring's layout (`segment(len, n, k)`
//! for `Parts::even`); the padding costs a copy each way and `n·c + c` floats of scratch (kept
//! for reuse, grown to the largest bucket), and NCCL moves `n·c` instead of `len` elements — up
//! to `n` times more for very unequal parts (a part of everything on one rank: use a ring
//! backend, or even parts, for that).
//!
//! NCCL picks its reduction order and algorithm per call, so reduce-scatter then all-gather is
//! not promised to give the bytes of its all-reduce for 3 or more ranks (at 1 and 2 ranks it
//! does: `a + b == b + a`); the host and device all-reduce here ignore a partition.
//!
//! UNTESTED ON A GPU: the reduce-scatter / all-gather code (host and device) compiles with the
//! `cuda` feature but has not run on a GPU yet; `bench allreduce --backend nccl` checks its
//! sums when it does.
//!
//! Built without the `cuda` feature, [`unique_id`] and [`NcclCollective::join`] return an error
//! that says so; nothing else changes.

use super::{Collective, FlightRecorder, Parts};
use crate::{Error, Result};

/// Bytes of an NCCL unique id (`ncclUniqueId`).
pub const ID_BYTES: usize = 128;

fn unavailable(why: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("cluster.collective = \"nccl\": {why}"))
}

#[cfg(feature = "cuda")]
mod imp {
    use std::mem::ManuallyDrop;
    use std::sync::Arc;

    use cudarc::driver::{CudaContext, CudaSlice, CudaStream, DevicePtr};
    use cudarc::nccl::safe::{Comm, Id, ReduceOp};

    use super::*;
    use crate::collective::Collective;

    /// `len` f32 at a device address that someone else owns (burn-cuda, or a buffer of ours), as a
    /// cudarc slice for the length of one call; leaked, never freed, when dropped.
    struct Borrowed(ManuallyDrop<CudaSlice<f32>>);

    impl Borrowed {
        /// # Safety
        /// `ptr` must address `len` f32 of this stream's device that outlive the value.
        unsafe fn new(stream: &Arc<CudaStream>, ptr: u64, len: usize) -> Borrowed {
            Borrowed(ManuallyDrop::new(unsafe { stream.upgrade_device_ptr::<f32>(ptr, len) }))
        }
    }

    impl Drop for Borrowed {
        fn drop(&mut self) {
            // SAFETY: taken once, here; the slice never frees the memory it borrowed.
            unsafe { ManuallyDrop::take(&mut self.0) }.leak();
        }
    }

    impl std::ops::Deref for Borrowed {
        type Target = CudaSlice<f32>;
        fn deref(&self) -> &CudaSlice<f32> {
            &self.0
        }
    }

    impl std::ops::DerefMut for Borrowed {
        fn deref_mut(&mut self) -> &mut CudaSlice<f32> {
            &mut self.0
        }
    }

    /// A scratch buffer of at least `len` f32 from `slot` (or a new, zeroed one).
    fn scratch(stream: &Arc<CudaStream>, slot: &mut Option<CudaSlice<f32>>, len: usize) -> Result<CudaSlice<f32>> {
        match slot.take() {
            Some(s) if s.len() >= len => Ok(s),
            _ => stream
                .alloc_zeros::<f32>(len)
                .map_err(|e| Error::Invalid(format!("nccl scratch of {len} floats: {e:?}"))),
        }
    }

    fn nccl_err(what: &str) -> impl Fn(cudarc::nccl::result::NcclError) -> Error + '_ {
        move |e| Error::Invalid(format!("nccl {what}: {e:?}"))
    }

    fn cuda_err(what: &str) -> impl Fn(cudarc::driver::DriverError) -> Error + '_ {
        move |e| Error::Invalid(format!("nccl {what}: {e:?}"))
    }

    fn nccl_present() -> Result<()> {
        // SAFETY: only tries to open the library by its usual names.
        if unsafe { cudarc::nccl::sys::is_culib_present() } {
            Ok(())
        } else {
            Err(unavailable(
                "libnccl is not on the loader path (cudarc looks for libnccl.so, libnccl.so.1x; \
                 the pip wheel ships libnccl.so.2: link it as libnccl.so in LD_LIBRARY_PATH)",
            ))
        }
    }

    pub fn unique_id() -> Result<Vec<u8>> {
        nccl_present()?;
        let id = Id::new().map_err(|e| unavailable(format!("ncclGetUniqueId: {e:?}")))?;
        Ok(id.internal().iter().map(|&c| c as u8).collect())
    }

    pub struct NcclCollective {
        pub(super) comm: Comm,
        pub(super) stream: Arc<CudaStream>,
        /// Reused staging buffer for host slices; grows to the largest bucket.
        pub(super) staging: Option<CudaSlice<f32>>,
        /// Reused scratch of the padded reduce-scatter / all-gather: the `n` slots, and one slot.
        pub(super) pad: Option<CudaSlice<f32>>,
        pub(super) pad_own: Option<CudaSlice<f32>>,
        pub(super) recorder: FlightRecorder,
    }

    // SAFETY: NCCL allows a communicator to be used from any thread as long as calls on it are
    // not concurrent; `&mut self` on every operation makes them exclusive, and moving the value
    // to another thread (what `Send` permits) does not share it.
    unsafe impl Send for NcclCollective {}

    impl NcclCollective {
        /// Join the communicator `id` names as `rank` of `world`, on GPU `device_index`.
        /// Blocks until every rank has joined (NCCL's own bootstrap).
        pub fn join(rank: usize, world: usize, id: &[u8], device_index: usize) -> Result<Self> {
            nccl_present()?;
            let internal: [std::ffi::c_char; ID_BYTES] = id.iter().map(|&b| b as std::ffi::c_char).collect::<Vec<_>>().try_into().map_err(|_| {
                unavailable(format!(
                    "the group id from the coordinator has {} bytes, an NCCL id has {ID_BYTES} (was rank 0's worker built with the cuda feature and able to load libnccl?)",
                    id.len()
                ))
            })?;
            let context =
                CudaContext::new(device_index).map_err(|e| unavailable(format!("GPU {device_index}: {e:?}")))?;
            let stream = context.default_stream();
            let comm = Comm::from_rank(stream.clone(), rank, world, Id::uninit(internal))
                .map_err(|e| unavailable(format!("ncclCommInitRank (rank {rank} of {world}): {e:?}")))?;
            tracing::info!(rank, world, device_index, "joined the NCCL communicator");
            Ok(NcclCollective {
                comm,
                stream,
                staging: None,
                pad: None,
                pad_own: None,
                recorder: FlightRecorder::default(),
            })
        }

        /// Sum `data` (on this rank's GPU) over all ranks, in place, and wait for it.
        pub fn all_reduce_sum_device(&mut self, data: &mut CudaSlice<f32>) -> Result<()> {
            self.comm
                .all_reduce_in_place(data, &ReduceOp::Sum)
                .map_err(|e| Error::Invalid(format!("nccl all-reduce of {} floats: {e:?}", data.len())))?;
            self.stream.synchronize().map_err(|e| Error::Invalid(format!("nccl all-reduce: {e:?}")))
        }

        /// See [`crate::collective::DeviceReduce::all_reduce_sum_at`].
        pub(super) unsafe fn all_reduce_at(&mut self, ptr: u64, len: usize) -> Result<()> {
            if len == 0 {
                return Ok(());
            }
            // SAFETY (the caller's contract): `ptr` holds `len` f32 of this GPU that nobody
            // touches meanwhile. The slice borrows them for the call and is leaked afterwards,
            // so cudarc never frees memory burn-cuda owns.
            let mut slice = unsafe { self.stream.upgrade_device_ptr::<f32>(ptr, len) };
            let reduced = self.all_reduce_sum_device(&mut slice);
            slice.leak();
            reduced
        }

        /// See [`crate::collective::DeviceReduce::reduce_scatter_sum_at`] (and the module doc for
        /// the padding). `out` may be `data`'s own part (NCCL's in-place form).
        pub(super) unsafe fn reduce_scatter_device_at(&mut self, data: u64, parts: &Parts, out: u64) -> Result<()> {
            let (n, rank) = (self.comm.world_size(), self.comm.rank());
            parts.check(parts.len(), n, "reduce-scatter")?;
            if parts.is_empty() {
                return Ok(());
            }
            let own = parts.part(rank);
            let stream = self.stream.clone();
            if let Some(c) = parts.equal_len() {
                // SAFETY (the caller's contract): `data` holds n·c = len f32, `out` c.
                let (send, mut recv) = unsafe { (Borrowed::new(&stream, data, n * c), Borrowed::new(&stream, out, c)) };
                self.comm.reduce_scatter(&*send, &mut *recv, &ReduceOp::Sum).map_err(nccl_err("reduce-scatter"))?;
            } else {
                let c = parts.max_len();
                let mut pad = scratch(&stream, &mut self.pad, n * c)?;
                let mut mine = scratch(&stream, &mut self.pad_own, c)?;
                for k in 0..n {
                    let p = parts.part(k);
                    if !p.is_empty() {
                        // SAFETY: part k of the caller's `data`.
                        let src = unsafe { Borrowed::new(&stream, data + 4 * p.start as u64, p.len()) };
                        stream
                            .memcpy_dtod(&*src, &mut pad.slice_mut(k * c..k * c + p.len()))
                            .map_err(cuda_err("pad"))?;
                    }
                }
                self.comm
                    .reduce_scatter(&pad.slice(..n * c), &mut mine.slice_mut(..c), &ReduceOp::Sum)
                    .map_err(nccl_err("reduce-scatter"))?;
                if !own.is_empty() {
                    // SAFETY: the caller's `out`, part(rank).len() f32.
                    let mut dst = unsafe { Borrowed::new(&stream, out, own.len()) };
                    stream.memcpy_dtod(&mine.slice(..own.len()), &mut *dst).map_err(cuda_err("unpad"))?;
                }
                (self.pad, self.pad_own) = (Some(pad), Some(mine));
            }
            stream.synchronize().map_err(cuda_err("reduce-scatter"))
        }

        /// See [`crate::collective::DeviceReduce::all_gather_at`] (and the module doc for the
        /// padding). `mine` may be `data`'s own part (NCCL's in-place form).
        pub(super) unsafe fn all_gather_device_at(&mut self, mine: u64, parts: &Parts, data: u64) -> Result<()> {
            let (n, rank) = (self.comm.world_size(), self.comm.rank());
            parts.check(parts.len(), n, "all-gather")?;
            if parts.is_empty() {
                return Ok(());
            }
            let own = parts.part(rank);
            let stream = self.stream.clone();
            if let Some(c) = parts.equal_len() {
                // SAFETY (the caller's contract): `mine` holds c f32, `data` n·c.
                let (send, mut recv) =
                    unsafe { (Borrowed::new(&stream, mine, c), Borrowed::new(&stream, data, n * c)) };
                self.comm.all_gather(&*send, &mut *recv).map_err(nccl_err("all-gather"))?;
            } else {
                let c = parts.max_len();
                let mut slot = scratch(&stream, &mut self.pad_own, c)?;
                let mut pad = scratch(&stream, &mut self.pad, n * c)?;
                if !own.is_empty() {
                    // SAFETY: the caller's `mine`, part(rank).len() f32.
                    let src = unsafe { Borrowed::new(&stream, mine, own.len()) };
                    stream.memcpy_dtod(&*src, &mut slot.slice_mut(..own.len())).map_err(cuda_err("pad"))?;
                }
                self.comm.all_gather(&slot.slice(..c), &mut pad.slice_mut(..n * c)).map_err(nccl_err("all-gather"))?;
                for k in 0..n {
                    let p = parts.part(k);
                    if !p.is_empty() {
                        // SAFETY: part k of the caller's `data`.
                        let mut dst = unsafe { Borrowed::new(&stream, data + 4 * p.start as u64, p.len()) };
                        stream.memcpy_dtod(&pad.slice(k * c..k * c + p.len()), &mut *dst).map_err(cuda_err("unpad"))?;
                    }
                }
                (self.pad, self.pad_own) = (Some(pad), Some(slot));
            }
            stream.synchronize().map_err(cuda_err("all-gather"))
        }

        /// Time `iters` device reduce-scatters and then `iters` all-gathers (each after `warmup`)
        /// of `floats` f32 over `Parts::even(floats, n)` — padded when `n` does not divide
        /// `floats` — through the device-address path; returns the sorted seconds of each and
        /// whether every checked result was exact (rank + 1 summed; part k gathered as k + 1).
        #[allow(clippy::type_complexity)]
        pub fn time_device_halves(
            &mut self,
            floats: usize,
            iters: usize,
            warmup: usize,
        ) -> Result<((Vec<f64>, bool), (Vec<f64>, bool))> {
            let (n, rank) = (self.comm.world_size(), self.comm.rank());
            let parts = Parts::even(floats, n);
            let own = parts.part(rank);
            let want = (n * (n + 1) / 2) as f32;
            let fill = vec![(rank + 1) as f32; floats];
            let full = self.stage(&fill)?;
            let mut out = self.stream.alloc_zeros::<f32>(own.len().max(1)).map_err(cuda_err("bench buffer"))?;
            let (full_ptr, out_ptr) = {
                let (a, _ra) = full.device_ptr(&self.stream);
                let (b, _rb) = out.device_ptr(&self.stream);
                (a, b)
            };
            let mut rs = (Vec::with_capacity(iters), true);
            for i in 0..warmup + iters {
                self.barrier()?;
                let t = std::time::Instant::now();
                // SAFETY: both buffers are ours and idle (synchronized by the previous call).
                unsafe { self.reduce_scatter_device_at(full_ptr, &parts, out_ptr)? };
                if i >= warmup {
                    rs.0.push(t.elapsed().as_secs_f64());
                }
            }
            let got = self.stream.clone_dtoh(&out).map_err(cuda_err("device to host"))?;
            rs.1 = got[..own.len()].iter().all(|&x| x == want);
            // All-gather: this rank's part is rank + 1; every other place starts as -1.
            let mut full = full;
            let mut ag = (Vec::with_capacity(iters), true);
            for i in 0..warmup + iters {
                self.stream.memcpy_htod(&vec![-1.0f32; floats], &mut full).map_err(cuda_err("host to device"))?;
                self.stream
                    .memcpy_htod(&vec![(rank + 1) as f32; own.len().max(1)], &mut out)
                    .map_err(cuda_err("host to device"))?;
                self.barrier()?;
                let t = std::time::Instant::now();
                // SAFETY: as above.
                unsafe { self.all_gather_device_at(out_ptr, &parts, full_ptr)? };
                if i >= warmup {
                    ag.0.push(t.elapsed().as_secs_f64());
                }
            }
            let got = self.stream.clone_dtoh(&full).map_err(cuda_err("device to host"))?;
            ag.1 = (0..n).all(|k| got[parts.part(k)].iter().all(|&x| x == (k + 1) as f32));
            self.staging = Some(full);
            drop(out);
            rs.0.sort_by(f64::total_cmp);
            ag.0.sort_by(f64::total_cmp);
            Ok((rs, ag))
        }

        /// Time `iters` device all-reduces (after `warmup`) of `floats` f32 filled with
        /// rank + 1, each after a barrier; returns the sorted seconds and whether every result
        /// was the exact sum (checked on the host after the timed loop).
        pub fn time_device_all_reduce(
            &mut self,
            floats: usize,
            iters: usize,
            warmup: usize,
        ) -> Result<(Vec<f64>, bool)> {
            let value = (self.comm.rank() + 1) as f32;
            let world = self.comm.world_size();
            let want = (world * (world + 1) / 2) as f32;
            let fill = vec![value; floats];
            let mut buffer = self.stage(&fill)?;
            let mut times = Vec::with_capacity(iters);
            let mut correct = true;
            for i in 0..warmup + iters {
                self.stream
                    .memcpy_htod(&fill, &mut buffer)
                    .map_err(|e| Error::Invalid(format!("nccl: host to device: {e:?}")))?;
                self.barrier()?;
                let t = std::time::Instant::now();
                self.all_reduce_sum_device(&mut buffer)?;
                let dt = t.elapsed().as_secs_f64();
                if i >= warmup {
                    times.push(dt);
                    if i + 1 == warmup + iters {
                        let out = self
                            .stream
                            .clone_dtoh(&buffer)
                            .map_err(|e| Error::Invalid(format!("nccl: device to host: {e:?}")))?;
                        correct &= out.iter().all(|&x| x == want);
                    }
                }
            }
            self.staging = Some(buffer);
            times.sort_by(f64::total_cmp);
            Ok((times, correct))
        }

        /// A device buffer holding `data`, reusing the staging allocation.
        fn stage(&mut self, data: &[f32]) -> Result<CudaSlice<f32>> {
            let fits = self.staging.as_ref().is_some_and(|s| s.len() == data.len());
            let mut buffer = match self.staging.take() {
                Some(s) if fits => s,
                _ => self
                    .stream
                    .alloc_zeros::<f32>(data.len())
                    .map_err(|e| Error::Invalid(format!("nccl staging buffer: {e:?}")))?,
            };
            self.stream
                .memcpy_htod(data, &mut buffer)
                .map_err(|e| Error::Invalid(format!("nccl: host to device: {e:?}")))?;
            Ok(buffer)
        }

        fn unstage(&mut self, buffer: CudaSlice<f32>, data: &mut [f32]) -> Result<()> {
            self.stream
                .memcpy_dtoh(&buffer, data)
                .map_err(|e| Error::Invalid(format!("nccl: device to host: {e:?}")))?;
            self.staging = Some(buffer);
            Ok(())
        }

        pub(super) fn host_all_reduce(&mut self, data: &mut [f32]) -> Result<()> {
            if data.is_empty() {
                return Ok(());
            }
            let mut buffer = self.stage(data)?;
            self.all_reduce_sum_device(&mut buffer)?;
            self.unstage(buffer, data)
        }

        pub(super) fn host_broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()> {
            if data.is_empty() {
                return Ok(());
            }
            let mut buffer = self.stage(data)?;
            self.comm
                .broadcast_in_place(&mut buffer, root as i32)
                .map_err(|e| Error::Invalid(format!("nccl broadcast from rank {root}: {e:?}")))?;
            self.unstage(buffer, data)
        }

        /// The host reduce-scatter: staged, reduced in place on the device (the owned part's
        /// address is `out`), copied back whole (the other parts come back as they went).
        pub(super) fn host_reduce_scatter(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
            if data.is_empty() {
                return Ok(());
            }
            let own = parts.part(self.comm.rank());
            let buffer = self.stage(data)?;
            let ptr = buffer.device_ptr(&self.stream).0;
            // SAFETY: our staging buffer of data.len() = parts.len() f32, idle after the copy.
            unsafe { self.reduce_scatter_device_at(ptr, parts, ptr + 4 * own.start as u64)? };
            self.unstage(buffer, data)
        }

        /// The host all-gather: staged, gathered in place on the device, copied back.
        pub(super) fn host_all_gather(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
            if data.is_empty() {
                return Ok(());
            }
            let own = parts.part(self.comm.rank());
            let buffer = self.stage(data)?;
            let ptr = buffer.device_ptr(&self.stream).0;
            // SAFETY: as in host_reduce_scatter.
            unsafe { self.all_gather_device_at(ptr + 4 * own.start as u64, parts, ptr)? };
            self.unstage(buffer, data)
        }
    }
}

#[cfg(not(feature = "cuda"))]
mod imp {
    use super::*;

    const NOT_BUILT: &str = "this binary was built without the `cuda` feature (cargo build --features cuda)";

    pub fn unique_id() -> Result<Vec<u8>> {
        Err(unavailable(NOT_BUILT))
    }

    /// Never constructed in a build without the `cuda` feature.
    pub struct NcclCollective {
        pub(super) recorder: FlightRecorder,
        pub(super) never: std::convert::Infallible,
    }

    impl NcclCollective {
        pub fn join(_rank: usize, _world: usize, _id: &[u8], _device_index: usize) -> Result<Self> {
            Err(unavailable(NOT_BUILT))
        }
        pub fn time_device_all_reduce(&mut self, _: usize, _: usize, _: usize) -> Result<(Vec<f64>, bool)> {
            match self.never {}
        }
        pub(super) fn host_all_reduce(&mut self, _data: &mut [f32]) -> Result<()> {
            match self.never {}
        }
        pub(super) fn host_broadcast(&mut self, _data: &mut [f32], _root: usize) -> Result<()> {
            match self.never {}
        }
        pub(super) fn host_reduce_scatter(&mut self, _data: &mut [f32], _parts: &Parts) -> Result<()> {
            match self.never {}
        }
        pub(super) fn host_all_gather(&mut self, _data: &mut [f32], _parts: &Parts) -> Result<()> {
            match self.never {}
        }
        #[allow(clippy::type_complexity)]
        pub fn time_device_halves(
            &mut self,
            _: usize,
            _: usize,
            _: usize,
        ) -> Result<((Vec<f64>, bool), (Vec<f64>, bool))> {
            match self.never {}
        }
    }
}

pub use imp::{NcclCollective, unique_id};

impl Collective for NcclCollective {
    fn rank(&self) -> usize {
        #[cfg(feature = "cuda")]
        return self.comm.rank();
        #[cfg(not(feature = "cuda"))]
        match self.never {}
    }
    fn world_size(&self) -> usize {
        #[cfg(feature = "cuda")]
        return self.comm.world_size();
        #[cfg(not(feature = "cuda"))]
        match self.never {}
    }
    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()> {
        let started = std::time::Instant::now();
        let out = self.host_all_reduce(data);
        tracing::trace!(floats = data.len(), ms = started.elapsed().as_secs_f64() * 1e3, "nccl all-reduce");
        out
    }
    fn reduce_scatter_sum_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world_size(), "reduce-scatter")?;
        let rank = self.rank();
        let mut recorder = std::mem::take(&mut self.recorder);
        let out = recorder.record(rank, "reduce_scatter", data.len() * 4, &mut 0.0, || {
            self.host_reduce_scatter(data, parts).map(|_| 0.0)
        });
        self.recorder = recorder;
        out
    }
    fn all_gather_parts(&mut self, data: &mut [f32], parts: &Parts) -> Result<()> {
        parts.check(data.len(), self.world_size(), "all-gather")?;
        let rank = self.rank();
        let mut recorder = std::mem::take(&mut self.recorder);
        let out = recorder
            .record(rank, "all_gather", data.len() * 4, &mut 0.0, || self.host_all_gather(data, parts).map(|_| 0.0));
        self.recorder = recorder;
        out
    }
    fn broadcast(&mut self, data: &mut [f32], root: usize) -> Result<()> {
        self.host_broadcast(data, root)
    }
    fn recorder(&self) -> &FlightRecorder {
        &self.recorder
    }
    #[cfg(feature = "cuda")]
    fn device_reduce(&mut self) -> Option<&mut dyn super::DeviceReduce> {
        Some(self)
    }
}

#[cfg(feature = "cuda")]
impl super::DeviceReduce for NcclCollective {
    unsafe fn all_reduce_sum_at(&mut self, ptr: u64, len: usize) -> Result<()> {
        let started = std::time::Instant::now();
        // SAFETY: the caller's contract is this one's.
        let out = unsafe { self.all_reduce_at(ptr, len) };
        tracing::trace!(floats = len, ms = started.elapsed().as_secs_f64() * 1e3, "nccl device all-reduce");
        out
    }

    unsafe fn reduce_scatter_sum_at(&mut self, data: u64, parts: &Parts, out: u64) -> Result<()> {
        let (rank, bytes) = (self.comm.rank(), parts.len() * 4);
        let mut recorder = std::mem::take(&mut self.recorder);
        // SAFETY: the caller's contract is this one's.
        let result = recorder.record(rank, "reduce_scatter_device", bytes, &mut 0.0, || {
            unsafe { self.reduce_scatter_device_at(data, parts, out) }.map(|_| 0.0)
        });
        self.recorder = recorder;
        result
    }

    unsafe fn all_gather_at(&mut self, mine: u64, parts: &Parts, data: u64) -> Result<()> {
        let (rank, bytes) = (self.comm.rank(), parts.len() * 4);
        let mut recorder = std::mem::take(&mut self.recorder);
        // SAFETY: the caller's contract is this one's.
        let result = recorder.record(rank, "all_gather_device", bytes, &mut 0.0, || {
            unsafe { self.all_gather_device_at(mine, parts, data) }.map(|_| 0.0)
        });
        self.recorder = recorder;
        result
    }
}

#[cfg(test)]
mod tests {
    #[cfg(not(feature = "cuda"))]
    #[test]
    fn without_the_cuda_feature_nccl_says_how_to_get_it() {
        let err = super::unique_id().unwrap_err().to_string();
        assert!(err.contains("cluster.collective") && err.contains("--features cuda"), "{err}");
        let err = super::NcclCollective::join(0, 1, &[0; super::ID_BYTES], 0).err().unwrap().to_string();
        assert!(err.contains("--features cuda"), "{err}");
    }
}
