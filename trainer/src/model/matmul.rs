//! The model's matrix products (projections, attention scores, attention-weighted values), in
//! one place so that the cuda build can choose their kernel.
//!
//! Without burn's `autotune` feature, burn-cubecl 0.21 runs every cuda matmul through cubek's
//! `Strategy::Auto` (SimpleCyclicCmma with its default blueprint): ~10× slower than cuBLAS on an
//! H100 for the trainer's GEMMs (docs/perf.md, round 9). Its autotune spends 10–25 s per shape at
//! every start (round 8). So a cuda build reads `HYWORLD_MATMUL=<kernel>` once and launches that
//! cubek kernel family itself, in the forward and in both products of the backward. A product
//! the chosen kernel cannot take falls back to burn's, and so does every product on the CPU
//! backend, which stays bit-identical.

use burn::nn::Linear;
use burn::tensor::{Tensor, backend::Backend};

/// `lhs · rhs` over the last two dimensions, batched over the rest.
pub fn matmul<B: Backend, const D: usize>(lhs: Tensor<B, D>, rhs: Tensor<B, D>) -> Tensor<B, D> {
    #[cfg(feature = "cuda")]
    let (lhs, rhs) = match cuda::matmul(lhs, rhs) {
        Ok(product) => return product,
        Err(operands) => operands,
    };
    lhs.matmul(rhs)
}

/// `linear` on the rows of x: [n, d_in] → [n, d_out].
pub fn linear<B: Backend>(linear: &Linear<B>, x: Tensor<B, 2>) -> Tensor<B, 2> {
    #[cfg(feature = "cuda")]
    if cuda::selected().is_some() {
        let y = matmul(x, linear.weight.val());
        return match &linear.bias {
            Some(bias) => y + bias.val().unsqueeze_dim(0),
            None => y,
        };
    }
    linear.forward(x)
}

/// The name of the kernel `HYWORLD_MATMUL` chose, `"burn"` when unset (burn's own choice).
pub fn kernel_name() -> String {
    std::env::var("HYWORLD_MATMUL").unwrap_or_else(|_| "burn".into())
}

#[cfg(feature = "cuda")]
mod cuda {
    use std::any::Any;

    use burn::backend::Cuda;
    use burn::backend::autodiff::checkpoint::base::Checkpointer;
    use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, binary};
    use burn::backend::autodiff::{Autodiff, NodeId};
    use burn::tensor::backend::Backend;
    use burn::tensor::ops::FloatTensor;
    use burn::tensor::{Tensor, TensorPrimitive, bf16};
    use burn_cubecl::kernel::matmul::init_matmul_output;
    use burn_cubecl::tensor::CubeTensor;
    use burn_cubecl::{BoolElement, CubeBackend, CubeRuntime, FloatElement, IntElement};
    use cubek::matmul::definition::{MatmulElems, MatmulGlobalElems};
    use cubek::matmul::launch::Strategy;
    use cubek::std::InputBinding;

    /// The cubek kernel `HYWORLD_MATMUL` names, read once per process.
    pub fn selected() -> Option<&'static Strategy> {
        use cubek::matmul::components::tile::TileMatmulKind::{Cmma, Mma};
        use cubek::matmul::routines::{
            BlueprintStrategy::Inferred, double_buffering::DoubleBufferingArgs,
            ordered_double_buffering::OrderedSelectionArgs, simple::SimpleArgs,
        };
        static SELECTED: std::sync::OnceLock<Option<Strategy>> = std::sync::OnceLock::new();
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
                Some(match name.as_str() {
                    "" | "burn" => return None,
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
                    other => panic!("HYWORLD_MATMUL={other}: no such matmul kernel (trainer/src/model/matmul.rs)"),
                })
            })
            .as_ref()
    }

    /// The product on the chosen kernel when B is a cuda backend and the operands' batch
    /// dimensions agree (a broadcast product stays burn's); otherwise the operands back.
    pub fn matmul<B: Backend, const D: usize>(
        lhs: Tensor<B, D>,
        rhs: Tensor<B, D>,
    ) -> Result<Tensor<B, D>, (Tensor<B, D>, Tensor<B, D>)> {
        let (l, r) = (lhs.dims(), rhs.dims());
        if selected().is_none() || l[..D - 2] != r[..D - 2] {
            return Err((lhs, rhs));
        }
        let operands = (lhs, rhs);
        let operands = match tracked::<B, Cuda<bf16, i32>, D>(operands) {
            Ok(out) => return Ok(out),
            Err(operands) => operands,
        };
        let operands = match tracked::<B, Cuda<f32, i32>, D>(operands) {
            Ok(out) => return Ok(out),
            Err(operands) => operands,
        };
        let operands = match untracked::<B, Cuda<bf16, i32>, D>(operands) {
            Ok(out) => return Ok(out),
            Err(operands) => operands,
        };
        untracked::<B, Cuda<f32, i32>, D>(operands)
    }

    type Operands<B, const D: usize> = (Tensor<B, D>, Tensor<B, D>);

    /// x as a U when T is U. The model code is generic over any backend; this is the one place
    /// that asks which backend it is, so that the model needs no cuda-only trait bound.
    fn same<T: 'static, U: 'static>(x: T) -> Result<U, T> {
        let boxed: Box<dyn Any> = Box::new(x);
        boxed.downcast::<U>().map(|u| *u).map_err(|b| *b.downcast::<T>().expect("a box of T"))
    }

    fn tracked<B: Backend, C: Backend, const D: usize>(
        (lhs, rhs): Operands<B, D>,
    ) -> Result<Tensor<B, D>, Operands<B, D>>
    where
        C: CubeOps,
    {
        let lhs = match same::<_, Tensor<Autodiff<C>, D>>(lhs) {
            Ok(lhs) => lhs,
            Err(lhs) => return Err((lhs, rhs)),
        };
        let rhs = same::<_, Tensor<Autodiff<C>, D>>(rhs).ok().expect("operands of one backend");
        let out = autodiff_matmul::<C>(lhs.into_primitive().tensor(), rhs.into_primitive().tensor());
        Ok(same(Tensor::<Autodiff<C>, D>::from_primitive(TensorPrimitive::Float(out))).ok().expect("B is Autodiff<C>"))
    }

    fn untracked<B: Backend, C: Backend, const D: usize>(
        (lhs, rhs): Operands<B, D>,
    ) -> Result<Tensor<B, D>, Operands<B, D>>
    where
        C: CubeOps,
    {
        let lhs = match same::<_, Tensor<C, D>>(lhs) {
            Ok(lhs) => lhs,
            Err(lhs) => return Err((lhs, rhs)),
        };
        let rhs = same::<_, Tensor<C, D>>(rhs).ok().expect("operands of one backend");
        let out = C::kernel_matmul(lhs.into_primitive().tensor(), rhs.into_primitive().tensor());
        Ok(same(Tensor::<C, D>::from_primitive(TensorPrimitive::Float(out))).ok().expect("B is C"))
    }

    /// A cube backend's matmul on the chosen kernel.
    pub trait CubeOps: Backend {
        fn kernel_matmul(lhs: FloatTensor<Self>, rhs: FloatTensor<Self>) -> FloatTensor<Self>;
    }

    impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> CubeOps for CubeBackend<R, F, I, BT> {
        fn kernel_matmul(lhs: CubeTensor<R>, rhs: CubeTensor<R>) -> CubeTensor<R> {
            let strategy = selected().expect("a kernel is chosen");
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
                    <Self as burn::tensor::ops::FloatTensorOps<Self>>::float_matmul(lhs, rhs)
                }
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

    fn autodiff_matmul<C: CubeOps>(
        lhs: FloatTensor<Autodiff<C>>,
        rhs: FloatTensor<Autodiff<C>>,
    ) -> FloatTensor<Autodiff<C>> {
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

#[cfg(test)]
mod tests {
    use burn::backend::NdArray;
    use burn::module::Param;
    use burn::tensor::{Tensor, TensorData};

    type B = NdArray<f32>;

    fn tensor<const D: usize>(values: &[f32], shape: [usize; D]) -> Tensor<B, D> {
        Tensor::from_data(TensorData::new(values.to_vec(), shape), &Default::default())
    }

    /// Batched products with strided (transposed) operands, as the attention takes them, and a
    /// linear with bias, against products worked by hand.
    #[test]
    fn products_match_hand_computed_ones() {
        let a = tensor(&[1., 2., 3., 4., 5., 6., 7., 8.], [2, 2, 2]);
        let b = tensor(&[1., 0., 2., 1., -1., 1., 0., 3.], [2, 2, 2]).swap_dims(1, 2);
        // batch 0: [[1,2],[3,4]]·[[1,2],[0,1]]; batch 1: [[5,6],[7,8]]·[[-1,0],[1,3]]
        let expected = [1., 4., 3., 10., 1., 18., 1., 24.];
        assert_eq!(super::matmul(a, b).into_data().to_vec::<f32>().unwrap(), expected);

        let mut linear = burn::nn::LinearConfig::new(2, 3).init::<B>(&Default::default());
        linear.weight = Param::from_tensor(tensor(&[1., 0., 2., -1., 1., 0.], [2, 3]));
        linear.bias = Some(Param::from_tensor(tensor(&[0.5, 0., -1.], [3])));
        let y = super::linear(&linear, tensor(&[1., 2., 3., -1.], [2, 2]));
        assert_eq!(y.into_data().to_vec::<f32>().unwrap(), [-0.5, 2., 1., 4.5, -1., 5.]);
    }
}
