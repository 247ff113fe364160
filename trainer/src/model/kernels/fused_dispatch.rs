//! The fused kernels' dispatch — the elementwise ones (`fused.rs`) and the optimizer's
//! (`fused_optim.rs`: AdamW and the gradient norm, on the plain backend), chosen by `HYWORLD_FUSED`,
//! the softmax (`softmax_rows.rs`, `HYWORLD_SOFTMAX=fused`) and the cross-entropy (`ce_rows.rs`,
//! `HYWORLD_CE=fused`): which cube backend a generic tensor is on (cuda bf16 / f32, wgpu f32
//! with the `wgpu` feature), and their burn-autodiff nodes, each keeping only what its backward
//! reads: the norm its input, weight and per-row 1/rms; SwiGLU its two inputs; RoPE nothing but
//! the tables; the embedding its ids, sorted on the host; the softmax its output; the
//! cross-entropy the logits, targets and each row's log-sum-exp.

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::tensor::backend::Backend;
use burn::tensor::ops::{FloatTensor, FloatTensorOps, IntTensor, ModuleOps};
use burn::tensor::{DType, Int, Tensor, TensorData, TensorPrimitive};
use burn_cubecl::tensor::CubeTensor;
use burn_cubecl::{BoolElement, CubeBackend, CubeRuntime, FloatElement, IntElement};

use super::{AdamWInputs, AdamWOutputs, AdamWScalars, FusedPasses, cast_to, ce_rows, fused, fused_optim, softmax_rows};
#[cfg(feature = "wgpu")]
use crate::cuda::WgpuF32;
use crate::cuda::same;
#[cfg(feature = "cuda")]
use crate::cuda::{CudaBf16, CudaF32};

/// What `HYWORLD_FUSED` chose, read once per process.
pub fn passes() -> FusedPasses {
    static SELECTED: std::sync::OnceLock<FusedPasses> = std::sync::OnceLock::new();
    *SELECTED.get_or_init(|| {
        FusedPasses::parse(&std::env::var("HYWORLD_FUSED").unwrap_or_default())
            .unwrap_or_else(|e| panic!("{e} (trainer/src/model/kernels/fused_dispatch.rs)"))
    })
}

/// Runs `$op::<X, …>` on the first backend X of the build that B is (autodiff first), returning
/// its output from the enclosing function; falls through with the inputs when B is none.
macro_rules! on_known_backend {
    ($op:ident, $inputs:expr, $($generic:tt),*) => {{
        let inputs = $inputs;
        #[cfg(feature = "cuda")]
        let inputs = match $op::<Autodiff<CudaBf16>, $($generic),*>(inputs)
            .or_else($op::<Autodiff<CudaF32>, $($generic),*>)
            .or_else($op::<CudaBf16, $($generic),*>)
            .or_else($op::<CudaF32, $($generic),*>)
        {
            Ok(out) => return Ok(out),
            Err(inputs) => inputs,
        };
        #[cfg(feature = "wgpu")]
        let inputs = match $op::<Autodiff<WgpuF32>, $($generic),*>(inputs).or_else($op::<WgpuF32, $($generic),*>) {
            Ok(out) => return Ok(out),
            Err(inputs) => inputs,
        };
        Err(inputs)
    }};
}

fn float<X: Backend, const D: usize>(t: Tensor<X, D>) -> FloatTensor<X> {
    t.into_primitive().tensor()
}

fn back<X: Backend, B: Backend, const D: usize>(t: FloatTensor<X>) -> Tensor<B, D> {
    same(Tensor::<X, D>::from_primitive(TensorPrimitive::Float(t))).ok().expect("B is X")
}

type NormInputs<B, const D: usize> = (Tensor<B, D>, Tensor<B, 1>, f64);

/// The fused RMSNorm of x over its last dimension when chosen and B is a known cube backend.
pub fn rms_norm<B: Backend, const D: usize>(
    x: Tensor<B, D>,
    weight: Tensor<B, 1>,
    eps: f64,
) -> Result<Tensor<B, D>, (Tensor<B, D>, Tensor<B, 1>)> {
    if !passes().norm || weight.dims()[0] != x.dims()[D - 1] || x.shape().num_elements() == 0 {
        return Err((x, weight));
    }
    let out: Result<_, NormInputs<B, D>> = (|| on_known_backend!(norm_on, (x, weight, eps), B, D))();
    out.map_err(|(x, w, _)| (x, w))
}

fn norm_on<X: Fused, B: Backend, const D: usize>(inputs: NormInputs<B, D>) -> Result<Tensor<B, D>, NormInputs<B, D>> {
    let (x, w, eps): NormInputs<X, D> = same(inputs)?;
    Ok(back::<X, B, D>(X::rms_norm(float(x), float(w), eps as f32)))
}

type PairInputs<B, const D: usize> = (Tensor<B, D>, Tensor<B, D>);

/// The fused silu(gate) ⊙ up when chosen and B is a known cube backend.
pub fn swiglu<B: Backend, const D: usize>(
    gate: Tensor<B, D>,
    up: Tensor<B, D>,
) -> Result<Tensor<B, D>, PairInputs<B, D>> {
    if !passes().swiglu || gate.dims() != up.dims() || gate.dtype() != up.dtype() || gate.shape().num_elements() == 0 {
        return Err((gate, up));
    }
    on_known_backend!(swiglu_on, (gate, up), B, D)
}

fn swiglu_on<X: Fused, B: Backend, const D: usize>(inputs: PairInputs<B, D>) -> Result<Tensor<B, D>, PairInputs<B, D>> {
    let (gate, up): PairInputs<X, D> = same(inputs)?;
    Ok(back::<X, B, D>(X::swiglu(float(gate), float(up))))
}

type RopeInputs<B> = (Tensor<B, 4>, Tensor<B, 4>, Tensor<B, 4>);

/// The fused rotate-half RoPE of x [b, h, s, d] with tables [1, 1, s, d] when chosen and B is
/// a known cube backend. The tables must repeat over the two halves of d (`RotaryHalf`'s do):
/// the backward is then the inverse rotation, which is what it computes.
pub fn rotate_half<B: Backend>(
    x: Tensor<B, 4>,
    cos: &Tensor<B, 4>,
    sin: &Tensor<B, 4>,
) -> Result<Tensor<B, 4>, Tensor<B, 4>> {
    let [_, _, s, d] = x.dims();
    if !passes().rope
        || d % 2 != 0
        || cos.dims() != [1, 1, s, d]
        || sin.dims() != cos.dims()
        || sin.dtype() != cos.dtype()
    {
        return Err(x);
    }
    let out: Result<_, RopeInputs<B>> = (|| on_known_backend!(rope_on, (x, cos.clone(), sin.clone()), B))();
    out.map_err(|(x, _, _)| x)
}

fn rope_on<X: Fused, B: Backend>(inputs: RopeInputs<B>) -> Result<Tensor<B, 4>, RopeInputs<B>> {
    let (x, cos, sin): RopeInputs<X> = same(inputs)?;
    Ok(back::<X, B, 4>(X::rotate_half(float(x), float(cos), float(sin))))
}

type EmbedInputs<B> = (Tensor<B, 2>, Tensor<B, 2, Int>);

/// Rows `ids` [b, s] of `weight` [vocab, d] as [b, s, d], as one node whose backward sums each
/// row's tokens in a fixed order with one unit per element of the weight's gradient, when
/// chosen and B is a known cube backend.
pub fn embedding<B: Backend>(weight: Tensor<B, 2>, ids: Tensor<B, 2, Int>) -> Result<Tensor<B, 3>, Tensor<B, 2, Int>> {
    if !passes().embed || ids.shape().num_elements() == 0 || weight.shape().num_elements() == 0 {
        return Err(ids);
    }
    let out: Result<_, EmbedInputs<B>> = (|| on_known_backend!(embed_on, (weight, ids), B))();
    out.map_err(|(_, ids)| ids)
}

fn embed_on<X: Fused, B: Backend>(inputs: EmbedInputs<B>) -> Result<Tensor<B, 3>, EmbedInputs<B>> {
    let (weight, ids): EmbedInputs<X> = same(inputs)?;
    Ok(back::<X, B, 3>(X::embed_rows(float(weight), ids.into_primitive())))
}

/// Weight gradients the fused embedding's backward computed, in this process.
static EMBEDDING_BACKWARDS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many times the fused embedding's backward ran (for `bench` to say what ran).
pub fn embedding_backwards() -> u64 {
    EMBEDDING_BACKWARDS.load(std::sync::atomic::Ordering::Relaxed)
}

/// The tokens of an embedding's ids sorted for its backward ([`fused::embedding_backward`]),
/// computed on the host from the ids, which the forward reads back once a step.
#[derive(Debug, PartialEq, Eq)]
pub(super) struct SortedTokens {
    /// The positions in id order (stable, so each id's run keeps the positions' order: the sums
    /// are the same on every run).
    pub perm: Vec<i32>,
    /// Where each run starts in `perm`, and its end.
    pub starts: Vec<i32>,
    /// 1 + the run of each vocabulary row (0: no token has that id).
    pub segment: Vec<i32>,
}

pub(super) fn sorted_tokens(ids: &[i64], vocab: usize) -> Result<SortedTokens, String> {
    let n = i32::try_from(ids.len()).map_err(|_| format!("{} tokens exceed i32", ids.len()))?;
    if let Some(bad) = ids.iter().find(|&&id| id < 0 || id as usize >= vocab) {
        return Err(format!("token id {bad} outside the vocabulary of {vocab}"));
    }
    let mut perm: Vec<i32> = (0..n).collect();
    perm.sort_by_key(|&p| ids[p as usize]);
    let (mut starts, mut segment) = (Vec::new(), vec![0i32; vocab]);
    for (k, &p) in perm.iter().enumerate() {
        let id = ids[p as usize] as usize;
        if segment[id] == 0 {
            starts.push(k as i32);
            segment[id] = starts.len() as i32;
        }
    }
    starts.push(n);
    Ok(SortedTokens { perm, starts, segment })
}

/// The fused softmax over the last dimension when `HYWORLD_SOFTMAX=fused` and B is a known cube
/// backend.
pub fn softmax<B: Backend, const D: usize>(x: Tensor<B, D>) -> Result<Tensor<B, D>, Tensor<B, D>> {
    static FUSED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if !*FUSED.get_or_init(|| super::softmax_kernel_name() == "fused") || x.shape().num_elements() == 0 {
        return Err(x);
    }
    on_known_backend!(softmax_on, x, B, D)
}

fn softmax_on<X: Fused, B: Backend, const D: usize>(x: Tensor<B, D>) -> Result<Tensor<B, D>, Tensor<B, D>> {
    let x: Tensor<X, D> = same(x)?;
    Ok(back::<X, B, D>(X::fused_softmax(float(x))))
}

type CeInputs<B> = (Tensor<B, 3>, Tensor<B, 2, Int>);

/// The fused token cross-entropy (f32, [b, s]) when `HYWORLD_CE=fused` and B is a known cube
/// backend.
pub fn cross_entropy<B: Backend>(
    logits: Tensor<B, 3>,
    targets: Tensor<B, 2, Int>,
) -> Result<Tensor<B, 2>, CeInputs<B>> {
    static FUSED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if !*FUSED.get_or_init(|| super::cross_entropy_kernel_name() == "fused") || logits.shape().num_elements() == 0 {
        return Err((logits, targets));
    }
    on_known_backend!(ce_on, (logits, targets), B)
}

fn ce_on<X: Fused, B: Backend>(inputs: CeInputs<B>) -> Result<Tensor<B, 2>, CeInputs<B>> {
    let (logits, targets): CeInputs<X> = same(inputs)?;
    Ok(back::<X, B, 2>(X::cross_entropy(float(logits), targets.into_primitive())))
}

/// Runs `$op::<X>` on the first plain (not autodiff) cube backend X of the build that B is,
/// returning its output from the enclosing function; falls through with the inputs when B is
/// none. The optimizer's passes work on the inner backend's tensors.
macro_rules! on_known_plain_backend {
    ($op:ident, $inputs:expr, $b:ty) => {{
        let inputs = $inputs;
        #[cfg(feature = "cuda")]
        let inputs = match $op::<CudaBf16, $b>(inputs).or_else($op::<CudaF32, $b>) {
            Ok(out) => return Ok(out),
            Err(inputs) => inputs,
        };
        #[cfg(feature = "wgpu")]
        let inputs = match $op::<WgpuF32, $b>(inputs) {
            Ok(out) => return Ok(out),
            Err(inputs) => inputs,
        };
        Err(inputs)
    }};
}

type AdamWCall<B> = (AdamWInputs<B>, AdamWScalars, Option<DType>);

/// Parameters the fused update took and gradients the fused norm read, in this process.
static OPTIMIZER_CALLS: [std::sync::atomic::AtomicU64; 2] =
    [std::sync::atomic::AtomicU64::new(0), std::sync::atomic::AtomicU64::new(0)];

/// (parameter updates, gradient norms' gradients) the fused optimizer passes ran.
pub fn optimizer_calls() -> (u64, u64) {
    let read = |i: usize| OPTIMIZER_CALLS[i].load(std::sync::atomic::Ordering::Relaxed);
    (read(0), read(1))
}

/// The fused AdamW update of one parameter when chosen and B is a known plain cube backend.
pub fn adamw<B: Backend>(
    inputs: AdamWInputs<B>,
    scalars: &AdamWScalars,
    narrow: Option<DType>,
) -> Result<AdamWOutputs<B>, AdamWInputs<B>> {
    if !passes().adamw {
        return Err(inputs);
    }
    let out: Result<_, AdamWCall<B>> = (|| on_known_plain_backend!(adamw_on, (inputs, *scalars, narrow), B))();
    if out.is_ok() {
        OPTIMIZER_CALLS[0].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    out.map_err(|(inputs, _, _)| inputs)
}

fn adamw_on<X: FusedOptim, B: Backend>(call: AdamWCall<B>) -> Result<AdamWOutputs<B>, AdamWCall<B>> {
    let ((master, grad, m, v), scalars, narrow): AdamWCall<X> = same(call)?;
    let (master, m, v, param) = X::adamw(float(master), float(grad), float(m), float(v), &scalars, narrow);
    Ok((back::<X, B, 1>(master), back::<X, B, 1>(m), back::<X, B, 1>(v), param.map(back::<X, B, 1>)))
}

/// The gradients' partial sums of squares, in one tensor, when chosen and B is a known plain
/// cube backend.
pub fn squares<B: Backend>(grads: &[Tensor<B, 1>]) -> Option<Tensor<B, 1>> {
    if !passes().grad_norm || grads.is_empty() {
        return None;
    }
    let out: Result<_, Vec<Tensor<B, 1>>> = (|| on_known_plain_backend!(squares_on, grads.to_vec(), B))();
    if out.is_ok() {
        OPTIMIZER_CALLS[1].fetch_add(grads.len() as u64, std::sync::atomic::Ordering::Relaxed);
    }
    out.ok()
}

fn squares_on<X: FusedOptim, B: Backend>(grads: Vec<Tensor<B, 1>>) -> Result<Tensor<B, 1>, Vec<Tensor<B, 1>>> {
    let grads: Vec<Tensor<X, 1>> = same(grads)?;
    let partial = X::squares(grads.into_iter().map(float).collect()).expect("at least one gradient");
    Ok(back::<X, B, 1>(partial))
}

/// A plain cube backend the optimizer's fused passes run on.
trait FusedOptim: Backend {
    fn adamw(
        master: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        exp_avg: FloatTensor<Self>,
        exp_avg_sq: FloatTensor<Self>,
        scalars: &AdamWScalars,
        narrow: Option<DType>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, Option<FloatTensor<Self>>);
    fn squares(grads: Vec<FloatTensor<Self>>) -> Option<FloatTensor<Self>>;
}

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> FusedOptim for Cube<R, F, I, BT> {
    fn adamw(
        master: CubeTensor<R>,
        grad: CubeTensor<R>,
        exp_avg: CubeTensor<R>,
        exp_avg_sq: CubeTensor<R>,
        scalars: &AdamWScalars,
        narrow: Option<DType>,
    ) -> (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>, Option<CubeTensor<R>>) {
        fused_optim::adamw(master, grad, exp_avg, exp_avg_sq, scalars, narrow)
    }

    fn squares(grads: Vec<CubeTensor<R>>) -> Option<CubeTensor<R>> {
        fused_optim::squares(grads)
    }
}

/// A backend the fused kernels run on: a cube backend as it is, or under autodiff as one node.
trait Fused: Backend {
    fn fused_softmax(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// Per-row cross-entropy (f32) of logits [.., vocab] at int targets [..].
    fn cross_entropy(logits: FloatTensor<Self>, targets: IntTensor<Self>) -> FloatTensor<Self>;
    fn rms_norm(x: FloatTensor<Self>, weight: FloatTensor<Self>, eps: f32) -> FloatTensor<Self>;
    fn swiglu(gate: FloatTensor<Self>, up: FloatTensor<Self>) -> FloatTensor<Self>;
    fn rotate_half(x: FloatTensor<Self>, cos: FloatTensor<Self>, sin: FloatTensor<Self>) -> FloatTensor<Self>;
    /// Rows `ids` [b, s] of weight [vocab, d], as [b, s, d] (burn's `embedding` with this
    /// module's backward).
    fn embed_rows(weight: FloatTensor<Self>, ids: IntTensor<Self>) -> FloatTensor<Self>;
}

type Cube<R, F, I, BT> = CubeBackend<R, F, I, BT>;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Fused for Cube<R, F, I, BT> {
    fn fused_softmax(x: CubeTensor<R>) -> CubeTensor<R> {
        softmax_rows::forward(x)
    }

    fn cross_entropy(logits: CubeTensor<R>, targets: CubeTensor<R>) -> CubeTensor<R> {
        ce_rows::forward(logits, targets).0
    }

    fn rms_norm(x: CubeTensor<R>, weight: CubeTensor<R>, eps: f32) -> CubeTensor<R> {
        fused::rms_norm(x, weight, eps).0
    }

    fn swiglu(gate: CubeTensor<R>, up: CubeTensor<R>) -> CubeTensor<R> {
        fused::swiglu(gate, up)
    }

    fn rotate_half(x: CubeTensor<R>, cos: CubeTensor<R>, sin: CubeTensor<R>) -> CubeTensor<R> {
        fused::rotate_half(x, cos, sin, 1.0)
    }

    fn embed_rows(weight: CubeTensor<R>, ids: CubeTensor<R>) -> CubeTensor<R> {
        <Self as ModuleOps<Self>>::embedding(weight, ids)
    }
}

/// Softmax as one node that keeps only its output y: the backward needs nothing else.
#[derive(Debug)]
struct FusedSoftmax;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 1> for FusedSoftmax {
    type State = CubeTensor<R>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let y = ops.state;
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), y.dtype);
        if let Some(node) = node_x {
            grads.register::<Cube<R, F, I, BT>>(node.id, softmax_rows::backward(y, grad));
        }
    }
}

/// The token cross-entropy as one node that keeps the logits, the targets and each row's
/// log-sum-exp: the backward recomputes softmax from them in the same pass that writes the
/// gradient.
#[derive(Debug)]
struct FusedCrossEntropy;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 1>
    for FusedCrossEntropy
{
    type State = (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_logits] = ops.parents;
        let (logits, targets, lse) = ops.state;
        // The loss is f32, so its gradient is too, unless a later op narrowed it.
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), DType::F32);
        if let Some(node) = node_logits {
            grads.register::<Cube<R, F, I, BT>>(node.id, ce_rows::backward(logits, targets, lse, grad));
        }
    }
}

/// RMSNorm as one node over (x, weight); it keeps x, weight and the per-row 1/rms.
#[derive(Debug)]
struct FusedRmsNorm;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 2> for FusedRmsNorm {
    type State = (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w] = ops.parents;
        let (x, weight, rstd) = ops.state;
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), x.dtype);
        let weight_dtype = weight.dtype;
        let (dx, partial) = fused::rms_norm_backward(x, weight, rstd, grad);
        if let Some(node) = node_x {
            grads.register::<Cube<R, F, I, BT>>(node.id, dx);
        }
        if let Some(node) = node_w {
            // The chunks' f32 sums, added up in f32, then in the weight's dtype.
            let cols = partial.meta.shape()[1];
            let summed = Cube::<R, F, I, BT>::float_sum_dim(partial, 0);
            let dw = Cube::<R, F, I, BT>::float_reshape(summed, burn::tensor::Shape::new([cols]));
            grads.register::<Cube<R, F, I, BT>>(node.id, cast_to::<R, F, I, BT>(dw, weight_dtype));
        }
    }
}

/// silu(gate) ⊙ up as one node over (gate, up), keeping both.
#[derive(Debug)]
struct FusedSwiglu;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 2> for FusedSwiglu {
    type State = (CubeTensor<R>, CubeTensor<R>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_gate, node_up] = ops.parents;
        let (gate, up) = ops.state;
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), gate.dtype);
        let (d_gate, d_up) = fused::swiglu_backward(gate, up, grad);
        for (node, g) in [(node_gate, d_gate), (node_up, d_up)] {
            if let Some(node) = node {
                grads.register::<Cube<R, F, I, BT>>(node.id, g);
            }
        }
    }
}

/// Rotate-half RoPE as one node over x, keeping the tables: its backward is the inverse
/// rotation of the output gradient.
#[derive(Debug)]
struct FusedRotateHalf;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 1>
    for FusedRotateHalf
{
    type State = (CubeTensor<R>, CubeTensor<R>, DType);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let (cos, sin, dtype) = ops.state;
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), dtype);
        if let Some(node) = node_x {
            grads.register::<Cube<R, F, I, BT>>(node.id, fused::rotate_half(grad, cos, sin, -1.0));
        }
    }
}

/// The token embedding as one node over the weight, keeping its ids sorted on the host
/// (`sorted_tokens`: positions, run starts, each row's run), the vocabulary and the dtype.
#[derive(Debug)]
struct FusedEmbedding;

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Backward<Cube<R, F, I, BT>, 1>
    for FusedEmbedding
{
    type State = (CubeTensor<R>, CubeTensor<R>, CubeTensor<R>, usize, DType);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_weight] = ops.parents;
        let (perm, starts, segment, vocab, dtype) = ops.state;
        let grad = cast_to::<R, F, I, BT>(grads.consume::<Cube<R, F, I, BT>>(&ops.node), dtype);
        if let Some(node) = node_weight {
            grads.register::<Cube<R, F, I, BT>>(node.id, fused::embedding_backward(grad, perm, starts, segment, vocab));
            EMBEDDING_BACKWARDS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> Fused for Autodiff<Cube<R, F, I, BT>> {
    fn fused_softmax(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let prep = <FusedSoftmax as Backward<Cube<R, F, I, BT>, 1>>::prepare::<NoCheckpointing>(
            FusedSoftmax,
            [x.node.clone()],
        );
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = softmax_rows::forward(x.primitive);
                prep.finish(y.clone(), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(softmax_rows::forward(x.primitive)),
        }
    }

    fn cross_entropy(logits: FloatTensor<Self>, targets: CubeTensor<R>) -> FloatTensor<Self> {
        let prep = <FusedCrossEntropy as Backward<Cube<R, F, I, BT>, 1>>::prepare::<NoCheckpointing>(
            FusedCrossEntropy,
            [logits.node.clone()],
        );
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (loss, lse) = ce_rows::forward(logits.primitive.clone(), targets.clone());
                prep.finish((logits.primitive, targets, lse), loss)
            }
            OpsKind::UnTracked(prep) => prep.finish(ce_rows::forward(logits.primitive, targets).0),
        }
    }

    fn rms_norm(x: FloatTensor<Self>, weight: FloatTensor<Self>, eps: f32) -> FloatTensor<Self> {
        let prep = <FusedRmsNorm as Backward<Cube<R, F, I, BT>, 2>>::prepare::<NoCheckpointing>(
            FusedRmsNorm,
            [x.node.clone(), weight.node.clone()],
        );
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (y, rstd) = fused::rms_norm(x.primitive.clone(), weight.primitive.clone(), eps);
                prep.finish((x.primitive, weight.primitive, rstd), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(fused::rms_norm(x.primitive, weight.primitive, eps).0),
        }
    }

    fn swiglu(gate: FloatTensor<Self>, up: FloatTensor<Self>) -> FloatTensor<Self> {
        let prep = <FusedSwiglu as Backward<Cube<R, F, I, BT>, 2>>::prepare::<NoCheckpointing>(
            FusedSwiglu,
            [gate.node.clone(), up.node.clone()],
        );
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = fused::swiglu(gate.primitive.clone(), up.primitive.clone());
                prep.finish((gate.primitive, up.primitive), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(fused::swiglu(gate.primitive, up.primitive)),
        }
    }

    fn rotate_half(x: FloatTensor<Self>, cos: FloatTensor<Self>, sin: FloatTensor<Self>) -> FloatTensor<Self> {
        let prep = <FusedRotateHalf as Backward<Cube<R, F, I, BT>, 1>>::prepare::<NoCheckpointing>(
            FusedRotateHalf,
            [x.node.clone()],
        );
        let (cos, sin) = (cos.primitive, sin.primitive);
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let dtype = x.primitive.dtype;
                let out = fused::rotate_half(x.primitive, cos.clone(), sin.clone(), 1.0);
                prep.finish((cos, sin, dtype), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(fused::rotate_half(x.primitive, cos, sin, 1.0)),
        }
    }

    fn embed_rows(weight: FloatTensor<Self>, ids: CubeTensor<R>) -> FloatTensor<Self> {
        let prep = <FusedEmbedding as Backward<Cube<R, F, I, BT>, 1>>::prepare::<NoCheckpointing>(
            FusedEmbedding,
            [weight.node.clone()],
        );
        let lookup = |w| <Cube<R, F, I, BT> as ModuleOps<Cube<R, F, I, BT>>>::embedding(w, ids.clone());
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (vocab, dtype) = (weight.primitive.meta.shape()[0], weight.primitive.dtype);
                let host = Tensor::<Cube<R, F, I, BT>, 2, Int>::from_primitive(ids.clone());
                let device = host.device();
                let ids: Vec<i64> = host.into_data().iter::<i64>().collect();
                let SortedTokens { perm, starts, segment } =
                    sorted_tokens(&ids, vocab).unwrap_or_else(|e| panic!("embedding: {e}"));
                let upload = |v: Vec<i32>| {
                    let len = v.len();
                    Tensor::<Cube<R, F, I, BT>, 1, Int>::from_data(TensorData::new(v, [len]), &device).into_primitive()
                };
                let out = lookup(weight.primitive);
                prep.finish((upload(perm), upload(starts), upload(segment), vocab, dtype), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(lookup(weight.primitive)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::sorted_tokens;

    #[test]
    fn sorted_tokens_keep_each_ids_positions_in_order_and_name_bad_ids() {
        // ids by position: 3 1 3 0 1 3; vocabulary 5 (rows 2 and 4 untouched).
        let sorted = sorted_tokens(&[3, 1, 3, 0, 1, 3], 5).unwrap();
        assert_eq!(sorted.perm, [3, 1, 4, 0, 2, 5]);
        assert_eq!(sorted.starts, [0, 1, 3, 6]);
        assert_eq!(sorted.segment, [1, 2, 0, 3, 0]);
        let err = sorted_tokens(&[0, 5], 5).unwrap_err();
        assert!(err.contains("token id 5") && err.contains("vocabulary of 5"), "{err}");
        assert!(sorted_tokens(&[-1], 5).is_err());
    }
}
