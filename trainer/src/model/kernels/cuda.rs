//! The cuda side of the model's kernels: which concrete backend a generic tensor is on, the
//! chosen cubek or cuBLAS matmul, and its burn-autodiff node.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, binary};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::tensor::backend::Backend;
use burn::tensor::ops::{FloatTensor, FloatTensorOps};
use burn::tensor::{Tensor, TensorPrimitive};
use burn_cubecl::kernel::matmul::init_matmul_output;
use burn_cubecl::tensor::CubeTensor;
use burn_cubecl::{BoolElement, CubeBackend, CubeRuntime, FloatElement, IntElement};
use cubecl::cuda::CudaRuntime;
use cubek::matmul::definition::{MatmulElems, MatmulGlobalElems};
use cubek::matmul::launch::Strategy;
use cubek::std::InputBinding;

use super::cublas;
use crate::cuda::{CudaBf16, CudaF32, same};

/// Where the model's products run when `HYWORLD_MATMUL` names a kernel.
pub enum MatmulKernel {
    Cubek(Strategy),
    Cublas,
}

/// The kernel `HYWORLD_MATMUL` names, read once per process; `None` keeps burn's.
pub fn matmul_kernel() -> Option<&'static MatmulKernel> {
    use cubek::matmul::components::tile::TileMatmulKind::{Cmma, Mma};
    use cubek::matmul::routines::{
        BlueprintStrategy::Inferred, double_buffering::DoubleBufferingArgs,
        ordered_double_buffering::OrderedSelectionArgs, simple::SimpleArgs,
    };
    static SELECTED: std::sync::OnceLock<Option<MatmulKernel>> = std::sync::OnceLock::new();
    SELECTED
        .get_or_init(|| {
            let name = std::env::var("HYWORLD_MATMUL").ok()?;
            let simple = |tile_matmul, multi_rows| SimpleArgs { tile_matmul, multi_rows };
            let double = |tile_matmul, specialized| DoubleBufferingArgs { tile_matmul, specialized };
            let ordered = |tile_matmul, row_count| OrderedSelectionArgs {
                tile_matmul,
                partition_k: Some(2),
                row_count: Some(row_count),
                rows_per_plane: Some(2),
            };
            Some(MatmulKernel::Cubek(match name.as_str() {
                "" | "burn" => return None,
                "cublas" => return Some(MatmulKernel::Cublas),
                "auto" => Strategy::Auto,
                "simple_cmma" => Strategy::SimpleCyclicCmma(Inferred(simple(Cmma, false))),
                "simple_mma" => Strategy::SimpleCyclicMma(Inferred(simple(Mma, false))),
                "simple_mma_rows" => Strategy::SimpleCyclicMma(Inferred(simple(Mma, true))),
                "double_cmma" => Strategy::DoubleCyclicCmma(Inferred(double(Cmma, false))),
                "double_mma" => Strategy::DoubleCyclicMma(Inferred(double(Mma, false))),
                "double_mma_spec" => Strategy::DoubleCyclicMma(Inferred(double(Mma, true))),
                "ordered_mma_4" => Strategy::OrderedDoubleMma(Inferred(ordered(Mma, 4))),
                "ordered_mma_8" => Strategy::OrderedDoubleMma(Inferred(ordered(Mma, 8))),
                "specialized_mma" => Strategy::SpecializedCyclicMma(Inferred(().into())),
                "simple_tma_mma" => Strategy::SimpleTmaMma(Inferred(simple(Mma, false))),
                "specialized_tma_mma" => Strategy::SpecializedTmaMma(Inferred(().into())),
                other => panic!("HYWORLD_MATMUL={other}: no such matmul kernel (trainer/src/model/kernels/cuda.rs)"),
            }))
        })
        .as_ref()
}

/// The product on the chosen kernel when B is a cuda backend and the operands' batch
/// dimensions agree (a broadcast product stays burn's); otherwise the operands back.
pub fn matmul<B: Backend, const D: usize>(
    lhs: Tensor<B, D>,
    rhs: Tensor<B, D>,
) -> Result<Tensor<B, D>, (Tensor<B, D>, Tensor<B, D>)> {
    if matmul_kernel().is_none() || lhs.dims()[..D - 2] != rhs.dims()[..D - 2] {
        return Err((lhs, rhs));
    }
    on_cuda::<KernelMatmul, B, D, 2>([lhs, rhs]).map_err(|[lhs, rhs]| (lhs, rhs))
}

/// An op with a cube kernel, with and without autodiff.
trait KernelOp<const N: usize> {
    fn plain<C: CubeOps>(inputs: [FloatTensor<C>; N]) -> FloatTensor<C>;
    fn tracked<C: CubeOps>(inputs: [FloatTensor<Autodiff<C>>; N]) -> FloatTensor<Autodiff<C>>;
}

/// `Op` on the cuda backend B is (bf16 or f32, with or without autodiff), or the inputs back
/// when B is none of them. The model code is generic over any backend; this is the one place
/// that asks which backend it is, so that the model needs no cuda-only trait bound.
fn on_cuda<Op: KernelOp<N>, B: Backend, const D: usize, const N: usize>(
    inputs: [Tensor<B, D>; N],
) -> Result<Tensor<B, D>, [Tensor<B, D>; N]> {
    on::<Autodiff<CudaBf16>, B, D, N>(inputs, Op::tracked::<CudaBf16>)
        .or_else(|inputs| on::<Autodiff<CudaF32>, B, D, N>(inputs, Op::tracked::<CudaF32>))
        .or_else(|inputs| on::<CudaBf16, B, D, N>(inputs, Op::plain::<CudaBf16>))
        .or_else(|inputs| on::<CudaF32, B, D, N>(inputs, Op::plain::<CudaF32>))
}

fn on<X: Backend, B: Backend, const D: usize, const N: usize>(
    inputs: [Tensor<B, D>; N],
    op: fn([FloatTensor<X>; N]) -> FloatTensor<X>,
) -> Result<Tensor<B, D>, [Tensor<B, D>; N]> {
    let inputs: [Tensor<X, D>; N] = same(inputs)?;
    let out = op(inputs.map(|t| t.into_primitive().tensor()));
    Ok(same(Tensor::<X, D>::from_primitive(TensorPrimitive::Float(out))).ok().expect("B is X"))
}

/// A cube backend's kernels.
pub trait CubeOps: Backend {
    fn kernel_matmul(lhs: FloatTensor<Self>, rhs: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> CubeOps for CubeBackend<R, F, I, BT> {
    fn kernel_matmul(lhs: CubeTensor<R>, rhs: CubeTensor<R>) -> CubeTensor<R> {
        let strategy = match matmul_kernel().expect("a kernel is chosen") {
            MatmulKernel::Cubek(strategy) => strategy,
            MatmulKernel::Cublas => {
                return cublas_matmul(lhs, rhs).unwrap_or_else(|(lhs, rhs)| Self::float_matmul(lhs, rhs));
            }
        };
        let out = init_matmul_output(&lhs, &rhs, lhs.dtype);
        let mut dtypes = MatmulElems::from_globals(&MatmulGlobalElems {
            lhs: lhs.dtype.into(),
            rhs: rhs.dtype.into(),
            out: out.dtype.into(),
        });
        let launched = cubek::matmul::launch::launch_ref(
            strategy,
            &out.client,
            InputBinding::new(lhs.clone().binding(), lhs.dtype.into()),
            InputBinding::new(rhs.clone().binding(), rhs.dtype.into()),
            out.clone().binding(),
            &mut dtypes,
        );
        match launched {
            Ok(()) => out,
            Err(error) => {
                tracing::debug!(?error, "the chosen matmul kernel cannot take this product; burn's runs it");
                Self::float_matmul(lhs, rhs)
            }
        }
    }
}

/// The product on cuBLAS when R is CUDA's runtime, else the operands back for burn's.
fn cublas_matmul<R: CubeRuntime>(
    lhs: CubeTensor<R>,
    rhs: CubeTensor<R>,
) -> Result<CubeTensor<R>, (CubeTensor<R>, CubeTensor<R>)> {
    let back = |t: CubeTensor<CudaRuntime>| same::<_, CubeTensor<R>>(t).ok().expect("R is CudaRuntime");
    let lhs = match same::<_, CubeTensor<CudaRuntime>>(lhs) {
        Ok(lhs) => lhs,
        Err(lhs) => return Err((lhs, rhs)),
    };
    let rhs = same::<_, CubeTensor<CudaRuntime>>(rhs).ok().expect("lhs and rhs share R");
    match cublas::matmul(lhs, rhs) {
        Ok(out) => Ok(back(out)),
        Err((why, lhs, rhs)) => {
            tracing::debug!(why, "cuBLAS cannot take this product; burn's runs it");
            Err((back(lhs), back(rhs)))
        }
    }
}

/// burn-autodiff's matmul node with the chosen kernel: the same saved operands and the same
/// two backward products (grad · rhsᵀ, lhsᵀ · grad), none of them broadcast.
#[derive(Debug)]
struct KernelMatmul;

impl<C: CubeOps> Backward<C, 2> for KernelMatmul {
    type State = (Option<NodeId>, Option<NodeId>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let (lhs, rhs) = ops.state;
        let lhs: Option<FloatTensor<C>> = lhs.map(|id| checkpointer.retrieve_node_output(id));
        let rhs: Option<FloatTensor<C>> = rhs.map(|id| checkpointer.retrieve_node_output(id));
        binary::<C, _, _>(
            ops.parents,
            ops.node,
            grads,
            |grad| C::kernel_matmul(grad, C::float_transpose(rhs.expect("rhs saved for lhs's gradient"))),
            |grad| C::kernel_matmul(C::float_transpose(lhs.expect("lhs saved for rhs's gradient")), grad),
        );
    }
}

impl KernelOp<2> for KernelMatmul {
    fn plain<C: CubeOps>([lhs, rhs]: [FloatTensor<C>; 2]) -> FloatTensor<C> {
        C::kernel_matmul(lhs, rhs)
    }

    fn tracked<C: CubeOps>([lhs, rhs]: [FloatTensor<Autodiff<C>>; 2]) -> FloatTensor<Autodiff<C>> {
        let (lhs_tracked, rhs_tracked) = (lhs.is_tracked(), rhs.is_tracked());
        let prep = KernelMatmul.prepare::<NoCheckpointing>([lhs.node.clone(), rhs.node.clone()]);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let lhs_state = rhs_tracked.then(|| prep.checkpoint(&lhs));
                let rhs_state = lhs_tracked.then(|| prep.checkpoint(&rhs));
                prep.finish((lhs_state, rhs_state), C::kernel_matmul(lhs.primitive, rhs.primitive))
            }
            OpsKind::UnTracked(prep) => prep.finish(C::kernel_matmul(lhs.primitive, rhs.primitive)),
        }
    }
}
