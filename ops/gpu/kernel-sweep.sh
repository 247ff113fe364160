#!/usr/bin/env bash
# One device call (issue 8) for the model's cuda kernels (trainer/src/model/kernels):
#   1. `bench kernels` per matmul kernel with the fused softmax and cross-entropy (the latter is
#      kept for the step runs only if its errors sit at bf16 level): each op's output and gradients
#      against an f64 host reference, and its time against burn's op, at the bench shapes;
#   2. the bf16 bench step at batch 4: burn's kernels, then each cubek matmul family with the
#      fused softmax (same weights and batch: first_loss must agree within bf16);
#   3. the fastest (of those whose first loss agrees with burn's) at batch 8, torch.compile and
#      eager on the same card, the tiny job on it (its loss against the CPU run's 1.8324), NCCL
#      at world size 1 (device gradient path), and the phase times.
# Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/kernel-sweep.sh path/to/hyworld OUT_DIR [TORCH_REF]
# LIMIT (seconds, default 540) bounds the whole run; later steps are skipped when it runs out.
set -uo pipefail
BIN=${1:?hyworld binary}; L=${2:?output dir}; ROOT=$(cd "$(dirname "$0")/../.." && pwd)
TORCH_REF=${3:-$ROOT/../shared/bench/torch_pretrain_ref.py}
T0=$(date +%s); mkdir -p "$L"
for c in /usr/local/cuda /opt/cuda /usr; do
  if [ -f "$c/include/cuda_runtime.h" ]; then export CUDA_PATH=$c; break; fi
done
# NVRTC compiles cubecl's kernels; cuBLAS serves HYWORLD_MATMUL=cublas.
lib_dir() { dirname "$(ldconfig -p 2>/dev/null | grep -m1 -o "/[^ ]*$1[^ ]*" || find / -name "$1*" 2>/dev/null | head -1)"; }
export LD_LIBRARY_PATH="$(lib_dir libnvrtc.so):$(lib_dir libcublas.so):${CUDA_PATH:-/usr/local/cuda}/lib64:${LD_LIBRARY_PATH:-}" RUST_LOG=${RUST_LOG:-error}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
left() { echo $(( ${LIMIT:-540} - ($(date +%s) - T0) )); }
# Each run prints one line: name, exit code, wall time and the JSON figures that matter.
run() {
  local name=$1 lim=$2; shift 2; local l; l=$(left); [ "$l" -lt 25 ] && { echo "== $name skipped"; return; }
  [ "$lim" -gt $((l - 5)) ] && lim=$((l - 5)); local t; t=$(date +%s)
  timeout "$lim" "$@" > "$L/$name.log" 2>&1; local rc=$?
  echo "== $name rc=$rc wall=$(( $(date +%s) - t ))s $(grep -E '^\{' "$L/$name.log" | tail -1 \
    | grep -o '"\(step_ms_median\|tokens_per_s\|model_tflops\|mfu_vs_peak\|peak_memory_gib\|first_loss\|final_loss\|matmul_kernel\|softmax_kernel\|cross_entropy_kernel\)":[^,]*' | tr '\n' ' ')"
  [ $rc = 0 ] || grep -v '^\s*[0-9]*: \|^\s*at \|^note\|^stack\|^No backtrace\|^$' "$L/$name.log" | tail -2 | cut -c1-250
}
MATMULS=${MATMULS:-cublas double_mma specialized_tma_mma}
CE_SHAPE=(4096 43008)  # the cross-entropy check at the bench vocabulary, with the first family only
for M in $MATMULS; do
  HYWORLD_CE=fused HYWORLD_SOFTMAX=fused HYWORLD_MATMUL=$M run "kernels-$M" 50 "$BIN" bench kernels --device cuda --dtype bf16 \
    --heads 16 --seq 1024 --matmul 1024 1024 2048 --ce "${CE_SHAPE[@]}" --iters 10
  grep -E '^\{' "$L/kernels-$M.log" | tail -1; CE_SHAPE=(64 1000)
done
# The fused cross-entropy goes into the step runs only if its check held to bf16 level.
CE_ERR=$(grep -hE '^\{' "$L"/kernels-*.log 2>/dev/null | head -1 | python3 -c 'import json,sys; c=json.load(sys.stdin)["cross_entropy"]; print(max(c["output_rel_err"], c["grad_rel_err"]))' 2>/dev/null)
if [ -n "$CE_ERR" ] && python3 -c "import sys; sys.exit($CE_ERR > 2e-2)"; then export HYWORLD_CE=fused; fi
echo "cross-entropy kernel: ${HYWORLD_CE:-burn} (check error ${CE_ERR:-none})"
STEP=(bench step --config "$ROOT/configs/bench-h100.toml" --device cuda --dtype bf16)
run burn-b4 70 "$BIN" "${STEP[@]}" --set train.micro_batch=4 --steps 3 --warmup 1
for M in $MATMULS; do
  HYWORLD_SOFTMAX=fused HYWORLD_MATMUL=$M run "step-$M" 50 "$BIN" "${STEP[@]}" --set train.micro_batch=4 --steps 3 --warmup 1
done
# The fastest family whose first loss agrees with burn's kernels' within bf16 (2e-2 relative).
first() { grep -E '^\{' "$1" | tail -1 | grep -o '"first_loss":[0-9.e+-]*' | cut -d: -f2; }
REF=$(first "$L/burn-b4.log")
BEST=$(for f in "$L"/step-*.log; do
  ms=$(grep -E '^\{' "$f" | tail -1 | grep -o '"step_ms_median":[0-9.]*' | cut -d: -f2); loss=$(first "$f")
  [ -n "$ms" ] && [ -n "$loss" ] && { [ -z "$REF" ] || python3 -c "import sys; sys.exit(abs($loss-$REF) > 2e-2*abs($REF))"; } \
    && echo "$ms $(basename "$f" .log | cut -c6-)"
done | sort -n | head -1 | cut -d' ' -f2)
echo "fastest matmul kernel: ${BEST:=burn}"
export HYWORLD_MATMUL=$BEST
HYWORLD_SOFTMAX=fused run best-b8 80 "$BIN" "${STEP[@]}" --set train.micro_batch=8 --steps 4 --warmup 1
run torch-compile 110 python3 "$TORCH_REF" --config bench --compile --steps 10
grep -E '^\{' "$L/torch-compile.log" | tail -1 | cut -c1-400
run torch-eager 70 python3 "$TORCH_REF" --config bench --eager --steps 10
grep -E '^\{' "$L/torch-eager.log" | tail -1 | cut -c1-400
W=$(mktemp -d)
HYWORLD_SOFTMAX=fused run tiny-bf16 60 "$BIN" train --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" \
  --set data.url="$W/data/tokens" --set data.raw_url="$W/data/raw" --set train.steps=50 \
  --set cluster.backend=cuda --set cluster.precision=bf16 --set job.name=tiny
grep -h "trained steps" "$L/tiny-bf16.log"
NCCL=$(python3 -c 'import nvidia.nccl, os; print(os.path.join(list(nvidia.nccl.__path__)[0], "lib"))' 2>/dev/null)
mkdir -p /tmp/ncclib && ln -sf "$(ls "$NCCL"/libnccl.so* | head -1)" /tmp/ncclib/libnccl.so
LD_LIBRARY_PATH="/tmp/ncclib:$LD_LIBRARY_PATH" run nccl-1 40 "$BIN" bench allreduce --backend nccl --ranks 1 --mib 64 --iters 5
grep -E '^\{' "$L/nccl-1.log" | tail -1 | cut -c1-400
HYWORLD_SOFTMAX=fused run best-b8-phases 60 "$BIN" "${STEP[@]}" --set train.micro_batch=8 --steps 3 --warmup 1 --phases
grep -E '^\{' "$L/best-b8-phases.log" | tail -1 | grep -o '"phase_ms_median":{[^}]*}'
echo "end $(( $(date +%s) - T0 ))s"
