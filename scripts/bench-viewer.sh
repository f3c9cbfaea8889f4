#!/usr/bin/env bash
# Viewer benchmark, on loopback: `endo-edge run` on the default configuration (zenoh publishing
# on, the simulator in-process) in real time for S seconds (default 30) with the viewer on.
#   P. the default configuration with the simulator's `fast-pan` profile (the slow survey's map
#      stays under 20 chunks), 45 s; one headless Chromium page (tests/browser/viewer.mjs)
#      opened once the map has 20 chunks:
#      page load -> first mesh drawn and -> the whole 20-chunk map drawn (from the page's
#      navigation start), then keyframe capture -> chunk drawn on the page (the page stamps each
#      chunk that changed while it watched when its message arrives and after the frame that
#      shows it), and the frame rate
#      of that run (the browser renders with SwiftShader on the same cores).
#   L. the default configuration unchanged with the page open from the start: keyframe capture
#      -> drawn, and the frame rate (A1 below is its baseline).
#   A/B. no client, then 7 reading WebSocket clients plus 1 that never reads
#      (tests/browser/clients.mjs), each twice: the pipeline's frame rate and what the viewer
#      counted. Chromium pages are not used for this load: eight software-rendering browsers
#      would measure the browsers, not the appliance, on a 2-core machine.
# Prints the machine (CPU model, numpy sgemm) first. Needs ./scripts/setup.sh.
# Usage: scripts/bench-viewer.sh [S]
# With ENDO_EDGE=FILE it runs that binary instead of building this tree's (to time two builds
# one after the other in one command).
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-30}
if [ -n "${ENDO_EDGE:-}" ]; then
    bin=$ENDO_EDGE
else
    cargo build -q --release -p firmware-app
    bin=target/release/endo-edge
fi
py=target/interop-venv/bin/python
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$tmp"' EXIT
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

scripts/machine.sh "$py"

# Waits until the viewer at port $1 reports a map of at least $2 chunks (/healthz).
wait_chunks() {
    python3 - "$1" "$2" <<'PY'
import json, sys, time, urllib.request
end = time.time() + 120
while time.time() < end:
    try:
        s = json.load(urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}/healthz", timeout=1))
        if (s.get("map") or {}).get("chunks", 0) >= int(sys.argv[2]):
            sys.exit(0)
    except Exception:
        pass
    time.sleep(0.2)
sys.exit(1)
PY
}

sed 's/^profile = "slow-survey"/profile = "fast-pan"/' config/sim.toml >"$tmp/fast-pan.toml"
grep -q '^profile = "fast-pan"' "$tmp/fast-pan.toml"
# Run P0: the same as P without a page (the baseline of its frame rate).
port=$(free_port)
RUST_LOG=warn "$bin" run --config "$tmp/fast-pan.toml" --seconds 45 --viewer-listen "127.0.0.1:$port" \
    --stats-json "$tmp/P0-stats.json" >"$tmp/P0-run.txt"
python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print(f\"run P0: fast-pan, no page: {s['completed']} frames, {s['completed'] / s['duration_s']:.2f} fps, {s['dropped_total']} dropped; map {s['map']['chunks']} chunks\")" "$tmp/P0-stats.json"
# Run P: a page in Chromium.
port=$(free_port)
RUST_LOG=warn "$bin" run --config "$tmp/fast-pan.toml" --seconds 45 --viewer-listen "127.0.0.1:$port" \
    --stats-json "$tmp/P-stats.json" >"$tmp/P-run.txt" &
app=$!
wait_chunks "$port" 20
node tests/browser/viewer.mjs --url "http://127.0.0.1:$port/" --chunks 20 --until-closed \
    --out "$tmp/shots" >"$tmp/P-page.json"
wait "$app"
mkdir -p target/bench-viewer && cp "$tmp"/shots/*.png target/bench-viewer/
python3 - "$tmp" <<'PY'
import json, sys
tmp = sys.argv[1]
page = json.load(open(f"{tmp}/P-page.json"))
stats = json.load(open(f"{tmp}/P-stats.json"))
lat = sorted(page["latencies_ms"])
q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] if lat else float("nan")
live = page["live"]
print(f"run P: page load -> first mesh {live['firstMeshMs']:.0f} ms, -> whole {live['chunks']}-chunk map {live['fullMapMs']:.0f} ms")
print(f"run P: keyframe capture -> drawn on the page: p50 {q(0.5):.1f} ms, p99 {q(0.99):.1f} ms, max {lat[-1] if lat else float('nan'):.1f} ms ({len(lat)} chunk versions)")
arr = sorted(page["arrivals_ms"])
qa = lambda p: arr[min(len(arr) - 1, int(p * len(arr)))] if arr else float("nan")
print(f"run P: keyframe capture -> arrived on the page: p50 {qa(0.5):.1f} ms, p99 {qa(0.99):.1f} ms ({page['after']['renders']} redraws)")
print(f"run P: {stats['completed']} frames, {stats['completed'] / stats['duration_s']:.2f} fps, {stats['dropped_total']} dropped (Chromium rendering on the same cores)")
PY

# Run L: the default configuration unchanged, the page open from the start.
port=$(free_port)
RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --viewer-listen "127.0.0.1:$port" \
    --stats-json "$tmp/L-stats.json" >"$tmp/L-run.txt" &
app=$!
node tests/browser/viewer.mjs --url "http://127.0.0.1:$port/" --chunks 1 --until-closed \
    --out "$tmp/shots-L" >"$tmp/L-page.json"
wait "$app"
python3 - "$tmp" <<'PY'
import json, sys
tmp = sys.argv[1]
page = json.load(open(f"{tmp}/L-page.json"))
stats = json.load(open(f"{tmp}/L-stats.json"))
lat = sorted(page["latencies_ms"])
q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] if lat else float("nan")
arr = sorted(page["arrivals_ms"])
qa = lambda p: arr[min(len(arr) - 1, int(p * len(arr)))] if arr else float("nan")
print(f"run L: default configuration, page open from the start (software rendering: {page['live'].get('software')}): "
      f"keyframe capture -> arrived p50 {qa(0.5):.1f} ms, p99 {qa(0.99):.1f} ms, -> drawn p50 {q(0.5):.1f} ms, p99 {q(0.99):.1f} ms "
      f"({len(lat)} chunk versions, {page['after']['renders']} redraws); "
      f"{stats['completed']} frames, {stats['completed'] / stats['duration_s']:.2f} fps, {stats['dropped_total']} dropped")
PY

run() {
    local name=$1 clients=$2
    local port
    port=$(free_port)
    RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --viewer-listen "127.0.0.1:$port" \
        --stats-json "$tmp/$name-stats.json" >"$tmp/$name-run.txt" &
    local app=$!
    if [ "$clients" -gt 0 ]; then
        sleep 1
        node tests/browser/clients.mjs --url "ws://127.0.0.1:$port/ws" --clients "$clients" --frozen \
            --seconds "$((seconds + 5))" >"$tmp/$name-clients.json" &
    fi
    wait "$app"
    wait
    python3 - "$tmp" "$name" "$clients" <<'PY'
import json, sys
tmp, name, clients = sys.argv[1], sys.argv[2], int(sys.argv[3])
s = json.load(open(f"{tmp}/{name}-stats.json"))
v = s["viewer"]
label = "no client" if clients == 0 else f"{clients} reading clients + 1 frozen"
if clients:
    c = json.load(open(f"{tmp}/{name}-clients.json"))
    lat = sorted(x for cl in c["clients"] for x in cl["latencies_ms"])
    q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))]
    if lat:
        print(f"run {name}: keyframe capture -> chunk received by a reading client: p50 {q(0.5):.1f} ms, p99 {q(0.99):.1f} ms ({len(lat)} over {clients} clients)")
print(f"run {name}: {label}: {s['completed']} frames, {s['completed'] / s['duration_s']:.2f} fps, {s['dropped_total']} dropped; "
      f"viewer: {v['accepted']} accepted, {v['timed_out']} timed out, {v['chunks_sent']} chunk versions sent "
      f"({v['versions_skipped']} skipped), {v['poses_sent']} poses sent ({v['poses_skipped']} skipped)")
PY
}
run A1 0
run B1 7
run A2 0
run B2 7
