#!/usr/bin/env bash
# The one prepared command for a GPU machine with no package index and 10 minutes a command: the
# bundle installed (loadtest/gpu_check_bundled.sh), then gpu_check.py's six measurements at
# reference scale, with tables in loadtest/results/<gpu>/ (named from nvidia-smi), then those
# tables and the log packed into one archive for the trip back:
#
#   loadtest/gpu_device_run.sh [gpu_check.py options]
#
# writes DEST/gpu-results.tgz (loadtest/results/, to unpack in the repository's root) and
# DEST/gpu-run.log, DEST being GPU_RUN_DEST, else $OUT where set, else build/gpu-run. It stops itself after GPU_RUN_LIMIT_S (570 s): gpu_check.py's own
# --budget-s (GPU_CHECK_BUDGET_S, 450 s) ends its steps in time, summary written, and the install,
# check and packing take the rest; the archive is written whatever the exit status.
set -uo pipefail
cd "$(dirname "$0")/.."
dest=${GPU_RUN_DEST:-${OUT:-build/gpu-run}}
mkdir -p "$dest"
log=$dest/gpu-run.log
{
    echo "gpu_device_run: $(date -u '+%Y-%m-%d %H:%M:%S UTC'), $(uname -m), $(getconf _NPROCESSORS_ONLN) cores"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 || true
    ${PYTHON:-python3} -c 'import sys, torch; print("Python", sys.version.split()[0], "torch", torch.__version__, "CUDA", torch.version.cuda)' 2>&1 || true
} | tee "$log"
timeout --kill-after 15 "${GPU_RUN_LIMIT_S:-570}" loadtest/gpu_check_bundled.sh "$@" 2>&1 | tee -a "$log"
status=${PIPESTATUS[0]}
echo "gpu_device_run: exit $status" | tee -a "$log"
tar czf "$dest/gpu-results.tgz" loadtest/results
echo "gpu_device_run: $(du -h "$dest/gpu-results.tgz" | cut -f1) in $dest/gpu-results.tgz" | tee -a "$log"
exit "$status"
