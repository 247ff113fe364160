//! The decoder's elementwise work as one cube kernel per pass: RMSNorm, SwiGLU's
//! silu(gate) ⊙ up and the rotate-half RoPE, forward and backward. burn composes RMSNorm from
//! six ops (square, mean, add, sqrt, div, mul; two of them broadcasts) and keeps several of
//! their outputs for the backward, SwiGLU from five, RoPE from a slice, a neg, a cat and three
//! broadcast products: round 17 counted ~1 300 launches and ~60 ms of such ops per bench step
//! on an H100. Here each pass reads its inputs once and writes its outputs once, in f32
//! registers between.
//!
//! Nothing here needs plane (warp) operations: a row's sum goes through shared memory in a
//! fixed tree order, so the kernels run on any cube runtime (cuda, and wgpu on Mesa's lavapipe
//! in the tests), deterministically.

use burn::tensor::{DType, Shape};
use burn_cubecl::CubeRuntime;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::prelude::*;

use super::{address_type, empty_contiguous};

/// Units of the cube that owns one row of a norm (a power of two: the tree sum halves it).
pub(super) const ROW_UNITS: usize = 128;
/// Units of a cube of the elementwise kernels.
pub(super) const ELEMENT_UNITS: u32 = 256;
/// Most cubes along one axis of a launch (wgpu's limit; CUDA's y and z too).
const MAX_CUBES: usize = 65_535;
/// Rows one cube of the weight gradient sums, per column.
const WEIGHT_GRAD_ROWS: usize = 64;

/// The sum of every unit's `x` over the cube, through `shared` (ROW_UNITS f32): each unit
/// writes its own, then half of them add the other half's until one is left (a fixed order). Every unit of the cube
/// must call it; every one gets the same sum.
#[cube]
pub(super) fn cube_sum(x: f32, shared: &mut SharedMemory<f32>) -> f32 {
    let unit = UNIT_POS as usize;
    shared[unit] = x;
    sync_cube();
    let mut width = comptime!(ROW_UNITS).runtime();
    while width > 1 {
        width /= 2;
        if unit < width {
            shared[unit] += shared[unit + width];
        }
        sync_cube();
    }
    shared[0]
}

/// The row of a [rows, cols] tensor (cols its last dimension) this unit's cube owns, one cube
/// per row, and how its units stride it: unit u takes elements u, u + ROW_UNITS, …
#[derive(CubeType, Clone, Copy)]
struct NormRow {
    row: usize,
    rows: usize,
    /// Index of the row's first element.
    base: usize,
    cols: usize,
    unit: usize,
    per_unit: usize,
}

#[cube]
fn norm_row<E: CubePrimitive>(x: &Tensor<E>) -> NormRow {
    let cols = x.shape(x.rank() - 1);
    let row = CUBE_POS;
    NormRow {
        row,
        rows: x.len() / cols,
        base: row * cols,
        cols,
        unit: UNIT_POS as usize,
        per_unit: cols.div_ceil(comptime!(ROW_UNITS)),
    }
}

/// y = x · r · w with r = 1 / √(mean(x²) + eps), over the last dimension; `rstd` keeps each
/// row's r (f32) for the backward. One cube per row.
#[cube(launch, address_type = "dynamic")]
fn rms_norm_kernel<E: Float, W: Float>(
    x: &Tensor<E>,
    weight: &Tensor<W>,
    y: &mut Tensor<E>,
    rstd: &mut Tensor<f32>,
    eps: f32,
    #[define(E, W)] _dtypes: [StorageType; 2],
) {
    let NormRow { row, rows, base, cols, unit, per_unit } = norm_row(x);
    if row >= rows {
        terminate!();
    }
    let mut shared = SharedMemory::<f32>::new(comptime!(ROW_UNITS));

    let mut squares = f32::new(0.0);
    for j in 0..per_unit {
        let i = unit + j * comptime!(ROW_UNITS);
        if i < cols {
            let v = f32::cast_from(x[base + i]);
            squares += v * v;
        }
    }
    let total = cube_sum(squares, &mut shared);
    let r = f32::new(1.0) / f32::sqrt(total / f32::cast_from(cols) + eps);
    if unit == 0 {
        rstd[row] = r;
    }
    for j in 0..per_unit {
        let i = unit + j * comptime!(ROW_UNITS);
        if i < cols {
            y[base + i] = E::cast_from(f32::cast_from(x[base + i]) * r * f32::cast_from(weight[i]));
        }
    }
}

/// ∂/∂x of the norm: r (g ⊙ w) − x · r³ · Σ(g ⊙ w ⊙ x) / cols, row by row.
#[cube(launch, address_type = "dynamic")]
fn rms_norm_backward_kernel<E: Float, W: Float>(
    x: &Tensor<E>,
    weight: &Tensor<W>,
    rstd: &Tensor<f32>,
    grad: &Tensor<E>,
    dx: &mut Tensor<E>,
    #[define(E, W)] _dtypes: [StorageType; 2],
) {
    let NormRow { row, rows, base, cols, unit, per_unit } = norm_row(x);
    if row >= rows {
        terminate!();
    }
    let mut shared = SharedMemory::<f32>::new(comptime!(ROW_UNITS));

    let mut dot = f32::new(0.0);
    for j in 0..per_unit {
        let i = unit + j * comptime!(ROW_UNITS);
        if i < cols {
            dot += f32::cast_from(grad[base + i]) * f32::cast_from(weight[i]) * f32::cast_from(x[base + i]);
        }
    }
    let dot = cube_sum(dot, &mut shared);
    let r = rstd[row];
    let c = r * r * r * dot / f32::cast_from(cols);
    for j in 0..per_unit {
        let i = unit + j * comptime!(ROW_UNITS);
        if i < cols {
            let gw = f32::cast_from(grad[base + i]) * f32::cast_from(weight[i]);
            dx[base + i] = E::cast_from(r * gw - c * f32::cast_from(x[base + i]));
        }
    }
}

/// ∂/∂w of the norm in parts: `partial[chunk, col]` = Σ g · x · r over the chunk's
/// WEIGHT_GRAD_ROWS rows (f32); the host sums the chunks. One unit per column and chunk.
#[cube(launch, address_type = "dynamic")]
fn rms_norm_weight_grad_kernel<E: Float>(
    x: &Tensor<E>,
    rstd: &Tensor<f32>,
    grad: &Tensor<E>,
    partial: &mut Tensor<f32>,
    #[define(E)] _dtype: StorageType,
) {
    let cols = x.shape(x.rank() - 1);
    let rows = x.len() / cols;
    let col = CUBE_POS_X as usize * CUBE_DIM_X as usize + UNIT_POS_X as usize;
    let chunk = CUBE_POS_Y as usize;
    if col >= cols {
        terminate!();
    }
    let mut sum = f32::new(0.0);
    for r in 0..comptime!(WEIGHT_GRAD_ROWS) {
        let row = chunk * comptime!(WEIGHT_GRAD_ROWS) + r;
        if row < rows {
            let i = row * cols + col;
            sum += f32::cast_from(grad[i]) * f32::cast_from(x[i]) * rstd[row];
        }
    }
    partial[chunk * cols + col] = sum;
}

/// The elements of an `n`-element launch this unit takes: i = first + j · stride, j < count.
#[derive(CubeType, Clone, Copy)]
pub(super) struct Elements {
    pub first: usize,
    pub stride: usize,
    pub count: usize,
}

#[cube]
pub(super) fn elements(n: usize) -> Elements {
    let stride = CUBE_COUNT * CUBE_DIM as usize;
    Elements { first: ABSOLUTE_POS, stride, count: n.div_ceil(stride) }
}

/// silu(gate) ⊙ up = gate · σ(gate) · up.
#[cube(launch, address_type = "dynamic")]
fn swiglu_kernel<E: Float>(gate: &Tensor<E>, up: &Tensor<E>, out: &mut Tensor<E>, #[define(E)] _dtype: StorageType) {
    let n = out.len();
    let Elements { first, stride, count } = elements(n);
    for j in 0..count {
        let i = first + j * stride;
        if i < n {
            let a = f32::cast_from(gate[i]);
            let sigma = f32::new(1.0) / (f32::new(1.0) + f32::exp(f32::new(0.0) - a));
            out[i] = E::cast_from(a * sigma * f32::cast_from(up[i]));
        }
    }
}

/// ∂/∂gate = g · up · σ(gate) · (1 + gate · (1 − σ(gate))), ∂/∂up = g · silu(gate).
#[cube(launch, address_type = "dynamic")]
fn swiglu_backward_kernel<E: Float>(
    gate: &Tensor<E>,
    up: &Tensor<E>,
    grad: &Tensor<E>,
    d_gate: &mut Tensor<E>,
    d_up: &mut Tensor<E>,
    #[define(E)] _dtype: StorageType,
) {
    let n = grad.len();
    let Elements { first, stride, count } = elements(n);
    for j in 0..count {
        let i = first + j * stride;
        if i < n {
            let a = f32::cast_from(gate[i]);
            let g = f32::cast_from(grad[i]);
            let sigma = f32::new(1.0) / (f32::new(1.0) + f32::exp(f32::new(0.0) - a));
            d_gate[i] = E::cast_from(g * f32::cast_from(up[i]) * sigma * (f32::new(1.0) + a * (f32::new(1.0) - sigma)));
            d_up[i] = E::cast_from(g * a * sigma);
        }
    }
}

/// Rotate-half RoPE of x [b, h, s, d] (any strides) into a contiguous out:
/// out_i = x_i cos_i + sign · rot_i sin_i, rot = [−x_{d/2..}, x_{..d/2}], with cos and sin
/// [s, d] contiguous. sign = 1 is the forward; sign = −1 is its backward (the inverse
/// rotation, since the tables repeat over the two halves). A unit takes `pairs` neighbouring
/// columns i of the first half and their partners i + d/2: both read x_i and x_{i+d/2}, and the
/// row's position comes from one division per unit instead of four per element (round 23: one
/// unit an element ran at 430 GB/s).
#[cube(launch, address_type = "dynamic")]
fn rotate_half_kernel<E: Float, T: Float>(
    x: &Tensor<E>,
    cos: &Tensor<T>,
    sin: &Tensor<T>,
    out: &mut Tensor<E>,
    sign: f32,
    #[comptime] pairs: usize,
    #[define(E, T)] _dtypes: [StorageType; 2],
) {
    let d = out.shape(3);
    let s = out.shape(2);
    let h = out.shape(1);
    let half = d / 2;
    let groups = half / pairs;
    let n = out.len() / d * groups;
    let Elements { first, stride, count } = elements(n);
    for j in 0..count {
        let u = first + j * stride;
        if u < n {
            let p0 = (u % groups) * pairs;
            let row = u / groups;
            let si = row % s;
            let hi = (row / s) % h;
            let bi = row / (s * h);
            let x_row = bi * x.stride(0) + hi * x.stride(1) + si * x.stride(2);
            let out_row = row * d;
            let table = si * d;
            #[unroll]
            for k in 0..pairs {
                let lo = p0 + k;
                let hi_col = lo + half;
                let a = f32::cast_from(x[x_row + lo * x.stride(3)]);
                let b = f32::cast_from(x[x_row + hi_col * x.stride(3)]);
                out[out_row + lo] = E::cast_from(
                    a * f32::cast_from(cos[table + lo]) + sign * f32::new(-1.0) * b * f32::cast_from(sin[table + lo]),
                );
                out[out_row + hi_col] = E::cast_from(
                    b * f32::cast_from(cos[table + hi_col])
                        + sign * f32::new(1.0) * a * f32::cast_from(sin[table + hi_col]),
                );
            }
        }
    }
}

/// The token embedding's weight gradient [vocab, d] (dense) from the output gradient [n, d]
/// (dense): one unit per element, each row summing the gradients of its tokens in f32, in the
/// order `perm` lists them. `perm` [n] holds the token positions sorted by id (stable),
/// `starts` [segments + 1] where each id's run begins in it, and `segment` [vocab] 1 + the run
/// of each row (0: no token has that id). burn's select_assign took one unit per column over
/// every token (1 024 units at bench: 6.7 ms, round 23).
#[cube(launch, address_type = "dynamic")]
fn embedding_backward_kernel<E: Float, I: Numeric>(
    grad: &Tensor<E>,
    perm: &Tensor<I>,
    starts: &Tensor<I>,
    segment: &Tensor<I>,
    out: &mut Tensor<E>,
    #[define(E, I)] _dtypes: [StorageType; 2],
) {
    let n = out.len();
    let d = out.shape(1);
    let Elements { first, stride, count } = elements(n);
    for j in 0..count {
        let i = first + j * stride;
        if i < n {
            let c = i % d;
            let run = usize::cast_from(segment[i / d]);
            let mut sum = f32::new(0.0);
            if run > 0 {
                let begin = usize::cast_from(starts[run - 1]);
                let end = usize::cast_from(starts[run]);
                for k in begin..end {
                    sum += f32::cast_from(grad[usize::cast_from(perm[k]) * d + c]);
                }
            }
            out[i] = E::cast_from(sum);
        }
    }
}

/// One cube per row of a [.., cols] tensor, laid over two axes when rows pass MAX_CUBES.
fn per_row(rows: usize) -> CubeCount {
    let x = rows.clamp(1, MAX_CUBES);
    CubeCount::Static(x as u32, rows.div_ceil(x).max(1) as u32, 1)
}

/// Enough cubes of ELEMENT_UNITS for `n` elements, at most MAX_CUBES (units then loop).
pub(super) fn per_element(n: usize) -> CubeCount {
    CubeCount::new_1d(n.div_ceil(ELEMENT_UNITS as usize).clamp(1, MAX_CUBES) as u32)
}

/// RMSNorm of x over its last dimension with weight [cols]: (y, rstd [rows] f32).
pub fn rms_norm<R: CubeRuntime>(x: CubeTensor<R>, weight: CubeTensor<R>, eps: f32) -> (CubeTensor<R>, CubeTensor<R>) {
    let x = into_contiguous(x);
    let weight = into_contiguous(weight);
    let shape = x.meta.shape().clone();
    let rows = x.meta.num_elements() / shape[shape.num_dims() - 1];
    let y = empty_contiguous(&x, shape, x.dtype);
    let rstd = empty_contiguous(&x, Shape::new([rows]), DType::F32);
    let dtypes = [x.dtype.into(), weight.dtype.into()];
    rms_norm_kernel::launch(
        &x.client,
        per_row(rows),
        CubeDim::new_1d(ROW_UNITS as u32),
        address_type(&[&x, &weight, &y, &rstd]),
        x.clone().into_tensor_arg(),
        weight.into_tensor_arg(),
        y.clone().into_tensor_arg(),
        rstd.clone().into_tensor_arg(),
        eps,
        dtypes,
    );
    (y, rstd)
}

/// The norm's gradients from its saved x, weight and rstd and the output gradient (in x's
/// dtype): (dx, the weight gradient's chunk sums [chunks, cols] f32 for the caller to add up).
pub fn rms_norm_backward<R: CubeRuntime>(
    x: CubeTensor<R>,
    weight: CubeTensor<R>,
    rstd: CubeTensor<R>,
    grad: CubeTensor<R>,
) -> (CubeTensor<R>, CubeTensor<R>) {
    // The autodiff node keeps its inputs as they came (any layout); the kernels read them dense.
    let [x, weight, rstd, grad] = [x, weight, rstd, grad].map(into_contiguous);
    let shape = x.meta.shape().clone();
    let cols = shape[shape.num_dims() - 1];
    let rows = x.meta.num_elements() / cols;
    let dx = empty_contiguous(&x, shape, x.dtype);
    rms_norm_backward_kernel::launch(
        &x.client,
        per_row(rows),
        CubeDim::new_1d(ROW_UNITS as u32),
        address_type(&[&x, &weight, &rstd, &grad, &dx]),
        x.clone().into_tensor_arg(),
        weight.clone().into_tensor_arg(),
        rstd.clone().into_tensor_arg(),
        grad.clone().into_tensor_arg(),
        dx.clone().into_tensor_arg(),
        [x.dtype.into(), weight.dtype.into()],
    );
    let chunks = rows.div_ceil(WEIGHT_GRAD_ROWS).max(1);
    let partial = empty_contiguous(&x, Shape::new([chunks, cols]), DType::F32);
    rms_norm_weight_grad_kernel::launch(
        &x.client,
        CubeCount::Static(cols.div_ceil(ELEMENT_UNITS as usize) as u32, chunks as u32, 1),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&x, &rstd, &grad, &partial]),
        x.clone().into_tensor_arg(),
        rstd.into_tensor_arg(),
        grad.into_tensor_arg(),
        partial.clone().into_tensor_arg(),
        x.dtype.into(),
    );
    (dx, partial)
}

/// silu(gate) ⊙ up (same shape and dtype).
pub fn swiglu<R: CubeRuntime>(gate: CubeTensor<R>, up: CubeTensor<R>) -> CubeTensor<R> {
    let gate = into_contiguous(gate);
    let up = into_contiguous(up);
    let out = empty_contiguous(&gate, gate.meta.shape().clone(), gate.dtype);
    let n = out.meta.num_elements();
    let dtype = gate.dtype;
    swiglu_kernel::launch(
        &out.client,
        per_element(n),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&gate, &up, &out]),
        gate.into_tensor_arg(),
        up.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        dtype.into(),
    );
    out
}

/// (∂/∂gate, ∂/∂up) of [`swiglu`] from its inputs and the output gradient (their dtype).
pub fn swiglu_backward<R: CubeRuntime>(
    gate: CubeTensor<R>,
    up: CubeTensor<R>,
    grad: CubeTensor<R>,
) -> (CubeTensor<R>, CubeTensor<R>) {
    // The autodiff node keeps its inputs as they came (any layout); the kernel reads them dense.
    let [gate, up, grad] = [gate, up, grad].map(into_contiguous);
    let shape = gate.meta.shape().clone();
    let d_gate = empty_contiguous(&gate, shape.clone(), gate.dtype);
    let d_up = empty_contiguous(&gate, shape, gate.dtype);
    let n = grad.meta.num_elements();
    let dtype = gate.dtype;
    swiglu_backward_kernel::launch(
        &d_gate.client,
        per_element(n),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&gate, &up, &grad, &d_gate, &d_up]),
        gate.into_tensor_arg(),
        up.into_tensor_arg(),
        grad.into_tensor_arg(),
        d_gate.clone().into_tensor_arg(),
        d_up.clone().into_tensor_arg(),
        dtype.into(),
    );
    (d_gate, d_up)
}

/// Rotate-half RoPE of x [b, h, s, d] (read through its strides) with tables [.., s, d]
/// (made contiguous): the forward at sign 1, its backward (of an output gradient) at −1.
pub fn rotate_half<R: CubeRuntime>(
    x: CubeTensor<R>,
    cos: CubeTensor<R>,
    sin: CubeTensor<R>,
    sign: f32,
) -> CubeTensor<R> {
    let cos = into_contiguous(cos);
    let sin = into_contiguous(sin);
    let out = empty_contiguous(&x, x.meta.shape().clone(), x.dtype);
    let half = x.meta.shape()[3] / 2;
    let pairs = [4, 2, 1].into_iter().find(|p| half.is_multiple_of(*p)).unwrap_or(1);
    let units = out.meta.num_elements() / 2 / pairs;
    let dtypes = [x.dtype.into(), cos.dtype.into()];
    rotate_half_kernel::launch(
        &out.client,
        per_element(units),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&x, &cos, &sin, &out]),
        x.into_tensor_arg(),
        cos.into_tensor_arg(),
        sin.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        sign,
        pairs,
        dtypes,
    );
    out
}

/// The token embedding's weight gradient [vocab, d] from the output gradient [.., d] and the
/// host-sorted tokens ([`embedding_backward_kernel`]'s perm, starts and segment).
pub fn embedding_backward<R: CubeRuntime>(
    grad: CubeTensor<R>,
    perm: CubeTensor<R>,
    starts: CubeTensor<R>,
    segment: CubeTensor<R>,
    vocab: usize,
) -> CubeTensor<R> {
    let grad = into_contiguous(grad);
    let d = *grad.meta.shape().last().expect("a gradient of rank >= 1");
    let out = empty_contiguous(&grad, Shape::new([vocab, d]), grad.dtype);
    let dtypes = [grad.dtype.into(), perm.dtype.into()];
    embedding_backward_kernel::launch(
        &out.client,
        per_element(vocab * d),
        CubeDim::new_1d(ELEMENT_UNITS),
        address_type(&[&grad, &perm, &starts, &segment, &out]),
        grad.into_tensor_arg(),
        perm.into_tensor_arg(),
        starts.into_tensor_arg(),
        segment.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        dtypes,
    );
    out
}
