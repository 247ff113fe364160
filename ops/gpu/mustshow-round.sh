#!/usr/bin/env bash
# Round 26, one device call: what round 25 left of the issue's must-show, with its choice of
# rows (HYWORLD_FLASH_ROWS=forward64=64, the default since): the stack's step on bench-1b b 4
# and bench b 8 (no --phases) against torch eager and torch.compile on bench-1b in the same
# call; the co-fine-tuning step on cuda, burn's kernels against the stack; ncu over one bench
# step (which kernels dominate now).
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/mustshow-round.sh NEW OUT_DIR path/to/torch_pretrain_ref.py
# LIMIT (seconds, default 400) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?new hyworld binary}; L=${2:?output dir}; TORCH_REF=${3:?torch_pretrain_ref.py}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-400}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
VARS=(HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all
      HYWORLD_FLASH_ROWS=forward64=64)
STACK=(env "${VARS[@]}")
STEP=(bench step --device cuda --dtype bf16)
B8=(--config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2)
B1=(--config "$ROOT/configs/bench-1b-h100.toml" --steps 4 --warmup 1)
run step-1b 75 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B1[@]}"
run torch-eager-bench-1b 60 python3 "$TORCH_REF" --config bench-1b --eager --steps 10 --warmup 3
run torch-compile-bench-1b 200 python3 "$TORCH_REF" --config bench-1b --compile --steps 10 --warmup 3
grep -hE '^\{' "$L/torch-eager-bench-1b.log" "$L/torch-compile-bench-1b.log" | cut -c1-300
run step-bench 50 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B8[@]}"
cofinetune_pair "$BIN" "${VARS[@]}"
ncu_step 100 "$L/step-bench.log" "${VARS[@]}" -- "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-h100.toml" \
  --set train.micro_batch=8 --steps 1 --warmup 0
echo "end $(( $(date +%s) - T0 ))s"
