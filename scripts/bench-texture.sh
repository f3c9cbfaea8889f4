#!/usr/bin/env bash
# The paper's Table 2 experiment against the simulator's truth: one simulated run mapped with
# each enhancer's keyframe textures; the textured map, as its GLB carries it, drawn from
# held-out poses and compared with the simulator's noise-free view of each pose at 2x
# (`mesh-eval --views`, `endo_eval::views`). True poses and depth, so every run fuses the same
# keyframes into the same geometry and only the textures differ.
#   Scenes: "flat"  [sim] flat_light = true, breathing = false, tool = false: a surface point
#                   looks the same from every pose, so the figures are of the texture alone;
#           "lit"   the default scene (the lens light and its highlights, vignetting,
#                   breathing, the tool).
#   Poses:  "mid"   V frames, each midway between two consecutive keyframes;
#           "next"  V frames, each one frame after a keyframe (flat scene only).
#   Enhancers: none (the preprocessed frame), bicubic x2, OmDF-SR lite x2 and OmDF-SR paper x2
#   (fp32 files; PAPER=0 leaves the paper network out: it takes ~16 s per keyframe).
# Prints the machine first, then one row per run. Needs ./scripts/setup.sh.
# Usage: scripts/bench-texture.sh [SECONDS (default 60)] [V (default 8)]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
views=${2:-8}
paper=${PAPER:-1}
cargo build -q --release -p firmware-app
bin=target/release/endo-edge
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

scripts/machine.sh target/interop-venv/bin/python

config() { # OUT SCENE MODEL
    python3 - config/sim.toml "$1" "$2" "$3" <<'PY'
import sys
s = open(sys.argv[1]).read()
def sub(old, new):
    global s
    assert s.count(old) == 1, old
    s = s.replace(old, new, 1)
if sys.argv[3] == "flat":
    sub("flat_light = false", "flat_light = true")
    sub("breathing = true", "breathing = false")
    sub("tool = true", "tool = false")
sub('model = "models/omdf_sr/omdf-sr-lite-x2-248x328.onnx"', f'model = "{sys.argv[4]}"')
sub('precision = "auto"', 'precision = "fp32"')
open(sys.argv[2], "w").write(s)
PY
}

cat > "$tmp/row.py" <<'PY'
import json, sys
scene, poses = sys.argv[1], sys.argv[2]
d = json.load(sys.stdin)
v = d["views"]
n = max(len(v), 1)
def m(k):
    return sum(x[k] for x in v) / n
e = d["enhancer"].replace("(models/omdf_sr/omdf-sr-", "").replace(".onnx)", "")
row = [scene, f"{poses} ({len(v)})", e, f"{d['map']['atlas_texels_per_mm2']:.1f}", f"{m('psnr_y'):.2f} dB",
       f"{m('ssim_y'):.4f}", f"{m('detail'):.3f}", f"{100 * m('compared'):.1f} %", f"{d['fscore_1mm']:.3f}",
       f"{d['wall_s']:.0f} s"]
print("| " + " | ".join(row) + " |")
PY

lite=models/omdf_sr/omdf-sr-lite-x2-248x328.onnx
paper_file=models/omdf_sr/omdf-sr-paper-x2-128.onnx
printf '| scene | poses | enhancer | texels/mm² | PSNR-Y | SSIM-Y | detail | compared | F-score 1 mm | wall |\n'
printf '|---|---|---|---|---|---|---|---|---|---|\n'
for scene in flat lit; do
    for poses in mid next; do
        [ "$scene" = lit ] && [ "$poses" = next ] && continue
        after=0
        [ "$poses" = next ] && after=1
        runs=("none $lite" "bicubic $lite" "omdf-sr $lite")
        [ "$paper" = 1 ] && runs+=("omdf-sr $paper_file")
        for run in "${runs[@]}"; do
            read -r enhancer model <<<"$run"
            config "$tmp/c.toml" "$scene" "$model"
            "$bin" mesh-eval --config "$tmp/c.toml" --profile slow-survey --seconds "$seconds" --poses gt \
                --enhancer "$enhancer" --views "$views" --views-after "$after" --json > "$tmp/out.txt" 2> "$tmp/err.txt" \
                || { cat "$tmp/err.txt" >&2; exit 1; }
            tail -n 1 "$tmp/out.txt" | python3 "$tmp/row.py" "$scene" "$poses"
        done
    done
done
