#!/usr/bin/env bash
# Issue 22's GPU figures in one run, where torch sees a CUDA GPU: the optimiser's hot path
# (target: the paper variant's B = 1000 × 50 iterations ≤ 0.5 s) and training beside their
# plain eager baselines, each in the same run as its baseline. JSON into OUT (default ./gpu-bench).
#   bash benchmarks/gpu.sh [OUT]
# Refused in one line (exit 2) where torch has no CUDA: the figures would be the CPU's.
set -euo pipefail
out=${1:-gpu-bench}
py=${PYTHON:-python}
if ! "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "gpu.sh: $py has no torch that sees a CUDA GPU; run it where one does (PYTHON=.venv/bin/python)" >&2
    exit 2
fi
mkdir -p "$out"
here=$(dirname "$0")
"$py" -c 'import torch; print(torch.__version__, torch.cuda.get_device_name())' | tee "$out/device.txt"
"$py" "$here/hot_path.py" --device cuda --repeats 3 >"$out/hot_path.json"
"$py" "$here/train.py" --versus-plain --device cuda --repeats 3 >"$out/train.json"
echo "gpu.sh: wrote $out/hot_path.json and $out/train.json"
