#!/usr/bin/env bash
# Odometry benchmark: endo-edge (ground-truth depth, unanchored and anchored; learned depth)
# against the outside baseline (OpenCV SIFT + Kabsch, models/baselines/sift_kabsch_odometry.py)
# on the same simulated frames, for every motion profile. Prints one JSON line per run and a
# Markdown table at the end.
#
#   PYTHON=~/venv-models/bin/python scripts/bench-odometry.sh [SECONDS_PER_PROFILE] [OUT_DIR]
#
# Needs the model tooling's Python (models/requirements.txt) for the baseline. Not run by CI.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_PROFILE="${1:-10}"
OUT="${2:-target/bench-odometry}"
PYTHON="${PYTHON:-python3}"
mkdir -p "$OUT"
cargo build --release -q -p firmware-app
BIN=target/release/endo-edge
RESULTS="$OUT/results.jsonl"
: > "$RESULTS"
for profile in slow-survey fast-pan push-in tremor; do
  for mode in "gt" "gt --anchored" "model"; do
    read -r depth anchored <<< "$mode"
    $BIN odo-eval --profile "$profile" --seconds "$SECONDS_PER_PROFILE" --depth "$depth" ${anchored:-} --json 2>/dev/null \
      | tail -n 1 | sed 's/^{/{"method":"endo-edge",/' | tee -a "$RESULTS"
  done
  seq_dir="$OUT/seq-$profile"
  rm -rf "$seq_dir"
  $BIN sim-export --profile "$profile" --seconds "$SECONDS_PER_PROFILE" --hr none --out "$seq_dir" > /dev/null
  for anchored in "" "--anchored"; do
    "$PYTHON" models/baselines/sift_kabsch_odometry.py --seq "$seq_dir" $anchored --json \
      | tail -n 1 | sed "s/^{/{\"profile\":\"$profile\",\"depth\":\"gt\",/" | tee -a "$RESULTS"
  done
done
"$PYTHON" - "$RESULTS" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print("\n| profile | method | depth | anchored | ATE RMSE mm | RPE mm/frame | tracked | time p50 ms | time p99 ms |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    print(f"| {r['profile']} | {r['method']} | {r['depth']} | {'yes' if r['anchored'] else 'no'} | "
          f"{r['ate_rmse_mm']:.3f} | {r['rpe_trans_mm']:.4f} | {r['tracked_fraction']:.1%} | "
          f"{r['track_p50_ms']:.1f} | {r['track_p99_ms']:.1f} |")
PY
