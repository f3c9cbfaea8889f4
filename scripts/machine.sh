#!/usr/bin/env bash
# Prints the machine a benchmark ran on: CPU model, cores, its AVX2/AVX-512/VNNI extensions,
# and numpy's 4096³ sgemm rate on 2 threads (the median of 3), which BENCHMARKS.md quotes beside
# every figure. The benchmark scripts run it first; `scripts/machine.sh [PYTHON]` alone works too
# (default: the interop venv's python, which has numpy; ./scripts/setup.sh makes it).
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-target/interop-venv/bin/python}
echo "machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"
# The vector extensions the dispatched loops (keypoint detection) and tract can use.
flags=$(grep -m1 '^flags' /proc/cpuinfo | cut -d: -f2)
simd=$(for f in avx2 fma avx512f avx512bw avx512_vnni avx_vnni; do if [[ " $flags " == *" $f "* ]]; then printf '%s ' "$f"; fi; done | xargs)
echo "vector extensions: ${simd:-none beyond x86-64-v2}"
OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2 "$py" - <<'PY'
import numpy as np, time
a = np.random.rand(4096, 4096).astype(np.float32); b = np.random.rand(4096, 4096).astype(np.float32)
a @ b
t = []
for _ in range(3):
    s = time.perf_counter(); a @ b; t.append(time.perf_counter() - s)
print(f"sgemm (numpy 4096^3, 2 threads): {2 * 4096**3 / sorted(t)[1] / 1e9:.0f} GFLOP/s")
PY
