#!/usr/bin/env bash
# Bit-for-bit check of a refactor: run the same short jobs of every stage with two hyworld
# binaries (say, main's and the change's) and compare what they wrote — every deterministic key
# of every metrics line as exact text, the dataset's shard checksums, and every checkpoint's
# model and optimizer files tensor for tensor (header entries and data bytes; raw clips are
# written with their metadata in hash order, so their bytes are compared as contents).
#   ops/compare-curves.sh OLD_BIN NEW_BIN [WORK_DIR]
# Exits non-zero, naming the job and the first difference, if anything differs.
set -euo pipefail
OLD=${1:?old hyworld binary}; NEW=${2:?new hyworld binary}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
WORK=${3:-$(mktemp -d "${TMPDIR:-/tmp}/hyworld-compare.XXXXXX")}
DATA=(--set data.num_clips=12 --set data.holdout_clips=3)
SMALL=(--set train.steps=12 --set checkpoint.every_steps=6 --set train.log_every=1)

# run NAME BIN_LABEL ARGS… : one job in $WORK/<label>/ (its own data, runs, checkpoints).
run() {
  local name=$1 label=$2; shift 2
  local bin=$OLD; [ "$label" = new ] && bin=$NEW
  local dir=$WORK/$label
  mkdir -p "$dir"
  (cd "$dir" && "$bin" "$@" \
      --set job.run_dir="$dir/runs" --set checkpoint.url="$dir/ckpt" \
      --set data.url="$dir/data/tokens" --set data.raw_url="$dir/data/raw" \
      > "$dir/$name.out" 2> "$dir/$name.err") \
    || { echo "$label $name failed:"; tail -5 "$dir/$name.err"; exit 1; }
}

both() { local name=$1; shift; run "$name" old "$@"; run "$name" new "$@"; }

both pretrain train "${DATA[@]}" "${SMALL[@]}" --set job.name=pt
both pretrain-4ranks train "${DATA[@]}" "${SMALL[@]}" --set job.name=pt4 \
  --set cluster.workers_per_node=4 --set train.micro_batch=2
INIT_OLD=$(ls -d "$WORK/old/ckpt/pt/step-"* | tail -1); INIT_NEW=$(ls -d "$WORK/new/ckpt/pt/step-"* | tail -1)
FT=(--config "$ROOT/configs/tiny-cpu-cofinetune.toml" "${DATA[@]}" "${SMALL[@]}")
run flow old train "${FT[@]}" --set job.name=flow --init "$INIT_OLD"
run flow new train "${FT[@]}" --set job.name=flow --init "$INIT_NEW"
run selection old train "${FT[@]}" --set job.name=sel --set cofinetune.head=selection \
  --set cofinetune.num_anchors=8 --set cofinetune.anchors_url="$WORK/old/anchors.safetensors" --init "$INIT_OLD"
run selection new train "${FT[@]}" --set job.name=sel --set cofinetune.head=selection \
  --set cofinetune.num_anchors=8 --set cofinetune.anchors_url="$WORK/new/anchors.safetensors" --init "$INIT_NEW"
both vq train "${DATA[@]}" "${SMALL[@]}" --set job.name=vq --set job.stage=vq --set vq.channels=4 \
  --set train.micro_batch=2
both vae train "${DATA[@]}" "${SMALL[@]}" --set job.name=vae --set job.stage=vae --set vae.channels=4 \
  --set vae.temporal_channels=8 --set vae.text_dim=8 --set vae.disc_channels=4 --set vae.gan_start_step=6 \
  --set train.micro_batch=2
both launch launch "$ROOT/configs/tiny-cpu-4w.toml" "${DATA[@]}" "${SMALL[@]}" --set job.name=launch

python3 - "$WORK" <<'EOF'
import hashlib, json, pathlib, sys
work = pathlib.Path(sys.argv[1])
wall = {"tokens_per_s", "step_ms", "compute_ms", "collective_ms", "checkpoint_pause_ms",
        "checkpoint_upload_mb_per_s", "allreduce_busbw_gbps", "rank_compute_ms", "straggler_scores"}
failed = []
def lines(path):
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()]
for old_metrics in sorted((work / "old/runs").glob("*/metrics.jsonl")):
    job = old_metrics.parent.name
    new_metrics = work / "new/runs" / job / "metrics.jsonl"
    a, b = lines(old_metrics), lines(new_metrics)
    if len(a) != len(b):
        failed.append(f"{job}: {len(a)} vs {len(b)} metrics lines")
        continue
    for la, lb in zip(a, b):
        keys = (set(la) | set(lb)) - wall
        for k in sorted(keys):
            if json.dumps(la.get(k)) != json.dumps(lb.get(k)):
                failed.append(f"{job} step {la.get('step')}: {k} {la.get(k)!r} vs {lb.get(k)!r}")
    print(f"{job}: {len(a)} metrics lines compared")
def contents(path):
    """A safetensors file as (header as a dict, data bytes): the same tensors and metadata
    compare equal whatever order a writer put the header keys in."""
    b = path.read_bytes()
    n = int.from_bytes(b[:8], "little")
    return json.loads(b[8:8 + n]), b[8 + n:]
for old_file in sorted((work / "old").rglob("*.safetensors")):
    rel = old_file.relative_to(work / "old")
    new_file = work / "new" / rel
    if not new_file.exists() or contents(old_file) != contents(new_file):
        failed.append(f"{rel}: differs")
n_files = len([f for f in (work / "old").rglob("*.safetensors")])
print(f"{n_files} safetensors files compared (clips, shards, tokenizers, anchors, checkpoints)")
if failed:
    print("DIFFERENT:\n  " + "\n  ".join(failed[:40]) + (f"\n  … {len(failed) - 40} more" if len(failed) > 40 else ""))
    sys.exit(1)
print(f"bit-identical: every metrics key and file ({work})")
EOF
