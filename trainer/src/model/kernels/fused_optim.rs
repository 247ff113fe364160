//! The optimizer's passes over every parameter as cube kernels (`HYWORLD_FUSED=adamw,grad_norm`
//! or `all`): one AdamW update per parameter, and each gradient's sum of squares for the global
//! norm. burn's composition of AdamW (`optim.rs`) is twelve ops per parameter, each a pass over
//! f32 memory with an allocation; the norm casts every gradient to f32, squares it and sums it,
//! and the clip scales it in another pass. Round 20 (docs/perf.md) put those at 46 ms of the
//! bench model's 191 ms step and 121 of bench-1b's 324 on an H100. Here the update reads the
//! master, gradient and moments once and writes them (and the rounded parameter) once, with
//! the clip folded in as a scale; the norm reads each gradient once.
//!
//! The sums go through shared memory in a fixed order over a fixed number of cubes, so the norm
//! is deterministic and runs on any cube runtime (wgpu on Mesa's lavapipe in the tests).

use burn::tensor::{DType, Shape};
use burn_cubecl::CubeRuntime;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::prelude::*;

use super::fused::{ELEMENT_UNITS, Elements, ROW_UNITS, cube_sum, elements, per_element};
use super::{AdamWScalars, address_type, empty_contiguous};

/// Most cubes of the squared-norm pass: each sums a strided share of the gradient, so a
/// gradient's partial sums (and their order) depend only on its length.
const NORM_CUBES: usize = 1024;

/// One AdamW update, element by element, in f32: g = scale · grad, m = b1 m + (1 − b1) g,
/// v = b2 v + (1 − b2) g², p = keep · p − lr · (m / bias1) / (√(v / bias2) + eps), with
/// keep = 1 − lr · wd for a decayed parameter (else 1): `optim.rs`'s `adamw_step`, in its order.
/// `param_out` gets p rounded to the model's dtype when `narrow` (a half-precision model).
#[cube(launch, address_type = "dynamic")]
#[allow(clippy::too_many_arguments)]
fn adamw_kernel<G: Float, P: Float>(
    master: &Tensor<f32>,
    grad: &Tensor<G>,
    exp_avg: &Tensor<f32>,
    exp_avg_sq: &Tensor<f32>,
    master_out: &mut Tensor<f32>,
    exp_avg_out: &mut Tensor<f32>,
    exp_avg_sq_out: &mut Tensor<f32>,
    param_out: &mut Tensor<P>,
    scale: f32,
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    bias1: f32,
    bias2: f32,
    eps: f32,
    lr: f32,
    keep: f32,
    #[comptime] narrow: bool,
    #[define(G, P)] _dtypes: [StorageType; 2],
) {
    let n = master_out.len();
    let Elements { first, stride, count } = elements(n);
    for j in 0..count {
        let i = first + j * stride;
        if i < n {
            let g = f32::cast_from(grad[i]) * scale;
            let m = exp_avg[i] * b1 + g * one_minus_b1;
            let v = exp_avg_sq[i] * b2 + g * g * one_minus_b2;
            let denom = f32::sqrt(v / bias2) + eps;
            let p = master[i] * keep - m / bias1 / denom * lr;
            exp_avg_out[i] = m;
            exp_avg_sq_out[i] = v;
            master_out[i] = p;
            if narrow {
                param_out[i] = P::cast_from(p);
            }
        }
    }
}

/// `partial[offset + cube]` = Σ grad² over the cube's strided share (f32). ROW_UNITS units a
/// cube. Each gradient's launch writes its own range of one buffer, so no concatenation follows.
#[cube(launch, address_type = "dynamic")]
fn squares_kernel<G: Float>(
    grad: &Tensor<G>,
    partial: &mut Tensor<f32>,
    offset: u32,
    #[define(G)] _dtype: StorageType,
) {
    let n = grad.len();
    let Elements { first, stride, count } = elements(n);
    let mut sum = f32::new(0.0);
    for j in 0..count {
        let i = first + j * stride;
        if i < n {
            let g = f32::cast_from(grad[i]);
            sum += g * g;
        }
    }
    let mut shared = SharedMemory::<f32>::new(comptime!(ROW_UNITS));
    let total = cube_sum(sum, &mut shared);
    if UNIT_POS == 0 {
        partial[offset as usize + CUBE_POS] = total;
    }
}

/// The updated (master, exp_avg, exp_avg_sq) of one parameter, f32, and the master rounded to
/// `narrow` when given. All inputs are 1-d of one length; master and moments f32.
pub fn adamw<R: CubeRuntime>(
    master: CubeTensor<R>,
    grad: CubeTensor<R>,
    exp_avg: CubeTensor<R>,
    exp_avg_sq: CubeTensor<R>,
    s: &AdamWScalars,
    narrow: Option<DType>,
) -> (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>, Option<CubeTensor<R>>) {
    let [master, grad, exp_avg, exp_avg_sq] = [master, grad, exp_avg, exp_avg_sq].map(into_contiguous);
    let n = master.meta.num_elements();
    let shape = || Shape::new([n]);
    let [master_out, exp_avg_out, exp_avg_sq_out] = [(); 3].map(|_| empty_contiguous(&master, shape(), DType::F32));
    // A model in f32 holds the master itself: no rounded copy (one element stands in for it).
    let param_out = match narrow {
        Some(dtype) => empty_contiguous(&master, shape(), dtype),
        None => empty_contiguous(&master, Shape::new([1]), DType::F32),
    };
    let dtypes = [grad.dtype.into(), param_out.dtype.into()];
    let client = master.client.clone();
    adamw_kernel::launch(
        &client,
        per_element(n),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&master, &grad, &exp_avg, &exp_avg_sq, &master_out, &param_out]),
        master.into_tensor_arg(),
        grad.into_tensor_arg(),
        exp_avg.into_tensor_arg(),
        exp_avg_sq.into_tensor_arg(),
        master_out.clone().into_tensor_arg(),
        exp_avg_out.clone().into_tensor_arg(),
        exp_avg_sq_out.clone().into_tensor_arg(),
        param_out.clone().into_tensor_arg(),
        s.scale,
        s.b1,
        s.one_minus_b1,
        s.b2,
        s.one_minus_b2,
        s.bias1,
        s.bias2,
        s.eps,
        s.lr,
        s.keep,
        narrow.is_some(),
        dtypes,
    );
    (master_out, exp_avg_out, exp_avg_sq_out, narrow.map(|_| param_out))
}

/// Σ grad² of every 1-d gradient as partial sums in one f32 buffer, each gradient's cubes after
/// the last's (their total is the squared norm). None for no gradients.
pub fn squares<R: CubeRuntime>(grads: Vec<CubeTensor<R>>) -> Option<CubeTensor<R>> {
    let grads: Vec<_> = grads.into_iter().map(into_contiguous).collect();
    let cubes: Vec<usize> =
        grads.iter().map(|g| g.meta.num_elements().div_ceil(ROW_UNITS).clamp(1, NORM_CUBES)).collect();
    let partial = empty_contiguous(grads.first()?, Shape::new([cubes.iter().sum()]), DType::F32);
    let mut offset = 0;
    for (grad, cubes) in grads.into_iter().zip(cubes) {
        let (dtype, client) = (grad.dtype, grad.client.clone());
        squares_kernel::launch(
            &client,
            CubeCount::new_1d(cubes as u32),
            CubeDim::new_1d(ROW_UNITS as u32),
            address_type(&[&grad, &partial]),
            grad.into_tensor_arg(),
            partial.clone().into_tensor_arg(),
            offset as u32,
            dtype.into(),
        );
        offset += cubes;
    }
    Some(partial)
}
