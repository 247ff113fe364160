//! The token cross-entropy −log softmax(x)[t] over the vocabulary in one cube kernel each
//! way. burn's form widens the [tokens, vocab] logits to f32 and composes log-softmax from
//! max/sub/exp/sum/log/sub before the gather, each a pass over the largest activation of the
//! step (b8: 16384 × 43008), several of them kept for the backward. Here one plane (warp)
//! owns a row: the forward reads it once (an online max and sum of exponentials in f32) and
//! keeps only the row's log-sum-exp; the backward reads it once more and writes
//! g · (softmax(x) − onehot(t)) in the logits' dtype. Without plane operations (lavapipe in
//! the tests) a row's lanes reduce through shared memory (`softmax_rows.rs`).

use burn_cubecl::CubeRuntime;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::prelude::*;

use super::softmax_rows::{PlaneRow, end_past_rows, plane_row, planes, row_launch, row_max, row_sum, scratch_len};
use super::{address_type, empty_contiguous};

#[cube(launch, address_type = "dynamic")]
fn ce_rows_kernel<E: Float, I: Int>(
    logits: &Tensor<E>,
    targets: &Tensor<I>,
    loss: &mut Tensor<f32>,
    lse: &mut Tensor<f32>,
    #[comptime] planes: bool,
    #[define(E, I)] _dtypes: [StorageType; 2],
) {
    let PlaneRow { row, rows, base, cols, live, lane, step, per_lane } = plane_row(logits);
    end_past_rows(row, rows, planes);
    let mut scratch = SharedMemory::<f32>::new(comptime!(scratch_len(planes)));

    // Each lane's running max and sum of exp(x − max), rescaled when the max grows.
    let mut max = f32::min_value();
    let mut sum = f32::new(0.0);
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            let x = f32::cast_from(logits[base + i]);
            let grown = f32::max(max, x);
            sum = sum * f32::exp(max - grown) + f32::exp(x - grown);
            max = grown;
        }
    }
    let most = row_max(max, &mut scratch, planes);
    let total = row_sum(sum * f32::exp(max - most), &mut scratch, planes);
    let log_sum_exp = most + f32::ln(total);

    if lane == 0 && row < rows {
        let t = usize::cast_from(targets[row]);
        let picked = if t < cols { f32::cast_from(logits[base + t]) } else { f32::new(0.0) };
        loss[row] = log_sum_exp - picked;
        lse[row] = log_sum_exp;
    }
}

#[cube(launch, address_type = "dynamic")]
fn ce_rows_backward_kernel<E: Float, I: Int>(
    logits: &Tensor<E>,
    targets: &Tensor<I>,
    lse: &Tensor<f32>,
    grad: &Tensor<f32>,
    logits_grad: &mut Tensor<E>,
    #[define(E, I)] _dtypes: [StorageType; 2],
) {
    let PlaneRow { row, rows, base, cols, lane, step, per_lane, .. } = plane_row(logits);
    if row >= rows {
        terminate!();
    }

    let t = usize::cast_from(targets[row]);
    let g = grad[row];
    let log_sum_exp = lse[row];
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            let p = f32::exp(f32::cast_from(logits[base + i]) - log_sum_exp);
            let d = if i == t { p - f32::new(1.0) } else { p };
            logits_grad[base + i] = E::cast_from(g * d);
        }
    }
}

/// The per-token cross-entropy of `logits` [.., vocab] at `targets` [..] (an int tensor of the
/// same leading shape), and each row's log-sum-exp for the backward; both f32 of `targets`'
/// shape. A target outside the vocabulary scores 0 for its logit.
pub fn forward<R: CubeRuntime>(logits: CubeTensor<R>, targets: CubeTensor<R>) -> (CubeTensor<R>, CubeTensor<R>) {
    let (logits, targets) = (into_contiguous(logits), into_contiguous(targets));
    let planes = planes(&logits);
    let f32_rows = || empty_contiguous(&logits, targets.meta.shape().clone(), burn::tensor::DType::F32);
    let (loss, lse) = (f32_rows(), f32_rows());
    let (count, dim) = row_launch(&logits);
    let dtypes = [logits.dtype.into(), targets.dtype.into()];
    ce_rows_kernel::launch(
        &loss.client,
        count,
        dim,
        address_type(&[&logits, &targets, &loss, &lse]),
        logits.into_tensor_arg(),
        targets.into_tensor_arg(),
        loss.clone().into_tensor_arg(),
        lse.clone().into_tensor_arg(),
        planes,
        dtypes,
    );
    (loss, lse)
}

/// The logits' gradient of [`forward`] for the loss gradient `grad` (f32, one per row):
/// `grad · (exp(x − lse) − onehot(target))`, in the logits' dtype.
pub fn backward<R: CubeRuntime>(
    logits: CubeTensor<R>,
    targets: CubeTensor<R>,
    lse: CubeTensor<R>,
    grad: CubeTensor<R>,
) -> CubeTensor<R> {
    let (logits, targets) = (into_contiguous(logits), into_contiguous(targets));
    let (lse, grad) = (into_contiguous(lse), into_contiguous(grad));
    let logits_grad = empty_contiguous(&logits, logits.meta.shape().clone(), logits.dtype);
    let (count, dim) = row_launch(&logits);
    let dtypes = [logits.dtype.into(), targets.dtype.into()];
    ce_rows_backward_kernel::launch(
        &logits_grad.client,
        count,
        dim,
        address_type(&[&logits, &targets, &lse, &grad, &logits_grad]),
        logits.into_tensor_arg(),
        targets.into_tensor_arg(),
        lse.into_tensor_arg(),
        grad.into_tensor_arg(),
        logits_grad.clone().into_tensor_arg(),
        dtypes,
    );
    logits_grad
}
