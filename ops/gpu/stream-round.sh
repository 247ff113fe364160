#!/usr/bin/env bash
# Round 20, one device call: cuBLAS and the NVRTC flash kernels queued on cubecl's own stream
# (the patched cubecl-cuda in vendor/: no host wait per product or flash call) against the same
# stack waiting twice a call (OLD, round 19's build), beside torch on the same card. In order of
# what matters, so that what LIMIT cuts is the least needed:
#   1. NEW's kernel checks through the stream path (flash forward/backward, cuBLAS, fused CE and
#      elementwise kernels against the f64 host reference);
#   2. the whole stack (flash with both NVRTC passes, cuBLAS, fused CE, HYWORLD_FUSED=all) on
#      bench b 8 and bench-1b b 4: NEW, then OLD;
#   3. torch eager on both configs;
#   4. the tiny job on cuda with the stack, 50 steps (its curve against the CPU's 1.83241 at step
#      50), the co-fine-tuning step on cuda with burn's kernels and with the stack;
#   5. an nsys kernel summary of NEW's bench step (warmup + one step), if nsys is there; then
#      torch.compile on both configs.
# Usage, on the GPU machine, with two `--features cuda` binaries:
#   ops/gpu/stream-round.sh OLD NEW OUT_DIR path/to/torch_pretrain_ref.py
# LIMIT (seconds, default 540) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
OLD=${1:?old hyworld binary}; BIN=${2:?new hyworld binary}; L=${3:?output dir}; TORCH_REF=${4:?torch_pretrain_ref.py}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-540}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all)
run kernels-new 60 "${STACK[@]}" "$BIN" bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --iters 10 \
  --time-matmul 16384 1024 2816; attention_summary "$L/kernels-new.log"; fused_summary "$L/kernels-new.log"
grep -E '^\{' "$L/kernels-new.log" | tail -1 | python3 -c '
import json, sys
r = json.load(sys.stdin)
for k in ("matmul", "cross_entropy"):
    m = r[k]; print("   %-13s %-7s out %.2e grad %.2e %s" % (k, m["kernel"], m["output_rel_err"], m["grad_rel_err"], m.get("timed", "")))' 2>&1
STEP=(bench step --device cuda --dtype bf16 --phases)
B8=(--config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2)
B1=(--config "$ROOT/configs/bench-1b-h100.toml" --steps 4 --warmup 1)
run step-new 60 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B8[@]}"
run step-old 60 "${STACK[@]}" "$OLD" "${STEP[@]}" "${B8[@]}"
run 1b-new 80 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B1[@]}"
run 1b-old 80 "${STACK[@]}" "$OLD" "${STEP[@]}" "${B1[@]}"
for c in bench bench-1b; do
  run "torch-eager-$c" 80 python3 "$TORCH_REF" --config "$c" --eager --steps 10 --warmup 3
  grep -E '^\{' "$L/torch-eager-$c.log" | tail -1 | cut -c1-400
done
# The tiny job on cuda with the whole stack (the first run synthesizes its data, seconds).
W=$(mktemp -d)
TINY=(train --config "$ROOT/configs/tiny-cpu.toml" --set train.steps=50 --set checkpoint.every_steps=1000
      --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=10 --set cluster.backend=cuda)
run tiny-stack 60 "${STACK[@]}" "$BIN" "${TINY[@]}" --set job.name=tiny
FT=(train --config "$ROOT/configs/tiny-cpu-cofinetune.toml" --set train.steps=4 --set checkpoint.every_steps=1000
    --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=1 --set cluster.backend=cuda)
run ft-burn 50 "$BIN" "${FT[@]}" --set job.name=ft-burn
run ft-stack 50 "${STACK[@]}" "$BIN" "${FT[@]}" --set job.name=ft-stack
WIDE=(--set model.hidden_size=1024 --set model.num_hidden_layers=16 --set model.num_attention_heads=16
      --set model.num_key_value_heads=8 --set model.intermediate_size=2816 --set model.latent_hidden_size=1024
      --set train.micro_batch=32 --set cluster.precision=bf16)
run ft-wide 60 "${STACK[@]}" "$BIN" "${FT[@]}" "${WIDE[@]}" --set job.name=ft-wide
for n in tiny ft-burn ft-stack ft-wide; do
  echo "   $n: $(grep -o '"step":[0-9]*\|"loss":[0-9.e+-]*\|"tokens_per_s":[0-9.e+-]*' "$W/runs/$n/metrics.jsonl" 2>/dev/null | paste -sd' ' | cut -c1-400)"
  cp "$W/runs/$n/metrics.jsonl" "$L/$n.jsonl" 2>/dev/null
done
NSYS=$(command -v nsys || ls /opt/nvidia/nsight-systems/*/bin/nsys /usr/local/cuda/bin/nsys 2>/dev/null | head -1)
if [ -n "$NSYS" ]; then
  run nsys-step 120 "${STACK[@]}" "$NSYS" profile -t cuda --stats=false -o "$L/step" -f true \
    "$BIN" bench step --device cuda --dtype bf16 --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 1 --warmup 1
  run nsys-stats 60 "$NSYS" stats -r cuda_gpu_kern_sum -f csv -o "$L/kern" "$L/step.nsys-rep"
  python3 - "$L"/kern*.csv <<'PY' 2>&1 | tee "$L/kern-summary.txt"
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
total = sum(float(r["Total Time (ns)"]) for r in rows)
print("   kernel time over model init + warmup + one step: %.1f ms in %d launches" % (total / 1e6, sum(int(r["Instances"]) for r in rows)))
for r in rows[:18]:
    print("   %6.1f ms %5.1f %% %6s  %s" % (float(r["Total Time (ns)"]) / 1e6, 100 * float(r["Total Time (ns)"]) / total, r["Instances"], r["Name"][:110]))
PY
else
  echo "== nsys not found"
fi
for c in bench bench-1b; do
  run "torch-compile-$c" 150 python3 "$TORCH_REF" --config "$c" --compile --steps 10 --warmup 3
  grep -E '^\{' "$L/torch-compile-$c.log" | tail -1 | cut -c1-400
done
echo "end $(( $(date +%s) - T0 ))s"
