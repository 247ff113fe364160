#!/usr/bin/env bash
# Round 17, one device call: the flash kernels' unrolled tile loads against the round-16 build,
# and where a training step's time goes on one GPU.
#   1. `bench kernels` attention at the bench shape (b 8, 16 heads over 8 KV heads, seq 2048,
#      head dim 64), HYWORLD_ATTENTION=flash, OLD then NEW: o/dq/dk/dv against the f64 host
#      reference at the odd shapes too, and fwd / fwd+bwd times;
#   2. the issue-21 stack (flash, cuBLAS, fused CE) on bench-h100 at batch 8, OLD then NEW, then
#      NEW with --phases (forward / backward / norm / optimizer, each ended by a device sync, and
#      the most cubecl's pools held at those syncs);
#   3. the stack with per-layer checkpointing, and on bench-1b (1.14 B parameters), NEW;
#   4. cubek's matmul families against cuBLAS at the model's GEMM shapes (NEW);
#   5. with the time left, NEW's stack step under Nsight Compute (one metric,
#      gpu__time_duration, every kernel of one step): the kernels' time summed by name, against
#      the step's wall time from 2, says how much of a step the GPU computes and on what;
#   6. `hyworld plan` of each stack config, beside its pools' in-use peak (issue 20).
# Usage, on the GPU machine, with two `--features cuda` binaries:
#   ops/gpu/profile-round.sh OLD_BIN NEW_BIN OUT_DIR
# LIMIT (seconds, default 480) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
OLD=${1:?old hyworld binary}; NEW=${2:?new hyworld binary}; L=${3:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
BIN=$NEW; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
KERNELS=(bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --heads 16 --seq 512 --matmul 256 128 192 --ce 64 1000 --iters 10)
for v in OLD NEW; do
  HYWORLD_ATTENTION=flash run "kernels-$v" 90 "${!v}" "${KERNELS[@]}"; attention_summary "$L/kernels-$v.log"
done
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_MATMUL=cublas HYWORLD_CE=fused)
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch=8)
run stack-OLD 80 "${STACK[@]}" "$OLD" "${STEP[@]}" --steps 6 --warmup 1
run stack-NEW 80 "${STACK[@]}" "$NEW" "${STEP[@]}" --steps 6 --warmup 1
run stack-NEW-phases 80 "${STACK[@]}" "$NEW" "${STEP[@]}" --steps 4 --warmup 1 --phases
grep -E '^\{' "$L/stack-NEW-phases.log" | tail -1 | grep -o '"phase_ms_median":{[^}]*}'
# Issue 20: the stack with per-layer activation checkpointing (cuBLAS this time: round 16's ran
# burn's matmul), for its pools' peak beside the plan's checkpointed total.
run stack-ckpt-NEW-phases 80 "${STACK[@]}" "$NEW" "${STEP[@]}" --set train.activation_checkpointing=layer \
  --steps 4 --warmup 1 --phases
B1=(bench step --config "$ROOT/configs/bench-1b-h100.toml" --device cuda --dtype bf16)
run stack-1b-NEW 110 "${STACK[@]}" "$NEW" "${B1[@]}" --steps 4 --warmup 1 --phases
grep -E '^\{' "$L/stack-1b-NEW.log" | tail -1 | grep -o '"phase_ms_median":{[^}]*}'
# cubek's matmul families at the 284 M model's GEMM shapes, beside cuBLAS: each product of
# cuBLAS waits for the device twice (model/kernels/cublas.rs), a cubek one runs on cubecl's stream.
SHAPES=(16384 1024 1024  16384 1024 512  16384 1024 2816  16384 2816 1024  16384 1024 43008)
TIMED=(); for ((i = 0; i < ${#SHAPES[@]}; i += 3)); do TIMED+=(--time-matmul "${SHAPES[@]:i:3}"); done
for M in cublas double_mma ordered_mma_8 specialized_tma_mma; do
  HYWORLD_MATMUL=$M run "gemm-$M" 60 "$NEW" bench kernels --device cuda --dtype bf16 --iters 5 --attn 1 2 1 64 32 \
    --heads 2 --seq 64 --ce 64 1000 "${TIMED[@]}"
  grep -E '^\{' "$L/gemm-$M.log" | tail -1 | python3 -c '
import json, sys
m = json.load(sys.stdin)["matmul"]
print("   %s check: out %.2e grad %.2e" % (m["kernel"], m["output_rel_err"], m["grad_rel_err"]))
for t in m["timed"]:
    print("   %-18s %-20s %7.2f ms %6.1f TFLOP/s   burn %7.2f ms" % (t["mkn"], m["kernel"], t["fwd_bwd_ms"], t["tflops"], t["burn_fwd_bwd_ms"]))' 2>&1 | cut -c1-300
done
# (The step's first-call compiles and autotune trials run a few extra kernels.)
ncu_step 400 "$L/stack-NEW.log" "${STACK[@]:1}" -- "$NEW" "${STEP[@]}" --steps 1 --warmup 0
# The memory plan (host-side arithmetic) of each config above, beside its pools' in-use peak.
for spec in "stack-NEW-phases bench-h100 8 none" "stack-ckpt-NEW-phases bench-h100 8 layer" "stack-1b-NEW bench-1b-h100 4 none"; do
  set -- $spec
  "$NEW" plan --config "$ROOT/configs/$2.toml" --set train.micro_batch=$3 --set cluster.precision=bf16 \
    --set train.activation_checkpointing=$4 --attention flash --ce fused > "$L/plan-$1.txt" 2>&1
  echo "plan $1: $(grep -E '^device total ' "$L/plan-$1.txt" | head -1 | tr -s ' ' | cut -c1-60)"
done
echo "end $(( $(date +%s) - T0 ))s"
