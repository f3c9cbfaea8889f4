#!/usr/bin/env bash
# OmDF-SR speed on a 640x480 frame, same ONNX files, tiles and overlap for every runtime:
# tract (endo-edge's runtime; 1 and 2 threads, each running its share of the tiles) and
# onnxruntime (1 and 2 intra-op threads), with the machine's dense fp32 sgemm rate measured in
# the same run as the ceiling.
# Needs the model tooling's Python environment (models/requirements.txt).
# Usage: scripts/bench-sr.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-python3}
files=(models/omdf_sr/omdf-sr-lite-x2-248x328.onnx models/omdf_sr/omdf-sr-lite-x2-248x328.int8.onnx
       models/omdf_sr/omdf-sr-paper-x2-128.onnx models/omdf_sr/omdf-sr-paper-x2-128.int8.onnx)
for t in 1 2; do
    "$py" models/omdf_sr/bench_speed.py --threads "$t" --runs 3 "${files[@]}" | grep -v '^{'
done
for f in "${files[@]}"; do
    macs=$("$py" -c "import json,re,sys; print(json.load(open(re.sub(r'(\.int8)?\.onnx$', '.json', sys.argv[1])))['macs_per_lr_pixel'])" "$f")
    for t in 1 2; do
        cargo bench -q -p models --bench sr -- "$PWD/$f" "$macs" 3 "$t" 2>/dev/null
    done
done

