#!/usr/bin/env bash
# Copies the JavaScript libraries of the built-in viewer from the npm registry's packages
# (firmware-app/viewer/web/package-lock.json, exact versions and integrity hashes) into
# firmware-app/viewer/web/vendor, which the binary embeds. Run it after changing the pinned
# version; `--check` only compares (the test suite runs that, so the copies cannot drift).
set -euo pipefail
cd "$(dirname "$0")/../firmware-app/viewer/web"
npm ci --no-audit --no-fund --silent
src=node_modules/three
files=(
    LICENSE
    build/three.module.js
    build/three.core.js
    examples/jsm/controls/OrbitControls.js
    examples/jsm/loaders/GLTFLoader.js
    examples/jsm/utils/BufferGeometryUtils.js
    examples/jsm/utils/SkeletonUtils.js
)
status=0
for f in "${files[@]}"; do
    dst=vendor/three/${f#examples/jsm/}
    if [ "${1:-}" = --check ]; then
        cmp -s "$src/$f" "$dst" || { echo "vendor-viewer: $dst differs from three@$(node -p 'require("./node_modules/three/package.json").version')'s $f" >&2; status=1; }
    else
        mkdir -p "$(dirname "$dst")"
        cp "$src/$f" "$dst"
    fi
done
[ "${1:-}" = --check ] && [ $status -eq 0 ] && echo "vendor-viewer: ${#files[@]} files equal to the npm package"
exit $status
