#!/usr/bin/env bash
# Round 22, one device call: the fused optimizer passes (HYWORLD_FUSED's adamw and grad_norm:
# trainer/src/model/kernels/fused_optim.rs) and the fix for cubecl's padded rows (round 21),
# on one card. In order of what matters, so that what LIMIT cuts is the least needed:
#   1. NEW's kernel checks at bench kernels' default (odd) shapes, bf16: attention, the fused
#      norm, SwiGLU, RoPE, softmax and CE, and AdamW and the gradient norm through the optimizer;
#   2. the tiny job on cuda with the whole stack, 50 steps (the CPU reaches 1.83241);
#   3. the whole stack on bench b 8: NEW (HYWORLD_FUSED=all) against PREV (the padded-rows fix
#      alone, the optimizer on burn's ops), then torch eager; bench-1b likewise;
#   4. the paper-shape two-layer step (vocab 184 k, no multiple of 128 bytes: round 19's rose);
#   5. the co-fine-tuning step on cuda (burn's kernels, then the stack); the f32 checks.
# Usage, on the GPU machine, with two `--features cuda` binaries:
#   ops/gpu/optim-round.sh PREV NEW OUT_DIR path/to/torch_pretrain_ref.py
# LIMIT (seconds, default 440) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
PREV=${1:?previous hyworld binary}; BIN=${2:?new hyworld binary}; L=${3:?output dir}; TORCH_REF=${4:?torch_pretrain_ref.py}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-440}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
KERNELS=(env HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_SOFTMAX=fused)
STACK=(env HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused)
run kernels-bf16 40 "${KERNELS[@]}" HYWORLD_FUSED=all "$BIN" bench kernels --device cuda --dtype bf16 --attn 2 4 2 128 64 --iters 5 --adamw 1000003
stack_checks kernels-bf16
W=$(mktemp -d)
TINY=(train --config "$ROOT/configs/tiny-cpu.toml" --set train.steps=50 --set checkpoint.every_steps=1000
      --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=10 --set cluster.backend=cuda)
run tiny-stack 40 "${STACK[@]}" HYWORLD_FUSED=all HYWORLD_SOFTMAX=fused "$BIN" "${TINY[@]}" --set job.name=tiny
echo "   tiny (stack): $(python3 -c "
import json
c={r['step']:r['loss'] for r in map(json.loads,open('$W/runs/tiny/metrics.jsonl')) if 'loss' in r}
print(' '.join('%d:%.5f'%(s,c[s]) for s in (1,10,20,30,40,50) if s in c))" 2>&1 | tail -1)"
cp "$W/runs/tiny/metrics.jsonl" "$L/tiny.jsonl" 2>/dev/null
STEP=(bench step --device cuda --dtype bf16 --phases)
B8=(--config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2)
B1=(--config "$ROOT/configs/bench-1b-h100.toml" --steps 4 --warmup 1)
run step-new 50 "${STACK[@]}" HYWORLD_FUSED=all "$BIN" "${STEP[@]}" "${B8[@]}"
run step-prev 50 "${STACK[@]}" HYWORLD_FUSED=norm,swiglu,rope "$PREV" "${STEP[@]}" "${B8[@]}"
grep -ho '"phase_ms_median":{[^}]*}' "$L/step-new.log" "$L/step-prev.log" 2>/dev/null | sed 's/^/   /'
run torch-eager-bench 60 python3 "$TORCH_REF" --config bench --eager --steps 10 --warmup 3
grep -E '^\{' "$L/torch-eager-bench.log" | tail -1 | cut -c1-300
run 1b-new 75 "${STACK[@]}" HYWORLD_FUSED=all "$BIN" "${STEP[@]}" "${B1[@]}"
run 1b-prev 75 "${STACK[@]}" HYWORLD_FUSED=norm,swiglu,rope "$PREV" "${STEP[@]}" "${B1[@]}"
grep -ho '"phase_ms_median":{[^}]*}' "$L/1b-new.log" "$L/1b-prev.log" 2>/dev/null | sed 's/^/   /'
run paper2 100 "${STACK[@]}" HYWORLD_FUSED=all "$BIN" bench step --config "$ROOT/configs/pretrain-2x16.toml" \
  --set model.num_hidden_layers=2 --set cluster.nodes=1 --set cluster.workers_per_node=1 --set cluster.zero_stage=0 \
  --set cluster.collective=local --set train.micro_batch=2 --device cuda --dtype bf16 --steps 2 --warmup 1
FT=(train --config "$ROOT/configs/tiny-cpu-cofinetune.toml" --set train.steps=4 --set checkpoint.every_steps=1000
    --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=1 --set cluster.backend=cuda)
run ft-burn 50 "$BIN" "${FT[@]}" --set job.name=ft-burn
run ft-stack 40 "${STACK[@]}" HYWORLD_FUSED=all "$BIN" "${FT[@]}" --set job.name=ft-stack
for n in ft-burn ft-stack; do
  echo "   $n: $(grep -o '"step":[0-9]*\|"loss":[0-9.e+-]*' "$W/runs/$n/metrics.jsonl" 2>/dev/null | paste -sd' ' | cut -c1-300)"
  cp "$W/runs/$n/metrics.jsonl" "$L/$n.jsonl" 2>/dev/null
done
run torch-eager-1b 60 python3 "$TORCH_REF" --config bench-1b --eager --steps 10 --warmup 3
grep -E '^\{' "$L/torch-eager-1b.log" | tail -1 | cut -c1-300
run kernels-f32 30 "${KERNELS[@]}" HYWORLD_FUSED=all "$BIN" bench kernels --device cuda --dtype f32 --attn 2 4 2 128 64 --iters 3
stack_checks kernels-f32
echo "end $(( $(date +%s) - T0 ))s"
