#!/usr/bin/env bash
# The metric scale of estimated depth from the instrument shaft (`odometry.anchor_diameter_mm`):
# `odo-eval` on the surgical look for seeds whose instrument is the grasper (a 5.2 mm shaft in
# view from the first frame), with the shipped depth network and with the shading, each at its
# configured unit, at that unit 1.6 times too large (a miscalibrated scope), and both again with
# the shaft measured. Prints one JSON line per run and a Markdown table: the trajectory's scale
# (its spread over the true path's; 1 is right), ATE after a rigid alignment, tracked fraction.
#
#   scripts/bench-anchor-scale.sh [SECONDS] [SEEDS] [OUT_DIR]
#
# Defaults: 10 s, seeds "2 11", target/bench-anchor-scale. Not run by CI.
set -euo pipefail
cd "$(dirname "$0")/.."
SECS="${1:-10}"
SEEDS="${2:-2 11}"
OUT="${3:-target/bench-anchor-scale}"
mkdir -p "$OUT"
cargo build --release -q -p firmware-app
BIN="${CARGO_TARGET_DIR:-target}/release/endo-edge"
sed -e 's/^look = "classic"/look = "surgical"/' config/sim.toml > "$OUT/surgical.toml"
grep -q '^look = "surgical"' "$OUT/surgical.toml"
rows=()
for seed in $SEEDS; do
  for depth in model shading; do
    # The configured unit: the network's 100 mm, the shading's median of 100 mm.
    for unit in 100 160; do
      for shaft in 0 5.2; do
        json=$("$BIN" odo-eval --config "$OUT/surgical.toml" --seed "$seed" --profile slow-survey \
          --seconds "$SECS" --depth "$depth" --scale-mm "$unit" --anchor-diameter "$shaft" --json | tail -1)
        echo "$json"
        rows+=("$(python3 -c 'import json,sys
j = json.loads(sys.argv[1])
s = j["scale_ratio"]
print("| %s | %s | %s | %s | %s | %.3f mm | %.1f%% | %d of %d |" % (sys.argv[2], sys.argv[3], sys.argv[4],
      "off" if sys.argv[5] == "0" else sys.argv[5] + " mm", "—" if s is None else "%.3f" % s, j["ate_rmse_mm"],
      100 * j["tracked_fraction"], j["anchor_scaled_segments"], j["anchor_scaled_segments"] + j["anchor_missed_segments"]))' \
          "$json" "$seed" "$depth" "$unit" "$shaft")")
      done
    done
  done
done
echo
echo "| seed | depth | scale_mm | shaft | trajectory scale | ATE RMSE | tracked | segments scaled by the shaft |"
echo "|---|---|---|---|---|---|---|---|"
printf '%s\n' "${rows[@]}"
