# Shared by the one-call GPU round scripts (flash-round.sh, steps-round.sh): sourced after BIN,
# L (output dir) and T0 are set. Finds the CUDA libraries cubecl and cuBLAS load at run time and
# gives `run`, which times one command under the round's LIMIT and prints its figures on a line.
for c in /usr/local/cuda /opt/cuda /usr; do
  if [ -f "$c/include/cuda_runtime.h" ]; then export CUDA_PATH=$c; break; fi
done
lib_dir() { dirname "$(ldconfig -p 2>/dev/null | grep -m1 -o "/[^ ]*$1[^ ]*" || find / -name "$1*" 2>/dev/null | head -1)"; }
export LD_LIBRARY_PATH="$(lib_dir libnvrtc.so):$(lib_dir libcublas.so):${CUDA_PATH:-/usr/local/cuda}/lib64:${LD_LIBRARY_PATH:-}" RUST_LOG=${RUST_LOG:-warn}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
left() { echo $(( ${LIMIT:-480} - ($(date +%s) - T0) )); }
# Samples the card's memory.used (MiB) every 0.2 s into $1 while a run goes on.
sample() { while :; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits 2>/dev/null | head -1; sleep 0.2; done > "$1"; }
# `run NAME SECONDS CMD...`: one line with the name, exit code, wall time, sampled peak and the
# JSON figures that matter; the log in $L/NAME.log. Skipped when the round's time is nearly out.
run() {
  local name=$1 lim=$2; shift 2; local l; l=$(left); [ "$l" -lt 25 ] && { echo "== $name skipped (time)"; return 1; }
  [ "$lim" -gt $((l - 5)) ] && lim=$((l - 5)); local t; t=$(date +%s)
  sample "$L/$name.mem" & local sp=$!
  timeout "$lim" "$@" > "$L/$name.log" 2>&1; local rc=$?
  kill "$sp" 2>/dev/null; wait "$sp" 2>/dev/null
  local peak; peak=$(sort -n "$L/$name.mem" 2>/dev/null | tail -1)
  echo "== $name rc=$rc wall=$(( $(date +%s) - t ))s sampled_peak_mib=${peak:-?} $(grep -E '^\{' "$L/$name.log" | tail -1 \
    | grep -o '"\(step_ms_median\|tokens_per_s\|mfu_vs_peak\|mfu\|peak_memory_gib\|first_loss\|final_loss\|pool_in_use_gib_peak\|pool_reserved_gib_max\)":[^,]*' | tr '\n' ' ')$(grep -E '^\{' "$L/$name.log" | tail -1 \
    | grep -o '"flash_nvrtc_calls":\[[0-9,]*\]\|"pool_in_use_gib_after":{[^}]*}' | tr '\n' ' ')"
  [ $rc = 0 ] || grep -v '^\s*[0-9]*: \|^\s*at \|^note\|^stack\|^No backtrace\|^$' "$L/$name.log" | tail -3 | cut -c1-300
  return $rc
}
# The attention part of a `bench kernels` log $1: the worst check and the kernels the checks ran
# on, each check's kernel, plan, errors and NVRTC calls, the timings.
attention_summary() {
  grep -E '^\{' "$1" 2>/dev/null | tail -1 | python3 -c '
import json, sys
a = json.load(sys.stdin)["attention"]
print("   kernel %s plan %s seed %s max_rel_err %.3g non_finite %s kernels %s" % (a["kernel"], a["plan"], a.get("seed"),
      a["max_rel_err"], a["non_finite"], sorted({c["kernel"] for c in a["checks"]})))
for c in a["checks"]:
    print("   %-40s %-22s %-6s %-18s o %.2e dq %.2e dk %.2e dv %.2e nvrtc %s%s" % (c["case"], c["b_h_kv_sq_sk_d"], c["kernel"],
          c["plan"], c["o_rel_err"], c["dq_rel_err"], c["dk_rel_err"], c["dv_rel_err"], c.get("nvrtc_calls"),
          "  NON-FINITE/MISSING" if c["non_finite_or_missing"] else ""))
print("   timed", json.dumps(a["timed"]))' 2>&1 | cut -c1-400
}
# The fused elementwise part (`HYWORLD_FUSED`) of a `bench kernels` log $1: per op, its errors
# against the f64 reference and fwd+bwd ms against burn's composition.
fused_summary() {
  grep -E '^\{' "$1" 2>/dev/null | tail -1 | python3 -c '
import json, sys
f = json.load(sys.stdin)["fused"]
print("   fused kernels: %s" % f["kernels"])
for op in ("rms_norm", "swiglu", "rope"):
    c = f[op]
    errs = " ".join("%s %.2e" % (k[:-8], v) for k, v in c.items() if k.endswith("_rel_err"))
    print("   %-9s %-20s %s non_finite %s  %.3f ms (burn %.3f ms)" % (op, c["shape"], errs, c["non_finite"], c["fwd_bwd_ms"], c["burn_fwd_bwd_ms"]))' 2>&1 | cut -c1-300
}
# `ncu_step SECONDS STEP_LOG VAR=VALUE... -- BIN STEP_ARGS...`: one step of `BIN STEP_ARGS`
# under Nsight Compute (one metric, every launch, at most 8000) with the variables set, as the
# run `ncu-stack`, then its kernels summed by name against STEP_LOG's wall time
# ($L/ncu-summary.txt). ncu writes nothing if it is stopped, so give it the time left.
ncu_step() {
  local seconds=$1 step_log=$2; shift 2; local vars=()
  while [ $# -gt 0 ] && [ "$1" != -- ]; do vars+=("$1"); shift; done; shift
  local ncu; ncu=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
  [ -n "$ncu" ] || { echo "== ncu not found"; return 1; }
  run ncu-stack "$seconds" env "${vars[@]}" "$ncu" --clock-control none --metrics gpu__time_duration.sum --csv \
    --page raw --launch-count 8000 "$@"
  ncu_summary "$L/ncu-stack.log" "$step_log" | tee "$L/ncu-summary.txt"
}
# `ncu_kernels SECONDS "NCU_ARGS" VAR=VALUE... -- BIN ARGS...`: Nsight Compute's occupancy,
# throughput, launch and warp-state sections over the launches NCU_ARGS pick (a -k filter and
# launch counts, split on spaces), as the run `ncu-kernels`; per kernel name, the metrics of its longest launch
# that say what holds it back ($L/ncu-kernels.txt).
ncu_kernels() {
  local seconds=$1; local -a pick; read -ra pick <<< "$2"; shift 2; local vars=()
  while [ $# -gt 0 ] && [ "$1" != -- ]; do vars+=("$1"); shift; done; shift
  local ncu; ncu=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
  [ -n "$ncu" ] || { echo "== ncu not found"; return 1; }
  run ncu-kernels "$seconds" env "${vars[@]}" "$ncu" --clock-control none "${pick[@]}" \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis --section SchedulerStats \
    --csv --page raw "$@"
  python3 - "$L/ncu-kernels.log" <<'PY' 2>&1 | tee "$L/ncu-kernels.txt"
import csv, re, sys
rows = [r for r in csv.reader(open(sys.argv[1], errors="replace")) if len(r) > 3]
head = next(i for i, r in enumerate(rows) if "Kernel Name" in r)
cols = rows[head]; units = rows[head + 1]
name_at = cols.index("Kernel Name"); t_at = cols.index("gpu__time_duration.sum")
longest = {}
for r in rows[head + 2:]:
    try:
        t = float(r[t_at].replace(",", ""))
    except (ValueError, IndexError):
        continue
    if t > longest.get(r[name_at], (-1, None))[0]:
        longest[r[name_at]] = (t, r)
keep = re.compile(r"time_duration|registers|occupancy|warps_active|throughput|pct_of_peak|stalled|bank_conflict"
                  r"|shared_mem|issue_active|inst_executed.avg.per_cycle|pipe_tensor|block_size|grid_size|dram__bytes")
for name, (t, r) in sorted(longest.items()):
    print("== %s" % name[:80])
    for i, c in enumerate(cols):
        if keep.search(c) and i < len(r) and r[i] not in ("", "n/a"):
            print("   %-90s %14s %s" % (c[:90], r[i], units[i] if i < len(units) else ""))
PY
}
# The kernels of an `ncu --metrics gpu__time_duration.sum --csv --page raw` log $1 summed by
# name, against the step wall time in the `bench step` log $2: how much of a step the GPU
# computes, and on what.
ncu_summary() {
  python3 - "$1" "$2" <<'PY' 2>&1
import csv, json, re, sys
rows = [r for r in csv.reader(open(sys.argv[1], errors="replace")) if len(r) > 3]
head = next(i for i, r in enumerate(rows) if "Kernel Name" in r)
cols = rows[head]; name_at = cols.index("Kernel Name"); t_at = cols.index("gpu__time_duration.sum")
unit = rows[head + 1][t_at] if head + 1 < len(rows) else ""
scale = {"nsecond": 1e-6, "usecond": 1e-3, "msecond": 1.0, "second": 1e3}.get(unit.strip(), None)
body = rows[head + 2:] if scale is not None else rows[head + 1:]
scale = scale or 1e-6
by = {}
for r in body:
    try:
        ms = float(r[t_at].replace(",", "")) * scale
    except (ValueError, IndexError):
        continue
    # cubecl names a kernel by its function and a hash of its compile-time arguments.
    k = re.sub(r"_[0-9a-f]{8,}.*$", "", r[name_at])[:90]
    c, t = by.get(k, (0, 0.0)); by[k] = (c + 1, t + ms)
total = sum(t for _, t in by.values()); launches = sum(c for c, _ in by.values())
step = None
for line in open(sys.argv[2], errors="replace"):
    if line.startswith("{"):
        step = json.loads(line).get("step_ms_median")
print("kernel time of one step: %.1f ms in %d launches (unit %r); step wall %s ms -> GPU busy %s"
      % (total, launches, unit, step, "%.0f%%" % (100 * total / step) if step else "?"))
for k, (c, t) in sorted(by.items(), key=lambda kv: -kv[1][1])[:30]:
    print("   %8.2f ms %5.1f%% %6d x  %s" % (t, 100 * t / total, c, k))
PY
}
# The checks of a `bench kernels` log named $1 in $L, one line each: attention, the fused
# elementwise ops and the embedding (with their times against burn's), softmax, cross-entropy
# and matmul, and the optimizer's passes.
stack_checks() {
  grep -E '^\{' "$L/$1.log" | tail -1 | python3 -c '
import json, sys
r = json.load(sys.stdin)
a = r["attention"]; print("   attention max %.2e non_finite %s" % (a["max_rel_err"], a["non_finite"]))
f = r["fused"]
for k in ("rms_norm", "swiglu", "rope", "embedding"):
    if k not in f: continue
    errs = " ".join("%s %s" % (e[:-8], "%.2e" % v if v is not None else "NaN") for e, v in f[k].items() if e.endswith("_rel_err"))
    print("   %-9s %-14s %s non_finite %s %.3f ms (burn %.3f)%s" % (k, f[k]["shape"], errs, f[k]["non_finite"],
          f[k]["fwd_bwd_ms"], f[k]["burn_fwd_bwd_ms"], " fused_backwards %s" % f[k]["fused_backwards"] if "fused_backwards" in f[k] else ""))
for k in ("softmax", "cross_entropy", "matmul"):
    print("   %-13s %-7s out %.2e grad %.2e" % (k, r[k]["kernel"], r[k]["output_rel_err"], r[k]["grad_rel_err"]))
o = r["optimizer"]; print("   optimizer (%s) %s" % (o["kernels"], {k: v for k, v in o.items() if k != "kernels"}))' 2>&1 | cut -c1-400
}
# `stack_kernel_checks BIN VAR=VALUE...`: `bench kernels` with the variables at its default (odd)
# shapes in bf16, head dim 64 (every fused op's check with it) and head dim 128 (the
# attention's), as the runs kernels-bf16 and kernels-d128, each summarised.
stack_kernel_checks() {
  local bin=$1; shift
  run kernels-bf16 40 env "$@" HYWORLD_SOFTMAX=fused "$bin" bench kernels --device cuda --dtype bf16 \
    --attn 2 4 2 128 64 --iters 3
  stack_checks kernels-bf16
  run kernels-d128 40 env "$@" "$bin" bench kernels --device cuda --dtype bf16 --attn 2 32 8 1024 128 --iters 3
  attention_summary "$L/kernels-d128.log" | head -1
}
# `cofinetune_pair BIN VAR=VALUE...`: four co-fine-tuning steps of the tiny config on cuda with
# burn's kernels (ft-burn), then with the variables (ft-stack): their losses by step, the
# stack's tokens/s, and the metrics in $L.
cofinetune_pair() {
  local bin=$1; shift; local w; w=$(mktemp -d)
  local ft=(train --config "$ROOT/configs/tiny-cpu-cofinetune.toml" --set train.steps=4 --set checkpoint.every_steps=1000
            --set job.run_dir="$w/runs" --set checkpoint.url="$w/ckpt" --set train.log_every=1 --set cluster.backend=cuda)
  run ft-burn 40 "$bin" "${ft[@]}" --set job.name=ft-burn
  run ft-stack 40 env "$@" "$bin" "${ft[@]}" --set job.name=ft-stack
  for n in ft-burn ft-stack; do
    echo "   $n: $(grep -o '"step":[0-9]*\|"loss":[0-9.e+-]*' "$w/runs/$n/metrics.jsonl" 2>/dev/null | paste -sd' ' | cut -c1-300)"
    grep -h "trained steps" "$L/$n.log" | sed 's/^/   /'
    cp "$w/runs/$n/metrics.jsonl" "$L/$n.jsonl" 2>/dev/null
  done
}
