#!/bin/bash
# HyWorldVLA pre-training on a Slurm cluster: 2 nodes × 16 GPUs, one worker task per GPU, and
# the coordinator as an extra step on the first node. Submit from the repository root:
#   HYWORLD_TOKEN=$(openssl rand -hex 16) sbatch ops/slurm/hyworld-2x16.sbatch
# Knobs (environment): HYWORLD_RING_HOST (this node's address for the ring; default hostname -f),
# HYWORLD_BIN (default: hyworld on PATH), HYWORLD_CONFIG (default
# configs/pretrain-2x16.toml), HYWORLD_SET (extra "--set k=v ..." flags), MASTER_PORT (29400;
# metrics on +1), HYWORLD_GPUS_PER_TASK (1; 0 on CPU-only test clusters), HYWORLD_WORKER_RESTARTS (3).
# A worker that dies is restarted in place (the loop below plays the restart policy), registers
# again, and the job resumes from the last committed checkpoint; a requeued job (--requeue,
# SLURM_RESTART_COUNT > 0) resumes from the newest checkpoint.
#SBATCH --job-name=hyworld
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=16
#SBATCH --gpus-per-node=16
#SBATCH --cpus-per-task=8
#SBATCH --exclusive
#SBATCH --requeue
#SBATCH --output=hyworld-%j.out
set -euo pipefail

export HYWORLD_BIN=${HYWORLD_BIN:-hyworld}
export HYWORLD_CONFIG=${HYWORLD_CONFIG:-configs/pretrain-2x16.toml}
export HYWORLD_SET=${HYWORLD_SET:-}
export HYWORLD_WORKER_RESTARTS=${HYWORLD_WORKER_RESTARTS:-3}
: "${HYWORLD_TOKEN:?set HYWORLD_TOKEN (a shared secret for this job)}"
export HYWORLD_TOKEN

# The coordinator runs on the first node of the allocation.
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n1)
MASTER_ADDR=$(scontrol show node "$HEAD" -o | grep -oP 'NodeAddr=\K\S+')
export MASTER_ADDR
export MASTER_PORT=${MASTER_PORT:-29400}

RESUME=()
if [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ]; then
  RESUME=(--resume latest)
fi
# shellcheck disable=SC2086 # HYWORLD_SET is a list of flags
srun --overlap --nodes=1 --ntasks=1 -w "$HEAD" --gpus-per-node=0 \
  "$HYWORLD_BIN" coordinator --config "$HYWORLD_CONFIG" $HYWORLD_SET "${RESUME[@]}" \
  --listen "0.0.0.0:$MASTER_PORT" --metrics-listen "0.0.0.0:$((MASTER_PORT + 1))" &
COORDINATOR=$!

GPU_FLAGS=()
if [ "${HYWORLD_GPUS_PER_TASK:-1}" != 0 ]; then
  GPU_FLAGS=(--gpus-per-task="${HYWORLD_GPUS_PER_TASK:-1}")
fi
# One worker per task: rank hints from SLURM_PROCID/SLURM_LOCALID/SLURM_NODEID (the worker reads
# them), the coordinator from MASTER_ADDR/MASTER_PORT, the ring on this node's address.
srun --kill-on-bad-exit=0 "${GPU_FLAGS[@]}" bash -c '
  export HYWORLD_RING_HOST=${HYWORLD_RING_HOST:-$(hostname -f 2>/dev/null || hostname)}
  tries=0
  until "$HYWORLD_BIN" worker; do
    status=$?
    if [ "$status" = 3 ]; then
      exit 3 # the job has ended (or refused this worker): nothing to restart for
    fi
    tries=$((tries + 1))
    if [ "$tries" -gt "$HYWORLD_WORKER_RESTARTS" ]; then
      echo "worker $SLURM_PROCID: giving up after $tries failures" >&2
      exit 1
    fi
    echo "worker $SLURM_PROCID: exited with $status; restart $tries of $HYWORLD_WORKER_RESTARTS" >&2
    sleep 1
  done'
wait "$COORDINATOR"
