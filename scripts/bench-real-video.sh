#!/usr/bin/env bash
# Depth, tracking and geometry on real video, for each depth estimator given, in one command:
#   sinus endoscopy with structure from motion (DenseDescriptorLearning-Pytorch at c50cbf1,
#   models/MANIFEST.toml; fetch it yourself and pass its sequence folder):
#     - `endo-edge depth` -> AbsRel at the SfM points after per-frame median scaling, beside a
#       constant depth (models/depth/eval_sfm.py);
#     - `endo-edge run --lockstep --poses-out --mesh-out` on the 1920x1080 frames (the sequence's
#       own intrinsics) -> tracked fraction, ATE after similarity alignment against the SfM camera
#       centres, as a fraction of the path, beside a still camera; the map against the SfM points
#       (accuracy, completeness, precision and recall within a tenth of the scene depth, extent),
#       and the same for the depth maps lifted with the poses before fusion (`--unfused`);
#     - `endo-edge photo-eval --gap 3` on the same run, and through the same depth maps with the
#       SfM poses instead of the tracker's (which separates the depth's error from the poses');
#   the real phantom frames (../shared/data): tracked fraction and `photo-eval --gap 3`;
#   last, the reference: `photo-eval` through the SfM's own geometry (its points' depth
#   interpolated per frame, `eval_sfm.py --sfm-depth-out`) and its poses, the score a depth
#   network's warp is measured against, and the same geometry lifted unfused: the map figures'
#   reference.
# Needs numpy, pillow and scipy in $PYTHON (default python3; models/requirements.txt pins them).
# Usage: [BASE_CONFIG=FILE] scripts/bench-real-video.sh SINUS_SEQUENCE_DIR [shading|MODEL.onnx ...]
#        (default: `shading`, the light's fall-off of BASE_CONFIG's [depth], then the two shipped depth
#        networks; name your own exports to compare them in one run; BASE_CONFIG, default
#        config/replay-real.toml, is the configuration every replay starts from: a network
#        replaces its `[depth] kind` with "model", and sets `output = "range"` where the
#        network's training report, MODEL.json, says it predicts range)
set -euo pipefail
cd "$(dirname "$0")/.."
seq=${1:?usage: scripts/bench-real-video.sh SINUS_SEQUENCE_DIR [MODEL.onnx ...]}
shift
models=("$@")
[ ${#models[@]} -gt 0 ] || models=(shading models/depth/depth-sim-half16-160x120.onnx models/depth/depth-real-half16-160x120.onnx)
py=${PYTHON:-python3}
base=${BASE_CONFIG:-config/replay-real.toml}
cargo build -q --release -p firmware-app
bin=target/release/endo-edge
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# The sequence's frames as a folder of their own, and its intrinsics in a configuration.
mkdir -p "$tmp/frames"
ln -s "$(cd "$seq" && pwd)"/*.jpg "$tmp/frames/"
read -r f cx cy < <(head -3 "$seq/camera_intrinsics_per_view" | tr '\n' ' '; echo)
phantom=../shared/data/phantom-bowel-320x240

for model in "${models[@]}"; do
    if [ "$model" = shading ]; then
        name=shading
        depth_sed=(-e "s|^kind = \"model\".*|kind = \"shading\"|")   # the [depth] table's kinds
    else
        name=$(basename "$model" .onnx)
        # A network whose training report says it predicts range along each ray reads as range.
        output=""
        if grep -q '"kind": "range' "${model%.onnx}.json" 2>/dev/null; then output='\noutput = "range"'; fi
        depth_sed=(-e "s#^kind = \"\(shading\|model\)\".*#kind = \"model\"\nmodel = \"$model\"$output#")
    fi
    echo "== $name"
    sed -e "s|^intrinsics = \"fov\".*|intrinsics = \"config\"\nfx = $f\nfy = $f\ncx = $cx\ncy = $cy|" \
        -e 's|^hfov_deg.*||' "${depth_sed[@]}" "$base" > "$tmp/sinus.toml"
    sed "${depth_sed[@]}" "$base" > "$tmp/phantom.toml"
    grep -A1 '^\[depth\]' "$tmp/phantom.toml" | tail -n 1 | sed 's/^/config: /'
    # Your own exports are not in models/MANIFEST.toml: allowed here, with the loader's warning.
    printf '\n[models]\nallow_unlisted = true\n' | tee -a "$tmp/sinus.toml" >> "$tmp/phantom.toml"
    "$bin" depth --config "$tmp/sinus.toml" --images "$tmp/frames" --out "$tmp/depth-$name" | sed 's/^/sinus /'
    "$bin" run --config "$tmp/sinus.toml" --replay-dir "$tmp/frames" --lockstep --no-publish \
        --poses-out "$tmp/poses-$name.txt" --mesh-out "$tmp/mesh-$name.glb" 2>/dev/null \
        | grep -E "^tracking:|^map:|frames in" | sed -e 's/; textured.*//' -e 's/^/sinus /'
    "$py" models/depth/eval_sfm.py --seq "$seq" --depth "$tmp/depth-$name" --poses "$tmp/poses-$name.txt" \
        --mesh "$tmp/mesh-$name.glb" --unfused 10 --sfm-poses-out "$tmp/sfm-poses.txt" | sed 's/^/sinus /'
    "$bin" photo-eval --config "$tmp/sinus.toml" --images "$tmp/frames" --depth "$tmp/depth-$name" \
        --poses "$tmp/poses-$name.txt" --gap 3 | sed 's/^/sinus /'
    "$bin" photo-eval --config "$tmp/sinus.toml" --images "$tmp/frames" --depth "$tmp/depth-$name" \
        --poses "$tmp/sfm-poses.txt" --pose-unit-mm 1 --gap 3 | sed 's/^/sinus, SfM poses: /'
    "$bin" depth --config "$tmp/phantom.toml" --images "$phantom" --out "$tmp/pdepth-$name" > /dev/null
    "$bin" run --config "$tmp/phantom.toml" --lockstep --no-publish --poses-out "$tmp/pposes-$name.txt" 2>/dev/null \
        | grep -E "^tracking:" | sed 's/^/phantom /'
    "$bin" photo-eval --config "$tmp/phantom.toml" --images "$phantom" --depth "$tmp/pdepth-$name" \
        --poses "$tmp/pposes-$name.txt" --gap 3 | sed 's/^/phantom /'
done

echo "== the SfM's own geometry (reference)"
"$py" models/depth/eval_sfm.py --seq "$seq" --median-mm 40 --sfm-poses-out "$tmp/sfm-ref-poses.txt" \
    --sfm-depth-out "$tmp/depth-sfm" | sed 's/^/sinus /'
"$py" models/depth/eval_sfm.py --seq "$seq" --depth "$tmp/depth-sfm" --poses "$tmp/sfm-ref-poses.txt" \
    --pose-unit-mm 1 --unfused 10 | grep -v "^motion:" | sed 's/^/sinus /'
"$bin" photo-eval --config "$tmp/sinus.toml" --images "$tmp/frames" --depth "$tmp/depth-sfm" \
    --poses "$tmp/sfm-ref-poses.txt" --pose-unit-mm 1 --gap 3 | sed 's/^/sinus, SfM depth and poses: /'
