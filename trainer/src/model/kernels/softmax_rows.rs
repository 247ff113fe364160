//! Softmax over the last dimension in one cube kernel. burn's default composes it from
//! max/sub/exp/sum/div, five passes whose two broadcast ones (sub, div: the row statistic
//! against every element) ran at a third of the copy bandwidth on an H100; here one plane
//! (warp) owns a row, reduces its max and sum with plane operations in f32, and
//! writes the normalised exponentials: the row is read three times (from L1/L2 after the first)
//! and written once. The backward (`y ⊙ (g − Σ g ⊙ y)`) is one kernel of the same shape,
//! where burn-autodiff's closed form takes four (one of them a broadcast).
//!
//! Where the device has no plane operations (cubecl-wgpu gives none to a CPU adapter such as
//! Mesa's lavapipe, which the tests run on), a row's 32 units reduce through shared memory
//! instead, in a fixed tree order; everything else is the same code.

use burn_cubecl::CubeRuntime;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::features::Plane;
use cubecl::prelude::*;

use super::{address_type, empty_contiguous};

/// Rows handled by one cube (one plane each).
const ROWS_PER_CUBE: u32 = 8;
/// Lanes of a row: a CUDA plane, and the units that share a row without plane operations (a
/// power of two, for the shared-memory tree).
const SHARED_LANES: u32 = 32;

/// The row of a [rows, cols] tensor (cols its last dimension) that this unit's plane owns when
/// one plane takes each row, and how the plane's lanes stride it. The row may lie past the last
/// one; the kernel then ends the whole plane before any plane operation, or, where rows reduce
/// through shared memory (whose barriers every unit must reach), reads and writes nothing of it
/// (`live` is 0).
#[derive(CubeType, Clone, Copy)]
pub(super) struct PlaneRow {
    pub row: usize,
    pub rows: usize,
    /// Index of the row's first element.
    pub base: usize,
    pub cols: usize,
    /// The columns this plane takes: `cols`, or 0 past the last row.
    pub live: usize,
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
    let rows = t.len() / cols;
    PlaneRow {
        row,
        rows,
        base: row * cols,
        cols,
        live: if row < rows { cols } else { 0usize.runtime() },
        lane: UNIT_POS_X as usize,
        step,
        per_lane: cols.div_ceil(step),
    }
}

/// Ends this unit's plane when its row lies past the last one, where planes reduce with plane
/// operations; with shared-memory reductions every unit stays (its row's `live` is 0).
#[cube]
pub(super) fn end_past_rows(row: usize, rows: usize, #[comptime] planes: bool) {
    if comptime!(planes) {
        if row >= rows {
            terminate!();
        }
    }
}

/// f32s of shared memory [`row_max`] and [`row_sum`] take: one per unit without plane operations.
pub(super) const fn scratch_len(planes: bool) -> usize {
    if planes { 1 } else { (ROWS_PER_CUBE * SHARED_LANES) as usize }
}

/// The max of `x` over the plane's lanes (every unit of the cube must call it).
#[cube]
pub(super) fn row_max(x: f32, scratch: &mut SharedMemory<f32>, #[comptime] planes: bool) -> f32 {
    if comptime!(planes) { plane_max(x) } else { lanes_reduce(x, scratch, true) }
}

/// The sum of `x` over the plane's lanes (every unit of the cube must call it).
#[cube]
pub(super) fn row_sum(x: f32, scratch: &mut SharedMemory<f32>, #[comptime] planes: bool) -> f32 {
    if comptime!(planes) { plane_sum(x) } else { lanes_reduce(x, scratch, false) }
}

/// A row's lanes (UNIT_POS_X of one UNIT_POS_Y) reduced through shared memory: each writes its
/// own, then half of them fold in the other half's until one is left; every lane gets it.
#[cube]
fn lanes_reduce(x: f32, scratch: &mut SharedMemory<f32>, #[comptime] max: bool) -> f32 {
    let lane = UNIT_POS_X as usize;
    let base = UNIT_POS_Y as usize * CUBE_DIM_X as usize;
    scratch[base + lane] = x;
    sync_cube();
    let mut width = CUBE_DIM_X as usize;
    while width > 1 {
        width /= 2;
        if lane < width {
            let mine = scratch[base + lane];
            let other = scratch[base + lane + width];
            scratch[base + lane] = if comptime!(max) { f32::max(mine, other) } else { mine + other };
        }
        sync_cube();
    }
    let out = scratch[base];
    sync_cube();
    out
}

#[cube(launch, address_type = "dynamic")]
fn softmax_rows_kernel<E: Float>(
    input: &Tensor<E>,
    output: &mut Tensor<E>,
    #[comptime] planes: bool,
    #[define(E)] _dtype: StorageType,
) {
    let PlaneRow { row, rows, base, live, lane, step, per_lane, .. } = plane_row(input);
    end_past_rows(row, rows, planes);
    let mut scratch = SharedMemory::<f32>::new(comptime!(scratch_len(planes)));

    let mut max = f32::min_value();
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            max = f32::max(max, f32::cast_from(input[base + i]));
        }
    }
    let max = row_max(max, &mut scratch, planes);

    let mut sum = f32::new(0.0);
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            sum += f32::exp(f32::cast_from(input[base + i]) - max);
        }
    }
    let sum = row_sum(sum, &mut scratch, planes);

    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            output[base + i] = E::cast_from(f32::exp(f32::cast_from(input[base + i]) - max) / sum);
        }
    }
}

#[cube(launch, address_type = "dynamic")]
fn softmax_rows_backward_kernel<E: Float>(
    output: &Tensor<E>,
    grad: &Tensor<E>,
    input_grad: &mut Tensor<E>,
    #[comptime] planes: bool,
    #[define(E)] _dtype: StorageType,
) {
    let PlaneRow { row, rows, base, live, lane, step, per_lane, .. } = plane_row(output);
    end_past_rows(row, rows, planes);
    let mut scratch = SharedMemory::<f32>::new(comptime!(scratch_len(planes)));

    let mut dot = f32::new(0.0);
    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            dot += f32::cast_from(grad[base + i]) * f32::cast_from(output[base + i]);
        }
    }
    let dot = row_sum(dot, &mut scratch, planes);

    for j in 0..per_lane {
        let i = lane + j * step;
        if i < live {
            let y = f32::cast_from(output[base + i]);
            input_grad[base + i] = E::cast_from(y * (f32::cast_from(grad[base + i]) - dot));
        }
    }
}

/// Whether a row's 32 lanes reduce with plane operations (every CUDA device) or, where the
/// device has none of 32 lanes, through shared memory.
pub(super) fn planes<R: CubeRuntime>(tensor: &CubeTensor<R>) -> bool {
    let properties = tensor.client.properties();
    properties.features.plane.contains(Plane::Ops) && properties.hardware.plane_size_max >= SHARED_LANES
}

/// One plane per row of `reference` (its last dimension): the cube shape and count.
pub(super) fn row_launch<R: CubeRuntime>(reference: &CubeTensor<R>) -> (CubeCount, CubeDim) {
    let cols = reference.meta.shape()[reference.meta.num_dims() - 1];
    let rows = reference.meta.num_elements() / cols;
    let plane =
        if planes(reference) { reference.client.properties().hardware.plane_size_max.min(32) } else { SHARED_LANES };
    let cubes = rows.div_ceil(ROWS_PER_CUBE as usize) as u32;
    (CubeCount::Static(cubes, 1, 1), CubeDim::new_2d(plane, ROWS_PER_CUBE))
}

/// Softmax of `tensor` along its last dimension (made contiguous first).
pub fn forward<R: CubeRuntime>(tensor: CubeTensor<R>) -> CubeTensor<R> {
    let tensor = into_contiguous(tensor);
    let planes = planes(&tensor);
    let output = empty_contiguous(&tensor, tensor.meta.shape().clone(), tensor.dtype);
    let (count, dim) = row_launch(&tensor);
    let dtype = tensor.dtype;
    softmax_rows_kernel::launch(
        &output.client,
        count,
        dim,
        address_type(&[&tensor, &output]),
        tensor.into_tensor_arg(),
        output.clone().into_tensor_arg(),
        planes,
        dtype.into(),
    );
    output
}

/// The input gradient of [`forward`], `y ⊙ (g − Σ g ⊙ y)` row by row, from its output
/// `y` and the output gradient `g` (same shape and dtype; made contiguous first).
pub fn backward<R: CubeRuntime>(output: CubeTensor<R>, grad: CubeTensor<R>) -> CubeTensor<R> {
    let output = into_contiguous(output);
    let planes = planes(&output);
    let grad = into_contiguous(grad);
    let input_grad = empty_contiguous(&output, output.meta.shape().clone(), output.dtype);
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
        planes,
        dtype.into(),
    );
    input_grad
}
