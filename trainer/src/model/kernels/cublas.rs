//! Products on cuBLAS (`HYWORLD_MATMUL=cublas`): cubecl's own device buffers handed by address
//! to `cublasGemmStridedBatchedEx`, bf16 or f32 in, f32 accumulation, on the same GPU.
//!
//! Each product queues on cubecl's own stream, behind the kernels that wrote its operands and
//! before those that read its result (`cuda::queue_behind_cubecl`, through the patched
//! cubecl-cuda in `vendor/`): no host wait. Before the patch each product waited for cubecl's
//! stream to drain and for its own (round 17 of docs/perf.md put those waits at ~19 % of the step).

use std::cell::RefCell;
use std::sync::Arc;

use burn::tensor::DType;
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::CudaRuntime;
use cudarc::cublas::{CudaBlas, result, sys};
use cudarc::driver::{CudaContext, CudaStream};
use sys::cublasOperation_t::{CUBLAS_OP_N, CUBLAS_OP_T};

use super::empty_contiguous;
use super::gemm_layout::{GemmLayout, gemm_layout};
use crate::cuda::queue_behind_cubecl;

/// The product, or why cuBLAS did not run it (the caller then runs burn's).
pub fn matmul(
    lhs: CubeTensor<CudaRuntime>,
    rhs: CubeTensor<CudaRuntime>,
) -> Result<CubeTensor<CudaRuntime>, (String, CubeTensor<CudaRuntime>, CubeTensor<CudaRuntime>)> {
    let data_type = match (lhs.dtype, rhs.dtype) {
        (DType::BF16, DType::BF16) => sys::cudaDataType::CUDA_R_16BF,
        (DType::F32, DType::F32) => sys::cudaDataType::CUDA_R_32F,
        other => return Err((format!("dtypes {other:?}"), lhs, rhs)),
    };
    let (lhs, rhs) = (readable(lhs), readable(rhs));
    let (a, b) = (lhs.meta.shape().to_vec(), rhs.meta.shape().to_vec());
    let d = a.len();
    let (m, k, n) = (a[d - 2], a[d - 1], b[d - 1]);
    let batch: usize = a[..d - 2].iter().product();
    let (Some(l), Some(r)) = (gemm_layout(&a, lhs.meta.strides()), gemm_layout(&b, rhs.meta.strides())) else {
        unreachable!("readable() made both operands contiguous where needed")
    };
    let op = |l: &GemmLayout| if l.transposed { CUBLAS_OP_T } else { CUBLAS_OP_N };
    let (Ok(l_lead), Ok(r_lead)) = (i32::try_from(l.leading), i32::try_from(r.leading)) else {
        return Err(("leading dimension exceeds cuBLAS's i32".into(), lhs, rhs));
    };
    let dims = [m, k, n, batch].map(i32::try_from);
    let [Ok(m), Ok(k), Ok(n), Ok(batch)] = dims else {
        return Err((format!("dimensions {a:?} × {b:?} exceed cuBLAS's i32"), lhs, rhs));
    };
    let mut out_shape = a.clone();
    out_shape[d - 1] = n as usize;
    let out = empty_contiguous(&lhs, out_shape.into(), lhs.dtype);
    let ran = with_blas(lhs.device.index, |blas| {
        queue_behind_cubecl(&[&lhs, &rhs, &out], &blas.context, &blas.stream, |ptr, stream| {
            let [lhs_ptr, rhs_ptr, out_ptr] = [ptr[0], ptr[1], ptr[2]];
            let (alpha, beta) = (1.0f32, 0.0f32);
            // SAFETY: the handle is this thread's; the stream is live for the call (see
            // `queue_behind_cubecl`).
            unsafe { result::set_stream(*blas.blas.handle(), stream.cu_stream() as _) }
                .map_err(|e| format!("cublasSetStream: {e:?}"))?;
            // Row-major C = A·B is column-major Cᵀ = Bᵀ·Aᵀ: cuBLAS's first operand is rhs.
            // SAFETY: the product queues where `queue_behind_cubecl` says the three buffers
            // are written and kept; each holds the elements its shape and strides address
            // (checked by `gemm_layout`), and `out` is a fresh contiguous [batch.., m, n]
            // buffer nothing else holds.
            unsafe {
                result::gemm_strided_batched_ex(
                    *blas.blas.handle(),
                    op(&r),
                    op(&l),
                    n,
                    m,
                    k,
                    (&alpha as *const f32).cast(),
                    rhs_ptr as *const _,
                    data_type,
                    r_lead,
                    r.batch_stride as i64,
                    lhs_ptr as *const _,
                    data_type,
                    l_lead,
                    l.batch_stride as i64,
                    (&beta as *const f32).cast(),
                    out_ptr as *mut _,
                    data_type,
                    n,
                    m as i64 * n as i64,
                    batch,
                    sys::cublasComputeType_t::CUBLAS_COMPUTE_32F,
                    sys::cublasGemmAlgo_t::CUBLAS_GEMM_DEFAULT,
                )
            }
            .map_err(|e| format!("cublasGemmStridedBatchedEx: {e:?}"))
        })
    });
    match ran {
        Ok(()) => Ok(out),
        Err(why) => Err((why, lhs, rhs)),
    }
}

/// `t` itself when cuBLAS can read its layout, else a contiguous copy.
fn readable(t: CubeTensor<CudaRuntime>) -> CubeTensor<CudaRuntime> {
    if gemm_layout(t.meta.shape(), t.meta.strides()).is_some() { t } else { burn_cubecl::kernel::into_contiguous(t) }
}

struct Blas {
    ordinal: usize,
    context: Arc<CudaContext>,
    stream: Arc<CudaStream>,
    blas: CudaBlas,
}

thread_local! {
    /// One cuBLAS handle per thread and device: a handle is not meant to be shared by threads.
    static BLAS: RefCell<Option<Blas>> = const { RefCell::new(None) };
}

fn with_blas<T>(ordinal: usize, f: impl FnOnce(&Blas) -> Result<T, String>) -> Result<T, String> {
    BLAS.with_borrow_mut(|slot| {
        if slot.as_ref().is_none_or(|b| b.ordinal != ordinal) {
            // SAFETY: only asks the loader whether the library can be opened.
            if !unsafe { sys::is_culib_present() } {
                panic!(
                    "HYWORLD_MATMUL=cublas: no libcublas on the loader path; add the CUDA toolkit's \
                     lib64 (or the nvidia-cublas wheel's lib) to LD_LIBRARY_PATH, or unset the variable"
                );
            }
            let context = CudaContext::new(ordinal).map_err(|e| format!("CUDA context {ordinal}: {e:?}"))?;
            // The stream products take when their buffers are not all on cubecl's stream.
            let stream = context.new_stream().map_err(|e| format!("CUDA stream: {e:?}"))?;
            let blas = CudaBlas::new(stream.clone()).map_err(|e| format!("cuBLAS handle: {e:?}"))?;
            *slot = Some(Blas { ordinal, context, stream, blas });
        }
        let blas = slot.as_ref().expect("set above");
        // cubecl may have run its work on another thread; the context must be current on this one.
        blas.context.bind_to_thread().map_err(|e| format!("CUDA context: {e:?}"))?;
        f(blas)
    })
}
