#!/usr/bin/env bash
# Round 23, one device call (written after round 22, not yet run): what the whole stack spends
# a step on, kernel by kernel, and the GPU checks round 22 could not rerun.
#   1. `bench kernels` at its default (odd) shapes, bf16 and f32, with the whole stack: the fused
#      norm and SwiGLU backward now take column-major inputs (round 22's fix), the rest as before;
#      every ‖Δ‖/‖ref‖ must be at bf16 level (≤ 1e-2) and nothing non-finite;
#   2. the stack's bench step (b 8, --phases), the wall time the profile is read against;
#   3. the flash pair at the bench shape ([8, 16, 8, 2048, 64], bf16, causal) timed, then
#      Nsight Compute's sections (occupancy, throughputs, warp stalls) over the three NVRTC
#      kernels of one layer of the step: why they run at a third of torch SDPA's speed;
#   4. Nsight Compute over one step of it (one metric, gpu__time_duration, every launch):
#      the kernels' time summed by name — which ops dominate now (issue 21's must-show).
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/profile-stack-round.sh path/to/hyworld OUT_DIR
# LIMIT (seconds, default 540) bounds the whole run; ncu gets what is left.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-540}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
VARS=(HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all)
STACK=(env "${VARS[@]}")
for dt in bf16 f32; do
  run "kernels-$dt" 40 "${STACK[@]}" HYWORLD_SOFTMAX=fused "$BIN" bench kernels --device cuda --dtype $dt \
    --attn 2 4 2 128 64 --iters 3
  stack_checks "kernels-$dt"
done
ATTN=(bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64)
run attn-bench 40 "${STACK[@]}" "$BIN" "${ATTN[@]}" --iters 10 && attention_summary "$L/attn-bench.log" | tail -1
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch=8)
# The last layer's forward, then its backward's two kernels (the step launches 16 forwards first).
ncu_kernels 100 "-k regex:flash_(forward|dq|dkv)_d64 --launch-skip 15 --launch-count 3" "${VARS[@]}" -- \
  "$BIN" "${STEP[@]}" --steps 1 --warmup 0
run stack 50 "${STACK[@]}" "$BIN" "${STEP[@]}" --steps 6 --warmup 2 --phases
grep -ho '"phase_ms_median":{[^}]*}' "$L/stack.log" | sed 's/^/   /'
ncu_step 400 "$L/stack.log" "${VARS[@]}" -- "$BIN" "${STEP[@]}" --steps 1 --warmup 0
echo "end $(( $(date +%s) - T0 ))s"
