#!/usr/bin/env bash
# GPU acceptance check (benchmarks/gpu_check.py): on a machine with one NVIDIA GPU, runs the CUDA
# tests, the mixture kernels against their twin, bench_model, 50 training steps, torchrun with
# NCCL and a fit on CUDA within 8 minutes, prints one table and exits non-zero on any failure.
# Without a GPU it says so in one line and exits 0. It uses the environment that `make setup`
# (scripts/setup.sh) made — .venv, or QUADTK_VENV — and installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${QUADTK_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  echo "gpu_check: no $VENV/bin/python; run 'make setup' (scripts/setup.sh) first" >&2
  exit 1
fi
exec "$VENV/bin/python" -m benchmarks.gpu_check "$@"
