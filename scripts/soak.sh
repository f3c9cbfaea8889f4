#!/usr/bin/env bash
# Soak benchmark: `endo-edge run` on the default configuration in real time for SECONDS
# (default 1800) with two subscribers: one that connects, stays 10 s and leaves, again and
# again, and one that connects and is then frozen (SIGSTOP) for the whole run. The appliance's
# RSS is sampled every 10 s. Writes target/soak/{rss.csv,rss.svg,summary.json,run.log} and fails
# when the RSS drifts by 2 MiB or more over the second half, when anything panicked, when the
# run exits non-zero, or when the frame rate is not steady over the second half (a 10 s window
# below 80% of that half's median). The rate itself depends on the machine and is reported, not
# judged: BENCHMARKS.md holds it.
# Run after `cargo build --release`.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-1800}
out=target/soak
bin=target/release/endo-edge
rm -rf "$out"
mkdir -p "$out"
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
cat >"$out/zenoh.json5" <<EOF
{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:$port"] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }
EOF
sed "s|^zenoh_config = \"\"|zenoh_config = \"$out/zenoh.json5\"|" config/sim.toml >"$out/soak.toml"
grep -q "zenoh_config = \"$out/zenoh.json5\"" "$out/soak.toml"
endpoint="tcp/127.0.0.1:$port"

"$bin" run --config "$out/soak.toml" --seconds "$secs" --stats-json "$out/stats.json" >"$out/run.out" 2>"$out/run.log" &
app=$!
cleanup() {
    kill -CONT "${frozen:-0}" 2>/dev/null || true
    kill "${frozen:-0}" "${cycler:-0}" 2>/dev/null || true
    kill "$app" 2>/dev/null || true
}
trap cleanup EXIT
sleep 2

# The frozen subscriber: connects, then stops being scheduled.
"$bin" subscribe --connect "$endpoint" --out "$out/frozen" --seconds "$((secs + 60))" >/dev/null 2>&1 &
frozen=$!
sleep 3
kill -STOP "$frozen"

# The subscriber that comes and goes every 10 s (bounded by the run's length).
(
    end=$((SECONDS + secs))
    n=0
    while [ "$SECONDS" -lt "$end" ]; do
        "$bin" subscribe --connect "$endpoint" --out "$out/cycle" --seconds 10 --no-keyframes >/dev/null 2>&1 || true
        n=$((n + 1))
    done
    echo "$n" >"$out/cycles"
) &
cycler=$!

echo "t_s,rss_kib,frames" >"$out/rss.csv"
t0=$SECONDS
while kill -0 "$app" 2>/dev/null; do
    rss=$(awk '/^VmRSS:/ { print $2 }' "/proc/$app/status" 2>/dev/null || true)
    frames=$(grep -oE 'frames [0-9]+ \(' "$out/run.log" | tail -n 1 | grep -oE '[0-9]+' || true)
    [ -n "$rss" ] && echo "$((SECONDS - t0)),$rss,${frames:-0}" >>"$out/rss.csv"
    for _ in $(seq 10); do
        kill -0 "$app" 2>/dev/null || break
        sleep 1
    done
done
wait "$app" && status=0 || status=$?
kill -CONT "$frozen" 2>/dev/null || true
kill "$frozen" 2>/dev/null || true
wait "$cycler" 2>/dev/null || true

python3 - "$out" "$status" "$secs" <<'EOF'
import csv, json, sys
out, status, secs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rows = [(int(r["t_s"]), int(r["rss_kib"]), int(r["frames"])) for r in csv.DictReader(open(f"{out}/rss.csv"))]
half = [r for r in rows if r[0] >= secs / 2]
drift_mib = (max(r[1] for r in half) - min(r[1] for r in half)) / 1024 if half else float("nan")
log = open(f"{out}/run.log", errors="replace").read()
stats = json.load(open(f"{out}/stats.json")) if status == 0 else {}
fps = [(b[2] - a[2]) / (b[0] - a[0]) for a, b in zip(half, half[1:]) if b[0] > a[0] and b[2] >= a[2]]
summary = {
    "seconds": secs,
    "exit_status": status,
    "samples": len(rows),
    "rss_first_kib": rows[0][1] if rows else None,
    "rss_last_kib": rows[-1][1] if rows else None,
    "rss_drift_second_half_mib": round(drift_mib, 3),
    "panics": log.count("panicked"),
    "fps_second_half_min": round(min(fps), 2) if fps else None,
    "fps_second_half_max": round(max(fps), 2) if fps else None,
    "completed": stats.get("completed"),
    "dropped_total": stats.get("dropped_total"),
    "late": stats.get("source", {}).get("late"),
    "subscriber_cycles": int(open(f"{out}/cycles").read()) if __import__("os").path.exists(f"{out}/cycles") else None,
}
json.dump(summary, open(f"{out}/summary.json", "w"), indent=2)
# The plot: RSS over time, as SVG (no plotting library needed).
w, h, pad = 640, 320, 40
if rows:
    t_max = max(r[0] for r in rows) or 1
    lo, hi = min(r[1] for r in rows), max(r[1] for r in rows)
    hi = hi if hi > lo else lo + 1
    pts = " ".join(f"{pad + (w - 2 * pad) * t / t_max:.1f},{h - pad - (h - 2 * pad) * (k - lo) / (hi - lo):.1f}" for t, k, _ in rows)
    svg = f"""<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">
<rect width="{w}" height="{h}" fill="white"/>
<text x="{pad}" y="20">endo-edge RSS during a {secs} s soak (MiB)</text>
<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="black"/>
<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="black"/>
<text x="4" y="{h - pad}">{lo / 1024:.1f}</text><text x="4" y="{pad + 4}">{hi / 1024:.1f}</text>
<text x="{w - pad - 30}" y="{h - pad + 16}">{t_max} s</text>
<polyline fill="none" stroke="#c0392b" stroke-width="2" points="{pts}"/>
</svg>
"""
    open(f"{out}/rss.svg", "w").write(svg)
fps_sorted = sorted(fps)
median = fps_sorted[len(fps_sorted) // 2] if fps_sorted else 0.0
summary["fps_second_half_median"] = round(median, 2)
steady = bool(fps) and min(fps) >= 0.8 * median
summary["steady"] = steady
json.dump(summary, open(f"{out}/summary.json", "w"), indent=2)
print("soak:", json.dumps(summary))
ok = status == 0 and summary["panics"] == 0 and drift_mib < 2.0 and steady
for why, bad in (("exit status", status != 0), ("panics", summary["panics"] > 0),
                 ("RSS drift >= 2 MiB", not drift_mib < 2.0), ("frame rate not steady", not steady)):
    if bad:
        print(f"soak: FAILED: {why}", file=sys.stderr)
sys.exit(0 if ok else 1)
EOF
