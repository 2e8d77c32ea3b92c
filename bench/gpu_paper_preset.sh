#!/usr/bin/env bash
# Paper-preset GPU benchmark: a few hundred stage-2 steps + SHIFT vs CoverNet latency.
# Usage: bench/gpu_paper_preset.sh [STEPS]   (writes bench/results/gpu.md; copies it to $OUT if set)
#        bench/gpu_paper_preset.sh --dry-run (CPU check of the script, a handful of steps)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
if [ "${1:-}" = "--dry-run" ]; then
  exec "$PY" bench/gpu_paper_preset.py --dry-run --steps 3 --latency-repeats 3 --out "${2:-/tmp/gpu_dry_run.md}"
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" bench/gpu_paper_preset.py --steps "${1:-300}"
if [ -n "${OUT:-}" ]; then cp bench/results/gpu.md "$OUT/"; fi
