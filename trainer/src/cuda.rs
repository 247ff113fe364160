//! What the cuda (and wgpu) builds know about their concrete backends, and the one way
//! backend-generic code asks whether its backend is one of them: for the kernels and device
//! buffers that burn's generic API does not reach (model/kernels, collective/device).

use std::any::Any;

/// The bf16 cuda backend (`cluster.precision = "bf16"`).
#[cfg(feature = "cuda")]
pub type CudaBf16 = burn::backend::Cuda<burn::tensor::bf16, i32>;
/// The f32 cuda backend.
#[cfg(feature = "cuda")]
pub type CudaF32 = burn::backend::Cuda<f32, i32>;

/// burn's wgpu backend in f32 (the `wgpu` feature): the flash kernels' checks on Mesa's
/// software Vulkan (lavapipe), which has no bf16.
#[cfg(feature = "wgpu")]
pub type WgpuF32 = burn::backend::Wgpu<f32, i32, u32>;

/// x as a U when T is U, else x back. Generic code stays generic (no cuda-only trait bounds on
/// every model type); only the caller that has a cuda-only path asks.
pub fn same<T: 'static, U: 'static>(x: T) -> Result<U, T> {
    let boxed: Box<dyn Any> = Box::new(x);
    boxed.downcast::<U>().map(|u| *u).map_err(|b| *b.downcast::<T>().expect("a box of T"))
}

/// Device memory held by cubecl's pools for the work the calling thread queues (cubecl gives
/// each thread its own stream, and each stream its own pools), in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolMemory {
    /// What live tensors occupy: the least any allocator could hold.
    pub in_use: u64,
    /// What the pools have taken from the driver, in use or not.
    pub reserved: u64,
}

/// Queues `f`'s device work (cuBLAS, the NVRTC flash kernels: `model/kernels/`) on cubecl's
/// buffers `tensors` behind every kernel cubecl has queued for this thread. `f` gets the
/// buffers' device addresses, in `tensors`' order, and the stream to queue on:
/// - cubecl's own stream, when every buffer belongs to it (the patched cubecl-cuda says so,
///   `vendor/cubecl-cuda/PATCHED.md`): nothing waits, cubecl's next kernels queue behind `f`'s;
/// - else `fallback`, once cubecl's stream has drained, and this waits for `fallback` before
///   it returns (two host waits; a buffer made on another thread's stream takes this way).
///
/// `context` is the caller's handle on the device's primary context, which cubecl's streams
/// belong to.
#[cfg(feature = "cuda")]
pub fn queue_behind_cubecl<T>(
    tensors: &[&burn_cubecl::tensor::CubeTensor<cubecl::cuda::CudaRuntime>],
    context: &std::sync::Arc<cudarc::driver::CudaContext>,
    fallback: &std::sync::Arc<cudarc::driver::CudaStream>,
    f: impl FnOnce(&[u64], &std::sync::Arc<cudarc::driver::CudaStream>) -> Result<T, String>,
) -> Result<T, String> {
    let Some(first) = tensors.first() else { return f(&[], fallback) };
    let client = first.client.clone();
    let held = tensors
        .iter()
        .map(|t| client.get_resource(t.handle.clone()).map_err(|e| format!("buffer address: {e:?}")))
        .collect::<Result<Vec<_>, _>>()?;
    let addresses: Vec<u64> = held.iter().map(|h| h.resource().ptr).collect();
    let streams: Vec<_> = held.iter().map(|h| h.resource().stream).collect();
    if !streams[0].is_null() && streams.iter().all(|s| *s == streams[0]) {
        // SAFETY: the stream is cubecl's for this thread, made in the device's primary context
        // (`context`'s) and alive as long as cubecl's server, i.e. the process. cubecl launches
        // its kernels as they are asked for, and `get_resource` answered after every earlier
        // request, so `f`'s work runs after the kernels that wrote these buffers and before any
        // cubecl queues later; a buffer dropped after this returns is reused only by work
        // queued on the same stream, behind `f`'s.
        let queue = unsafe { context.wrap_borrowed_stream(streams[0]) };
        return f(&addresses, &queue);
    }
    // Every kernel that writes the inputs (and the outputs' allocations) must be done before
    // another stream reads or writes them; `held` keeps the buffers until `fallback` is too.
    cubecl::future::block_on(client.sync()).map_err(|e| format!("device sync: {e:?}"))?;
    let out = f(&addresses, fallback)?;
    fallback.synchronize().map_err(|e| format!("stream sync: {e:?}"))?;
    drop(held);
    Ok(out)
}

/// The pools' memory on `device` when it is a cuda or wgpu device, else None (and None if cubecl cannot
/// say). The figure a memory plan predicts is `in_use`; nvidia-smi sees `reserved` plus the
/// CUDA context.
pub fn pool_memory<D: Clone + 'static>(device: &D) -> Option<PoolMemory> {
    #[cfg(feature = "cuda")]
    if let Ok(device) = same::<D, burn::backend::cuda::CudaDevice>(device.clone()) {
        return pools_of::<cubecl::cuda::CudaRuntime>(&device);
    }
    // The same pools' count on wgpu (Mesa's lavapipe in the tests): what a step keeps, on the CPU.
    #[cfg(feature = "wgpu")]
    if let Ok(device) = same::<D, burn::backend::wgpu::WgpuDevice>(device.clone()) {
        return pools_of::<cubecl::wgpu::WgpuRuntime>(&device);
    }
    let _ = device;
    None
}

fn pools_of<R: cubecl::Runtime>(device: &R::Device) -> Option<PoolMemory> {
    let usage = R::client(device).memory_usage().ok()?;
    Some(PoolMemory { in_use: usage.bytes_in_use, reserved: usage.bytes_reserved })
}

/// The most memory cubecl's pools held in use for the calling thread's stream while it ran:
/// a second thread reads the pools' count every `every` until [`PoolPeak::stop`]. The pools
/// count at allocation, which is when the host queues an op, so this is the high-water mark a
/// memory plan predicts, to within what lives shorter than one sampling period.
#[cfg(feature = "cuda")]
pub struct PoolPeak {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    sampler: std::thread::JoinHandle<u64>,
}

#[cfg(feature = "cuda")]
impl PoolPeak {
    /// Starts sampling `device`'s pools of this thread's stream; None off cuda.
    pub fn start<D: Clone + 'static>(device: &D, every: std::time::Duration) -> Option<Self> {
        use cubecl::Runtime;
        use std::sync::atomic::{AtomicBool, Ordering};
        let device = same::<D, burn::backend::cuda::CudaDevice>(device.clone()).ok()?;
        let mut client = cubecl::cuda::CudaRuntime::client(&device);
        // SAFETY: the sampler's client only reads the pools' counters of this thread's stream;
        // it queues no work on it, so the stream's order is untouched.
        unsafe { client.set_stream(cubecl::stream_id::StreamId::current()) };
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let stopped = stop.clone();
        let sampler = std::thread::spawn(move || {
            let mut most = 0;
            while !stopped.load(Ordering::Relaxed) {
                if let Ok(usage) = client.memory_usage() {
                    most = most.max(usage.bytes_in_use);
                }
                std::thread::sleep(every);
            }
            most
        });
        Some(Self { stop, sampler })
    }

    /// The most bytes in use seen.
    pub fn stop(self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.sampler.join().unwrap_or(0)
    }
}
