#!/usr/bin/env bash
# Round 18, one device call: the memory plan against cubecl's own accounting at the paper's
# layer shape (issue 20), and the flash forward as CUDA C through NVRTC (issue 21).
#   1. The paper's layer shape with fewer layers: configs/pretrain-2x16.toml (d 4096, 32 heads
#      over 8 KV heads, head dim 128, FFN 14336, vocab 184 k, seq 4608) cut to 2 layers on one
#      rank at micro-batch 2, the issue-21 stack (flash, cuBLAS, fused CE), activation
#      checkpointing off then on, `bench step --phases`: the pools' bytes in use after each
#      phase and their in-use peak sampled every millisecond, beside `hyworld plan` of the same
#      config (collective local: bench step exchanges nothing);
#   2. `bench kernels` at the bench shape with the cube forward, then with
#      HYWORLD_FLASH_NVRTC=forward (checks against the f64 reference, timings), and the nvrtc
#      forward's checks at head dim 128;
#   3. the stack step at bench b 8 with the cube and the nvrtc forward (first losses, tokens/s);
#   4. bench-1b with checkpointing (round 17 had it without), the same pool figures.
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/memory-round.sh path/to/hyworld OUT_DIR
# LIMIT (seconds, default 480) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_MATMUL=cublas HYWORLD_CE=fused)
pools() { grep -E '^\{' "$1" 2>/dev/null | tail -1 | grep -o '"\(phase_ms_median\|pool_in_use_gib_after\)":{[^}]*}' | tr '\n' ' '; echo; }
PAPER=(--config "$ROOT/configs/pretrain-2x16.toml" --set model.num_hidden_layers=2 --set cluster.nodes=1
       --set cluster.workers_per_node=1 --set cluster.zero_stage=0 --set cluster.collective=local --set train.micro_batch=2)
for ck in none layer; do
  run "paper2-$ck" 100 "${STACK[@]}" "$BIN" bench step "${PAPER[@]}" --set train.activation_checkpointing=$ck \
    --device cuda --dtype bf16 --steps 2 --warmup 1 --phases
  pools "$L/paper2-$ck.log"
  "$BIN" plan "${PAPER[@]}" --set cluster.precision=bf16 --set train.activation_checkpointing=$ck --attention flash --ce fused \
    > "$L/plan-paper2-$ck.txt" 2>&1
  grep -E '^(parameters|gradients|f32 master|AdamW|activations|logits|device total)' "$L/plan-paper2-$ck.txt" | tr -s ' ' | cut -c1-70
done
KERNELS=(bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --iters 10)
HYWORLD_ATTENTION=flash run kernels-cube 90 "$BIN" "${KERNELS[@]}"; attention_summary "$L/kernels-cube.log"
HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=forward run kernels-nvrtc 90 "$BIN" "${KERNELS[@]}"; attention_summary "$L/kernels-nvrtc.log"
grep -m3 "HYWORLD_FLASH_FORWARD\|NVRTC" "$L/kernels-nvrtc.log" | cut -c1-300
HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=forward run kernels-nvrtc-d128 60 "$BIN" bench kernels --device cuda --dtype bf16 \
  --attn 2 32 8 1024 128 --iters 3; attention_summary "$L/kernels-nvrtc-d128.log"
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch=8 --steps 4 --warmup 1)
run step-cube 80 "${STACK[@]}" "$BIN" "${STEP[@]}"
run step-nvrtc 80 "${STACK[@]}" HYWORLD_FLASH_NVRTC=forward "$BIN" "${STEP[@]}"
run 1b-ckpt 90 "${STACK[@]}" "$BIN" bench step --config "$ROOT/configs/bench-1b-h100.toml" --device cuda --dtype bf16 \
  --set train.activation_checkpointing=layer --steps 3 --warmup 1 --phases
pools "$L/1b-ckpt.log"
"$BIN" plan --config "$ROOT/configs/bench-1b-h100.toml" --set cluster.precision=bf16 --set train.activation_checkpointing=layer \
  --attention flash --ce fused > "$L/plan-1b-ckpt.txt" 2>&1
grep -E '^device total' "$L/plan-1b-ckpt.txt" | tr -s ' ' | cut -c1-70
echo "end $(( $(date +%s) - T0 ))s"
