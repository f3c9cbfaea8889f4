#!/usr/bin/env bash
# The simulator's lens distortion and motion blur, and what they do to odometry and mapping:
# for every motion profile, `odo-eval` with the simulator's true depth on a pinhole lens, on a
# barrel lens whose coefficients the frames carry (`camera.intrinsics = "source"`), and on the
# same lens taken for a pinhole (its fx, fy, cx, cy in `[camera]`, no distortion); then
# `mesh-eval` (true depth and poses) for the three, and odometry and render time with motion
# blur on the fast pan; and odometry with a moving tool (unanchored, and anchored on it). Prints
# one JSON line per run and Markdown tables at the end. Part `instruments`: the tracker with and
# without `odometry.exclude_instruments` on a moving tool in both looks, and on the real phantom
# frames (`config/replay-real.toml`, which has no instruments: what the colour test costs there).
#
#   [PARTS="lens mesh blur export tool instruments"] scripts/bench-sim-optics.sh [SECONDS] [K1] [OUT_DIR]
#
# Defaults: all parts, 10 s, k1 = -0.3. Not run by CI.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_RUN="${1:-10}"
K1="${2:--0.3}"
OUT="${3:-target/bench-sim-optics}"
mkdir -p "$OUT"
cargo build --release -q -p firmware-app
BIN=target/release/endo-edge
scripts/machine.sh 2>/dev/null || true
# Config variants of config/sim.toml, each changing only the keys named.
variant() { # name, then sed expressions
  local name="$1"; shift
  sed "$@" config/sim.toml > "$OUT/$name.toml"
}
variant pinhole -e 's/^lens_k1 = 0.0 /lens_k1 = 0.0 /'
variant lens -e "s/^lens_k1 = 0.0 /lens_k1 = $K1 /"
# The lens's own intrinsics, as the simulator reports them, without its distortion.
FX=$($BIN sim-export --config "$OUT/lens.toml" --seconds 0.04 --hr none --out "$OUT/k" > /dev/null && python3 -c "import json; k=json.load(open('$OUT/k/intrinsics.json')); print(k['fx'], k['cx'], k['cy'])")
read -r fx cx cy <<< "$FX"
variant lens-as-pinhole -e "s/^lens_k1 = 0.0 /lens_k1 = $K1 /" -e 's/^intrinsics = "source" /intrinsics = "config" /' \
  -e "s/^fx = 0.0 /fx = $fx /" -e "s/^fy = 0.0/fy = $fx/" -e "s/^cx = 0.0/cx = $cx/" -e "s/^cy = 0.0/cy = $cy/"
variant blur -e 's/^motion_blur = 0.0 /motion_blur = 1.0 /'
variant tool -e 's/^tool_moves = false /tool_moves = true /'
variant tool-excl -e 's/^tool_moves = false /tool_moves = true /' -e 's/^exclude_instruments = false /exclude_instruments = true /'
variant surgical-tool -e 's/^tool_moves = false /tool_moves = true /' -e 's/^look = "classic" /look = "surgical" /'
variant surgical-tool-excl -e 's/^tool_moves = false /tool_moves = true /' -e 's/^look = "classic" /look = "surgical" /' \
  -e 's/^exclude_instruments = false /exclude_instruments = true /'
PARTS="${PARTS:-lens mesh blur export tool instruments}"
part() { [[ " $PARTS " == *" $1 "* ]]; }
RESULTS="$OUT/results.jsonl"
: > "$RESULTS"
tag() { sed "s/^{/{\"lens\":\"$1\",\"run\":\"$2\",/"; }
odo() { # config variant, label, profile, extra arguments
  $BIN odo-eval --config "$OUT/$1.toml" --profile "$3" --seconds "$SECONDS_PER_RUN" --depth gt ${4:-} --json 2>/dev/null \
    | tail -n 1 | tag "$2" odo | tee -a "$RESULTS"
}
if part lens; then
  for profile in slow-survey fast-pan push-in tremor; do
    for v in pinhole lens lens-as-pinhole; do odo "$v" "$v" "$profile"; done
  done
fi
if part blur; then
  odo pinhole pinhole fast-pan
  odo blur "pinhole, motion blur 1.0" fast-pan
fi
if part tool; then
  for profile in slow-survey fast-pan; do
    odo pinhole "pinhole, tool still" "$profile"
    odo tool "pinhole, tool moving" "$profile"
  done
  odo pinhole "pinhole, tool still, anchored on it" slow-survey --anchored
  odo tool "pinhole, tool moving, anchored on it" slow-survey --anchored
fi
if part instruments; then
  for profile in slow-survey fast-pan; do
    for v in tool tool-excl surgical-tool surgical-tool-excl; do odo "$v" "$v" "$profile"; done
  done
  for excl in false true; do
    if grep -q '^\[odometry\]' config/replay-real.toml; then
      sed "/^\[odometry\]/a exclude_instruments = $excl" config/replay-real.toml > "$OUT/replay-real-$excl.toml"
    else
      { cat config/replay-real.toml; printf '\n[odometry]\nexclude_instruments = %s\n' "$excl"; } > "$OUT/replay-real-$excl.toml"
    fi
    line=$($BIN run --config "$OUT/replay-real-$excl.toml" --lockstep --no-publish 2>&1 | grep -E "^tracking:" | tail -n 1)
    echo "{\"lens\":\"phantom, exclude_instruments = $excl\",\"run\":\"replay\",\"line\":\"${line//\"/}\"}" | tee -a "$RESULTS"
  done
fi
if part mesh; then
  for v in pinhole lens lens-as-pinhole; do
    $BIN mesh-eval --config "$OUT/$v.toml" --seconds "$SECONDS_PER_RUN" --depth gt --poses gt --json 2>/dev/null \
      | tail -n 1 | tag "$v" mesh | tee -a "$RESULTS"
  done
fi
# Render time: the fast pan exported on two threads, sharp and blurred, in turn.
part export && for v in pinhole blur pinhole blur; do
  rm -rf "$OUT/export"
  t0=$(date +%s.%N)
  $BIN sim-export --config "$OUT/$v.toml" --profile fast-pan --seconds "$SECONDS_PER_RUN" --hr none --threads 2 --out "$OUT/export" > /dev/null
  t1=$(date +%s.%N)
  python3 -c "print('{\"lens\":\"$v\",\"run\":\"export\",\"ms_per_frame\":%.2f}' % (($t1 - $t0) * 1000 / ($SECONDS_PER_RUN * 30)))" | tee -a "$RESULTS"
done
python3 - "$RESULTS" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print("\n| profile | lens | tracked | ATE RMSE mm | RPE mm/frame | keyframes | track p50 / p99 ms |")
print("|---|---|---|---|---|---|---|")
for r in rows:
    if r["run"] == "odo":
        print(f"| {r['profile']} | {r['lens']} | {100 * r['tracked_fraction']:.1f} % | {r['ate_rmse_mm']:.3f} | "
              f"{r['rpe_trans_mm']:.4f} | {r['keyframes']} | {r['track_p50_ms']:.2f} / {r['track_p99_ms']:.2f} |")
print("\n| lens (slow survey, true depth and poses) | Chamfer mm | F-score 1 mm | faces |")
print("|---|---|---|---|")
for r in rows:
    if r["run"] == "mesh":
        print(f"| {r['lens']} | {r['chamfer_mm']:.3f} | {r['fscore_1mm']:.3f} | {r['faces']} |")
for r in rows:
    if r["run"] == "replay":
        print(f"{r['lens']}: {r['line']}")
print("\n| export, fast pan, 2 threads | ms per frame |")
print("|---|---|")
for r in rows:
    if r["run"] == "export":
        print(f"| {r['lens']} | {r['ms_per_frame']:.1f} |")
PY
