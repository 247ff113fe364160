//! Data-parallel gradient exchange: every rank's per-parameter gradients summed over the group,
//! in buckets, in parameter walk order (the same layout on every rank). Every rank's loss is
//! normalised by the global batch's denominators, so the sum is the gradient of the whole
//! global batch.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use super::{Collective, all_reduce_sum_bucketed};
use crate::Result;
use crate::model::params::{float_tensor, tensor_to_vec};

/// Sum `grads` over the group and return them as per-parameter tensors again: on the host as
/// one flat f32 vector reduced in buckets of at most `bucket_elems`, or — for a cuda rank whose
/// collective reduces device buffers (`nccl`) — on the GPU, in one buffer.
pub fn all_reduce_gradients<B: Backend>(
    collective: &mut dyn Collective,
    grads: Vec<Tensor<B, 1>>,
    bucket_elems: usize,
    device: &B::Device,
) -> Result<Vec<Tensor<B, 1>>> {
    #[cfg(feature = "cuda")]
    let grads = match super::device::all_reduce_on_device(collective, grads)? {
        Ok(reduced) => return Ok(reduced),
        Err(grads) => grads,
    };
    let sizes: Vec<usize> = grads.iter().map(|g| g.dims()[0]).collect();
    let mut flat = Vec::with_capacity(sizes.iter().sum());
    for g in grads {
        flat.extend(tensor_to_vec(g));
    }
    all_reduce_sum_bucketed(collective, &mut flat, bucket_elems)?;
    let mut out = Vec::with_capacity(sizes.len());
    let mut offset = 0;
    for n in sizes {
        out.push(float_tensor(flat[offset..offset + n].to_vec(), [n], device));
        offset += n;
    }
    Ok(out)
}

/// Bus bandwidth of an all-reduce of `bytes` over `world` ranks that took `seconds`:
/// algbw · 2(n − 1)/n, in GB/s (nccl-tests' convention).
pub fn all_reduce_busbw_gbps(bytes: usize, world: usize, seconds: f64) -> f64 {
    bytes as f64 * 2.0 * (world - 1) as f64 / world as f64 / seconds.max(1e-9) / 1e9
}
