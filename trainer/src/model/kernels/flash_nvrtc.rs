//! The flash kernels as CUDA C through NVRTC (`flash.cu`), for bf16 at head dim 64 and 128 on
//! cuda, chosen with `HYWORLD_FLASH_NVRTC=forward | backward | all` beside
//! `HYWORLD_ATTENTION=flash`: the forward writes the same o and lse as `flash.rs`'s, the
//! backward the same dq, dk, dv from the same lse and D, so either side can be swapped alone
//! and the autodiff node is unchanged. Why a second set: cubecl's matrix-unit fragments hide
//! their lane layout, so its kernels stage every score tile through shared memory; the CUDA C
//! form keeps a warp's rows in registers (the FlashAttention-2 layout).
//! `tests/reference/flash_emulated.cpp` runs `flash.cu` on the host against an f64 reference.
//!
//! Like the cuBLAS products (`cublas.rs`), the kernels queue on cubecl's own stream, behind the
//! kernels that wrote their inputs (`cuda::queue_behind_cubecl`): no host wait. Any shape or
//! layout the kernels do not take is an `Err` naming why; the caller then runs the cube kernels.

use std::cell::RefCell;
use std::sync::Arc;

use burn::tensor::DType;
use burn_cubecl::CubeRuntime;
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::CudaRuntime;
use cudarc::driver::sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES;
use cudarc::driver::{CudaContext, CudaFunction, CudaStream, LaunchArgs, LaunchConfig, PushKernelArg};
use cudarc::nvrtc::{CompileOptions, compile_ptx_with_opts};

use super::flash_plan::{FlashPlan, NVRTC_HEAD_DIMS, NvrtcRows, TILE_BLOCKED, TILE_MIXED};
use crate::cuda::{queue_behind_cubecl, same};

const SOURCE: &str = include_str!("flash.cu");
/// The tile classes' tile (query rows and keys; the forward's and dQ's cubes take whole
/// multiples of it, `NvrtcRows`) and units per cube (4 warps).
const TILE: usize = 64;
const UNITS: u32 = 128;

/// Which passes `HYWORLD_FLASH_NVRTC` gives to these kernels (read once per process).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Passes {
    forward: bool,
    backward: bool,
}

fn passes() -> Passes {
    static SELECTED: std::sync::OnceLock<Passes> = std::sync::OnceLock::new();
    *SELECTED.get_or_init(|| {
        let (forward, backward) = match std::env::var("HYWORLD_FLASH_NVRTC").as_deref() {
            Ok("forward") => (true, false),
            Ok("backward") => (false, true),
            Ok("all") => (true, true),
            Ok("" | "none") | Err(_) => (false, false),
            Ok(other) => panic!(
                "HYWORLD_FLASH_NVRTC={other}: expected forward, backward, all or none (trainer/src/model/kernels/flash_nvrtc.rs)"
            ),
        };
        Passes { forward, backward }
    })
}

/// Whether the forward runs here.
pub fn forward_selected() -> bool {
    passes().forward
}

/// Whether the backward runs here.
pub fn backward_selected() -> bool {
    passes().backward
}

/// Calls these kernels took (forward, backward), for `bench` to say what ran.
static CALLS: [std::sync::atomic::AtomicU64; 2] = [const { std::sync::atomic::AtomicU64::new(0) }; 2];

/// The forward and backward calls these kernels took in this process.
pub fn calls() -> (u64, u64) {
    use std::sync::atomic::Ordering::Relaxed;
    (CALLS[0].load(Relaxed), CALLS[1].load(Relaxed))
}

fn count(pass: usize) {
    CALLS[pass].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
}

/// Warns once per reason that the cube kernels run instead.
pub fn note_fallback(why: &str) {
    static SEEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    if !seen.iter().any(|s| s == why) {
        tracing::warn!(why, "HYWORLD_FLASH_NVRTC: the cube kernels run this attention");
        seen.push(why.to_string());
    }
}

/// The shapes every kernel launch needs, checked.
struct Dims {
    b: usize,
    heads: usize,
    kv_heads: usize,
    /// heads, kv_heads, sq, sk, nqt, nkt, classes batched (the kernels' int arguments).
    ints: [i32; 7],
    /// 64 or 128 (`NVRTC_HEAD_DIMS`).
    head_dim: usize,
    scale: f32,
    mask_strides: [i64; 3],
    mask_bytes: i32,
}

fn dims<R: CubeRuntime>(
    q: &CubeTensor<R>,
    k: &CubeTensor<R>,
    mask: &CubeTensor<R>,
    classes: &CubeTensor<R>,
    plan: &FlashPlan,
) -> Result<Dims, String> {
    if (plan.br, plan.bc) != (TILE, TILE) {
        return Err(format!("plan tiles {}×{} (the tile classes must be {TILE}×{TILE})", plan.br, plan.bc));
    }
    let (qd, kd) = (q.meta.shape(), k.meta.shape());
    let (b, heads, sq, d) = (qd[0], qd[1], qd[2], qd[3]);
    let (kv_heads, sk) = (kd[1], kd[2]);
    head_dim_taken(d)?;
    let ms = mask.meta.strides();
    let mask_strides = [if mask.meta.shape()[0] > 1 { ms[0] as i64 } else { 0 }, ms[1] as i64, ms[2] as i64];
    let mask_bytes = mask.dtype.size() as i32;
    if !matches!(mask_bytes, 1 | 4) {
        return Err(format!("mask dtype {:?}", mask.dtype));
    }
    let cd = classes.meta.shape();
    let (nqt, nkt) = (cd[1], cd[2]);
    if nqt != sq.div_ceil(TILE) || nkt != sk.div_ceil(TILE) {
        return Err(format!("tile classes {cd:?} for sq {sq}, sk {sk}"));
    }
    let ints =
        [to_i32(heads)?, to_i32(kv_heads)?, to_i32(sq)?, to_i32(sk)?, to_i32(nqt)?, to_i32(nkt)?, i32::from(cd[0] > 1)];
    Ok(Dims { b, heads, kv_heads, ints, head_dim: d, scale: 1.0 / (d as f32).sqrt(), mask_strides, mask_bytes })
}

impl Dims {
    fn wide(&self) -> bool {
        self.head_dim == 128
    }

    fn sq(&self) -> usize {
        self.ints[2] as usize
    }
}

/// Whether the kernels are built for head dim `d`.
fn head_dim_taken(d: usize) -> Result<(), String> {
    if NVRTC_HEAD_DIMS.contains(&d) { Ok(()) } else { Err(format!("head dim {d} (64 or 128)")) }
}

/// A dimension as the kernels' int argument.
fn to_i32(x: usize) -> Result<i32, String> {
    i32::try_from(x).map_err(|_| format!("dimension {x} exceeds i32"))
}

/// A cuda tensor's first three strides, when it is bf16 with its last stride 1 and the others
/// multiples of `align` (the kernels read pairs of bf16 as one word, tile rows as 16 bytes).
fn strides<R: CubeRuntime>(t: &CubeTensor<R>, align: usize, name: &str) -> Result<[i64; 3], String> {
    if t.dtype != DType::BF16 {
        return Err(format!("{name} dtype {:?} (bf16 only)", t.dtype));
    }
    let s = t.meta.strides();
    if s[3] != 1 || s[..3].iter().any(|x| x % align != 0) {
        return Err(format!("{name} strides {s:?} (last 1, the rest multiples of {align})"));
    }
    Ok([s[0] as i64, s[1] as i64, s[2] as i64])
}

/// Fills `out` and `lse` (allocated as the cube forward does) from q, k, v, the mask and its
/// tile classes; or says why this kernel cannot.
#[allow(clippy::too_many_arguments)]
pub fn forward<R: CubeRuntime>(
    q: &CubeTensor<R>,
    k: &CubeTensor<R>,
    v: &CubeTensor<R>,
    mask: &CubeTensor<R>,
    classes: &CubeTensor<R>,
    out: &CubeTensor<R>,
    lse: &CubeTensor<R>,
    plan: &FlashPlan,
) -> Result<(), String> {
    let dims = dims(q, k, mask, classes, plan)?;
    let s = [strides(q, 8, "q")?, strides(k, 8, "k")?, strides(v, 8, "v")?, strides(out, 2, "out")?];
    let d = dims.head_dim;
    let grid = (dims.sq().div_ceil(NvrtcRows::for_head_dim(d).forward) as u32, dims.heads as u32, dims.b as u32);
    let shared = NvrtcRows::for_head_dim(d).shared_bytes(d).forward as u32;
    run(&[q, k, v, mask, classes, out, lse], |kernels, ptr, stream| {
        aligned(&ptr[..3], ["q", "k", "v"])?;
        let f = if dims.wide() { &kernels.forward_d128 } else { &kernels.forward_d64 };
        let mut launch = stream.launch_builder(f);
        push(&mut launch, ptr, &dims, &s);
        let cfg = LaunchConfig { grid_dim: grid, block_dim: (UNITS, 1, 1), shared_mem_bytes: shared };
        // SAFETY: `run` queues the kernel where the buffers are written and kept (see
        // `queue_behind_cubecl`); it reads q, k, v at the strides checked above (rows below
        // sq / sk only), the mask and classes within their shapes, and writes out and lse,
        // fresh [b, heads, sq, d] and [b, heads, sq] buffers nothing else holds.
        unsafe { launch.launch(cfg) }.map(|_| ()).map_err(|e| format!("launch flash_forward: {e:?}"))
    })?;
    count(0);
    Ok(())
}

/// Fills `delta` (f32 [b, heads, sq], dense) with D = rowsum(dO ⊙ O) of the forward's output
/// `o` and its gradient `grad`; or says why this kernel cannot.
pub fn delta<R: CubeRuntime>(o: &CubeTensor<R>, grad: &CubeTensor<R>, delta: &CubeTensor<R>) -> Result<(), String> {
    let shape = o.meta.shape();
    let (b, heads, sq, d) = (shape[0], shape[1], shape[2], shape[3]);
    head_dim_taken(d)?;
    let (os, gs) = (strides(o, 8, "o")?, strides(grad, 8, "output gradient")?);
    let ints = [to_i32(b)?, to_i32(heads)?, to_i32(sq)?];
    let rows_per_cube = UNITS as usize / (d / 8);
    let cubes = u32::try_from((b * heads * sq).div_ceil(rows_per_cube)).map_err(|_| "too many rows".to_string())?;
    run(&[o, grad, delta], |kernels, ptr, stream| {
        aligned(&ptr[..2], ["o", "output gradient"])?;
        let f = if d == 128 { &kernels.delta_d128 } else { &kernels.delta_d64 };
        let mut launch = stream.launch_builder(f);
        for p in ptr {
            launch.arg(p);
        }
        for x in &ints {
            launch.arg(x);
        }
        for x in os.iter().chain(&gs) {
            launch.arg(x);
        }
        let cfg = LaunchConfig { grid_dim: (cubes, 1, 1), block_dim: (UNITS, 1, 1), shared_mem_bytes: 0 };
        // SAFETY: as the forward's: o and grad read at the checked strides within their shapes,
        // delta a fresh dense [b, heads, sq] f32 buffer only this kernel writes.
        unsafe { launch.launch(cfg) }.map(|_| ()).map_err(|e| format!("launch flash_delta: {e:?}"))
    })
}

/// Fills `dq`, `dk`, `dv` (allocated as the cube backward does) from the forward's inputs, the
/// output gradient `grad`, lse and D = rowsum(dO ⊙ O); or says why these kernels cannot.
#[allow(clippy::too_many_arguments)]
pub fn backward<R: CubeRuntime>(
    q: &CubeTensor<R>,
    k: &CubeTensor<R>,
    v: &CubeTensor<R>,
    grad: &CubeTensor<R>,
    lse: &CubeTensor<R>,
    delta: &CubeTensor<R>,
    mask: &CubeTensor<R>,
    classes: &CubeTensor<R>,
    [dq, dk, dv]: [&CubeTensor<R>; 3],
    plan: &FlashPlan,
) -> Result<(), String> {
    let dims = dims(q, k, mask, classes, plan)?;
    let (qs, ks, vs, gs) =
        (strides(q, 8, "q")?, strides(k, 8, "k")?, strides(v, 8, "v")?, strides(grad, 8, "output gradient")?);
    let (dqs, dks, dvs) = (strides(dq, 2, "dq")?, strides(dk, 2, "dk")?, strides(dv, 2, "dv")?);
    let d = dims.head_dim;
    let shared = NvrtcRows::for_head_dim(d).shared_bytes(d);
    let dq_cubes = dims.sq().div_ceil(NvrtcRows::for_head_dim(d).dq) as u32;
    run(&[q, k, v, grad, lse, delta, mask, classes, dq, dk, dv], |kernels, ptr, stream| {
        aligned(&ptr[..4], ["q", "k", "v", "output gradient"])?;
        let (dq_f, dkv_f) =
            if dims.wide() { (&kernels.dq_d128, &kernels.dkv_d128) } else { (&kernels.dq_d64, &kernels.dkv_d64) };
        // The kernels' pointer and stride arguments (the launches read them where they lie).
        let dq_ptr = [ptr[0], ptr[1], ptr[2], ptr[3], ptr[4], ptr[5], ptr[6], ptr[7], ptr[8]];
        let dkv_ptr = [ptr[0], ptr[1], ptr[2], ptr[3], ptr[4], ptr[5], ptr[6], ptr[7], ptr[9], ptr[10]];
        let (dq_strides, dkv_strides) = ([qs, ks, vs, gs, dqs], [qs, ks, vs, gs, dks, dvs]);
        // dq: q k v grad lse delta mask classes dq.
        let mut launch = stream.launch_builder(dq_f);
        push(&mut launch, &dq_ptr, &dims, &dq_strides);
        let cfg = LaunchConfig {
            grid_dim: (dq_cubes, dims.heads as u32, dims.b as u32),
            block_dim: (UNITS, 1, 1),
            shared_mem_bytes: shared.dq as u32,
        };
        // SAFETY: as the forward's: inputs read at the checked strides within their shapes, dq a
        // fresh [b, heads, sq, d] buffer only this kernel writes.
        unsafe { launch.launch(cfg) }.map_err(|e| format!("launch flash_dq: {e:?}"))?;
        // dk, dv: q k v grad lse delta mask classes dk dv.
        let mut launch = stream.launch_builder(dkv_f);
        push(&mut launch, &dkv_ptr, &dims, &dkv_strides);
        let cfg = LaunchConfig {
            grid_dim: (dims.ints[5] as u32, dims.kv_heads as u32, dims.b as u32),
            block_dim: (UNITS, 1, 1),
            shared_mem_bytes: shared.dkv as u32,
        };
        // SAFETY: the same, dk and dv fresh [b, kv_heads, sk, d] buffers; the dynamic shared
        // memory is what the kernels lay their tiles in (NvrtcRows::shared_bytes).
        unsafe { launch.launch(cfg) }.map(|_| ()).map_err(|e| format!("launch flash_dkv: {e:?}"))
    })?;
    count(1);
    Ok(())
}

/// Whether the operands the kernels copy by 16-byte cp.async start on a 16-byte boundary (a
/// view into a buffer may not).
fn aligned<const N: usize>(ptr: &[u64], names: [&str; N]) -> Result<(), String> {
    match ptr.iter().zip(names).find(|(p, _)| *p % 16 != 0) {
        Some((p, name)) => Err(format!("{name} starts at {p:#x}, not on 16 bytes")),
        None => Ok(()),
    }
}

/// The kernels' arguments after the buffer pointers: the int dims, then each tensor's three
/// strides in order, the mask's strides and element size, and the scale.
fn push<'a>(launch: &mut LaunchArgs<'a>, ptr: &'a [u64], dims: &'a Dims, strides: &'a [[i64; 3]]) {
    for p in ptr {
        launch.arg(p);
    }
    for x in &dims.ints {
        launch.arg(x);
    }
    for x in strides.iter().flatten().chain(&dims.mask_strides) {
        launch.arg(x);
    }
    launch.arg(&dims.mask_bytes).arg(&dims.scale);
}

/// Hands `launch` the buffers' device addresses (in `tensors`' order) and the stream that queues
/// behind cubecl's kernels on them.
fn run<R: CubeRuntime>(
    tensors: &[&CubeTensor<R>],
    launch: impl FnOnce(&Kernels, &[u64], &Arc<CudaStream>) -> Result<(), String>,
) -> Result<(), String> {
    let cuda = tensors
        .iter()
        .map(|t| {
            same::<CubeTensor<R>, CubeTensor<CudaRuntime>>((*t).clone()).map_err(|_| "not a cuda tensor".to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let ordinal = cuda[0].device.index;
    with_kernels(ordinal, |kernels| {
        queue_behind_cubecl(&cuda.iter().collect::<Vec<_>>(), &kernels.context, &kernels.stream, |ptr, stream| {
            launch(kernels, ptr, stream)
        })
    })
}

struct Kernels {
    ordinal: usize,
    context: Arc<CudaContext>,
    stream: Arc<CudaStream>,
    forward_d64: CudaFunction,
    forward_d128: CudaFunction,
    dq_d64: CudaFunction,
    dq_d128: CudaFunction,
    dkv_d64: CudaFunction,
    dkv_d128: CudaFunction,
    delta_d64: CudaFunction,
    delta_d128: CudaFunction,
}

thread_local! {
    /// The compiled module per thread and device (compiled once: NVRTC takes a second or two).
    static KERNELS: RefCell<Option<Kernels>> = const { RefCell::new(None) };
}

fn with_kernels<T>(ordinal: usize, f: impl FnOnce(&Kernels) -> Result<T, String>) -> Result<T, String> {
    KERNELS.with_borrow_mut(|slot| {
        if slot.as_ref().is_none_or(|k| k.ordinal != ordinal) {
            *slot = Some(compile(ordinal)?);
        }
        let kernels = slot.as_ref().expect("set above");
        kernels.context.bind_to_thread().map_err(|e| format!("CUDA context: {e:?}"))?;
        f(kernels)
    })
}

fn compile(ordinal: usize) -> Result<Kernels, String> {
    let context = CudaContext::new(ordinal).map_err(|e| format!("CUDA context {ordinal}: {e:?}"))?;
    let (major, minor) = context.compute_capability().map_err(|e| format!("compute capability: {e:?}"))?;
    if major < 8 {
        return Err(format!("compute capability {major}.{minor} (mma.sync bf16 needs 8.0)"));
    }
    // NVRTC takes the arch as a `'static` name; the kernels use nothing past sm_80's.
    let arch = if major >= 9 { "compute_90" } else { "compute_80" };
    let opts = CompileOptions {
        arch: Some(arch),
        options: vec![
            format!("-DTILE_BLOCKED={TILE_BLOCKED}u"),
            format!("-DTILE_MIXED={TILE_MIXED}u"),
            "--std=c++17".into(),
        ]
        .into_iter()
        .chain(NvrtcRows::defines())
        .collect(),
        name: Some("flash.cu".into()),
        ..Default::default()
    };
    let ptx = compile_ptx_with_opts(SOURCE, opts).map_err(|e| format!("NVRTC flash.cu: {e:?}"))?;
    let module = context.load_module(ptx).map_err(|e| format!("load flash.cu: {e:?}"))?;
    let load = |name: &str| module.load_function(name).map_err(|e| format!("{name}: {e:?}"));
    let kernels = Kernels {
        ordinal,
        forward_d64: load("flash_forward_d64")?,
        forward_d128: load("flash_forward_d128")?,
        dq_d64: load("flash_dq_d64")?,
        dq_d128: load("flash_dq_d128")?,
        dkv_d64: load("flash_dkv_d64")?,
        dkv_d128: load("flash_dkv_d128")?,
        delta_d64: load("flash_delta_d64")?,
        delta_d128: load("flash_delta_d128")?,
        // The stream the kernels take when their buffers are not all on cubecl's stream.
        stream: context.new_stream().map_err(|e| format!("CUDA stream: {e:?}"))?,
        context,
    };
    // The kernels' tiles pass the 48 KiB a launch gets without asking.
    for d in NVRTC_HEAD_DIMS {
        let shared = NvrtcRows::for_head_dim(d).shared_bytes(d);
        let (forward, dq, dkv) = if d == 64 {
            (&kernels.forward_d64, &kernels.dq_d64, &kernels.dkv_d64)
        } else {
            (&kernels.forward_d128, &kernels.dq_d128, &kernels.dkv_d128)
        };
        for (f, bytes, name) in [(forward, shared.forward, "forward"), (dq, shared.dq, "dq"), (dkv, shared.dkv, "dkv")]
        {
            // SAFETY: the function was just loaded from this context's module.
            unsafe {
                cudarc::driver::result::function::set_function_attribute(
                    f.cu_function(),
                    CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
                    bytes as i32,
                )
            }
            .map_err(|e| format!("flash_{name}_d{d} shared memory: {e:?}"))?;
        }
    }
    Ok(kernels)
}
