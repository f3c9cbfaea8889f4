#!/usr/bin/env bash
# Meshing benchmark: endo-edge's map of simulated runs (unprocessed vs bicubic ×2 keyframes;
# ground-truth and learned depth; tracker and true poses) against the simulator's ground truth,
# and Open3D's TSDF integration (models/baselines/open3d_tsdf.py) on the same keyframes with the
# same voxel size, band and true poses, evaluated by the same code (mesh-eval --mesh). Prints
# one JSON line per run and Markdown tables at the end.
#
#   PYTHON=~/venv-models/bin/python scripts/bench-mesh.sh [SECONDS] [OUT_DIR] [PROFILES...]
#
# Needs Open3D in that Python (pip install open3d==0.19.0). Not run by CI.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_RUN="${1:-20}"
OUT="${2:-target/bench-mesh}"
shift 2 2> /dev/null || true
PROFILES=("$@")
[ ${#PROFILES[@]} -eq 0 ] && PROFILES=(slow-survey fast-pan)
PYTHON="${PYTHON:-python3}"
mkdir -p "$OUT"
cargo build --release -q -p firmware-app
BIN=target/release/endo-edge
RESULTS="$OUT/results.jsonl"
: > "$RESULTS"
for profile in "${PROFILES[@]}"; do
  for run in "gt tracker none" "gt tracker bicubic" "gt gt bicubic" "model tracker bicubic"; do
    read -r depth poses enhancer <<< "$run"
    $BIN mesh-eval --profile "$profile" --seconds "$SECONDS_PER_RUN" --depth "$depth" --poses "$poses" \
      --enhancer "$enhancer" --json --keyframes-out "$OUT/kf-$profile.txt" 2> /dev/null \
      | tail -n 1 | sed 's/^{/{"method":"endo-edge",/' | tee -a "$RESULTS"
  done
  # The baseline on the keyframes of the last ground-truth-pose run's sequence: re-run that one
  # to write its keyframe list, export the frames, fuse them with Open3D, evaluate the same way.
  $BIN mesh-eval --profile "$profile" --seconds "$SECONDS_PER_RUN" --depth gt --poses gt --enhancer none \
    --keyframes-out "$OUT/kf-$profile.txt" > /dev/null 2>&1
  seq_dir="$OUT/seq-$profile"
  rm -rf "$seq_dir"
  $BIN sim-export --profile "$profile" --seconds "$SECONDS_PER_RUN" --hr none --out "$seq_dir" > /dev/null
  O3D_JSON=$("$PYTHON" models/baselines/open3d_tsdf.py --seq "$seq_dir" --keyframes "$OUT/kf-$profile.txt" \
    --out "$OUT/o3d-$profile.ply" --json | tail -n 1)
  $BIN mesh-eval --profile "$profile" --seconds "$SECONDS_PER_RUN" --depth gt --poses gt --enhancer none \
    --mesh "$OUT/o3d-$profile.ply" --json 2> /dev/null | tail -n 1 \
    | sed "s|^{|{\"method\":\"open3d\",\"open3d\":$O3D_JSON,|" | tee -a "$RESULTS"
done
"$PYTHON" - "$RESULTS" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print("\n| profile | method | depth | poses | enhancer | vertices | faces | density /cm² | texture | Chamfer mm | F@1mm | F@2mm | keyframe→chunks p50 / p99 ms |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    if r["method"] == "open3d":
        o = r["open3d"]
        lat = f"integrate {o['integrate_ms_p50']:.1f} + extract {o['extract_ms']:.0f} (whole map)"
        tex = "raw frames"
        enh = "none"
    else:
        m = r["map"]["fuse_to_chunks_ms"]
        lat = f"fuse {r['map']['integrate_ms']['p50']:.1f}; all chunks {m['p50']:.1f} / {m['p99']:.1f}"
        tex = f"{r['texture_width']}x{r['texture_height']}, {r['texels_per_mm']:.1f}/mm"
        enh = r["enhancer"]
    print(f"| {r['profile']} | {r['method']} | {r['depth']} | {r['poses']} | {enh} | {r['vertices']} | {r['faces']} | "
          f"{r['density_per_cm2']:.0f} | {tex} | {r['chamfer_mm']:.3f} | {r['fscore_1mm']:.3f} | {r['fscore_2mm']:.3f} | {lat} |")
PY
