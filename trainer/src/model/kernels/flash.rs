//! Flash attention (FlashAttention-2) as cube kernels: the forward, and the backward as two
//! kernels, for q [b, h, sq, d] over k, v [b, kv, sk, d] (GQA: query head i reads key/value
//! head i / (h / kv), nothing copied) with the model's bool mask [b or 1, sq, sk]
//! (true = blocked). Nothing of size sq × sk per head ever reaches global memory.
//!
//! - **Forward.** One cube per (query tile, head, batch row): the q tile stays in shared memory
//!   while the key/value tiles stream through; S = scale · q·kᵀ (f32), an online softmax per
//!   row (running max m and sum l, in f32 registers of the units that own the row), P cast to
//!   the input dtype, O += P·v in an f32 shared-memory accumulator rescaled by e^(m_old−m_new).
//!   At the end O / l is written in the input dtype and lse = m + ln l (f32) per row.
//! - **Backward.** D = rowsum(dO ⊙ O) first (one unit per row). The dQ kernel (one cube per
//!   query tile, like the forward) recomputes S and P = e^(S − lse) tile by tile, dP = dO·vᵀ,
//!   dS = P ⊙ (dP − D) and accumulates dQ = scale · dS·k. The dK/dV kernel (one cube per key
//!   tile and key/value head) loops over the query heads of its group and their query tiles:
//!   dV += Pᵀ·dO, dK += scale · dSᵀ·q. Two kernels instead of FA2's atomic dQ: deterministic,
//!   at the price of S and dP computed twice.
//! - **Masks.** A first small kernel sorts every (query tile, key tile) block of the mask into
//!   open / mixed / blocked (`flash_plan::TILE_*`): blocked blocks are skipped (the upper half
//!   of a causal mask), open ones read no mask, mixed ones read it element by element. So any
//!   bool mask works, causal, key padding and the action expert's block alike, at the cost of
//!   reading the mask once per call.
//! - **Products.** With `plan.cmma` each plane multiplies 16×16×16 fragments on the matrix
//!   units (bf16/f16 in, f32 accumulation), staging through shared memory for the row-wise
//!   softmax; otherwise the units multiply out of shared memory themselves (any float dtype,
//!   f32 accumulation), each unit a strip of 4 rows.
//! - **Row reductions.** The softmax's row max and row sum over a row's 4 units are plane
//!   shuffles; where the device has no plane operations (cubecl-wgpu gives none to a CPU adapter,
//!   such as Mesa's lavapipe, which the `wgpu` feature's tests run on) they go through shared
//!   memory in the same order, so the two forms give the same bits.
//!
//! - **CUDA C.** On cuda, `HYWORLD_FLASH_NVRTC` hands the matrix-unit plan's forward and/or
//!   backward to `flash.cu` (through `flash_nvrtc.rs`), which writes the same o, lse, dq, dk, dv
//!   with a warp's rows kept in registers; whatever it cannot take runs here.
//!
//! `FlashAttention` is the one autodiff node: inputs q, k, v; output o; saved q, k, v, o, lse,
//! the mask and its tile classes.

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::tensor::ops::FloatTensor;
use burn::tensor::{DType, Shape};
use burn_cubecl::tensor::CubeTensor;
use burn_cubecl::{BoolElement, CubeBackend, CubeRuntime, FloatElement, IntElement};
use cubecl::features::MmaConfig;
use cubecl::ir::{ElemType, FloatKind};
use cubecl::prelude::*;

use super::flash_plan::{FlashPlan, TILE_BLOCKED, TILE_MIXED, UNITS_PER_ROW};
use super::{address_type, cast_to, empty_contiguous};

/// Units of the tile-class kernel (one cube per tile; the kernel spells it out as 128).
const CLASS_UNITS: u32 = 128;
/// Rows of the D = rowsum(dO ⊙ O) kernel per cube (one unit each).
const DELTA_UNITS: u32 = 128;
/// Scores of blocked keys are written as −1e30 and read back as blocked below −1e29 (finite:
/// WGSL has no infinity literal); the running max starts at −1e30.

/// Which products the kernels use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Matrix units where the dtype and device allow, else the plain kernels.
    Auto,
    /// The units' own loops (any float dtype).
    Plain,
    /// Matrix units only (an error where they cannot run).
    Cmma,
}

// ---------------------------------------------------------------------------------------------
// Tile products out of shared memory (all f32 accumulation). Units are `UNIT_POS`, `threads` of
// them; the cmma forms give each plane of 32 units whole 16×16 fragments.
// ---------------------------------------------------------------------------------------------

/// out[r][c] = Σ_k a[r][k] · b[c][k] (a·bᵀ), for `rows` × `cols` over `depth`; overwrites.
#[cube]
#[allow(clippy::too_many_arguments)]
fn product_nt<E: Float>(
    a: &SharedMemory<E>,
    b: &SharedMemory<E>,
    out: &mut SharedMemory<f32>,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[comptime] depth: usize,
    #[comptime] lda: usize,
    #[comptime] ldb: usize,
    #[comptime] ldo: usize,
    #[comptime] threads: usize,
    #[comptime] use_cmma: bool,
) {
    let unit = UNIT_POS as usize;
    if comptime!(use_cmma) {
        let planes = comptime!(threads / 32);
        let frag_cols = comptime!(cols / 16);
        let frags = comptime!((rows / 16) * (cols / 16));
        let mut f = unit / 32;
        while f < frags {
            let rb = f / frag_cols;
            let cb = f % frag_cols;
            let acc = cmma::Matrix::<f32>::from_value(
                cmma::MatrixIdent::Accumulator,
                16usize,
                16usize,
                16usize,
                cmma::MatrixLayout::Undefined,
                0.0,
            );
            for kk in 0..comptime!(depth / 16) {
                let a_start = rb * 16 * lda + kk * 16;
                let b_start = cb * 16 * ldb + kk * 16;
                let frag_a = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::A,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::RowMajor,
                    &a.slice(a_start, a_start + 15 * lda + 16),
                    comptime!(lda as u32),
                );
                let frag_b = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::B,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::ColMajor,
                    &b.slice(b_start, b_start + 15 * ldb + 16),
                    comptime!(ldb as u32),
                );
                cmma::execute::<E, E, f32, f32>(&frag_a, &frag_b, &acc, &acc);
            }
            let o_start = rb * 16 * ldo + cb * 16;
            cmma::store(
                &mut out.slice_mut(o_start, o_start + 15 * ldo + 16),
                &acc,
                comptime!(ldo as u32),
                cmma::MatrixLayout::RowMajor,
            );
            f += planes;
        }
    } else {
        // Unit e takes rows 4g..4g+4 of column c (e = g · cols + c): consecutive units read
        // consecutive rows of b (odd word stride: one bank each) and the same rows of a.
        let strips = comptime!(rows / 4 * cols);
        let mut e = unit;
        while e < strips {
            let r0 = (e / cols) * 4;
            let c = e % cols;
            let mut s0 = f32::new(0.0);
            let mut s1 = f32::new(0.0);
            let mut s2 = f32::new(0.0);
            let mut s3 = f32::new(0.0);
            for k in 0..depth {
                let bv = f32::cast_from(b[c * ldb + k]);
                s0 += f32::cast_from(a[r0 * lda + k]) * bv;
                s1 += f32::cast_from(a[(r0 + 1) * lda + k]) * bv;
                s2 += f32::cast_from(a[(r0 + 2) * lda + k]) * bv;
                s3 += f32::cast_from(a[(r0 + 3) * lda + k]) * bv;
            }
            out[r0 * ldo + c] = s0;
            out[(r0 + 1) * ldo + c] = s1;
            out[(r0 + 2) * ldo + c] = s2;
            out[(r0 + 3) * ldo + c] = s3;
            e += threads;
        }
    }
}

/// acc[r][c] += Σ_k a[r][k] · b[k][c] (a·b), for `rows` × `cols` over `depth`.
#[cube]
#[allow(clippy::too_many_arguments)]
fn product_nn<E: Float>(
    a: &SharedMemory<E>,
    b: &SharedMemory<E>,
    acc: &mut SharedMemory<f32>,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[comptime] depth: usize,
    #[comptime] lda: usize,
    #[comptime] ldb: usize,
    #[comptime] ldo: usize,
    #[comptime] threads: usize,
    #[comptime] use_cmma: bool,
) {
    let unit = UNIT_POS as usize;
    if comptime!(use_cmma) {
        let planes = comptime!(threads / 32);
        let frag_cols = comptime!(cols / 16);
        let frags = comptime!((rows / 16) * (cols / 16));
        let mut f = unit / 32;
        while f < frags {
            let rb = f / frag_cols;
            let cb = f % frag_cols;
            let o_start = rb * 16 * ldo + cb * 16;
            let frag_acc = unsafe {
                cmma::Matrix::<f32>::uninitialized(
                    cmma::MatrixIdent::Accumulator,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::Undefined,
                )
            };
            cmma::load_with_layout(
                &frag_acc,
                &acc.slice(o_start, o_start + 15 * ldo + 16),
                comptime!(ldo as u32),
                cmma::MatrixLayout::RowMajor,
            );
            for kk in 0..comptime!(depth / 16) {
                let a_start = rb * 16 * lda + kk * 16;
                let b_start = kk * 16 * ldb + cb * 16;
                let frag_a = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::A,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::RowMajor,
                    &a.slice(a_start, a_start + 15 * lda + 16),
                    comptime!(lda as u32),
                );
                let frag_b = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::B,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::RowMajor,
                    &b.slice(b_start, b_start + 15 * ldb + 16),
                    comptime!(ldb as u32),
                );
                cmma::execute::<E, E, f32, f32>(&frag_a, &frag_b, &frag_acc, &frag_acc);
            }
            cmma::store(
                &mut acc.slice_mut(o_start, o_start + 15 * ldo + 16),
                &frag_acc,
                comptime!(ldo as u32),
                cmma::MatrixLayout::RowMajor,
            );
            f += planes;
        }
    } else {
        // Unit e takes rows 4g..4g+4 of column c: consecutive units read consecutive columns
        // of b's rows and the same elements of a (a broadcast).
        let strips = comptime!(rows / 4 * cols);
        let mut e = unit;
        while e < strips {
            let r0 = (e / cols) * 4;
            let c = e % cols;
            let mut s0 = f32::new(0.0);
            let mut s1 = f32::new(0.0);
            let mut s2 = f32::new(0.0);
            let mut s3 = f32::new(0.0);
            for k in 0..depth {
                let bv = f32::cast_from(b[k * ldb + c]);
                s0 += f32::cast_from(a[r0 * lda + k]) * bv;
                s1 += f32::cast_from(a[(r0 + 1) * lda + k]) * bv;
                s2 += f32::cast_from(a[(r0 + 2) * lda + k]) * bv;
                s3 += f32::cast_from(a[(r0 + 3) * lda + k]) * bv;
            }
            acc[r0 * ldo + c] += s0;
            acc[(r0 + 1) * ldo + c] += s1;
            acc[(r0 + 2) * ldo + c] += s2;
            acc[(r0 + 3) * ldo + c] += s3;
            e += threads;
        }
    }
}

/// acc[r][c] += Σ_k a[k][r] · b[k][c] (aᵀ·b), for `rows` × `cols` over `depth`, with a
/// stored [depth][rows] at stride lda.
#[cube]
#[allow(clippy::too_many_arguments)]
fn product_tn<E: Float>(
    a: &SharedMemory<E>,
    b: &SharedMemory<E>,
    acc: &mut SharedMemory<f32>,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[comptime] depth: usize,
    #[comptime] lda: usize,
    #[comptime] ldb: usize,
    #[comptime] ldo: usize,
    #[comptime] threads: usize,
    #[comptime] use_cmma: bool,
) {
    let unit = UNIT_POS as usize;
    if comptime!(use_cmma) {
        let planes = comptime!(threads / 32);
        let frag_cols = comptime!(cols / 16);
        let frags = comptime!((rows / 16) * (cols / 16));
        let mut f = unit / 32;
        while f < frags {
            let rb = f / frag_cols;
            let cb = f % frag_cols;
            let o_start = rb * 16 * ldo + cb * 16;
            let frag_acc = unsafe {
                cmma::Matrix::<f32>::uninitialized(
                    cmma::MatrixIdent::Accumulator,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::Undefined,
                )
            };
            cmma::load_with_layout(
                &frag_acc,
                &acc.slice(o_start, o_start + 15 * ldo + 16),
                comptime!(ldo as u32),
                cmma::MatrixLayout::RowMajor,
            );
            for kk in 0..comptime!(depth / 16) {
                // aᵀ's (i, j) is a[kk·16 + j][rb·16 + i]: a column-major A fragment.
                let a_start = kk * 16 * lda + rb * 16;
                let b_start = kk * 16 * ldb + cb * 16;
                let frag_a = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::A,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::ColMajor,
                    &a.slice(a_start, a_start + 15 * lda + 16),
                    comptime!(lda as u32),
                );
                let frag_b = cmma::Matrix::<E>::from_slice(
                    cmma::MatrixIdent::B,
                    16usize,
                    16usize,
                    16usize,
                    cmma::MatrixLayout::RowMajor,
                    &b.slice(b_start, b_start + 15 * ldb + 16),
                    comptime!(ldb as u32),
                );
                cmma::execute::<E, E, f32, f32>(&frag_a, &frag_b, &frag_acc, &frag_acc);
            }
            cmma::store(
                &mut acc.slice_mut(o_start, o_start + 15 * ldo + 16),
                &frag_acc,
                comptime!(ldo as u32),
                cmma::MatrixLayout::RowMajor,
            );
            f += planes;
        }
    } else {
        let strips = comptime!(rows / 4 * cols);
        let mut e = unit;
        while e < strips {
            let r0 = (e / cols) * 4;
            let c = e % cols;
            let mut s0 = f32::new(0.0);
            let mut s1 = f32::new(0.0);
            let mut s2 = f32::new(0.0);
            let mut s3 = f32::new(0.0);
            for k in 0..depth {
                let bv = f32::cast_from(b[k * ldb + c]);
                s0 += f32::cast_from(a[k * lda + r0]) * bv;
                s1 += f32::cast_from(a[k * lda + r0 + 1]) * bv;
                s2 += f32::cast_from(a[k * lda + r0 + 2]) * bv;
                s3 += f32::cast_from(a[k * lda + r0 + 3]) * bv;
            }
            acc[r0 * ldo + c] += s0;
            acc[(r0 + 1) * ldo + c] += s1;
            acc[(r0 + 2) * ldo + c] += s2;
            acc[(r0 + 3) * ldo + c] += s3;
            e += threads;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Loads, stores and the mask.
// ---------------------------------------------------------------------------------------------

/// Rows `row0..row0 + rows` of the [.., len, d] matrix at `base` (row stride `rs`, element stride
/// `es`) into `tile` [rows][ld]; rows at or beyond `len` become zeros.
#[cube]
#[allow(clippy::too_many_arguments)]
fn load_tile<E: Float>(
    src: &Tensor<E>,
    tile: &mut SharedMemory<E>,
    base: usize,
    rs: usize,
    es: usize,
    row0: usize,
    len: usize,
    #[comptime] rows: usize,
    #[comptime] d: usize,
    #[comptime] ld: usize,
    #[comptime] threads: usize,
) {
    let mut e = UNIT_POS as usize;
    while e < comptime!(rows * d) {
        let r = e / d;
        let c = e % d;
        let row = row0 + r;
        let mut value = E::from_int(0);
        if row < len {
            value = src[base + row * rs + c * es];
        }
        tile[r * ld + c] = value;
        e += threads;
    }
}

/// Zeros into `acc` [rows][ld].
#[cube]
fn zero_acc(acc: &mut SharedMemory<f32>, #[comptime] rows: usize, #[comptime] ld: usize, #[comptime] threads: usize) {
    let mut e = UNIT_POS as usize;
    while e < comptime!(rows * ld) {
        acc[e] = f32::new(0.0);
        e += threads;
    }
}

/// Whether query `i` may see key `j`: both in range and, in a mixed tile, the mask open there.
#[cube]
#[allow(clippy::too_many_arguments)]
fn visible<M: Numeric>(
    mask: &Tensor<M>,
    mask_base: usize,
    i: usize,
    j: usize,
    sq: usize,
    sk: usize,
    class: u32,
) -> bool {
    let mut open = i < sq && j < sk;
    if open && class == comptime!(TILE_MIXED) {
        let ms1 = mask.stride(1);
        let ms2 = mask.stride(2);
        open = u32::cast_from(mask[mask_base + i * ms1 + j * ms2]) == 0;
    }
    open
}

/// The sum over the `UNITS_PER_ROW` neighbouring units of a row (a plane's lanes 4r..4r+4):
/// by plane shuffles, or through `rows` (one f32 per unit) where the device has none. Every unit
/// of the cube must call it (the shared-memory form synchronises the cube); both forms add
/// (x0 + x1) + (x2 + x3), so they agree bit for bit.
#[cube]
fn row_sum(x: f32, rows: &mut SharedMemory<f32>, #[comptime] shuffles: bool) -> f32 {
    if comptime!(shuffles) {
        let y = x + plane_shuffle_xor(x, 1);
        y + plane_shuffle_xor(y, 2)
    } else {
        let base = row_base(rows, x);
        let out = (rows[base] + rows[base + 1]) + (rows[base + 2] + rows[base + 3]);
        sync_cube();
        out
    }
}

/// The max over the `UNITS_PER_ROW` neighbouring units of a row (as [`row_sum`]).
#[cube]
fn row_max(x: f32, rows: &mut SharedMemory<f32>, #[comptime] shuffles: bool) -> f32 {
    if comptime!(shuffles) {
        let y = f32::max(x, plane_shuffle_xor(x, 1));
        f32::max(y, plane_shuffle_xor(y, 2))
    } else {
        let base = row_base(rows, x);
        let out = f32::max(f32::max(rows[base], rows[base + 1]), f32::max(rows[base + 2], rows[base + 3]));
        sync_cube();
        out
    }
}

/// Writes this unit's `x` to `rows` and returns the index of its row's first unit, once every
/// unit's value is there.
#[cube]
fn row_base(rows: &mut SharedMemory<f32>, x: f32) -> usize {
    let unit = UNIT_POS as usize;
    rows[unit] = x;
    sync_cube();
    unit - unit % comptime!(UNITS_PER_ROW)
}

/// Offset of the mask of batch row `b` (the mask may hold one for the whole batch).
#[cube]
fn mask_base<M: Numeric>(mask: &Tensor<M>, b: usize) -> usize {
    let mut base = 0usize;
    if mask.shape(0) > 1 {
        base = b * mask.stride(0);
    }
    base
}

// ---------------------------------------------------------------------------------------------
// Kernels.
// ---------------------------------------------------------------------------------------------

/// Sorts every (query tile, key tile) block of the mask [mb, sq, sk]: classes [mb, nqt, nkt].
#[cube(launch, address_type = "dynamic")]
fn flash_tile_classes_kernel<M: Numeric>(
    mask: &Tensor<M>,
    classes: &mut Tensor<u32>,
    #[comptime] br: usize,
    #[comptime] bc: usize,
    #[define(M)] _dtype: StorageType,
) {
    let sq = mask.shape(1);
    let sk = mask.shape(2);
    let nqt = classes.shape(1);
    let nkt = classes.shape(2);
    let tile = CUBE_POS as usize;
    let m = tile / (nqt * nkt);
    let qt = (tile / nkt) % nqt;
    let kt = tile % nkt;
    let mut rows = sq - qt * br;
    if rows > br {
        rows = br;
    }
    let mut cols = sk - kt * bc;
    if cols > bc {
        cols = bc;
    }
    let cells = rows * cols;
    let ms0 = mask.stride(0);
    let ms1 = mask.stride(1);
    let ms2 = mask.stride(2);
    let base = m * ms0 + qt * br * ms1 + kt * bc * ms2;

    let mut blocked = 0u32;
    let mut e = UNIT_POS as usize;
    while e < cells {
        let r = e / cols;
        let c = e % cols;
        if u32::cast_from(mask[base + r * ms1 + c * ms2]) != 0u32 {
            blocked += 1u32;
        }
        e += 128usize;
    }
    let mut counts = SharedMemory::<u32>::new(128usize);
    counts[UNIT_POS as usize] = blocked;
    sync_cube();
    if UNIT_POS == 0 {
        let mut total = 0u32;
        for u in 0..128usize {
            total += counts[u];
        }
        let mut class = 1u32;
        if total == 0u32 {
            class = 0u32;
        }
        if total as usize == cells {
            class = 2u32;
        }
        classes[tile] = class;
    }
}

/// o and lse of one query tile (CUBE_POS_X counted from the last tile), head CUBE_POS_Y, batch
/// row CUBE_POS_Z.
#[cube(launch, address_type = "dynamic")]
#[allow(clippy::too_many_arguments)]
fn flash_forward_kernel<E: Float, M: Numeric>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    mask: &Tensor<M>,
    classes: &Tensor<u32>,
    out: &mut Tensor<E>,
    lse: &mut Tensor<f32>,
    scale: f32,
    #[comptime] plan: FlashPlan,
    #[define(E, M)] _dtypes: [StorageType; 2],
) {
    let br = comptime!(plan.br);
    let bc = comptime!(plan.bc);
    let d = comptime!(plan.d);
    let ld = comptime!(plan.ld);
    let la = comptime!(plan.la);
    let lss = comptime!(plan.lss);
    let lps = comptime!(plan.lps);
    let threads = comptime!(plan.threads);
    let use_cmma = comptime!(plan.cmma);

    let nqt = classes.shape(1);
    let nkt = classes.shape(2);
    let qt = nqt - 1 - CUBE_POS_X as usize;
    let h = CUBE_POS_Y as usize;
    let b = CUBE_POS_Z as usize;
    let sq = q.shape(2);
    let sk = k.shape(2);
    let kvh = h / (q.shape(1) / k.shape(1));
    let q0 = qt * br;
    let q_base = b * q.stride(0) + h * q.stride(1);
    let k_base = b * k.stride(0) + kvh * k.stride(1);
    let v_base = b * v.stride(0) + kvh * v.stride(1);
    let mbase = mask_base(mask, b);
    let mut class_row = qt * nkt;
    if classes.shape(0) > 1 {
        class_row += b * nqt * nkt;
    }

    let mut qs = SharedMemory::<E>::new_aligned(br * ld, 128usize);
    let mut ks = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut vs = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut ss = SharedMemory::<f32>::new_aligned(br * lss, 128usize);
    let mut ps = SharedMemory::<E>::new_aligned(br * lps, 128usize);
    let mut acc = SharedMemory::<f32>::new_aligned(br * la, 128usize);
    let shuffles = comptime!(plan.shuffles);
    let mut rows = SharedMemory::<f32>::new(comptime!(if shuffles { 1 } else { threads }));

    load_tile::<E>(q, &mut qs, q_base, q.stride(2), q.stride(3), q0, sq, br, d, ld, threads);
    zero_acc(&mut acc, br, la, threads);

    // The softmax phase: units 4r..4r+4 own row r, each a quarter of its columns.
    let row = UNIT_POS as usize / comptime!(UNITS_PER_ROW);
    let sub = UNIT_POS as usize % comptime!(UNITS_PER_ROW);
    let i = q0 + row;
    let mut m_run = f32::new(-1.0e30);
    let mut l_run = f32::new(0.0);
    sync_cube();

    for kt in 0..nkt {
        let class = classes[class_row + kt];
        if class != comptime!(TILE_BLOCKED) {
            let k0 = kt * bc;
            load_tile::<E>(k, &mut ks, k_base, k.stride(2), k.stride(3), k0, sk, bc, d, ld, threads);
            load_tile::<E>(v, &mut vs, v_base, v.stride(2), v.stride(3), k0, sk, bc, d, ld, threads);
            sync_cube();
            product_nt::<E>(&qs, &ks, &mut ss, br, bc, d, ld, ld, lss, threads, use_cmma);
            sync_cube();

            let mut tile_max = f32::new(-1.0e30);
            for jj in 0..comptime!(bc / UNITS_PER_ROW) {
                let c = sub + jj * comptime!(UNITS_PER_ROW);
                let mut s = ss[row * lss + c] * scale;
                if !visible::<M>(mask, mbase, i, k0 + c, sq, sk, class) {
                    s = f32::new(-1.0e30);
                }
                ss[row * lss + c] = s;
                tile_max = f32::max(tile_max, s);
            }
            let m_new = f32::max(m_run, row_max(tile_max, &mut rows, shuffles));
            let alpha = f32::exp(m_run - m_new);
            let mut tile_sum = f32::new(0.0);
            for jj in 0..comptime!(bc / UNITS_PER_ROW) {
                let c = sub + jj * comptime!(UNITS_PER_ROW);
                let s = ss[row * lss + c];
                let mut p = f32::new(0.0);
                if s > f32::new(-1.0e29) {
                    p = f32::exp(s - m_new);
                }
                tile_sum += p;
                ps[row * lps + c] = E::cast_from(p);
            }
            l_run = l_run * alpha + row_sum(tile_sum, &mut rows, shuffles);
            m_run = m_new;
            let mut c = sub;
            while c < d {
                acc[row * la + c] *= alpha;
                c += comptime!(UNITS_PER_ROW);
            }
            sync_cube();
            product_nn::<E>(&ps, &vs, &mut acc, br, d, bc, lps, ld, la, threads, use_cmma);
            sync_cube();
        }
    }

    if i < sq {
        let mut inv = f32::new(0.0);
        if l_run > 0.0 {
            inv = f32::new(1.0) / l_run;
        }
        let o_base = b * out.stride(0) + h * out.stride(1) + i * out.stride(2);
        let mut c = sub;
        while c < d {
            out[o_base + c * out.stride(3)] = E::cast_from(acc[row * la + c] * inv);
            c += comptime!(UNITS_PER_ROW);
        }
        if sub == 0 {
            let mut value = f32::new(0.0);
            if l_run > 0.0 {
                value = m_run + f32::ln(l_run);
            }
            lse[(b * q.shape(1) + h) * sq + i] = value;
        }
    }
}

/// D = rowsum(dO ⊙ O) per row of [b, h, sq, d], f32 [b, h, sq]: one unit a row.
#[cube(launch, address_type = "dynamic")]
fn flash_delta_kernel<E: Float>(
    out: &Tensor<E>,
    grad: &Tensor<E>,
    delta: &mut Tensor<f32>,
    #[define(E)] _dtype: StorageType,
) {
    let rows = delta.len();
    let r = ABSOLUTE_POS;
    if r < rows {
        let sq = out.shape(2);
        let heads = out.shape(1);
        let i = r % sq;
        let h = (r / sq) % heads;
        let b = r / (sq * heads);
        let o_base = b * out.stride(0) + h * out.stride(1) + i * out.stride(2);
        let g_base = b * grad.stride(0) + h * grad.stride(1) + i * grad.stride(2);
        let mut sum = f32::new(0.0);
        for c in 0..out.shape(3) {
            sum += f32::cast_from(out[o_base + c * out.stride(3)]) * f32::cast_from(grad[g_base + c * grad.stride(3)]);
        }
        delta[r] = sum;
    }
}

/// dQ of one query tile (grid as the forward's).
#[cube(launch, address_type = "dynamic")]
#[allow(clippy::too_many_arguments)]
fn flash_dq_kernel<E: Float, M: Numeric>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad: &Tensor<E>,
    lse: &Tensor<f32>,
    delta: &Tensor<f32>,
    mask: &Tensor<M>,
    classes: &Tensor<u32>,
    dq: &mut Tensor<E>,
    scale: f32,
    #[comptime] plan: FlashPlan,
    #[define(E, M)] _dtypes: [StorageType; 2],
) {
    let br = comptime!(plan.br);
    let bc = comptime!(plan.bc);
    let d = comptime!(plan.d);
    let ld = comptime!(plan.ld);
    let la = comptime!(plan.la);
    let lss = comptime!(plan.lss);
    let lps = comptime!(plan.lps);
    let threads = comptime!(plan.threads);
    let use_cmma = comptime!(plan.cmma);

    let nqt = classes.shape(1);
    let nkt = classes.shape(2);
    let qt = nqt - 1 - CUBE_POS_X as usize;
    let h = CUBE_POS_Y as usize;
    let b = CUBE_POS_Z as usize;
    let sq = q.shape(2);
    let sk = k.shape(2);
    let kvh = h / (q.shape(1) / k.shape(1));
    let q0 = qt * br;
    let q_base = b * q.stride(0) + h * q.stride(1);
    let g_base = b * grad.stride(0) + h * grad.stride(1);
    let k_base = b * k.stride(0) + kvh * k.stride(1);
    let v_base = b * v.stride(0) + kvh * v.stride(1);
    let mbase = mask_base(mask, b);
    let mut class_row = qt * nkt;
    if classes.shape(0) > 1 {
        class_row += b * nqt * nkt;
    }

    let mut qs = SharedMemory::<E>::new_aligned(br * ld, 128usize);
    let mut gs = SharedMemory::<E>::new_aligned(br * ld, 128usize);
    let mut ks = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut vs = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut ss = SharedMemory::<f32>::new_aligned(br * lss, 128usize);
    let mut dps = SharedMemory::<f32>::new_aligned(br * lss, 128usize);
    let mut dss = SharedMemory::<E>::new_aligned(br * lps, 128usize);
    let mut acc = SharedMemory::<f32>::new_aligned(br * la, 128usize);

    load_tile::<E>(q, &mut qs, q_base, q.stride(2), q.stride(3), q0, sq, br, d, ld, threads);
    load_tile::<E>(grad, &mut gs, g_base, grad.stride(2), grad.stride(3), q0, sq, br, d, ld, threads);
    zero_acc(&mut acc, br, la, threads);

    let row = UNIT_POS as usize / comptime!(UNITS_PER_ROW);
    let sub = UNIT_POS as usize % comptime!(UNITS_PER_ROW);
    let i = q0 + row;
    let stat = (b * q.shape(1) + h) * sq + i;
    let mut row_lse = f32::new(0.0);
    let mut row_delta = f32::new(0.0);
    if i < sq {
        row_lse = lse[stat];
        row_delta = delta[stat];
    }
    sync_cube();

    for kt in 0..nkt {
        let class = classes[class_row + kt];
        if class != comptime!(TILE_BLOCKED) {
            let k0 = kt * bc;
            load_tile::<E>(k, &mut ks, k_base, k.stride(2), k.stride(3), k0, sk, bc, d, ld, threads);
            load_tile::<E>(v, &mut vs, v_base, v.stride(2), v.stride(3), k0, sk, bc, d, ld, threads);
            sync_cube();
            product_nt::<E>(&qs, &ks, &mut ss, br, bc, d, ld, ld, lss, threads, use_cmma);
            product_nt::<E>(&gs, &vs, &mut dps, br, bc, d, ld, ld, lss, threads, use_cmma);
            sync_cube();
            for jj in 0..comptime!(bc / UNITS_PER_ROW) {
                let c = sub + jj * comptime!(UNITS_PER_ROW);
                let mut ds = f32::new(0.0);
                if visible::<M>(mask, mbase, i, k0 + c, sq, sk, class) {
                    let p = f32::exp(ss[row * lss + c] * scale - row_lse);
                    ds = p * (dps[row * lss + c] - row_delta);
                }
                dss[row * lps + c] = E::cast_from(ds);
            }
            sync_cube();
            product_nn::<E>(&dss, &ks, &mut acc, br, d, bc, lps, ld, la, threads, use_cmma);
            sync_cube();
        }
    }

    if i < sq {
        let o_base = b * dq.stride(0) + h * dq.stride(1) + i * dq.stride(2);
        let mut c = sub;
        while c < d {
            dq[o_base + c * dq.stride(3)] = E::cast_from(acc[row * la + c] * scale);
            c += comptime!(UNITS_PER_ROW);
        }
    }
}

/// dK and dV of one key tile (CUBE_POS_X) of key/value head CUBE_POS_Y, batch row CUBE_POS_Z,
/// summed over the query heads of its group.
#[cube(launch, address_type = "dynamic")]
#[allow(clippy::too_many_arguments)]
fn flash_dkv_kernel<E: Float, M: Numeric>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad: &Tensor<E>,
    lse: &Tensor<f32>,
    delta: &Tensor<f32>,
    mask: &Tensor<M>,
    classes: &Tensor<u32>,
    dk: &mut Tensor<E>,
    dv: &mut Tensor<E>,
    scale: f32,
    #[comptime] plan: FlashPlan,
    #[define(E, M)] _dtypes: [StorageType; 2],
) {
    let br = comptime!(plan.br);
    let bc = comptime!(plan.bc);
    let d = comptime!(plan.d);
    let ld = comptime!(plan.ld);
    let la = comptime!(plan.la);
    let lss = comptime!(plan.lss);
    let lps = comptime!(plan.lps);
    let threads = comptime!(plan.threads);
    let use_cmma = comptime!(plan.cmma);

    let nqt = classes.shape(1);
    let nkt = classes.shape(2);
    let kt = CUBE_POS_X as usize;
    let kvh = CUBE_POS_Y as usize;
    let b = CUBE_POS_Z as usize;
    let heads = q.shape(1);
    let groups = heads / k.shape(1);
    let sq = q.shape(2);
    let sk = k.shape(2);
    let k0 = kt * bc;
    let k_base = b * k.stride(0) + kvh * k.stride(1);
    let v_base = b * v.stride(0) + kvh * v.stride(1);
    let mbase = mask_base(mask, b);
    let mut class_base = kt;
    if classes.shape(0) > 1 {
        class_base += b * nqt * nkt;
    }

    let mut ks = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut vs = SharedMemory::<E>::new_aligned(bc * ld, 128usize);
    let mut qs = SharedMemory::<E>::new_aligned(br * ld, 128usize);
    let mut gs = SharedMemory::<E>::new_aligned(br * ld, 128usize);
    let mut ss = SharedMemory::<f32>::new_aligned(br * lss, 128usize);
    let mut dps = SharedMemory::<f32>::new_aligned(br * lss, 128usize);
    let mut pps = SharedMemory::<E>::new_aligned(br * lps, 128usize);
    let mut dss = SharedMemory::<E>::new_aligned(br * lps, 128usize);
    let mut dk_acc = SharedMemory::<f32>::new_aligned(bc * la, 128usize);
    let mut dv_acc = SharedMemory::<f32>::new_aligned(bc * la, 128usize);

    load_tile::<E>(k, &mut ks, k_base, k.stride(2), k.stride(3), k0, sk, bc, d, ld, threads);
    load_tile::<E>(v, &mut vs, v_base, v.stride(2), v.stride(3), k0, sk, bc, d, ld, threads);
    zero_acc(&mut dk_acc, bc, la, threads);
    zero_acc(&mut dv_acc, bc, la, threads);

    let row = UNIT_POS as usize / comptime!(UNITS_PER_ROW);
    let sub = UNIT_POS as usize % comptime!(UNITS_PER_ROW);
    sync_cube();

    for g in 0..groups {
        let h = kvh * groups + g;
        let q_base = b * q.stride(0) + h * q.stride(1);
        let g_base = b * grad.stride(0) + h * grad.stride(1);
        for qt in 0..nqt {
            let class = classes[class_base + qt * nkt];
            if class != comptime!(TILE_BLOCKED) {
                let q0 = qt * br;
                load_tile::<E>(q, &mut qs, q_base, q.stride(2), q.stride(3), q0, sq, br, d, ld, threads);
                load_tile::<E>(grad, &mut gs, g_base, grad.stride(2), grad.stride(3), q0, sq, br, d, ld, threads);
                sync_cube();
                product_nt::<E>(&qs, &ks, &mut ss, br, bc, d, ld, ld, lss, threads, use_cmma);
                product_nt::<E>(&gs, &vs, &mut dps, br, bc, d, ld, ld, lss, threads, use_cmma);
                sync_cube();
                let i = q0 + row;
                let mut row_lse = f32::new(0.0);
                let mut row_delta = f32::new(0.0);
                if i < sq {
                    let stat = (b * heads + h) * sq + i;
                    row_lse = lse[stat];
                    row_delta = delta[stat];
                }
                for jj in 0..comptime!(bc / UNITS_PER_ROW) {
                    let c = sub + jj * comptime!(UNITS_PER_ROW);
                    let mut p = f32::new(0.0);
                    let mut ds = f32::new(0.0);
                    if visible::<M>(mask, mbase, i, k0 + c, sq, sk, class) {
                        p = f32::exp(ss[row * lss + c] * scale - row_lse);
                        ds = p * (dps[row * lss + c] - row_delta);
                    }
                    pps[row * lps + c] = E::cast_from(p);
                    dss[row * lps + c] = E::cast_from(ds);
                }
                sync_cube();
                product_tn::<E>(&pps, &gs, &mut dv_acc, bc, d, br, lps, ld, la, threads, use_cmma);
                product_tn::<E>(&dss, &qs, &mut dk_acc, bc, d, br, lps, ld, la, threads, use_cmma);
                sync_cube();
            }
        }
    }

    // Units write the key rows of the tile, UNITS_PER_ROW units a row as in the softmax phase.
    let mut r = UNIT_POS as usize / comptime!(UNITS_PER_ROW);
    while r < bc {
        let j = k0 + r;
        if j < sk {
            let dk_base = b * dk.stride(0) + kvh * dk.stride(1) + j * dk.stride(2);
            let dv_base = b * dv.stride(0) + kvh * dv.stride(1) + j * dv.stride(2);
            let mut c = sub;
            while c < d {
                dk[dk_base + c * dk.stride(3)] = E::cast_from(dk_acc[r * la + c] * scale);
                dv[dv_base + c * dv.stride(3)] = E::cast_from(dv_acc[r * la + c]);
                c += comptime!(UNITS_PER_ROW);
            }
        }
        r += comptime!(threads / UNITS_PER_ROW);
    }
}

// ---------------------------------------------------------------------------------------------
// Launches.
// ---------------------------------------------------------------------------------------------

/// The plan for `q`'s dtype and head dim on its device, or why none.
pub fn plan_for<R: CubeRuntime>(q: &CubeTensor<R>, variant: Variant) -> Result<FlashPlan, String> {
    let head_dim = q.meta.shape()[3];
    let elem_bytes = q.dtype.size();
    let props = q.client.properties();
    let max_shared = props.hardware.max_shared_memory_size;
    // Without plane shuffles over 4 lanes the row reductions go through shared memory.
    let shuffles = props.features.plane.contains(cubecl::features::Plane::Ops)
        && props.hardware.plane_size_min >= UNITS_PER_ROW as u32;
    let cmma_ok = cmma_supported(q);
    let want_cmma = match variant {
        Variant::Plain => false,
        Variant::Auto => cmma_ok,
        Variant::Cmma if cmma_ok => true,
        Variant::Cmma => return Err(format!("no 16×16×16 {:?} matrix units on this device", q.dtype)),
    };
    FlashPlan::new(head_dim, elem_bytes, want_cmma, shuffles, max_shared)
        .or_else(|| {
            if variant == Variant::Auto {
                FlashPlan::new(head_dim, elem_bytes, false, shuffles, max_shared)
            } else {
                None
            }
        })
        .ok_or_else(|| format!("head dim {head_dim} ({:?}) does not fit {max_shared} bytes of shared memory", q.dtype))
}

/// Whether the device multiplies 16×16×16 fragments of q's dtype into f32.
fn cmma_supported<R: CubeRuntime>(q: &CubeTensor<R>) -> bool {
    let kind = match q.dtype {
        DType::BF16 => FloatKind::BF16,
        DType::F16 => FloatKind::F16,
        _ => return false,
    };
    q.client.features().matmul.cmma.contains(&MmaConfig {
        a_type: ElemType::Float(kind).into(),
        b_type: ElemType::Float(kind).into(),
        cd_type: ElemType::Float(FloatKind::F32).into(),
        m: 16,
        k: 16,
        n: 16,
    })
}

/// A [shape[0], shape[2], shape[1], shape[3]]-contiguous tensor seen as `shape` (its dims 1 and
/// 2 swapped back): the layout whose `swap_dims(1, 2).reshape(..)` the model takes for free.
fn empty_heads_inner<R: CubeRuntime>(like: &CubeTensor<R>, shape: [usize; 4]) -> CubeTensor<R> {
    let [b, h, s, d] = shape;
    let t = empty_contiguous(like, Shape::new([b, s, h, d]), like.dtype);
    burn_cubecl::ops::permute(t, &[0, 2, 1, 3])
}

fn dims4<R: CubeRuntime>(t: &CubeTensor<R>) -> [usize; 4] {
    let s = t.meta.shape();
    [s[0], s[1], s[2], s[3]]
}

/// The tile classes [mb, nqt, nkt] of `mask` [mb, sq, sk] for `plan`'s tiles.
pub fn tile_classes<R: CubeRuntime>(mask: &CubeTensor<R>, plan: &FlashPlan) -> CubeTensor<R> {
    let s = mask.meta.shape();
    let (mb, sq, sk) = (s[0], s[1], s[2]);
    let (nqt, nkt) = plan.tiles(sq, sk);
    let classes = empty_contiguous(mask, Shape::new([mb, nqt, nkt]), DType::U32);
    let tiles = (mb * nqt * nkt) as u32;
    flash_tile_classes_kernel::launch(
        &mask.client,
        CubeCount::new_1d(tiles),
        CubeDim::new_1d(CLASS_UNITS),
        address_type(&[mask, &classes]),
        mask.clone().into_tensor_arg(),
        classes.clone().into_tensor_arg(),
        plan.br,
        plan.bc,
        mask.dtype.into(),
    );
    classes
}

/// Checks the shapes the kernels assume; the message says which one does not hold.
pub fn check_shapes(q: [usize; 4], k: [usize; 4], v: [usize; 4], mask: [usize; 3]) -> Result<(), String> {
    let [b, h, sq, d] = q;
    let [kb, kv, sk, kd] = k;
    if kb != b || kd != d || v != k {
        return Err(format!("q {q:?}, k {k:?}, v {v:?}: batch, head dim or k/v shapes differ"));
    }
    if kv == 0 || h % kv != 0 {
        return Err(format!("{h} query heads over {kv} key/value heads"));
    }
    if !(mask[0] == 1 || mask[0] == b) || mask[1] != sq || mask[2] != sk {
        return Err(format!("mask {mask:?} for q {q:?}, k {k:?}"));
    }
    if sq == 0 || sk == 0 || b * h * sq == 0 {
        return Err("empty attention".into());
    }
    if sq.div_ceil(16) > 65535 || h > 65535 || b > 65535 {
        return Err("grid too large".into());
    }
    Ok(())
}

/// The attention output o [b, h, sq, d] (q's dtype), lse [b, h, sq] (f32) and the mask's tile
/// classes.
pub fn forward<R: CubeRuntime>(
    q: CubeTensor<R>,
    k: CubeTensor<R>,
    v: CubeTensor<R>,
    mask: &CubeTensor<R>,
    plan: &FlashPlan,
) -> (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>) {
    let classes = tile_classes(mask, plan);
    let (o, lse) = forward_with(q, k, v, mask, &classes, plan);
    (o, lse, classes)
}

fn forward_with<R: CubeRuntime>(
    q: CubeTensor<R>,
    k: CubeTensor<R>,
    v: CubeTensor<R>,
    mask: &CubeTensor<R>,
    classes: &CubeTensor<R>,
    plan: &FlashPlan,
) -> (CubeTensor<R>, CubeTensor<R>) {
    let [b, h, sq, d] = dims4(&q);
    let out = empty_heads_inner(&q, [b, h, sq, d]);
    let lse = empty_contiguous(&q, Shape::new([b, h, sq]), DType::F32);
    let scale = 1.0 / (d as f32).sqrt();
    let (nqt, _) = plan.tiles(sq, k.meta.shape()[2]);
    #[cfg(feature = "cuda")]
    if plan.cmma && super::flash_nvrtc::forward_selected() {
        match super::flash_nvrtc::forward(&q, &k, &v, mask, classes, &out, &lse, plan) {
            Ok(()) => return (out, lse),
            Err(why) => super::flash_nvrtc::note_fallback(&why),
        }
    }
    let dtypes = [q.dtype.into(), mask.dtype.into()];
    let client = q.client.clone();
    flash_forward_kernel::launch(
        &client,
        CubeCount::Static(nqt as u32, h as u32, b as u32),
        CubeDim::new_1d(plan.threads as u32),
        address_type(&[&q, &k, &v, mask, classes, &out, &lse]),
        q.into_tensor_arg(),
        k.into_tensor_arg(),
        v.into_tensor_arg(),
        mask.clone().into_tensor_arg(),
        classes.clone().into_tensor_arg(),
        out.clone().into_tensor_arg(),
        lse.clone().into_tensor_arg(),
        scale,
        *plan,
        dtypes,
    );
    (out, lse)
}

/// What the backward needs of the forward.
pub struct Saved<R: CubeRuntime> {
    pub q: CubeTensor<R>,
    pub k: CubeTensor<R>,
    pub v: CubeTensor<R>,
    pub o: CubeTensor<R>,
    pub lse: CubeTensor<R>,
    pub mask: CubeTensor<R>,
    pub classes: CubeTensor<R>,
    pub plan: FlashPlan,
}

impl<R: CubeRuntime> Clone for Saved<R> {
    fn clone(&self) -> Self {
        Saved {
            q: self.q.clone(),
            k: self.k.clone(),
            v: self.v.clone(),
            o: self.o.clone(),
            lse: self.lse.clone(),
            mask: self.mask.clone(),
            classes: self.classes.clone(),
            plan: self.plan,
        }
    }
}

impl<R: CubeRuntime> std::fmt::Debug for Saved<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "flash attention state: q {:?}, k {:?}, {:?}", self.q.meta.shape(), self.k.meta.shape(), self.plan)
    }
}

/// dq, dk, dv for the output gradient `grad` (q's shape; cast to q's dtype here if it is not).
pub fn backward<R: CubeRuntime>(saved: Saved<R>, grad: CubeTensor<R>) -> [CubeTensor<R>; 3] {
    let Saved { q, k, v, o, lse, mask, classes, plan } = saved;
    let [b, h, sq, d] = dims4(&q);
    let [_, kv, sk, _] = dims4(&k);
    let scale = 1.0 / (d as f32).sqrt();
    let client = q.client.clone();

    let delta = empty_contiguous(&q, Shape::new([b, h, sq]), DType::F32);
    // With the CUDA C backward, its own D kernel (rows read 16 bytes a unit); else the cube one.
    #[cfg(feature = "cuda")]
    let delta_done = plan.cmma
        && super::flash_nvrtc::backward_selected()
        && super::flash_nvrtc::delta(&o, &grad, &delta).map_err(|why| super::flash_nvrtc::note_fallback(&why)).is_ok();
    #[cfg(not(feature = "cuda"))]
    let delta_done = false;
    if !delta_done {
        let rows = (b * h * sq) as u32;
        flash_delta_kernel::launch(
            &client,
            CubeCount::new_1d(rows.div_ceil(DELTA_UNITS)),
            CubeDim::new_1d(DELTA_UNITS),
            address_type(&[&o, &grad, &delta]),
            o.into_tensor_arg(),
            grad.clone().into_tensor_arg(),
            delta.clone().into_tensor_arg(),
            q.dtype.into(),
        );
    }

    let (nqt, nkt) = plan.tiles(sq, sk);
    let dq = empty_heads_inner(&q, [b, h, sq, d]);
    let dk = empty_heads_inner(&k, [b, kv, sk, d]);
    let dv = empty_heads_inner(&v, [b, kv, sk, d]);
    #[cfg(feature = "cuda")]
    if plan.cmma && super::flash_nvrtc::backward_selected() {
        let outputs = [&dq, &dk, &dv];
        match super::flash_nvrtc::backward(&q, &k, &v, &grad, &lse, &delta, &mask, &classes, outputs, &plan) {
            Ok(()) => return [dq, dk, dv],
            Err(why) => super::flash_nvrtc::note_fallback(&why),
        }
    }
    let dtypes = [q.dtype.into(), mask.dtype.into()];
    let at = address_type(&[&q, &k, &v, &grad, &lse, &delta, &mask, &classes, &dq, &dk, &dv]);
    flash_dq_kernel::launch(
        &client,
        CubeCount::Static(nqt as u32, h as u32, b as u32),
        CubeDim::new_1d(plan.threads as u32),
        at,
        q.clone().into_tensor_arg(),
        k.clone().into_tensor_arg(),
        v.clone().into_tensor_arg(),
        grad.clone().into_tensor_arg(),
        lse.clone().into_tensor_arg(),
        delta.clone().into_tensor_arg(),
        mask.clone().into_tensor_arg(),
        classes.clone().into_tensor_arg(),
        dq.clone().into_tensor_arg(),
        scale,
        plan,
        dtypes,
    );
    flash_dkv_kernel::launch(
        &client,
        CubeCount::Static(nkt as u32, kv as u32, b as u32),
        CubeDim::new_1d(plan.threads as u32),
        at,
        q.into_tensor_arg(),
        k.into_tensor_arg(),
        v.into_tensor_arg(),
        grad.into_tensor_arg(),
        lse.into_tensor_arg(),
        delta.into_tensor_arg(),
        mask.into_tensor_arg(),
        classes.into_tensor_arg(),
        dk.clone().into_tensor_arg(),
        dv.clone().into_tensor_arg(),
        scale,
        plan,
        dtypes,
    );
    [dq, dk, dv]
}

// ---------------------------------------------------------------------------------------------
// The autodiff node.
// ---------------------------------------------------------------------------------------------

type Cube<R, F, I, BT> = CubeBackend<R, F, I, BT>;

/// Flash attention as one burn-autodiff node over q, k, v.
#[derive(Debug)]
struct FlashAttention;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 3>
    for FlashAttention
{
    type State = Saved<R>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_q, node_k, node_v] = ops.parents;
        let grad: CubeTensor<R> = grads.consume::<Cube<R, F, I, BT>>(&ops.node);
        let grad = cast_to::<R, F, I, BT>(grad, ops.state.q.dtype);
        let [dq, dk, dv] = backward(ops.state, grad);
        for (node, g) in [(node_q, dq), (node_k, dk), (node_v, dv)] {
            if let Some(node) = node {
                grads.register::<Cube<R, F, I, BT>>(node.id, g);
            }
        }
    }
}

/// Flash attention on the cube backend with autodiff: q [b, h, sq, d], k/v [b, kv, sk, d],
/// mask [b or 1, sq, sk] (true = blocked). `Err` (the inputs back, with the reason) when the
/// shapes or the device do not fit the kernels.
#[allow(clippy::type_complexity)]
pub fn attention_autodiff<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement>(
    q: FloatTensor<Autodiff<Cube<R, F, I, BT>>>,
    k: FloatTensor<Autodiff<Cube<R, F, I, BT>>>,
    v: FloatTensor<Autodiff<Cube<R, F, I, BT>>>,
    mask: CubeTensor<R>,
    variant: Variant,
) -> Result<FloatTensor<Autodiff<Cube<R, F, I, BT>>>, (String, [FloatTensor<Autodiff<Cube<R, F, I, BT>>>; 3])> {
    let plan = match prepare(&q.primitive, &k.primitive, &v.primitive, &mask, variant) {
        Ok(plan) => plan,
        Err(why) => return Err((why, [q, k, v])),
    };
    let prep = <FlashAttention as Backward<Cube<R, F, I, BT>, 3>>::prepare::<NoCheckpointing>(
        FlashAttention,
        [q.node.clone(), k.node.clone(), v.node.clone()],
    );
    Ok(match prep.compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (o, lse, classes) =
                forward(q.primitive.clone(), k.primitive.clone(), v.primitive.clone(), &mask, &plan);
            let saved =
                Saved { q: q.primitive, k: k.primitive, v: v.primitive, o: o.clone(), lse, mask, classes, plan };
            prep.finish(saved, o)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(q.primitive, k.primitive, v.primitive, &mask, &plan).0),
    })
}

/// Flash attention on the cube backend without autodiff (the output only).
pub fn attention_plain<R: CubeRuntime>(
    q: CubeTensor<R>,
    k: CubeTensor<R>,
    v: CubeTensor<R>,
    mask: CubeTensor<R>,
    variant: Variant,
) -> Result<CubeTensor<R>, (String, [CubeTensor<R>; 3])> {
    match prepare(&q, &k, &v, &mask, variant) {
        Ok(plan) => Ok(forward(q, k, v, &mask, &plan).0),
        Err(why) => Err((why, [q, k, v])),
    }
}

fn prepare<R: CubeRuntime>(
    q: &CubeTensor<R>,
    k: &CubeTensor<R>,
    v: &CubeTensor<R>,
    mask: &CubeTensor<R>,
    variant: Variant,
) -> Result<FlashPlan, String> {
    let m = mask.meta.shape();
    if q.meta.num_dims() != 4 || k.meta.num_dims() != 4 || v.meta.num_dims() != 4 || m.num_dims() != 3 {
        return Err("q, k, v must be 4-D and the mask 3-D".into());
    }
    if k.dtype != q.dtype || v.dtype != q.dtype {
        return Err(format!("dtypes differ: q {:?}, k {:?}, v {:?}", q.dtype, k.dtype, v.dtype));
    }
    check_shapes(dims4(q), dims4(k), dims4(v), [m[0], m[1], m[2]])?;
    let plan = plan_for(q, variant)?;
    if let Ok(mut last) = LAST_PLAN.lock() {
        *last = Some(plan);
    }
    Ok(plan)
}

static LAST_PLAN: std::sync::Mutex<Option<FlashPlan>> = std::sync::Mutex::new(None);

/// The plan of the last attention the kernels took in this process.
pub fn last_plan() -> Option<FlashPlan> {
    LAST_PLAN.lock().ok().and_then(|last| *last)
}
