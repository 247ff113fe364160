#!/usr/bin/env bash
# Round 16, the second device call of issue 21 (after flash-round.sh): what that round leaves.
#   1. the GEMMs at the model's shapes (bench: 16384 tokens; bench-1b: 8192), forward and both
#      backward products: HYWORLD_MATMUL=cublas against burn's matmul (`bench kernels
#      --time-matmul`) and torch.matmul, same card;
#   2. bench-1b (d 2048, 20 layers, batch 4): the whole issue-21 stack (flash attention, cuBLAS,
#      fused CE), torch eager and torch.compile; torch.compile at bench (batch 8);
#   3. the tiny job, 50 steps, on cuda (f32, flash) beside the same job on this machine's CPU:
#      the loss every 10 steps of both; then on cuda with NCCL at world size 1 and ZeRO stage 2
#      (the sharded optimizer's device path: reduce-scatter and all-gather on burn's buffers);
#   4. the co-fine-tuning step on cuda (tiny shape from random weights, 4 steps): burn's
#      attention, then flash: first loss of each and tokens/s; then at the bench width;
#   5. bench-1b with burn's kernels and with activation checkpointing, time permitting.
# Usage, on the GPU machine, with a `--features cuda` binary and torch_pretrain_ref.py (the tiny
# datasets are synthesized under runs/data/ by the first run that needs them, seconds):
#   ops/gpu/steps-round.sh path/to/hyworld OUT_DIR TORCH_REF
# LIMIT (seconds, default 480) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
TORCH_REF=${3:?torch_pretrain_ref.py}
T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
SHAPES=(16384 1024 1024  16384 1024 512  16384 1024 2816  16384 2816 1024  16384 1024 43008
        8192 2048 2048  8192 2048 1024  8192 2048 5632  8192 5632 2048  8192 2048 43008)
TIMED=(); for ((i = 0; i < ${#SHAPES[@]}; i += 3)); do TIMED+=(--time-matmul "${SHAPES[@]:i:3}"); done
HYWORLD_MATMUL=cublas run gemm-cublas 90 "$BIN" bench kernels --device cuda --dtype bf16 --iters 5 "${TIMED[@]}"
grep -E '^\{' "$L/gemm-cublas.log" | tail -1 | python3 -c '
import json, sys
m = json.load(sys.stdin)["matmul"]
print("   checked %s at %s: out %.2e grad %.2e" % (m["kernel"], m["mkn"], m["output_rel_err"], m["grad_rel_err"]))
for t in m["timed"]:
    print("   %-18s ours %7.2f ms %6.1f TFLOP/s   burn %7.2f ms %6.1f TFLOP/s" % (t["mkn"], t["fwd_bwd_ms"], t["tflops"], t["burn_fwd_bwd_ms"], t["burn_tflops"]))' 2>&1
cat > "$L/gemm.py" <<PY
import json, torch
s = [int(x) for x in "${SHAPES[*]}".split()]
out = []
for m, k, n in zip(s[0::3], s[1::3], s[2::3]):
    a = torch.randn(m, k, device="cuda", dtype=torch.bfloat16)
    b = torch.randn(k, n, device="cuda", dtype=torch.bfloat16)
    g = torch.randn(m, n, device="cuda", dtype=torch.bfloat16)
    f = lambda: (a @ b, g @ b.T, a.T @ g)
    for _ in range(3): f()
    torch.cuda.synchronize(); e = [torch.cuda.Event(enable_timing=True) for _ in range(2)]
    e[0].record()
    for _ in range(10): f()
    e[1].record(); torch.cuda.synchronize(); ms = e[0].elapsed_time(e[1]) / 10
    out.append({"mkn": [m, k, n], "torch_fwd_bwd_ms": round(ms, 3), "tflops": round(6.0 * m * k * n / ms / 1e9, 1)})
    print("   %-18s torch %7.2f ms %6.1f TFLOP/s" % ([m, k, n], ms, 6.0 * m * k * n / ms / 1e9))
print(json.dumps({"torch": torch.__version__, "gemms": out}))
PY
run torch-gemm 60 python3 "$L/gemm.py"; grep '^   ' "$L/torch-gemm.log"
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_MATMUL=cublas HYWORLD_CE=fused)
B1=(bench step --config "$ROOT/configs/bench-1b-h100.toml" --device cuda --dtype bf16)
run stack-1b 110 "${STACK[@]}" "$BIN" "${B1[@]}" --steps 4 --warmup 1
run torch-eager-1b 80 python3 "$TORCH_REF" --config bench-1b --eager --steps 10
grep -E '^\{' "$L/torch-eager-1b.log" | tail -1 | cut -c1-400
run torch-compile-1b 130 python3 "$TORCH_REF" --config bench-1b --compile --steps 10
grep -E '^\{' "$L/torch-compile-1b.log" | tail -1 | cut -c1-400
run torch-compile 110 python3 "$TORCH_REF" --config bench --compile --steps 10
grep -E '^\{' "$L/torch-compile.log" | tail -1 | cut -c1-400
# The tiny job on the CPU of this machine and on cuda (the first run synthesizes its data).
W=$(mktemp -d)
TINY=(train --config "$ROOT/configs/tiny-cpu.toml" --set train.steps=50 --set checkpoint.every_steps=1000
      --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=10)
run tiny-cpu 60 "$BIN" "${TINY[@]}" --set job.name=cpu
HYWORLD_ATTENTION=flash run tiny-cuda 60 "$BIN" "${TINY[@]}" --set job.name=gpu --set cluster.backend=cuda
HYWORLD_ATTENTION=flash run tiny-nccl-zero2 60 "$BIN" "${TINY[@]}" --set job.name=zero2 --set cluster.backend=cuda \
  --set cluster.collective=nccl --set cluster.zero_stage=2 --set cluster.bucket_mib=0.25
python3 - "$W/runs/cpu/metrics.jsonl" "$W/runs/gpu/metrics.jsonl" "$W/runs/zero2/metrics.jsonl" <<'PY' 2>&1
import json, sys
def curve(p):
    try:
        return {r["step"]: r["loss"] for r in map(json.loads, open(p)) if "loss" in r and "step" in r}
    except OSError:
        return {}
cpu, gpu, zero2 = (curve(p) for p in sys.argv[1:4])
for s in (1, 10, 20, 30, 40, 50):
    print("   tiny step %2d: cpu %s cuda %s cuda+nccl+zero2 %s" % (s, cpu.get(s, "-"), gpu.get(s, "-"), zero2.get(s, "-")))
PY
for n in cpu gpu zero2; do cp "$W/runs/$n/metrics.jsonl" "$L/tiny-$n.jsonl" 2>/dev/null; done
# Co-fine-tuning on cuda from random weights: burn's attention, then flash (same weights, batch).
FT=(train --config "$ROOT/configs/tiny-cpu-cofinetune.toml" --set train.steps=4 --set checkpoint.every_steps=1000
    --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=1 --set cluster.backend=cuda)
run ft-burn 60 "$BIN" "${FT[@]}" --set job.name=ft-burn
HYWORLD_ATTENTION=flash run ft-flash 60 "$BIN" "${FT[@]}" --set job.name=ft-flash
WIDE=(--set model.hidden_size=1024 --set model.num_hidden_layers=16 --set model.num_attention_heads=16
      --set model.num_key_value_heads=8 --set model.intermediate_size=2816 --set model.latent_hidden_size=1024
      --set train.micro_batch=32 --set cluster.precision=bf16)
run ft-wide 90 "${STACK[@]}" "$BIN" "${FT[@]}" "${WIDE[@]}" --set job.name=ft-wide
for n in ft-burn ft-flash ft-wide; do
  echo "   $n: $(grep -o '"step":[0-9]*\|"loss":[0-9.e+-]*\|"tokens_per_s":[0-9.e+-]*' "$W/runs/$n/metrics.jsonl" 2>/dev/null | paste -sd' ' | cut -c1-300)"
  cp "$W/runs/$n/metrics.jsonl" "$L/$n.jsonl" 2>/dev/null
done
run burn-1b 100 "$BIN" "${B1[@]}" --steps 3 --warmup 1
run stack-ckpt-1b 100 "${STACK[@]}" "$BIN" "${B1[@]}" --set train.activation_checkpointing=layer --steps 4 --warmup 1
for spec in "stack-1b none" "stack-ckpt-1b layer"; do
  set -- $spec
  [ -f "$L/$1.log" ] || continue
  "$BIN" plan --config "$ROOT/configs/bench-1b-h100.toml" --set cluster.precision=bf16 \
    --set train.activation_checkpointing=$2 --attention flash --ce fused > "$L/plan-$1.txt" 2>&1
  echo "plan $1: $(grep -E '^device total ' "$L/plan-$1.txt" | head -1 | tr -s ' ' | cut -c1-60)"
done
echo "end $(( $(date +%s) - T0 ))s"
