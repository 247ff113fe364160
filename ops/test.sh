#!/usr/bin/env bash
# The project's test command: installs what the tests need (a Python venv with numpy and
# safetensors for the independent reference and the manifest validator, SeaweedFS as a real S3
# server, a two-node Slurm cluster on this machine, Mesa's software Vulkan, g++), then runs
# every test of the workspace in release mode (debug-mode burn is too slow for the training
# tests): on the CPU backend, the flash kernels on burn's wgpu backend over lavapipe
# (tests/wgpu.rs), and the CUDA C flash kernels emulated on the host (tests/flash_emulated.rs).
set -euo pipefail
cd "$(dirname "$0")/.."

export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-/var/tmp/hyworld-target}"
VENV="${HYWORLD_VENV:-/var/tmp/hyworld-venv}"
if ! "$VENV/bin/python" -c 'import numpy, safetensors, yaml, kubernetes_validate, tensorboard, tokenizers, transformers' 2>/dev/null; then
  echo "ops/test.sh: setting up $VENV" >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check -r tests/reference/requirements.txt
fi
export HYWORLD_PYTHON="$VENV/bin/python"
# tests/network.rs makes its TLS certificates with the openssl command line.
if ! command -v openssl >/dev/null; then
  echo "ops/test.sh: installing openssl" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends openssl >/dev/null
fi
# tests/flash_emulated.rs builds the NVRTC flash kernel's host emulation with g++.
if ! command -v g++ >/dev/null; then
  echo "ops/test.sh: installing g++" >&2
  gxx=(env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends g++)
  "${gxx[@]}" >/dev/null 2>&1 || { apt-get update -qq >/dev/null && "${gxx[@]}" >/dev/null; }
fi
# tests/wgpu.rs runs the flash attention kernels on Mesa's software Vulkan (lavapipe), through
# burn's wgpu backend (the `wgpu` feature below).
if [ ! -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] && [ ! -e /usr/share/vulkan/icd.d/lvp_icd.json ]; then
  echo "ops/test.sh: installing Mesa's Vulkan drivers" >&2
  vulkan=(env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1)
  "${vulkan[@]}" >/dev/null 2>&1 || { apt-get update -qq >/dev/null && "${vulkan[@]}" >/dev/null; }
fi
# wgpu looks for a display's runtime dir; a headless CI run has none.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d "${TMPDIR:-/tmp}/hyworld-xdg.XXXXXX")}"
# Ordinary user errors must not print backtraces in the tests' captured output.
export RUST_BACKTRACE=0

# A real S3 server for tests/s3.rs: SeaweedFS on free 127.0.0.1 ports with its data in a temp
# dir, stopped (and the dir removed) however this script ends. (Not `eval "$(… start …)"`: eval
# of empty output succeeds, so a failed start would go unseen under `set -e`.)
S3_DIR=$(mktemp -d "${TMPDIR:-/tmp}/hyworld-s3.XXXXXX")
trap 'ops/s3/seaweedfs.sh stop "$S3_DIR" || true; rm -rf "$S3_DIR"; ops/slurm/local-cluster.sh stop || true' EXIT
S3_ENV=$(ops/s3/seaweedfs.sh start "$S3_DIR")
eval "$S3_ENV"

# Slurm for tests/launchers.rs (Debian's slurm 22.05, two slurmd on 127.0.0.1).
ops/slurm/local-cluster.sh start

cargo test --release --workspace --features hyworld/wgpu "$@"
