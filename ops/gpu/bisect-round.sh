#!/usr/bin/env bash
# Round 21, one device call: which part of the stack breaks small shapes on cuda. Round 20 saw
# the fused RMSNorm, SwiGLU and cross-entropy checks fail at bench kernels' default shapes
# (37 x 300, 37 x 176, 64 x 1000; bf16) and the tiny job (f32, d 64) fall to 5.61 instead of
# the CPU's 1.83 at step 50 with the whole stack, while the bench-shape checks and steps held.
# Each run below turns on one part, on the stream-queued build (NEW) and on round 19's (OLD).
# Usage: ops/gpu/bisect-round.sh OLD NEW OUT_DIR
set -uo pipefail
OLD=${1:?old hyworld binary}; BIN=${2:?new hyworld binary}; L=${3:?output dir}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
LIMIT=${LIMIT:-240}; T0=$(date +%s); mkdir -p "$L"
source "$ROOT/ops/gpu/lib.sh"
CHECK=(bench kernels --device cuda --attn 1 2 1 64 64 --iters 1)
summary() {
  grep -E '^\{' "$L/$1.log" | tail -1 | python3 -c '
import json, sys
r = json.load(sys.stdin); f = r["fused"]
out = ["%s %s" % (k, " ".join("%s %.1e" % (e[:-8], v) for e, v in f[k].items() if e.endswith("_rel_err"))) for k in ("rms_norm", "swiglu", "rope")]
ce = r["cross_entropy"]; out.append("ce(%s) out %.1e grad %.1e" % (ce["kernel"], ce["output_rel_err"], ce["grad_rel_err"]))
sm = r["softmax"]; out.append("softmax(%s) out %.1e grad %.1e" % (sm["kernel"], sm["output_rel_err"], sm["grad_rel_err"]))
print("   " + " | ".join(out))' 2>&1 | cut -c1-400
}
for dt in bf16 f32; do
  for b in OLD NEW; do
    exe=$OLD; [ $b = NEW ] && exe=$BIN
    run "k-$b-$dt" 30 env HYWORLD_FUSED=all HYWORLD_CE=fused HYWORLD_SOFTMAX=fused "$exe" "${CHECK[@]}" --dtype $dt; summary "k-$b-$dt"
  done
done
run k-NEW-bf16-big 30 env HYWORLD_FUSED=all HYWORLD_CE=fused "$BIN" "${CHECK[@]}" --dtype bf16 --norm 256 1024 --swiglu 256 2816 --ce 256 4096; summary k-NEW-bf16-big
run k-NEW-bf16-odd 30 env HYWORLD_FUSED=all HYWORLD_CE=fused "$BIN" "${CHECK[@]}" --dtype bf16 --norm 300 37 --swiglu 512 300 --ce 64 4096; summary k-NEW-bf16-odd
W=$(mktemp -d)
TINY=(train --config "$ROOT/configs/tiny-cpu.toml" --set train.steps=50 --set checkpoint.every_steps=1000
      --set job.run_dir="$W/runs" --set checkpoint.url="$W/ckpt" --set train.log_every=10 --set cluster.backend=cuda)
tiny() { local name=$1 exe=$2; shift 2; run "tiny-$name" 40 env HYWORLD_ATTENTION=flash "$@" "$exe" "${TINY[@]}" --set job.name=$name
  echo "   tiny $name: $(python3 -c "
import json,sys
c={r['step']:r['loss'] for r in map(json.loads,open('$W/runs/$name/metrics.jsonl')) if 'loss' in r}
print(' '.join('%d:%.5f'%(s,c[s]) for s in (1,10,50) if s in c))" 2>&1 | tail -1)"; }
tiny flash "$BIN"
tiny cublas "$BIN" HYWORLD_MATMUL=cublas
tiny cublas-old "$OLD" HYWORLD_MATMUL=cublas
tiny ce "$BIN" HYWORLD_CE=fused
tiny norm "$BIN" HYWORLD_FUSED=norm
tiny swiglu "$BIN" HYWORLD_FUSED=swiglu
tiny rope "$BIN" HYWORLD_FUSED=rope
echo "end $(( $(date +%s) - T0 ))s"
