#!/usr/bin/env bash
# Round 14, one device call: the flash attention (HYWORLD_ATTENTION, trainer/src/model/kernels/
# flash.rs) on one GPU.
#   1. `bench kernels` at the bench shape (b 8, 16 heads over 8 KV heads, seq 2048, head dim 64)
#      with HYWORLD_ATTENTION=flash (matrix units on bf16), then flash_plain (no matrix units),
#      then flash in f32 (plain): each checks o, dq, dk, dv against an f64 host reference at the
#      bench seq and at odd shapes (lengths no multiple of the tile, 1/2/4 query heads per KV head,
#      key padding, the action expert's block mask, head dim 40) and times fwd and fwd+bwd
#      against burn's explicit attention at the bench shape;
#   2. torch's scaled_dot_product_attention (flash backend) at the same shape, if torch imports;
#   3. the bf16 bench step at batch 4: burn's attention, then the flash variant whose check held
#      (max ‖Δ‖/‖ref‖ ≤ 1e-2, nothing non-finite): the first losses must agree within 2e-2;
#   4. batch 8 with flash, then burn's at batch 8, then flash with HYWORLD_MATMUL=cublas and
#      HYWORLD_CE=fused (the whole issue-21 stack), then torch eager at batch 8 if TORCH_REF is
#      given, as long as LIMIT leaves time;
#   5. batch 8 with per-layer activation checkpointing, and `hyworld plan` of each step run's
#      config, to compare the plan's device total with its measured peak (issue 20).
# Every step line prints step ms, tokens/s, MFU, the first loss and the peak memory (bench step's
# own nvidia-smi figure and this script's 0.2 s nvidia-smi sampling during the run).
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/flash-round.sh path/to/hyworld OUT_DIR [TORCH_REF]
# LIMIT (seconds, default 480) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
TORCH_REF=${3:-}
T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
# 0 when the attention check of log $1 ran on the flash kernels and held to 1e-2 with nothing non-finite.
held() {
  grep -E '^\{' "$1" 2>/dev/null | tail -1 | python3 -c '
import json, sys
a = json.load(sys.stdin)["attention"]
ok = a["max_rel_err"] <= 1e-2 and not a["non_finite"] and all(c["kernel"] == "flash" for c in a["checks"])
sys.exit(0 if ok else 1)' 2>/dev/null
}
KERNELS=(bench kernels --device cuda --attn 8 16 8 2048 64 --heads 16 --seq 512 --matmul 1024 1024 2048 --ce 256 43008)
HYWORLD_ATTENTION=flash run kernels-flash 150 "$BIN" "${KERNELS[@]}" --dtype bf16 --iters 10; attention_summary "$L/kernels-flash.log"
HYWORLD_ATTENTION=flash_plain run kernels-flash-plain 110 "$BIN" "${KERNELS[@]}" --dtype bf16 --iters 3; attention_summary "$L/kernels-flash-plain.log"
HYWORLD_ATTENTION=flash run kernels-flash-f32 80 "$BIN" bench kernels --device cuda --dtype f32 --attn 2 16 8 1024 64 --iters 3
attention_summary "$L/kernels-flash-f32.log"
# torch SDPA, flash backend, at the bench shape (bf16, causal; GQA as torch does it: k/v repeated).
run torch-sdpa 60 python3 "$ROOT/ops/gpu/sdpa.py"; grep -E '^\{' "$L/torch-sdpa.log" | tail -1
# The flash variant for the steps: matrix units if their check held, else the plain kernels.
if held "$L/kernels-flash.log"; then FLASH=flash; elif held "$L/kernels-flash-plain.log"; then FLASH=flash_plain; else FLASH=; fi
echo "flash variant for the steps: ${FLASH:-none (no check held; steps run the burn attention only)}"
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16)
run burn-b4 90 "$BIN" "${STEP[@]}" --set train.micro_batch=4 --steps 3 --warmup 1
first() { grep -E '^\{' "$1" 2>/dev/null | tail -1 | grep -o '"first_loss":[0-9.e+-]*' | cut -d: -f2; }
if [ -n "$FLASH" ]; then
  HYWORLD_ATTENTION=$FLASH run flash-b4 90 "$BIN" "${STEP[@]}" --set train.micro_batch=4 --steps 3 --warmup 1
  REF=$(first "$L/burn-b4.log"); GOT=$(first "$L/flash-b4.log")
  if [ -n "$REF" ] && [ -n "$GOT" ]; then
    python3 -c "import sys; r, g = $REF, $GOT; d = abs(g - r) / abs(r); print('first loss: burn %.4f flash %.4f rel diff %.2e -> %s' % (r, g, d, 'AGREE' if d <= 2e-2 else 'DISAGREE'))"
  fi
  HYWORLD_ATTENTION=$FLASH run flash-b8 100 "$BIN" "${STEP[@]}" --set train.micro_batch=8 --steps 4 --warmup 1
fi
run burn-b8 100 "$BIN" "${STEP[@]}" --set train.micro_batch=8 --steps 3 --warmup 1
if [ -n "$FLASH" ]; then
  HYWORLD_ATTENTION=$FLASH HYWORLD_MATMUL=cublas HYWORLD_CE=fused run flash-cublas-ce-b8 100 "$BIN" "${STEP[@]}" \
    --set train.micro_batch=8 --steps 4 --warmup 1
fi
# Issue 20: the same batch-8 step with per-layer activation checkpointing (peak memory and
# tokens/s beside flash-b8 / burn-b8 above).
HYWORLD_ATTENTION=${FLASH:-} run ckpt-b8 100 "$BIN" "${STEP[@]}" --set train.micro_batch=8 \
  --set train.activation_checkpointing=layer --steps 4 --warmup 1
if [ -n "$TORCH_REF" ]; then
  run torch-eager 80 python3 "$TORCH_REF" --config bench --eager --steps 10
  grep -E '^\{' "$L/torch-eager.log" | tail -1 | cut -c1-400
fi
# Issue 20: the memory plan (host-side arithmetic, no GPU) of the bench shape for each step run
# above, to set beside the measured peaks (peak_memory_gib and sampled_peak_mib of its line).
for spec in "burn-b4 4 explicit burn none" "flash-b4 4 flash burn none" "flash-b8 8 flash burn none" \
            "burn-b8 8 explicit burn none" "flash-cublas-ce-b8 8 flash fused none" "ckpt-b8 8 ${FLASH:-explicit} burn layer"; do
  set -- $spec
  [ -f "$L/$1.log" ] || continue
  "$BIN" plan --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=$2 --set cluster.precision=bf16 \
    --set train.activation_checkpointing=$5 --attention $3 --ce $4 > "$L/plan-$1.txt" 2>&1
  echo "plan $1: $(grep -E '^device total ' "$L/plan-$1.txt" | head -1 | tr -s ' ' | cut -c1-60)"
done
echo "end $(( $(date +%s) - T0 ))s"
