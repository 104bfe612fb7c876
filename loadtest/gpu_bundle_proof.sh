#!/usr/bin/env bash
# The bundle proven on a CPU, the way the GPU machine uses it (make gpu-bundle first; make
# gpu-bundle-proof runs this):
#
# 1. A fresh venv of Python 3.12 ($GPU_PY) that holds what the GPU machine's image holds for the
#    project: PyTorch 2.11.0 (PyPI's build, made for CUDA 13, which also runs on a CPU) and the
#    names manifest.json leaves to the image, at the image's versions where they were read
#    (gpu_bundle.py image-pins), less whatever pip brought beside them that the
#    image does not hold (gpu_bundle.py off-image), so the bundle must supply it as it must
#    there. This step needs an index; the venv ($GPU_PROOF/venv, about 5 GB) is kept and reused
#    while that list is unchanged.
# 2. With no network (a network namespace of its own, unshare -n, loopback only: the benchmarks'
#    servers listen there) and no pip configuration (PIP_CONFIG_FILE=/dev/null: no index, no
#    find-links but the bundle's): pip is shown to reach no index, then
#    loadtest/gpu_check_bundled.sh --device cpu --smoke --out $GPU_PROOF/results.
#    Where unshare -n is refused, pip is kept off the network by PIP_NO_INDEX and a proxy that
#    answers nothing instead, and the script says so. Torch runs one thread (GPU_PROOF_THREADS,
#    default 1, whatever OMP_NUM_THREADS says): on a shared CPU a two-thread barrier stalls (the
#    graphs step then outran its limit), and the proof is of the install, not of the speed.
set -euo pipefail
cd "$(dirname "$0")/.."
GPU_PY=${GPU_PY:-python3.12}
GPU_BUNDLE=${GPU_BUNDLE:-build/gpu-bundle}
GPU_PROOF=${GPU_PROOF:-build/gpu-proof}
manifest=$GPU_BUNDLE/manifest.json
[ -f "$manifest" ] || { echo "gpu_bundle_proof: $manifest not found: make gpu-bundle first" >&2; exit 2; }

venv=$GPU_PROOF/venv
mkdir -p "$GPU_PROOF"
image=$("$GPU_PY" -c 'import json, sys; print(" ".join(json.load(open(sys.argv[1]))["image"]))' "$manifest")
"$GPU_PY" loadtest/gpu_bundle.py image-pins >"$GPU_PROOF/image-pins.txt"
want="torch==2.11.0 $image; pins $(md5sum <"$GPU_PROOF/image-pins.txt" | cut -c1-12)"
if [ "$(cat "$venv/.image" 2>/dev/null)" != "$want" ]; then
    echo "gpu_bundle_proof: a Python 3.12 venv holding the image's packages: torch==2.11.0 $image" >&2
    rm -rf "$venv"
    "$GPU_PY" -m venv "$venv"
    # shellcheck disable=SC2086
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
        --constraint "$GPU_PROOF/image-pins.txt" torch==2.11.0 $image
    mapfile -t extra < <("$venv/bin/python" loadtest/gpu_bundle.py off-image)
    if [ "${#extra[@]}" -gt 0 ]; then
        echo "gpu_bundle_proof: shedding what the image does not hold: ${extra[*]}" >&2
        "$venv/bin/python" -m pip uninstall --quiet --yes "${extra[@]}"
    fi
    echo "$want" >"$venv/.image"
fi
echo "gpu_bundle_proof: venv ready in $GPU_PROOF/venv" >&2

if unshare -n true 2>/dev/null; then
    isolate=(unshare -n --)
    how="a network namespace with loopback only (unshare -n)"
else
    isolate=(env https_proxy=http://127.0.0.1:9 http_proxy=http://127.0.0.1:9)
    how="PIP_NO_INDEX and a proxy that answers nothing (unshare -n refused here)"
fi
rm -rf "$GPU_PROOF/results"
started=$(date +%s)
"${isolate[@]}" env -u PIP_FIND_LINKS -u PIP_INDEX_URL -u PIP_EXTRA_INDEX_URL PIP_CONFIG_FILE=/dev/null \
    PYTHON="$venv/bin/python" GPU_BUNDLE="$GPU_BUNDLE" GPU_SITE="$GPU_PROOF/site" HOW="$how" \
    OMP_NUM_THREADS="${GPU_PROOF_THREADS:-1}" \
    bash -c '
    set -euo pipefail
    ip link set lo up 2>/dev/null || true
    if "$PYTHON" -m pip download --quiet --no-cache-dir --no-deps --retries 0 --timeout 5 \
        --index-url https://pypi.org/simple --dest "$(mktemp -d)" six >/dev/null 2>&1; then
        echo "gpu_bundle_proof: pip reached an index: not offline" >&2
        exit 3
    fi
    echo "gpu_bundle_proof: offline ($HOW): pip download from an index fails" >&2
    export PIP_NO_INDEX=1
    exec loadtest/gpu_check_bundled.sh "$@"
    ' gpu_bundle_proof --device cpu --smoke --out "$GPU_PROOF/results"
echo "gpu_bundle_proof: offline install, check and gpu_check.py --device cpu --smoke: $(($(date +%s) - started)) s" >&2
