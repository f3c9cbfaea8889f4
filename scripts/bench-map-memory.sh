#!/usr/bin/env bash
# Memory of a long mapping run: the default simulated pipeline (tracking, bicubic keyframes,
# keyframe map, TSDF meshing) in lockstep for SIM_SECONDS of simulated time, with the
# process's resident memory sampled every second. Writes the samples as CSV and prints an
# ASCII plot of RSS over time, the map's final figures, and the growth over the second half.
#
#   scripts/bench-map-memory.sh [SIM_SECONDS] [CONFIG] [OUT_DIR]
#   scripts/bench-map-memory.sh --plot CSV      (plot an earlier run's samples again)
#
# Not run by CI (a 600 s simulated run takes about 7 minutes on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
# ASCII plot: 60 columns over time, 12 rows over the RSS range, plus the drift figures.
plot() {
  awk -F, 'BEGIN { n = 0 } NR > 1 && $1 >= 5 { t[n] = $1; r[n] = $2; n++ }
    END {
      lo = 1e18; hi = 0
      for (i = 0; i < n; i++) { if (r[i] < lo) lo = r[i]; if (r[i] > hi) hi = r[i] }
      if (hi - lo < 1) hi = lo + 1
      W = 60; H = 12
      for (c = 0; c < W; c++) { i = int(c * (n - 1) / (W - 1)); col[c] = int((r[i] - lo) / (hi - lo) * (H - 1) + 0.5) }
      printf "RSS (MiB) from 5 s (after start-up allocation) to %.0f s wall, %d samples\n", t[n - 1], n
      for (row = H - 1; row >= 0; row--) {
        label = lo + (hi - lo) * row / (H - 1)
        line = ""
        for (c = 0; c < W; c++) line = line (col[c] == row ? "*" : (col[c] > row ? "|" : " "))
        printf "%7.1f %s\n", label, line
      }
      printf "        %s\n", "5 s" sprintf("%" (W - 3) "s", sprintf("%.0f s", t[n - 1]))
      h = int(n / 2); m1 = 0; m2 = 0
      for (i = h; i < h + int(h / 4) && i < n; i++) { m1 += r[i]; c1++ }
      for (i = n - int(h / 4); i < n; i++) { m2 += r[i]; c2++ }
      printf "drift: mean RSS of the first and last eighth of the second half: %.1f -> %.1f MiB (%+.1f MiB)\n", m1 / c1, m2 / c2, m2 / c2 - m1 / c1
      printf "min %.1f MiB, max %.1f MiB\n", lo, hi
    }' "$1"
}
if [ "${1:-}" = "--plot" ]; then
  plot "$2"
  exit 0
fi
SIM_SECONDS="${1:-600}"
CONFIG="${2:-config/sim.toml}"
OUT="${3:-target/bench-map-memory}"
mkdir -p "$OUT"
cargo build --release -q -p firmware-app
FRAMES=$(awk -v s="$SIM_SECONDS" 'BEGIN { printf "%d", s * 30 }')
CSV="$OUT/rss.csv"
echo "t_s,rss_mib" > "$CSV"
RUST_LOG=warn target/release/endo-edge run --config "$CONFIG" --lockstep --frames "$FRAMES" \
  --stats-json "$OUT/stats.json" > "$OUT/run.txt" 2>&1 &
PID=$!
START=$(date +%s.%N)
while kill -0 "$PID" 2> /dev/null; do
  RSS=$(awk '/^VmRSS/ { print $2 }' "/proc/$PID/status" 2> /dev/null || true)
  if [ -n "$RSS" ]; then
    awk -v t0="$START" -v now="$(date +%s.%N)" -v kib="$RSS" 'BEGIN { printf "%.1f,%.1f\n", now - t0, kib / 1024 }' >> "$CSV"
  fi
  sleep 1
done
wait "$PID"
tail -n 4 "$OUT/run.txt"
plot "$CSV" | tee "$OUT/plot.txt"
