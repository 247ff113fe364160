#!/usr/bin/env bash
# The project's test command: installs what the tests need (a Python venv with numpy and
# safetensors for the independent reference), then runs every test of the workspace on the CPU
# backend in release mode (debug-mode burn is too slow for the training tests).
set -euo pipefail
cd "$(dirname "$0")/.."

export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-/var/tmp/hyworld-target}"
VENV="${HYWORLD_VENV:-/var/tmp/hyworld-venv}"
if ! "$VENV/bin/python" -c 'import numpy, safetensors' 2>/dev/null; then
  echo "ops/test.sh: setting up $VENV" >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check -r tests/reference/requirements.txt
fi
export HYWORLD_PYTHON="$VENV/bin/python"
# Ordinary user errors must not print backtraces in the tests' captured output.
export RUST_BACKTRACE=0

cargo test --release --workspace "$@"
