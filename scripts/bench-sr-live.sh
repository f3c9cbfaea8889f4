#!/usr/bin/env bash
# OmDF-SR on the live path, against the bicubic default, in one command (so the runs compare
# like with like): the default configuration (publishing included) in real time for S seconds (default 60), with
#   B.  enhancer.kind = "bicubic" (the default),
#   F.  enhancer.kind = "omdf-sr", the shipped lite fp32 network,
#   Q.  the same with the lite int8 network,
# each once, in turn. Per run: frame rate, late, dropped, tracking p50/p99, keyframe -> chunks,
# and for F and Q what the refiner beside the mapper did (textures queued, refined, skipped,
# time per texture p50/p99, capture -> refined chunks p50/p99).
# Prints the machine (CPU model, numpy sgemm) first. Needs ./scripts/setup.sh.
# Usage: scripts/bench-sr-live.sh [S]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
cargo build -q --release -p firmware-app
bin=target/release/endo-edge
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

scripts/machine.sh target/interop-venv/bin/python

variant() { # NAME KIND MODEL
    python3 - config/sim.toml "$tmp/$1.toml" "$2" "$3" <<'PY'
import sys
s = open(sys.argv[1]).read()
old = 'kind = "bicubic" '
assert s.count(old) == 1
s = s.replace(old, f'kind = "{sys.argv[3]}" ', 1)
s = s.replace('model = "models/omdf_sr/omdf-sr-lite-x2-248x328.onnx"', f'model = "{sys.argv[4]}"', 1)
precision = "int8" if sys.argv[4].endswith(".int8.onnx") else "fp32"
assert s.count('precision = "auto"') == 1
s = s.replace('precision = "auto"', f'precision = "{precision}"', 1)
open(sys.argv[2], "w").write(s)
PY
}

summary() {
    python3 - "$1" "$2" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); st = {x["name"]: x for x in s["stages"]}
t = st["track"]["latency_us"]
m = s.get("map") or {}; c = m.get("fuse_to_chunks_ms") or {}
print(f"{sys.argv[2]}: {s['completed']} frames, {s['completed'] / s['duration_s']:.2f} fps, {s['source']['late']} late, "
      f"{s['dropped_total']} dropped; tracking p50 {t['p50'] / 1e3:.2f} p99 {t['p99'] / 1e3:.2f} ms; "
      f"{m.get('fused', 0)} keyframes fused, keyframe -> chunks p50 {c.get('p50', 0):.1f} p99 {c.get('p99', 0):.1f} ms")
r = m.get("refiner")
if r:
    print(f"  {r['name']}: {r['queued']} queued, {r['applied']} refined, {r['skipped']} skipped, {r['unused']} unused, "
          f"{r['failed']} failed; per texture p50 {r['compute_ms']['p50']:.0f} p99 {r['compute_ms']['p99']:.0f} ms; "
          f"capture -> refined chunks p50 {r['capture_to_chunks_ms']['p50']:.0f} p99 {r['capture_to_chunks_ms']['p99']:.0f} ms")
PY
}

variant B bicubic models/omdf_sr/omdf-sr-lite-x2-248x328.onnx
variant F omdf-sr models/omdf_sr/omdf-sr-lite-x2-248x328.onnx
variant Q omdf-sr models/omdf_sr/omdf-sr-lite-x2-248x328.int8.onnx
for run in B F Q; do
    RUST_LOG=warn "$bin" run --config "$tmp/$run.toml" --seconds "$seconds" --stats-json "$tmp/$run.json" >/dev/null 2>&1
    summary "$tmp/$run.json" "run $run"
done
