//! Softmax over the last dimension in one cube kernel. burn's default composes it from
//! max/sub/exp/sum/div, five passes whose two broadcast ones (sub, div: the row statistic
//! against every element) ran at a third of the copy bandwidth on an H100; here one plane
//! (warp) owns a row, reduces its max and sum with plane operations in f32, and
//! writes the normalised exponentials: the row is read three times (from L1/L2 after the first)
//! and written once. The backward (`y ⊙ (g − Σ g ⊙ y)`) is one kernel of the same shape,
//! where burn-autodiff's closed form takes four (one of them a broadcast).

use burn_cubecl::CubeRuntime;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl::features::Plane;
use cubecl::prelude::*;

use super::address_type;

/// Rows handled by one cube (one plane each).
const ROWS_PER_CUBE: u32 = 8;

/// The row of a [rows, cols] tensor (cols its last dimension) that this unit's plane owns when
/// one plane takes each row, and how the plane's lanes stride it. The row may lie past the last
/// one; the kernel then ends the whole plane before any plane operation.
#[derive(CubeType, Clone, Copy)]
pub(super) struct PlaneRow {
    pub row: usize,
    pub rows: usize,
    /// Index of the row's first element.
    pub base: usize,
    pub cols: usize,
    pub lane: usize,
    /// Lanes in the plane: lane `l` takes elements l, l + step, …
    pub step: usize,
    pub per_lane: usize,
}

#[cube]
pub(super) fn plane_row<E: CubePrimitive>(t: &Tensor<E>) -> PlaneRow {
    let cols = t.shape(t.rank() - 1);
    let row = CUBE_POS as usize * CUBE_DIM_Y as usize + UNIT_POS_Y as usize;
    let step = CUBE_DIM_X as usize;
    PlaneRow {
        row,
        rows: t.len() / cols,
        base: row * cols,
        cols,
        lane: UNIT_POS_X as usize,
        step,
        per_lane: cols.div_ceil(step),
    }
}

#[cube(launch, address_type = "dynamic")]
fn softmax_rows_kernel<E: Float>(input: &Tensor<E>, output: &mut Tensor<E>, #[define(E)] _dtype: StorageType) {
    let PlaneRow { row, rows, base, cols, lane, step, per_lane } = plane_row(input);
    if row >= rows {
        terminate!();
    }

    let mut max = f32::min_value();
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            max = f32::max(max, f32::cast_from(input[base + i]));
        }
    }
    let max = plane_max(max);

    let mut sum = f32::new(0.0);
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            sum += f32::exp(f32::cast_from(input[base + i]) - max);
        }
    }
    let sum = plane_sum(sum);

    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            output[base + i] = E::cast_from(f32::exp(f32::cast_from(input[base + i]) - max) / sum);
        }
    }
}

#[cube(launch, address_type = "dynamic")]
fn softmax_rows_backward_kernel<E: Float>(
    output: &Tensor<E>,
    grad: &Tensor<E>,
    input_grad: &mut Tensor<E>,
    #[define(E)] _dtype: StorageType,
) {
    let PlaneRow { row, rows, base, cols, lane, step, per_lane } = plane_row(output);
    if row >= rows {
        terminate!();
    }

    let mut dot = f32::new(0.0);
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            dot += f32::cast_from(grad[base + i]) * f32::cast_from(output[base + i]);
        }
    }
    let dot = plane_sum(dot);

    for j in 0..per_lane {
        let i = lane + j * step;
        if i < cols {
            let y = f32::cast_from(output[base + i]);
            input_grad[base + i] = E::cast_from(y * (f32::cast_from(grad[base + i]) - dot));
        }
    }
}

/// The kernels need plane (warp) operations of 32 lanes, which every CUDA device has; a
/// runtime without them is refused with the reason rather than computed wrongly.
pub(super) fn check_support<R: CubeRuntime>(tensor: &CubeTensor<R>) {
    let properties = tensor.client.properties();
    assert!(
        properties.features.plane.contains(Plane::Ops) && properties.hardware.plane_size_max >= 32,
        "the fused kernels (HYWORLD_SOFTMAX=fused, HYWORLD_CE=fused) need plane operations of 32 lanes, which this device lacks; unset them"
    );
}

/// One plane per row of `reference` (its last dimension): the cube shape and count.
pub(super) fn row_launch<R: CubeRuntime>(reference: &CubeTensor<R>) -> (CubeCount, CubeDim) {
    let cols = reference.meta.shape()[reference.meta.num_dims() - 1];
    let rows = reference.meta.num_elements() / cols;
    let plane = reference.client.properties().hardware.plane_size_max.min(32);
    let cubes = rows.div_ceil(ROWS_PER_CUBE as usize) as u32;
    (CubeCount::Static(cubes, 1, 1), CubeDim::new_2d(plane, ROWS_PER_CUBE))
}

/// Softmax of `tensor` along its last dimension (made contiguous first).
pub fn forward<R: CubeRuntime>(tensor: CubeTensor<R>) -> CubeTensor<R> {
    check_support(&tensor);
    let tensor = into_contiguous(tensor);
    let output =
        empty_device_dtype(tensor.client.clone(), tensor.device.clone(), tensor.meta.shape().clone(), tensor.dtype);
    let (count, dim) = row_launch(&tensor);
    let dtype = tensor.dtype;
    softmax_rows_kernel::launch(
        &output.client,
        count,
        dim,
        address_type(&[&tensor, &output]),
        tensor.into_tensor_arg(),
        output.clone().into_tensor_arg(),
        dtype.into(),
    );
    output
}

/// The input gradient of [`forward`], `y ⊙ (g − Σ g ⊙ y)` row by row, from its output
/// `y` and the output gradient `g` (same shape and dtype; made contiguous first).
pub fn backward<R: CubeRuntime>(output: CubeTensor<R>, grad: CubeTensor<R>) -> CubeTensor<R> {
    check_support(&output);
    let output = into_contiguous(output);
    let grad = into_contiguous(grad);
    let input_grad =
        empty_device_dtype(output.client.clone(), output.device.clone(), output.meta.shape().clone(), output.dtype);
    let (count, dim) = row_launch(&output);
    let dtype = output.dtype;
    softmax_rows_backward_kernel::launch(
        &input_grad.client,
        count,
        dim,
        address_type(&[&output, &grad, &input_grad]),
        output.into_tensor_arg(),
        grad.into_tensor_arg(),
        input_grad.clone().into_tensor_arg(),
        dtype.into(),
    );
    input_grad
}
