#!/usr/bin/env bash
# Round 19, one device call: the NVRTC flash kernels (trainer/src/model/kernels/flash.cu) with
# the backward as well as the forward, against the cube kernels and torch's SDPA on one card.
#   1. `bench kernels` at the bench shape (b 8, 16 heads over 8 KV heads, seq 2048, head dim 64):
#      HYWORLD_FLASH_NVRTC unset (the cube kernels), =forward (round 18), =all; each checks o,
#      dq, dk, dv against the f64 host reference at the odd shapes; then =all at head dim 128;
#   2. torch SDPA (flash backend) at the bench shape (ops/gpu/sdpa.py), if torch imports;
#   3. the issue-21 stack step (flash, cuBLAS, fused CE) on bench b 8 and bench-1b b 4 with the
#      cube kernels and with HYWORLD_FLASH_NVRTC=all (first losses must agree to bf16);
#   4. the fused RMSNorm / SwiGLU / RoPE kernels (HYWORLD_FUSED=all) at the bench model's shapes
#      against the f64 reference and burn's compositions, and the steps above with them on too;
#   5. with the time left, the bench step on cubek's TMA matmul instead of cuBLAS (no host
#      waits), and the paper-shape two-layer step with =all (head dim 128).
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/nvrtc-round.sh path/to/hyworld OUT_DIR
# LIMIT (seconds, default 480) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_MATMUL=cublas HYWORLD_CE=fused)
KERNELS=(bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --iters 10)
for passes in none forward all; do
  HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=$passes run "kernels-$passes" 90 "$BIN" "${KERNELS[@]}"; attention_summary "$L/kernels-$passes.log"
  grep -m2 "HYWORLD_FLASH_NVRTC" "$L/kernels-$passes.log" | cut -c1-300
done
HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all run kernels-all-d128 60 "$BIN" bench kernels --device cuda --dtype bf16 \
  --attn 2 32 8 1024 128 --iters 3; attention_summary "$L/kernels-all-d128.log"
HYWORLD_FUSED=all run kernels-fused 60 "$BIN" bench kernels --device cuda --dtype bf16 --attn 1 2 1 128 64 \
  --norm 16384 1024 --swiglu 16384 2816 --rope 8 16 2048 64 --iters 10; fused_summary "$L/kernels-fused.log"
run torch-sdpa 40 python3 "$ROOT/ops/gpu/sdpa.py"; grep -E '^\{' "$L/torch-sdpa.log" | tail -1
STEP=(bench step --device cuda --dtype bf16 --steps 4 --warmup 1 --phases)
run step-cube 80 "${STACK[@]}" "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8
run step-all 80 "${STACK[@]}" HYWORLD_FLASH_NVRTC=all "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8
run step-fused 80 "${STACK[@]}" HYWORLD_FLASH_NVRTC=all HYWORLD_FUSED=all "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8
run 1b-cube 70 "${STACK[@]}" "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-1b-h100.toml"
run 1b-all 70 "${STACK[@]}" HYWORLD_FLASH_NVRTC=all "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-1b-h100.toml"
run 1b-fused 70 "${STACK[@]}" HYWORLD_FLASH_NVRTC=all HYWORLD_FUSED=all "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-1b-h100.toml"
# cubek's TMA family queues its products on cubecl's stream (cuBLAS waits for the device twice
# a product): the same stack with it instead, to see whether the waits cost more than cuBLAS gains.
run step-tma 80 env HYWORLD_ATTENTION=flash HYWORLD_MATMUL=specialized_tma_mma HYWORLD_CE=fused HYWORLD_FLASH_NVRTC=all \
  HYWORLD_FUSED=all "$BIN" "${STEP[@]}" --config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8
run paper2-all 100 "${STACK[@]}" HYWORLD_FLASH_NVRTC=all "$BIN" bench step --config "$ROOT/configs/pretrain-2x16.toml" \
  --set model.num_hidden_layers=2 --set cluster.nodes=1 --set cluster.workers_per_node=1 --set cluster.zero_stage=0 \
  --set cluster.collective=local --set train.micro_batch=2 --device cuda --dtype bf16 --steps 2 --warmup 1
echo "end $(( $(date +%s) - T0 ))s"
