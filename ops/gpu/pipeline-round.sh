#!/usr/bin/env bash
# Round 24, one device call: the flash kernels rewritten after round 23's profile (their warps
# waited on global loads): every operand in shared memory, read by ldmatrix; the streamed tiles
# double-buffered by cp.async; the forward at d 64 with 32 query rows a warp; base-2 softmax;
# the mask read on mixed tiles only; D = rowsum(dO ⊙ O) by a CUDA C kernel; and two fused
# passes the profile named: RoPE two columns a unit, the embedding's weight gradient one unit per
# element (HYWORLD_FUSED's new `embed`, in `all`). In order of what
# matters, so that what LIMIT cuts is the least needed:
#   1. NEW's checks at bench kernels' default (odd) shapes, bf16 (the kernels against the f64
#      reference, with the other fused ops, the embedding among them), and at head dim 128;
#   2. the flash pair at the bench shape, OLD against NEW, and torch SDPA;
#   3. the whole stack's step, bench b 8 and bench-1b b 4, NEW against OLD (and NEW without the
#      fused embedding), and torch eager;
#   4. the tiny job on cuda with the stack, 50 steps (the CPU reaches 1.83241);
#   5. Nsight Compute: the new kernels' sections in one layer of the step, then one whole step.
# Usage, on the GPU machine, with two `--features cuda` binaries:
#   ops/gpu/pipeline-round.sh OLD NEW OUT_DIR path/to/torch_pretrain_ref.py
# LIMIT (seconds, default 540) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
OLD=${1:?previous hyworld binary}; BIN=${2:?new hyworld binary}; L=${3:?output dir}; TORCH_REF=${4:?torch_pretrain_ref.py}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-540}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
VARS=(HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all)
STACK=(env "${VARS[@]}")
stack_kernel_checks "$BIN" "${VARS[@]}"
ATTN=(bench kernels --device cuda --dtype bf16 --attn 8 16 8 2048 64 --iters 10)
run attn-new 60 "${STACK[@]}" "$BIN" "${ATTN[@]}" --embed 43008 8 2048 1024 --rope 8 16 2048 64 &&
  attention_summary "$L/attn-new.log" | tail -1 && stack_checks attn-new | grep -E 'rope|embedding'
run attn-old 40 "${STACK[@]}" "$OLD" "${ATTN[@]}" && attention_summary "$L/attn-old.log" | tail -1
run torch-sdpa 40 python3 "$ROOT/ops/gpu/sdpa.py"; grep -E '^\{' "$L/torch-sdpa.log" | tail -1
STEP=(bench step --device cuda --dtype bf16 --phases)
B8=(--config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2)
B1=(--config "$ROOT/configs/bench-1b-h100.toml" --steps 4 --warmup 1)
run step-new 50 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B8[@]}"
run step-old 50 "${STACK[@]}" "$OLD" "${STEP[@]}" "${B8[@]}"
# NEW without the fused embedding gradient (burn's select_assign, as OLD): what that pass gives.
run step-noembed 50 "${STACK[@]}" HYWORLD_FUSED=norm,swiglu,rope,adamw,grad_norm "$BIN" "${STEP[@]}" "${B8[@]}"
grep -ho '"phase_ms_median":{[^}]*}' "$L/step-new.log" "$L/step-old.log" "$L/step-noembed.log" 2>/dev/null | sed 's/^/   /'
run torch-eager-bench 60 python3 "$TORCH_REF" --config bench --eager --steps 10 --warmup 3
grep -E '^\{' "$L/torch-eager-bench.log" | tail -1 | cut -c1-300
run 1b-new 75 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B1[@]}"
run 1b-old 75 "${STACK[@]}" "$OLD" "${STEP[@]}" "${B1[@]}"
grep -ho '"phase_ms_median":{[^}]*}' "$L/1b-new.log" "$L/1b-old.log" 2>/dev/null | sed 's/^/   /'
run torch-eager-1b 60 python3 "$TORCH_REF" --config bench-1b --eager --steps 10 --warmup 3
grep -E '^\{' "$L/torch-eager-1b.log" | tail -1 | cut -c1-300
W=$(mktemp -d)
TINY=(train --config "$ROOT/configs/tiny-cpu.toml" --set train.steps=50 --set checkpoint.every_steps=1000
      --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=10 --set cluster.backend=cuda)
run tiny-stack 40 "${STACK[@]}" HYWORLD_SOFTMAX=fused "$BIN" "${TINY[@]}" --set job.name=tiny
echo "   tiny (stack): $(python3 -c "
import json
c={r['step']:r['loss'] for r in map(json.loads,open('$W/runs/tiny/metrics.jsonl')) if 'loss' in r}
print(' '.join('%d:%.5f'%(s,c[s]) for s in (1,10,20,30,40,50) if s in c))" 2>&1 | tail -1)"
BSTEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch=8)
ncu_kernels 60 "-k regex:flash_(forward|dq|dkv|delta)_d64 --launch-skip 15 --launch-count 4" "${VARS[@]}" -- \
  "$BIN" "${BSTEP[@]}" --steps 1 --warmup 0
ncu_step 120 "$L/step-new.log" "${VARS[@]}" -- "$BIN" "${BSTEP[@]}" --steps 1 --warmup 0
echo "end $(( $(date +%s) - T0 ))s"
