#!/usr/bin/env bash
# Round 25, one device call: the flash kernels' rows per cube chosen by measurement, then the
# issue's must-show with that choice. In order:
#   1. NEW's checks at bench kernels' default (odd) shapes, bf16, d 64 and d 128 (the forward's
#      masking now writes −∞ in its own pass, with FlashAttention's check for rows with no key);
#   2. the flash pair at the bench shape [8, 16, 8, 2048, 64] and at bench-1b's [4, 16, 8, 2048,
#      128] under each HYWORLD_FLASH_ROWS choice that ptxas fits without spilling much (one or
#      two 16-row slices a warp for the forward and dQ), then torch SDPA;
#   3. the fastest choice per head dim in the whole stack's step, bench b 8 and bench-1b b 4,
#      with and without --phases (its device syncs between phases), against torch eager and
#      torch.compile in the same call;
#   4. the co-fine-tuning step on cuda, burn's kernels against the stack; ncu over one step.
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/rows-round.sh NEW OUT_DIR path/to/torch_pretrain_ref.py
# LIMIT (seconds, default 540) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?new hyworld binary}; L=${2:?output dir}; TORCH_REF=${3:?torch_pretrain_ref.py}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-540}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
VARS=(HYWORLD_ATTENTION=flash HYWORLD_FLASH_NVRTC=all HYWORLD_MATMUL=cublas HYWORLD_CE=fused HYWORLD_FUSED=all)
STACK=(env "${VARS[@]}")
stack_kernel_checks "$BIN" "${VARS[@]}"
# `rows NAME VALUE ATTN...`: the pair's fwd and fwd+bwd ms under HYWORLD_FLASH_ROWS=VALUE.
rows() {
  local name=$1 value=$2; shift 2
  echo "$value" > "$L/rows-$name.choice"
  run "rows-$name" 30 "${STACK[@]}" HYWORLD_FLASH_ROWS="$value" "$BIN" bench kernels --device cuda --dtype bf16 \
    --attn "$@" --iters 10 | cut -c1-60
  echo "   rows-$name [$value]: $(grep -E '^\{' "$L/rows-$name.log" | tail -1 | python3 -c '
import json, sys; t = json.load(sys.stdin)["attention"]["timed"]; print("fwd %s ms fwd+bwd %s ms" % (t["fwd_ms"], t["fwd_bwd_ms"]))' 2>&1)"
}
for v in "forward64=128,dq64=64" "forward64=64,dq64=64" "forward64=128,dq64=128" "forward64=64,dq64=128"; do
  rows "d64-${v//[^0-9]/}" "$v" 8 16 8 2048 64
done
for v in "forward128=64,dq128=64" "forward128=128,dq128=64"; do
  rows "d128-${v//[^0-9]/}" "$v" 4 16 8 2048 128
done
run torch-sdpa 40 python3 "$ROOT/ops/gpu/sdpa.py"; grep -E '^\{' "$L/torch-sdpa.log" | tail -1
# The fastest forward + backward per head dim.
BEST=$(python3 - "$L" <<'PY'
import glob, json, sys
best = {}
for f in glob.glob(sys.argv[1] + "/rows-d*.log"):
    d = f.split("rows-d")[1].split("-")[0]
    try:
        line = [l for l in open(f) if l.startswith("{")][-1]
        ms = json.loads(line)["attention"]["timed"]["fwd_bwd_ms"]
        choice = open(f.replace(".log", ".choice")).read().strip()
    except Exception:
        continue
    if d not in best or ms < best[d][0]:
        best[d] = (ms, choice)
print(",".join(c for _, c in best.values()))
PY
)
echo "== best rows: ${BEST:-defaults}"
VARS+=(HYWORLD_FLASH_ROWS="$BEST"); STACK=(env "${VARS[@]}")
STEP=(bench step --device cuda --dtype bf16 --phases)
B8=(--config "$ROOT/configs/bench-h100.toml" --set train.micro_batch=8 --steps 6 --warmup 2)
B1=(--config "$ROOT/configs/bench-1b-h100.toml" --steps 4 --warmup 1)
run step-bench 50 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B8[@]}"
run step-1b 75 "${STACK[@]}" "$BIN" "${STEP[@]}" "${B1[@]}"
# Without --phases (no device sync between the phases, as torch_pretrain_ref.py times a step).
run step-bench-whole 50 "${STACK[@]}" "$BIN" "${STEP[@]:0:6}" "${B8[@]}"
run step-1b-whole 75 "${STACK[@]}" "$BIN" "${STEP[@]:0:6}" "${B1[@]}"
grep -ho '"phase_ms_median":{[^}]*}' "$L/step-bench.log" "$L/step-1b.log" 2>/dev/null | sed 's/^/   /'
for c in bench bench-1b; do
  run "torch-eager-$c" 60 python3 "$TORCH_REF" --config "$c" --eager --steps 10 --warmup 3
  grep -E '^\{' "$L/torch-eager-$c.log" | tail -1 | cut -c1-300
done
for c in bench bench-1b; do
  run "torch-compile-$c" 150 python3 "$TORCH_REF" --config "$c" --compile --steps 10 --warmup 3
  grep -E '^\{' "$L/torch-compile-$c.log" | tail -1 | cut -c1-300
done
cofinetune_pair "$BIN" "${VARS[@]}"
BSTEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch=8)
ncu_step 100 "$L/step-bench.log" "${VARS[@]}" -- "$BIN" "${BSTEP[@]}" --steps 1 --warmup 0
echo "end $(( $(date +%s) - T0 ))s"
