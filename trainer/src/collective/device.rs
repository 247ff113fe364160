//! The gradient all-reduce on the GPU: a cuda rank whose collective reduces device buffers
//! (`nccl`) sums its gradients where they are, with no copy through host memory.
//!
//! The per-parameter gradients are cast to f32 (the reduction is summed in f32 whatever the
//! model's precision, as the host path does), concatenated into one device tensor, reduced in
//! place by address, and split back into per-parameter tensors of their own dtype.
//!
//! For a sharded optimizer on the GPU: [`reduce_scatter_on_device`] reduces a bucket of
//! gradients and returns only this rank's part (f32), and [`all_gather_on_device`] rebuilds the
//! bucket (f32) from every rank's part — the ring's [`Parts`] layout, through NCCL's
//! reduce-scatter / all-gather (padded where the parts are unequal, see `nccl`).
//! UNTESTED ON A GPU (compiles with the `cuda` feature; not yet run).

use burn::tensor::backend::Backend;
use burn::tensor::{DType, Tensor, TensorPrimitive};
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::CudaRuntime;

use super::{Collective, Parts};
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

/// This rank's part (`parts.part(rank)`) of the bucket `grads` (concatenated in order,
/// `parts.len()` elements in all) summed over the group, as an f32 tensor on the device, where B
/// is a cuda backend and the collective reduces device buffers; otherwise `grads` back,
/// untouched. The concatenated f32 bucket is freed on return: the caller keeps only its part.
pub fn reduce_scatter_on_device<B: Backend>(
    collective: &mut dyn Collective,
    grads: Vec<Tensor<B, 1>>,
    parts: &Parts,
) -> Result<std::result::Result<Tensor<B, 1>, Vec<Tensor<B, 1>>>> {
    if collective.device_reduce().is_none() || grads.is_empty() {
        return Ok(Err(grads));
    }
    let grads = match same::<_, Vec<Tensor<CudaBf16, 1>>>(grads) {
        Ok(grads) => return Ok(Ok(same(scatter(collective, grads, parts)?).ok().expect("B is CudaBf16"))),
        Err(grads) => grads,
    };
    match same::<_, Vec<Tensor<CudaF32, 1>>>(grads) {
        Ok(grads) => Ok(Ok(same(scatter(collective, grads, parts)?).ok().expect("B is CudaF32"))),
        Err(grads) => Ok(Err(grads)),
    }
}

/// The whole bucket (`parts.len()` elements, f32) with part `k` from rank `k`, this rank's being
/// `mine` (`parts.part(rank).len()` elements, any float dtype), where B is a cuda backend and the
/// collective reduces device buffers; otherwise `mine` back, untouched.
pub fn all_gather_on_device<B: Backend>(
    collective: &mut dyn Collective,
    mine: Tensor<B, 1>,
    parts: &Parts,
) -> Result<std::result::Result<Tensor<B, 1>, Tensor<B, 1>>> {
    if collective.device_reduce().is_none() {
        return Ok(Err(mine));
    }
    let mine = match same::<_, Tensor<CudaBf16, 1>>(mine) {
        Ok(mine) => return Ok(Ok(same(gather(collective, mine, parts)?).ok().expect("B is CudaBf16"))),
        Err(mine) => mine,
    };
    match same::<_, Tensor<CudaF32, 1>>(mine) {
        Ok(mine) => Ok(Ok(same(gather(collective, mine, parts)?).ok().expect("B is CudaF32"))),
        Err(mine) => Ok(Err(mine)),
    }
}

/// `t` as a contiguous f32 primitive.
fn contiguous_f32<C>(t: Tensor<C, 1>) -> CubeTensor<CudaRuntime>
where
    C: Backend<FloatTensorPrimitive = CubeTensor<CudaRuntime>>,
{
    burn_cubecl::kernel::into_contiguous(t.cast(DType::F32).into_primitive().tensor())
}

/// Run `op` on the device addresses of `input` and `output` (0 for an empty one, which NCCL
/// never reads or writes: see `nccl`'s padding), after every kernel that wrote them finished,
/// with their resources held for the call.
fn at_addresses(
    input: &CubeTensor<CudaRuntime>,
    output: &CubeTensor<CudaRuntime>,
    op: impl FnOnce(u64, u64) -> Result<()>,
) -> Result<()> {
    let client = input.client.clone();
    let failed = |what: &str, e: &dyn std::fmt::Debug| Error::Invalid(format!("device collective: {what}: {e:?}"));
    // Every kernel that writes the buffers must be done before NCCL (on its own stream) reads them.
    cubecl::future::block_on(client.sync()).map_err(|e| failed("device sync", &e))?;
    let resource = |t: &CubeTensor<CudaRuntime>| {
        (t.meta.shape().num_elements() > 0)
            .then(|| client.get_resource(t.handle.clone()))
            .transpose()
            .map_err(|e| failed("buffer address", &e))
    };
    let (input_res, output_res) = (resource(input)?, resource(output)?);
    let out =
        op(input_res.as_ref().map_or(0, |r| r.resource().ptr), output_res.as_ref().map_or(0, |r| r.resource().ptr));
    drop((input_res, output_res));
    out
}

fn scatter<C>(collective: &mut dyn Collective, grads: Vec<Tensor<C, 1>>, parts: &Parts) -> Result<Tensor<C, 1>>
where
    C: Backend<FloatTensorPrimitive = CubeTensor<CudaRuntime>>,
{
    let device = grads[0].device();
    let flat = Tensor::cat(grads.into_iter().map(|g| g.cast(DType::F32)).collect(), 0);
    parts.check(flat.dims()[0], collective.world_size(), "reduce-scatter")?;
    let own = parts.part(collective.rank()).len();
    let input = contiguous_f32(flat);
    let output = contiguous_f32(Tensor::<C, 1>::empty([own], (&device, DType::F32)));
    let reducer = collective.device_reduce().expect("checked by the caller");
    // SAFETY: both buffers are alive (`input`, `output`), contiguous f32 of parts.len() and own
    // elements, distinct, and burn's stream is idle (synced in at_addresses).
    at_addresses(&input, &output, |i, o| unsafe { reducer.reduce_scatter_sum_at(i, parts, o) })?;
    drop(input);
    Ok(Tensor::from_primitive(TensorPrimitive::Float(output)))
}

fn gather<C>(collective: &mut dyn Collective, mine: Tensor<C, 1>, parts: &Parts) -> Result<Tensor<C, 1>>
where
    C: Backend<FloatTensorPrimitive = CubeTensor<CudaRuntime>>,
{
    let device = mine.device();
    parts.owned_checked(parts.len(), collective.world_size(), collective.rank(), mine.dims()[0], "all-gather")?;
    let input = contiguous_f32(mine);
    let output = contiguous_f32(Tensor::<C, 1>::empty([parts.len()], (&device, DType::F32)));
    let reducer = collective.device_reduce().expect("checked by the caller");
    // SAFETY: as in `scatter`.
    at_addresses(&input, &output, |i, o| unsafe { reducer.all_gather_at(i, parts, o) })?;
    drop(input);
    Ok(Tensor::from_primitive(TensorPrimitive::Float(output)))
}
