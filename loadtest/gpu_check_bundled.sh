#!/usr/bin/env bash
# gpu_check.py end to end on a machine with no package index: install the bundle (make gpu-bundle)
# and the project into a fresh folder with no index, check every import, then run
# loadtest/gpu_check.py with that folder on the path.
#
#   loadtest/gpu_check_bundled.sh [gpu_check.py options: --out DIR, --smoke, --device cpu, --only ...]
#
# Environment: PYTHON (python3; the interpreter that holds PyTorch), GPU_BUNDLE (build/gpu-bundle),
# GPU_SITE (/tmp/t2mem-site; replaced on every run), GPU_CHECK_BUDGET_S (450: gpu_check.py's
# --budget-s, the whole run's time limit, so that it ends, summary written, inside 8 minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
GPU_BUNDLE=${GPU_BUNDLE:-build/gpu-bundle}
GPU_SITE=${GPU_SITE:-/tmp/t2mem-site}
GPU_CHECK_BUDGET_S=${GPU_CHECK_BUDGET_S:-450}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1

started=$(date +%s)
"$PYTHON" loadtest/gpu_bundle.py install --bundle "$GPU_BUNDLE" --target "$GPU_SITE"
echo "gpu_check_bundled: installed and checked in $(($(date +%s) - started)) s" >&2
export PYTHONPATH="$GPU_SITE${PYTHONPATH:+:$PYTHONPATH}"
status=0
"$PYTHON" loadtest/gpu_check.py --budget-s "$GPU_CHECK_BUDGET_S" "$@" || status=$?
echo "gpu_check_bundled: exit $status after $(($(date +%s) - started)) s in all" >&2
exit "$status"
