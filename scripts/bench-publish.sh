#!/usr/bin/env bash
# Publishing benchmarks, both on loopback:
#  1. zenoh publish-to-receive latency for ~100 KB, 1 MB and 5 MB GLB payloads, against plain TCP
#     in the same run (firmware-app/net/benches/zenoh_latency.rs);
#  2. capture-to-subscriber latency in the full simulated pipeline: `endo-edge run` on the default
#     configuration in real time for S seconds (default 30) while `endo-edge subscribe` receives;
#     the pipeline's own capture-to-end latency from the same run is the baseline.
# Usage: scripts/bench-publish.sh [S]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-30}
cargo bench -q -p endo-net --bench zenoh_latency 2>/dev/null
cargo build -q --release -p firmware-app
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
bin=target/release/endo-edge
RUST_LOG=warn "$bin" subscribe --connect "tcp/127.0.0.1:$port" --until-gone --seconds $((seconds + 60)) \
    --json --out "$tmp/received" >"$tmp/sub.txt" &
sub=$!
sleep 0.5
RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --zenoh-listen "tcp/127.0.0.1:$port" \
    --stats-json "$tmp/stats.json" >"$tmp/run.txt"
wait "$sub"
echo
echo "capture-to-subscriber, endo-edge run --config config/sim.toml --seconds $seconds (real time) + endo-edge subscribe"
python3 - "$tmp/stats.json" "$tmp/sub.txt" <<'PY'
import json, sys
stats = json.load(open(sys.argv[1]))
sub = json.loads(open(sys.argv[2]).read().strip().splitlines()[-1])
last = stats["stages"][-1]
p = stats["publish"]
print(f"  pipeline capture->end (baseline)  p50 {last['since_capture_us']['p50']/1e3:8.2f} ms  p99 {last['since_capture_us']['p99']/1e3:8.2f} ms  ({stats['completed']} frames)")
m = stats.get("map", {})
print(f"  mapper keyframe->chunks           p50 {m.get('fuse_to_chunks_ms', {}).get('p50', 0):8.2f} ms  p99 {m.get('fuse_to_chunks_ms', {}).get('p99', 0):8.2f} ms")
for kind in ("pose", "mesh", "keyframe"):
    l = sub[f"{kind}_latency"]
    print(f"  {kind:<8} capture->subscriber     p50 {l['p50_ms']:8.2f} ms  p99 {l['p99_ms']:8.2f} ms  max {l['max_ms']:8.2f} ms  ({l['count']} samples)")
print(f"  publisher: {p['mesh_sent']} chunks sent ({p['mesh_bytes']/2**20:.1f} MiB), {p['mesh_superseded']} superseded, "
      f"{p['mesh_dropped']} dropped; {p['poses_sent']} poses ({p['poses_dropped']} dropped); {p['keyframes_sent']} keyframe images")
print(f"  subscriber: {sub['chunks']} chunks held = map {stats['map']['chunks']}; {sub['invalid']} invalid")
PY
