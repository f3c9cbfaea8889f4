#!/usr/bin/env bash
# Prints the machine a benchmark ran on: CPU model, cores, and numpy's 4096³ sgemm rate on 2
# threads (the median of 3), which BENCHMARKS.md quotes beside every figure. The benchmark
# scripts run it first; `scripts/machine.sh [PYTHON]` alone works too (default: the interop
# venv's python, which has numpy; ./scripts/setup.sh makes it).
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-target/interop-venv/bin/python}
echo "machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"
OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2 "$py" - <<'PY'
import numpy as np, time
a = np.random.rand(4096, 4096).astype(np.float32); b = np.random.rand(4096, 4096).astype(np.float32)
a @ b
t = []
for _ in range(3):
    s = time.perf_counter(); a @ b; t.append(time.perf_counter() - s)
print(f"sgemm (numpy 4096^3, 2 threads): {2 * 4096**3 / sorted(t)[1] / 1e9:.0f} GFLOP/s")
PY
