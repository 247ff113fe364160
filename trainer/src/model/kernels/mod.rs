//! The model's heavy kernels, in one place so that the cuda build can choose them: the matrix
//! products (projections, attention scores, attention-weighted values) and the attention
//! softmax.
//!
//! - **Matmul.** Without burn's `autotune` feature, burn-cubecl 0.21 runs every cuda matmul
//!   through cubek's `Strategy::Auto` (SimpleCyclicCmma with its default blueprint): ~10× slower
//!   than cuBLAS on an H100 for the trainer's GEMMs (docs/perf.md, round 9), and its autotune
//!   spends 10–25 s per shape at every start (round 8). `HYWORLD_MATMUL=<kernel>` makes the cuda
//!   build launch that cubek kernel family itself, in the forward and in both products of the
//!   backward; a product the kernel cannot take falls back to burn's. `HYWORLD_MATMUL=cublas`
//!   hands the same products to cuBLAS by device address (`cublas.rs`).
//! - **Softmax.** burn composes it from max, sub, exp, sum and div, five passes over the
//!   b × h × s² scores whose two broadcast ones ran at a third of the copy bandwidth, and its
//!   autodiff keeps several of them for the backward. `HYWORLD_SOFTMAX=fused` runs one kernel
//!   forward and one backward (`y ⊙ (g − Σ g ⊙ y)`), keeping only the output.
//! - **Cross-entropy.** burn's log-softmax over the vocabulary widens the [tokens, vocab]
//!   logits to f32 and takes six passes, keeping several for the backward.
//!   `HYWORLD_CE=fused` reads them once forward and once backward (`ce_rows.rs`).
//!
//! - **Attention.** burn 0.21 has no fused attention backward, so `layers::attend` writes the
//!   b × h × sq × sk scores out, several times, and autodiff keeps them. `HYWORLD_ATTENTION=flash`
//!   runs FlashAttention-2 kernels instead (`flash.rs`, host side in `flash_plan.rs`): one
//!   autodiff node over q, k, v that keeps only o and the per-row log-sum-exp, grouped key/value
//!   heads read in place, any bool mask. `flash_plain` / `flash_cmma` force the kernels without
//!   / with matrix units (`flash` takes the matrix units where the dtype and device have them).
//!   `HYWORLD_FLASH_NVRTC=forward | backward | all` runs those passes of the matrix-unit plan
//!   as CUDA C compiled by NVRTC (`flash.cu` through `flash_nvrtc.rs`: bf16, head dim 64 or
//!   128; the FlashAttention-2 register layout the cube kernels cannot express).
//!
//! - **Elementwise.** RMSNorm, SwiGLU's silu(gate) ⊙ up and the rotate-half RoPE are burn
//!   compositions of five to eight ops each, most of them full passes over the activations
//!   with some kept for the backward. `HYWORLD_FUSED=norm,swiglu,rope` (or `all`)
//!   runs each as one kernel forward and one backward (`fused.rs`, any cube backend: cuda, and
//!   wgpu in the tests), keeping only what the backward reads: the norm its input and 1/rms
//!   per row, SwiGLU its inputs, RoPE the tables. The softmax and cross-entropy kernels run on
//!   wgpu too (their rows reduce through shared memory there).
//!
//! On the CPU backend, and on cuda without the variables, every op is burn's, bit for bit.

use burn::nn::{Embedding, Linear};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bool, Int, Tensor, backend::Backend};

use super::params::widen;

#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod ce_rows;
#[cfg(feature = "cuda")]
mod cublas;
#[cfg(feature = "cuda")]
mod cuda;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod flash;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod flash_dispatch;
#[cfg(feature = "cuda")]
mod flash_nvrtc;
#[cfg_attr(not(any(feature = "cuda", feature = "wgpu")), allow(dead_code))]
pub mod flash_plan;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod fused;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod fused_dispatch;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod fused_optim;
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
mod gemm_layout;
#[cfg(any(feature = "cuda", feature = "wgpu"))]
mod softmax_rows;

/// The widest address type any of the tensors needs (burn-cubecl's own rule, per tensor): what
/// every cube kernel here launches with.
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn address_type<R: burn_cubecl::CubeRuntime>(
    tensors: &[&burn_cubecl::tensor::CubeTensor<R>],
) -> cubecl::prelude::AddressType {
    tensors.iter().map(|t| t.required_address_type()).max().unwrap_or_default()
}

/// A fresh row-major [`shape`] tensor of `dtype` on `like`'s device, with no padding between
/// rows: every cube kernel here writes its outputs (and reads its scratch) by linear index.
/// burn-cubecl's `empty_device_dtype` takes cubecl's "optimized" layout, which on CUDA pads
/// each row of a tensor of rank ≥ 2 to an alignment (a [37, 300] bf16 tensor gets rows of 320);
/// linear writes into it land in the padding and the next rows (round 20 of docs/perf.md: the
/// fused norm, SwiGLU and cross-entropy gradients wrong at widths off a 128-byte multiple).
/// wgpu allocates contiguously, so the tests on lavapipe cannot see the difference.
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn empty_contiguous<R: burn_cubecl::CubeRuntime>(
    like: &burn_cubecl::tensor::CubeTensor<R>,
    shape: burn::tensor::Shape,
    dtype: burn::tensor::DType,
) -> burn_cubecl::tensor::CubeTensor<R> {
    burn_cubecl::ops::numeric::empty_device_contiguous_dtype(like.client.clone(), like.device.clone(), shape, dtype)
}

/// `t` in the float `dtype`, itself when it already is: an output gradient reaching a cube
/// kernel's autodiff node in another dtype than the node's input (a later op widened or
/// narrowed it).
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn cast_to<R, F, I, BT>(
    t: burn_cubecl::tensor::CubeTensor<R>,
    dtype: burn::tensor::DType,
) -> burn_cubecl::tensor::CubeTensor<R>
where
    R: burn_cubecl::CubeRuntime,
    F: burn_cubecl::FloatElement,
    I: burn_cubecl::IntElement,
    BT: burn_cubecl::BoolElement,
{
    use burn::tensor::ops::FloatTensorOps;
    if t.dtype == dtype { t } else { burn_cubecl::CubeBackend::<R, F, I, BT>::float_cast(t, dtype.into()) }
}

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
    if cuda::matmul_kernel().is_some() {
        let y = matmul(x, linear.weight.val());
        return match &linear.bias {
            Some(bias) => y + bias.val().unsqueeze_dim(0),
            None => y,
        };
    }
    linear.forward(x)
}

/// RMSNorm `x / √(mean(x²) + eps) · weight` over the last dimension (weight: [dim]).
pub fn rms_norm<B: Backend, const D: usize>(x: Tensor<B, D>, weight: Tensor<B, 1>, eps: f64) -> Tensor<B, D> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let (x, weight) = match fused_dispatch::rms_norm(x, weight, eps) {
        Ok(y) => return y,
        Err(inputs) => inputs,
    };
    burn_rms_norm(x, weight, eps)
}

/// [`rms_norm`] as burn's ops compose it: every CPU run, and the reference the fused kernel is
/// timed against.
pub fn burn_rms_norm<B: Backend, const D: usize>(x: Tensor<B, D>, weight: Tensor<B, 1>, eps: f64) -> Tensor<B, D> {
    let rms = (x.clone().powi_scalar(2).mean_dim(D - 1) + eps).sqrt();
    x / rms * weight.unsqueeze()
}

/// SwiGLU's `silu(gate) ⊙ up`.
pub fn swiglu<B: Backend, const D: usize>(gate: Tensor<B, D>, up: Tensor<B, D>) -> Tensor<B, D> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let (gate, up) = match fused_dispatch::swiglu(gate, up) {
        Ok(y) => return y,
        Err(inputs) => inputs,
    };
    burn_swiglu(gate, up)
}

/// [`swiglu`] as burn's ops compose it. SiLU is written gate / (1 + e^−gate): burn 0.21's
/// `silu` on ndarray evaluates the sigmoid in f32 even on an f64 backend, which breaks f64
/// finite-difference checks.
pub fn burn_swiglu<B: Backend, const D: usize>(gate: Tensor<B, D>, up: Tensor<B, D>) -> Tensor<B, D> {
    gate.clone() / (gate.neg().exp() + 1.0) * up
}

/// Rotate-half RoPE: `x ⊙ cos + [−x₂, x₁] ⊙ sin` over x [b, h, s, d] split into halves x₁, x₂,
/// with tables [1, 1, s, d] that repeat over the two halves.
pub fn rotate_half<B: Backend>(x: Tensor<B, 4>, cos: &Tensor<B, 4>, sin: &Tensor<B, 4>) -> Tensor<B, 4> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let x = match fused_dispatch::rotate_half(x, cos, sin) {
        Ok(y) => return y,
        Err(x) => x,
    };
    burn_rotate_half(x, cos, sin)
}

/// [`rotate_half`] as burn's ops compose it.
pub fn burn_rotate_half<B: Backend>(x: Tensor<B, 4>, cos: &Tensor<B, 4>, sin: &Tensor<B, 4>) -> Tensor<B, 4> {
    let [b, h, s, d] = x.dims();
    let half = d / 2;
    let first = x.clone().slice([0..b, 0..h, 0..s, 0..half]);
    let second = x.clone().slice([0..b, 0..h, 0..s, half..d]);
    let rotated = Tensor::cat(vec![second.neg(), first], 3);
    x * cos.clone() + rotated * sin.clone()
}

/// The token embedding: rows `ids` [b, s] of the table [vocab, d], as [b, s, d]. With
/// `HYWORLD_FUSED` naming `embed` on a cube backend, one node whose weight gradient takes one
/// unit per element (`fused.rs`); else burn's, whose backward (select_assign) takes one unit
/// per column over every token (6.7 ms of the bench step on an H100, round 23).
pub fn embedding<B: Backend>(table: &Embedding<B>, ids: Tensor<B, 2, Int>) -> Tensor<B, 3> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let ids = match fused_dispatch::embedding(table.weight.val(), ids) {
        Ok(y) => return y,
        Err(ids) => ids,
    };
    table.forward(ids)
}

/// Softmax along the last dimension.
pub fn softmax<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let x = match fused_dispatch::softmax(x) {
        Ok(y) => return y,
        Err(x) => x,
    };
    burn::tensor::activation::softmax(x, D - 1)
}

/// −log softmax(logits)[target] at every position, in f32 (bf16 logits are widened, as
/// autocast does). logits: [b, s, vocab], targets: [b, s].
pub fn token_cross_entropy<B: Backend>(logits: Tensor<B, 3>, targets: Tensor<B, 2, Int>) -> Tensor<B, 2> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    let (logits, targets) = match fused_dispatch::cross_entropy(logits, targets) {
        Ok(ce) => return ce,
        Err(inputs) => inputs,
    };
    burn_token_cross_entropy(logits, targets)
}

/// [`token_cross_entropy`] as burn's ops compose it: every CPU run, and the reference the
/// fused kernel is timed against.
pub fn burn_token_cross_entropy<B: Backend>(logits: Tensor<B, 3>, targets: Tensor<B, 2, Int>) -> Tensor<B, 2> {
    let [b, s, _] = logits.dims();
    log_softmax(widen(logits), 2).gather(2, targets.reshape([b, s, 1])).reshape([b, s]).neg()
}

/// The grouped-query attention softmax(q·kᵀ/√d, masked)·v on the flash kernels, when
/// `HYWORLD_ATTENTION` chose them, B is a cube backend the build knows (cuda; wgpu f32 with the
/// `wgpu` feature) and the kernels take the shapes; else the
/// inputs back (for `layers::attend`). q: [b, h, sq, d]; k, v: [b, kv, sk, d] with kv dividing h
/// (query head i reads key/value head i / (h / kv), as `layers::repeat_kv` lays them out);
/// mask: [b or 1, sq, sk], true = blocked.
#[allow(clippy::type_complexity)]
pub fn flash_attention<B: Backend>(
    q: Tensor<B, 4>,
    k: Tensor<B, 4>,
    v: Tensor<B, 4>,
    mask: &Tensor<B, 3, Bool>,
) -> Result<Tensor<B, 4>, (Tensor<B, 4>, Tensor<B, 4>, Tensor<B, 4>)> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return flash_dispatch::flash_attention(q, k, v, mask);
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    {
        let _ = mask;
        Err((q, k, v))
    }
}

/// The passes `HYWORLD_FUSED` names (comma-separated `norm`, `swiglu`, `rope`, `adamw`,
/// `grad_norm`, `embed`, or `all`): the kernels run them on cuda and wgpu, `hyworld plan` counts what
/// the norm and SwiGLU passes do not keep.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FusedPasses {
    pub norm: bool,
    pub swiglu: bool,
    pub rope: bool,
    /// The optimizer's AdamW update (`fused_optim.rs`).
    pub adamw: bool,
    /// The gradients' squared norm for the clip (`fused_optim.rs`).
    pub grad_norm: bool,
    /// The token embedding's weight gradient (`fused.rs`), one unit per element over the
    /// host-sorted tokens instead of burn's one unit per column.
    pub embed: bool,
}

impl FusedPasses {
    /// Parses the variable's value; the error names what it does not know.
    pub fn parse(value: &str) -> Result<Self, String> {
        let mut passes = FusedPasses::default();
        for name in value.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            match name {
                "norm" => passes.norm = true,
                "swiglu" => passes.swiglu = true,
                "rope" => passes.rope = true,
                "adamw" => passes.adamw = true,
                "grad_norm" => passes.grad_norm = true,
                "embed" => passes.embed = true,
                "all" => {
                    passes =
                        FusedPasses { norm: true, swiglu: true, rope: true, adamw: true, grad_norm: true, embed: true }
                }
                "burn" | "none" => {}
                other => {
                    return Err(format!(
                        "HYWORLD_FUSED: unknown pass {other:?} (expected norm, swiglu, rope, adamw, grad_norm, embed or all)"
                    ));
                }
            }
        }
        Ok(passes)
    }
}

/// One AdamW update's scalars in f32, as the fused update takes them (`optim.rs` makes them
/// from its f64 hyper-parameters): the gradient's scale (the clip), β₁ and 1 − β₁, β₂ and
/// 1 − β₂, the bias corrections 1 − β₁ᵗ and 1 − β₂ᵗ, ε, the learning rate, and what the
/// parameter is multiplied by before the step (1 − lr · wd when it decays, else 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWScalars {
    pub scale: f32,
    pub b1: f32,
    pub one_minus_b1: f32,
    pub b2: f32,
    pub one_minus_b2: f32,
    pub bias1: f32,
    pub bias2: f32,
    pub eps: f32,
    pub lr: f32,
    pub keep: f32,
}

/// One parameter's AdamW tensors: the f32 master, the gradient, the f32 moments.
pub type AdamWInputs<B> = (Tensor<B, 1>, Tensor<B, 1>, Tensor<B, 1>, Tensor<B, 1>);

/// What a fused AdamW update gives: the new master, exp_avg and exp_avg_sq (f32), and the
/// master rounded to the model's dtype when one was asked for.
pub type AdamWOutputs<B> = (Tensor<B, 1>, Tensor<B, 1>, Tensor<B, 1>, Option<Tensor<B, 1>>);

/// One parameter's AdamW update as one kernel (`HYWORLD_FUSED` naming `adamw`, on a cube
/// backend), the parameter rounded to `narrow` too when given; else the inputs back, for
/// burn's ops (every CPU run).
pub fn fused_adamw<B: Backend>(
    inputs: AdamWInputs<B>,
    scalars: &AdamWScalars,
    narrow: Option<burn::tensor::DType>,
) -> Result<AdamWOutputs<B>, AdamWInputs<B>> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return fused_dispatch::adamw(inputs, scalars, narrow);
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    {
        let _ = (scalars, narrow);
        Err(inputs)
    }
}

/// The gradients' Σ g² as f32 partial sums in one tensor, one kernel per gradient
/// (`HYWORLD_FUSED` naming `grad_norm`, on a cube backend): their total is the squared global
/// norm. None where burn's ops take it (every CPU run).
pub fn fused_squares<B: Backend>(grads: &[Tensor<B, 1>]) -> Option<Tensor<B, 1>> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return fused_dispatch::squares(grads);
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    {
        let _ = grads;
        None
    }
}

/// (parameters updated, gradients read for the norm) by the fused optimizer passes in this
/// process: what ran, since burn's ops take over off the cube backends. (0, 0) on the CPU.
pub fn fused_optimizer_calls() -> (u64, u64) {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return fused_dispatch::optimizer_calls();
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    (0, 0)
}

/// What `HYWORLD_ATTENTION` chose: `"burn"` (unset), `"flash"`, `"flash_plain"` or `"flash_cmma"`.
pub fn attention_kernel_name() -> String {
    std::env::var("HYWORLD_ATTENTION").unwrap_or_else(|_| "burn".into())
}

/// The tile plan the flash kernels last ran with (`"cmma 64x64 d64"`, …), or None when they have
/// not run in this process (CPU builds: never).
pub fn flash_last_plan() -> Option<String> {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return flash_dispatch::flash_last_plan();
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    None
}

/// The forward and backward calls the NVRTC flash kernels (`HYWORLD_FLASH_NVRTC`) took in this
/// process: what ran, since a shape they do not take falls back to the cube kernels. (0, 0)
/// off cuda.
pub fn flash_nvrtc_calls() -> (u64, u64) {
    #[cfg(feature = "cuda")]
    return flash_nvrtc::calls();
    #[cfg(not(feature = "cuda"))]
    (0, 0)
}

/// The name of the matmul kernel `HYWORLD_MATMUL` chose, `"burn"` when unset (burn's own).
pub fn matmul_kernel_name() -> String {
    std::env::var("HYWORLD_MATMUL").unwrap_or_else(|_| "burn".into())
}

/// `"fused"` when `HYWORLD_SOFTMAX=fused` chose the fused softmax kernels, else `"burn"`.
pub fn softmax_kernel_name() -> &'static str {
    fused_or_burn("HYWORLD_SOFTMAX")
}

/// `"fused"` when `HYWORLD_CE=fused` chose the fused cross-entropy kernels, else `"burn"`.
pub fn cross_entropy_kernel_name() -> &'static str {
    fused_or_burn("HYWORLD_CE")
}

/// How many times the fused embedding's weight gradient ran in this process (0 where burn's
/// did, every CPU run among them).
pub fn fused_embedding_backwards() -> u64 {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    return fused_dispatch::embedding_backwards();
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    0
}

/// What `HYWORLD_FUSED` named (`"norm,swiglu"`, `"all"`, …), `"burn"` when unset.
pub fn fused_kernel_names() -> String {
    std::env::var("HYWORLD_FUSED").ok().filter(|v| !v.is_empty()).unwrap_or_else(|| "burn".into())
}

fn fused_or_burn(variable: &str) -> &'static str {
    if std::env::var(variable).is_ok_and(|v| v == "fused") { "fused" } else { "burn" }
}

#[cfg(test)]
mod tests {
    use burn::backend::NdArray;
    use burn::module::Param;
    use burn::tensor::{Tensor, TensorData};

    type B = NdArray<f32>;

    #[test]
    fn the_variable_names_passes_and_refuses_unknown_ones() {
        use super::FusedPasses;
        assert_eq!(FusedPasses::parse("").unwrap(), FusedPasses::default());
        let norm_rope = FusedPasses { norm: true, rope: true, ..FusedPasses::default() };
        assert_eq!(FusedPasses::parse("norm, rope").unwrap(), norm_rope);
        let optimizer = FusedPasses { adamw: true, grad_norm: true, ..FusedPasses::default() };
        assert_eq!(FusedPasses::parse("adamw,grad_norm").unwrap(), optimizer);
        let all = FusedPasses { norm: true, swiglu: true, rope: true, adamw: true, grad_norm: true, embed: true };
        assert_eq!(FusedPasses::parse("all").unwrap(), all);
        let err = FusedPasses::parse("norm,gelu").unwrap_err();
        assert!(err.contains("\"gelu\""), "{err}");
    }

    fn tensor<const D: usize>(values: &[f32], shape: [usize; D]) -> Tensor<B, D> {
        Tensor::from_data(TensorData::new(values.to_vec(), shape), &Default::default())
    }

    /// The cube and CUDA kernels here write by linear index, so none may allocate through
    /// burn-cubecl's `empty_device_dtype`, which pads rows on CUDA (`empty_contiguous` says
    /// why). No test here runs CUDA's allocator, so this reads the kernels' sources.
    #[test]
    fn kernel_outputs_are_allocated_without_row_padding() {
        let sources = [
            ("ce_rows.rs", include_str!("ce_rows.rs")),
            ("cublas.rs", include_str!("cublas.rs")),
            ("flash.rs", include_str!("flash.rs")),
            ("flash_nvrtc.rs", include_str!("flash_nvrtc.rs")),
            ("fused.rs", include_str!("fused.rs")),
            ("fused_optim.rs", include_str!("fused_optim.rs")),
            ("softmax_rows.rs", include_str!("softmax_rows.rs")),
        ];
        for (name, source) in sources {
            for padded in ["empty_device_dtype", "empty_device::<", "client.empty_tensor("] {
                assert!(!source.contains(padded), "{name} allocates with {padded}: use empty_contiguous");
            }
        }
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
