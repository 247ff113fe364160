//! The flash attention kernels (trainer/src/model/kernels/flash.rs, the cube kernels the cuda
//! build runs) on burn's wgpu backend over Mesa's software Vulkan (lavapipe, which ops/test.sh
//! installs): `hyworld bench kernels --device wgpu` checks the output and every input gradient
//! against the f64 host reference at the odd shapes (lengths no multiple of the tile, 1/2/4
//! query heads per key/value head, key padding, the action expert's block mask, head dim 40),
//! on fresh random inputs each run (the seed is printed). The plain kernels only: lavapipe has
//! no matrix units, so the cmma forms wait for a GPU.
//!
//! The fused RMSNorm / SwiGLU / RoPE kernels (trainer/src/model/kernels/fused.rs) run there
//! too, against their f64 references and inside a training step.
#![cfg(feature = "wgpu")]

use std::process::Command;

use serde_json::{Value, json};

/// `hyworld ARGS` with `HYWORLD_ATTENTION=attention`: the last JSON line it prints.
fn hyworld_json(args: &[&str], attention: &str) -> Value {
    hyworld_json_with(args, &[("HYWORLD_ATTENTION", attention)])
}

/// `hyworld ARGS` with the variables `env` set: the last JSON line it prints.
fn hyworld_json_with(args: &[&str], env: &[(&str, &str)]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_hyworld"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("start hyworld");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "`hyworld {}` with {env:?} failed ({}): is Mesa's Vulkan driver installed \
         (Debian mesa-vulkan-drivers; ops/test.sh installs it)?\n{stderr}",
        args.join(" "),
        out.status
    );
    let line = stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no JSON line:\n{stdout}"));
    serde_json::from_str(line).unwrap()
}

fn bench_kernels(attention: &str, extra: &[&str]) -> Value {
    let mut args = vec![
        "bench", "kernels", "--device", "wgpu", "--heads", "2", "--seq", "48", "--matmul", "40", "24", "56", "--ce",
        "24", "300", "--iters", "1",
    ];
    args.extend_from_slice(extra);
    hyworld_json(&args, attention)
}

/// Every check ran on the flash kernels (none handed back to burn's), and each of o, dq, dk, dv
/// is within f32 level of the f64 reference, with nothing non-finite.
#[test]
fn the_plain_flash_kernels_match_the_f64_reference_on_mesa_vulkan() {
    let v = bench_kernels("flash_plain", &["--attn", "1", "4", "2", "130", "64"]);
    let a = &v["attention"];
    let checks = a["checks"].as_array().expect("attention.checks");
    assert_eq!(checks.len(), 6, "{a}");
    for c in checks {
        assert_eq!(c["kernel"], "flash", "a check fell back to burn's attention: {c}");
        assert!(c["plan"].as_str().is_some_and(|p| p.starts_with("plain ")), "{c}");
        assert_eq!(c["non_finite_or_missing"], false, "{c}");
        for key in ["o_rel_err", "dq_rel_err", "dk_rel_err", "dv_rel_err"] {
            let e = c[key].as_f64().unwrap_or(f64::NAN);
            assert!(e <= 1e-5, "{key} = {e} in {c} (seed {})", a["seed"]);
        }
    }
    assert!(a["timed"]["fwd_bwd_ms"].as_f64().is_some_and(|t| t > 0.0), "{a}");
}

/// Without `HYWORLD_ATTENTION` the same checks run burn's attention (the variable is what
/// switches the kernels), and they hold too: the reference is not the flash kernels' echo.
#[test]
fn without_the_variable_the_checks_run_burns_attention() {
    let v = bench_kernels("burn", &["--attn", "1", "2", "1", "32", "16"]);
    let checks = v["attention"]["checks"].as_array().expect("attention.checks");
    for c in checks {
        assert_eq!(c["kernel"], "burn", "{c}");
        assert!(c["o_rel_err"].as_f64().is_some_and(|e| e <= 1e-5), "{c}");
    }
}

fn bench_step(device: &str, attention: &str) -> Value {
    let args = ["bench", "step", "--device", device, "--steps", "2", "--warmup", "1", "--set", "train.micro_batch=2"];
    hyworld_json(&args, attention)
}

/// The tiny pre-training step (embedded config, same weights and batch on every device) on
/// wgpu with the flash kernels inside the model's autodiff graph: its first loss is burn's
/// attention's on wgpu and the CPU's (to the 1e-4 the bench rounds to), and the plan it names
/// is the flash kernels'.
#[test]
fn a_training_step_on_the_flash_kernels_has_the_first_loss_of_burns_attention() {
    let cpu = bench_step("cpu", "burn");
    let burn = bench_step("wgpu", "burn");
    let flash = bench_step("wgpu", "flash_plain");
    assert!(flash["flash_plan"].as_str().is_some_and(|p| p.starts_with("plain ")), "{flash}");
    assert!(burn["flash_plan"].is_null(), "{burn}");
    let loss = |v: &Value, key: &str| v[key].as_f64().unwrap_or_else(|| panic!("no {key} in {v}"));
    for (name, v) in [("wgpu burn", &burn), ("wgpu flash", &flash)] {
        let (got, want) = (loss(v, "first_loss"), loss(&cpu, "first_loss"));
        assert!((got - want).abs() <= 2e-4, "{name}: first loss {got}, cpu {want}");
        assert!(loss(v, "final_loss").is_finite(), "{v}");
    }
}

/// The fused kernels' checks (`HYWORLD_FUSED=all`): RMSNorm over 300 columns (no multiple of
/// the 128 units that share a row) and 37 rows, SwiGLU, RoPE of strided queries; each output
/// and input gradient at f32 level against the f64 reference; two AdamW updates through the
/// optimizer (the fused update, clipped gradients) and the gradient norm (the fused partial
/// sums) against AdamW and the norm worked in f64; and the same checks through burn's
/// compositions without the variable.
#[test]
fn the_fused_elementwise_kernels_match_the_f64_reference_on_mesa_vulkan() {
    let args = [
        "bench", "kernels", "--device", "wgpu", "--heads", "1", "--seq", "8", "--matmul", "8", "8", "8", "--ce", "4",
        "16", "--attn", "1", "1", "1", "8", "8", "--iters", "1", "--norm", "37", "300", "--swiglu", "37", "176",
        "--rope", "2", "3", "37", "16", "--adamw", "20011",
    ];
    for fused in ["all", "burn"] {
        let v = hyworld_json_with(&args, &[("HYWORLD_FUSED", fused)]);
        let f = &v["fused"];
        assert_eq!(f["kernels"], fused, "{f}");
        for (op, keys) in [
            ("rms_norm", &["output_rel_err", "dx_rel_err", "dw_rel_err"][..]),
            ("swiglu", &["output_rel_err", "dgate_rel_err", "dup_rel_err"][..]),
            ("rope", &["output_rel_err", "dx_rel_err"][..]),
            ("embedding", &["output_rel_err", "dw_rel_err"][..]),
        ] {
            let c = &f[op];
            assert_eq!(c["non_finite"], false, "{fused} {op}: {c}");
            for key in keys {
                let e = c[*key].as_f64().unwrap_or(f64::NAN);
                assert!(e <= 1e-5, "HYWORLD_FUSED={fused} {op} {key} = {e}: {c}");
            }
        }
        // Whether the fused embedding's backward ran (the check, its warm-up and timed runs).
        let ran = f["embedding"]["fused_backwards"].as_u64().unwrap_or(0);
        assert_eq!(ran > 0, fused == "all", "HYWORLD_FUSED={fused}: {ran} fused embedding backwards");
        let o = &v["optimizer"];
        assert_eq!((&o["kernels"], &o["non_finite"]), (&json!(fused), &json!(false)), "{o}");
        // Whether the fused update and norm ran (two parameters, two updates, one norm) or
        // burn's ops did.
        let calls = if fused == "all" { json!([4, 2]) } else { json!([0, 0]) };
        assert_eq!(o["fused_calls"], calls, "{o}");
        for key in ["update_rel_err", "exp_avg_rel_err", "exp_avg_sq_rel_err", "grad_norm_rel_err"] {
            let e = o[key].as_f64().unwrap_or(f64::NAN);
            assert!(e <= 1e-5, "HYWORLD_FUSED={fused} optimizer {key} = {e}: {o}");
        }
    }
}

/// The tiny pre-training step with every fused kernel inside the model's graph (and the flash
/// attention): the first loss is the CPU's, and two updates later the loss is finite and has
/// moved as the CPU's did (to the 1e-3 that f32 reassociation over two updates allows).
#[test]
fn a_training_step_on_the_fused_kernels_has_the_cpu_losses() {
    let args = ["bench", "step", "--device", "wgpu", "--steps", "2", "--warmup", "1", "--set", "train.micro_batch=2"];
    let cpu_args =
        ["bench", "step", "--device", "cpu", "--steps", "2", "--warmup", "1", "--set", "train.micro_batch=2"];
    let cpu = hyworld_json_with(&cpu_args, &[]);
    let fused = hyworld_json_with(&args, &[("HYWORLD_FUSED", "all"), ("HYWORLD_ATTENTION", "flash_plain")]);
    assert_eq!(fused["fused_kernels"], "all", "{fused}");
    let loss = |v: &Value, key: &str| v[key].as_f64().unwrap_or_else(|| panic!("no {key} in {v}"));
    let (got, want) = (loss(&fused, "first_loss"), loss(&cpu, "first_loss"));
    assert!((got - want).abs() <= 2e-4, "first loss {got}, cpu {want}");
    let (got, want) = (loss(&fused, "final_loss"), loss(&cpu, "final_loss"));
    assert!((got - want).abs() <= 1e-3, "loss after two updates {got}, cpu {want}");
}

/// What the fused kernels are for besides speed: the tiny step's graph after the forward holds
/// fewer bytes in cubecl's pools (read by `bench step --phases`, wgpu now as on cuda) than with
/// burn's compositions, for the same loss, while the model state after the update is the same.
#[test]
fn the_fused_kernels_keep_fewer_bytes_for_the_backward() {
    let args = [
        "bench",
        "step",
        "--device",
        "wgpu",
        "--steps",
        "1",
        "--warmup",
        "0",
        "--phases",
        "--set",
        "train.micro_batch=2",
    ];
    let run = |fused: &str| hyworld_json_with(&args, &[("HYWORLD_FUSED", fused), ("HYWORLD_ATTENTION", "flash_plain")]);
    let (burn, fused) = (run("burn"), run("all"));
    let at = |v: &Value, phase: &str| {
        v["pool_in_use_gib_after"][phase].as_f64().unwrap_or_else(|| panic!("no pool_in_use_gib_after.{phase} in {v}"))
    };
    assert!(at(&fused, "forward") > at(&fused, "optimizer"), "{fused}");
    assert!(at(&fused, "forward") < at(&burn, "forward"), "fused {fused}\nburn {burn}");
    assert_eq!(at(&fused, "optimizer"), at(&burn, "optimizer"), "fused {fused}\nburn {burn}");
    assert_eq!(fused["first_loss"], burn["first_loss"]);
}

/// The fused softmax and cross-entropy of the GPU stack (`HYWORLD_SOFTMAX=fused`,
/// `HYWORLD_CE=fused`), whose rows reduce through shared memory where lavapipe has no plane
/// operations: 135 softmax rows and 37 cross-entropy rows (the last cube of 8 rows part empty),
/// output and gradient against the f64 reference; then the tiny step on them (burn's attention,
/// so the softmax is in the graph) with the CPU's losses.
#[test]
fn the_fused_softmax_and_cross_entropy_match_the_f64_reference_on_mesa_vulkan() {
    let args = [
        "bench", "kernels", "--device", "wgpu", "--heads", "3", "--seq", "45", "--matmul", "8", "8", "8", "--ce", "37",
        "1000", "--attn", "1", "1", "1", "8", "8", "--iters", "1",
    ];
    let fused = [("HYWORLD_SOFTMAX", "fused"), ("HYWORLD_CE", "fused")];
    let v = hyworld_json_with(&args, &fused);
    for op in ["softmax", "cross_entropy"] {
        let c = &v[op];
        assert_eq!(c["kernel"], "fused", "{c}");
        for key in ["output_rel_err", "grad_rel_err"] {
            let e = c[key].as_f64().unwrap_or(f64::NAN);
            assert!(e <= 1e-5, "{op} {key} = {e}: {c}");
        }
    }
    let step = ["bench", "step", "--steps", "2", "--warmup", "1", "--set", "train.micro_batch=2", "--device"];
    let cpu = hyworld_json_with(&[&step[..], &["cpu"]].concat(), &[]);
    let wgpu = hyworld_json_with(&[&step[..], &["wgpu"]].concat(), &fused);
    assert_eq!(wgpu["cross_entropy_kernel"], "fused", "{wgpu}");
    let loss = |v: &Value, key: &str| v[key].as_f64().unwrap_or_else(|| panic!("no {key} in {v}"));
    let (got, want) = (loss(&wgpu, "first_loss"), loss(&cpu, "first_loss"));
    assert!((got - want).abs() <= 2e-4, "first loss {got}, cpu {want}");
    let (got, want) = (loss(&wgpu, "final_loss"), loss(&cpu, "final_loss"));
    assert!((got - want).abs() <= 1e-3, "loss after two updates {got}, cpu {want}");
}
