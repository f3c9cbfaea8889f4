#!/usr/bin/env bash
# Operating-room protocol benchmark, on loopback: `endo-edge run` on the default configuration
# in real time for S seconds (default 30), publishing over zenoh (received by
# `endo-edge subscribe`) and serving OpenIGTLink (received by the reference-library client of
# tests/interop/igtl_client.cxx). Two runs in one command:
#   A. one OpenIGTLink client;
#   B. four OpenIGTLink clients, one of which connects and never reads (frozen);
#   C. ROS 2 over rmw_zenoh on (`--ros2-domain 0`), received by tests/interop/ros2_client.py
#      (eclipse-zenoh + rosbags, decoding every message), beside the zenoh subscriber.
# Prints, per run: the pipeline's frame rate, the zenoh pose latency (capture -> subscriber)
# beside the OpenIGTLink TRANSFORM latency (capture -> client) and the POLYDATA latency (keyframe
# capture -> client), or the ROS 2 PoseStamped and Marker latencies, and what the server counted.
# Needs ./scripts/setup.sh (libopenigtlink-dev, the interop venv).
# Usage: scripts/bench-or.sh [S]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-30}
cargo build -q --release -p firmware-app
mkdir -p target/interop-igtl
client=target/interop-igtl/igtl_client
if [ ! -x "$client" ] || [ tests/interop/igtl_client.cxx -nt "$client" ]; then
    c++ -O1 -std=c++11 -I/usr/include/openigtlink tests/interop/igtl_client.cxx -L/usr/lib -lOpenIGTLink -o "$client"
fi
bin=target/release/endo-edge
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$tmp"' EXIT
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
wait_port() {
    python3 - "$1" <<'PY'
import socket, sys, time
end = time.time() + 30
while time.time() < end:
    try:
        socket.create_connection(("127.0.0.1", int(sys.argv[1])), timeout=1).close()
        sys.exit(0)
    except OSError:
        time.sleep(0.05)
sys.exit(1)
PY
}

run() {
    local name=$1 clients=$2 frozen=$3
    local zp ip
    zp=$(free_port)
    ip=$(free_port)
    RUST_LOG=warn "$bin" subscribe --connect "tcp/127.0.0.1:$zp" --until-gone --seconds $((seconds + 60)) \
        --json --no-keyframes --out "$tmp/$name-received" >"$tmp/$name-sub.txt" &
    local sub=$!
    sleep 0.5
    RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --zenoh-listen "tcp/127.0.0.1:$zp" \
        --igtl-listen "127.0.0.1:$ip" --stats-json "$tmp/$name-stats.json" >"$tmp/$name-run.txt" &
    local app=$!
    wait_port "$ip"
    local pids=()
    for i in $(seq "$clients"); do
        "$client" 127.0.0.1 "$ip" $((seconds + 30)) >"$tmp/$name-igtl-$i.json" &
        pids+=($!)
    done
    if [ "$frozen" = 1 ]; then
        python3 -c "import socket, time; s = socket.create_connection(('127.0.0.1', $ip)); time.sleep($seconds + 5)" &
    fi
    wait "$app"
    for p in "${pids[@]}"; do wait "$p"; done
    wait "$sub"
}

run_ros2() {
    local zp
    zp=$(free_port)
    RUST_LOG=warn "$bin" subscribe --connect "tcp/127.0.0.1:$zp" --until-gone --seconds $((seconds + 60)) \
        --json --no-keyframes --out "$tmp/C-received" >"$tmp/C-sub.txt" &
    local sub=$!
    target/interop-venv/bin/python tests/interop/ros2_client.py --connect "tcp/127.0.0.1:$zp" --until-gone \
        --timeout $((seconds + 60)) >"$tmp/C-ros2.json" &
    local ros=$!
    sleep 1
    RUST_LOG=warn "$bin" run --config config/sim.toml --seconds "$seconds" --zenoh-listen "tcp/127.0.0.1:$zp" \
        --ros2-domain 0 --stats-json "$tmp/C-stats.json" >"$tmp/C-run.txt"
    wait "$ros"
    wait "$sub"
}

run A 1 0
run B 3 1
run_ros2
python3 - "$tmp" <<'PY'
import glob, json, statistics, sys
tmp = sys.argv[1]
for name, label in (("A", "1 OpenIGTLink client"), ("B", "4 OpenIGTLink clients, one frozen")):
    stats = json.load(open(f"{tmp}/{name}-stats.json"))
    sub = json.loads(open(f"{tmp}/{name}-sub.txt").read().strip().splitlines()[-1])
    clients = [json.loads(open(f).read().strip().splitlines()[-1]) for f in sorted(glob.glob(f"{tmp}/{name}-igtl-*.json"))]
    fps = stats["completed"] / stats["duration_s"]
    ig = stats.get("igtl", {})
    print(f"run {name}: {label}: {stats['completed']} frames, {fps:.2f} fps, {stats['dropped_total']} dropped")
    zl = sub["pose_latency"]
    print(f"  zenoh pose, capture -> subscriber        p50 {zl['p50_ms']:7.2f} ms  p99 {zl['p99_ms']:7.2f} ms  ({zl['count']} samples)")
    for i, c in enumerate(clients, 1):
        print(f"  OpenIGTLink client {i}: TRANSFORM          p50 {c['transform_latency_ms_p50']:7.2f} ms  p99 {c['transform_latency_ms_p99']:7.2f} ms  ({c['transforms']} received)")
        print(f"                        POLYDATA           p50 {c['polydata_latency_ms_p50']:7.2f} ms  p99 {c['polydata_latency_ms_p99']:7.2f} ms  ({c['polydata']} received, {c['nonempty_models']} models, {c['crc_errors']} CRC errors)")
    p99 = [c["transform_latency_ms_p99"] for c in clients]
    print(f"  TRANSFORM p99 minus zenoh pose p99: {statistics.median(p99) - zl['p99_ms']:+.2f} ms (median over clients)")
    print(f"  server: {ig.get('accepted')} accepted, {ig.get('timed_out')} timed out, {ig.get('refused')} refused, map chunks {stats['map']['chunks']}")
stats = json.load(open(f"{tmp}/C-stats.json"))
sub = json.loads(open(f"{tmp}/C-sub.txt").read().strip().splitlines()[-1])
ros = json.loads(open(f"{tmp}/C-ros2.json").read().strip().splitlines()[-1])
fps = stats["completed"] / stats["duration_s"]
print(f"run C: ROS 2 over rmw_zenoh on: {stats['completed']} frames, {fps:.2f} fps, {stats['dropped_total']} dropped")
zl = sub["pose_latency"]
print(f"  zenoh pose, capture -> subscriber        p50 {zl['p50_ms']:7.2f} ms  p99 {zl['p99_ms']:7.2f} ms  ({zl['count']} samples)")
for name, key in (("PoseStamped", "pose_latency"), ("Marker (keyframe capture)", "marker_latency")):
    l = ros[key]
    if l["count"]:
        print(f"  ROS 2 {name:26s}  p50 {l['p50_ms']:7.2f} ms  p99 {l['p99_ms']:7.2f} ms  ({l['count']} received)")
print(f"  ROS 2 PoseStamped p99 minus zenoh pose p99: {ros['pose_latency']['p99_ms'] - zl['p99_ms']:+.2f} ms")
bad = {t: {k: v[k] for k in ("bad_hash", "bad_payload", "bad_attachment")} for t, v in ros["topics"].items()}
print(f"  decoded by rosbags: {sum(v['count'] for v in ros['topics'].values())} messages, errors {len(ros['errors'])}, {bad}")
print(f"  publisher: {stats['publish'].get('ros2')}")
PY
