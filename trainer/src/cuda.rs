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
