#!/usr/bin/env bash
# Round 27, one short device call: the flash kernels after a refactor that moved their shared
# parts (the query-block cube, the K/V stream, the slices × tile product) into helpers — the
# checks at bench kernels' default shapes (bf16, d 64 and d 128), the pair at the bench shape,
# and the stack's bench step, to compare with rounds 25 and 26.
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/verify-round.sh BIN OUT_DIR
# LIMIT (seconds, default 160) bounds the whole run.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-160}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
VARS=(HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all)
stack_kernel_checks "$BIN" "${VARS[@]}"
run attn-bench 30 env "${VARS[@]}" "$BIN" bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --iters 10 &&
  attention_summary "$L/attn-bench.log" | tail -1
run step-bench 40 env "${VARS[@]}" "$BIN" bench step --device cuda --dtype bf16 \
  --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2
echo "end $(( $(date +%s) - T0 ))s"
