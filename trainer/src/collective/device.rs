//! The gradient all-reduce on the GPU: a cuda rank whose collective reduces device buffers
//! (`nccl`) sums its gradients where they are, with no copy through host memory.
//!
//! The per-parameter gradients are cast to f32 (the reduction is summed in f32 whatever the
//! model's precision, as the host path does), concatenated into one device tensor, reduced in
//! place by address, and split back into per-parameter tensors of their own dtype.

use burn::tensor::backend::Backend;
use burn::tensor::{DType, Tensor, TensorPrimitive};
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::CudaRuntime;

use super::Collective;
use crate::cuda::{CudaBf16, CudaF32, same};
use crate::{Error, Result};

/// `grads` summed over the group on the device, where B is a cuda backend and the collective
/// reduces device buffers; otherwise `grads` back, untouched, for the host path.
pub fn all_reduce_on_device<B: Backend>(
    collective: &mut dyn Collective,
    grads: Vec<Tensor<B, 1>>,
) -> Result<std::result::Result<Vec<Tensor<B, 1>>, Vec<Tensor<B, 1>>>> {
    if collective.device_reduce().is_none() || grads.is_empty() {
        return Ok(Err(grads));
    }
    let grads = match same::<_, Vec<Tensor<CudaBf16, 1>>>(grads) {
        Ok(grads) => return Ok(Ok(same(reduce(collective, grads)?).ok().expect("B is CudaBf16"))),
        Err(grads) => grads,
    };
    match same::<_, Vec<Tensor<CudaF32, 1>>>(grads) {
        Ok(grads) => Ok(Ok(same(reduce(collective, grads)?).ok().expect("B is CudaF32"))),
        Err(grads) => Ok(Err(grads)),
    }
}

fn reduce<C>(collective: &mut dyn Collective, grads: Vec<Tensor<C, 1>>) -> Result<Vec<Tensor<C, 1>>>
where
    C: Backend<FloatTensorPrimitive = CubeTensor<CudaRuntime>>,
{
    let dtype = grads[0].dtype();
    let sizes: Vec<usize> = grads.iter().map(|g| g.dims()[0]).collect();
    let flat = Tensor::cat(grads.into_iter().map(|g| g.cast(DType::F32)).collect(), 0);
    let len = flat.dims()[0];
    let primitive: CubeTensor<CudaRuntime> = flat.into_primitive().tensor();
    let client = primitive.client.clone();
    let failed = |what: &str, e: &dyn std::fmt::Debug| Error::Invalid(format!("device all-reduce: {what}: {e:?}"));
    // Every kernel that writes the buffer must be done before NCCL (on its own stream) reads it.
    cubecl::future::block_on(client.sync()).map_err(|e| failed("device sync", &e))?;
    let resource = client.get_resource(primitive.handle.clone()).map_err(|e| failed("buffer address", &e))?;
    let reducer = collective.device_reduce().expect("checked by the caller");
    // SAFETY: `resource` keeps the buffer alive and it holds `len` f32 (the contiguous result of
    // `cat`); burn's stream is idle (synced above) and nothing else holds this tensor.
    unsafe { reducer.all_reduce_sum_at(resource.resource().ptr, len)? };
    drop(resource);
    let flat = Tensor::<C, 1>::from_primitive(TensorPrimitive::Float(primitive));
    let mut out = Vec::with_capacity(sizes.len());
    let mut offset = 0;
    for n in sizes {
        out.push(flat.clone().narrow(0, offset, n).cast(dtype));
        offset += n;
    }
    Ok(out)
}
