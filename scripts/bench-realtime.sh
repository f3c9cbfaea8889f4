#!/usr/bin/env bash
# The real-time path on this machine, all runs in one command (so ratios compare like with like):
#   S/I. the default configuration in real time for S seconds (default 30), fed by `endo-edge
#        hil-sim` in its own process over a Unix socket (S), then with the simulator in-process
#        (I): frame rate, late, dropped, tracking p50/p99, capture -> end of pipeline p50/p99.
#   M.   the mapper beside tracking (fast-pan profile, about one keyframe in 21 frames): the
#        same run with the map off, on with the background threads at the
#        real-time path's priority (background_nice = 0), on with the mapper at nice 10
#        (keyframe_priority = "nice"), on at the default (the mapper under SCHED_IDLE), and on
#        with vertex colours only (mesh.texture = "vertex-colours"), M_REPS times (default twice) in turn, 20 s
#        each: tracking p99 and its ratio to the map-off run's; keyframe -> chunks with and
#        without texture atlases. The fast-pan profile makes about 28 keyframes in 20 s, which
#        keeps the mapper busy about a sixth of the time; so each repetition also runs the map
#        off and on (the default) at saturation, with keyframes at 0.5 mm and 1 degree (about
#        every other frame, more than the mapper fuses: it never waits for one).
#   R.   no simulator on the cores: 20 s of the slow survey exported as PNG frames
#        (`sim-export`), replayed in real time at 30 fps, looping, for 60 s with the learned
#        depth network, bicubic keyframes and the map: frame rate, late, dropped, tracking and
#        depth times. Then OpenCV's ORB (detect + describe, 1,000 features, one thread,
#        models/baselines/orb_time.py) on the same frames: tracking p99 / ORB p99.
# Prints the machine (CPU model, numpy sgemm) first. Needs ./scripts/setup.sh; R needs
# OpenCV in $PYTHON (default target/bench-venv/bin/python, made here from the pins of
# models/requirements.txt: numpy and opencv-python-headless only).
# Usage: scripts/bench-realtime.sh [S]
#   RUNS=R (any of S, I, M, R; default SIMR) picks the runs; M_REPS=N (1 to 9, default 2) how
#   many times M's five runs go in turn. BASELINE=PATH, another build of
#   endo-edge (an earlier commit's), runs R with it and with this build in turn, twice each, so a
#   change to the real-time path is measured against its baseline in the same command.
#   BASELINE_MODEL=FILE.onnx, another depth network, does the same for the network: R with that
#   file and with the configured one in turn, twice each (the summary lines print both's depth
#   stage times). BASELINE_TEXTURE=vertex-colours does the same for the chunks' texture: R with
#   that `mesh.texture` and with the configured one (atlas) in turn, twice each.
# On a slower machine than this one, emulated (BENCHMARKS.md, "On an emulated slow box"):
#   python3 scripts/slow_box.py --speed 0.56 -- scripts/bench-realtime.sh 30
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-30}
runs=${RUNS:-SIMR}
baseline=${BASELINE:-}
baseline_model=${BASELINE_MODEL:-}
baseline_texture=${BASELINE_TEXTURE:-}
m_reps=${M_REPS:-2}
case "$m_reps" in
[1-9]) ;;
*) echo "M_REPS=$m_reps: 1 to 9" >&2; exit 2 ;;
esac
given=0
for b in "$baseline" "$baseline_model" "$baseline_texture"; do [ -z "$b" ] || given=$((given + 1)); done
if [ "$given" -gt 1 ]; then
    echo "BASELINE, BASELINE_MODEL and BASELINE_TEXTURE: give one of them" >&2
    exit 2
fi
case "$baseline_texture" in
"" | atlas | vertex-colours) ;;
*) echo "BASELINE_TEXTURE=$baseline_texture: atlas or vertex-colours" >&2; exit 2 ;;
esac
if [ -n "$baseline_model" ] && [ ! -f "$baseline_model" ]; then
    echo "BASELINE_MODEL=$baseline_model: no such file" >&2
    exit 2
fi
if [ -n "$baseline" ] && [ ! -x "$baseline" ]; then
    echo "BASELINE=$baseline: not an executable" >&2
    exit 2
fi
cargo build -q --release -p firmware-app
bin=target/release/endo-edge
py=target/interop-venv/bin/python
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$tmp"' EXIT

scripts/machine.sh "$py"

summary() {
    python3 - "$1" "$2" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); st = {x["name"]: x for x in s["stages"]}
t = st["track"]["latency_us"]; end = s["stages"][-1]["since_capture_us"]
m = s.get("map") or {}; c = m.get("capture_to_chunks_ms") or {}
kf = f"; keyframe -> chunks p50 {c['p50']:.1f} p99 {c['p99']:.1f} ms" if c else ""
a = m.get("capture_to_atlas_ms") or {}
kf += f"; capture -> textured chunk p50 {a['p50']:.1f} p99 {a['p99']:.1f} ms ({m['atlases']} atlases)" if a.get("count") else ""
d = st.get("depth", {}).get("latency_us")
kf += f"; depth network p50 {d['p50'] / 1e3:.2f} p99 {d['p99'] / 1e3:.2f} ms" if d else ""
print(f"{sys.argv[2]}: {s['completed']} frames, {s['completed'] / s['duration_s']:.2f} fps, {s['source']['late']} late, "
      f"{s['dropped_total']} dropped; tracking p50 {t['p50'] / 1e3:.2f} p99 {t['p99'] / 1e3:.2f} ms; "
      f"capture -> end p50 {end['p50'] / 1e3:.2f} p99 {end['p99'] / 1e3:.2f} ms{kf}")
PY
}

# S: the simulator in its own process.
if [[ $runs == *S* ]]; then
sock="$tmp/sim.sock"
python3 - config/sim.toml "$tmp/stream.toml" "$sock" <<'PY'
import sys
s = open(sys.argv[1]).read()
s = s.replace('kind = "sim"', 'kind = "stream"', 1).replace('socket = "/run/endo-edge/hil-sim.sock"', f'socket = "{sys.argv[3]}"', 1)
assert 'kind = "stream"' in s and sys.argv[3] in s
open(sys.argv[2], "w").write(s)
PY
RUST_LOG=warn "$bin" hil-sim --config config/sim.toml --socket "$sock" --seconds "$((seconds + 15))" >"$tmp/hil-sim.txt" 2>&1 &
sim=$!
RUST_LOG=warn "$bin" run --config "$tmp/stream.toml" --seconds "$seconds" --stats-json "$tmp/S.json" >/dev/null 2>&1
kill -INT "$sim" 2>/dev/null || true
wait "$sim" || true
summary "$tmp/S.json" "run S (hil-sim in its own process, over a Unix socket)"
grep "^hil-sim: sent" "$tmp/hil-sim.txt" | sed 's/^/  /'
fi
# I: in-process.
if [[ $runs == *I* ]]; then
RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --stats-json "$tmp/I.json" >/dev/null 2>&1
summary "$tmp/I.json" "run I (the simulator in-process, the default)"
fi

# M: the mapper beside tracking.
if [[ $runs == *M* ]]; then
sed 's/^profile = "slow-survey"/profile = "fast-pan"/' config/sim.toml >"$tmp/on10.toml"
grep -q '^background_nice = 10' "$tmp/on10.toml"
sed 's/^background_nice = 10/background_nice = 0/' "$tmp/on10.toml" >"$tmp/on0.toml"
grep -q '^keyframe_priority = "idle"' "$tmp/on10.toml"
sed 's/^keyframe_priority = "idle"/keyframe_priority = "nice"/' "$tmp/on10.toml" >"$tmp/nice.toml"
grep -q '^texture = "atlas"' "$tmp/on10.toml"
sed 's/^texture = "atlas"/texture = "vertex-colours"/' "$tmp/on10.toml" >"$tmp/vc.toml"
python3 - "$tmp/on10.toml" "$tmp/off.toml" <<'PY'
import sys
s = open(sys.argv[1]).read()
i = s.index("[map]"); j = s.index("enabled", i); k = s.index("\n", j)
open(sys.argv[2], "w").write(s[:j] + "enabled = false" + s[k:])
PY
# At saturation: keyframes every other frame or so (0.5 mm, 1 degree), more than the mapper
# fuses, so that it never waits for one.
for c in off on10; do
    grep -q '^max_translation_mm = 8.0 ' "$tmp/$c.toml" && grep -q '^max_rotation_deg = 15.0 ' "$tmp/$c.toml"
    sed -e 's/^max_translation_mm = 8.0 /max_translation_mm = 0.5 /' -e 's/^max_rotation_deg = 15.0 /max_rotation_deg = 1.0 /' \
        "$tmp/$c.toml" >"$tmp/sat-$c.toml"
done
for rep in $(seq 1 "$m_reps"); do
    for c in off on0 nice on10 vc sat-off sat-on10; do
        RUST_LOG=warn "$bin" run --config "$tmp/$c.toml" --seconds 20 --stats-json "$tmp/M-$c-$rep.json" >/dev/null 2>&1
    done
done
python3 - "$tmp" "$m_reps" <<'PY'
import json, sys
tmp = sys.argv[1]
p99 = lambda f: {x["name"]: x for x in json.load(open(f))["stages"]}["track"]["latency_us"]["p99"] / 1e3
for rep in range(1, int(sys.argv[2]) + 1):
    off = p99(f"{tmp}/M-off-{rep}.json")
    on0 = p99(f"{tmp}/M-on0-{rep}.json"); nice = p99(f"{tmp}/M-nice-{rep}.json"); on10 = p99(f"{tmp}/M-on10-{rep}.json")
    print(f"run M{rep} (fast-pan, 20 s): tracking p99 map off {off:.2f} ms; map on, background at the same priority "
          f"{on0:.2f} ms ({on0 / off:.2f}x); map on, background 10 nice levels lower, mapper too {nice:.2f} ms "
          f"({nice / off:.2f}x); map on, mapper under SCHED_IDLE (the default) {on10:.2f} ms ({on10 / off:.2f}x)")
    m = lambda c: json.load(open(f"{tmp}/M-{c}-{rep}.json"))["map"]
    vc = p99(f"{tmp}/M-vc-{rep}.json")
    print(f"run M{rep} chunks: texture atlases (default) tracking p99 {on10:.2f} ms, keyframe -> chunks p50 "
          f"{m('on10')['fuse_to_chunks_ms']['p50']:.1f} / p99 {m('on10')['fuse_to_chunks_ms']['p99']:.1f} ms, "
          f"{m('on10')['fused']} keyframes fused, {m('on10')['skipped']} skipped, atlas p50 {m('on10')['atlas_ms']['p50']:.1f} ms; "
          f"vertex colours only tracking p99 {vc:.2f} ms ({vc / off:.2f}x), keyframe -> chunks p50 "
          f"{m('vc')['fuse_to_chunks_ms']['p50']:.1f} / p99 {m('vc')['fuse_to_chunks_ms']['p99']:.1f} ms, "
          f"{m('vc')['fused']} fused, {m('vc')['skipped']} skipped")
    soff = p99(f"{tmp}/M-sat-off-{rep}.json"); son = p99(f"{tmp}/M-sat-on10-{rep}.json")
    kfs = json.load(open(f"{tmp}/M-sat-on10-{rep}.json"))["tracking"]["keyframes"]
    print(f"run M{rep} at saturation ({kfs} keyframes in 20 s): tracking p99 map off {soff:.2f} ms, map on (the default) "
          f"{son:.2f} ms ({son / soff:.2f}x), {m('sat-on10')['fused']} fused, {m('sat-on10')['skipped']} skipped")
PY
fi

# R: a replay, no simulator running; then ORB on the same frames.
[[ $runs == *R* ]] || exit 0
venv=target/bench-venv
if [ -z "${PYTHON:-}" ] && [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q $(grep -E '^(numpy|opencv-python-headless)==' models/requirements.txt)
fi
pyr=${PYTHON:-$venv/bin/python}
"$bin" sim-export --profile slow-survey --seconds 20 --hr none --out "$tmp/seq" >/dev/null
python3 - config/sim.toml "$tmp/seq" "$tmp/replay.toml" <<'PY'
import json, re, sys
s = open(sys.argv[1]).read(); seq = sys.argv[2]
k = json.load(open(f"{seq}/intrinsics.json"))
k = k.get("native", k)
def put(key, value, section):
    global s
    i = s.index(f"[{section}]"); j = s.index(f"\n{key} ", i); e = s.index("\n", j + 1)
    s = s[:j] + f"\n{key} = {value}" + s[e:]
put("kind", '"replay"', "source")
put("loop", "true", "replay")
s = s.replace("[replay]\n", f'[replay]\ndir = "{seq}/rgb"\n', 1)
put("intrinsics", '"config"', "camera")
for key in ("fx", "fy", "cx", "cy"):
    put(key, k[key], "camera")
put("kind", '"model"', "depth")
put("pool_frames", 20, "pipeline")
open(sys.argv[3], "w").write(s)
PY
# A baseline is another build on the same configuration, or this build with another network.
base_bin=$bin base_cfg=$tmp/replay.toml
if [ -n "$baseline" ]; then
    base_bin=$baseline base_name=BASELINE this_name="this build"
elif [ -n "$baseline_model" ]; then
    base_cfg=$tmp/replay-base.toml base_name=BASELINE_MODEL this_name="the configured network"
    sed -e "s|^model = \"models/depth/[^\"]*\"|model = \"$baseline_model\"|" \
        -e 's|^allow_unlisted = false|allow_unlisted = true|' "$tmp/replay.toml" >"$base_cfg"
    if cmp -s "$tmp/replay.toml" "$base_cfg"; then
        echo "BASELINE_MODEL: the replay configuration names no models/depth file to replace" >&2
        exit 2
    fi
elif [ -n "$baseline_texture" ]; then
    base_cfg=$tmp/replay-base.toml base_name="mesh.texture = $baseline_texture" this_name="the configured texture"
    sed -e "s|^texture = \"[a-z-]*\"|texture = \"$baseline_texture\"|" "$tmp/replay.toml" >"$base_cfg"
    grep -q "^texture = \"$baseline_texture\"" "$base_cfg"
fi
if [ -n "$baseline$baseline_model$baseline_texture" ]; then
    for rep in 1 2; do
        RUST_LOG=warn "$base_bin" run --config "$base_cfg" --seconds 60 --no-publish --stats-json "$tmp/B$rep.json" >/dev/null 2>&1
        summary "$tmp/B$rep.json" "run R with $base_name ($rep of 2)"
        RUST_LOG=warn "$bin" run --config "$tmp/replay.toml" --seconds 60 --no-publish --stats-json "$tmp/R$rep.json" >/dev/null 2>&1
        summary "$tmp/R$rep.json" "run R with $this_name ($rep of 2)"
    done
    cp "$tmp/R2.json" "$tmp/R.json"
else
    RUST_LOG=warn "$bin" run --config "$tmp/replay.toml" --seconds 60 --no-publish --stats-json "$tmp/R.json" >/dev/null 2>&1
    summary "$tmp/R.json" "run R (replay of 20 s at 30 fps, looping, 60 s; learned depth, bicubic, map)"
fi
"$pyr" models/baselines/orb_time.py --frames "$tmp/seq/rgb" --json >"$tmp/orb.json"
python3 - "$tmp/R.json" "$tmp/orb.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); st = {x["name"]: x for x in s["stages"]}
orb = json.load(open(sys.argv[2]))
t = st["track"]["latency_us"]; d = st.get("depth", {}).get("latency_us")
if d:
    print(f"run R: depth network p50 {d['p50'] / 1e3:.2f} p99 {d['p99'] / 1e3:.2f} ms per frame")
print(f"ORB ({orb['opencv']}, 1,000 features, 1 thread, same {orb['frames']} frames): p50 {orb['time_p50_ms']:.2f} "
      f"p99 {orb['time_p99_ms']:.2f} ms; tracking p99 / ORB p99 = {t['p99'] / 1e3 / orb['time_p99_ms']:.2f}")
PY
