//! `hyworld bench kernels`: the model's kernels (`trainer::model::kernels`) one at a time,
//! checked against an f64 host reference (the output and the input gradients of a weighted
//! sum) and timed, forward + backward, against burn's own op on the same device in the same
//! process. On cuda it checks the kernels `HYWORLD_MATMUL`, `HYWORLD_SOFTMAX`, `HYWORLD_CE`,
//! `HYWORLD_ATTENTION` and `HYWORLD_FUSED` chose (the last two on wgpu too); on the CPU, the
//! burn ops every CPU run takes.

use std::time::Instant;

use anyhow::{Result, bail};
use burn::nn::Embedding;
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Bool, Int, Tensor, TensorData};
use clap::Args;
use serde_json::{Value, json};
use trainer::model::kernels;
use trainer::model::kernels::flash_plan::{AttentionDims, build_mask, reference};
use trainer::model::layers::{attend, causal_mask, repeat_kv};
use trainer::model::params::{int_tensor, tensor_to_vec};
use trainer::rng::Rng;

use crate::bench::StepDtype;

#[derive(Args, Debug)]
pub struct KernelsArgs {
    /// `cpu` (ndarray) or `cuda` (a `--features cuda` build; LOCAL_RANK picks the GPU).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Float type of the tensors (bf16: cuda only).
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: StepDtype,
    /// Softmax input [heads, seq, seq], as the attention scores of one sequence.
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    #[arg(long, default_value_t = 256)]
    pub seq: usize,
    /// Matmul [m, k] × [k, n].
    #[arg(long, num_args = 3, value_names = ["M", "K", "N"], default_values_t = [256, 128, 192])]
    pub matmul: Vec<usize>,
    /// Matmul shapes to time only (no host reference: the checked shape is `--matmul`), forward
    /// and both backward products, ours against burn's; repeat for several (the model's GEMMs).
    #[arg(long = "time-matmul", num_args = 3, value_names = ["M", "K", "N"], action = clap::ArgAction::Append)]
    pub time_matmul: Vec<usize>,
    /// Token cross-entropy over [tokens, vocab] logits.
    #[arg(long, num_args = 2, value_names = ["TOKENS", "VOCAB"], default_values_t = [64, 1000])]
    pub ce: Vec<usize>,
    /// Attention [batch, heads, kv heads, seq, head dim], causal: timed against burn's explicit
    /// form, and checked at its seq and head dim (one batch row, ≤ 2 query heads over one
    /// key/value head) besides the fixed odd shapes.
    #[arg(long, num_args = 5, value_names = ["B", "H", "KV", "S", "D"], default_values_t = [2, 4, 2, 64, 32])]
    pub attn: Vec<usize>,
    /// RMSNorm over [tokens, dim] (`HYWORLD_FUSED=norm`): checked and timed.
    #[arg(long, num_args = 2, value_names = ["TOKENS", "DIM"], default_values_t = [37, 300])]
    pub norm: Vec<usize>,
    /// SwiGLU's silu(gate) ⊙ up over [tokens, inner] (`HYWORLD_FUSED=swiglu`).
    #[arg(long, num_args = 2, value_names = ["TOKENS", "INNER"], default_values_t = [37, 176])]
    pub swiglu: Vec<usize>,
    /// Rotate-half RoPE of [batch, heads, seq, head dim] queries laid out as the model's
    /// (a [b, s, h, d] projection with its middle dimensions swapped; `HYWORLD_FUSED=rope`).
    #[arg(long, num_args = 4, value_names = ["B", "H", "S", "D"], default_values_t = [2, 3, 37, 16])]
    pub rope: Vec<usize>,
    /// The token embedding (`HYWORLD_FUSED=embed`): a [vocab, dim] table looked up by
    /// [batch, tokens] ids drawn with repeats, its weight gradient checked and timed.
    #[arg(long, num_args = 4, value_names = ["VOCAB", "BATCH", "TOKENS", "DIM"], default_values_t = [301, 3, 57, 40])]
    pub embed: Vec<usize>,
    /// AdamW (`HYWORLD_FUSED=adamw`) and the gradient norm (`=grad_norm`) through the
    /// optimizer, over two parameters of this many values each: checked and timed.
    #[arg(long, default_value_t = 100_003)]
    pub adamw: usize,
    /// Seed of the attention checks' inputs (default: drawn from the clock, printed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Timed repetitions of each op (after one warm-up).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
}

pub fn kernels(args: &KernelsArgs) -> Result<()> {
    let result = match (args.device.as_str(), args.dtype) {
        ("cpu", StepDtype::F32) => {
            check::<burn::backend::Autodiff<burn::backend::NdArray<f32>>>(args, &Default::default())?
        }
        ("cpu", StepDtype::Bf16) => bail!("--dtype bf16 --device cpu: burn-ndarray has no bf16 kernels"),
        #[cfg(feature = "cuda")]
        ("cuda", dtype) => {
            let local_rank = crate::commands::local_rank();
            let device = burn::backend::cuda::CudaDevice::new(local_rank);
            match dtype {
                StepDtype::F32 => check::<burn::backend::Autodiff<trainer::cuda::CudaF32>>(args, &device)?,
                StepDtype::Bf16 => check::<burn::backend::Autodiff<trainer::cuda::CudaBf16>>(args, &device)?,
            }
        }
        // Mesa's lavapipe (or any Vulkan device wgpu finds; CUBECL_WGPU_DEFAULT_DEVICE picks one).
        #[cfg(feature = "wgpu")]
        ("wgpu", StepDtype::F32) => {
            check::<burn::backend::Autodiff<trainer::cuda::WgpuF32>>(args, &burn::backend::wgpu::WgpuDevice::default())?
        }
        #[cfg(feature = "wgpu")]
        ("wgpu", StepDtype::Bf16) => bail!("--dtype bf16 --device wgpu: the flash kernels' wgpu checks run in f32"),
        (other, _) => {
            bail!("--device {other}: expected cpu, cuda (a --features cuda build) or wgpu (a --features wgpu build)")
        }
    };
    println!("{result}");
    Ok(())
}

/// Deterministic values in [-scale, scale): the same on every run and device.
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.range(-scale as f64, scale as f64) as f32).collect()
}

fn host<B: burn::tensor::backend::Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f64> {
    tensor_to_vec(t).into_iter().map(f64::from).collect()
}

/// log Σ exp(row), shifted by the row's max so that no term overflows.
fn log_sum_exp(row: &[f64]) -> f64 {
    let max = row.iter().cloned().fold(f64::MIN, f64::max);
    max + row.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

/// ‖a − b‖ / ‖b‖.
fn relative_error(a: &[f64], b: &[f64]) -> f64 {
    let diff: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let norm: f64 = b.iter().map(|y| y * y).sum();
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
}

/// Median seconds of `iters` runs of `f` (after one warm-up), each ended by a device sync.
fn median_s<B: AutodiffBackend>(device: &B::Device, iters: usize, mut f: impl FnMut()) -> Result<f64> {
    let mut times = Vec::with_capacity(iters);
    for i in 0..=iters {
        let t = Instant::now();
        f();
        B::sync(device).map_err(|e| anyhow::anyhow!("device sync: {e:?}"))?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// Median seconds of `run(true)` (ours) and then of `run(false)` (burn's), as [`median_s`].
fn ours_and_burn_s<B: AutodiffBackend>(device: &B::Device, iters: usize, run: impl Fn(bool)) -> Result<(f64, f64)> {
    Ok((median_s::<B>(device, iters, || run(true))?, median_s::<B>(device, iters, || run(false))?))
}

fn ms(s: f64) -> f64 {
    (s * 1e5).round() / 100.0
}

fn check<B: AutodiffBackend>(args: &KernelsArgs, device: &B::Device) -> Result<Value> {
    let [m, k, n] = <[usize; 3]>::try_from(args.matmul.as_slice())?;
    let (h, s) = (args.heads, args.seq);
    let tensor = |v: Vec<f32>, shape: Vec<usize>| Tensor::<B, 3>::from_data(TensorData::new(v, shape), device);

    // Softmax of scores x, loss Σ w ⊙ softmax(x): reference y and ∂/∂x = y ⊙ (w − Σ_row w ⊙ y).
    let x = tensor(values(h * s * s, 1, 8.0), vec![h, s, s]).require_grad();
    let w = tensor(values(h * s * s, 2, 1.0), vec![h, s, s]);
    let y = kernels::softmax(x.clone());
    let gx = (y.clone() * w.clone()).sum().backward();
    let gx = x.grad(&gx).map(host).unwrap_or_default();
    let (xs, ws) = (host(x.clone()), host(w.clone()));
    let (mut y_ref, mut gx_ref) = (vec![0.0; xs.len()], vec![0.0; xs.len()]);
    for row in 0..h * s {
        let r = row * s..(row + 1) * s;
        let lse = log_sum_exp(&xs[r.clone()]);
        for i in r.clone() {
            y_ref[i] = (xs[i] - lse).exp();
        }
        let dot: f64 = r.clone().map(|i| ws[i] * y_ref[i]).sum();
        for i in r {
            gx_ref[i] = y_ref[i] * (ws[i] - dot);
        }
    }
    let softmax_y_err = relative_error(&host(y), &y_ref);
    let softmax_grad_err = relative_error(&gx, &gx_ref);
    let run_softmax = |ours: bool| {
        let y = if ours { kernels::softmax(x.clone()) } else { burn::tensor::activation::softmax(x.clone(), 2) };
        let _ = (y * w.clone()).sum().backward();
    };
    let (softmax_ms, softmax_burn_ms) = ours_and_burn_s::<B>(device, args.iters, run_softmax)?;

    // Matmul a·b, loss Σ g ⊙ (a·b): reference c, ∂/∂a = g·bᵀ, ∂/∂b = aᵀ·g.
    let a = tensor(values(m * k, 3, 1.0), vec![1, m, k]).require_grad();
    let b = tensor(values(k * n, 4, 1.0), vec![1, k, n]).require_grad();
    let g = tensor(values(m * n, 5, 1.0), vec![1, m, n]);
    let c = kernels::matmul(a.clone(), b.clone());
    let grads = (c.clone() * g.clone()).sum().backward();
    let (ga, gb) = (a.grad(&grads).map(host).unwrap_or_default(), b.grad(&grads).map(host).unwrap_or_default());
    let (av, bv, gv) = (host(a.clone()), host(b.clone()), host(g.clone()));
    let mut c_ref = vec![0.0; m * n];
    let (mut ga_ref, mut gb_ref) = (vec![0.0; m * k], vec![0.0; k * n]);
    for i in 0..m {
        for p in 0..k {
            for j in 0..n {
                c_ref[i * n + j] += av[i * k + p] * bv[p * n + j];
                ga_ref[i * k + p] += gv[i * n + j] * bv[p * n + j];
                gb_ref[p * n + j] += av[i * k + p] * gv[i * n + j];
            }
        }
    }
    let matmul_err = relative_error(&host(c), &c_ref);
    let matmul_grad_err = relative_error(&ga, &ga_ref).max(relative_error(&gb, &gb_ref));
    let (matmul_ms, matmul_burn_ms) = matmul_times::<B>(device, args.iters, &a, &b, &g)?;
    let flops = 3.0 * 2.0 * (m * k * n) as f64; // forward and the two backward products
    let timed_matmuls = time_matmuls::<B>(args, device)?;

    // Cross-entropy ce_t = lse_t − x[t, target_t], loss Σ w ⊙ ce: ∂/∂x = w_t (softmax(x_t) − onehot).
    let [tokens, vocab] = <[usize; 2]>::try_from(args.ce.as_slice())?;
    let logits = tensor(values(tokens * vocab, 6, 8.0), vec![1, tokens, vocab]).require_grad();
    let picks: Vec<i64> = values(tokens, 7, 1.0)
        .iter()
        .map(|u| (((u + 1.0) / 2.0 * vocab as f32) as i64).min(vocab as i64 - 1))
        .collect();
    let targets = int_tensor::<B, 2>(picks.clone(), [1, tokens], device);
    let ce = kernels::token_cross_entropy(logits.clone(), targets.clone());
    // The weights in the CE's own dtype (burn's CE is f32 over bf16 logits): the device's
    // default dtype would make Σ w ⊙ ce a mixed-dtype product.
    let wt = Tensor::<B, 2>::from_data(TensorData::new(values(tokens, 8, 1.0), [1, tokens]), (device, ce.dtype()));
    let grads = (ce.clone() * wt.clone()).sum().backward();
    let gl = logits.grad(&grads).map(host).unwrap_or_default();
    let (lv, wv) = (host(logits.clone()), host(wt.clone()));
    let (mut ce_ref, mut gl_ref) = (vec![0.0; tokens], vec![0.0; tokens * vocab]);
    for t in 0..tokens {
        let row = &lv[t * vocab..(t + 1) * vocab];
        let lse = log_sum_exp(row);
        let target = picks[t] as usize;
        ce_ref[t] = lse - row[target];
        for (i, x) in row.iter().enumerate() {
            let onehot = if i == target { 1.0 } else { 0.0 };
            gl_ref[t * vocab + i] = wv[t] * ((x - lse).exp() - onehot);
        }
    }
    let ce_err = relative_error(&host(ce), &ce_ref);
    let ce_grad_err = relative_error(&gl, &gl_ref);
    let run_ce = |ours: bool| {
        let ce = if ours {
            kernels::token_cross_entropy(logits.clone(), targets.clone())
        } else {
            kernels::burn_token_cross_entropy(logits.clone(), targets.clone())
        };
        let _ = (ce * wt.clone()).sum().backward();
    };
    let (ce_ms, ce_burn_ms) = ours_and_burn_s::<B>(device, args.iters, run_ce)?;

    let attention = attention_checks::<B>(args, device)?;
    let fused = fused_checks::<B>(args, device)?;
    let optimizer = optimizer_checks::<B>(args, device)?;

    Ok(json!({
        "device": args.device,
        "dtype": format!("{:?}", args.dtype).to_lowercase(),
        "softmax": {
            "kernel": kernels::softmax_kernel_name(),
            "shape": [h, s, s],
            "output_rel_err": softmax_y_err,
            "grad_rel_err": softmax_grad_err,
            "fwd_bwd_ms": ms(softmax_ms),
            "burn_fwd_bwd_ms": ms(softmax_burn_ms),
        },
        "matmul": {
            "kernel": kernels::matmul_kernel_name(),
            "mkn": [m, k, n],
            "output_rel_err": matmul_err,
            "grad_rel_err": matmul_grad_err,
            "fwd_bwd_ms": ms(matmul_ms),
            "burn_fwd_bwd_ms": ms(matmul_burn_ms),
            "tflops": (flops / matmul_ms / 1e12 * 100.0).round() / 100.0,
            "burn_tflops": (flops / matmul_burn_ms / 1e12 * 100.0).round() / 100.0,
            "timed": timed_matmuls,
        },
        "cross_entropy": {
            "kernel": kernels::cross_entropy_kernel_name(),
            "tokens_vocab": [tokens, vocab],
            "output_rel_err": ce_err,
            "grad_rel_err": ce_grad_err,
            "fwd_bwd_ms": ms(ce_ms),
            "burn_fwd_bwd_ms": ms(ce_burn_ms),
        },
        "attention": attention,
        "fused": fused,
        "optimizer": optimizer,
    }))
}

/// A fused check's figures: errors against the f64 reference and times against burn's form.
/// AdamW as the trainer runs it (`optim::AdamW`: burn's ops, or the fused update with
/// `HYWORLD_FUSED` naming `adamw`) for two updates of a decayed and an undecayed parameter in
/// the model's dtype, the gradients scaled by a clip of 0.5, against AdamW worked in f64 on the
/// host from the same rounded inputs: the updates (master after − parameter before) and the
/// moments. Then `optim::global_norm` (the fused `grad_norm` pass) against the host's norm.
fn optimizer_checks<B: AutodiffBackend>(args: &KernelsArgs, device: &B::Device) -> Result<Value> {
    use trainer::config::OptimConfig;
    use trainer::model::params::{DiskLayout, ParamSpec, ParamTable};
    use trainer::optim::{AdamW, global_norm};
    type I<B> = <B as AutodiffBackend>::InnerBackend;
    let n = args.adamw;
    let (clip, lr) = (0.5, 0.05);
    let cfg = OptimConfig { weight_decay: 0.1, ..OptimConfig::default() };
    let spec = |name: &str, decay| ParamSpec {
        name: name.into(),
        shape: vec![n],
        id: burn::module::ParamId::new(),
        layout: DiskLayout::Same,
        decay,
    };
    let table = ParamTable { specs: vec![spec("weight", true), spec("norm", false)] };
    let vector = |seed, scale| Tensor::<I<B>, 1>::from_data(TensorData::new(values(n, seed, scale), [n]), device);
    let mut params = vec![vector(30, 1.0), vector(31, 1.0)];
    let start: Vec<Vec<f64>> = params.iter().map(|p| host(p.clone())).collect();
    let grads: Vec<Vec<Tensor<I<B>, 1>>> =
        (0..2).map(|t| vec![vector(40 + 2 * t, 0.5), vector(41 + 2 * t, 0.5)]).collect();
    let mut optim = AdamW::<I<B>>::new(&cfg, &table, device);
    for g in &grads {
        params = optim.update(params.clone(), g.clone(), clip, lr);
    }
    let masters = optim
        .master_values_where(&[true, true])
        .unwrap_or_else(|| params.iter().map(|p| tensor_to_vec(p.clone())).collect());
    let moments = optim.export_raw();

    let (b1, b2, eps) = (cfg.beta1, cfg.beta2, cfg.eps);
    let mut errors = Vec::new();
    let mut finite = true;
    for (i, decay) in [(0, true), (1, false)] {
        let (mut p, mut m, mut v) = (start[i].clone(), vec![0.0; n], vec![0.0; n]);
        for (t, g) in grads.iter().enumerate() {
            let g = host(g[i].clone());
            let (bias1, bias2) = (1.0 - b1.powi(t as i32 + 1), 1.0 - b2.powi(t as i32 + 1));
            for j in 0..n {
                let g = g[j] * clip;
                m[j] = b1 * m[j] + (1.0 - b1) * g;
                v[j] = b2 * v[j] + (1.0 - b2) * g * g;
                let keep = if decay { 1.0 - lr * cfg.weight_decay } else { 1.0 };
                p[j] = keep * p[j] - lr * (m[j] / bias1) / ((v[j] / bias2).sqrt() + eps);
            }
        }
        let ours: Vec<f64> = masters[i].iter().zip(&start[i]).map(|(a, s)| *a as f64 - s).collect();
        let want: Vec<f64> = p.iter().zip(&start[i]).map(|(a, s)| a - s).collect();
        let (ours_m, ours_v): (Vec<f64>, Vec<f64>) =
            (moments[i].0.iter().map(|&x| x as f64).collect(), moments[i].1.iter().map(|&x| x as f64).collect());
        finite &= !any_non_finite(&[&ours, &ours_m, &ours_v]);
        errors.push((relative_error(&ours, &want), relative_error(&ours_m, &m), relative_error(&ours_v, &v)));
    }
    let last = &grads[1];
    let norm = global_norm(last);
    let norm_ref = last.iter().flat_map(|g| host(g.clone())).map(|x| x * x).sum::<f64>().sqrt();
    let calls = kernels::fused_optimizer_calls();
    let update_s = median_s::<B>(device, args.iters, || {
        let _ = optim.update(params.clone(), last.clone(), clip, lr);
    })?;
    let norm_s = median_s::<B>(device, args.iters, || {
        let _ = global_norm(last);
    })?;
    let worst = |f: fn(&(f64, f64, f64)) -> f64| errors.iter().map(f).fold(0.0, f64::max);
    Ok(json!({
        "kernels": kernels::fused_kernel_names(),
        "values": [n, n],
        "update_rel_err": worst(|e| e.0),
        "exp_avg_rel_err": worst(|e| e.1),
        "exp_avg_sq_rel_err": worst(|e| e.2),
        "grad_norm_rel_err": (norm - norm_ref).abs() / norm_ref,
        "non_finite": !finite || !norm.is_finite(),
        "fused_calls": [calls.0, calls.1],
        "update_ms": ms(update_s),
        "grad_norm_ms": ms(norm_s),
    }))
}

fn fused_entry(shape: &[usize], errors: &[(&str, f64)], non_finite: bool, (ours_s, burn_s): (f64, f64)) -> Value {
    let mut entry =
        json!({"shape": shape, "non_finite": non_finite, "fwd_bwd_ms": ms(ours_s), "burn_fwd_bwd_ms": ms(burn_s)});
    for (key, e) in errors {
        entry[*key] = json!(e);
    }
    entry
}

fn any_non_finite(vs: &[&[f64]]) -> bool {
    vs.iter().any(|v| v.is_empty() || v.iter().any(|x| !x.is_finite()))
}

/// RMSNorm, SwiGLU and RoPE through `kernels` (the fused kernels `HYWORLD_FUSED` chose, or
/// burn's compositions) against f64 host references: each output and the input gradients of
/// Σ w ⊙ y, then forward + backward timed against burn's composition.
fn fused_checks<B: AutodiffBackend>(args: &KernelsArgs, device: &B::Device) -> Result<Value> {
    let t2 = |v: Vec<f32>, dims: [usize; 2]| Tensor::<B, 2>::from_data(TensorData::new(v, dims), device);
    let eps = 1e-5;

    // RMSNorm y = x r w, r = 1/√(mean x² + eps): ∂x = r (g w) − x r³ Σ(g w x)/d, ∂w = Σ_rows g x r.
    // Inputs laid out column-major (transposed views): not dense row-major, as cubecl's padded
    // allocations on CUDA are not (round 21 of docs/perf.md). A kernel that reads its saved
    // inputs by linear index without making them contiguous fails here.
    let strided = |v: Vec<f32>, [rows, cols]: [usize; 2]| t2(v, [cols, rows]).transpose();
    let [rows, cols] = <[usize; 2]>::try_from(args.norm.as_slice())?;
    let x = strided(values(rows * cols, 20, 2.0), [rows, cols]).require_grad();
    let weight = Tensor::<B, 1>::from_data(TensorData::new(values(cols, 21, 1.5), [cols]), device).require_grad();
    let g = t2(values(rows * cols, 22, 1.0), [rows, cols]);
    let y = kernels::rms_norm(x.clone(), weight.clone(), eps);
    let grads = (y.clone() * g.clone()).sum().backward();
    let (dx, dw) = (x.grad(&grads).map(host).unwrap_or_default(), weight.grad(&grads).map(host).unwrap_or_default());
    let (xv, wv, gv) = (host(x.clone()), host(weight.clone()), host(g.clone()));
    let (mut y_ref, mut dx_ref, mut dw_ref) = (vec![0.0; rows * cols], vec![0.0; rows * cols], vec![0.0; cols]);
    for row in 0..rows {
        let xs = &xv[row * cols..(row + 1) * cols];
        let r = 1.0 / (xs.iter().map(|v| v * v).sum::<f64>() / cols as f64 + eps).sqrt();
        let dot: f64 = (0..cols).map(|i| gv[row * cols + i] * wv[i] * xs[i]).sum();
        for i in 0..cols {
            let at = row * cols + i;
            y_ref[at] = xs[i] * r * wv[i];
            dx_ref[at] = r * gv[at] * wv[i] - xs[i] * r * r * r * dot / cols as f64;
            dw_ref[i] += gv[at] * xs[i] * r;
        }
    }
    let yv = host(y);
    let run_norm = |ours: bool| {
        let y = if ours {
            kernels::rms_norm(x.clone(), weight.clone(), eps)
        } else {
            kernels::burn_rms_norm(x.clone(), weight.clone(), eps)
        };
        let _ = (y * g.clone()).sum().backward();
    };
    let norm = fused_entry(
        &[rows, cols],
        &[
            ("output_rel_err", relative_error(&yv, &y_ref)),
            ("dx_rel_err", relative_error(&dx, &dx_ref)),
            ("dw_rel_err", relative_error(&dw, &dw_ref)),
        ],
        any_non_finite(&[&yv, &dx, &dw]),
        ours_and_burn_s::<B>(device, args.iters, run_norm)?,
    );

    // SwiGLU y = a σ(a) b: ∂a = g b σ (1 + a (1 − σ)), ∂b = g a σ.
    let [tokens, inner] = <[usize; 2]>::try_from(args.swiglu.as_slice())?;
    let a = strided(values(tokens * inner, 23, 6.0), [tokens, inner]).require_grad();
    let b = strided(values(tokens * inner, 24, 2.0), [tokens, inner]).require_grad();
    let g = t2(values(tokens * inner, 25, 1.0), [tokens, inner]);
    let y = kernels::swiglu(a.clone(), b.clone());
    let grads = (y.clone() * g.clone()).sum().backward();
    let (da, db) = (a.grad(&grads).map(host).unwrap_or_default(), b.grad(&grads).map(host).unwrap_or_default());
    let (av, bv, gv) = (host(a.clone()), host(b.clone()), host(g.clone()));
    let sigma: Vec<f64> = av.iter().map(|a| 1.0 / (1.0 + (-a).exp())).collect();
    let y_ref: Vec<f64> = (0..av.len()).map(|i| av[i] * sigma[i] * bv[i]).collect();
    let da_ref: Vec<f64> = (0..av.len()).map(|i| gv[i] * bv[i] * sigma[i] * (1.0 + av[i] * (1.0 - sigma[i]))).collect();
    let db_ref: Vec<f64> = (0..av.len()).map(|i| gv[i] * av[i] * sigma[i]).collect();
    let yv = host(y);
    let run_swiglu = |ours: bool| {
        let y = if ours { kernels::swiglu(a.clone(), b.clone()) } else { kernels::burn_swiglu(a.clone(), b.clone()) };
        let _ = (y * g.clone()).sum().backward();
    };
    let swiglu = fused_entry(
        &[tokens, inner],
        &[
            ("output_rel_err", relative_error(&yv, &y_ref)),
            ("dgate_rel_err", relative_error(&da, &da_ref)),
            ("dup_rel_err", relative_error(&db, &db_ref)),
        ],
        any_non_finite(&[&yv, &da, &db]),
        ours_and_burn_s::<B>(device, args.iters, run_swiglu)?,
    );

    // RoPE y_i = x_i c_i + rot_i s_i, rot = [−x₂, x₁]; tables repeating over the halves (as
    // RotaryHalf's do), so ∂x = the inverse rotation of g.
    let [rb, rh, rs, rd] = <[usize; 4]>::try_from(args.rope.as_slice())?;
    if rd % 2 != 0 {
        bail!("--rope: head dim {rd} is odd");
    }
    let half = rd / 2;
    let angles: Vec<f32> = values(rs * half, 26, 3.2);
    let table = |f: fn(f32) -> f32| -> Vec<f32> {
        (0..rs).flat_map(|p| (0..rd).map(move |i| (p, i % half))).map(|(p, i)| f(angles[p * half + i])).collect()
    };
    let t4 = |v: Vec<f32>, dims: [usize; 4]| Tensor::<B, 4>::from_data(TensorData::new(v, dims), device);
    let (cos, sin) = (t4(table(f32::cos), [1, 1, rs, rd]), t4(table(f32::sin), [1, 1, rs, rd]));
    let xl = t4(values(rb * rs * rh * rd, 27, 1.0), [rb, rs, rh, rd]).require_grad();
    let g = t4(values(rb * rh * rs * rd, 28, 1.0), [rb, rh, rs, rd]);
    let y = kernels::rotate_half(xl.clone().swap_dims(1, 2), &cos, &sin);
    let grads = (y.clone() * g.clone()).sum().backward();
    let dxl = xl.grad(&grads).map(host).unwrap_or_default();
    let (xv, gv, cv, sv) = (host(xl.clone()), host(g.clone()), host(cos.clone()), host(sin.clone()));
    let (mut y_ref, mut dx_ref) = (vec![0.0; xv.len()], vec![0.0; xv.len()]);
    for bi in 0..rb {
        for hi in 0..rh {
            for si in 0..rs {
                // x is [b, s, h, d] (its gradient too); y and g are [b, h, s, d].
                let xo = ((bi * rs + si) * rh + hi) * rd;
                let yo = ((bi * rh + hi) * rs + si) * rd;
                for i in 0..rd {
                    let (c, sn) = (cv[si * rd + i], sv[si * rd + i]);
                    let (partner, turn) = if i < half { (i + half, -1.0) } else { (i - half, 1.0) };
                    y_ref[yo + i] = xv[xo + i] * c + turn * xv[xo + partner] * sn;
                    dx_ref[xo + i] = gv[yo + i] * c - turn * gv[yo + partner] * sn;
                }
            }
        }
    }
    let yv = host(y);
    let run_rope = |ours: bool| {
        let x = xl.clone().swap_dims(1, 2);
        let y = if ours { kernels::rotate_half(x, &cos, &sin) } else { kernels::burn_rotate_half(x, &cos, &sin) };
        let _ = (y * g.clone()).sum().backward();
    };
    let rope = fused_entry(
        &[rb, rh, rs, rd],
        &[("output_rel_err", relative_error(&yv, &y_ref)), ("dx_rel_err", relative_error(&dxl, &dx_ref))],
        any_non_finite(&[&yv, &dxl]),
        ours_and_burn_s::<B>(device, args.iters, run_rope)?,
    );

    // The embedding y[b, s] = W[ids[b, s]]: ∂W[r] = Σ over the tokens with id r of g[b, s]. Ids
    // drawn from a third of the vocabulary, so that rows repeat and some stay untouched.
    let [vocab, eb, es, ed] = <[usize; 4]>::try_from(args.embed.as_slice())?;
    if vocab == 0 || eb * es == 0 || ed == 0 {
        bail!("--embed: every size must be positive, got {:?}", args.embed);
    }
    let table = Embedding {
        weight: burn::module::Param::from_tensor(t2(values(vocab * ed, 29, 1.0), [vocab, ed])).set_require_grad(true),
    };
    let ids: Vec<i64> =
        values(eb * es, 30, 1.0).iter().map(|v| ((v + 1.0) / 2.0 * (vocab / 3).max(1) as f32) as i64).collect();
    let ids = ids.into_iter().map(|id| id.clamp(0, vocab as i64 - 1)).collect::<Vec<_>>();
    let id_tensor = Tensor::<B, 2, Int>::from_data(TensorData::new(ids.clone(), [eb, es]), device);
    let g = Tensor::<B, 3>::from_data(TensorData::new(values(eb * es * ed, 31, 1.0), [eb, es, ed]), device);
    let y = kernels::embedding(&table, id_tensor.clone());
    let grads = (y.clone() * g.clone()).sum().backward();
    let dw = table.weight.grad(&grads).map(host).unwrap_or_default();
    let (wv, gv) = (host(table.weight.val()), host(g.clone()));
    let (mut y_ref, mut dw_ref) = (vec![0.0; eb * es * ed], vec![0.0; vocab * ed]);
    for (t, &id) in ids.iter().enumerate() {
        for c in 0..ed {
            y_ref[t * ed + c] = wv[id as usize * ed + c];
            dw_ref[id as usize * ed + c] += gv[t * ed + c];
        }
    }
    let yv = host(y);
    let run_embed = |ours: bool| {
        let y = if ours { kernels::embedding(&table, id_tensor.clone()) } else { table.forward(id_tensor.clone()) };
        let _ = (y * g.clone()).sum().backward();
    };
    let mut embed = fused_entry(
        &[vocab, eb, es, ed],
        &[("output_rel_err", relative_error(&yv, &y_ref)), ("dw_rel_err", relative_error(&dw, &dw_ref))],
        any_non_finite(&[&yv, &dw]),
        ours_and_burn_s::<B>(device, args.iters, run_embed)?,
    );
    embed["fused_backwards"] = json!(kernels::fused_embedding_backwards());

    Ok(json!({"kernels": kernels::fused_kernel_names(), "rms_norm": norm, "swiglu": swiglu, "rope": rope,
              "embedding": embed}))
}

/// Median seconds of a·b forward and backward (loss Σ g ⊙ a·b) on the chosen kernel, then on
/// burn's.
fn matmul_times<B: AutodiffBackend>(
    device: &B::Device,
    iters: usize,
    a: &Tensor<B, 3>,
    b: &Tensor<B, 3>,
    g: &Tensor<B, 3>,
) -> Result<(f64, f64)> {
    let run = |ours: bool| {
        let c = if ours { kernels::matmul(a.clone(), b.clone()) } else { a.clone().matmul(b.clone()) };
        let _ = (c * g.clone()).sum().backward();
    };
    ours_and_burn_s::<B>(device, iters, run)
}

/// Every `--time-matmul` shape, forward + both backward products (loss Σ g ⊙ a·b), ours and
/// burn's: milliseconds and TFLOP/s.
fn time_matmuls<B: AutodiffBackend>(args: &KernelsArgs, device: &B::Device) -> Result<Vec<Value>> {
    let mut out = Vec::new();
    for (i, shape) in args.time_matmul.chunks(3).enumerate() {
        let &[m, k, n] = shape else { bail!("--time-matmul takes M K N, got {shape:?}") };
        let seed = 100 + 3 * i as u64;
        let tensor = |v: Vec<f32>, dims: [usize; 3]| Tensor::<B, 3>::from_data(TensorData::new(v, dims), device);
        let a = tensor(values(m * k, seed, 1.0), [1, m, k]).require_grad();
        let b = tensor(values(k * n, seed + 1, 1.0), [1, k, n]).require_grad();
        let g = tensor(values(m * n, seed + 2, 1.0), [1, m, n]);
        let (ours, burn) = matmul_times::<B>(device, args.iters, &a, &b, &g)?;
        let flops = 3.0 * 2.0 * (m * k * n) as f64;
        let tflops = |s: f64| (flops / s / 1e12 * 100.0).round() / 100.0;
        out.push(json!({"mkn": [m, k, n], "fwd_bwd_ms": ms(ours), "burn_fwd_bwd_ms": ms(burn),
                        "tflops": tflops(ours), "burn_tflops": tflops(burn)}));
    }
    Ok(out)
}

/// One attention check: its sizes and mask.
struct AttentionCase {
    name: &'static str,
    dims: AttentionDims,
    causal: bool,
    lengths: Option<Vec<usize>>,
    /// The action expert's block: keys in [length, hole_end) blocked, those from hole_end on open.
    hole_end: Option<usize>,
}

/// The attention through `kernels::flash_attention` (the kernels `HYWORLD_ATTENTION` chose, or
/// burn's explicit form where they hand it back) and through burn's explicit form.
fn attention_ours<B: AutodiffBackend>(
    q: Tensor<B, 4>,
    k: Tensor<B, 4>,
    v: Tensor<B, 4>,
    mask: &Tensor<B, 3, Bool>,
) -> (Tensor<B, 4>, bool) {
    match kernels::flash_attention(q, k, v, mask) {
        Ok(o) => (o, true),
        Err((q, k, v)) => (attention_burn(q, k, v, mask), false),
    }
}

fn attention_burn<B: AutodiffBackend>(
    q: Tensor<B, 4>,
    k: Tensor<B, 4>,
    v: Tensor<B, 4>,
    mask: &Tensor<B, 3, Bool>,
) -> Tensor<B, 4> {
    let groups = q.dims()[1] / k.dims()[1];
    attend(q, repeat_kv(k, groups), repeat_kv(v, groups), mask)
}

/// The attention's output and dq/dk/dv (of Σ w ⊙ o) against the f64 reference on fresh random
/// inputs: the timed sequence length, lengths that are no multiple of a tile, 1/2/4 query heads
/// per key/value head, key padding (whole padded rows of keys) and the action expert's block
/// mask; then forward and forward + backward times against burn's explicit form at `--attn`.
fn attention_checks<B: AutodiffBackend>(args: &KernelsArgs, device: &B::Device) -> Result<Value> {
    let [tb, th, tkv, ts, td] = <[usize; 5]>::try_from(args.attn.as_slice())?;
    if tkv == 0 || th % tkv != 0 {
        bail!("--attn: {th} heads over {tkv} key/value heads");
    }
    let seed = args.seed.unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |t| t.as_nanos() as u64)
    });
    let dims = |b, h, kv, sq, sk, d, mb| AttentionDims { b, h, kv, sq, sk, d, mb };
    let cases = [
        AttentionCase {
            name: "timed seq, causal",
            dims: dims(1, (th / tkv).clamp(1, 2), 1, ts, ts, td, 1),
            causal: true,
            lengths: None,
            hole_end: None,
        },
        AttentionCase {
            name: "causal + key padding, 2 heads per kv",
            dims: dims(2, 4, 2, 100, 100, td, 2),
            causal: true,
            lengths: Some(vec![100, 61]),
            hole_end: None,
        },
        AttentionCase {
            name: "causal, 4 heads per kv",
            dims: dims(2, 4, 1, 77, 77, td, 1),
            causal: true,
            lengths: None,
            hole_end: None,
        },
        AttentionCase {
            name: "causal, 1 head per kv",
            dims: dims(1, 2, 2, 33, 33, td, 1),
            causal: true,
            lengths: None,
            hole_end: None,
        },
        AttentionCase {
            name: "expert block mask",
            dims: dims(2, 4, 2, 5, 133, td, 2),
            causal: false,
            lengths: Some(vec![70, 128]),
            hole_end: Some(128),
        },
        AttentionCase {
            name: "head dim 40, causal",
            dims: dims(1, 2, 1, 70, 70, 40, 1),
            causal: true,
            lengths: None,
            hole_end: None,
        },
    ];
    let mut checks = Vec::new();
    let mut worst = 0.0f64;
    let mut any_nan = false;
    for (n, case) in cases.iter().enumerate() {
        let AttentionDims { b, h, kv, sq, sk, d, mb } = case.dims;
        let seed = seed.wrapping_add(16 * n as u64);
        let t4 = |v: Vec<f32>, shape: [usize; 4]| Tensor::<B, 4>::from_data(TensorData::new(v, shape), device);
        let q = t4(values(b * h * sq * d, seed, 2.0), [b, h, sq, d]).require_grad();
        let k = t4(values(b * kv * sk * d, seed + 1, 2.0), [b, kv, sk, d]).require_grad();
        let v = t4(values(b * kv * sk * d, seed + 2, 1.0), [b, kv, sk, d]).require_grad();
        let w = t4(values(b * h * sq * d, seed + 3, 1.0), [b, h, sq, d]);
        let mask_host = build_mask(mb, sq, sk, case.causal, case.lengths.as_deref(), case.hole_end);
        let mask = Tensor::<B, 3, Bool>::from_data(TensorData::new(mask_host.clone(), [mb, sq, sk]), device);
        let nvrtc_before = kernels::flash_nvrtc_calls();
        let (o, flash) = attention_ours(q.clone(), k.clone(), v.clone(), &mask);
        let plan = if flash { kernels::flash_last_plan() } else { None };
        let grads = (o.clone() * w.clone()).sum().backward();
        let grad_of = |t: &Tensor<B, 4>| t.grad(&grads).map(host).unwrap_or_default();
        let (o, dq, dk, dv) = (host(o), grad_of(&q), grad_of(&k), grad_of(&v));
        let r = reference(case.dims, &host(q), &host(k), &host(v), &mask_host, &host(w));
        let errs = [
            relative_error(&o, &r.o),
            relative_error(&dq, &r.dq),
            relative_error(&dk, &r.dk),
            relative_error(&dv, &r.dv),
        ];
        let nan = [&o, &dq, &dk, &dv].iter().any(|x| x.iter().any(|v| !v.is_finite()))
            || [dq.len(), dk.len(), dv.len()] != [r.dq.len(), r.dk.len(), r.dv.len()];
        worst = errs.iter().cloned().fold(worst, f64::max);
        any_nan |= nan;
        // Which of this case's passes the NVRTC kernels took (cuda, HYWORLD_FLASH_NVRTC).
        let nvrtc = kernels::flash_nvrtc_calls();
        let nvrtc_calls = [nvrtc.0 - nvrtc_before.0, nvrtc.1 - nvrtc_before.1];
        checks.push(json!({
            "case": case.name,
            "b_h_kv_sq_sk_d": [b, h, kv, sq, sk, d],
            "kernel": if flash { "flash" } else { "burn" },
            "plan": plan,
            "nvrtc_calls": nvrtc_calls,
            "o_rel_err": errs[0], "dq_rel_err": errs[1], "dk_rel_err": errs[2], "dv_rel_err": errs[3],
            "non_finite_or_missing": nan,
        }));
    }

    // Timing at --attn, causal, against burn's explicit form on the same inputs.
    let t4 = |v: Vec<f32>, shape: [usize; 4]| Tensor::<B, 4>::from_data(TensorData::new(v, shape), device);
    let q = t4(values(tb * th * ts * td, seed + 101, 2.0), [tb, th, ts, td]).require_grad();
    let k = t4(values(tb * tkv * ts * td, seed + 102, 2.0), [tb, tkv, ts, td]).require_grad();
    let v = t4(values(tb * tkv * ts * td, seed + 103, 1.0), [tb, tkv, ts, td]).require_grad();
    let w = t4(values(tb * th * ts * td, seed + 104, 1.0), [tb, th, ts, td]);
    let mask = causal_mask::<B>(ts, device).unsqueeze::<3>();
    let forward = |ours: bool| {
        if ours {
            attention_ours(q.clone(), k.clone(), v.clone(), &mask).0
        } else {
            attention_burn(q.clone(), k.clone(), v.clone(), &mask)
        }
    };
    let fwd_ms = median_s::<B>(device, args.iters, || {
        let _ = forward(true);
    })?;
    let fwd_bwd_ms = median_s::<B>(device, args.iters, || {
        let _ = (forward(true) * w.clone()).sum().backward();
    })?;
    let burn_fwd_ms = median_s::<B>(device, args.iters, || {
        let _ = forward(false);
    })?;
    let burn_fwd_bwd_ms = median_s::<B>(device, args.iters, || {
        let _ = (forward(false) * w.clone()).sum().backward();
    })?;
    // Causal: half the 4·b·h·s²·d forward FLOPs; the backward's five products 2.5× that.
    let fwd_flops = 2.0 * (tb * th * ts * ts * td) as f64;
    let tflops = |flops: f64, s: f64| (flops / s / 1e12 * 100.0).round() / 100.0;
    Ok(json!({
        "kernel": kernels::attention_kernel_name(),
        "plan": kernels::flash_last_plan(),
        "seed": seed,
        "checks": checks,
        "max_rel_err": worst,
        "non_finite": any_nan,
        "timed": {
            "b_h_kv_s_d": [tb, th, tkv, ts, td],
            "fwd_ms": ms(fwd_ms),
            "fwd_bwd_ms": ms(fwd_bwd_ms),
            "burn_fwd_ms": ms(burn_fwd_ms),
            "burn_fwd_bwd_ms": ms(burn_fwd_bwd_ms),
            "fwd_tflops": tflops(fwd_flops, fwd_ms),
            "fwd_bwd_tflops": tflops(3.5 * fwd_flops, fwd_bwd_ms),
        },
    }))
}
