//! The flash attention's dispatch: which cube backend a generic tensor is on (cuda bf16 / f32,
//! and with the `wgpu` feature burn's wgpu backend in f32, which Mesa's software Vulkan runs on
//! the CPU), and the variant `HYWORLD_ATTENTION` chose. The kernels are `flash.rs`.

use burn::backend::autodiff::Autodiff;
use burn::tensor::backend::Backend;
use burn::tensor::ops::{BoolTensor, FloatTensor};
use burn::tensor::{Bool, Tensor, TensorPrimitive};
use burn_cubecl::tensor::CubeTensor;
use burn_cubecl::{BoolElement, CubeBackend, CubeRuntime, FloatElement, IntElement};

use super::flash::{self, Variant};
#[cfg(feature = "wgpu")]
use crate::cuda::WgpuF32;
use crate::cuda::same;

/// The flash kernels `HYWORLD_ATTENTION` chose, read once per process; None keeps burn's.
fn attention_variant() -> Option<Variant> {
    static SELECTED: std::sync::OnceLock<Option<Variant>> = std::sync::OnceLock::new();
    *SELECTED.get_or_init(|| match super::attention_kernel_name().as_str() {
        "" | "burn" => None,
        "flash" => Some(Variant::Auto),
        "flash_plain" => Some(Variant::Plain),
        "flash_cmma" => Some(Variant::Cmma),
        other => panic!(
            "HYWORLD_ATTENTION={other}: expected flash, flash_plain or flash_cmma (trainer/src/model/kernels/flash_dispatch.rs)"
        ),
    })
}

pub fn flash_last_plan() -> Option<String> {
    flash::last_plan().map(|plan| {
        let rows = if plan.shuffles { "" } else { " shared-memory rows" };
        format!("{} {}x{} d{}{rows}", if plan.cmma { "cmma" } else { "plain" }, plan.br, plan.bc, plan.d)
    })
}

/// Once per process: why the flash kernels handed an attention back to burn's.
fn note_fallback(why: &str) {
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| {
        tracing::warn!(why, "HYWORLD_ATTENTION: the flash kernels cannot take this attention; burn's runs it")
    });
}

type FlashInputs<B> = (Tensor<B, 4>, Tensor<B, 4>, Tensor<B, 4>, Tensor<B, 3, Bool>);

/// The flash attention when B is a cube backend the build knows (cuda bf16 or f32; wgpu f32),
/// with or without autodiff, and `HYWORLD_ATTENTION` chose it; otherwise q, k, v back.
#[allow(clippy::type_complexity)]
pub fn flash_attention<B: Backend>(
    q: Tensor<B, 4>,
    k: Tensor<B, 4>,
    v: Tensor<B, 4>,
    mask: &Tensor<B, 3, Bool>,
) -> Result<Tensor<B, 4>, (Tensor<B, 4>, Tensor<B, 4>, Tensor<B, 4>)> {
    let Some(variant) = attention_variant() else {
        return Err((q, k, v));
    };
    let inputs: FlashInputs<B> = (q, k, v, mask.clone());
    #[cfg(feature = "cuda")]
    let inputs = {
        use crate::cuda::{CudaBf16, CudaF32};
        match flash_tracked::<CudaBf16, B>(inputs, variant)
            .or_else(|x| flash_tracked::<CudaF32, B>(x, variant))
            .or_else(|x| flash_untracked::<CudaBf16, B>(x, variant))
            .or_else(|x| flash_untracked::<CudaF32, B>(x, variant))
        {
            Ok(o) => return Ok(o),
            Err(inputs) => inputs,
        }
    };
    #[cfg(feature = "wgpu")]
    let inputs =
        match flash_tracked::<WgpuF32, B>(inputs, variant).or_else(|x| flash_untracked::<WgpuF32, B>(x, variant)) {
            Ok(o) => return Ok(o),
            Err(inputs) => inputs,
        };
    let (q, k, v, _) = inputs;
    Err((q, k, v))
}

/// A cube backend's flash attention, with and without autodiff.
trait FlashBackend: Backend {
    type Runtime: burn_cubecl::CubeRuntime;
    #[allow(clippy::type_complexity)]
    fn tracked(
        q: FloatTensor<Autodiff<Self>>,
        k: FloatTensor<Autodiff<Self>>,
        v: FloatTensor<Autodiff<Self>>,
        mask: CubeTensor<Self::Runtime>,
        variant: Variant,
    ) -> Result<FloatTensor<Autodiff<Self>>, (String, [FloatTensor<Autodiff<Self>>; 3])>;
    fn plain(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        mask: CubeTensor<Self::Runtime>,
        variant: Variant,
    ) -> Result<FloatTensor<Self>, (String, [FloatTensor<Self>; 3])>;
    fn bool_primitive(mask: BoolTensor<Self>) -> CubeTensor<Self::Runtime>;
}

impl<R: CubeRuntime, F: FloatElement, I: IntElement, BT: BoolElement> FlashBackend for CubeBackend<R, F, I, BT> {
    type Runtime = R;

    fn tracked(
        q: FloatTensor<Autodiff<Self>>,
        k: FloatTensor<Autodiff<Self>>,
        v: FloatTensor<Autodiff<Self>>,
        mask: CubeTensor<R>,
        variant: Variant,
    ) -> Result<FloatTensor<Autodiff<Self>>, (String, [FloatTensor<Autodiff<Self>>; 3])> {
        flash::attention_autodiff::<R, F, I, BT>(q, k, v, mask, variant)
    }

    fn plain(
        q: CubeTensor<R>,
        k: CubeTensor<R>,
        v: CubeTensor<R>,
        mask: CubeTensor<R>,
        variant: Variant,
    ) -> Result<CubeTensor<R>, (String, [CubeTensor<R>; 3])> {
        flash::attention_plain(q, k, v, mask, variant)
    }

    fn bool_primitive(mask: CubeTensor<R>) -> CubeTensor<R> {
        mask
    }
}

fn flash_tracked<C: FlashBackend, B: Backend>(
    inputs: FlashInputs<B>,
    variant: Variant,
) -> Result<Tensor<B, 4>, FlashInputs<B>> {
    let (q, k, v, mask): FlashInputs<Autodiff<C>> = same(inputs)?;
    let mask_primitive = C::bool_primitive(mask.clone().into_primitive());
    let float = |t: Tensor<Autodiff<C>, 4>| t.into_primitive().tensor();
    let wrap = |t| Tensor::<Autodiff<C>, 4>::from_primitive(TensorPrimitive::Float(t));
    match C::tracked(float(q), float(k), float(v), mask_primitive, variant) {
        Ok(o) => Ok(same(wrap(o)).ok().expect("B is Autodiff<C>")),
        Err((why, [q, k, v])) => {
            note_fallback(&why);
            Err(same((wrap(q), wrap(k), wrap(v), mask)).ok().expect("B is Autodiff<C>"))
        }
    }
}

fn flash_untracked<C: FlashBackend, B: Backend>(
    inputs: FlashInputs<B>,
    variant: Variant,
) -> Result<Tensor<B, 4>, FlashInputs<B>> {
    let (q, k, v, mask): FlashInputs<C> = same(inputs)?;
    let mask_primitive = C::bool_primitive(mask.clone().into_primitive());
    let float = |t: Tensor<C, 4>| t.into_primitive().tensor();
    let wrap = |t| Tensor::<C, 4>::from_primitive(TensorPrimitive::Float(t));
    match C::plain(float(q), float(k), float(v), mask_primitive, variant) {
        Ok(o) => Ok(same(wrap(o)).ok().expect("B is C")),
        Err((why, [q, k, v])) => {
            note_fallback(&why);
            Err(same((wrap(q), wrap(k), wrap(v), mask)).ok().expect("B is C"))
        }
    }
}
