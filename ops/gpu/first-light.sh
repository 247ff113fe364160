#!/usr/bin/env bash
# First run of the burn-cuda backend on a GPU machine: is the toolchain there (driver, NVRTC,
# headers), does the tiny job train on the GPU, and does one batch's loss on cuda match ndarray
# under the same weights? Usage, on the GPU machine, with a `--features cuda` binary:
#   ops/gpu/first-light.sh path/to/hyworld OUT_DIR
set -uo pipefail
BIN=${1:?hyworld binary}; OUT=${2:?output dir}
mkdir -p "$OUT"; W=$(mktemp -d)
nvidia-smi -L || true
for c in /usr/local/cuda /opt/cuda /usr; do
  if [ -f "$c/include/cuda_runtime.h" ]; then export CUDA_PATH=$c; break; fi
done
echo "CUDA_PATH=${CUDA_PATH:-none}"
NVRTC=$(ldconfig -p 2>/dev/null | grep -m1 -o '/[^ ]*libnvrtc.so[^ ]*' || find / -name 'libnvrtc.so*' 2>/dev/null | head -1)
echo "libnvrtc: ${NVRTC:-none}"
[ -n "${NVRTC:-}" ] && export LD_LIBRARY_PATH="$(dirname "$NVRTC"):${LD_LIBRARY_PATH:-}"
[ -n "${CUDA_PATH:-}" ] && export LD_LIBRARY_PATH="$CUDA_PATH/lib64:${LD_LIBRARY_PATH:-}"
export RUST_LOG=${RUST_LOG:-warn}
common=(--set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set data.url="$W/data/tokens"
        --set data.raw_url="$W/data/raw" --set train.steps=50 --set checkpoint.every_steps=1000 --set train.log_every=10)
echo "== cpu, 50 steps"
"$BIN" train "${common[@]}" --set job.name=cpu 2>&1 | tail -3
echo "== cuda, 50 steps"
time "$BIN" train "${common[@]}" --set job.name=gpu --set cluster.backend=cuda 2>&1 | tail -5
cp "$W/runs/cpu/metrics.jsonl" "$OUT/cpu.jsonl" 2>/dev/null; cp "$W/runs/gpu/metrics.jsonl" "$OUT/gpu.jsonl" 2>/dev/null
echo "== one batch under the cpu run's final weights: ndarray vs cuda"
"$BIN" debug dump-batch "${common[@]}" --out "$W/batch.safetensors" >/dev/null 2>&1
for d in cpu cuda; do
  "$BIN" debug eval-loss "${common[@]}" --checkpoint "$W/ckpt/cpu/step-000000050" --batch "$W/batch.safetensors" --device $d 2>&1 | tail -1
done
echo "== loss curves (step: cpu gpu)"
python3 - "$OUT/cpu.jsonl" "$OUT/gpu.jsonl" <<'PY'
import json, sys
a = [json.loads(l) for l in open(sys.argv[1])]; b = [json.loads(l) for l in open(sys.argv[2])]
for x, y in zip(a, b):
    if x["step"] in (1, 10, 20, 30, 40, 50):
        print(x["step"], round(x["loss"], 4), round(y["loss"], 4), "gpu step_ms", round(y["step_ms"], 1))
PY
