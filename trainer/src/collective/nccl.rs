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
//! Built without the `cuda` feature, [`unique_id`] and [`NcclCollective::join`] return an error
//! that says so; nothing else changes.

use super::{Collective, FlightRecorder};
use crate::{Error, Result};

/// Bytes of an NCCL unique id (`ncclUniqueId`).
pub const ID_BYTES: usize = 128;

fn unavailable(why: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("cluster.collective = \"nccl\": {why}"))
}

#[cfg(feature = "cuda")]
mod imp {
    use std::sync::Arc;

    use cudarc::driver::{CudaContext, CudaSlice, CudaStream};
    use cudarc::nccl::safe::{Comm, Id, ReduceOp};

    use super::*;
    use crate::collective::Collective;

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
            Ok(NcclCollective { comm, stream, staging: None, recorder: FlightRecorder::default() })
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
