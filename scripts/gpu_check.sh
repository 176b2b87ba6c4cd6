#!/usr/bin/env bash
# The GPU check: steered vs nominal replan time at B = 1, 16, 64 envs on ManiSkill's GPU backend,
# episodes per second and GPU memory, in under 8 minutes (scripts/gpu_check.py does the measuring).
#
#   bash scripts/gpu_check.sh [OUT.json]          # on a machine with a CUDA GPU and a CUDA torch
#   bash scripts/gpu_check.sh --dry-run [OUT]     # the same code on the CPU backend, B = 1 and 2
#
# A machine without internet: put the wheels it lacks (a CUDA torch, ...) in wheels/ beside the
# tree first; they are installed from there with --no-index. Status: not yet run on a GPU machine
# (docs/scaling.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
if [[ -x .venv/bin/python && -z "${PYTHON:-}" ]]; then PY=.venv/bin/python; fi
DRY=()
if [[ "${1:-}" == "--dry-run" ]]; then DRY=(--dry-run); shift; fi
OUT=${1:-outputs/gpu_check.json}
mkdir -p "$(dirname "$OUT")"
if [[ ${#DRY[@]} -eq 0 ]]; then
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  if [[ -d wheels ]] && ls wheels/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install --no-index --find-links wheels wheels/*.whl
  fi
  "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'gpu_check: error: torch sees no CUDA device (install a CUDA torch: make setup-gpu)')"
fi
# 480 s: the check's budget; the JSON is rewritten after every cell, so a timeout keeps what ran
PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} timeout 480 "$PY" scripts/gpu_check.py --out "$OUT" "${DRY[@]}"
echo "gpu_check: wrote $OUT"
