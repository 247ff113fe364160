#!/usr/bin/env bash
# The bf16 bench step (f32 master weights) over burn-cubecl's matmul kernels (HYWORLD_MATMUL,
# vendor/README.md) with the fused softmax kernels on (HYWORLD_SOFTMAX=fused), then the best
# kernel without them (isolates the fused softmax: same first loss, same final loss within bf16),
# torch.compile on the same card, and the tiny job in bf16 against the CPU run's loss.
# Usage, on the GPU machine, with a `--features cuda` binary (one call, ~6 min):
#   ops/gpu/kernel-sweep.sh path/to/hyworld OUT_DIR [micro_batch]
set -uo pipefail
BIN=${1:?hyworld binary}; OUT=${2:?output dir}; MB=${3:-4}
mkdir -p "$OUT"; W=$(mktemp -d); ROOT=$(cd "$(dirname "$0")/../.." && pwd)
for c in /usr/local/cuda /opt/cuda /usr; do
  if [ -f "$c/include/cuda_runtime.h" ]; then export CUDA_PATH=$c; break; fi
done
NVRTC=$(ldconfig -p 2>/dev/null | grep -m1 -o '/[^ ]*libnvrtc.so[^ ]*' || find / -name 'libnvrtc.so*' 2>/dev/null | head -1)
[ -n "${NVRTC:-}" ] && export LD_LIBRARY_PATH="$(dirname "$NVRTC"):${LD_LIBRARY_PATH:-}"
[ -n "${CUDA_PATH:-}" ] && export LD_LIBRARY_PATH="$CUDA_PATH/lib64:${LD_LIBRARY_PATH:-}"
export RUST_LOG=${RUST_LOG:-error}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16 --set train.micro_batch="$MB")
# Each run prints one line: its name, exit code, wall time and the bench JSON's figures.
run() {
  local name=$1 limit=$2; shift 2; local t0; t0=$(date +%s)
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1; local rc=$?
  echo "== $name rc=$rc wall=$(( $(date +%s) - t0 ))s $(grep -E '^\{' "$OUT/$name.log" | tail -1 \
    | grep -o '"\(step_ms_median\|tokens_per_s\|peak_memory_gib\|first_loss\|final_loss\)":[0-9.]*' | tr '\n' ' ')"
  [ $rc = 0 ] || grep -v '^\s*[0-9]*: \|^\s*at \|^note\|^stack\|^No backtrace\|^$' "$OUT/$name.log" | tail -2 | cut -c1-250
}
for M in ${MATMULS:-auto specialized_tma_mma double_mma simple_tma_mma ordered_mma_8 simple_mma}; do
  HYWORLD_SOFTMAX=fused HYWORLD_MATMUL=$M run "mm-$M" 60 "$BIN" "${STEP[@]}" --steps 3 --warmup 1
done
BEST=$(for f in "$OUT"/mm-*.log; do
  ms=$(grep -E '^\{' "$f" | tail -1 | grep -o '"step_ms_median":[0-9.]*' | cut -d: -f2)
  [ -n "$ms" ] && echo "$ms $(basename "$f" .log | cut -c4-)"
done | sort -n | head -1 | cut -d' ' -f2)
echo "best matmul kernel: ${BEST:-none}"
HYWORLD_MATMUL=${BEST:-auto} run best-unfused 60 "$BIN" "${STEP[@]}" --steps 3 --warmup 1
HYWORLD_SOFTMAX=fused HYWORLD_MATMUL=${BEST:-auto} run best-phases 90 "$BIN" "${STEP[@]}" --steps 5 --warmup 1 --phases
grep -E '^\{' "$OUT/best-phases.log" | tail -1 | grep -o '"phase_ms_median":{[^}]*}'
# The PyTorch reference: ../shared/bench beside the checkout, or carried (TORCH_REF=path).
TORCH_REF=${TORCH_REF:-$ROOT/../shared/bench/torch_pretrain_ref.py}
run torch-compile 120 python3 "$TORCH_REF" --config bench --compile --steps 10
grep -E '^\{' "$OUT/torch-compile.log" | tail -1 | cut -c1-300
common=(--set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set data.url="$W/data/tokens"
        --set data.raw_url="$W/data/raw" --set train.steps=50 --set checkpoint.every_steps=1000)
HYWORLD_SOFTMAX=fused HYWORLD_MATMUL=${BEST:-auto} run tiny-bf16 120 "$BIN" train "${common[@]}" \
  --set job.name=gpu --set cluster.backend=cuda --set cluster.precision=bf16
run tiny-cpu 120 "$BIN" train "${common[@]}" --set job.name=cpu
grep -h "trained steps" "$OUT"/tiny-*.log
